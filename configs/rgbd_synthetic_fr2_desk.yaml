# Synthetic fr2/desk: a textured room rendered along the REAL fr2/desk ground truth (99 s, a loop
# around the desk that comes back near its start at ~89 s), fr2 intrinsics, Kinect-like noise; then
# frame-to-keyframe direct VO, keyframe pose-graph SLAM (no / manual / automatic loop closure, our
# Gauss-Newton vs GTSAM LM vs iSAM2) and the Open3D peer, all on the same frames, in one report.
# Default: the whole loop at 10 Hz and 320x240 (994 frames; ~2.5 min of rendering on this 2-core
# machine, once: cached under results/cache/ while render config and trajectory are unchanged), so a
# run stays at a few minutes. Full rate and size (~0.35 s CPU per frame to render, ~17 min):
#   --set dataset.render.fps=30 --set dataset.render.width=640 --set dataset.render.height=480
# and align from level 4 to level 1 again (the estimators' `alignment`).
# Every pose-graph estimator has the frontend settings of direct_vo and tracks the frames itself (its
# step_ms and fps are its own); the VO is deterministic, so the solvers optimise the same odometry graph
# (odometry_graph_key; report notes: final errors side by side).
family: rgbd
experiment: rgbd_synthetic_fr2_desk
dataset:
  kind: synthetic
  trajectory: tum_rgbd/rgbd_dataset_freiburg2_desk/groundtruth.txt
  cache_dir: results/cache
  render:
    camera: fr2
    width: 320
    height: 240
    fps: 10
    start_s: 0.0
    duration_s: null
    seed: 0
keyframes: {max_translation_m: 0.10, max_rotation_deg: 5.0}
estimators:
  # 320x240 input: align at full resolution (level 0) from 40x30 (level 3). Every estimator of ours with the
  # windowed refinement (each new keyframe also aligned against the 3 keyframes before its predecessor), whose
  # redundant alignments also give the model-error term (tracking.model_error: window, the default; estimated
  # 0 here from 519 disagreements, docs/rgbd_covariance.md section 4). Measured 2026-12-17 on this render:
  # without the window pg_gn_auto had ATE 2.67 cm, keyframe NEES 34.0, 0 of 60 closures accepted (21 by
  # consistency); with it 0.35 cm, NEES 4.70, 20 accepted (none rejected by consistency)
  # (every pixel). With the alignment's default pixel selection (0.5 on 2 levels, information_scale 1/43.5
  # calibrated for it): pg_gn_manual / pg_gn_auto ATE 0.266 / 0.256 cm, NEES 4.58 / 5.84, 28 of 61 closures
  # accepted, none rejected by consistency (docs/rgbd_covariance.md "Recalibration with the pixel selection")
  - {kind: direct_vo, name: direct_vo, alignment: &align {finest_level: 0, coarsest_level: 3}, tracking: &track {window_keyframes: 3}}
  - {kind: pose_graph_gn, name: pg_gn_none, alignment: *align, tracking: *track}
  # manual closure "at the end of the trajectory": the camera returns near its start at ~89 s;
  # keyframes nearest to these times (seconds after the first keyframe) are closed
  - kind: pose_graph_gn
    name: pg_gn_manual
    pgo: {marginals: true}  # keyframe covariances (file) + keyframe NEES vs ground truth
    alignment: *align
    tracking: *track
    loop_closure: &manual
      mode: manual
      manual_stamps_s: [[0.6, 89.5], [5.0, 92.5]]
      manual_stamps_relative: true
      stamp_tolerance_s: 1.0
    export_map: true
    map: {voxel_length_m: 0.02, sdf_trunc_m: 0.06, block_count: 12000}
  - {kind: pose_graph_gtsam_lm, name: pg_lm_manual, alignment: *align, tracking: *track, loop_closure: *manual}
  # iSAM2 relinearises a variable only when its delta exceeds the threshold: GTSAM's default 0.1 (m, rad)
  # leaves the cm-level corrections of this graph unrelinearised (final error 1 % above GN's, measured)
  - {kind: pose_graph_isam2, name: pg_isam2_manual,
     pgo: &isam2 {isam2: {relinearize_threshold: 0.001, final_updates: 10}}, alignment: *align, tracking: *track,
     loop_closure: *manual}
  # automatic closure: candidates within 0.5 m / 30 deg, 10 most recent keyframes skipped, DVO-SLAM's
  # entropy ratio >= 0.9, consistency chi2 with the frontend's own (calibrated) odometry covariance
  # (odometry_cov_scale 1; docs/rgbd_covariance.md: keyframe NEES 4.58 manual / 5.84 automatic; 3.47 / 4.70 on every pixel)
  - kind: pose_graph_gn
    name: pg_gn_auto
    pgo: {marginals: true}
    alignment: *align
    tracking: *track
    loop_closure: &auto {mode: auto}
  - {kind: pose_graph_gtsam_lm, name: pg_lm_auto, alignment: *align, tracking: *track, loop_closure: *auto}
  - {kind: pose_graph_isam2, name: pg_isam2_auto, pgo: *isam2, alignment: *align, tracking: *track, loop_closure: *auto}
  - {kind: open3d_rgbd_odometry, name: open3d_hybrid, backend: legacy, term: hybrid}

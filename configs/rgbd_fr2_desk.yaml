# Real TUM RGB-D fr2/desk (2965 frames, ~99 s, a loop around a desk) for users who have the full sequence:
#   slamlab data fetch tum freiburg2_desk --data-root DATA   (-> DATA/tum_rgbd/rgbd_dataset_freiburg2_desk)
#   slamlab run configs/rgbd_fr2_desk.yaml --data-root DATA --set dataset.path=tum_rgbd/rgbd_dataset_freiburg2_desk
# The default path below is deliberately different: the offline ../shared/data copy of
# rgbd_dataset_freiburg2_desk holds only 3 frames, so rename a full download to ..._full or use --set.
# Estimators as in configs/rgbd_synthetic_fr2_desk.yaml: frame-to-keyframe VO, pose graph without /
# with manual / with automatic loop closure, our Gauss-Newton vs GTSAM LM vs iSAM2 on the same odometry
# graph (each tracks with the same settings), the Open3D peer. Not measured here (no full copy offline): the closure thresholds are
# those measured on the synthetic render of this trajectory.
family: rgbd
experiment: rgbd_fr2_desk
dataset:
  kind: tum_rgbd
  path: tum_rgbd/rgbd_dataset_freiburg2_desk_full
  camera: fr2
  depth_scale: 5000          # nominal; fr2 has a known ~4% depth-scale bias (reported with the nominal value)
  undistort: false           # fr2 distortion is small; DVO-SLAM and most papers use the raw images
  max_time_diff_s: 0.02
keyframes: {max_translation_m: 0.10, max_rotation_deg: 5.0}
estimators:
  - {kind: direct_vo, name: direct_vo}
  - {kind: pose_graph_gn, name: pg_gn_none}
  # manual closure at the end of the loop: the camera returns near its start at ~89 s (ground truth);
  # the keyframes nearest to these times (seconds after the first keyframe) are closed
  - kind: pose_graph_gn
    name: pg_gn_manual
    pgo: {marginals: true}  # keyframe covariances (file) + keyframe NEES vs ground truth
    loop_closure: &manual
      mode: manual
      manual_stamps_s: [[0.6, 89.5], [5.0, 92.5]]
      manual_stamps_relative: true
      stamp_tolerance_s: 1.0
    export_map: true
    map: {voxel_length_m: 0.02, sdf_trunc_m: 0.06, block_count: 12000}
  - {kind: pose_graph_gtsam_lm, name: pg_lm_manual, loop_closure: *manual}
  # iSAM2 relinearises a variable only when its delta exceeds the threshold: GTSAM's default 0.1 (m, rad)
  # leaves the cm-level corrections of this graph unrelinearised (final error 1 % above GN's, measured)
  - {kind: pose_graph_isam2, name: pg_isam2_manual,
     pgo: &isam2 {isam2: {relinearize_threshold: 0.001, final_updates: 10}}, loop_closure: *manual}
  # automatic closure: the consistency test uses the frontend's own calibrated odometry covariance
  # (odometry_cov_scale 1; docs/rgbd_covariance.md)
  - kind: pose_graph_gn
    name: pg_gn_auto
    pgo: {marginals: true}
    loop_closure: &auto {mode: auto}
  - {kind: pose_graph_gtsam_lm, name: pg_lm_auto, loop_closure: *auto}
  - {kind: pose_graph_isam2, name: pg_isam2_auto, pgo: *isam2, loop_closure: *auto}
  - {kind: open3d_rgbd_odometry, name: open3d_hybrid, backend: legacy, term: hybrid}

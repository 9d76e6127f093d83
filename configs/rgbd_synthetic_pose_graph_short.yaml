# Tiny pose-graph SLAM run used by the tests: 2 s of the built-in orbit around the desk, 160x120 at
# 10 Hz, rendered into the run folder's cache (needs no data). Every pose-graph estimator tracks with the
# frontend settings of direct_vo (so all optimise the same odometry graph); a manual closure first
# keyframe -> last keyframe solved by our Gauss-Newton, GTSAM LM and iSAM2; automatic closure with the
# frontend's own (calibrated) covariance; the TSDF map of the GN estimate.
family: rgbd
experiment: rgbd_synthetic_pose_graph_short
dataset:
  kind: synthetic
  trajectory: builtin:orbit
  render:
    camera: fr2
    width: 160
    height: 120
    fps: 10
    duration_s: 2.0
    seed: 1
keyframes: {max_translation_m: 0.10, max_rotation_deg: 5.0}
estimators:
  # 160x120 input: align at full resolution (level 0) from 40x30 (level 2)
  - {kind: direct_vo, name: direct_vo, alignment: {finest_level: 0, coarsest_level: 2}}
  - {kind: pose_graph_gn, name: pg_gn_none, alignment: {finest_level: 0, coarsest_level: 2}}
  - kind: pose_graph_gn
    name: pg_gn_manual
    alignment: {finest_level: 0, coarsest_level: 2}
    loop_closure: {mode: manual, manual_pairs: [[0, -1]]}
    pgo: {marginals: true}  # keyframe covariances + keyframe NEES in metrics.json
    export_map: true
    map: {voxel_length_m: 0.02, sdf_trunc_m: 0.08, block_count: 2000}
  - kind: pose_graph_gtsam_lm
    name: pg_lm_manual
    alignment: {finest_level: 0, coarsest_level: 2}
    loop_closure: {mode: manual, manual_pairs: [[0, -1]]}
  - kind: pose_graph_isam2
    name: pg_isam2_manual
    alignment: {finest_level: 0, coarsest_level: 2}
    loop_closure: {mode: manual, manual_pairs: [[0, -1]]}
    pgo: {marginals: true}
  - kind: pose_graph_gn
    name: pg_gn_auto
    alignment: {finest_level: 0, coarsest_level: 2}
    loop_closure: {mode: auto, skip_recent: 2, max_distance_m: 1.0, max_angle_deg: 45.0}

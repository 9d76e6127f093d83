# Microsoft 7-Scenes redkitchen, 300 contiguous real frames in TUM layout (../shared/data/7scenes_redkitchen).
# Depth in millimetres (scale 1000); colour and depth are NOT registered: the depth image is shifted
# 16 px left and 18 px down, which lines the edges up on frame 0 (SOURCE.md; rough, varies with depth).
# Intrinsics: the depth-camera defaults 7-Scenes recommends (fx = fy = 585, cx = 320, cy = 240).
family: rgbd
experiment: rgbd_7scenes_redkitchen
dataset:
  kind: tum_rgbd
  path: 7scenes_redkitchen
  camera: custom
  fx: 585.0
  fy: 585.0
  cx: 320.0
  cy: 240.0
  depth_scale: 1000
  max_time_diff_s: 0.01
  registration:
    mode: shift
    shift_px: [-16, 18]
keyframes: {max_translation_m: 0.10, max_rotation_deg: 5.0}
estimators:
  - {kind: direct_vo, name: direct_vo}
  - {kind: open3d_rgbd_odometry, name: open3d_hybrid, backend: legacy, term: hybrid}

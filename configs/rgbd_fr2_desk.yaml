# Real TUM RGB-D fr2/desk (2965 frames, ~99 s) for users who have the full sequence:
#   slamlab data fetch tum freiburg2_desk --data-root DATA   (-> DATA/tum_rgbd/rgbd_dataset_freiburg2_desk)
#   slamlab run configs/rgbd_fr2_desk.yaml --data-root DATA --set dataset.path=tum_rgbd/rgbd_dataset_freiburg2_desk
# The default path below is deliberately different: the offline ../shared/data copy of
# rgbd_dataset_freiburg2_desk holds only 3 frames, so rename a full download to ..._full or use --set.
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
  - {kind: open3d_rgbd_odometry, name: open3d_hybrid, backend: legacy, term: hybrid}

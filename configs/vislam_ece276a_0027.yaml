# ECE 276A 2020 file of drive 2011_09_30_drive_0027 (KITTI odometry 07), ALL 3950 features.
family: vislam
experiment: vislam_ece276a_2020_0027
seed: 0
dataset:
  kind: ece276a
  path: ece276a/2020/0027.npz
  ground_truth: kitti_odometry/poses/07.txt
noise:
  sigma_px: 2.0
  motion_sigma_v_mps: 0.5     # the 2020 velocities are noisy (field notes)
  motion_sigma_w_radps: 0.05
max_features_per_frame: null  # all features
estimators: [dead_reckoning, visual_mapping, ekf_vislam, isam2, batch]

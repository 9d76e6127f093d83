# ECE 276A 2020 file of drive 2011_09_30_drive_0027 (KITTI odometry 07), ALL 3950 features.
family: vislam
experiment: vislam_ece276a_2020_0027
seed: 0
dataset:
  kind: ece276a
  path: ece276a/2020/0027.npz
  ground_truth: kitti_odometry/poses/07.txt
# noise tuned against KITTI 07 (docs/vislam.md): EKF ATE 5.1 m (sigma_w 0.01) vs 13.3 m (0.05), DR 16.4 m
noise:
  sigma_px: 2.0
  motion_sigma_v_mps: 0.5     # the 2020 linear velocities are noisy (field notes)
  motion_sigma_w_radps: 0.01  # ... but the gyro is good: trusting it is what beats dead reckoning
gtsam:
  # real matches are heavy-tailed: the stronger Huber and the per-observation depth cut (an outlier filter
  # for bad far matches here; biased on Gaussian simulator noise) are measured better on 2020/0027:
  # iSAM2 ATE 9.53 m vs 11.33 (huber 2.8) / 10.25 (no depth cut) -- docs/vislam.md
  huber_k: 1.345
  observation_max_depth_m: 80.0
  relinearize_skip: 10        # GTSAM's default; 1 made iSAM2 miss 10 Hz (p95 304 ms)
  relinearize_threshold: 1.0  # relinearise only large changes: p95 43 ms instead of 130 ms (0.5)
max_features_per_frame: null  # all features
# fixed_lag: ATE 8.66 m, 7.5 / 12.7 ms median / p95 per frame (docs/vislam.md)
estimators: [dead_reckoning, visual_mapping, ekf_vislam, isam2, batch, fixed_lag]
ekf:
  # measured on this file: cartesian ATE 5.72 m (2020) / 2.28 m (2019) vs inverse depth 6.79 / 3.14 m: the real
  # error is not the simulator's Gaussian-pixel depth bias (docs/vislam.md); the real depth cut stays 80 m
  landmark_param: cartesian

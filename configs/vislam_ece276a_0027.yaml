# ECE 276A 2020 file of drive 2011_09_30_drive_0027 (KITTI odometry 07), ALL 3950 features.
family: vislam
experiment: vislam_ece276a_2020_0027
seed: 0
dataset:
  kind: ece276a
  path: ece276a/2020/0027.npz
  ground_truth: kitti_odometry/poses/07.txt
# one noise section for the EKF and the graphs (gtsam.sigma_px unset). The velocity sigmas are MEASURED, not
# tuned: this file = the 2019 file of the same drive + white noise of std 0.50 m/s and 0.050 rad/s per axis
# (docs/vislam_real_drives.md). The old sigma_w 0.01 (tuned for EKF ATE) compensated for the repeated frames
# the track gate now rejects: without the gate sigma_w 0.05 gives EKF 14.6 m / iSAM2 17.8 m.
noise:
  sigma_px: 2.0
  motion_sigma_v_mps: 0.5
  motion_sigma_w_radps: 0.05
# the per-frame track gate against the measured motion (app/vislam/outliers.py), the same for the EKF and the
# graphs: 91 of 1100 frames repeat the previous frame's pixels of every old track (docs/vislam_real_drives.md)
tracks:
  frame_gate: true
gtsam:
  # with the track gate (docs/vislam_real_drives.md): iSAM2 ATE 2.98 m with Huber 1.345 (= 2.7 px at sigma 2 px)
  # vs 3.54 m with 2.8; the per-observation depth cut now matters little (3.02 m without it)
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

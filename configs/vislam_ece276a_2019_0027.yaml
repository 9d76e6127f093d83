# ECE 276A 2019 file of drive 2011_09_30_drive_0027 (KITTI odometry 07): cleaner IMU, 206 features.
family: vislam
experiment: vislam_ece276a_2019_0027
seed: 0
dataset:
  kind: ece276a
  path: ece276a/2019/0027.npz
  ground_truth: kitti_odometry/poses/07.txt
  # the stored cam_T_imu translation is the camera's position in IMU axes, not T_c_i's translation: read as stored
  # the camera would sit behind, left of and below the IMU; read this way it is 1.144 m forward, 0.313 m right,
  # 0.727 m up, the KITTI rig's layout (a correctness fix, docs/vislam_real_drives.md section 16; GT-free: next
  # pixels in turns 1.269 -> 0.463 px median)
  extrinsic_translation: camera_position_in_imu
  # the file's twist at frame t is the motion of the interval ENDING at t (GT-free: each track's next pixels
  # predicted from the sample at the interval's end, median |uL error| 0.646 -> 0.283 px; docs/vislam_real_drives.md
  # section 15): DR 2.337, EKF 1.942, iSAM2 1.812, batch 1.819, fixed-lag 1.872 -> 2.030 / 1.786 / 1.702 / 1.702 / 1.733 m
  # (those figures with the translation as stored); with the camera-position reading above (section 16): DR / EKF /
  # iSAM2 / batch / fixed-lag 0.775 / 0.962 / 1.046 / 1.045 / 1.012 m (every estimator above dead
  # reckoning)
  twist_sample: end
# noise tuned against KITTI 07 (docs/vislam.md): the 2019 velocities are good and this file has few
# features (<= 7 active per frame), so the best EKF is one that trusts the IMU: ATE 2.23 m vs DR 2.34 m
noise:
  # nonholonomic_sigma_mps stays null (docs/vislam_real_drives.md section 18): the GT-free sigmas [0.066, 0.126] m/s
  # (RMS body y / z velocity of the clean 2019 files) cost the 2020/0027 filter 2.8 m and 2019/0020 its ordering;
  # here DR / EKF / iSAM2 / batch / fixed-lag 0.775 / 0.962 / 1.046 / 1.045 / 1.012 ->
  # 0.664 / 0.648 / 0.697 / 0.697 / 0.696 m
  # not re-measured: the estimate from this drive's residuals (slamlab noise-estimate, 0.555 px) is
  # not usable, its stereo residuals along a track have lag-1 autocorrelation 0.66 (uL; white noise ~0), so they
  # are no white-noise sigma (docs/vislam_real_drives.md section 12)
  # effective sigma for AR(1) track errors (sigma_hat * sqrt((1 + rho) / (1 - rho)), rho pooled over the uL / uR /
  # v rows at the fixed point; docs/vislam_real_drives.md section 13): sigma_hat 0.555 px, rho 0.530 -> 1.002 px;
  # here EKF 1.902 / iSAM2 1.667 / batch 1.672 / fixed-lag 1.711 m
  # (shipped 3 px: section 13's table); NOT shipped: one rule for every drive, and on 2020/0027 it puts the
  # smoother iSAM2 above the EKF (2.906 vs 2.722 m; shipped 2.777 vs 2.924)
  sigma_px: 3.0
  motion_sigma_v_mps: 0.3
  motion_sigma_w_radps: 0.002
# the per-frame track gate shared by the EKF and the graphs: the same 91 repeated frames as the 2020 file;
# EKF 2.28 -> 2.24 m, iSAM2 2.25 -> 1.96, batch 2.29 -> 2.07, fixed-lag 2.27 -> 1.96 (docs/vislam_real_drives.md)
tracks:
  frame_gate: true
gtsam:
  # track_error_model stays white: the AR(1) prewhitened factors (docs/vislam_real_drives.md section 19) at the
  # GT-free sigma_hat 0.555 px / rho 0.530 give iSAM2 1.310 m (white at 0.555 px: 1.408; shipped 1.046); at 3 px 0.927
  # (below the EKF's 0.962, still above DR 0.775; 3 px is not a GT-free value for the whitened model)
  # landmark depth policy, the same 40 m for filter and graphs, per LANDMARK (no per-observation selection):
  # EKF 2.24 -> 1.96, iSAM2 1.96 -> 1.94, batch 2.07 -> 1.95, fixed-lag 1.96 -> 1.92 m (docs/vislam_real_drives.md)
  max_depth_m: 40.0
  # Huber 1.345: measured on 2020/0027 before the track gate (docs/vislam.md);
  # Cauchy 4 px + inverse-depth EKF are worse on this file (EKF 3.13, iSAM2 2.17 m: docs/vislam_real_drives.md)
  huber_k: 1.345
  relinearize_skip: 10
  # the 2019/0042 graph changes (docs/vislam_real_drives.md, sections 5-6): the gate against the current landmark
  # estimate, no per-observation depth cut, batch from the iSAM2 pass: iSAM2 / batch / fixed-lag
  # 1.94 / 1.95 / 1.92 -> 1.89 / 1.82 / 1.86 (EKF 1.96)
  factor_gate_reference: estimate
  batch_init: isam2
  # iSAM2's final estimate solved to its own graph's optimum (forced relinearisation + full solve until the
  # error falls by < 1e-5 of itself): iSAM2 ATE 1.898 -> 1.812 m (docs/vislam_real_drives.md, section 11; on
  # 2020/0027 it made iSAM2 2.315 -> 2.788, so that config keeps the incremental estimate)
  isam2_final_relinearizations: 20
# shipped config: see docs/vislam_real_drives.md, section 6
estimators: [dead_reckoning, visual_mapping, ekf_vislam, isam2, batch, fixed_lag]
ekf:
  # measured on this file: cartesian ATE 5.72 m (2020) / 2.28 m (2019) vs inverse depth 6.79 / 3.14 m: the real
  # error is not the simulator's Gaussian-pixel depth bias (docs/vislam.md); the real depth cut stays 80 m
  landmark_param: cartesian
  max_depth_m: 40.0  # the graphs' gtsam.max_depth_m (above)

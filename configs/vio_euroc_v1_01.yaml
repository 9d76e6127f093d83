# EuRoC MAV V1_01_easy, first 30 s: monocular feature tracks (20 Hz) + IMU (200 Hz) from the gtsam wheel,
# EuRoC ground truth. Every estimator starts from the static-start initial state (first still_s seconds).
family: vislam
experiment: vio_euroc_v1_01
dataset:
  kind: euroc_eqvio
  path: gtsam:eqvio_processed_30s.csv
  ground_truth: euroc_mav/V1_01_easy/groundtruth_20hz.csv
  still_s: 4.0            # ground-truth speed first exceeds 0.05 m/s 5.2 s after the first frame
noise:
  sigma_px: 1.5
  # Kalibr's EuRoC ADIS16448 densities x5 (the reference sliding batch's values)
  accel_noise_density: 0.01
  gyro_noise_density: 0.00085
  accel_bias_rw_density: 0.015
  gyro_bias_rw_density: 0.0001
  prior_sigma_m: 0.001
  prior_sigma_rad: 0.01       # static-start tilt: |b_a| / g ~ 0.008 rad
  initial_velocity_sigma_mps: 0.01
  bias_prior_sigma_accel_mps2: 0.1
  bias_prior_sigma_gyro_radps: 0.005
gtsam:
  gravity_mps2: 9.81
estimators: [imu_only, msckf, vio_isam2, vio_fixed_lag, vio_batch]

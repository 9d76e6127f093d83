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
  # white-noise densities measured from the still first 4 s (vio_init.still_noise, no ground truth): the spread
  # of the 0.1 s means (the keyframe / clone interval) x sqrt(0.1 s), rms over the axes (docs/vio_euroc.md);
  # Kalibr's EuRoC ADIS16448 datasheet values x5 were 0.01 / 0.00085
  accel_noise_density: 0.0135
  gyro_noise_density: 0.001
  # bias random walks: EuRoC's published sensor.yaml values (1.9393e-5, 3.0e-3) x5; the still 4 s cannot measure
  # a walk, and x1 leaves the biases over-confident (msckf worst axis 3.9 sigma, tests/test_msckf.py)
  accel_bias_rw_density: 0.015
  gyro_bias_rw_density: 0.0001
  prior_sigma_m: 0.001
  # the static start's tilt sigma (vio_init.tilt_sigma_rad, 0.0102 rad): at rest a horizontal accel bias is a
  # tilt, so bias_prior_sigma_accel_mps2 / g with the mean specific force's standard error; the msckf also
  # starts tilt and accel bias fully correlated and uses this as its yaw (heading gauge) sigma
  prior_sigma_rad: 0.01
  initial_velocity_sigma_mps: 0.01
  bias_prior_sigma_accel_mps2: 0.1
  # the standard error of the still mean gyro (0.5 s batch means), rms over the axes (docs/vio_euroc.md)
  bias_prior_sigma_gyro_radps: 0.00035
gtsam:
  gravity_mps2: 9.81
estimators: [imu_only, msckf, vio_isam2, vio_fixed_lag, vio_batch]

# Tiny simulated run for tests.
family: vislam
experiment: vislam_sim_short
seed: 3
dataset:
  kind: vi_sim
  # the *_preint estimators need the gravity direction at frame 0: the true first pose is the estimators'
  # initial pose (recorded in metrics.json dataset.initial_pose); the others would do as well with identity
  initial_pose: ground_truth
  duration_s: 8.0
  num_landmarks: 400
  max_features_per_frame: 60
  velocity_noise_mps: 0.3
  velocity_noise_radps: 0.01
noise:
  sigma_px: 1.0
  stereo_row: both   # the simulator draws independent noise on all four of (uL, vL, uR, vR): its exact model
  motion_sigma_v_mps: 0.3
  motion_sigma_w_radps: 0.01
  # *_preint graphs: told the densities the simulator draws with (its dataset defaults), as the velocity
  # graphs are told the velocity noise above; their initial velocity is the first measured one (sigma
  # motion_sigma_v_mps)
  accel_noise_density: 0.01
  gyro_noise_density: 0.001
  accel_bias_rw_density: 0.001
  gyro_bias_rw_density: 0.00001
estimators: [dead_reckoning, visual_mapping, ekf_vislam, isam2, batch, fixed_lag, isam2_preint, batch_preint, fixed_lag_preint]
gtsam:
  compute_marginals: true   # smoother NEES (pose marginals of the final graph)
  fixed_lag_s: 3.0          # fixed_lag*: window [s] (no marginals for them: docs/vislam.md)
ekf:
  # inverse-depth landmarks (default) need no depth cut; a cut on the measured depth of the initialising
  # observation is a selection bias (keeps too-near far landmarks): exact-velocity scale +0.29 % at 80 m vs +0.16 %
  max_depth_m: 1000.0

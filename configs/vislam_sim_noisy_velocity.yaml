# Simulator with noisy body velocities (DR drift ~0.5%, closer to the real files than 0.18%); see docs/vislam.md.
family: vislam
experiment: vislam_sim_noisy_velocity
seed: 1
dataset:
  kind: vi_sim
  # the *_preint estimators need the gravity direction at frame 0: the true first pose is the estimators'
  # initial pose (recorded in metrics.json dataset.initial_pose); the others would do as well with identity
  initial_pose: ground_truth
  duration_s: 30.0
  num_landmarks: 2000
  velocity_noise_mps: 1.0
  velocity_noise_radps: 0.03
noise:
  sigma_px: 1.5   # filter: 1.5x the true 1 px absorbs the single-frame triangulation linearisation (tests/test_vi_ekf.py)
  stereo_row: both   # the simulator draws independent noise on all four of (uL, vL, uR, vR): its exact model
  motion_sigma_v_mps: 1.0
  motion_sigma_w_radps: 0.03
  # *_preint graphs: told the densities the simulator draws with (its dataset defaults), as the velocity
  # graphs are told the velocity noise above; their initial velocity is the first measured one (sigma
  # motion_sigma_v_mps)
  accel_noise_density: 0.01
  gyro_noise_density: 0.001
  accel_bias_rw_density: 0.001
  gyro_bias_rw_density: 0.00001
estimators: [dead_reckoning, visual_mapping, ekf_vislam, isam2, batch, isam2_preint, batch_preint]
gtsam:
  sigma_px: 1.0            # the smoothers use the true pixel sigma (no single-frame initialisation to absorb)
  compute_marginals: true   # smoother NEES (pose marginals of the final graph)
ekf:
  # inverse-depth landmarks (default) need no depth cut; a cut on the measured depth of the initialising
  # observation is a selection bias (keeps too-near far landmarks): exact-velocity scale +0.29 % at 80 m vs +0.16 %
  max_depth_m: 1000.0

# Planar EKF-SLAM vs GTSAM on the seeded simulator, Monte Carlo over seeds (NEES consistency).
family: planar
experiment: planar_sim
seed: 0                      # runs use seeds 0 .. monte_carlo.runs-1
dataset:
  kind: planar_sim
  num_steps: 150
  num_landmarks: 40
  world_size_m: 20.0
  trajectory: loop
  speed_m_per_step: 0.5
  sensor_range_m: 8.0
  fov_rad: 3.1416           # full field of view [rad]
noise:                       # VARIANCES, shared by the simulator, the EKF and the GTSAM graphs
  motion_var: [0.01, 0.01, 0.0004]   # Sigma_d: x [m^2], y [m^2], theta [rad^2] per step
  meas_var: [0.01, 0.0004]           # Sigma_m: range [m^2], bearing [rad^2]
estimators:
  - {name: ekf, kind: ekf}
  - {name: gtsam_batch, kind: gtsam_batch}
  - {name: gtsam_isam2, kind: gtsam_isam2}
monte_carlo:
  runs: 20
output:
  video: true
  video_stride: 2

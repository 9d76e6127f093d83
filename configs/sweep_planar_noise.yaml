# Example sweep: EKF vs batch GTSAM vs iSAM2 on the planar simulator, over three measurement-noise
# levels and 10 seeds (30 runs). `slamlab sweep configs/sweep_planar_noise.yaml --out results/sweep_noise`
name: planar_noise
base: planar_sim.yaml                      # relative to this file
set:                                       # every run: one Monte Carlo seed per run, no video
  monte_carlo.runs: 1
  output.video: false
  dataset.num_steps: 60
matrix:
  estimators:
    - [{name: ekf, kind: ekf}, {name: gtsam_batch, kind: gtsam_batch}, {name: gtsam_isam2, kind: gtsam_isam2}]
  grid:
    noise.meas_var: [[0.01, 0.0004], [0.04, 0.0016], [0.16, 0.0064]]   # range [m^2], bearing [rad^2]
  seeds: {start: 0, count: 10}
timeout_s: 300
retries: 1

# Exercise 4.1: EKF-SLAM on the Freiburg data (data root: freiburg_ekf/), with the exercise's noise.
family: planar
experiment: planar_freiburg
dataset:
  kind: freiburg
  sensor_file: freiburg_ekf/sensor_data.dat
  world_file: freiburg_ekf/world.dat
  negative_range: drop       # the file's last SENSOR line has range -0.035 m: dropped and reported
noise:                       # VARIANCES (the exercise's Sigma_d and Sigma_m)
  motion_var: [0.1, 0.1, 0.01]
  meas_var: [0.1, 0.1]
estimators:
  - {name: ekf, kind: ekf}
  - {name: gtsam_batch, kind: gtsam_batch}
  - {name: gtsam_isam2, kind: gtsam_isam2}
output:
  video: true
  video_stride: 1
  fps: 15

# Victoria Park (shipped with gtsam): ~7000 poses, 151 landmarks, no ground truth.
# Reported: runtime per step and the agreement of the EKF map with the smoother's.
family: planar
experiment: planar_victoria_park
dataset:
  kind: victoria_park
  file: gtsam:victoria_park.txt
noise:                       # VARIANCES
  motion_var: [0.0001, 0.0001, 0.000004]   # the file's odometry covariance (x, theta; y set isotropic = x)
  meas_var: [0.04, 0.0009]                 # range [m^2] (0.2 m), bearing [rad^2] (~1.7 deg)
estimators:
  - {name: ekf, kind: ekf}
  - {name: gtsam_batch, kind: gtsam_batch, marginals: final}
  - {name: gtsam_isam2, kind: gtsam_isam2, marginals: final}
output:
  video: true
  video_stride: 50

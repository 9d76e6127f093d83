# Victoria Park (shipped with gtsam): ~7000 poses, 151 landmarks, no ground truth.
# Reported: runtime per step and the agreement of the EKF map with the smoother's.
family: planar
experiment: planar_victoria_park
dataset:
  kind: victoria_park
  file: gtsam:victoria_park.txt
noise:                       # VARIANCES
  motion_var: [0.0001, 0.0001, 0.000004]   # sigmas 0.01 m, 0.01 m, 0.002 rad: the file's odometry noise (y made isotropic)
  meas_var: [0.4, 0.04]                    # sigmas 0.63 m range, 0.2 rad bearing: as gtsam.load2D reads the file
estimators:
  - {name: ekf, kind: ekf}
  - {name: gtsam_batch, kind: gtsam_batch, marginals: final}          # LM from dead reckoning (stalls: reported as is)
  - {name: gtsam_batch_from_isam2, kind: gtsam_batch, marginals: final, init: isam2}
  - {name: gtsam_isam2, kind: gtsam_isam2, marginals: final}
output:
  video: true
  video_stride: 50

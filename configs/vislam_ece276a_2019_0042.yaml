# ECE 276A 2019 file of drive 2011_10_03_drive_0042 (KITTI odometry 01, first 500 frames): 500 frames, 104 features.
family: vislam
experiment: vislam_ece276a_2019_0042
seed: 0
dataset:
  kind: ece276a
  path: ece276a/2019/0042.npz
  ground_truth: kitti_odometry/poses/01.txt
# the noise of the 2019/0027 config (same course year, same sensor processing)
noise:
  sigma_px: 3.0
  motion_sigma_v_mps: 0.3
  motion_sigma_w_radps: 0.002
# the per-frame track gate shared by the EKF and the graphs (this file has no repeated frames: no change)
tracks:
  frame_gate: true
gtsam:
  huber_k: 1.345
  observation_max_depth_m: 80.0
  relinearize_skip: 10
estimators: [dead_reckoning, visual_mapping, ekf_vislam, isam2, batch, fixed_lag]
ekf:
  landmark_param: cartesian

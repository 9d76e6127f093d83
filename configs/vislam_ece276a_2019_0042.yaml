# ECE 276A 2019 file of drive 2011_10_03_drive_0042 (KITTI odometry 01, first 500 frames): 500 frames, 104 features.
# Highway (22 m/s), ~4 features per frame, 62 % of the observations beyond 80 m (docs/vislam_real_drives.md).
family: vislam
experiment: vislam_ece276a_2019_0042
seed: 0
dataset:
  kind: ece276a
  path: ece276a/2019/0042.npz
  ground_truth: kitti_odometry/poses/01.txt
  # the stored cam_T_imu translation is the camera's position in IMU axes, not T_c_i's translation: read as stored
  # the camera would sit behind, left of and below the IMU; read this way it is 1.102 m forward, 0.319 m right,
  # 0.746 m up, the KITTI rig's layout (a correctness fix, docs/vislam_real_drives.md section 16; GT-free: next
  # pixels in turns 0.322 -> 0.590 px median, worse here: a highway with 149 turning observations)
  extrinsic_translation: camera_position_in_imu
  # the twist sample by the GT-free next-pixel rule of section 15.3, the same for every drive (with the corrected
  # extrinsic the sample at the interval's end fits best on every file: median 0.940 -> 0.791 px)
  # DR / EKF / iSAM2 / batch / fixed-lag 1.714 / 1.168 / 1.292 / 1.286 / 1.471 m (twist
  # start, not by the rule: 1.606 / 1.106 / 1.181 / 1.175 / 1.328; translation as stored, start: 1.640 / 1.166 / 1.221 /
  # 1.215 / 1.341; section 16)
  twist_sample: end
# the noise of the 2019/0027 config (same course year, same sensor processing)
noise:
  # nonholonomic_sigma_mps stays null (docs/vislam_real_drives.md section 18): the GT-free sigmas [0.066, 0.126] m/s
  # (RMS body y / z velocity of the clean 2019 files) cost the 2020/0027 filter 2.8 m and 2019/0020 its ordering;
  # here DR / EKF / iSAM2 / batch / fixed-lag 1.714 / 1.168 / 1.292 / 1.286 / 1.471 ->
  # 0.678 / 1.355 / 0.949 / 0.929 / 1.022 m
  # not re-measured: the estimate from this drive's residuals (slamlab noise-estimate, 0.687 px) is
  # not usable, its stereo residuals along a track have lag-1 autocorrelation 0.86 (uL; white noise ~0), so they
  # are no white-noise sigma (docs/vislam_real_drives.md section 12)
  # effective sigma for AR(1) track errors (sigma_hat * sqrt((1 + rho) / (1 - rho)), rho pooled over the uL / uR /
  # v rows at the fixed point; docs/vislam_real_drives.md section 13): sigma_hat 0.687 px, rho 0.715 -> 1.686 px;
  # here EKF 1.198 / iSAM2 1.213 / batch 1.207 / fixed-lag 1.356 m
  # (shipped 3 px: section 13's table); NOT shipped: one rule for every drive, and on 2020/0027 it puts the
  # smoother iSAM2 above the EKF (2.906 vs 2.722 m; shipped 2.777 vs 2.924)
  sigma_px: 3.0
  motion_sigma_v_mps: 0.3
  motion_sigma_w_radps: 0.002
  # one stereo measurement for the EKF, the track gate and the graphs: the 3 numbers (uL, vL, uR). vL - vR has
  # std 0.39 px here, not the 4.2 px of independent 3 px rows: the rows are one number (the EKF's former
  # 4-number model, 'both', gave 1.158 m; docs/vislam_real_drives.md section 8)
  stereo_row: left
# the per-frame track gate shared by the EKF and the graphs (this file has no repeated frames; it splits 248
# of 1755 checked observations)
tracks:
  frame_gate: true
gtsam:
  # track_error_model stays white: the AR(1) prewhitened factors (docs/vislam_real_drives.md section 19) at the
  # GT-free sigma_hat 0.687 px / rho 0.715 give iSAM2 1.293 m (white at 0.687 px: 1.749; shipped 1.292); at 3 px 1.341
  huber_k: 1.345
  # graph changes, each measured (iSAM2 / batch / fixed-lag ATE m; EKF 1.433, DR 1.640; docs/vislam_real_drives.md
  # section 5): before 1.529 / 1.520 / 1.523
  # factor gate against the current landmark estimate, as the EKF's gate   -> 1.497 / 1.520 / 1.480
  # + no per-observation depth cut (the EKF has none; it dropped 62 %)      -> 1.228 / 1.477 / 1.342
  # + batch from the iSAM2 pass                                            -> 1.228 / 1.215 / 1.342
  factor_gate_reference: estimate
  batch_init: isam2
  # iSAM2's final estimate solved to its own graph's optimum (forced relinearisation + full solve until the
  # error falls by < 1e-5 of itself): iSAM2 ATE 1.228 -> 1.221 m (docs/vislam_real_drives.md, section 11; on
  # 2020/0027 it made iSAM2 2.315 -> 2.788, so that config keeps the incremental estimate)
  isam2_final_relinearizations: 20
  relinearize_skip: 10
estimators: [dead_reckoning, visual_mapping, ekf_vislam, isam2, batch, fixed_lag]
ekf:
  landmark_param: cartesian
  # the graphs' landmark depth policy (none) for the filter too: one policy for both, so neither is handicapped.
  # With it the EKF gives 1.167 m, BELOW all three smoothers (1.228 / 1.215 / 1.341); with the EKF's default
  # 80 m limit it gave 1.433 (docs/vislam_real_drives.md, section 5). The ordering smoother <= filter does not
  # hold on this drive (pinned in tests/test_vislam_real_drive_2019_0042.py).
  max_depth_m: 1000000.0

# Microsoft 7-Scenes redkitchen, 300 contiguous real frames in TUM layout (../shared/data/7scenes_redkitchen).
# Depth in millimetres (scale 1000); colour and depth are NOT registered. SOURCE.md lines the edges of frame 0
# up by eye with the depth shifted 16 px left and 18 px down; the registration below is ESTIMATED from the
# data instead (app/rgbd/frontend/registration.py: depth principal point and depth-to-colour translation that
# minimise the photometric residual scale of 5 frame pairs; docs/rgbd_direct_alignment.md "7-Scenes"):
# VO ATE 3.26 cm with the shift, 2.29 cm with the estimate.
# Intrinsics: the depth-camera defaults 7-Scenes recommends (fx = fy = 585, cx = 320, cy = 240).
# The colour camera's own focal length from the data (app/rgbd/frontend/intrinsics_calibration.py: the f =
# fx = fy, then cx, cy, that minimise the photometric robust scale of 14 frame pairs of frames 0-149, the
# depth camera held at 585) is 528 px (principal point: the default), with the registration re-fitted there
# (depth_cx/cy 328.40/234.63, T_c_d translation (-3.9, -17.9, 0) mm). NOT used: it lowers our rotation RPE
# (0-299: 1.85 -> 1.41 deg/s) and the peer's ATE (open3d_hybrid 3.28 -> 2.30 cm) but our VO ATE gets worse
# (0-149 1.67 -> 1.74, 150-299 1.52 -> 1.95, 0-299 1.97 -> 4.46 cm; translation RPE 2.86 -> 3.88 cm/s, a
# noisier translation, not a scale bias);
# docs/rgbd_direct_alignment.md "7-Scenes: the colour focal length from the data". Why: at 528 the
# translation is over-estimated in proportion to the rotation (10-frame windows rotating >= 6 deg: length
# 1.32 x the truth, < 2 deg: 1.01), a projection-model error (radial distortion explains part of it) and
# not the registration (its depth focal re-fitted at 528: 583 px), the decode, the keyframe threshold or a
# depth scale; docs/rgbd_direct_alignment.md "7-Scenes: why the colour focal length from the data loses".
family: rgbd
experiment: rgbd_7scenes_redkitchen
dataset:
  kind: tum_rgbd
  path: 7scenes_redkitchen
  camera: custom
  fx: 585.0
  fy: 585.0
  cx: 320.0
  cy: 240.0
  depth_scale: 1000
  max_time_diff_s: 0.01
  registration:
    mode: reproject
    depth_fx: 585.0
    depth_fy: 585.0
    depth_cx: 336.37
    depth_cy: 229.90
    T_c_d: [[1, 0, 0, 0.0076], [0, 1, 0, -0.0431], [0, 0, 1, 0], [0, 0, 0, 1]]
keyframes: {max_translation_m: 0.10, max_rotation_deg: 5.0}
estimators:
  # Huber weights (2.29 -> 2.17 cm) and a new keyframe also aligned against the 3 keyframes before its
  # predecessor (windowed refinement; with Student-t 2.29 -> 2.11 cm, with Huber 2.06 cm)
  # keyframes by rotation only (3 deg; the translation threshold out of reach, the overlap test still
  # applies), chosen on frames 0-149 among rotation-only 2/3/4/5 deg (1.685/1.672/1.775/1.854 cm; the
  # experiment's 0.10 m / 5 deg 1.790 cm), then confirmed on the held-out frames 150-299 (1.616 -> 1.520 cm)
  # and on 0-299 (2.059 -> 1.993 cm); docs/rgbd_direct_alignment.md "7-Scenes: held-out tuning". Set on our
  # estimators only: the peer keeps the experiment's keyframes (its own better setting, same doc section)
  # The alignment's default pixel selection (pixel_fraction 0.5 on 2 levels, information_scale 1/43.5) applies:
  # ATE 0-299 1.969 cm on every pixel -> 1.985 cm, alignment CPU per frame 13.8 -> 7.4 ms
  # (docs/rgbd_performance.md "Pixel selection"; docs/rgbd_covariance.md "Recalibration with the pixel selection")
  # tracking.vignetting stays off: the colour camera's vignetting estimated from frames 0-149
  # (app/rgbd/frontend/vignetting.py, first-pass poses, no ground truth) is 1-3 % at the corners; divided out
  # (the tuning split's best, v1 = -0.028): 0-149 1.635 -> 1.613, held-out 150-299 1.473 -> 1.508, 0-299
  # 1.985 -> 2.018 cm, and the held-out pairs' photometric cost rises 0.01922 -> 0.01974;
  # docs/rgbd_direct_alignment.md "7-Scenes: the colour camera's vignetting from the data"
  # alignment.radial_weight stays off: the converged residuals' robust scale rises towards the border (frames
  # 0-149, level 1: 1.42x the centre at the corners, s(r) = 1 + 0.169 r^2 fitted, no ground truth), but
  # weighting by it is worse on the tuning split (1.635 -> 1.646 cm; every strength tried worse) and on the
  # held-out 150-299 (1.473 -> 1.486); 0-299 1.985 -> 1.903 cm alone; docs/rgbd_direct_alignment.md
  # "7-Scenes: the photometric residual's scale by image radius"
  # alignment.reference_edge_*: reference pixels next to a depth discontinuity (a 3x3 neighbour without
  # depth or off by > 3 %, dilated by 2 px) are not aligned on the 2 finest levels: the registration is
  # approximate, so such a pixel may carry the other surface's depth (the occlusion gate tests the target
  # side only). Chosen on frames 0-149 among 3/5/10 % x 0/1/2 px (0.03, 2 px: 1.635 -> 1.399 cm), held out
  # 150-299 1.473 -> 1.450, 0-299 1.985 -> 1.808 cm; docs/rgbd_direct_alignment.md "7-Scenes: a
  # reference-side depth-edge mask". Chosen with the window and keyframes below: on a plain Huber tracker
  # (no window, 0.10 m / 5 deg keyframes) it is worse, 2.119 -> 2.342 cm (docs/rgbd_performance.md)
  - kind: direct_vo
    name: direct_vo
    alignment: &align {robust: huber, reference_edge_rel_tol: 0.03, reference_edge_dilation_px: 2, reference_edge_levels: 2}
    tracking: &track {window_keyframes: 3}
    keyframes: &kf {max_translation_m: 100.0, max_rotation_deg: 3.0}
  # tracking.model_error is the default 'window': without the reference depth-edge mask the model-error term
  # estimated from the window's redundant alignments was 0 here (they disagreed with the odometry chain by
  # chi2 0.62 for 6 under the edges' own covariances), so NEES and closures were those of 'none';
  # docs/rgbd_covariance.md sec. 4 (NEES 125 on every pixel; 115.9, median 96.3, 57 disagreements, 0 of 26
  # closures with the default selection). With the mask: sigma_t 3.16 mm, sigma_r 0.125 deg from 59
  # disagreements, keyframe NEES 38.0 (median 28.9), 0 of 26 closures (docs/rgbd_direct_alignment.md
  # "7-Scenes: a reference-side depth-edge mask")
  # keyframe pose graph with automatic loop closure on the same frontend; keyframe marginals -> NEES. Its
  # odometry edges are the refined keyframe poses (odometry_measurement: keyframe_poses, the default), so
  # without a closure it keeps the window's gain (2.17 -> 2.06 cm); frames 0-299 contain no true loop
  - kind: pose_graph_gn
    name: pg_gn_auto
    alignment: *align
    tracking: *track
    keyframes: *kf
    loop_closure: {mode: auto}
    pgo: {marginals: true}
  # the Open3D peer on each depth input, so that we compare against its better one: the dataset's estimated
  # registration (above) and SOURCE.md's hand-set shift (depth_registration: its own registration of the
  # raw depth; on 2026-12-17 it was 3.28 cm on the first and 2.68 cm on the second)
  - {kind: open3d_rgbd_odometry, name: open3d_hybrid, backend: legacy, term: hybrid}
  - kind: open3d_rgbd_odometry
    name: open3d_hybrid_shift
    backend: legacy
    term: hybrid
    depth_registration: {mode: shift, shift_px: [-16, 18]}

"""Direct image alignment: a known synthetic SE(3) warp, the real fr1/xyz exercise pair, failure modes,
the information matrix and its GTSAM form, and the ``slamlab align`` command."""
import json

import numpy as np
import pytest
from _rgbd_synth import K_FR1, pose, render
from conftest import data_root_path, require_data

from app.rgbd.frontend.alignment import (
    DirectAlignmentConfig,
    align,
    gtsam_between_factor,
    information_vw_to_wv,
)
from app.rgbd.frontend.pyramid import build_pyramid
from factors.se3 import exp_se3, inv_se3, log_se3, project_se3

FR1 = data_root_path() / "tum_rgbd" / "rgbd_dataset_freiburg1_xyz"
REF = ("rgb/1305031102.275326.png", "depth/1305031102.262886.png")
TGT = ("rgb/1305031102.175304.png", "depth/1305031102.160407.png")
# the exercise's expected twist (SOURCE.md); 0.003 per component, far below the components that a sign, order
# or frame error would change (up to 0.037)
XI_EXPECTED = np.array([-0.0018, 0.0065, 0.0369, -0.0287, -0.0184, -0.0004])

# Synthetic pair: 640x480, 5 cm / 2.5 deg apart, image noise 0.01 (8-bit). Robust estimates land within
# ~0.3 mm / 0.01 deg (interpolation and occlusion edges, not noise, dominate); 1 mm / 0.05 deg leaves
# margin and still catches a wrong Jacobian sign or intrinsics convention (errors of centimetres).
T_W_REF = pose([0.1, -0.2, 0.0], [0.05, -0.1, 0.02])
T_REF_TGT = pose([0.03, -0.02, 0.04], [0.02, 0.03, -0.015])
TRANS_TOL_M = 1e-3
ROT_TOL_DEG = 0.05
IMAGE_NOISE_SIGMA = 0.01
# valid_fraction = the share of reference pixels whose warp lands in the target image: the same count from the
# true pose and the rendered depth (one pixel of border for the bilinear look-up) agrees to 0.0012 (measured at
# levels 0 and 1); the occlusion gate drops a few more pixels at box edges
VALID_FRACTION_TOL = 0.005
# robust_scale is the scale of the photometric residual: per-image noise sigma / 2^level after block averaging,
# times sqrt(1 + 4/9) for two images of which the target is bilinearly interpolated (mean sum of squared weights
# 4/9). Measured ratios to that model: Student-t 1.07 (level 1) and 0.87 (level 0), Huber 1.21.
ROBUST_SCALE_RATIO_BAND = (0.75, 1.35)
MIN_FIGURE_PIXEL_STD = 10.0  # grey-level std of a blank or single-colour PNG is ~0


def _errors(T_est, T_true):
    E = log_se3(T_est @ inv_se3(T_true))
    return np.linalg.norm(inv_se3(T_true)[:3, :3] @ (T_est[:3, 3] - T_true[:3, 3])), np.degrees(np.linalg.norm(E[3:]))


@pytest.fixture(scope="module")
def synthetic_pair():
    T_w_tgt = T_W_REF @ T_REF_TGT
    gr, zr = render(T_W_REF, noise_sigma=IMAGE_NOISE_SIGMA, noise_seed=1)
    gt, zt = render(T_w_tgt, noise_sigma=IMAGE_NOISE_SIGMA, noise_seed=2)
    return (gr, zr), (gt, zt), inv_se3(T_w_tgt) @ T_W_REF


def _pyr(frame, K=K_FR1):
    return build_pyramid(frame[0], frame[1], K, 5)


def _overlap_fraction(level, T_t_r, border_px=1):
    """Share of the pixels of pyramid ``level`` with depth whose true warp lands inside the target image."""
    h, w = level.shape
    K = level.K
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    z = level.depth.reshape(-1)
    P = np.stack([(u.reshape(-1) - K[0, 2]) / K[0, 0] * z, (v.reshape(-1) - K[1, 2]) / K[1, 1] * z, z], axis=1)
    Q = P @ T_t_r[:3, :3].T + T_t_r[:3, 3]
    uu, vv = K[0, 0] * Q[:, 0] / Q[:, 2] + K[0, 2], K[1, 1] * Q[:, 1] / Q[:, 2] + K[1, 2]
    inside = (z > 0) & (Q[:, 2] > 0) & (uu >= border_px) & (uu <= w - 1 - border_px) \
        & (vv >= border_px) & (vv <= h - 1 - border_px)
    return inside.mean()


@pytest.mark.parametrize("kw", [
    {},
    {"robust": "huber"},
    {"solver": "levenberg_marquardt"},
    {"depth_term": True},
    {"finest_level": 0, "coarsest_level": 3},
])
def test_recovers_known_synthetic_warp(synthetic_pair, kw):
    ref, tgt, T_true = synthetic_pair
    cfg = DirectAlignmentConfig(**kw)
    ref_pyr = _pyr(ref)
    res = align(ref_pyr, _pyr(tgt), cfg)
    assert res.success, res.reason
    dt, dr = _errors(res.T_t_r, T_true)
    assert dt < TRANS_TOL_M and dr < ROT_TOL_DEG, (dt, dr)
    np.testing.assert_allclose(exp_se3(res.xi), res.T_t_r, atol=1e-12)
    assert set(res.iterations) == set(range(cfg.finest_level, cfg.coarsest_level + 1))  # every level ran
    finest = ref_pyr[cfg.finest_level]
    assert res.valid_fraction == pytest.approx(_overlap_fraction(finest, T_true), abs=VALID_FRACTION_TOL)
    noise_scale = IMAGE_NOISE_SIGMA / 2 ** cfg.finest_level * np.sqrt(1 + 4 / 9)
    lo, hi = ROBUST_SCALE_RATIO_BAND
    assert lo < res.robust_scale / noise_scale < hi, res.robust_scale


def test_least_squares_is_biased_by_occlusions_robust_is_not(synthetic_pair):
    # a foreign 160x160 patch pasted into the target (an object that is not in the reference)
    ref, (gt, zt), T_true = synthetic_pair
    gt = gt.copy()
    gt[100:260, 300:460] = np.random.default_rng(5).random((160, 160)).astype(np.float32)
    err = {}
    for robust in ("none", "student_t", "huber"):
        res = align(_pyr(ref), _pyr((gt, zt)), DirectAlignmentConfig(robust=robust))
        err[robust] = _errors(res.T_t_r, T_true)
    assert err["student_t"][0] < TRANS_TOL_M and err["huber"][0] < 2 * TRANS_TOL_M
    assert err["none"][0] > 2 * err["student_t"][0]


def test_initial_guess_is_used(synthetic_pair):
    ref, tgt, T_true = synthetic_pair
    cfg = DirectAlignmentConfig(coarsest_level=1)  # one level only: needs a good start
    res = align(_pyr(ref), _pyr(tgt), cfg, T_init=exp_se3(np.full(6, 1e-3)) @ T_true)
    assert res.success and _errors(res.T_t_r, T_true)[0] < TRANS_TOL_M
    assert set(res.iterations) == {1}


def test_no_depth_and_no_overlap_fail_cleanly(synthetic_pair):
    (gr, zr), tgt, T_true = synthetic_pair
    res = align(_pyr((gr, np.zeros_like(zr))), _pyr(tgt))
    assert not res.success and "too few" in res.reason
    assert np.all(res.information == 0) and np.allclose(res.T_t_r, np.eye(4))
    few = np.zeros_like(zr)
    few[200:210, 300:310] = 2.0  # 100 pixels with depth
    assert not align(_pyr((gr, few)), _pyr(tgt)).success
    far = np.eye(4)
    far[0, 3] = 20.0  # everything warps out of the image
    res = align(_pyr((gr, zr)), _pyr(tgt), T_init=far)
    assert not res.success and res.valid_fraction == 0.0
    with pytest.raises(ValueError):
        align(_pyr((gr, zr)), _pyr(tgt), DirectAlignmentConfig(finest_level=1), T_init=np.full((4, 4), np.nan))


def test_unrelated_images_are_not_a_success(synthetic_pair):
    # a target that shows something else (the reference upside down): the optimiser ends somewhere, but
    # the residuals stay as large as the intensity spread, which the success check catches
    ref, (gt, zt), _ = synthetic_pair
    res = align(_pyr(ref), _pyr((np.ascontiguousarray(ref[0][::-1]), np.ascontiguousarray(ref[1][::-1]))))
    assert not res.success and "no photometric fit" in res.reason
    assert res.relative_residual_scale > 0.5 and np.all(res.information == 0)
    good = align(_pyr(ref), _pyr((gt, zt)))
    assert good.success and good.relative_residual_scale < 0.2


INFO_DRAWS = 4  # fresh image noise on the same pair
# chi^2 = e^T I e of the pose error averages 6 (6 dof) for a consistent information. Interpolation and edge
# effects make the raw information optimistic: measured mean 15.6 over these 4 draws (14.6 over 12). The window
# is a factor 2 around the measured value: it catches a sigma / variance mix-up (~100x) or a lost robust weight.
CHI2_MEAN_MEASURED = 15.6
CHI2_WINDOW_FACTOR = 2.0
# these tests are about the raw normal-equation information of every pixel (the figures above; the calibrated
# default is tested in tests/test_alignment_covariance.py, the default pixel selection in
# tests/test_pixel_selection.py)
RAW_INFORMATION = DirectAlignmentConfig(information_model="raw", information_scale=1.0, pixel_fraction=1.0)


@pytest.fixture(scope="module")
def information_draws(synthetic_pair):
    ref, tgt, T_true = synthetic_pair
    rng = np.random.default_rng(0)
    chi2, res = [], None
    for _ in range(INFO_DRAWS):
        a = (np.clip(ref[0] + rng.normal(0, IMAGE_NOISE_SIGMA, ref[0].shape), 0, 1).astype(np.float32), ref[1])
        b = (np.clip(tgt[0] + rng.normal(0, IMAGE_NOISE_SIGMA, tgt[0].shape), 0, 1).astype(np.float32), tgt[1])
        res = align(_pyr(a), _pyr(b), RAW_INFORMATION)
        e = log_se3(res.T_t_r @ inv_se3(T_true))  # left error, the information's tangent
        chi2.append(e @ res.information @ e)
    return np.array(chi2), res


def test_information_matrix_scale(information_draws):
    chi2, res = information_draws
    info = res.information
    np.testing.assert_allclose(info, info.T, rtol=1e-10, atol=1e-6 * np.abs(info).max())
    assert np.linalg.eigvalsh(info).min() > 0  # every direction observed (J^T W J is only semi-definite)
    lo, hi = CHI2_MEAN_MEASURED / CHI2_WINDOW_FACTOR, CHI2_MEAN_MEASURED * CHI2_WINDOW_FACTOR
    assert lo < chi2.mean() < hi, chi2


@pytest.mark.xfail(strict=True, reason=f"raw information optimistic: mean chi^2 measured {CHI2_MEAN_MEASURED} "
                                       "over 4 draws vs 6 (95 % band 3.1 .. 9.9); the default calibrated "
                                       "information is tested in tests/test_alignment_covariance.py")
def test_information_matrix_is_consistent(information_draws):
    from scipy import stats

    chi2, _ = information_draws
    lo, hi = stats.chi2.ppf([0.025, 0.975], 6 * len(chi2)) / len(chi2)
    assert lo < chi2.mean() < hi, chi2


def test_information_gtsam_form(information_draws):
    _, res = information_draws
    info = res.information
    # GTSAM ordering [w; v] and the ready-made BetweenFactorPose3 between T_w_ref and T_w_target
    perm = [3, 4, 5, 0, 1, 2]
    np.testing.assert_allclose(res.information_gtsam, info[np.ix_(perm, perm)])
    np.testing.assert_allclose(information_vw_to_wv(res.information_gtsam), info)
    import gtsam

    f = gtsam_between_factor(res, 0, 1)
    v = gtsam.Values()
    v.insert(0, gtsam.Pose3())
    v.insert(1, gtsam.Pose3(res.T_r_t))
    assert f.error(v) < 1e-9
    # a small right perturbation xi = [w; v] of the target pose costs 0.5 xi^T I_gtsam xi
    xi = np.array([1e-4, -2e-4, 5e-5, 3e-4, 1e-4, -2e-4])
    v.update(1, gtsam.Pose3(res.T_r_t).retract(xi))
    assert f.error(v) == pytest.approx(0.5 * xi @ res.information_gtsam @ xi, rel=1e-3)


def test_project_se3_restores_rotation():
    T = exp_se3(np.array([0.1, -0.2, 0.3, 0.4, -0.5, 0.6]))
    bad = T.copy()
    bad[:3, :3] *= 1.0 + 1e-6
    P = project_se3(bad)
    np.testing.assert_allclose(P[:3, :3] @ P[:3, :3].T, np.eye(3), atol=1e-14)
    np.testing.assert_allclose(P, T, atol=1e-5)


# ------------------------------------------------------------------------------ the real exercise pair


def _fr1():
    for name in (*REF, *TGT, "groundtruth.txt"):
        require_data(FR1 / name, "fr1/xyz exercise pair")
    return FR1


def _read(root, names):
    from app.rgbd.tum import read_color, read_depth_raw, rgb_to_gray

    return rgb_to_gray(read_color(root / names[0])), read_depth_raw(root / names[1]).astype(np.float32) / 5000.0


def _gt_relative(root):
    """inv(T_w_target) T_w_ref from the interpolated ground truth at the rgb stamps."""
    from app.rgbd.tum import interpolate_poses, read_tum_trajectory

    traj = read_tum_trajectory(root / "groundtruth.txt")
    (T_ref, T_tgt), ok = interpolate_poses(traj, np.array([1305031102.275326, 1305031102.175304]))
    assert ok.all()
    return inv_se3(T_tgt) @ T_ref


@pytest.mark.parametrize("kw", [{}, {"robust": "huber"}, {"finest_level": 0}])
def test_fr1_xyz_exercise_pair(kw):
    root = _fr1()
    from app.rgbd.tum import CAMERAS

    K = CAMERAS["fr1"].K
    res = align(_pyr(_read(root, REF), K), _pyr(_read(root, TGT), K), DirectAlignmentConfig(**kw))
    assert res.success, res.reason
    assert np.abs(res.xi - XI_EXPECTED).max() < 0.003, res.xi
    dt, dr = _errors(res.T_t_r, _gt_relative(root))
    assert dt < 0.01 and dr < 1.0, (dt, dr)


def test_align_cli_writes_json(tmp_path):
    root = _fr1()
    from typer.testing import CliRunner

    from app.cli import make_app

    out = tmp_path / "res" / "result.json"
    args = ["align", "--ref-rgb", str(root / REF[0]), "--ref-depth", str(root / REF[1]),
            "--target-rgb", str(root / TGT[0]), "--target-depth", str(root / TGT[1]),
            "--camera", "517.3,516.5,318.6,255.3", "--out", str(out)]
    r = CliRunner().invoke(make_app(), args)
    assert r.exit_code == 0, r.output
    assert "xi = [v; w]" in r.output
    d = json.loads(out.read_text())
    assert set(d) >= {"xi", "T", "information", "iterations", "success"}
    assert d["success"] is True
    assert np.abs(np.array(d["xi"]) - XI_EXPECTED).max() < 0.003
    np.testing.assert_allclose(np.array(d["T"]), exp_se3(np.array(d["xi"])), atol=1e-9)
    assert np.array(d["information"]).shape == (6, 6)
    # a bad camera is a user error (exit code 2 through main)
    from app.cli import main

    assert main(args[:-4] + ["--camera", "fr9"]) == 2


def test_pyramid_cli_writes_figure(tmp_path):
    root = _fr1()
    from typer.testing import CliRunner

    from app.cli import make_app

    out = tmp_path / "pyr.png"
    r = CliRunner().invoke(make_app(), ["pyramid", "--rgb", str(root / REF[0]), "--depth", str(root / REF[1]),
                                        "--camera", "fr1", "--out", str(out)])
    assert r.exit_code == 0, r.output
    assert "640x480, 320x240, 160x120, 80x60, 40x30" in r.output
    from PIL import Image

    img = Image.open(out)
    # one 3 x 5 in column of panels (grey over depth) per level, 5 levels, at 110 dpi
    assert img.size == (3 * 5 * 110, 5 * 110)
    assert float(np.asarray(img.convert("L"), dtype=float).std()) > MIN_FIGURE_PIXEL_STD  # not a blank canvas


# The real fr2/desk frames are ~1.2 s apart (22-26 cm, 7.5-8.5 deg of motion): a large-motion check of the
# default coarse-to-fine alignment from identity. Measured 1.13 cm / 0.53 deg (0->1) and 0.80 cm / 0.81 deg
# (1->2); with the occlusion gate on every level 0->1 ended 15 cm off and 1->2 failed. 2 cm / 1.5 deg is the
# bound (well above the ~1 cm the successful variants reach, far below the failure modes).
FR2_LARGE_MOTION_TOL_M, FR2_LARGE_MOTION_TOL_DEG = 0.02, 1.5


@pytest.mark.parametrize("pair", [(0, 1), (1, 2)])
def test_fr2_desk_large_motion_pairs_converge(pair):
    from app.rgbd.tum import CAMERAS, interpolate_poses, read_file_list, read_tum_trajectory

    root = FR1.parent / "rgbd_dataset_freiburg2_desk"
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):
        require_data(root / name, "fr2/desk sequence")
    rgb_t, rgb_n = read_file_list(root / "rgb.txt")
    _, dep_n = read_file_list(root / "depth.txt")
    K = CAMERAS["fr2"].K
    a, b = pair
    T_gt, ok = interpolate_poses(read_tum_trajectory(root / "groundtruth.txt"), rgb_t)
    assert ok.all()
    res = align(_pyr(_read(root, (f"{rgb_n[a]}", f"{dep_n[a]}")), K),
                _pyr(_read(root, (f"{rgb_n[b]}", f"{dep_n[b]}")), K), DirectAlignmentConfig())
    assert res.success, res.reason
    dt, dr = _errors(res.T_t_r, inv_se3(T_gt[b]) @ T_gt[a])
    assert dt < FR2_LARGE_MOTION_TOL_M and dr < FR2_LARGE_MOTION_TOL_DEG, (dt, dr)


# ------------------------------------------------------------ tracker: windowed refinement, entropy keyframes

def _short_sequence(n=20):
    from app.rgbd.frontend.pyramid import scale_intrinsics

    K = scale_intrinsics(K_FR1)
    gts, frames = [], []
    for i in range(n):
        s = i / 40.0
        T = pose([0.4 * s - 0.2, -0.1 * np.sin(3 * s), 0.5 * s], [0.05 * np.sin(2 * s), 0.3 * s - 0.15, 0.02 * s])
        g, z = render(T, K, 320, 240, noise_sigma=IMAGE_NOISE_SIGMA, noise_seed=i)
        gts.append(T)
        frames.append((i / 30.0, g, z))
    return K, frames, np.asarray(gts)


# 20 frames, ~1.6 cm / 0.5 deg apart: the end-point errors of the plain VO are ~1 mm; the refinement must not
# break the chain (a wrong frame or composition in it moves the end by centimetres)
WINDOW_END_TOL_M = 3e-3


def test_window_refinement_and_entropy_keyframes_run_and_track():
    from app.rgbd.frontend.keyframe_policy import KeyframePolicyConfig
    from app.rgbd.frontend.tracker import TrackingConfig, Tracker

    K, frames, gts = _short_sequence()
    acfg = DirectAlignmentConfig(levels=4, finest_level=0, coarsest_level=2)
    dense = KeyframePolicyConfig(max_translation_m=0.03, max_rotation_deg=2.0)
    sparse = KeyframePolicyConfig(max_translation_m=0.5, max_rotation_deg=20.0)  # thresholds never reached
    out = {}
    for name, policy, tcfg in (("plain", dense, TrackingConfig()),
                               ("window", dense, TrackingConfig(window_keyframes=2)),
                               ("sparse", sparse, TrackingConfig()),
                               ("entropy", sparse, TrackingConfig(keyframe_entropy_ratio=0.98))):
        tr = Tracker(K, acfg, policy, tcfg)
        for f in frames:
            tr.step(*f)
        vo = tr.result()
        rel_est = inv_se3(vo.T_w_c[0]) @ vo.T_w_c[-1]
        rel_gt = inv_se3(gts[0]) @ gts[-1]
        out[name] = (np.linalg.norm((inv_se3(rel_gt) @ rel_est)[:3, 3]), len(vo.keyframes), tr.window_edges)
    assert out["plain"][2] == 0 and out["window"][2] > 0  # the extra alignments ran (and were accepted)
    assert out["window"][0] < WINDOW_END_TOL_M, out
    # with thresholds that are never reached, the entropy ratio makes keyframes of its own
    assert out["entropy"][1] > out["sparse"][1], out
    assert out["entropy"][0] < WINDOW_END_TOL_M, out

"""Photometric residual scale by image radius (app/rgbd/frontend/radial_weights.py, alignment.radial_weight):
the profile estimator recovers an injected radius-dependent noise and is ~flat on exact renders; 'off' runs
the alignment's unweighted kernels (identical results); the weighted kernel's cost, gradient and block
scores agree; and down-weighting the border moves the pose towards the truth when the border carries a
projection-model error (a radially distorted target image)."""
from __future__ import annotations

import numpy as np
import pytest
from _rgbd_synth import K_FR1, pose, render
from pydantic import ValidationError
from scipy.ndimage import map_coordinates

from app.rgbd.frontend.alignment import DirectAlignmentConfig, _LevelProblem, align, photometric_residuals_by_radius
from app.rgbd.frontend.pyramid import build_pyramid
from app.rgbd.frontend.radial_weights import (RadialWeightConfig, fit_profile, normalised_radius, relative_scale,
                                              residual_scale_profile)
from factors import photometric as ph
from factors.se3 import exp_se3, inv_se3, log_se3

ALIGN = DirectAlignmentConfig(robust="huber")
# injected s(r) = 1 + 0.6 r^2 - 0.2 r^4 (1.4 at the corners), Gaussian residuals of 0.02 at the centre
S_TRUE = (0.6, -0.2)
SIGMA0 = 0.02
N_SYNTH = 1_000_000
# measured over seeds 7-14: the 2-coefficient fit of 10^6 residuals differs from the injected s by at most
# 0.011 on r in [0, 1] (0.002-0.011; c1 and c2 trade off, the corner bin holds ~2 % of the pixels), s0 by
# at most 0.7 %, a homoscedastic sample's c1 is within 0.006 of 0; 0.025 is over twice the worst
PROFILE_TOL = 0.025
# exact renders of the textured room (no lens error), 4 pairs, level 1: the 1-coefficient fit is c1 = -0.027
# (measured; the 7-Scenes first pass gives +0.17 at level 1 and +0.39 at level 2); |c1| < 0.1 is "flat".
# The room's texture and depth structure fill the image evenly; the rendered fr2/desk does not and its
# profile falls towards the border (c1 = -0.32, docs/rgbd_direct_alignment.md), so it is not used here
FLAT_C1_TOL = 0.1
# pans and tilts of 5-6 deg with a few cm of translation (those of tests/test_rgbd_vignetting.py)
MOTIONS = (
    ((0.01, 0.0, 0.02), (0.0, 0.10, 0.0)),
    ((0.0, 0.01, 0.0), (0.08, 0.0, 0.0)),
    ((-0.02, 0.0, 0.01), (0.0, -0.10, 0.02)),
    ((0.0, -0.01, 0.02), (-0.08, 0.06, 0.0)),
)
# radial distortion of the target image, x_d = x (1 + K1_DISTORTION |x|^2) on normalised coordinates (|x| ~
# 0.78 at the corners: 1.8 % there, ~9 px): a projection-model error largest at the border
K1_DISTORTION = 0.03
STRONG_WEIGHT = [2.0]  # s(1) = 3: corner residuals count 1/9
# measured translation error of the distorted pairs, off -> STRONG_WEIGHT: 0.0190 -> 0.0179 m and 0.0212 ->
# 0.0193 m (-6 %, -9 %); at least 3 % less is required
MIN_GAIN = 0.03
# the weighted kernel with every 1 / s = 1 and the unweighted one: same sums, other rounding (fastmath)
SAME_SUM_RTOL = 1e-10
SAME_POSE_TOL = 1e-9  # the same alignment through either kernel (m and rad)
# the fused kernel's sums against the same sums in numpy: summation order and fastmath rounding only
WEIGHTED_RTOL = 1e-9


def _distort(img: np.ndarray, k1: float) -> np.ndarray:
    """The image a camera with radial distortion k1 sees (principal point and focal of K_FR1)."""
    h, w = img.shape
    cx, cy, f = K_FR1[0, 2], K_FR1[1, 2], K_FR1[0, 0]
    v, u = np.mgrid[0:h, 0:w].astype(float)
    x, y = (u - cx) / f, (v - cy) / f
    s = 1.0 + k1 * (x * x + y * y)
    return map_coordinates(img, [cy + f * y * s, cx + f * x * s], order=1, mode="nearest").astype(np.float32)


@pytest.fixture(scope="module")
def pairs():
    """(reference pyramid, target grey, target depth, T_t_r true) of the motions, 8-bit noise, 640x480."""
    out = []
    for k, (t, r) in enumerate(MOTIONS):
        T0 = pose((0.1 * k - 0.15, 0.05 * k, 0.2), (0.0, 0.3 * k - 0.45, 0.0))
        T_rel = pose(t, r)
        (g0, d0), (g1, d1) = [render(T, K_FR1, noise_sigma=2.0 / 255.0, noise_seed=2 * k + n)
                              for n, T in enumerate((T0, T0 @ T_rel))]
        out.append((build_pyramid(g0, d0, K_FR1), g1, d1, inv_se3(T_rel)))
    return out


def test_profile_recovers_injected_radial_noise():
    rng = np.random.default_rng(7)
    u = rng.uniform(0, 640, N_SYNTH)
    v = rng.uniform(0, 480, N_SYNTH)
    r = normalised_radius(u, v, 320.0, 240.0, (480, 640))
    e = rng.normal(0.0, 1.0, N_SYNTH) * SIGMA0 * relative_scale(r, S_TRUE)
    prof = residual_scale_profile(r, e)
    s0, c = fit_profile(prof, 2)
    grid = np.linspace(0.0, 1.0, 101)
    assert abs(s0 - SIGMA0) < PROFILE_TOL * SIGMA0
    assert np.max(np.abs(relative_scale(grid, c) - relative_scale(grid, S_TRUE))) < PROFILE_TOL
    # a homoscedastic sample: flat
    _, c_flat = fit_profile(residual_scale_profile(r, rng.normal(0.0, SIGMA0, N_SYNTH)), 1)
    assert abs(c_flat[0]) < PROFILE_TOL


def test_profile_flat_on_renders(pairs):
    rad, res = [], []
    for ref, g1, d1, _ in pairs:
        tgt = build_pyramid(g1, d1, K_FR1)
        a = align(ref, tgt, ALIGN)
        assert a.success
        rr, e = photometric_residuals_by_radius(ref, tgt, a.T_t_r, ALIGN, 1)
        assert rr.shape == e.shape and rr.max() <= np.sqrt(2.0)
        rad.append(rr)
        res.append(e / np.median(np.abs(e)))  # each pair's own scale
    prof = residual_scale_profile(np.concatenate(rad), np.concatenate(res))
    _, c = fit_profile(prof, 1)
    assert abs(c[0]) < FLAT_C1_TOL


def test_config_validation():
    with pytest.raises(ValidationError, match="needs coefficients"):
        RadialWeightConfig(mode="profile", coefficients=[])
    with pytest.raises(ValidationError, match="s\\(r\\)"):
        RadialWeightConfig(mode="profile", coefficients=[-0.6])  # s(sqrt 2) = -0.2
    with pytest.raises(ValidationError, match="at most 3"):
        RadialWeightConfig(mode="profile", coefficients=[0.1, 0.0, 0.0, 0.0])
    with pytest.raises(ValidationError):
        DirectAlignmentConfig(radial_weight={"mode": "radius"})


def test_off_is_the_unweighted_alignment(pairs):
    ref, g1, d1, T_true = pairs[0]
    tgt = build_pyramid(g1, d1, K_FR1)
    T0 = exp_se3(np.array([0.01, -0.005, 0.0, 0.0, 0.02, 0.0])) @ T_true
    base = align(ref, tgt, ALIGN, T0)
    # 'off' ignores coefficients: the unweighted kernels run, the results are identical
    off = align(ref, tgt, ALIGN.model_copy(update={"radial_weight": RadialWeightConfig(coefficients=[1.0])}), T0)
    assert np.array_equal(base.T_t_r, off.T_t_r)
    assert np.array_equal(base.information, off.information)
    assert _LevelProblem(ref[1], tgt[1], ALIGN, 0.0).inv_s is None
    # s = 1 through the weighted kernels: the same alignment up to rounding
    one = align(ref, tgt, ALIGN.model_copy(update={"radial_weight": RadialWeightConfig(mode="profile",
                                                                                     coefficients=[0.0])}), T0)
    assert np.max(np.abs(log_se3(one.T_t_r @ inv_se3(base.T_t_r)))) < SAME_POSE_TOL
    np.testing.assert_allclose(one.information, base.information, rtol=1e-6)


def _level(pairs, cfg):
    ref, g1, d1, T_true = pairs[1]
    tgt = build_pyramid(g1, d1, K_FR1)
    return _LevelProblem(ref[1], tgt[1], cfg, 0.0), exp_se3(np.full(6, 1e-3)) @ T_true


def test_scaled_kernel_unit_weights_equals_plain(pairs):
    lp, T = _level(pairs, ALIGN)
    fx, fy, cx, cy = lp.intr
    args = (fx, fy, cx, cy, lp.tp, lp.depth, lp.dzx, lp.dzy, False, lp.kind, lp.param, 0.03, 1.0, 0.01,
            lp.nchunks, 0.0)
    H, g, sw, _, n, _ = ph.warp_accumulate(lp.pts, lp.inten, T, *args)
    Hs, gs, sws, _, ns, _ = ph.warp_accumulate_scaled(lp.pts, lp.inten, np.ones(lp.pts.shape[0]), T, *args)
    assert n == ns and n > 1000
    np.testing.assert_allclose(Hs, H, rtol=SAME_SUM_RTOL, atol=SAME_SUM_RTOL * np.abs(H).max())
    np.testing.assert_allclose(gs, g, rtol=SAME_SUM_RTOL, atol=SAME_SUM_RTOL * np.abs(g).max())
    assert sws == pytest.approx(sw, rel=SAME_SUM_RTOL)


def test_scaled_kernel_weights_and_block_scores(pairs):
    """With 1/s(r) per pixel the fused kernel's H, g and weighted sum are those of the stored residuals
    weighted in numpy (Huber weight of r / (sigma s), times 1 / (sigma s)^2), and the information's block
    scores sum to the same g."""
    cfg = DirectAlignmentConfig(robust="huber", radial_weight={"mode": "profile", "coefficients": [1.5]})
    lp, T = _level(pairs, cfg)
    assert lp.inv_s is not None and lp.inv_s.min() < 0.5  # the corners weigh < 1/4
    fx, fy, cx, cy = lp.intr
    sigma, k_huber = 0.03, 1.345
    H, g, sw, _, n, _ = ph.warp_accumulate_scaled(
        lp.pts, lp.inten, lp.inv_s, T, fx, fy, cx, cy, lp.tp, lp.depth, lp.dzx, lp.dzy, False, ph.ROBUST_HUBER,
        k_huber, sigma, 1.0, 0.01, lp.nchunks, 0.0)
    r, J, rd, Jd, zw, flags, count = lp.residuals(T)
    m = (flags & ph.FLAG_PHOTO) > 0
    assert n == count == int(m.sum())
    x = np.abs(r[m] * lp.inv_s[m] / sigma)
    w_huber = np.where(x <= k_huber, 1.0, k_huber / np.maximum(x, 1e-300))
    ws = w_huber * lp.inv_s[m] ** 2 / sigma ** 2
    Jm = J[m]
    H_np = (Jm * ws[:, None]).T @ Jm
    g_np = Jm.T @ (ws * r[m])
    np.testing.assert_allclose(H, H_np, rtol=WEIGHTED_RTOL, atol=WEIGHTED_RTOL * np.abs(H_np).max())
    np.testing.assert_allclose(g, g_np, rtol=WEIGHTED_RTOL, atol=WEIGHTED_RTOL * np.abs(g_np).max())
    assert sw == pytest.approx(float(np.sum(ws * sigma ** 2 * r[m] ** 2)), rel=WEIGHTED_RTOL)
    rfx, rfy, rcx, rcy = lp.ref_intr
    G, _ = ph.block_scores_scaled(lp.pts, lp.inv_s, r, J, rd, Jd, zw, flags, rfx, rfy, rcx, rcy, 8.0, 40, 30,
                                  ph.ROBUST_HUBER, k_huber, sigma, 1.0, 0.01)
    np.testing.assert_allclose(G.sum(axis=0), g, rtol=WEIGHTED_RTOL, atol=WEIGHTED_RTOL * np.abs(g).max())


def test_border_weight_reduces_distortion_bias(pairs):
    weighted = ALIGN.model_copy(update={"radial_weight": RadialWeightConfig(mode="profile",
                                                                          coefficients=STRONG_WEIGHT)})
    for ref, g1, d1, T_true in pairs[:2]:
        tgt = build_pyramid(_distort(g1, K1_DISTORTION), d1, K_FR1)
        err = []
        for cfg in (ALIGN, weighted):
            a = align(ref, tgt, cfg)
            assert a.success
            err.append(float(np.linalg.norm(log_se3(a.T_t_r @ inv_se3(T_true))[:3])))
        assert err[1] < (1.0 - MIN_GAIN) * err[0], err

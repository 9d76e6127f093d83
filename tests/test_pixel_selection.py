"""Gradient-based pixel selection of the direct alignment (alignment.pixel_fraction): the selection kernel
against a plain NumPy implementation, the alignment on the selected pixels (same pose as on every pixel
within the noise) and its calibrated information against a Monte Carlo of pixel noise."""
from __future__ import annotations

import numpy as np
import pytest
from _rgbd_synth import K_FR1, noisy_pair_alignments, pose, render

from app.rgbd.frontend.alignment import (
    INFORMATION_SCALE,
    INFORMATION_SCALE_EVERY_PIXEL,
    DirectAlignmentConfig,
    align,
)
from app.rgbd.frontend.pyramid import build_pyramid
from factors.photometric import select_gradient_pixels

T_W_REF = pose([0.1, -0.2, 0.0], [0.05, -0.1, 0.02])
T_REF_TGT = pose([0.03, -0.02, 0.04], [0.02, 0.03, -0.015])
IMAGE_NOISE_SIGMA = 0.01  # 8-bit-like noise of each image (as tests/test_alignment_covariance.py)
MC_DRAWS = 10
FRACTION = 0.5  # the setting measured in docs/rgbd_performance.md ("Pixel selection")
# the finest level only here (the default selects on 2), so that the level above shows the difference
SELECTED = DirectAlignmentConfig(pixel_fraction=FRACTION, pixel_selection_levels=1, information_scale=1.0)
EVERY_PIXEL = DirectAlignmentConfig(pixel_fraction=1.0, information_scale=1.0)
# NEES target of the pose graph (docs/rgbd_covariance.md), as in tests/test_alignment_covariance.py: a
# consistent information gives chi2 ~6 per draw; the selection must keep the calibrated one in [3, 12]
CHI2_BAND = (3.0, 12.0)
# pose error of the noisy rendered pair: ~1e-4 (translation m / rotation rad) on every pixel; half the
# pixels may at most double it, with a floor for draws where the full set is exactly right by chance
POSE_ERROR_RATIO_MAX = 2.0
POSE_ERROR_FLOOR = 5e-4


def _reference_mask(gray: np.ndarray, depth: np.ndarray, fraction: float, block: int) -> np.ndarray:
    """The selection rule written with NumPy: central / one-sided gradients, per block the ceil(f n)
    largest squared magnitudes among the valid-depth pixels (ties at the threshold kept)."""
    g = gray.astype(np.float64)
    gx = np.empty_like(g)
    gy = np.empty_like(g)
    gx[:, 1:-1] = (g[:, 2:] - g[:, :-2]) / 2
    gx[:, 0], gx[:, -1] = g[:, 1] - g[:, 0], g[:, -1] - g[:, -2]
    gy[1:-1] = (g[2:] - g[:-2]) / 2
    gy[0], gy[-1] = g[1] - g[0], g[-1] - g[-2]
    mag = (gx * gx + gy * gy).astype(np.float32)
    mask = np.zeros(g.shape, bool)
    h, w = g.shape
    for by in range(0, h, block):
        for bx in range(0, w, block):
            sl = (slice(by, by + block), slice(bx, bx + block))
            valid = depth[sl] > 0
            n = int(valid.sum())
            if n == 0:
                continue
            k = int(np.ceil(fraction * n))
            thr = np.sort(mag[sl][valid])[n - k]
            mask[sl] = valid & (mag[sl] >= thr)
    return mask


def test_default_selects_half_the_pixels_on_two_levels_with_its_own_calibration():
    cfg = DirectAlignmentConfig()
    assert cfg.pixel_fraction == FRACTION and cfg.pixel_selection_levels == 2
    # the information scale is calibrated per selection: the default is the selection's value, and the every-pixel
    # value is a named constant (docs/rgbd_covariance.md, "Recalibration with the pixel selection")
    assert cfg.information_scale == INFORMATION_SCALE and INFORMATION_SCALE != INFORMATION_SCALE_EVERY_PIXEL
    gr, zr = render(T_W_REF)
    lvl = build_pyramid(gr, zr, K_FR1, 5)[1]
    n_all = lvl.points[0].shape[0]
    n_sel = lvl.selected_points(cfg.pixel_fraction, cfg.pixel_block_px)[0].shape[0]
    assert FRACTION * n_all <= n_sel < n_all  # ceil(f n) per block: at least half, fewer than all
    assert lvl.selected_points(1.0, cfg.pixel_block_px)[0] is lvl.points[0]  # 1 = every pixel


@pytest.mark.parametrize("fraction, block", [(0.5, 16), (0.3, 8), (0.25, 7), (1.0, 16)])
def test_selection_kernel_matches_numpy(fraction, block):
    rng = np.random.default_rng(3)
    gray = rng.random((61, 83)).astype(np.float32)  # odd sizes: partial blocks at the right and bottom
    depth = rng.uniform(0.5, 3.0, gray.shape).astype(np.float32)
    depth[rng.random(gray.shape) < 0.2] = 0.0  # holes are never selected
    depth[:16, :16] = 0.0  # a block without depth selects nothing
    mask = select_gradient_pixels(gray, depth, fraction, block)
    ref = _reference_mask(gray, depth, fraction, block)
    np.testing.assert_array_equal(mask, ref)
    assert not mask[depth == 0].any()
    if fraction == 1.0:
        np.testing.assert_array_equal(mask, depth > 0)
    else:
        # random values: no ties, so the share kept is ceil(f n) per block, about f overall
        assert mask.sum() == pytest.approx(fraction * (depth > 0).sum(), rel=0.1)


def test_selected_points_are_a_cached_subset_of_the_points():
    gr, zr = render(T_W_REF)
    lvl = build_pyramid(gr, zr, K_FR1, 5)[1]
    pts, inten = lvl.points
    sel, sel_i = lvl.selected_points(FRACTION, 16)
    assert lvl.selected_points(FRACTION, 16)[0] is sel  # built once per reference frame
    assert lvl.selected_points(1.0, 16)[0] is pts
    assert sel.shape[0] == pytest.approx(FRACTION * pts.shape[0], rel=0.05)
    # every selected point is one of the points, with its intensity
    rows = {tuple(p): i for p, i in zip(map(tuple, pts), inten)}
    assert all(rows[tuple(p)] == i for p, i in zip(map(tuple, sel), sel_i))


def test_selection_applies_to_the_configured_levels_only():
    gr, zr = render(T_W_REF)
    gt, zt = render(T_W_REF @ T_REF_TGT)
    ref, tgt = build_pyramid(gr, zr, K_FR1, 5), build_pyramid(gt, zt, K_FR1, 5)
    full = align(ref, tgt, EVERY_PIXEL)
    sel = align(ref, tgt, SELECTED)
    sel2 = align(ref, tgt, SELECTED.model_copy(update={"pixel_selection_levels": 2}))
    none = align(ref, tgt, SELECTED.model_copy(update={"pixel_selection_levels": 0}))
    np.testing.assert_array_equal(none.T_t_r, full.T_t_r)  # 0 levels: every pixel, the same alignment
    n1 = ref[1].points[0].shape[0]
    assert full.overlap_fraction > 0.9 and sel.overlap_fraction > 0.9
    # level 1 aligned on about half the pixels, level 2 on all of them unless selected there too
    assert sel.levels[-1].num_valid < 0.6 * full.levels[-1].num_valid
    assert sel.levels[-2].num_valid == full.levels[-2].num_valid
    assert sel2.levels[-2].num_valid < 0.6 * full.levels[-2].num_valid
    assert sel.levels[-1].num_valid <= ref[1].selected_points(FRACTION, 16)[0].shape[0] < n1


@pytest.fixture(scope="module")
def mc_draws():
    return [(e_sel, r_sel, e_all, r_all) for (e_sel, r_sel), (e_all, r_all) in
            noisy_pair_alignments(T_W_REF, T_REF_TGT, [SELECTED, EVERY_PIXEL], MC_DRAWS, IMAGE_NOISE_SIGMA)]


def test_calibrated_information_of_the_selected_pixels_matches_monte_carlo(mc_draws):
    chi2 = np.array([e @ r.information @ e for e, r, _, _ in mc_draws])
    assert CHI2_BAND[0] <= chi2.mean() <= CHI2_BAND[1], chi2
    # fewer pixels, less information: the calibrated information of the subset is below the full set's
    for _, r, _, r_all in mc_draws:
        assert np.trace(r.information) < np.trace(r_all.information)


def test_selected_pixels_keep_the_pose_accuracy(mc_draws):
    err_sel = np.array([np.linalg.norm(e) for e, _, _, _ in mc_draws])
    err_all = np.array([np.linalg.norm(e) for _, _, e, _ in mc_draws])
    assert np.sqrt(np.mean(err_sel ** 2)) <= max(POSE_ERROR_RATIO_MAX * np.sqrt(np.mean(err_all ** 2)),
                                                 POSE_ERROR_FLOOR), (err_sel, err_all)


# valid_fraction with the selection is the every-pixel statistic (valid warped pixels / pixels of the level)
# estimated on the selected pixels; on this pair the selected pixels' valid share differs from every pixel's
# (high-gradient pixels are not spread uniformly over the overlap): measured 0.9000 vs 0.9041, 0.004; the old
# count (selected valid pixels / all pixels) gave ~0.45
VALID_FRACTION_SELECTION_TOL = 0.01


def test_valid_fraction_counts_relative_to_the_selected_pixels():
    gr, zr = render(T_W_REF)
    gt, zt = render(T_W_REF @ T_REF_TGT)
    ref, tgt = build_pyramid(gr, zr, K_FR1, 5), build_pyramid(gt, zt, K_FR1, 5)
    full, sel = align(ref, tgt, EVERY_PIXEL), align(ref, tgt, SELECTED)
    assert full.num_aligned == full.num_reference == ref[1].points[0].shape[0]
    assert sel.num_reference == full.num_reference and sel.num_aligned < 0.6 * sel.num_reference
    assert sel.num_valid < 0.6 * full.num_valid  # the count itself is of the selected pixels
    assert sel.valid_fraction == pytest.approx(full.valid_fraction, abs=VALID_FRACTION_SELECTION_TOL)
    d = sel.to_dict()  # both counts reported with the statistic
    assert (d["num_aligned"], d["num_reference"]) == (sel.num_aligned, sel.num_reference)

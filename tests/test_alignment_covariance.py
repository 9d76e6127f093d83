"""Calibrated information of the direct alignment (app/rgbd/frontend/covariance.py): the block sandwich
H S^-1 H against a Monte Carlo of pixel noise on a rendered pair, and the sandwich itself on linear models
whose score covariance is known."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from _rgbd_synth import K_FR1, noisy_pair_alignments, pose, render

from app.rgbd.frontend.alignment import INFORMATION_SCALE, DirectAlignmentConfig, align
from app.rgbd.frontend.covariance import MIN_BLOCKS, sandwich_information
from app.rgbd.frontend.pyramid import build_pyramid

T_W_REF = pose([0.1, -0.2, 0.0], [0.05, -0.1, 0.02])
T_REF_TGT = pose([0.03, -0.02, 0.04], [0.02, 0.03, -0.015])
IMAGE_NOISE_SIGMA = 0.01  # 8-bit-like noise of each image
MC_DRAWS = 10  # fresh noise on both images of the same rendered pair
# chi2 = e^T I e of the pose error of a consistent 6-dof information averages 6. The stated band is the
# NEES target of the pose graph, [3, 12] (a factor 2 either way). Measured over 12 draws (load ~8, levels
# 4..1): raw information 14.85 (2.5x optimistic: out of the band), block sandwich 4 / 8 / 16 px: 11.0 /
# 9.9 / 8.7. The excess over 6 is the part of the error that is the same in every draw (interpolation and
# occlusion edges of this pair), which no per-pair noise estimate sees.
CHI2_BAND = (3.0, 12.0)
RAW_CHI2_MIN = 12.0  # the raw information is measured at 14.85: it must stay outside the band
# the information of the pixel noise alone: without the model-error factor information_scale (calibrated on
# whole sequences, where model error dominates; docs/rgbd_covariance.md), on every pixel: the figures above
# are for every pixel; with the default selection (half the pixels on 2 levels) the raw information's mean
# chi2 is 11.8, inside the band, so the raw-vs-calibrated contrast this test checks needs every pixel (the
# selection's calibrated information: tests/test_pixel_selection.py)
PIXEL_NOISE_ONLY = DirectAlignmentConfig(information_scale=1.0, pixel_fraction=1.0)


@pytest.fixture(scope="module")
def mc_draws():
    return [row[0] for row in noisy_pair_alignments(T_W_REF, T_REF_TGT, [PIXEL_NOISE_ONLY], MC_DRAWS,
                                                    IMAGE_NOISE_SIGMA)]


def test_calibrated_information_matches_monte_carlo_of_pixel_noise(mc_draws):
    chi2 = np.array([e @ r.information @ e for e, r in mc_draws])
    chi2_raw = np.array([e @ r.information_raw @ e for e, r in mc_draws])
    assert CHI2_BAND[0] <= chi2.mean() <= CHI2_BAND[1], chi2
    assert chi2_raw.mean() > RAW_CHI2_MIN, chi2_raw  # the raw one is optimistic (and the test can tell)
    # the calibration only ever deflates here: correlated pixels count less than independent ones
    infl = np.array([r.information_inflation for _, r in mc_draws])
    assert (infl > 1.0).all(), infl


def test_information_is_computed_once_and_reported(mc_draws):
    _, r = mc_draws[0]
    info = r.information
    assert r.information is info  # cached: the calibration pass runs at most once per result
    np.testing.assert_allclose(info, info.T, rtol=0, atol=1e-9 * np.abs(info).max())
    assert np.linalg.eigvalsh(info).min() > 0
    d = r.to_dict()
    assert d["information_inflation"] == pytest.approx(r.information_inflation)
    raw = align(*_pair_pyramids(), DirectAlignmentConfig(information_model="raw", information_scale=1.0))
    default = align(*_pair_pyramids(), DirectAlignmentConfig())
    # the default scales the information by the model-error factor (same pose: the scale is applied after)
    np.testing.assert_allclose(default.T_t_r, raw.T_t_r, rtol=0, atol=1e-12)
    np.testing.assert_allclose(default.information_raw, INFORMATION_SCALE * raw.information_raw, rtol=1e-12)
    assert raw.information is raw.information_raw and np.isnan(raw.information_inflation)


def _pair_pyramids():
    gr, zr = render(T_W_REF, noise_sigma=IMAGE_NOISE_SIGMA, noise_seed=1)
    gt, zt = render(T_W_REF @ T_REF_TGT, noise_sigma=IMAGE_NOISE_SIGMA, noise_seed=2)
    return build_pyramid(gr, zr, K_FR1, 5), build_pyramid(gt, zt, K_FR1, 5)


# ------------------------------------------------------------------------- the sandwich on linear models

N_PIX = 20000
# the inflation trace(H^-1 S)/6 of independent residuals is 1 up to the sampling error of S from the
# blocks (~sqrt(2 / n_blocks) relative): 0.15 is > 4 sigma for the 1000 blocks used here
INFLATION_TOL = 0.15


def _linear_model(rng, shared: int):
    """Jacobians and residuals of a linear least-squares model with unit noise; ``shared`` consecutive pixels
    share one noise draw and one Jacobian row (neighbouring pixels of a smooth image), groups are
    independent."""
    J = np.repeat(rng.normal(size=(N_PIX // shared, 6)), shared, axis=0) * np.array([1.0, 2.0, 0.5, 3.0, 1.0, 0.2])
    r = np.repeat(rng.normal(size=N_PIX // shared), shared)
    return J, r


@pytest.mark.parametrize("shared", [1, 4])
def test_sandwich_counts_correlated_pixels_once(shared):
    rng = np.random.default_rng(3)
    J, r = _linear_model(rng, shared)
    H = J.T @ J
    block = 20  # 20 consecutive pixels per block: whole groups of `shared`
    G = (J * r[:, None]).reshape(-1, block, 6).sum(axis=1)
    cal = sandwich_information(H, G, np.full(len(G), block))
    # a group of `shared` identical residuals carries the information of one pixel: inflation = shared
    assert cal.inflation == pytest.approx(shared, rel=INFLATION_TOL)
    # and in every direction: the generalised eigenvalues of (H, I) are all ~shared (their spread from
    # estimating S from 1000 blocks is ~ +-2 sqrt(6 / 1000) = 15 %)
    lam = scipy.linalg.eigh(H, cal.information, eigvals_only=True)
    np.testing.assert_allclose(lam, shared, rtol=2 * INFLATION_TOL)


def test_sandwich_needs_enough_blocks():
    rng = np.random.default_rng(4)
    J, _ = _linear_model(rng, 1)
    H = J.T @ J
    G = rng.normal(size=(MIN_BLOCKS - 1, 6))
    cal = sandwich_information(H, G, np.ones(len(G)))
    np.testing.assert_array_equal(cal.information, H)  # too few blocks: the raw H, flagged by a NaN inflation
    assert np.isnan(cal.inflation)
    # empty blocks do not count
    cal = sandwich_information(H, np.vstack([G, rng.normal(size=(5, 6))]), np.r_[np.ones(len(G)), np.zeros(5)])
    assert np.isnan(cal.inflation)

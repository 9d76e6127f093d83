"""The pixel-noise estimate from the batch optimum's residuals (app/vislam/noise_estimation.py)."""
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from app.experiment import load_config
from app.vislam.noise_estimation import (GATE_PROBABILITY, MAX_TRACK_AUTOCORRELATION, estimate_noise, gate_chi2,
                                         gated_fixed_point, group_redundancies, helmert_sigma, load_measurements,
                                         mad_sigma, track_lag1_autocorrelation, truncation_factor)

ROOT = Path(__file__).resolve().parents[1]
SIM_CONFIG = ROOT / "configs" / "vislam_sim_short.yaml"

# simulator (8 s, ~3500 observations, 1 % outliers): the estimate's sampling error is ~1 % (sqrt(2 / 9500
# redundant rows) = 1.5 % per seed, less for the median of three); 5 % leaves room for the gate's approximation
# (truncation of chi2_3 instead of the (1 - h) scaled one) and the nonlinearity of the far points
SIM_RELATIVE_TOL = 0.05
# the motion sigmas from 80 motion steps (~140-170 redundant rows per group): sampling error ~6 %
SIM_MOTION_RELATIVE_TOL = 0.15
SIM_SEEDS = (3, 4, 5)
# linear toy problems: Monte Carlo over 20000 rows / 200 probes
TOY_RELATIVE_TOL = 0.03


def _sim_estimate(true_px: float, start_px: float, seed: int, joint: bool = False, motion_factor: float = 1.0):
    """The estimate on vislam_sim_short with true pixel noise ``true_px``, the estimator starting at
    ``start_px`` and at ``motion_factor`` times the simulator's velocity noise (0.3 m/s, 0.01 rad/s)."""
    cfg = load_config(SIM_CONFIG, [f"dataset.sigma_px={true_px}", f"noise.sigma_px={start_px}", f"seed={seed}",
                                   f"noise.motion_sigma_v_mps={0.3 * motion_factor}",
                                   f"noise.motion_sigma_w_radps={0.01 * motion_factor}"])
    return estimate_noise(cfg, load_measurements(cfg, ROOT / "data"), joint=joint)


def test_truncation_factor_matches_monte_carlo():
    rng = np.random.default_rng(0)
    x = rng.chisquare(3, 400_000)
    g = gate_chi2(GATE_PROBABILITY)
    assert truncation_factor(g) == pytest.approx(x[x <= g].mean() / 3, rel=0.005)
    assert truncation_factor(1e9) == pytest.approx(1.0)


def test_group_redundancies_sum_to_rows_minus_parameters_and_match_the_exact_trace():
    rng = np.random.default_rng(1)
    n_rows, n_par = 600, 80
    J = sp.random(n_rows, n_par, density=0.1, random_state=2, format="csr") + sp.eye(n_rows, n_par, format="csr")
    groups = {"a": np.arange(0, 400), "b": np.arange(400, n_rows)}
    red = group_redundancies(J, groups, rng, probes=400)
    Jd = J.toarray()
    H = Jd @ np.linalg.solve(Jd.T @ Jd, Jd.T)
    for name, idx in groups.items():
        assert red[name] == pytest.approx(len(idx) - np.trace(H[np.ix_(idx, idx)]), rel=TOY_RELATIVE_TOL)
    assert red["a"] + red["b"] == pytest.approx(n_rows - n_par, rel=TOY_RELATIVE_TOL)


def test_helmert_on_a_linear_model_recovers_the_noise_and_the_control_differs():
    rng = np.random.default_rng(3)
    n_rows, n_par = 20_000, 2_000
    A = rng.normal(size=(n_rows, n_par)) / np.sqrt(n_par)
    x = rng.normal(size=n_par)
    for true_sigma in (0.5, 2.0):
        y = A @ x + true_sigma * rng.normal(size=n_rows)
        assumed = 1.0
        r = (y - A @ np.linalg.lstsq(A, y, rcond=None)[0]) / assumed
        est = helmert_sigma(assumed, float(r @ r), n_rows - n_par)
        assert est == pytest.approx(true_sigma, rel=TOY_RELATIVE_TOL)
        # without the redundancy (rows only) the estimate is low by sqrt(18000 / 20000)
        assert helmert_sigma(assumed, float(r @ r), n_rows) < 0.96 * true_sigma
        assert mad_sigma(assumed, r, n_rows, n_rows - n_par) == pytest.approx(true_sigma, rel=TOY_RELATIVE_TOL)


def test_gated_fixed_point_ignores_far_outliers_from_a_wrong_start():
    rng = np.random.default_rng(4)
    r = 1.7 * rng.normal(size=(20_000, 3))
    r[:400] = rng.uniform(20.0, 60.0, size=(400, 3))  # 2 % outliers, far beyond the gate
    r2 = (r**2).sum(axis=1)
    for start in (0.5, 5.0):
        s, acc = gated_fixed_point(r2, 3, 1.0, start)
        assert s == pytest.approx(1.7, rel=TOY_RELATIVE_TOL)
        assert not acc[:400].any()
    # the ungated moment estimate is dominated by the outliers
    assert np.sqrt(r2.mean() / 3) > 3.0


def test_simulator_pixel_noise_recovered_from_a_wrong_start_and_control():
    """True pixel noise 1 px, estimator told 2 px: the estimate is 1 px; control: true 2 px told 1 px."""
    one = [_sim_estimate(1.0, 2.0, s) for s in SIM_SEEDS]
    two = [_sim_estimate(2.0, 1.0, s) for s in SIM_SEEDS]
    med1 = float(np.median([e.sigma_px for e in one]))
    med2 = float(np.median([e.sigma_px for e in two]))
    assert med1 == pytest.approx(1.0, rel=SIM_RELATIVE_TOL)
    assert med2 == pytest.approx(2.0, rel=SIM_RELATIVE_TOL)
    assert float(np.median([e.sigma_px_mad for e in one])) == pytest.approx(1.0, rel=SIM_RELATIVE_TOL)
    # the fixed point was iterated: more than one solve, the last one at (about) the estimate
    assert all(len(e.history) >= 2 for e in one + two)
    assert all(abs(e.history[-1]["solved_sigma_px"] - e.sigma_px) <= 0.02 * e.sigma_px for e in one + two)


def test_simulator_motion_noise_recovered():
    """vislam_sim_short draws velocity noise 0.3 m/s and 0.01 rad/s (dataset section), the config assumes the
    same; the motion factors' Helmert estimates give them back."""
    est = [_sim_estimate(1.0, 1.0, s) for s in SIM_SEEDS]
    assert float(np.median([e.motion_sigma_v_mps for e in est])) == pytest.approx(0.3, rel=SIM_MOTION_RELATIVE_TOL)
    assert float(np.median([e.motion_sigma_w_radps for e in est])) == pytest.approx(0.01, rel=SIM_MOTION_RELATIVE_TOL)


def test_simulator_joint_estimate_from_wrong_motion_sigmas():
    """Estimator told 2 px (true 1) and twice the true velocity noise: the joint iteration gives back all three;
    the pixel-only iteration keeps the told motion sigmas in its solves but still reports estimates near the
    truth."""
    est = [_sim_estimate(1.0, 2.0, s, joint=True, motion_factor=2.0) for s in SIM_SEEDS]
    assert float(np.median([e.sigma_px for e in est])) == pytest.approx(1.0, rel=SIM_RELATIVE_TOL)
    assert float(np.median([e.motion_sigma_v_mps for e in est])) == pytest.approx(0.3, rel=SIM_MOTION_RELATIVE_TOL)
    assert float(np.median([e.motion_sigma_w_radps for e in est])) == pytest.approx(0.01, rel=SIM_MOTION_RELATIVE_TOL)
    assert all(e.history[-1]["solved_motion_sigma_v_mps"] < 0.4 for e in est)  # the solves followed the estimate
    only_px = _sim_estimate(1.0, 2.0, SIM_SEEDS[0], joint=False, motion_factor=2.0)
    assert all(h["solved_motion_sigma_v_mps"] == pytest.approx(0.6) for h in only_px.history)


# AR(1) along 4000 tracks of 10 frames: the sample correlation's error is ~1 / sqrt(36000 pairs) = 0.005
AUTOCORR_TOL = 0.03


def test_track_autocorrelation_of_white_and_of_correlated_rows():
    rng = np.random.default_rng(5)
    n_tracks, length = 4000, 10
    lid = np.repeat(np.arange(n_tracks), length)
    fr = np.tile(np.arange(length), n_tracks) + 3 * lid  # tracks start at different frames
    white = rng.normal(size=(n_tracks * length, 2))
    rho = 0.8
    ar = np.empty_like(white)
    for t in range(n_tracks):
        e = rng.normal(size=(length, 2))
        x = np.empty_like(e)
        x[0] = e[0]
        for k in range(1, length):
            x[k] = rho * x[k - 1] + np.sqrt(1 - rho**2) * e[k]
        ar[t * length:(t + 1) * length] = x
    perm = rng.permutation(len(lid))  # the row order does not matter
    np.testing.assert_allclose(track_lag1_autocorrelation(lid[perm], fr[perm], white[perm]), 0.0, atol=AUTOCORR_TOL)
    np.testing.assert_allclose(track_lag1_autocorrelation(lid[perm], fr[perm], ar[perm]), rho, atol=AUTOCORR_TOL)
    # a gap in the frames is not a pair
    assert np.isnan(track_lag1_autocorrelation(np.array([0, 0]), np.array([0, 2]), np.ones((2, 1)))).all()


def test_simulator_residuals_pass_the_whiteness_check():
    est = _sim_estimate(1.0, 1.0, SIM_SEEDS[0])
    assert est.white, est.track_autocorrelation
    assert all(abs(a) < MAX_TRACK_AUTOCORRELATION for a in est.track_autocorrelation)


# one solve with and without a (free) gyro bias variable on data without a bias: the pixel estimates agree to
# 2e-5 (measured 0.982507 / 0.982494), the rotation rows lose the bias' 3 parameters of ~170 redundant rows
SAME_SOLVE_RELATIVE_TOL = 0.01
MOTION_WITH_BIAS_RELATIVE_TOL = 0.05


def test_the_gyro_bias_models_motion_factors_are_counted_as_motion_rows():
    """With noise.gyro_bias_prior_sigma_radps the motion factors are CustomFactors on X(k-1), X(k), G(0)
    (app/vislam/smoothers.py biased_motion_factor): they are the motion groups as BetweenFactorPose3 is."""
    est = {}
    for bias in (None, 0.01):
        cfg = load_config(SIM_CONFIG, ["noise.sigma_px=2.0", f"noise.gyro_bias_prior_sigma_radps={bias or 'null'}"])
        est[bias] = estimate_noise(cfg, load_measurements(cfg, ROOT / "data"), max_solves=1)
    plain, biased = est[None].history[0], est[0.01].history[0]
    assert biased["motion_rows_each"] == plain["motion_rows_each"] > 0
    assert biased["sigma_px_hat"] == pytest.approx(plain["sigma_px_hat"], rel=SAME_SOLVE_RELATIVE_TOL)
    for k in ("motion_sigma_w_radps_hat", "motion_sigma_v_mps_hat", "redundancy_motion_w", "redundancy_motion_v"):
        assert biased[k] == pytest.approx(plain[k], rel=MOTION_WITH_BIAS_RELATIVE_TOL), k

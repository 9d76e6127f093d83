"""Correlated (AR(1)) pixel noise along tracks: the simulator's key and the effective sigma of the noise estimate
(app/vislam/data/simulator.py ``pixel_noise_autocorrelation``, app/vislam/noise_estimation.py
``effective_sigma_px``). Ground truth enters only the evaluation (the landmark NEES), never the estimate."""
from pathlib import Path

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from app.experiment import load_config
from app.vislam.data.simulator import simulate
from app.vislam.noise_estimation import (MAX_TRACK_AUTOCORRELATION, ar1_information_factor, effective_sigma_px,
                                         estimate_noise, pooled_lag1_autocorrelation, track_lag1_autocorrelation)
from app.vislam.smoothers import graph_stereo_row
from factors.gtsam_adapters import pose3
from factors.stereo import project, three_number_measurement

ROOT = Path(__file__).resolve().parents[1]
SIM_CONFIG = ROOT / "configs" / "vislam_sim_short.yaml"
SEEDS = (3, 4, 5)
RHO = 0.8  # the drives' uL rows: 0.60-0.89 (docs/vislam_real_drives.md section 12)
TRUE_SIGMA_PX = 1.0
# the simulator's own noise: ~3000 (k, k+1) pairs per pixel number, the correlation's standard error
# (1 - rho^2) / sqrt(n) ~ 0.007 at rho 0.8; the marginal std from ~3500 samples that are AR(1)-correlated
# (effective ~400-800 at rho 0.8): 2.5-3.5 % standard error; measured 0.95-1.08 px over the 12 numbers of seeds 3-5
SIM_RHO_ABS_TOL = 0.03
SIM_SIGMA_REL_TOL = 0.10
# the estimator's residual autocorrelation: the landmark fit absorbs each track's slowly varying part (tracks
# of <= 20 frames), so the residuals' lag-1 autocorrelation is below the noise's (measured pooled 0.667 / 0.692 /
# 0.689 at rho 0.8, seeds 3 / 4 / 5; -0.07 for white noise: the fitted mean's -1 / (n - 1))
RESIDUAL_RHO_ABS_TOL = 0.15
# the effective sigma vs the landmark-consistent sigma: measured 0.78 / 0.80 / 0.89 of it (seeds 3 / 4 / 5): the
# residual-based sigma_hat and rho are both low (landmark fit), the asymptotic AR(1) factor is high for tracks
# of <= 20 frames; 30 % holds that, the white sigma_hat (0.35-0.38 of it) is far outside
EFFECTIVE_REL_TOL = 0.30
# the white control: sigma_hat below this fraction of the consistent sigma is over-confident by a NEES factor
# of > 2.8 (1 / 0.6^2)
OVERCONFIDENT_RATIO = 0.6
# white noise: sigma_hat vs the consistent sigma (212 landmarks: the median NEES' sampling error ~7 %)
WHITE_REL_TOL = 0.15
# landmarks of at least this many observations in the NEES (the AR(1) factor is the long-track limit; 2-4-frame
# tracks are closer to white)
MIN_TRACK_OBSERVATIONS = 5
# Monte Carlo of the AR(1) factor itself: 4000 tracks' means, sampling error of their variance ~2.2 %
MC_REL_TOL = 0.07


def _config(rho: float, seed: int):
    # no outliers: the NEES below is of a plain least-squares fit (the estimate has its own gate)
    return load_config(SIM_CONFIG, [f"dataset.pixel_noise_autocorrelation={rho}", f"dataset.sigma_px={TRUE_SIGMA_PX}",
                                    "dataset.outlier_prob=0.0", "noise.sigma_px=2.0", f"seed={seed}"])


@pytest.fixture(scope="module")
def runs():
    """(rho, seed) -> (config, measurements, truth, estimate) of the simulator at the given autocorrelation."""
    out = {}
    for rho, seeds in ((RHO, SEEDS), (0.0, SEEDS[:1])):
        for seed in seeds:
            cfg = _config(rho, seed)
            seq, gt = simulate(cfg.dataset, cfg.seed)
            out[(rho, seed)] = (cfg, seq, gt, estimate_noise(cfg, seq))  # the estimate sees seq only
    return out


def _pixel_noise(seq, gt):
    """The simulator's pixel errors (observation - true projection) with their landmark ids and frames."""
    lid, fr, err = [], [], []
    for k, (ids, z) in enumerate(zip(seq.obs_ids, seq.obs_z)):
        T_c_w = seq.T_c_i @ np.linalg.inv(gt.T_w_i[k])
        z_true, _ = project(seq.calib.K_s, T_c_w, gt.landmarks_w[ids])
        lid.append(ids)
        fr.append(np.full(len(ids), k))
        err.append(z - z_true)
    return np.concatenate(lid), np.concatenate(fr), np.vstack(err)


def _landmark_consistent_sigma(cfg, seq, gt) -> tuple[float, int]:
    """The white pixel sigma at which each landmark's least-squares fit from its track (poses at the truth, the
    graphs' stereo factor) is consistent: the median NEES ``d^T (J^T J / sigma^2) d`` over landmarks equals
    chi2_3's median. Evaluation only (uses the truth)."""
    c = seq.calib
    K = gtsam.Cal3_S2Stereo(c.fx_px, c.fy_px, 0.0, c.cx_px, c.cy_px, c.baseline_m)
    body_P_sensor = pose3(seq.T_i_c)
    tracks: dict[int, list] = {}
    for k, (ids, z) in enumerate(zip(seq.obs_ids, seq.obs_z)):
        m3, sig3 = three_number_measurement(z, 1.0, graph_stereo_row(cfg.noise))
        for j, m in zip(ids.tolist(), m3):
            tracks.setdefault(j, []).append((k, m))
    unit = gtsam.noiseModel.Diagonal.Sigmas(sig3)
    nees_unit = []
    for j, obs in tracks.items():
        if len(obs) < MIN_TRACK_OBSERVATIONS:
            continue
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        lk = gtsam.symbol("l", j)
        for k, m in obs:
            xk = gtsam.symbol("x", k)
            graph.add(gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(*m), unit, xk, lk, K, body_P_sensor))
            graph.add(gtsam.NonlinearEqualityPose3(xk, pose3(gt.T_w_i[k])))
            values.insert(xk, pose3(gt.T_w_i[k]))
        values.insert(lk, gt.landmarks_w[j])
        fit = gtsam.LevenbergMarquardtOptimizer(graph, values).optimize()
        H = np.zeros((3, 3))
        for i in range(graph.size()):
            f = graph.at(i)
            if isinstance(f, gtsam.GenericStereoFactor3D):
                A = f.linearize(fit).jacobian()[0][:, 6:]  # [pose | landmark] columns
                H += A.T @ A
        d = fit.atPoint3(lk) - gt.landmarks_w[j]
        nees_unit.append(float(d @ H @ d))
    return float(np.sqrt(np.median(nees_unit) / chi2.median(3))), len(nees_unit)


def test_ar1_information_factor_matches_the_variance_of_a_track_mean():
    rng = np.random.default_rng(0)
    tracks, n, s = 4000, 400, 0.7
    for rho in (0.0, 0.6, 0.9):
        e = np.empty((tracks, n))
        e[:, 0] = rng.normal(0, s, tracks)
        for k in range(1, n):
            e[:, k] = rho * e[:, k - 1] + np.sqrt(1 - rho**2) * rng.normal(0, s, tracks)
        # n white rows of sigma_eff: the mean's variance sigma_eff^2 / n
        assert np.sqrt(e.mean(axis=1).var() * n) == pytest.approx(effective_sigma_px(s, rho), rel=MC_REL_TOL)
    assert ar1_information_factor(0.8) == pytest.approx(3.0)
    assert ar1_information_factor(-0.07) == 1.0  # the landmark fit's negative lag-1 is not deflated
    assert np.isnan(ar1_information_factor(float("nan")))
    with pytest.raises(ValueError):
        ar1_information_factor(1.0)


def test_pooled_autocorrelation_weights_the_rows_by_their_pairs():
    rng = np.random.default_rng(1)
    lid = np.repeat(np.arange(500), 30)
    fr = np.tile(np.arange(30), 500)
    r = np.empty((len(lid), 2))
    for c, rho in enumerate((0.9, 0.3)):
        e = rng.normal(size=(500, 30))
        for k in range(1, 30):
            e[:, k] = rho * e[:, k - 1] + np.sqrt(1 - rho**2) * e[:, k]
        r[:, c] = e.ravel()
    per_row = track_lag1_autocorrelation(lid, fr, r)
    pooled = pooled_lag1_autocorrelation(lid, fr, r)
    assert per_row == pytest.approx([0.9, 0.3], abs=SIM_RHO_ABS_TOL)
    assert pooled == pytest.approx(per_row.mean(), abs=SIM_RHO_ABS_TOL)  # equal pairs, equal scale
    assert np.isnan(pooled_lag1_autocorrelation(lid[:1], fr[:1], r[:1]))


def test_the_key_changes_only_the_pixel_noise_and_keeps_each_tracks_first_draw():
    white, corr = _config(0.0, 3), _config(RHO, 3)
    seq_w, gt_w = simulate(white.dataset, white.seed)
    seq_c, gt_c = simulate(corr.dataset, corr.seed)
    np.testing.assert_array_equal(seq_c.linear_velocity_mps, seq_w.linear_velocity_mps)
    np.testing.assert_array_equal(seq_c.raw_imu.gyro_radps, seq_w.raw_imu.gyro_radps)
    np.testing.assert_array_equal(gt_c.landmarks_w, gt_w.landmarks_w)
    seen = set()
    for ids_w, ids_c, z_w, z_c in zip(seq_w.obs_ids, seq_c.obs_ids, seq_w.obs_z, seq_c.obs_z):
        np.testing.assert_array_equal(ids_c, ids_w)
        first = np.array([j not in seen for j in ids_w.tolist()], dtype=bool)
        np.testing.assert_array_equal(z_c[first], z_w[first])
        assert not np.array_equal(z_c[~first], z_w[~first]) or not (~first).any()
        seen.update(ids_w.tolist())


def test_simulator_pixel_noise_is_ar1_with_the_marginal_sigma(runs):
    for seed in SEEDS:
        _, seq, gt, _ = runs[(RHO, seed)]
        lid, fr, err = _pixel_noise(seq, gt)
        assert track_lag1_autocorrelation(lid, fr, err) == pytest.approx([RHO] * 4, abs=SIM_RHO_ABS_TOL)
        assert err.std(axis=0) == pytest.approx([TRUE_SIGMA_PX] * 4, rel=SIM_SIGMA_REL_TOL)
    _, seq, gt, _ = runs[(0.0, SEEDS[0])]
    lid, fr, err = _pixel_noise(seq, gt)
    assert track_lag1_autocorrelation(lid, fr, err) == pytest.approx([0.0] * 4, abs=SIM_RHO_ABS_TOL)


def test_the_estimate_recovers_the_residual_autocorrelation_and_flags_it(runs):
    rho_hat = np.median([runs[(RHO, s)][3].track_autocorrelation_pooled for s in SEEDS])
    assert rho_hat == pytest.approx(RHO, abs=RESIDUAL_RHO_ABS_TOL)
    assert not any(runs[(RHO, s)][3].white for s in SEEDS)
    white = runs[(0.0, SEEDS[0])][3]
    assert white.track_autocorrelation_pooled == pytest.approx(0.0, abs=RESIDUAL_RHO_ABS_TOL)
    assert white.white and white.track_autocorrelation_pooled < MAX_TRACK_AUTOCORRELATION


def test_effective_sigma_is_near_the_consistent_sigma_and_the_white_sigma_is_overconfident(runs):
    eff, hat = [], []
    for seed in SEEDS:
        cfg, seq, gt, est = runs[(RHO, seed)]
        s_star, n_landmarks = _landmark_consistent_sigma(cfg, seq, gt)
        assert n_landmarks > 100
        eff.append(est.effective_sigma_px / s_star)
        hat.append(est.sigma_px / s_star)
    assert np.median(eff) == pytest.approx(1.0, abs=EFFECTIVE_REL_TOL)
    assert np.median(hat) < OVERCONFIDENT_RATIO  # the control: the white estimate claims too much
    # white noise: no inflation, and the white estimate is the consistent sigma
    cfg, seq, gt, est = runs[(0.0, SEEDS[0])]
    s_star, _ = _landmark_consistent_sigma(cfg, seq, gt)
    assert est.effective_sigma_px == est.sigma_px
    assert est.sigma_px / s_star == pytest.approx(1.0, abs=WHITE_REL_TOL)

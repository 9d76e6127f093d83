"""Where the EuRoC noise values come from and how consistent the filter is with them.

The IMU white-noise densities and the gyro-bias prior sigma of configs/vio_euroc_v1_01.yaml are measured from
the still first seconds of the data (app.vislam.vio_init.still_noise, no ground truth); docs/vio_euroc.md."""
from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest
import yaml

from app.vislam.config import VislamNoiseConfig
from app.vislam.data.euroc import load_eqvio
from app.vislam.vio_init import (NOISE_HORIZON_S, StaticInit, gravity_aligned_rotation, static_start_init,
                                 static_start_prior_covariance, still_noise, tilt_sigma_rad)
from factors.se3 import hat3, log_so3

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "vio_euroc_v1_01.yaml"
# the yaml holds the measured values rounded to two significant digits
ROUNDING_REL = 0.05
# synthetic white noise: the estimated density from 20000 samples (std of a std ~ 1/sqrt(2 n) per axis,
# the batch-means figure from 200 batches ~5 %)
WHITE_REL_TOL = 0.15


@pytest.fixture(scope="module")
def seq():
    return load_eqvio(gtsam.findExampleDataFile("eqvio_processed_30s.csv"))


def _rms(v) -> float:
    return float(np.sqrt(np.mean(np.square(v))))


def test_still_noise_of_white_noise_is_its_density():
    """White samples of density d at 200 Hz: sample density, horizon density and the mean's standard error
    (d / sqrt(T)) all recover d."""
    rng = np.random.default_rng(3)
    dt, d, n = 0.005, 2e-3, 20000
    st = np.arange(n) * dt
    x = rng.normal(0, d / np.sqrt(dt), (n, 3))
    out = still_noise(st, x)
    np.testing.assert_allclose(out["sample_density"], d, rtol=WHITE_REL_TOL)
    np.testing.assert_allclose(out["density"], d, rtol=WHITE_REL_TOL)
    np.testing.assert_allclose(out["mean_standard_error"], d / np.sqrt(n * dt), rtol=3 * WHITE_REL_TOL)


def test_still_noise_of_vibration_is_below_the_sample_spread():
    """A 40 Hz vibration on top of weak white noise: the sample spread is large, the 0.1 s means average the
    vibration out (4 whole periods), so the horizon density is close to the white part."""
    rng = np.random.default_rng(4)
    dt, d, n = 0.005, 1e-3, 8000
    st = np.arange(n) * dt
    x = 0.05 * np.sin(2 * np.pi * 40.0 * st)[:, None] + rng.normal(0, d / np.sqrt(dt), (n, 3))
    out = still_noise(st, x)
    assert min(out["sample_density"]) > 2 * d
    np.testing.assert_allclose(out["density"], d, rtol=WHITE_REL_TOL)


def test_config_noise_is_the_still_measurement(seq):
    """The shared noise section's white-noise densities are the still 4 s' densities at the 0.1 s keyframe
    horizon and its gyro-bias prior the standard error of the still mean gyro, each the rms over the axes."""
    cfg = yaml.safe_load(CONFIG.read_text())
    noise = VislamNoiseConfig(**cfg["noise"])
    info = static_start_init(seq, cfg["dataset"]["still_s"], 9.81).info
    assert NOISE_HORIZON_S == pytest.approx(0.1)
    assert noise.gyro_noise_density == pytest.approx(_rms(info["gyro_still_noise"]["density"]), rel=ROUNDING_REL)
    assert noise.accel_noise_density == pytest.approx(_rms(info["accel_still_noise"]["density"]), rel=ROUNDING_REL)
    assert noise.bias_prior_sigma_gyro_radps == pytest.approx(
        _rms(info["gyro_still_noise"]["mean_standard_error"]), rel=ROUNDING_REL)
    # the vibration while still: samples spread 2x (gyro) and 2x (accel) wider than the 0.1 s density says
    assert _rms(info["gyro_still_noise"]["sample_density"]) > 1.5 * noise.gyro_noise_density
    assert _rms(info["accel_still_noise"]["sample_density"]) > 1.5 * noise.accel_noise_density


def test_config_tilt_prior_is_the_still_start_tilt_sigma(seq):
    """The graphs' isotropic attitude prior ``prior_sigma_rad`` is the static start's tilt sigma: the
    accel-bias prior over g (a horizontal bias is a tilt at rest) with the standard error of the mean specific
    force (measured 0.0102 rad: 0.1 / 9.81 and 6.6e-4 rad from the mean)."""
    cfg = yaml.safe_load(CONFIG.read_text())
    noise = VislamNoiseConfig(**cfg["noise"])
    init = static_start_init(seq, cfg["dataset"]["still_s"], 9.81)
    tilt = tilt_sigma_rad(init, noise.bias_prior_sigma_accel_mps2)
    assert noise.prior_sigma_rad == pytest.approx(tilt, rel=ROUNDING_REL)
    # control: the bias part dominates; without it the mean's standard error alone is 15x smaller
    se_only = tilt_sigma_rad(init, 1e-12)
    assert se_only < tilt / 10


# Monte Carlo of the static start: 20000 draws; a sample variance is within ~sqrt(2/n) = 1 % (3 sigma 3 %),
# the linearisation (tilts of ~0.6 deg) adds ~1e-2 relative
MC_DRAWS = 20000
MC_COV_REL_TOL = 0.05
MC_CORR_TOL = 0.02  # correlations: 1/sqrt(n) ~ 0.007 sampling, ~1e-2 linearisation


def test_static_start_prior_is_the_start_s_own_error_distribution():
    """Draw a true tilt-free attitude, a true accelerometer bias (sigma s_b) and the error of the still mean
    reading (its standard error), form the mean specific force ``R^T g e_z + b + n``, initialise from it as
    static_start_init does (gravity_aligned_rotation, bias along up only), and take the errors
    ``dtheta = Log(R_hat^T R)``, ``db = b - b_hat``: their covariance (horizontal part) is
    static_start_prior_covariance, the sign of the tilt / bias correlation included (flipped, it fails)."""
    rng = np.random.default_rng(11)
    g, s_b = 9.81, 0.1
    se = np.array([0.003, 0.009, 0.0026])
    R0, _, _ = gravity_aligned_rotation(np.array([0.93, 0.01, -0.37]))  # V1_01's still attitude
    u0 = R0.T @ np.array([0.0, 0.0, 1.0])
    init = StaticInit(0.0, np.eye(4), np.zeros(3), np.zeros(3), np.zeros(3), g,
                      {"mean_specific_force_mps2": (g * u0).tolist(),
                       "accel_still_noise": {"mean_standard_error": se.tolist()}})
    P = static_start_prior_covariance(init, s_b, 0.0)
    err = np.empty((MC_DRAWS, 6))
    for i in range(MC_DRAWS):
        b = rng.normal(0.0, s_b, 3)
        f = R0.T @ np.array([0.0, 0.0, g]) + b + rng.normal(0.0, se)
        R_hat, _, _ = gravity_aligned_rotation(f)
        u_hat = f / np.linalg.norm(f)
        err[i, :3] = log_so3(R_hat.T @ R0)
        err[i, 3:] = b - (np.linalg.norm(f) - g) * u_hat
    # the horizontal parts (a basis of the plane normal to up): yaw is a gauge, the bias along up is measured
    E = np.linalg.svd(np.eye(3) - np.outer(u0, u0))[0][:, :2]
    L = np.zeros((4, 6))
    L[:2, :3], L[2:, 3:] = E.T, E.T
    C_mc, C = L @ np.cov(err.T) @ L.T, L @ P @ L.T
    # the variances within MC_COV_REL_TOL, the correlations (tilt / bias ~ +-1) within MC_CORR_TOL
    np.testing.assert_allclose(np.diag(C_mc), np.diag(C), rtol=MC_COV_REL_TOL)
    d_mc, d = np.sqrt(np.diag(C_mc)), np.sqrt(np.diag(C))
    corr_mc, corr = C_mc / np.outer(d_mc, d_mc), C / np.outer(d, d)
    np.testing.assert_allclose(corr_mc, corr, atol=MC_CORR_TOL)
    assert np.max(np.abs(corr[:2, 2:])) > 0.99  # the tilt IS the bias (the mean's error is 3-9 % of s_b)
    flipped = corr.copy()
    flipped[:2, 2:] *= -1.0
    flipped[2:, :2] *= -1.0
    assert np.max(np.abs(corr_mc - flipped)) > 1.5
    Ph = np.eye(3) - np.outer(u0, u0)
    # what the correlation means: the start's predicted horizontal specific force g [u]x dtheta + db keeps only
    # the mean reading's error, not the bias prior
    M = np.hstack([g * hat3(u0), np.eye(3)])
    assert np.sqrt(np.max(np.linalg.eigvalsh(Ph @ M @ P @ M.T @ Ph))) < 1.5 * np.max(se)


# measured (30 s, the config's noise): msckf pose NEES split by block against the yaw-aligned ground truth:
# position (3 dof) mean 2.05, attitude (3 dof) mean 9.43 (1.85 / 10.4 before the joint tilt / accel-bias prior)
# a consistent 3-dof NEES averages 3; the frames of one trajectory are strongly correlated, so its mean is
# allowed 1.5x that
BLOCK_NEES_MEAN_MAX = 1.5 * 3


@pytest.fixture(scope="module")
def msckf_30s(seq):
    from app.vislam.data.euroc import load_euroc_ground_truth
    from app.vislam.msckf import Msckf
    from app.vislam.msckf_config import MsckfConfig
    from app.vislam.vio_pipeline import match_ground_truth, yaw_aligned_ate
    from conftest import data_root_path, require_data
    from factors.se3 import inv_se3, log_se3

    gt = load_euroc_ground_truth(require_data(data_root_path() / "euroc_mav/V1_01_easy/groundtruth_20hz.csv",
                                              "EuRoC V1_01 ground truth"))
    cfg = yaml.safe_load(CONFIG.read_text())
    init = static_start_init(seq, cfg["dataset"]["still_s"], 9.81)
    r = Msckf("msckf", VislamNoiseConfig(**cfg["noise"]), MsckfConfig(), init).run(seq)
    j = match_ground_truth(seq.stamps_s, gt)
    gt_T = gt.T_w_i[j]
    _, T_al = yaw_aligned_ate(r.poses, gt_T)
    g = inv_se3(T_al)[None] @ gt_T
    e = np.array([log_se3(inv_se3(a) @ b) for a, b in zip(g, r.poses)])
    C = r.pose_covs

    def block(s):
        return np.einsum("ni,ni->n", e[:, s], np.linalg.solve(C[:, s, s], e[:, s, None])[:, :, 0])

    return r, block(slice(0, 3)), block(slice(3, 6))


@pytest.mark.slow
def test_msckf_position_covariance_is_consistent(msckf_30s):
    _, nees_pos, _ = msckf_30s
    assert np.mean(nees_pos) < BLOCK_NEES_MEAN_MAX


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="measured attitude NEES mean 9.43 for 3 dof (10.4 before the joint tilt / "
                   "accel-bias start prior): over-confident in tilt; the ground truth's own attitude disagrees with "
                   "the still accelerometer's gravity by 0.24 deg, above the filter's 0.17 deg tilt sigma about body "
                   "y after take-off, and its tilt error is a constant 0.37 deg there (docs/vio_euroc.md)")
def test_msckf_attitude_covariance_is_consistent(msckf_30s):
    _, _, nees_rot = msckf_30s
    assert np.mean(nees_rot) < BLOCK_NEES_MEAN_MAX

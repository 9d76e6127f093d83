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
from app.vislam.vio_init import NOISE_HORIZON_S, static_start_init, still_noise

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


# measured (30 s, the config's noise): msckf pose NEES split by block against the yaw-aligned ground truth:
# position (3 dof) mean 1.85, attitude (3 dof) mean 10.4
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
@pytest.mark.xfail(strict=True, reason="measured attitude NEES mean 10.4 for 3 dof: over-confident in tilt; the "
                   "ground truth's own attitude disagrees with the still accelerometer's gravity by 0.24 deg, above "
                   "the filter's 0.2 deg tilt sigma (docs/vio_euroc.md)")
def test_msckf_attitude_covariance_is_consistent(msckf_30s):
    _, _, nees_rot = msckf_30s
    assert np.mean(nees_rot) < BLOCK_NEES_MEAN_MAX

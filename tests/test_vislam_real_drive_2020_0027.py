"""ECE 276A 2020/0027 (KITTI 07): the shipped EKF (gyro bias state) meets the filter target, and its GT-free bias
estimate (and the iSAM2 graph's, the same noise key) agrees with the gyro offset measured between the 2020 and 2019
files of the same drive
(docs/vislam_real_drives.md, sections 1(b), 10 and 12b). Needs the data (require_data); ~60 s on an idle 2-core machine."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.core.estimator import run_estimator
from app.core.trajectory_metrics import ate
from app.experiment import load_config
from app.vislam.pipeline import ground_truth_in_estimate_world, load_vislam_dataset, make_estimator
from conftest import data_root_path, require_data

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "vislam_ece276a_0027.yaml"
CONFIG_2019 = REPO / "configs" / "vislam_ece276a_2019_0027.yaml"
# the filter target on this drive [m] (measured 2.392 with the bias state, the shipped extrinsic translation and
# twist sample end, docs/vislam_real_drives.md section 16; 2.924 with the translation as stored and twist start)
TARGET_EKF_ATE_M = 4.0
# the smoother target on this drive [m] (issue 10: <= 3.0 m and below the filter)
TARGET_SMOOTHER_ATE_M = 3.0
# the bias estimate vs the file-difference offset: within this many combined sigmas per axis (the filter's own
# final sigma and the standard error of the mean difference; measured 0.1-0.3 with the translation as stored)
BIAS_SIGMAS = 3.0
# ... and away from zero by at least this many of its own sigmas per axis (measured 2.9 / 3.6 / 3.6)
BIAS_NONZERO_SIGMAS = 2.0
# the config's velocity sigmas vs the std of (2020 file - 2019 file), paired at the same frame with the config's
# twist sample on both: relative agreement per axis (measured 0.504 / 0.506 / 0.496 m/s against 0.5 and 50.4 /
# 51.2 / 49.5 mrad/s against 0.05 with twist end, docs/vislam_real_drives.md section 17; the 2019 file's own
# error, ~0.04-0.1 m/s and ~2-6 mrad/s against ground truth, adds under 3 % in quadrature)
VELOCITY_SIGMA_REL = 0.05


@pytest.fixture(scope="module")
def drive():
    root = data_root_path()
    cfg = load_config(CONFIG)
    require_data(root / cfg.dataset.path, "ECE 276A 2020/0027 file")
    require_data(root / cfg.dataset.ground_truth, "KITTI odometry 07 poses")
    data = load_vislam_dataset(cfg, root)
    return root, cfg, data, ground_truth_in_estimate_world(data.sequence, data.ground_truth)[0]


@pytest.fixture(scope="module")
def ekf(drive):
    _, cfg, data, T_gt = drive
    r = run_estimator(make_estimator("ekf_vislam", cfg), data.sequence)
    return r, ate(r.stamps_s, r.poses, data.ground_truth.stamps_s, T_gt)["rmse_m"]


def test_the_config_has_a_gyro_bias_state(drive):
    assert drive[1].noise.gyro_bias_prior_sigma_radps is not None


def test_filter_meets_the_target_and_beats_dead_reckoning(drive, ekf):
    _, cfg, data, T_gt = drive
    dr = run_estimator(make_estimator("dead_reckoning", cfg), data.sequence)
    ate_dr = ate(dr.stamps_s, dr.poses, data.ground_truth.stamps_s, T_gt)["rmse_m"]
    assert ekf[1] <= TARGET_EKF_ATE_M, ekf[1]
    assert ekf[1] < ate_dr, (ekf[1], ate_dr)


def _file_offset(drive):
    """Ground-truth free: the same drive's 2019 file has the same stamps; the mean of w2020 - w2019 is the 2020
    gyro's offset relative to it (measured 0.0042 / 0.0049 / 0.0049 rad/s, standard error 0.0015)."""
    root, cfg, data, _ = drive
    # both files with the twist alignment of this drive's config (the 2019 config reads its file with
    # dataset.twist_sample end, docs/vislam_real_drives.md section 15): sample k of one minus sample k of the other
    cfg19 = load_config(CONFIG_2019, [f"dataset.twist_sample={cfg.dataset.twist_sample}"])
    require_data(root / cfg19.dataset.path, "ECE 276A 2019/0027 file")
    seq19 = load_vislam_dataset(cfg19, root).sequence
    n = min(data.sequence.num_frames, seq19.num_frames)
    assert np.allclose(data.sequence.stamps_s[:n], seq19.stamps_s[:n])
    diff = data.sequence.angular_velocity_radps[:n] - seq19.angular_velocity_radps[:n]
    return diff.mean(axis=0), diff.std(axis=0) / np.sqrt(n)


def _file_difference(drive, lag: int = 0):
    """Ground-truth free: (v, w) of the 2020 file at frame k + lag minus the 2019 file's at frame k, both read with
    this config's twist sample and extrinsic translation."""
    root, cfg, data, _ = drive
    cfg19 = load_config(CONFIG_2019, [f"dataset.twist_sample={cfg.dataset.twist_sample}",
                                      f"dataset.extrinsic_translation={cfg.dataset.extrinsic_translation}"])
    require_data(root / cfg19.dataset.path, "ECE 276A 2019/0027 file")
    s19, s20 = load_vislam_dataset(cfg19, root).sequence, data.sequence
    n = min(s20.num_frames, s19.num_frames) - abs(lag)
    a, b = max(lag, 0), max(-lag, 0)
    return (s20.linear_velocity_mps[a:a + n] - s19.linear_velocity_mps[b:b + n],
            s20.angular_velocity_radps[a:a + n] - s19.angular_velocity_radps[b:b + n])


def test_velocity_sigmas_are_the_noise_between_the_two_files_at_the_same_alignment(drive):
    """The config's motion_sigma_v_mps / motion_sigma_w_radps are the white noise the 2020 file adds to the 2019
    file: the difference paired at the same frame (both files with the config's twist sample) has those stds per
    axis, and pairing one frame apart gives a larger difference (the files share their alignment)."""
    n = drive[1].noise
    dv, dw = _file_difference(drive)
    assert np.all(np.abs(dv.std(axis=0) / n.motion_sigma_v_mps - 1.0) < VELOCITY_SIGMA_REL), dv.std(axis=0)
    assert np.all(np.abs(dw.std(axis=0) / n.motion_sigma_w_radps - 1.0) < VELOCITY_SIGMA_REL), dw.std(axis=0)
    for lag in (-1, 1):
        dw_lag = _file_difference(drive, lag)[1]
        assert np.all(dw_lag.std(axis=0) > dw.std(axis=0)), (lag, dw_lag.std(axis=0), dw.std(axis=0))


def test_bias_estimate_agrees_with_the_offset_between_the_two_files(drive, ekf):
    offset, se = _file_offset(drive)
    b, sigma = np.array(ekf[0].extra["gyro_bias_radps"]), np.array(ekf[0].extra["gyro_bias_sigma_radps"])
    assert np.all(np.abs(b - offset) < BIAS_SIGMAS * np.hypot(sigma, se)), (b, offset, sigma, se)
    assert np.all(np.abs(b) > BIAS_NONZERO_SIGMAS * sigma), (b, sigma)  # the estimate is not zero within its sigma


@pytest.fixture(scope="module")
def smoothers(drive):
    """The velocity-input smoothers of the config, run once each on demand: kind -> (result, ATE m)."""
    _, cfg, data, T_gt = drive
    done = {}

    def run(kind: str):
        if kind not in done:
            r = run_estimator(make_estimator(kind, cfg), data.sequence)
            done[kind] = (r, ate(r.stamps_s, r.poses, data.ground_truth.stamps_s, T_gt)["rmse_m"])
        return done[kind]
    return run


def test_graph_has_the_same_bias_model_and_estimates_the_same_offset(drive, ekf, smoothers):
    """The velocity-input graph reads the same noise key (one model): iSAM2's bias variable agrees with the
    file-difference offset and with the filter's estimate (measured 0.0043 / 0.0051 / 0.0052 +- 0.0015 rad/s)."""
    r = smoothers("isam2")[0]
    offset, se = _file_offset(drive)
    b, sigma = np.array(r.extra["gyro_bias_radps"]), np.array(r.extra["gyro_bias_sigma_radps"])
    assert np.all(np.abs(b - offset) < BIAS_SIGMAS * np.hypot(sigma, se)), (b, offset, sigma, se)
    assert np.all(np.abs(b - np.array(ekf[0].extra["gyro_bias_radps"])) < BIAS_SIGMAS * sigma)
    assert np.all(np.abs(b) > BIAS_NONZERO_SIGMAS * sigma), (b, sigma)


@pytest.mark.parametrize("kind", ["isam2", "fixed_lag", "batch"])
@pytest.mark.xfail(strict=True, reason="measured with the shared gyro bias model, the extrinsic translation read as the "
                   "camera's position in IMU axes and twist sample end (docs/vislam_real_drives.md section 16): iSAM2 "
                   "4.313 m, batch 4.641, fixed-lag 4.498, all above the EKF's 2.392 and the 3.0 m target (translation "
                   "as stored, twist start: 2.777 / 3.241 / 2.711 vs EKF 2.924). Section 17: the graph's own optimum "
                   "(iSAM2 relinearised to convergence 4.640 m = batch) carries a vertical error (iSAM2 z 3.71 vs EKF "
                   "1.75 m) that no pixel sigma (1.5-4 px), robust kernel, bias setting or the GT-free re-measured "
                   "noise removes; the EKF with Cartesian landmarks has the same tilt (5.249 m)")
def test_smoother_meets_the_target_below_the_filter(ekf, smoothers, kind):
    ate_m = smoothers(kind)[1]
    assert ate_m <= TARGET_SMOOTHER_ATE_M and ate_m < ekf[1], (kind, ate_m, ekf[1])

"""``dataset.twist_sample``: which twist sample of an ECE 276A file carries the motion from frame k to k+1.

On a generated file: 'end' hands every estimator the stored sample of frame k+1 for the interval (k, k+1), before
``max_frames`` truncates. On the 2019 files (need the data): without ground truth, the next frame's pixels of each
track are predicted better from the sample at the END of the interval; against ground truth (evaluation only) the
gyro error shrinks 2.4-4x; and the gyro-bias model's EKF, which on 2019/0042 locks a z bias of -12 mrad/s onto the
turn at the start of the drive with the stored alignment, no longer does (docs/vislam_real_drives.md section 15).
Simulator controls in the 2019 files' regime (6 features per frame, Cartesian landmarks): the bias model recovers a
gyro offset and costs little without one; a drive stored with its twist at the interval end costs every run read as
stored and is the aligned run when read as 'end'.
"""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from app.core.estimator import run_estimator
from app.core.trajectory_metrics import ate
from app.experiment import load_config
from app.vislam.config import Ece276aDatasetConfig, ViSimDatasetConfig, VislamEkfConfig, VislamNoiseConfig
from app.vislam.data.simulator import CAM_T_IMU_STORED_ECE276A, simulate
from app.vislam.ekf import ViSlamEkf
from app.vislam.pipeline import (ground_truth_in_estimate_world, load_ece276a_sequence, load_vislam_dataset,
                                 make_estimator, twist_from_interval_end)
from conftest import data_root_path, require_data
from factors.se3 import exp_se3, inv_se3, log_so3
from factors.stereo import predict_next_observation

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
DRIVES_2019 = ("2019_0027", "2019_0020", "2019_0042")
# GT-free: median |uL - predicted uL| with the sample at the end of the interval over the one at its start,
# at most this ratio; measured with the shipped extrinsic (the camera's position in IMU axes, section 16)
# 0.211 / 0.580 = 0.36 (2019/0027), 0.394 / 0.596 = 0.66 (2019/0020), 0.791 / 0.940 = 0.84 (2019/0042); with the
# translation as stored 0.283 / 0.646 = 0.44, 0.433 / 0.612 = 0.71, 0.759 / 0.890 = 0.85
PREDICTION_RATIO_MAX = 0.9
# evaluation only: RMS over the three axes of (gyro - ground-truth rate) with 'end' over 'start', at most;
# measured 0.24 (2019/0027), 0.41 (2019/0020), 0.26 (2019/0042)
GYRO_ERROR_RATIO_MAX = 0.5
# tracks whose disparity is at least this are predicted (a point in front of the pair) [px]
MIN_DISPARITY_PX = 1.0
# 2019/0042 with the gyro-bias model (prior 0.01 rad/s): the EKF's final z bias [rad/s]. Stored alignment:
# measured -0.01205 +- 0.00026 (the first 60 frames' turn, where gyro(k) - ground truth is -8 to -12 mrad/s);
# 'end': +0.00167 +- 0.00030
LOCKED_BIAS_MIN_RADPS = 0.01
ALIGNED_BIAS_MAX_RADPS = 0.003
BIAS_PRIOR_RADPS = 0.01
# simulator controls in the 2019 files' regime (6 features per frame, Cartesian landmarks as their configs), 20 s:
# a gyro offset of the 2020 file's size; the bias within this many of its own sigmas of the truth (measured 0.1-1.5
# seeds 0-1, offset and none); with no offset the bias state costs at most this factor of ATE (measured 1.15 / 1.08)
SIM_SEEDS = (0, 1)
SIM_OFFSET_RADPS = np.array([0.004, -0.005, 0.005])
SIM_BIAS_SIGMAS = 3.0
SIM_FREE_BIAS_COST = 1.25
# a simulated drive stored with each twist at the end of its interval, read as stored: the bias EKF's ATE at least
# this factor of the aligned run's (measured 0.643 / 0.229 = 2.8 seed 0, 0.456 / 0.240 = 1.9 seed 1)
SIM_MISALIGNED_COST = 1.5


def _write(path: Path, T: int = 8, M: int = 3) -> Path:
    rng = np.random.default_rng(0)
    F = rng.uniform(10, 500, (4, M, T))
    np.savez(path, time_stamps=(1e9 + 0.1 * np.arange(T))[None], linear_velocity=rng.normal(size=(3, T)),
             rotational_velocity=rng.normal(size=(3, T)), features=F,
             K=np.array([[700, 0, 600], [0, 700, 180], [0, 0, 1.0]]), b=np.array(0.5),
             cam_T_imu=CAM_T_IMU_STORED_ECE276A)
    return path


def test_interval_end_hands_each_frame_the_next_frames_twist(tmp_path):
    _write(tmp_path / "d.npz")
    start = load_ece276a_sequence(Ece276aDatasetConfig(path="d.npz", twist_sample="start"), tmp_path)
    end = load_ece276a_sequence(Ece276aDatasetConfig(path="d.npz", twist_sample="end"), tmp_path)
    for name in ("linear_velocity_mps", "angular_velocity_radps"):
        a, b = getattr(start, name), getattr(end, name)
        assert np.array_equal(b[:-1], a[1:]) and np.array_equal(b[-1], a[-1])
        assert not np.array_equal(a, b)
    assert np.array_equal(start.stamps_s, end.stamps_s)
    assert all(np.array_equal(x, y) for x, y in zip(start.obs_z, end.obs_z))
    # shifted before truncation: the last interval of a 4-frame cut still gets the stored sample of frame 4
    cut = load_ece276a_sequence(Ece276aDatasetConfig(path="d.npz", twist_sample="end", max_frames=4), tmp_path)
    assert cut.num_frames == 4 and np.array_equal(cut.angular_velocity_radps[3], start.angular_velocity_radps[4])
    assert end.info["twist_sample"].startswith("end")


def _sequence(drive: str, sample: str, overrides=()):
    root = data_root_path()
    cfg = load_config(CONFIGS / f"vislam_ece276a_{drive}.yaml", [f"dataset.twist_sample={sample}", *overrides])
    require_data(root / cfg.dataset.path, f"ECE 276A {drive} file")
    require_data(root / cfg.dataset.ground_truth, "KITTI odometry poses")
    return cfg, load_vislam_dataset(cfg, root)


def _median_next_pixel_error(seq) -> float:
    """GT-free: |uL - predicted uL| of every track seen in consecutive frames, predicted from its previous
    observation and the twist the sequence assigns to the interval (repeated frames skipped); the median."""
    errs = []
    for k in range(seq.num_frames - 1):
        _, a, b = np.intersect1d(seq.obs_ids[k], seq.obs_ids[k + 1], return_indices=True)
        z0, z1 = seq.obs_z[k][a], seq.obs_z[k + 1][b]
        if not len(a) or np.array_equal(z0, z1):
            continue
        ok = z0[:, 0] - z0[:, 2] >= MIN_DISPARITY_PX
        tau = seq.stamps_s[k + 1] - seq.stamps_s[k]
        E = exp_se3(tau * np.r_[seq.linear_velocity_mps[k], seq.angular_velocity_radps[k]])
        z_hat = predict_next_observation(seq.calib, seq.T_c_i, E, z0[ok])[0]
        errs.append(np.abs(z1[ok, 0] - z_hat[:, 0]))
    e = np.concatenate(errs)
    return float(np.median(e[np.isfinite(e)]))


def _gyro_error_rms(data) -> float:
    """Evaluation only: RMS over frames and axes of the gyro sample assigned to (k, k+1) minus the ground-truth
    body rate of that interval [rad/s]."""
    seq, T = data.sequence, data.ground_truth.T_w_i
    n = min(len(T), seq.num_frames) - 1
    e = [seq.angular_velocity_radps[k] - log_so3((inv_se3(T[k]) @ T[k + 1])[:3, :3])
         / (seq.stamps_s[k + 1] - seq.stamps_s[k]) for k in range(n)]
    return float(np.sqrt(np.mean(np.square(e))))


@pytest.mark.parametrize("drive", DRIVES_2019)
def test_the_next_pixels_fit_the_sample_at_the_end_of_the_interval(drive):
    start = _median_next_pixel_error(_sequence(drive, "start")[1].sequence)
    end = _median_next_pixel_error(_sequence(drive, "end")[1].sequence)
    assert end < PREDICTION_RATIO_MAX * start, (drive, start, end)


@pytest.mark.parametrize("drive", DRIVES_2019)
def test_the_gyro_error_against_ground_truth_shrinks_with_the_end_sample(drive):
    start = _gyro_error_rms(_sequence(drive, "start")[1])
    end = _gyro_error_rms(_sequence(drive, "end")[1])
    assert end < GYRO_ERROR_RATIO_MAX * start, (drive, start, end)


def _bias_ekf(sample: str):
    # the extrinsic translation as stored, the reading these figures were measured with (section 15): with the
    # camera at its position in IMU axes (the shipped configs, section 16) the yaw bias follows the lever arm
    # instead, 'end' z -0.00440 +- 0.00028 rad/s and the EKF 17.677 m (dead reckoning 1.714)
    cfg, data = _sequence("2019_0042", sample, [f"noise.gyro_bias_prior_sigma_radps={BIAS_PRIOR_RADPS}",
                                                "dataset.extrinsic_translation=as_stored"])
    r = run_estimator(make_estimator("ekf_vislam", cfg), data.sequence)
    T_gt = ground_truth_in_estimate_world(data.sequence, data.ground_truth)[0]
    dr = run_estimator(make_estimator("dead_reckoning", cfg), data.sequence)
    return (np.array(r.extra["gyro_bias_radps"]), ate(r.stamps_s, r.poses, data.ground_truth.stamps_s, T_gt)["rmse_m"],
            ate(dr.stamps_s, dr.poses, data.ground_truth.stamps_s, T_gt)["rmse_m"])


def test_the_bias_model_no_longer_locks_the_start_turns_misalignment():
    b_start = _bias_ekf("start")[0]
    b_end = _bias_ekf("end")[0]
    assert b_start[2] < -LOCKED_BIAS_MIN_RADPS, b_start   # the defect, as measured with the stored alignment
    assert np.all(np.abs(b_end) < ALIGNED_BIAS_MAX_RADPS), b_end


@pytest.mark.xfail(strict=True, reason="measured (extrinsic translation as stored): with twist_sample end the bias-model "
                   "EKF on 2019/0042 gives 10.878 m (dead reckoning 1.696 m); stored alignment 27.568 m "
                   "(docs/vislam_real_drives.md section 15); with the shipped camera-position reading 17.677 m vs 1.714 "
                   "(section 16)")
def test_the_bias_model_ekf_beats_dead_reckoning_on_2019_0042():
    _, ekf, dr = _bias_ekf("end")
    assert ekf <= dr, (ekf, dr)


def _sim(seed: int):
    seq, gt = simulate(ViSimDatasetConfig(duration_s=20.0, num_landmarks=600, max_features_per_frame=6,
                                          velocity_noise_mps=0.3, velocity_noise_radps=0.01), seed)
    return seq, gt, ground_truth_in_estimate_world(seq, gt)[0]


def _sim_ekf(seq, gt, T_gt, bias: float | None):
    n = VislamNoiseConfig(sigma_px=1.5, motion_sigma_v_mps=0.3, motion_sigma_w_radps=0.01,
                          gyro_bias_prior_sigma_radps=bias)
    r = ViSlamEkf("ekf", n, VislamEkfConfig(landmark_param="cartesian")).run(seq)
    return r, ate(r.stamps_s, r.poses, gt.stamps_s, T_gt)["rmse_m"]


@pytest.mark.parametrize("seed", SIM_SEEDS)
def test_simulator_few_features_the_bias_recovers_an_offset_and_costs_little_without_one(seed):
    seq, gt, T_gt = _sim(seed)
    offset = dataclasses.replace(seq, angular_velocity_radps=seq.angular_velocity_radps + SIM_OFFSET_RADPS)
    for s, truth in ((seq, np.zeros(3)), (offset, SIM_OFFSET_RADPS)):
        r, _ = _sim_ekf(s, gt, T_gt, BIAS_PRIOR_RADPS)
        err = np.array(r.extra["gyro_bias_radps"]) - truth
        assert np.all(np.abs(err) < SIM_BIAS_SIGMAS * np.array(r.extra["gyro_bias_sigma_radps"])), (seed, truth, err)
    with_bias = _sim_ekf(seq, gt, T_gt, BIAS_PRIOR_RADPS)[1]
    without = _sim_ekf(seq, gt, T_gt, None)[1]
    assert with_bias < SIM_FREE_BIAS_COST * without, (with_bias, without)


@pytest.mark.parametrize("seed", SIM_SEEDS)
def test_simulator_twist_stored_at_the_interval_end_costs_unless_read_as_end(seed):
    seq, gt, T_gt = _sim(seed)
    v, w = seq.linear_velocity_mps, seq.angular_velocity_radps
    stored_end = dataclasses.replace(seq, linear_velocity_mps=np.concatenate([v[:1], v[:-1]]),
                                     angular_velocity_radps=np.concatenate([w[:1], w[:-1]]))
    aligned_r, aligned = _sim_ekf(seq, gt, T_gt, BIAS_PRIOR_RADPS)
    misread = _sim_ekf(stored_end, gt, T_gt, BIAS_PRIOR_RADPS)[1]
    read_end_r, read_end = _sim_ekf(twist_from_interval_end(stored_end), gt, T_gt, BIAS_PRIOR_RADPS)
    assert misread > SIM_MISALIGNED_COST * aligned, (misread, aligned)
    # the true last sample is lost in the storage (frame T-1 has no interval): the poses are the aligned ones
    assert np.array_equal(read_end_r.poses, aligned_r.poses) and read_end == aligned

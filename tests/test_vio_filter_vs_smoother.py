"""Filter vs smoother on one short EuRoC V1_01 slice: the MSCKF and iSAM2 from the same static-start state on the
same measurements. Both far below IMU-only integration, the smoother at most a named fraction of the filter's
ATE, and their final poses (and biases) agree within what their own covariances allow."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from scipy.stats import chi2

from app.core.estimator import run_estimator
from app.vislam.config import VioConfig
from app.vislam.data.euroc import load_eqvio, load_euroc_ground_truth
from app.vislam.msckf import Msckf
from app.vislam.msckf_config import MsckfConfig
from app.vislam.vio_init import static_start_init
from app.vislam.vio_pipeline import match_ground_truth, yaw_aligned_ate
from app.vislam.vio_smoothers import ImuOnly, VioIsam2
from conftest import data_root_path, require_data
from factors.se3 import inv_se3, log_se3
from test_vio_smoother import NOISE, SLICE_FRAMES  # the smoother tests' slice (8 s) and noise

STILL_S = 4.0  # the static-start window of configs/vio_euroc_v1_01.yaml
GRAVITY_MPS2 = 9.81
# measured on the 8 s slice (yaw-aligned ATE): imu_only 0.089 m, msckf 0.0129 m, vio_isam2 0.0037 m
IMU_ONLY_OVER_EITHER_MIN = 4.0      # imu_only ATE at least this many times each estimator's (measured 6.9, 24)
SMOOTHER_OVER_FILTER_MAX = 0.5      # the smoother's ATE at most this share of the filter's (measured 0.29)
POSE_AGREEMENT_QUANTILE = 0.99      # chi-square quantile (6 dof) for the Mahalanobis distance of the final poses
BIAS_AGREEMENT_SIGMAS = 3.0         # per-axis final bias difference within this many sigma of the summed variance
                                    # (measured at most 0.38 accel, 0.52 gyro)
SAME_START_TOL = 1e-9               # the filters' first poses are the initial state itself (double rounding)
PRIOR_SIGMAS = 3.0                  # the smoother's smoothed first pose within this many prior sigmas of it
                                    # (measured: 0 m, tilt 0.0019 rad of the 0.01 rad prior)


@pytest.fixture(scope="module")
def slice_runs():
    gt = load_euroc_ground_truth(require_data(data_root_path() / "euroc_mav/V1_01_easy/groundtruth_20hz.csv",
                                              "EuRoC V1_01 ground truth"))
    seq = load_eqvio(gtsam.findExampleDataFile("eqvio_processed_30s.csv")).truncated(SLICE_FRAMES)
    init = static_start_init(seq, STILL_S, GRAVITY_MPS2)
    runs = {"imu_only": run_estimator(ImuOnly("imu_only", NOISE, VioConfig(), init), seq),
            "msckf": run_estimator(Msckf("msckf", NOISE, MsckfConfig(), init), seq),
            "vio_isam2": run_estimator(VioIsam2("vio_isam2", NOISE, VioConfig(), init), seq)}
    j = match_ground_truth(seq.stamps_s, gt)
    assert np.all(j >= 0)
    ates = {n: yaw_aligned_ate(r.poses, gt.T_w_i[j])[0] for n, r in runs.items()}
    return seq, init, runs, ates


def test_same_slice_and_start(slice_runs):
    """The filters' first pose is the initial state; the smoother's is its smoothed estimate, held by the same
    initial-state prior: within PRIOR_SIGMAS of it."""
    seq, init, runs, _ = slice_runs
    for r in runs.values():
        assert len(r.poses) == seq.num_frames == SLICE_FRAMES
    for name in ("imu_only", "msckf"):
        assert np.allclose(runs[name].poses[0], init.T_w_i0, atol=SAME_START_TOL), name
    e = log_se3(inv_se3(init.T_w_i0) @ runs["vio_isam2"].poses[0])
    assert np.all(np.abs(e[:3]) <= PRIOR_SIGMAS * NOISE.prior_sigma_m), e
    assert np.all(np.abs(e[3:]) <= PRIOR_SIGMAS * NOISE.prior_sigma_rad), e


def test_both_far_below_imu_only_and_the_smoother_below_the_filter(slice_runs):
    _, _, _, a = slice_runs
    assert a["imu_only"] > IMU_ONLY_OVER_EITHER_MIN * a["msckf"], a
    assert a["imu_only"] > IMU_ONLY_OVER_EITHER_MIN * a["vio_isam2"], a
    assert a["vio_isam2"] <= SMOOTHER_OVER_FILTER_MAX * a["msckf"], a


def test_final_poses_agree_within_their_covariances(slice_runs):
    """At the last keyframe (where the smoother's covariance is its own marginal, not a copied one): the body-frame
    difference log(T_s^-1 T_f) = [v; w] under P_f + P_s (the covariance of the difference of independent errors;
    their shared measurements only make the true one smaller) is below the chi-square quantile."""
    _, _, runs, _ = slice_runs
    f, s = runs["msckf"], runs["vio_isam2"]
    k = s.extra["keyframe_indices"][-1]
    assert k >= SLICE_FRAMES - 3  # the last keyframe is at the end of the slice
    d = log_se3(inv_se3(s.poses[k]) @ f.poses[k])
    S = f.pose_covs[k] + s.pose_covs[k]
    m2 = float(d @ np.linalg.solve(S, d))
    assert m2 < chi2.ppf(POSE_AGREEMENT_QUANTILE, 6), (m2, d)  # measured 1.43
    # and the difference is not zero: the two estimators did not return one solution
    assert np.linalg.norm(d[:3]) > 1e-4


def test_final_biases_agree_within_their_sigmas(slice_runs):
    _, _, runs, _ = slice_runs
    f, s = runs["msckf"].extra, runs["vio_isam2"].extra
    for part, unit in (("accel", "mps2"), ("gyro", "radps")):
        diff = np.asarray(f[f"{part}_bias_{unit}"]) - np.asarray(s[f"final_{part}_bias_{unit}"])
        sigma = np.hypot(f[f"{part}_bias_sigma_{unit}"], s[f"final_{part}_bias_sigma_{unit}"])
        assert np.all(np.abs(diff) <= BIAS_AGREEMENT_SIGMAS * sigma), (part, diff / sigma)

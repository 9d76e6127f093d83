"""The VI EKF's gyro bias state (``noise.gyro_bias_prior_sigma_radps``): its motion Jacobian against central
differences, the executed prediction uses it, a constant gyro offset added to a simulated drive is recovered and
its cost removed, and a noise-free run still tracks the ground truth exactly."""
import dataclasses

import numpy as np
import pytest

from app.core.trajectory_metrics import ate
from app.vislam.config import ViSimDatasetConfig, VislamEkfConfig, VislamExperimentConfig, VislamNoiseConfig
from app.vislam.data.simulator import simulate
from app.vislam.ekf import ViSlamEkf
from app.vislam.pipeline import ground_truth_in_estimate_world
from factors.se3 import exp_se3, inv_se3, log_se3

# central-difference step [rad/s] and tolerance relative to the largest entry (entries ~tau = 0.1 s times
# O(|t_w|) for the world-frame translation error; truncation O(eps^2): measured agreement < 1e-8 relative)
FD_EPS = 1e-6
J_REL_TOL = 1e-6
# the bias estimate at which the Jacobian is checked [rad/s] (not zero, so the corrected twist matters)
BIAS_AT = np.array([0.02, -0.03, 0.01])
# the executed prediction's pose-bias covariance reproduced from the tested Jacobian: round-off
REPRO_TOL = 1e-12
# the offset added to the simulated gyro [rad/s, body axes]: of the order of the 2020 ECE 276A file's (~0.005,
# docs/vislam_real_drives.md section 10)
GYRO_OFFSET_RADPS = np.array([0.004, -0.005, 0.005])
PRIOR_SIGMA_RADPS = 0.01
# recovered offset: within this many of the filter's own sigmas per axis (measured 0.5-1.7 sigma, seeds 0-2, 20 s)
BIAS_SIGMAS = 3.0
# ATE with the offset: the bias-state filter must stay within this factor of its own ATE without the offset
# (measured 0.99-1.01 over seeds 0-2 of 20 s), the filter without the state must not (seed 1: 0.208 vs 0.168 m)
OFFSET_COST_RATIO = 1.1
OFFSET_SEED = 1
EXACT_POS_M = 1e-5


def _noise(sigma_px=1.0, sigma_v=0.3, sigma_w=0.01, **bias):
    return VislamNoiseConfig(sigma_px=sigma_px, motion_sigma_v_mps=sigma_v, motion_sigma_w_radps=sigma_w, **bias)


def _bias_filter():
    seq, _ = simulate(ViSimDatasetConfig(duration_s=2.0, num_landmarks=400, max_features_per_frame=40,
                                         outlier_prob=0.0, velocity_noise_mps=0.3, velocity_noise_radps=0.01), 2)
    ekf = ViSlamEkf("ekf", _noise(gyro_bias_prior_sigma_radps=PRIOR_SIGMA_RADPS), VislamEkfConfig())
    frames = list(seq)
    ekf.start(seq)
    for k in range(5):
        ekf.step(k, frames[k])
    ekf.b_w = BIAS_AT.copy()
    return ekf, frames


def test_bias_jacobian_matches_central_differences():
    ekf, frames = _bias_filter()
    T0, u, tau = ekf.T_w_i.copy(), frames[5].twist, frames[6].stamp_s - frames[5].stamp_s
    u_c = u - np.r_[np.zeros(3), ekf.b_w]

    def moved(db):  # the pose predicted with the bias error db, as a world-frame error of the estimate
        return T0 @ exp_se3(tau * (u_c - np.r_[np.zeros(3), db]))

    T1 = moved(np.zeros(3))
    cols = []
    for i in range(3):
        d = np.zeros(3)
        d[i] = FD_EPS
        cols.append((log_se3(moved(d) @ inv_se3(T1)) - log_se3(moved(-d) @ inv_se3(T1))) / (2 * FD_EPS))
    B_num = np.stack(cols, axis=1)
    ekf.T_w_i = T1
    B = ekf.bias_jacobian(tau, u_c)
    rel = np.abs(B - B_num).max() / np.abs(B_num).max()
    assert rel < J_REL_TOL, rel
    # control: without the right Jacobian of the step (J_r = I) the check fails
    from factors.se3 import adjoint
    rel_wrong = np.abs(-tau * adjoint(T1)[:, 3:6] - B_num).max() / np.abs(B_num).max()
    assert rel_wrong > 100 * J_REL_TOL, rel_wrong


def test_executed_prediction_moves_the_pose_bias_covariance_by_the_jacobian():
    ekf, frames = _bias_filter()
    tau, u = frames[6].stamp_s - frames[5].stamp_s, frames[5].twist
    ib = slice(ekf.ib, ekf.ib + 3)
    P0 = ekf.P.copy()
    ekf.predict(tau, u)
    B = ekf.bias_jacobian(tau, u - np.r_[np.zeros(3), BIAS_AT])
    # Phi = I + G B e_b^T: the pose rows of the pose-bias block gain B P_bb (the noise does not touch it)
    assert np.abs(ekf.P[:6, ib] - (P0[:6, ib] + B @ P0[ib, ib])).max() < REPRO_TOL
    assert np.abs(ekf.P[ib, ib] - P0[ib, ib]).max() < REPRO_TOL  # constant bias (walk 0)
    assert np.abs(B @ P0[ib, ib]).max() > 1e3 * REPRO_TOL  # the check is not vacuous


def test_bias_state_recovers_a_gyro_offset():
    seq, gt = simulate(ViSimDatasetConfig(duration_s=20.0, num_landmarks=600, max_features_per_frame=60,
                                          velocity_noise_mps=0.3, velocity_noise_radps=0.01), OFFSET_SEED)
    biased = dataclasses.replace(seq, angular_velocity_radps=seq.angular_velocity_radps + GYRO_OFFSET_RADPS)
    T_gt = ground_truth_in_estimate_world(seq, gt)[0]

    def run(s, **kw):
        r = ViSlamEkf("ekf", _noise(1.5, **kw), VislamEkfConfig()).run(s)
        return r, ate(r.stamps_s, r.poses, gt.stamps_s, T_gt)["rmse_m"]

    r_b, ate_b = run(biased, gyro_bias_prior_sigma_radps=PRIOR_SIGMA_RADPS)
    _, ate_plain = run(biased)
    _, ate_clean = run(seq, gyro_bias_prior_sigma_radps=PRIOR_SIGMA_RADPS)
    err = np.array(r_b.extra["gyro_bias_radps"]) - GYRO_OFFSET_RADPS
    assert np.all(np.abs(err) < BIAS_SIGMAS * np.array(r_b.extra["gyro_bias_sigma_radps"])), err
    assert ate_b < OFFSET_COST_RATIO * ate_clean, (ate_b, ate_clean)
    assert ate_plain > OFFSET_COST_RATIO * ate_clean, (ate_plain, ate_clean)


@pytest.mark.parametrize("clone", [False, True])
def test_bias_filter_noise_free_tracks_ground_truth_exactly(clone):
    seq, gt = simulate(ViSimDatasetConfig(duration_s=6.0, num_landmarks=400, max_features_per_frame=40, sigma_px=1e-9,
                                          outlier_prob=0.0, velocity_noise_mps=0.0, velocity_noise_radps=0.0), 1)
    gt_T = ground_truth_in_estimate_world(seq, gt)[0]
    r = ViSlamEkf("ekf", _noise(1e-3, 1e-3, 1e-4, gyro_bias_prior_sigma_radps=PRIOR_SIGMA_RADPS),
                  VislamEkfConfig(first_observation_clone=clone)).run(seq)
    assert r.extra["updates_used"] > 1000 and r.extra["gated_observations"] == 0
    assert np.linalg.norm(r.poses[:, :3, 3] - gt_T[:, :3, 3], axis=1).max() < EXACT_POS_M
    assert np.abs(r.extra["gyro_bias_radps"]).max() < EXACT_POS_M


def test_bias_keys_are_validated():
    with pytest.raises(ValueError, match="pose_error"):
        ViSlamEkf("ekf", _noise(gyro_bias_prior_sigma_radps=0.01), VislamEkfConfig(pose_error="report"))
    with pytest.raises(ValueError, match="gyro_bias_walk"):
        VislamNoiseConfig(gyro_bias_walk_radps_per_sqrt_s=1e-4)
    base = {"experiment": "x", "dataset": {"kind": "vi_sim"}, "noise": {"gyro_bias_prior_sigma_radps": 0.01}}
    with pytest.raises(ValueError, match="pose_error"):
        VislamExperimentConfig(**base, ekf={"pose_error": "report"}, estimators=["ekf_vislam"])
    with pytest.raises(ValueError, match="applies only to the estimators"):
        VislamExperimentConfig(**base, estimators=["dead_reckoning", "isam2_preint"])
    assert VislamExperimentConfig(**base, ekf={"pose_error": "report"}, estimators=["isam2"]).noise == \
        VislamNoiseConfig(gyro_bias_prior_sigma_radps=0.01)  # the graphs alone need no EKF error form

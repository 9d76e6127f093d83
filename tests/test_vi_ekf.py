"""EKF prediction vs closed-form constant-twist integration; short simulated run: EKF and graphs beat DR."""
import dataclasses

import numpy as np
import pytest

from app.vislam.data.simulator import ViSimParams, simulate
from app.vislam.ekf import DeadReckoning, ViEkfParams, ViSlamEkf
from app.vislam.smoothers import ViBatch, ViGraphParams, ViIsam2
from app.core.consistency import nees_band
from app.core.trajectory_metrics import ate
from app.vislam.pipeline import POSE_DOF, pose_nees
from factors.se3 import adjoint, curly_hat, exp_se3
from scipy.linalg import expm


def test_prediction_matches_constant_twist():
    seq = simulate(ViSimParams(seed=0, duration_s=2.0, num_landmarks=10))
    u = np.array([5.0, 0.2, -0.1, 0.01, -0.02, 0.3])
    n = seq.num_frames
    seq = dataclasses.replace(seq, linear_velocity_mps=np.tile(u[:3], (n, 1)), angular_velocity_radps=np.tile(u[3:], (n, 1)))
    p = ViEkfParams()
    r = DeadReckoning("dr", p).run(seq)
    t = seq.stamps_s[-1]
    assert np.allclose(r.poses[-1], seq.T_w_i0 @ exp_se3(t * u), atol=1e-9)
    # covariance: closed form of Sigma' = A Sigma A^T + W with A = expm(-tau curly_hat(u))
    tau = seq.stamps_s[1] - seq.stamps_s[0]
    A = expm(-tau * curly_hat(u))
    assert np.allclose(A, adjoint(exp_se3(-tau * u)), atol=1e-12)
    P = r.pose_covs[0].copy()
    W = np.diag(np.r_[np.full(3, (tau * p.sigma_v_mps) ** 2), np.full(3, (tau * p.sigma_w_radps) ** 2)])
    for _ in range(n - 1):
        P = A @ P @ A.T + W
    assert np.allclose(r.pose_covs[-1], P, rtol=1e-6)


IMPROVEMENT = 1.4  # visual constraints must remove 30% of the drift (measured 2.0x iSAM2, 1.95x batch)
# the preintegration graph does not use the body velocities at all; its raw IMU (accel bias 0.05 m/s^2,
# random walk) is a weaker motion source than those velocities, so it is held to less (measured 1.79x)
PREINT_IMPROVEMENT = 1.2


def _short_run():
    seq = simulate(ViSimParams(seed=3, duration_s=12.0, num_landmarks=600, max_features_per_frame=60,
                               velocity_noise_mps=0.3, velocity_noise_radps=0.01))
    ep = ViEkfParams(sigma_px=1.0, sigma_v_mps=0.3, sigma_w_radps=0.01)
    gp = ViGraphParams(sigma_px=1.0, sigma_v_mps=0.3, sigma_w_radps=0.01)
    return seq, ep, gp


def _ate(seq, r):
    return ate(seq.stamps_s, r.poses, seq.gt_stamps_s, seq.gt_T_w_i)["rmse_m"]


def test_graphs_beat_dead_reckoning():
    seq, ep, gp = _short_run()
    dr = _ate(seq, DeadReckoning("dr", ep).run(seq))
    for est, gain in ((ViIsam2("isam2", gp), IMPROVEMENT), (ViBatch("batch", gp), IMPROVEMENT),
                      (ViIsam2("isam2_preint", gp, True), PREINT_IMPROVEMENT)):
        e = _ate(seq, est.run(seq))
        assert e * gain < dr, (est.name, e, dr)


# The EKF initialises each landmark from ONE stereo frame with the linearised triangulation covariance;
# at 20-60 m (disparity 6-19 px) that Gaussian is skewed and the linearisation error is not in the
# model. Inflating the filter's pixel sigma by this factor over the true 1 px absorbs it (measured:
# NEES 10.4 at 1.0x, 7.7 at 1.25x, 6.3 at 1.5x over the 4 seeds below; documented in docs/vislam.md).
PIXEL_NOISE_INFLATION = 1.5
# The EKF must remove at least this fraction of dead reckoning's mean ATE over the seeds (measured 30%).
EKF_MIN_GAIN = 0.15
NEES_SEEDS = (0, 1, 2, 3)


def _seeded_runs(ekf_kw):
    out = []
    for seed in NEES_SEEDS:
        seq = simulate(ViSimParams(seed=seed, duration_s=12.0, num_landmarks=600, max_features_per_frame=60,
                                   velocity_noise_mps=0.3, velocity_noise_radps=0.01))
        ep = ViEkfParams(sigma_v_mps=0.3, sigma_w_radps=0.01, **ekf_kw)
        out.append((seq, DeadReckoning("dr", ep).run(seq), ViSlamEkf("ekf", ep).run(seq)))
    return out


# "exact" = round-off of the closed-form log/exp of the interval twists (~1e-6 m over 6 s, measured 3.6e-6);
# a real error (wrong sign/frame) gives centimetres after one frame.
EXACT_POS_M = 1e-5
EXACT_ROT = 1e-7
EXACT_LANDMARK_M = 1e-4  # landmarks up to 60 m away: depth error ~ (Z^2 / f b) * pose round-off


@pytest.mark.parametrize("pose_error,iterations", [("invariant", 1), ("report", 1), ("invariant", 3)])
def test_ekf_noise_free_tracks_ground_truth_exactly(pose_error, iterations):
    """No pixel/velocity noise, no outliers: poses and landmarks must match ground truth."""
    seq = simulate(ViSimParams(seed=1, duration_s=6.0, num_landmarks=400, max_features_per_frame=40,
                               sigma_px=1e-9, outlier_prob=0.0, velocity_noise_mps=0.0, velocity_noise_radps=0.0))
    r = ViSlamEkf("ekf", ViEkfParams(sigma_px=1e-3, sigma_v_mps=1e-3, sigma_w_radps=1e-4,
                                     pose_error=pose_error, iterations=iterations)).run(seq)
    assert r.extra["updates_used"] > 1000 and r.extra["gated_observations"] == 0
    pos_err = np.linalg.norm(r.poses[:, :3, 3] - seq.gt_T_w_i[:, :3, 3], axis=1)
    rot_err = np.linalg.norm(r.poses[:, :3, :3] - seq.gt_T_w_i[:, :3, :3], axis=(1, 2))
    assert pos_err.max() < EXACT_POS_M and rot_err.max() < EXACT_ROT
    lm = np.array([r.landmarks[j] - seq.gt_landmarks_w[j] for j in r.landmarks])
    assert np.abs(lm).max() < EXACT_LANDMARK_M


def test_ekf_consistent_and_beats_dead_reckoning():
    """Seed-averaged NEES (then averaged over time: a looser check than per step, the steps are correlated)
    inside the two-sided 95% chi-square band of the seed average; mean ATE clearly below dead reckoning."""
    # calibrated for the Cartesian landmark; inverse depth (lower ATE, 0.083 vs 0.146 m DR) is NOT yet
    # consistent at this inflation: NEES 10.6 at 1.5x, 8.0 at 2x (docs/vislam.md, open item)
    runs = _seeded_runs(dict(sigma_px=PIXEL_NOISE_INFLATION * 1.0, landmark_param="cartesian"))
    nees = np.mean([pose_nees(r.poses[1:], s.gt_T_w_i[1:], r.pose_covs[1:]) for s, _, r in runs], axis=0)
    lo, hi = nees_band(POSE_DOF, len(runs))
    assert lo < nees.mean() < hi, (nees.mean(), lo, hi)
    dr = np.mean([_ate(s, d) for s, d, _ in runs])
    ekf = np.mean([_ate(s, r) for s, _, r in runs])
    assert ekf < (1 - EKF_MIN_GAIN) * dr, (ekf, dr)


# Scale bias with EXACT velocities (filter told sigma_v 0.3 m/s, so vision dominates), no outliers, 12 s.
# The Cartesian single-frame triangulation is skewed/biased at 20-60 m (depth ~ 1/disparity): the
# trajectory comes out short by SCALE_BIAS_CARTESIAN_MIN or more (measured +0.60 %); the inverse-depth
# landmark (linear in the pixels, exact Gaussian prior) must stay within SCALE_BIAS_MAX of 1 (measured
# +0.16 %: the rest is the EKF's update linearisation, it shrinks with sigma_px^2) and remove most of the
# Cartesian bias (SCALE_BIAS_RATIO). 30 s runs, 4 seeds: Cartesian +0.64..0.72 %, inverse depth +0.07..0.16 %.
SCALE_BIAS_CARTESIAN_MIN = 0.004
SCALE_BIAS_MAX = 0.0025
SCALE_BIAS_RATIO = 0.4
BIAS_SEEDS = (1, 2, 3)  # seeds 1-3 measured: Cartesian median +0.58 %, inverse depth +0.12 %


def _sim3_scale(P, G):
    """Umeyama scale s with s * est ~ GT (s > 1: the estimate is too short)."""
    A, B = P[:, :3, 3], G[:, :3, 3]
    A0, B0 = A - A.mean(0), B - B.mean(0)
    U, S, Vt = np.linalg.svd(B0.T @ A0 / len(A))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    return float((S * np.diag(D)).sum() / A0.var(0).sum())


@pytest.mark.slow
def test_inverse_depth_removes_scale_bias():
    """Medians over seeds: single realisations scatter (seeds 1..6, 12 s: Cartesian +0.20..+0.65 %, median
    +0.53 %; inverse depth -0.38..+0.36 %, median +0.13 %)."""
    kw = dict(sigma_px=1.0, sigma_v_mps=0.3, sigma_w_radps=0.01, max_depth_m=1e3)
    s = {"cartesian": [], "inverse_depth": []}
    for seed in BIAS_SEEDS:
        seq = simulate(ViSimParams(seed=seed, duration_s=12.0, num_landmarks=800, outlier_prob=0.0,
                                   velocity_noise_mps=0.0, velocity_noise_radps=0.0))
        for lp in s:
            s[lp].append(_sim3_scale(ViSlamEkf("ekf", ViEkfParams(landmark_param=lp, **kw)).run(seq).poses,
                                     seq.gt_T_w_i) - 1)
    med = {lp: float(np.median(v)) for lp, v in s.items()}
    assert med["cartesian"] > SCALE_BIAS_CARTESIAN_MIN, s
    assert abs(med["inverse_depth"]) < SCALE_BIAS_MAX, s
    assert abs(med["inverse_depth"]) < SCALE_BIAS_RATIO * med["cartesian"], s
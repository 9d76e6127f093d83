"""The EuRoC VIO pose NEES (app.vislam.vio_pipeline): the ground truth anchored at frame 0 in the estimators'
gauge (a yaw about gravity + translation of the ground truth leaves the NEES unchanged, a roll does not), the
position / attitude blocks of the [v; w] error, and the tangent order each estimator's covariance has."""
from __future__ import annotations

import numpy as np
import pytest

from app.core.consistency import block_nees, nees_band, nees_of_errors
from app.vislam.vio_pipeline import (ATTITUDE, BLOCK_DOF, POSITION, anchored_pose_nees, best_fit_yaw,
                                     frame0_anchor, right_nees)
from factors.se3 import exp_se3, exp_so3

# composing 4x4 transforms and log_se3 of small errors: rounding of a few ulp on NEES values of order 1-100
ANCHOR_NEES_REL_TOL = 1e-8
# the closed-form yaw of an exact yaw-only relation: rounding only
YAW_ATOL_RAD = 1e-12
SIGMA_P_M, SIGMA_R_RAD = 0.01, 0.005  # synthetic covariance: different sigmas, so a swapped block shows
N_POSES = 40
# Monte Carlo mean of a 3-dof chi-square from MC_SAMPLES draws: std sqrt(2*3/MC_SAMPLES) = 0.017; 5 std
MC_SAMPLES = 20000
MC_MEAN_TOL = 5 * np.sqrt(2 * BLOCK_DOF / MC_SAMPLES)
# share of the draws inside the 95 % band: binomial std sqrt(0.95 * 0.05 / MC_SAMPLES) = 0.0015; 0.02 > 10 std
MC_BAND_SHARE_TOL = 0.02
# NEES of a 2-sigma world-roll error at frame 0 through log_se3 in the body frame: exact up to rounding
FIRST_ORDER_REL_TOL = 1e-9
# a block with no error: rounding of log_se3 (1e-17 rad) over sigma^2 (1e-4): below 1e-20
ZERO_BLOCK_ATOL = 1e-20


def _rz(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _transform(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def _case(seed: int = 0):
    """Ground truth G (random attitudes, body x vertical at frame 0 as on EuRoC), estimates G_k exp(e_k) with a
    frame-0 error in tilt only (world roll, position and yaw exact: the static-start gauge), covariances."""
    rng = np.random.default_rng(seed)
    G = np.array([_transform(exp_so3(rng.normal(size=3)), rng.normal(size=3)) for _ in range(N_POSES)])
    G[0, :3, :3] = exp_so3(np.array([0.0, -np.pi / 2, 0.0]))  # body x along world z: Euler yaw is singular
    sig = np.r_[[SIGMA_P_M] * 3, [SIGMA_R_RAD] * 3]
    e = rng.normal(size=(N_POSES, 6)) * sig
    est = np.array([g @ exp_se3(x) for g, x in zip(G, e)])
    est[0] = G[0].copy()
    est[0, :3, :3] = exp_so3(np.array([2 * SIGMA_R_RAD, 0.0, 0.0])) @ G[0, :3, :3]  # a world-roll error of 2 sigma
    covs = np.tile(np.diag(sig**2), (N_POSES, 1, 1))
    return G, est, covs


def test_best_fit_yaw_recovers_a_yaw_at_any_attitude():
    rng = np.random.default_rng(1)
    for R in (exp_so3(rng.normal(size=3)), exp_so3(np.array([0.0, -np.pi / 2, 0.0]))):
        for psi in (0.3, -2.9):
            assert best_fit_yaw(R, _rz(psi) @ R) == pytest.approx(psi, abs=YAW_ATOL_RAD)


def test_anchoring_absorbs_a_yaw_and_shift_of_the_ground_truth_but_not_a_roll():
    G, est, covs = _case()
    assert np.allclose(frame0_anchor(est[0], G[0]), np.eye(4), atol=YAW_ATOL_RAD)  # G is in the gauge already
    reference = right_nees(est, G, covs)
    Y = _transform(_rz(0.8), [3.0, -1.0, 2.0])  # a 4-DoF change of the ground truth's world
    moved = anchored_pose_nees(est, Y[None] @ G, covs)
    np.testing.assert_allclose(moved["pose"], reference, rtol=ANCHOR_NEES_REL_TOL)
    # the frame-0 tilt error is not anchored away: 2 sigma about world x -> NEES 4 at frame 0
    assert moved["pose"][0] == pytest.approx(4.0, rel=FIRST_ORDER_REL_TOL)
    # without the anchoring the shifted ground truth is metres off
    assert np.mean(right_nees(est, Y[None] @ G, covs)) > 1e4
    # a roll of the ground truth's world is not a gauge freedom: 0.05 rad = 10 sigma on every frame
    roll = _transform(exp_so3(np.array([0.05, 0.0, 0.0])), [0.0, 0.0, 0.0])
    rolled = anchored_pose_nees(est, roll[None] @ G, covs)["pose"]
    assert np.mean(rolled) - np.mean(reference) > 50.0


def test_a_translation_error_lands_in_the_position_block_only():
    G, _, covs = _case()
    d = np.array([0.02, -0.01, 0.03])  # body-frame offset
    est = G @ _transform(np.eye(3), d)[None]
    out = anchored_pose_nees(np.concatenate([G[:1], est[1:]]), G, covs)
    expected = d @ d / SIGMA_P_M**2  # 14; with the blocks swapped it would be d.d / SIGMA_R^2 = 56
    np.testing.assert_allclose(out["position"][1:], expected, rtol=ANCHOR_NEES_REL_TOL)
    np.testing.assert_allclose(out["attitude"][1:], 0.0, atol=ZERO_BLOCK_ATOL)
    np.testing.assert_allclose(out["pose"][1:], expected, rtol=ANCHOR_NEES_REL_TOL)
    np.testing.assert_allclose(np.abs(out["error_over_sigma"][1:, :3]),
                               np.broadcast_to(np.abs(d) / SIGMA_P_M, (N_POSES - 1, 3)), rtol=ANCHOR_NEES_REL_TOL)


def test_a_rotation_error_lands_in_the_attitude_block_only():
    G, _, covs = _case()
    w = np.array([0.004, 0.0, -0.003])
    est = G @ _transform(exp_so3(w), [0.0, 0.0, 0.0])[None]
    out = anchored_pose_nees(np.concatenate([G[:1], est[1:]]), G, covs)
    np.testing.assert_allclose(out["attitude"][1:], w @ w / SIGMA_R_RAD**2, rtol=ANCHOR_NEES_REL_TOL)
    np.testing.assert_allclose(out["position"][1:], 0.0, atol=ZERO_BLOCK_ATOL)


def test_gtsam_pose3_marginals_reordered_are_v_then_w():
    """The smoothers' pose_covs: GTSAM's Pose3 tangent is [rotation, translation]; reorder_vw_wv of its marginal
    must put the translation sigma in POSITION."""
    import gtsam

    from factors.gtsam_adapters import reorder_vw_wv

    sigma_rot, sigma_t = 0.001, 0.5
    graph = gtsam.NonlinearFactorGraph()
    key = gtsam.symbol("x", 0)
    T = _transform(exp_so3(np.array([0.3, -0.2, 1.0])), [1.0, 2.0, 3.0])
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.r_[[sigma_rot] * 3, [sigma_t] * 3])
    graph.add(gtsam.PriorFactorPose3(key, gtsam.Pose3(T), noise))
    values = gtsam.Values()
    values.insert(key, gtsam.Pose3(T))
    P = reorder_vw_wv(gtsam.Marginals(graph, values).marginalCovariance(key))
    np.testing.assert_allclose(np.diag(P)[POSITION], sigma_t**2, rtol=ANCHOR_NEES_REL_TOL)
    np.testing.assert_allclose(np.diag(P)[ATTITUDE], sigma_rot**2, rtol=ANCHOR_NEES_REL_TOL)


def test_msckf_pose_covariance_is_v_then_w():
    """The filter's pose_covs: pose_error_jacobian maps its state's position and attitude errors to [rho; phi]."""
    from app.vislam.msckf import pose_error_jacobian
    from factors.imu import POS, STATE_DIM, TH

    var_p, var_th = 0.25, 1e-6
    P = np.eye(STATE_DIM)
    P[POS, POS], P[TH, TH] = var_p * np.eye(3), var_th * np.eye(3)
    J = pose_error_jacobian(exp_so3(np.array([0.1, 0.7, -0.4])))
    C = J @ P @ J.T
    np.testing.assert_allclose(np.diag(C)[POSITION], var_p, rtol=ANCHOR_NEES_REL_TOL)
    np.testing.assert_allclose(np.diag(C)[ATTITUDE], var_th, rtol=ANCHOR_NEES_REL_TOL)


def test_block_nees_uses_the_marginal_block():
    """Draws from a correlated 6-dof Gaussian: each 3-dof block NEES against P[b, b] averages 3 (the conditional
    block, inv(P)[b, b]^-1, would average more), and the full NEES 6."""
    rng = np.random.default_rng(2)
    L = np.tril(rng.normal(size=(6, 6))) + 3 * np.eye(6)
    P = L @ L.T
    e = rng.normal(size=(MC_SAMPLES, 6)) @ L.T
    covs = np.broadcast_to(P, (MC_SAMPLES, 6, 6))
    blocks = block_nees(e, covs, {"position": POSITION, "attitude": ATTITUDE})
    for name, nees in blocks.items():
        assert abs(np.mean(nees) - BLOCK_DOF) < MC_MEAN_TOL, name
    assert abs(np.mean(nees_of_errors(e, covs)) - 6) < 2 * MC_MEAN_TOL
    lo, hi = nees_band(BLOCK_DOF, 1)
    share = np.mean((blocks["position"] >= lo) & (blocks["position"] <= hi))
    assert abs(share - 0.95) < MC_BAND_SHARE_TOL


def test_nees_of_errors_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="do not match"):
        nees_of_errors(np.zeros((4, 6)), np.zeros((4, 3, 3)))

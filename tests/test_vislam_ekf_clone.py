"""The VI EKF's first-observation clone (``ekf.first_observation_clone``): a landmark that passes the delayed-init
check enters from its FIRST observation at a clone of the previous pose kept in the joint state. Its analytic
state Jacobian (wrt the current pose and the clone errors) against central differences of the filter's own
retractions; the executed augmentation uses it; noise-free runs track the ground truth exactly."""
import numpy as np
import pytest

from app.vislam.config import ViSimDatasetConfig, VislamEkfConfig, VislamNoiseConfig
from app.vislam.data.simulator import simulate
from app.vislam.ekf import ViSlamEkf
from app.vislam.pipeline import ground_truth_in_estimate_world
from factors.se3 import exp_se3
from factors.stereo import (inverse_depth_from_stereo, inverse_depth_jacobian, inverse_depth_jacobian_inv,
                            inverse_depth_point, landmark_from_stereo)

# central-difference step (m, rad) and tolerance relative to the largest entry of the Jacobian (entries O(1..1e2)
# for points at up to 60 m; truncation O(eps^2), round-off O(1e-16 / eps) relative: measured < 1e-7)
FD_EPS = 1e-6
J_REL_TOL = 1e-5
# the clone and the pose are moved apart (and from the filter's estimate) by this much: pose [m]*3 + [rad]*3
PERTURB_POSE = np.r_[np.full(3, 0.3), np.full(3, 0.02)]
WARMUP_FRAMES = 6
# the executed cross-covariance reproduced from the tested Jacobian: round-off of the same products
REPRO_TOL = 1e-9
# noise-free runs: the closed-form exp/log round-off over 6 s (the same bounds as tests/test_vi_ekf.py)
EXACT_POS_M = 1e-5
EXACT_LANDMARK_M = 1e-4


def _noise(sigma_px=1.0, sigma_v=0.3, sigma_w=0.01):
    return VislamNoiseConfig(sigma_px=sigma_px, motion_sigma_v_mps=sigma_v, motion_sigma_w_radps=sigma_w)


def _clone_filter(pose_error, landmark_param):
    """A clone-mode EKF after a few frames, its pose and clone moved apart; returns (filter, seq, a frame's z)."""
    seq, _ = simulate(ViSimDatasetConfig(duration_s=2.0, num_landmarks=400, max_features_per_frame=40,
                                         outlier_prob=0.0, velocity_noise_mps=0.3, velocity_noise_radps=0.01), 2)
    ekf = ViSlamEkf("ekf", _noise(), VislamEkfConfig(pose_error=pose_error, landmark_param=landmark_param,
                                                     first_observation_clone=True))
    frames = list(seq)
    ekf.start(seq)
    for k in range(WARMUP_FRAMES):
        ekf.step(k, frames[k])
    rng = np.random.default_rng(3)
    ekf.T_w_i = exp_se3(rng.normal(0.0, PERTURB_POSE)) @ ekf.T_w_i
    ekf.T_clone = exp_se3(rng.normal(0.0, PERTURB_POSE)) @ ekf.T_clone
    z = frames[WARMUP_FRAMES].obs_z
    z = z[z[:, 0] - z[:, 2] > 5.0][:5]  # disparity > 5 px: points within ~80 m
    assert len(z) == 5
    return ekf, seq, z


def _landmarks_at(ekf, seq, T_w_i, z):
    """The filter's landmark state (y, R_a, t_a) and world points triangulated from ``z`` at ``T_w_i``."""
    T_w_c = T_w_i @ seq.T_i_c
    n = len(z)
    if ekf.idp:
        y, _ = inverse_depth_from_stereo(seq.calib, z)
        Ra = np.broadcast_to(T_w_c[:3, :3], (n, 3, 3)).copy()
        ta = np.broadcast_to(T_w_c[:3, 3], (n, 3)).copy()
        return (y, Ra, ta), inverse_depth_point(Ra, ta, y)
    m, _ = landmark_from_stereo(seq.calib, T_w_c, z)
    return (m, np.zeros((n, 3, 3)), np.zeros((n, 3))), m


def _numeric_world_jacobian(ekf, seq, z, lm_hat):
    """d(world-point error the landmark state must absorb) / d(pose error, clone error), by central differences:
    the point triangulated at the moved clone minus the point the filter's retraction gives at the moved pose
    with the landmark state unchanged. To first order that difference is M dy (M = d point / d state error)."""
    n = len(z)
    D = ekf.off + 3 * n

    def f(d):
        T_c = ekf.retract_pose(ekf.T_clone, d[6:12])
        m_true = _landmarks_at(ekf, seq, T_c, z)[1]
        dx = np.zeros(D)
        dx[:6] = d[:6]
        _, (y, Ra, ta) = ekf.retract(ekf.T_w_i, lm_hat, dx)
        return m_true - ekf.points(y, Ra, ta)

    cols = []
    for i in range(12):
        d = np.zeros(12)
        d[i] = FD_EPS
        cols.append((f(d) - f(-d)) / (2 * FD_EPS))
    return np.stack(cols, axis=-1)  # (n, 3, 12)


def _state_to_world(ekf, lm_hat):
    y, Ra, _ = lm_hat
    return inverse_depth_jacobian(Ra, y) if ekf.idp else np.broadcast_to(np.eye(3), (len(y), 3, 3))


def _world_to_state(ekf, lm_hat):
    y, Ra, _ = lm_hat
    return inverse_depth_jacobian_inv(Ra, y) if ekf.idp else np.broadcast_to(np.eye(3), (len(y), 3, 3))


@pytest.mark.parametrize("landmark_param", ["inverse_depth", "cartesian"])
@pytest.mark.parametrize("pose_error", ["invariant", "report"])
def test_clone_landmark_jacobian_matches_central_differences(pose_error, landmark_param):
    ekf, seq, z = _clone_filter(pose_error, landmark_param)
    lm_hat, m_w = _landmarks_at(ekf, seq, ekf.T_clone, z)
    J = ekf.landmark_state_jacobian(ekf.T_clone, m_w, _world_to_state(ekf, lm_hat), from_clone=True)
    J_num = _numeric_world_jacobian(ekf, seq, z, lm_hat)
    J_world = _state_to_world(ekf, lm_hat) @ J
    rel = np.abs(J_world - J_num).max() / np.abs(J_num).max()
    assert rel < J_REL_TOL, rel
    if pose_error == "invariant":
        # the landmark error is coupled to the CURRENT pose's rotation: that block is not zero
        assert np.abs(J_num[:, :, 3:6]).max() > 1.0


@pytest.mark.parametrize("landmark_param", ["inverse_depth", "cartesian"])
def test_jacobian_check_catches_the_uncoupled_clone_jacobian(landmark_param):
    """Control: the pose's own Jacobian put on the clone's columns (no coupling to the current rotation) fails."""
    ekf, seq, z = _clone_filter("invariant", landmark_param)
    lm_hat, m_w = _landmarks_at(ekf, seq, ekf.T_clone, z)
    J_pose = ekf.landmark_state_jacobian(ekf.T_clone, m_w, _world_to_state(ekf, lm_hat), from_clone=False)
    wrong = np.zeros_like(J_pose)
    wrong[:, :, 6:12] = J_pose[:, :, :6]
    J_num = _numeric_world_jacobian(ekf, seq, z, lm_hat)
    rel = np.abs(_state_to_world(ekf, lm_hat) @ wrong - J_num).max() / np.abs(J_num).max()
    assert rel > 100 * J_REL_TOL, rel


@pytest.mark.parametrize("pose_error", ["invariant", "report"])
def test_executed_clone_augmentation_uses_the_tested_jacobian(pose_error):
    ekf, seq, z = _clone_filter(pose_error, "inverse_depth")
    lm_hat, m_w = _landmarks_at(ekf, seq, ekf.T_clone, z)
    J = ekf.landmark_state_jacobian(ekf.T_clone, m_w, _world_to_state(ekf, lm_hat), from_clone=True)
    P0, D, off = ekf.P.copy(), ekf.P.shape[0], ekf.off
    ids = np.arange(len(z)) + int(ekf.ever.size) - len(z)  # unused ids at the end of the id space
    ekf.add_landmarks(WARMUP_FRAMES, ids, z, from_clone=True)
    cross = ekf.P[D:, :D]
    expected = J.reshape(-1, off) @ P0[:off, :]
    assert np.abs(cross - expected).max() < REPRO_TOL * np.abs(P0).max()
    assert np.abs(ekf.act_mean[-len(z):] - m_w).max() < REPRO_TOL * 1e3  # metres at up to 80 m
    # the clone's error rows are not the pose's here (moved apart): the new landmarks correlate with the clone
    assert np.abs(cross[:, 6:12]).max() > 0


@pytest.mark.parametrize("landmark_param", ["inverse_depth", "cartesian"])
@pytest.mark.parametrize("pose_error", ["invariant", "report"])
def test_clone_filter_noise_free_tracks_ground_truth_exactly(pose_error, landmark_param):
    seq, gt = simulate(ViSimDatasetConfig(duration_s=6.0, num_landmarks=400, max_features_per_frame=40, sigma_px=1e-9,
                                          outlier_prob=0.0, velocity_noise_mps=0.0, velocity_noise_radps=0.0), 1)
    gt_T, gt_L = ground_truth_in_estimate_world(seq, gt)
    cfg = dict(pose_error=pose_error, landmark_param=landmark_param)
    r = ViSlamEkf("ekf", _noise(1e-3, 1e-3, 1e-4), VislamEkfConfig(first_observation_clone=True, **cfg)).run(seq)
    base = ViSlamEkf("ekf", _noise(1e-3, 1e-3, 1e-4), VislamEkfConfig(**cfg)).run(seq)
    # landmarks entered from the clone, and each adds its second observation as an update in the same frame
    assert r.extra["clone_initialised"] > 100 and r.extra["gated_observations"] == 0
    assert r.extra["updates_used"] > base.extra["updates_used"]
    assert np.linalg.norm(r.poses[:, :3, 3] - gt_T[:, :3, 3], axis=1).max() < EXACT_POS_M
    assert np.abs(np.array([r.landmarks[j] - gt_L[j] for j in r.landmarks])).max() < EXACT_LANDMARK_M


def test_clone_needs_delayed_init():
    with pytest.raises(ValueError, match="first_observation_clone"):
        VislamEkfConfig(first_observation_clone=True, delayed_init=False)

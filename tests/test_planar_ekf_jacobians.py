"""The Jacobians the EKF EXECUTES (motion G, noise V, measurement H, landmark initialisation J_r / J_z)
against central differences of the graph's own models (GTSAM Pose2 compose / range / bearing /
transformFrom) at a PERTURBED state — the filter's linearisation point after noisy steps, with non-zero
innovations — including headings and bearings at the +-pi seam.

"Executed" is proven, not assumed: a spy wraps the functions ``app.planar.ekf`` calls, and the update is
reproduced from the recorded matrices (so they are the ones predict / correct used); the motion Jacobian
is also read back from the filter's behaviour (``P_rl+ = G P_rl-``) without the spy. Controls: a
deliberately wrong H or G, run through the same checks, is caught.
"""
from __future__ import annotations

import gtsam
import numpy as np
import pytest

import app.planar.ekf as ekf_module
from app.planar.config import EkfEstimatorConfig, PlanarNoiseConfig
from app.planar.ekf import PlanarEKF
from factors import planar as model
from factors.planar import h, odometry_to_relative_pose, wrap_angle

# Central differences: truncation O(EPS^2) and rounding O(1e-16 / EPS) balance near 1e-10 for O(1..10)
# entries; JAC_ATOL is a few times that.
EPS = 1e-6
JAC_ATOL = 1e-7
# Reproducing one update from the recorded H: the same maths in a different order (inverse of a small
# S instead of a Cholesky solve, explicit K); rounding of a 20-dim state with condition ~1e4.
REPRO_ATOL = 1e-9
# A wrong Jacobian is off by O(1) in at least one entry: anything above this is "caught".
CAUGHT = 1e-2

NOISE = PlanarNoiseConfig(motion_var=(0.05, 0.08, 0.01), meas_var=(0.04, 0.003), prior_var=(0.02, 0.03, 0.005))

# Headings: generic, and just below +pi so the motion wraps the heading across the seam.
HEADINGS = [0.4, np.pi - 2e-3]


SEAM_ID = 50


def _landmarks(pose: np.ndarray) -> np.ndarray:
    """Landmarks around the robot, one roughly behind it."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    behind = pose[:2] - 4.0 * np.array([c, s]) + 0.3 * np.array([-s, c])
    return np.vstack([[3.0, 2.0], [-2.0, 4.0], [1.5, -3.5], [5.0, -1.0], behind, [-4.0, -3.0]])


def _pose2(p) -> gtsam.Pose2:
    return gtsam.Pose2(float(p[0]), float(p[1]), float(p[2]))


def _central(f, x0: np.ndarray, angle_rows: tuple[int, ...]) -> np.ndarray:
    x0 = np.asarray(x0, float)
    cols = []
    for k in range(x0.size):
        dx = np.zeros_like(x0)
        dx[k] = EPS
        d = np.asarray(f(x0 + dx), float) - np.asarray(f(x0 - dx), float)
        for r in angle_rows:
            d[r] = wrap_angle(d[r])
        cols.append(d / (2 * EPS))
    return np.column_stack(cols)


# The graph's models (GTSAM), differenced in the EKF's world-additive (x, y, theta) coordinates.
def _gtsam_range_bearing(pose: np.ndarray, lm: np.ndarray) -> np.ndarray:
    p = _pose2(pose)
    return np.array([p.range(np.asarray(lm, float)), p.bearing(np.asarray(lm, float)).theta()])


def _gtsam_motion(pose: np.ndarray, u: np.ndarray) -> np.ndarray:
    q = _pose2(pose).compose(_pose2(odometry_to_relative_pose(u)))
    return np.array([q.x(), q.y(), q.theta()])


def _gtsam_inverse_observation(pose: np.ndarray, z: np.ndarray) -> np.ndarray:
    return np.asarray(_pose2(pose).transformFrom(np.array([z[0] * np.cos(z[1]), z[0] * np.sin(z[1])])))


class _Spy:
    """Calls the wrapped function and records copies of its arguments and results."""

    def __init__(self, fn):
        self.fn, self.calls = fn, []

    def __call__(self, *args):
        out = self.fn(*args)
        self.calls.append(([np.array(a, copy=True) for a in args], [np.array(o, copy=True) for o in out]))
        return out


def _scenario(heading: float, rng: np.random.Generator):
    """(ekf, true pose, landmarks, control): landmarks initialised from noisy observations and one
    noisy step taken, so the state is off the truth and P is dense."""
    pose = np.array([0.4, -0.3, heading])
    lms = _landmarks(pose)
    ids = np.arange(lms.shape[0])
    ekf = PlanarEKF("ekf", EkfEstimatorConfig(name="ekf", kind="ekf"), NOISE)
    ekf.reset(pose)
    ekf.correct(h(pose, lms) + rng.normal(0, 0.05, lms.shape), ids)
    u = np.array([0.02, 0.3, 0.01])
    ekf.predict(u)
    pose = _gtsam_motion(pose, u) + np.array([0.04, -0.05, 0.02])
    ekf.correct(h(pose, lms) + rng.normal(0, 0.02, lms.shape), ids)
    return ekf, pose, lms, ids


def _measurement_check(monkeypatch, heading: float, jacobians=model.h_jacobians_fast):
    """(max |executed H - central differences|, max |EKF update - update reproduced from executed H|,
    smallest distance of a predicted bearing to the seam)."""
    rng = np.random.default_rng(7)
    ekf, pose, lms, ids = _scenario(heading, rng)
    # a landmark initialised straight behind the filter's pose: its predicted bearing is pi - 1e-4 ...
    ekf.correct(np.array([[4.0, np.pi - 1e-4]]), np.array([SEAM_ID]))
    spy = _Spy(jacobians)
    monkeypatch.setattr(ekf_module, "h_jacobians_fast", spy)
    x_minus, p_minus = ekf.x, ekf.P
    true_pose = pose + np.array([0.03, 0.02, -0.015])
    z = h(true_pose, lms) + rng.normal(0, 0.01, lms.shape)
    z = np.vstack([z, [4.05, -np.pi + 2e-3]])  # ... and it is measured across the seam
    z[:, 1] = wrap_angle(z[:, 1])
    ids = np.append(ids, SEAM_ID)
    ekf.correct(z, ids)
    (args, (h_p, h_l)), = spy.calls
    p_lin, lm_lin = args
    np.testing.assert_array_equal(p_lin, x_minus[:3])  # linearised at the filter's (perturbed) state
    slots = ekf.landmark_slots
    jac_err = 0.0
    big_h = np.zeros((2 * ids.size, x_minus.size))
    innov = np.zeros(2 * ids.size)
    seam = np.inf
    for k, lid in enumerate(ids):
        s = slots[int(lid)]
        np.testing.assert_array_equal(lm_lin[k], x_minus[s:s + 2])
        num_p = _central(lambda p: _gtsam_range_bearing(p, lm_lin[k]), p_lin, angle_rows=(1,))
        num_l = _central(lambda l: _gtsam_range_bearing(p_lin, l), lm_lin[k], angle_rows=(1,))
        jac_err = max(jac_err, np.abs(h_p[k] - num_p).max(), np.abs(h_l[k] - num_l).max())
        big_h[2 * k:2 * k + 2, :3] = h_p[k]
        big_h[2 * k:2 * k + 2, s:s + 2] = h_l[k]
        pred = _gtsam_range_bearing(p_lin, lm_lin[k])
        seam = min(seam, np.pi - abs(pred[1]))
        innov[2 * k:2 * k + 2] = [z[k, 0] - pred[0], wrap_angle(z[k, 1] - pred[1])]
    s_mat = big_h @ p_minus @ big_h.T + np.kron(np.eye(ids.size), np.diag(NOISE.meas_var))
    gain = p_minus @ big_h.T @ np.linalg.inv(s_mat)
    x_plus = x_minus + gain @ innov
    x_plus[2] = wrap_angle(x_plus[2])
    p_plus = p_minus - gain @ s_mat @ gain.T
    d = ekf.x - x_plus
    d[2] = wrap_angle(d[2])
    repro_err = max(np.abs(d).max(), np.abs(ekf.P - p_plus).max())
    assert np.abs(innov).max() > 0.01  # the state is perturbed: a wrong H would not be multiplied by zero
    return jac_err, repro_err, seam


@pytest.mark.parametrize("heading", HEADINGS)
def test_executed_measurement_jacobian_matches_the_graph_model(monkeypatch, heading):
    jac_err, repro_err, seam = _measurement_check(monkeypatch, heading)
    assert seam < 1e-3  # one predicted bearing sits at the +-pi seam
    assert jac_err < JAC_ATOL
    assert repro_err < REPRO_ATOL  # the recorded H is the one the update used


def _bearing_sign_flipped(p, lm):
    h_p, h_l = model.h_jacobians_fast(p, lm)
    h_l = h_l.copy()
    h_l[:, 1] *= -1.0  # classic: d bearing / d landmark with the wrong sign (pose columns kept)
    return h_p, h_l


def _heading_column_dropped(p, lm):
    h_p, h_l = model.h_jacobians_fast(p, lm)
    h_p = h_p.copy()
    h_p[:, 1, 2] = 0.0  # forgets that the bearing moves with the heading
    return h_p, h_l


@pytest.mark.parametrize("wrong", [_bearing_sign_flipped, _heading_column_dropped])
def test_control_a_wrong_measurement_jacobian_is_caught(monkeypatch, wrong):
    jac_err, repro_err, _ = _measurement_check(monkeypatch, HEADINGS[0], jacobians=wrong)
    assert jac_err > CAUGHT
    assert repro_err < REPRO_ATOL  # the spy still records what the update used: the check is on H


def _motion_check(monkeypatch, heading: float, jacobians=model.motion_jacobians_fast):
    """(max |G read back from P_rl+ = G P_rl- - central differences|, max |spy G - read-back G|,
    max |executed noise increment - V Sigma_d V^T|, heading after the step)."""
    rng = np.random.default_rng(3)
    ekf, _, _, _ = _scenario(heading, rng)
    spy = _Spy(jacobians)
    monkeypatch.setattr(ekf_module, "motion_jacobians_fast", spy)
    x_minus, p_minus = ekf.x, ekf.P
    u = np.array([2.5e-3, 0.8, 1e-3])  # from a heading just below pi: the new heading wraps to -pi
    ekf.predict(u)
    x_plus, p_plus = ekf.x, ekf.P
    p_rl_minus, p_rl_plus = p_minus[:3, 3:], p_plus[:3, 3:]
    assert np.linalg.matrix_rank(p_rl_minus) == 3  # dense cross-covariance: G is determined by it
    g_read = p_rl_plus @ np.linalg.pinv(p_rl_minus)
    num_g = _central(lambda p: _gtsam_motion(p, u), x_minus[:3], angle_rows=(2,))
    # V: the additive world-frame noise of the simulator, d (g(x, u) + eps) / d eps
    num_v = _central(lambda e: _gtsam_motion(x_minus[:3], u) + e, np.zeros(3), angle_rows=(2,))
    increment = p_plus[:3, :3] - g_read @ p_minus[:3, :3] @ g_read.T
    (args, (_, g_spy)), = spy.calls
    np.testing.assert_array_equal(args[0], x_minus[:3])  # linearised at the filter's state
    d = x_plus[:3] - _gtsam_motion(x_minus[:3], u)
    d[2] = wrap_angle(d[2])
    assert np.abs(d).max() < 1e-12  # the mean follows the graph's motion model
    noise_err = np.abs(increment - num_v @ np.diag(NOISE.motion_var) @ num_v.T).max()
    return np.abs(g_read - num_g).max(), np.abs(g_spy - g_read).max(), noise_err, x_plus[2]


@pytest.mark.parametrize("heading", HEADINGS)
def test_executed_motion_jacobians_match_the_graph_model(monkeypatch, heading):
    g_err, spy_err, noise_err, new_heading = _motion_check(monkeypatch, heading)
    if heading > 3.0:
        assert new_heading < -3.0  # the step crossed the seam
    assert g_err < JAC_ATOL
    assert spy_err < REPRO_ATOL  # the spy's G is the one the prediction used
    assert noise_err < REPRO_ATOL  # P_rr+ = G P_rr G^T + V Sigma_d V^T with V = I


def _heading_column_sign_flipped(p, r1, t, r2):
    new, jac = model.motion_jacobians_fast(p, r1, t, r2)
    jac = jac.copy()
    jac[:2, 2] *= -1.0
    return new, jac


def test_control_a_wrong_motion_jacobian_is_caught(monkeypatch):
    g_err, spy_err, _, _ = _motion_check(monkeypatch, HEADINGS[0], jacobians=_heading_column_sign_flipped)
    assert g_err > CAUGHT
    assert spy_err < REPRO_ATOL


@pytest.mark.parametrize("heading", HEADINGS)
def test_executed_landmark_initialisation_jacobians(monkeypatch, heading):
    """J_r, J_z of a new landmark (observed behind the robot, bearing on the seam) against central
    differences of GTSAM's transformFrom, and the new covariance blocks reproduced from them."""
    rng = np.random.default_rng(5)
    ekf, pose, _, _ = _scenario(heading, rng)
    spy = _Spy(model.landmark_from_observation_jacobians_fast)
    monkeypatch.setattr(ekf_module, "landmark_from_observation_jacobians_fast", spy)
    x_minus, p_minus = ekf.x, ekf.P
    z = np.array([[3.5, np.pi - 1e-4], [2.0, 0.3]])
    ekf.correct(z, np.array([100, 101]))
    (args, (j_r, j_z)), = spy.calls
    np.testing.assert_array_equal(args[0], x_minus[:3])
    r = np.diag(NOISE.meas_var)
    d = x_minus.size
    for k in range(2):
        num_r = _central(lambda p: _gtsam_inverse_observation(p, z[k]), x_minus[:3], angle_rows=())
        num_z = _central(lambda zz: _gtsam_inverse_observation(x_minus[:3], zz), z[k], angle_rows=())
        assert np.abs(j_r[k] - num_r).max() < JAC_ATOL
        assert np.abs(j_z[k] - num_z).max() < JAC_ATOL
        s = d + 2 * k
        np.testing.assert_allclose(ekf.x[s:s + 2], _gtsam_inverse_observation(x_minus[:3], z[k]), atol=1e-12)
        block = j_r[k] @ p_minus[:3, :3] @ j_r[k].T + j_z[k] @ r @ j_z[k].T
        np.testing.assert_allclose(ekf.P[s:s + 2, s:s + 2], block, atol=REPRO_ATOL)
        np.testing.assert_allclose(ekf.P[s:s + 2, :d], j_r[k] @ p_minus[:3, :d], atol=REPRO_ATOL)

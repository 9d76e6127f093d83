"""SE(3) tools: closed forms vs scipy's matrix exponential/log and identities with known answers."""
import numpy as np
import pytest
from scipy.linalg import expm

from factors import se3

CLOSED_FORM_TOL = 1e-10  # closed forms vs scipy expm agree to near machine precision
NEAR_ZERO_TOL = 1e-12    # small-angle forms: series to theta^4 below 1e-2 rad, closed form above (cancellation ~1e-13)
NUMERIC_JAC_TOL = 1e-6   # central differences with step 1e-6 have O(h^2) ~ 1e-12 error plus rounding ~1e-10/h


def _random_twists(n, scale, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(n, 6)) * scale


@pytest.mark.parametrize("scale", [1e-10, 1e-3, 0.5, 2.0])
def test_exp_matches_matrix_exponential(scale):
    for xi in _random_twists(20, scale):
        np.testing.assert_allclose(se3.exp_se3(xi), expm(se3.hat(xi)), atol=CLOSED_FORM_TOL)


@pytest.mark.parametrize("scale", [1e-10, 1e-3, 0.5, 1.5])
def test_log_inverts_exp(scale):
    for xi in _random_twists(20, scale, seed=1):
        if np.linalg.norm(xi[3:]) >= np.pi:
            continue
        np.testing.assert_allclose(se3.log_se3(se3.exp_se3(xi)), xi, atol=1e-9)


def test_log_so3_near_pi():
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    w = (np.pi - 1e-9) * axis
    np.testing.assert_allclose(se3.exp_so3(se3.log_so3(se3.exp_so3(w))), se3.exp_so3(w), atol=1e-7)


def test_adjoint_identity():
    T = se3.exp_se3(np.array([0.3, -0.2, 1.0, 0.4, -0.7, 0.2]))
    for xi in _random_twists(5, 0.5, seed=2):
        lhs = T @ se3.exp_se3(xi) @ se3.inv_se3(T)
        np.testing.assert_allclose(lhs, se3.exp_se3(se3.adjoint(T) @ xi), atol=CLOSED_FORM_TOL)


def test_odot_identity():
    rng = np.random.default_rng(3)
    for _ in range(5):
        p = np.append(rng.normal(size=3), 1.0)
        xi = rng.normal(size=6)
        np.testing.assert_allclose(se3.hat(xi) @ p, se3.odot(p) @ xi, atol=CLOSED_FORM_TOL)


def test_curly_hat_is_adjoint_derivative():
    xi = np.array([0.1, -0.3, 0.2, 0.5, 0.1, -0.4])
    h = 1e-6
    num = (se3.adjoint(se3.exp_se3(h * xi)) - se3.adjoint(se3.exp_se3(-h * xi))) / (2 * h)
    np.testing.assert_allclose(num, se3.curly_hat(xi), atol=NUMERIC_JAC_TOL)


def test_left_jacobian_numeric():
    w = np.array([0.4, -0.2, 0.9])
    J = se3.left_jacobian_so3(w)
    h = 1e-6
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        # exp(w + d) exp(w)^-1 ~ exp(J d)
        num = se3.log_so3(se3.exp_so3(w + d) @ se3.exp_so3(w).T) / h
        np.testing.assert_allclose(num, J[:, k], atol=1e-5)
    np.testing.assert_allclose(se3.left_jacobian_inv_so3(w) @ J, np.eye(3), atol=CLOSED_FORM_TOL)


@pytest.mark.parametrize("angle", [1e-9, 1e-7, 1e-5, 9.99e-3, 1.001e-2, 0.3])
def test_jacobians_accurate_near_zero(angle):
    # the closed forms just above the series switch still lose ~3 digits to cancellation (1 - cos)
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    w = angle * axis
    J = se3.left_jacobian_so3(w)
    Jinv = se3.left_jacobian_inv_so3(w)
    np.testing.assert_allclose(Jinv @ J, np.eye(3), atol=NEAR_ZERO_TOL)
    np.testing.assert_allclose(se3.exp_so3(w), expm(se3.hat3(w)), atol=1e-15)
    xi = np.concatenate([[0.2, -0.1, 0.4], w])
    np.testing.assert_allclose(se3.log_se3(se3.exp_se3(xi)), xi, atol=NEAR_ZERO_TOL)

"""Stereo model: projection/triangulation inverse, the Jacobians of stereo_observation (both pose errors) and
of the landmark initialisation vs central differences, at generic (non-identity) poses."""
import numpy as np
import pytest

from factors.se3 import exp_se3, exp_so3, inv_se3
from factors.stereo import (StereoCalib, landmark_from_stereo, landmark_pose_jacobian, project,
                            stereo_observation, triangulate, triangulate_jacobian)

CALIB = StereoCalib(707.09, 707.09, 601.89, 183.11, 0.537)
EPS = 1e-6          # finite-difference step
JAC_RTOL = 1e-5     # central differences are O(eps^2) accurate; pixel Jacobians are O(10..1e4)
JAC_ATOL = 1e-4
T_C_I = np.array([[0, -1, 0, 0.1], [0, 0, -1, -0.3], [1, 0, 0, 0.7], [0, 0, 0, 1.0]])


def _setup(seed=0, n=5):
    rng = np.random.default_rng(seed)
    T_w_i = exp_se3(rng.normal(0, 0.5, 6))
    p_i = np.c_[rng.uniform(5, 30, n), rng.uniform(-5, 5, n), rng.uniform(-2, 2, n)]
    m_w = p_i @ T_w_i[:3, :3].T + T_w_i[:3, 3]
    return T_w_i, m_w


def test_triangulation_inverts_projection():
    T_w_i, m_w = _setup()
    T_c_w = T_C_I @ inv_se3(T_w_i)
    z, q = project(CALIB.K_s, T_c_w, m_w)
    assert np.allclose(z[:, 1], z[:, 3])  # rectified: same row
    assert np.all(z[:, 0] > z[:, 2])      # positive disparity in front
    assert np.allclose(triangulate(CALIB, z), q[:, :3], atol=1e-9)
    m_back, _ = landmark_from_stereo(CALIB, T_w_i @ inv_se3(T_C_I), z)
    assert np.allclose(m_back, m_w, atol=1e-8)


def _num_jac(f, x0, eps=EPS):
    cols = []
    for k in range(len(x0)):
        d = np.zeros(len(x0)); d[k] = eps
        cols.append((f(x0 + d) - f(x0 - d)) / (2 * eps))
    return np.stack(cols, axis=-1)


def _z(T_w_i, m):
    """Stereo pixels of one world point, written out here (not through factors.stereo)."""
    p_c = (T_C_I @ inv_se3(T_w_i) @ np.r_[m, 1.0])[:3]
    f, c = np.array([CALIB.fx_px, CALIB.fy_px]), np.array([CALIB.cx_px, CALIB.cy_px])
    uv = f * p_c[:2] / p_c[2] + c
    return np.r_[uv, uv[0] - CALIB.fx_px * CALIB.baseline_m / p_c[2], uv[1]]


def test_projection_and_landmark_jacobian():
    T_w_i, m_w = _setup(1)
    for pose_error in ("invariant", "report"):
        z, _, H_m, front = stereo_observation(CALIB.K_s, T_C_I, T_w_i, m_w, pose_error)
        assert front.all()
        for j in range(len(m_w)):
            assert np.allclose(z[j], _z(T_w_i, m_w[j]), rtol=1e-12, atol=1e-9)
            num = _num_jac(lambda m: _z(T_w_i, m), m_w[j])
            assert np.allclose(H_m[j], num, rtol=JAC_RTOL, atol=JAC_ATOL)


def test_pose_jacobian_report_form_left_perturbation_of_T_i_w():
    T_w_i, m_w = _setup(2)
    _, H, _, _ = stereo_observation(CALIB.K_s, T_C_I, T_w_i, m_w, "report")
    for j in range(len(m_w)):
        f = lambda d: _z(inv_se3(exp_se3(d) @ inv_se3(T_w_i)), m_w[j])
        assert np.allclose(H[j], _num_jac(f, np.zeros(6)), rtol=JAC_RTOL, atol=JAC_ATOL)
        # equivalently: right perturbation of T_w_i with the opposite sign
        g = lambda d: _z(T_w_i @ exp_se3(-d), m_w[j])
        assert np.allclose(H[j], _num_jac(g, np.zeros(6)), rtol=JAC_RTOL, atol=JAC_ATOL)


def test_pose_jacobian_invariant_form_moves_the_coupled_landmark():
    """Right-invariant error: T_w_i <- exp(xi) T_w_i and the landmark rotates with it (m <- exp(theta) m):
    dz/drho = -dz/dm, dz/dtheta = 0."""
    T_w_i, m_w = _setup(4)
    _, H, H_m, _ = stereo_observation(CALIB.K_s, T_C_I, T_w_i, m_w, "invariant")
    for j in range(len(m_w)):
        f = lambda d: _z(exp_se3(d) @ T_w_i, exp_so3(d[3:]) @ m_w[j])
        num = _num_jac(f, np.zeros(6))
        assert np.allclose(H[j], num, rtol=JAC_RTOL, atol=JAC_ATOL)
        assert np.abs(num[:, 3:]).max() < JAC_ATOL and np.allclose(H[j][:, :3], -H_m[j])


def test_projection_of_a_point_behind_the_camera_is_undefined():
    T_w_i, m_w = _setup(5, n=2)
    behind = 2 * T_w_i[:3, 3] - m_w[0]  # mirrored through the body origin: behind the forward camera
    z, H, H_m, front = stereo_observation(CALIB.K_s, T_C_I, T_w_i, np.vstack([m_w[0], behind]), "report")
    assert front.tolist() == [True, False]
    assert np.isfinite(z[0]).all() and np.isnan(z[1]).all() and np.isnan(H_m[1]).all() and np.isnan(H[1]).all()


def test_triangulation_jacobians():
    T_w_i, m_w = _setup(3)
    z, _ = project(CALIB.K_s, T_C_I @ inv_se3(T_w_i), m_w)
    J = triangulate_jacobian(CALIB, z)
    for j in range(len(z)):
        assert np.allclose(J[j], _num_jac(lambda zz: triangulate(CALIB, zz[None])[0], z[j]), rtol=1e-5, atol=1e-7)
    p_i = (np.c_[m_w, np.ones(len(m_w))] @ inv_se3(T_w_i).T)[:, :3]
    G = landmark_pose_jacobian(T_w_i, p_i, "report")
    Gi = landmark_pose_jacobian(T_w_i, p_i, "invariant")
    for j in range(len(p_i)):
        f = lambda d: (T_w_i @ exp_se3(-d) @ np.r_[p_i[j], 1.0])[:3]
        assert np.allclose(G[j], _num_jac(f, np.zeros(6)), atol=1e-6)
        # invariant: the landmark error is coupled, dm = m - exp(theta) m_hat
        g = lambda d: (exp_se3(d) @ T_w_i @ np.r_[p_i[j], 1.0])[:3] - exp_so3(d[3:]) @ m_w[j]
        assert np.allclose(Gi[j], _num_jac(g, np.zeros(6)), atol=1e-6)


@pytest.mark.parametrize("bad_disp", [0.0, -3.0])
def test_triangulation_nonpositive_disparity_is_not_in_front(bad_disp):
    z = np.array([[600.0, 180.0, 600.0 - bad_disp, 180.0]])
    depth = triangulate(CALIB, z)[0, 2]
    assert not (np.isfinite(depth) and depth > 0)


def test_inverse_depth_landmarks():
    """Anchored inverse depth: stereo -> y -> world point inverts projection; d m/d y, its closed-form
    inverse, and the chained observation Jacobian (the EKF's H_y = dz/dm M) vs central differences."""
    from factors.stereo import (inverse_depth_from_stereo, inverse_depth_jacobian, inverse_depth_jacobian_inv,
                                inverse_depth_point)
    T_w_i, m_w = _setup(3)
    T_w_c = T_w_i @ inv_se3(T_C_I)
    z, _ = project(CALIB.K_s, inv_se3(T_w_c), m_w)
    y, Jy = inverse_depth_from_stereo(CALIB, z)
    n = len(y)
    Ra, ta = np.broadcast_to(T_w_c[:3, :3], (n, 3, 3)), np.broadcast_to(T_w_c[:3, 3], (n, 3))
    assert np.allclose(inverse_depth_point(Ra, ta, y), m_w, atol=1e-9)
    assert np.allclose(Jy, _num_jac(lambda zz: inverse_depth_from_stereo(CALIB, zz[None])[0][0], z[0]), atol=1e-9)
    M, Mi = inverse_depth_jacobian(Ra, y), inverse_depth_jacobian_inv(Ra, y)
    # second camera 1.5 m ahead: observation of the anchored landmark
    T_w_i2 = T_w_c @ exp_se3(np.array([0.2, -0.1, 1.5, 0.01, 0.02, -0.01])) @ T_C_I
    _, _, Hw, _ = stereo_observation(CALIB.K_s, T_C_I, T_w_i2, m_w)
    for j in range(n):
        f = lambda yy: inverse_depth_point(Ra[j:j + 1], ta[j:j + 1], yy[None])[0]
        assert np.allclose(M[j], _num_jac(f, y[j]), rtol=JAC_RTOL, atol=JAC_ATOL)
        assert np.allclose(M[j] @ Mi[j], np.eye(3), atol=1e-9)
        g = lambda yy: _z(T_w_i2, f(yy))
        assert np.allclose(Hw[j] @ M[j], _num_jac(g, y[j]), rtol=JAC_RTOL, atol=JAC_ATOL * 1e2)


def test_three_number_measurement_carries_the_four_number_information():
    """GTSAM's stereo factor takes (uL, uR, v): with v = mean(vL, vR) and sigma / sqrt(2) its Gauss-Newton
    information and its residual's quadratic form (up to a constant in the state) equal the EKF's 4-number
    model's; 'left' (vL alone) loses the vR row's information."""
    from factors.stereo import three_number_measurement
    sigma = 2.0
    T_w_i, m_w = _setup(seed=3, n=4)
    z_hat, H_pose, H_m, _ = stereo_observation(CALIB.K_s, T_C_I, T_w_i, m_w, "report")
    H4 = np.concatenate([H_pose, H_m], axis=2)                       # (n, 4, 9)
    H3 = H4[:, [0, 2, 1]]                                            # rows of (uL, uR, v); row v = vL = vR
    assert np.allclose(H4[:, 1], H4[:, 3])
    rng = np.random.default_rng(4)
    z = z_hat + rng.normal(0, sigma, z_hat.shape)
    z3, s3 = three_number_measurement(z, sigma, "mean")
    info4 = np.einsum("nri,nrj->nij", H4, H4) / sigma**2
    info3 = np.einsum("nri,r,nrj->nij", H3, 1 / s3**2, H3)
    assert np.allclose(info3, info4, rtol=1e-12, atol=1e-9)
    _, s_left = three_number_measurement(z, sigma, "left")
    info_left = np.einsum("nri,r,nrj->nij", H3, 1 / s_left**2, H3)
    assert not np.allclose(info_left, info4, rtol=1e-3)
    # quadratic forms at two different predictions differ by the same constant (vL - vR)^2 / (2 sigma^2)
    const = (z[:, 1] - z[:, 3]) ** 2 / (2 * sigma**2)
    for shift in (np.zeros(4), np.array([3.0, -2.0, 1.0, -2.0])):   # rows 2 and 4 shifted alike
        zh = z_hat + shift
        q4 = ((z - zh) ** 2).sum(1) / sigma**2
        q3 = (((z3 - zh[:, [0, 2, 1]]) / s3) ** 2).sum(1)
        assert np.allclose(q4 - q3, const)
    with pytest.raises(ValueError, match="row must be one of"):
        three_number_measurement(z, sigma, "right")


def test_stereo_row_models_measure_the_rows_with_their_noise():
    """stereo_rows: 'left' (uL, vL, uR), 'mean' (uL, (vL + vR)/2, uR), 'both' all four; A C A^T (C the
    model's 4-number pixel covariance) is the measurement noise stereo_row_variances_px2 gives; under
    'left' a function of the row mean gets the variance of ONE row number (vL, vR one error)."""
    from factors.stereo import stereo_pixel_covariance_px2, stereo_row_variances_px2, stereo_rows
    sigma = 2.0
    z = np.array([[400.0, 200.0, 380.0, 200.4]])
    np.testing.assert_array_equal(z @ stereo_rows("left").T, [[400.0, 200.0, 380.0]])
    np.testing.assert_array_equal(z @ stereo_rows("mean").T, [[400.0, 200.2, 380.0]])
    np.testing.assert_array_equal(z @ stereo_rows("both").T, z)
    expected_var = {"left": [4.0, 4.0, 4.0], "mean": [4.0, 2.0, 4.0], "both": [4.0] * 4}
    for row, var in expected_var.items():
        A, C = stereo_rows(row), stereo_pixel_covariance_px2(sigma, row)
        np.testing.assert_allclose(stereo_row_variances_px2(sigma, row), var)
        np.testing.assert_allclose(A @ C @ A.T, np.diag(var), atol=1e-12)
        assert np.all(np.linalg.eigvalsh(C) >= -1e-12)          # a covariance
    row_mean = np.array([0.0, 0.5, 0.0, 0.5])
    assert row_mean @ stereo_pixel_covariance_px2(sigma, "left") @ row_mean == pytest.approx(sigma**2)
    assert row_mean @ stereo_pixel_covariance_px2(sigma, "both") @ row_mean == pytest.approx(sigma**2 / 2)
    with pytest.raises(ValueError, match="stereo row model must be one of"):
        stereo_rows("right")

"""factors/monocular.py: projection equal to GTSAM's PinholeCameraCal3_S2, analytic Jacobians vs central
differences at a perturbed state (with a wrong-Jacobian control), inverse-depth triangulation."""
import numpy as np

from factors.monocular import PinholeCalib, camera_point, observe, project, projection_jacobian, triangulate
from factors.se3 import exp_so3

CAL = PinholeCalib(458.654, 457.296, 367.215, 248.375)  # EuRoC cam0
# pixels of points 1-10 m away: double rounding ~1e-13 px; GTSAM computes the same expression
PROJECT_ATOL_PX = 1e-9
FD_STEP = 1e-6
# central differences of a smooth map in pixels: truncation ~ f * step^2 / depth^3 ~ 1e-9, rounding ~ 1e-7
FD_TOL = 1e-5
# a sign error in any Jacobian block moves it by ~ f / depth ~ 50 px per unit
WRONG_JACOBIAN_MIN_ERR = 1.0
TRI_TOL_M = 1e-6  # noiseless triangulation: Gauss-Newton converges to rounding


def _scene(rng, m):
    """m IMU poses around a point 4 m ahead of the camera (camera = IMU rotated like EuRoC's cam0)."""
    R_i_c = exp_so3(np.array([0.0, 0.0, np.pi / 2])) @ exp_so3(np.array([0.01, -0.02, 0.0]))
    p_i_c = np.array([-0.0216, -0.0647, 0.0098])
    R_w_i = exp_so3(rng.normal(0, 0.05, (m, 3)))
    p_w_i = rng.normal(0, 0.3, (m, 3))
    f = R_w_i[0] @ (R_i_c @ np.array([0.3, -0.2, 4.0]) + p_i_c) + p_w_i[0]
    return R_w_i, p_w_i, R_i_c, p_i_c, f


def test_projection_equals_gtsam():
    import gtsam

    rng = np.random.default_rng(0)
    R_w_i, p_w_i, R_i_c, p_i_c, f = _scene(rng, 5)
    p_c = camera_point(R_w_i, p_w_i, R_i_c, p_i_c, f)
    ours = project(CAL, p_c)
    cal = gtsam.Cal3_S2(CAL.fx_px, CAL.fy_px, 0.0, CAL.cx_px, CAL.cy_px)
    for j in range(5):
        T_w_c = np.eye(4)
        T_w_c[:3, :3] = R_w_i[j] @ R_i_c
        T_w_c[:3, 3] = p_w_i[j] + R_w_i[j] @ p_i_c
        cam = gtsam.PinholeCameraCal3_S2(gtsam.Pose3(T_w_c), cal)
        assert np.allclose(ours[j], cam.project(f), atol=PROJECT_ATOL_PX, rtol=0)
    # and observe() predicts the same pixels
    uv, *_ = observe(CAL, R_w_i, p_w_i, R_i_c, p_i_c, f)
    assert np.allclose(uv, ours, atol=PROJECT_ATOL_PX, rtol=0)


def _numeric(fun, x0, dim):
    cols = []
    for i in range(dim):
        d = np.zeros(dim)
        d[i] = FD_STEP
        cols.append((fun(d) - fun(-d)) / (2 * FD_STEP))
    return np.stack(cols, axis=-1)


def test_observation_jacobians_match_central_differences():
    rng = np.random.default_rng(1)
    R_w_i, p_w_i, R_i_c, p_i_c, f = _scene(rng, 4)
    # perturbed state: away from the point the scene was built around
    R_w_i = R_w_i @ exp_so3(rng.normal(0, 0.02, (4, 3)))
    p_w_i = p_w_i + rng.normal(0, 0.05, (4, 3))
    f = f + rng.normal(0, 0.1, 3)
    _, H_th, H_p, H_f, depth = observe(CAL, R_w_i, p_w_i, R_i_c, p_i_c, f)
    assert np.all(depth > 0)
    for j in range(4):
        def uv_th(d, j=j):
            R = R_w_i.copy()
            R[j] = R[j] @ exp_so3(d)  # R = R_hat Exp(dtheta)
            return project(CAL, camera_point(R[j], p_w_i[j], R_i_c, p_i_c, f))

        def uv_p(d, j=j):
            return project(CAL, camera_point(R_w_i[j], p_w_i[j] + d, R_i_c, p_i_c, f))

        def uv_f(d, j=j):
            return project(CAL, camera_point(R_w_i[j], p_w_i[j], R_i_c, p_i_c, f + d))

        num_th, num_p, num_f = _numeric(uv_th, None, 3), _numeric(uv_p, None, 3), _numeric(uv_f, None, 3)
        assert np.max(np.abs(H_th[j] - num_th)) < FD_TOL
        assert np.max(np.abs(H_p[j] - num_p)) < FD_TOL
        assert np.max(np.abs(H_f[j] - num_f)) < FD_TOL
        # control: the comparison sees a transposed rotation in the attitude Jacobian
        assert np.max(np.abs(-H_th[j] - num_th)) > WRONG_JACOBIAN_MIN_ERR


def test_projection_jacobian_matches_central_differences():
    p = np.array([0.4, -0.3, 2.5])
    num = _numeric(lambda d: project(CAL, p + d), None, 3)
    assert np.max(np.abs(projection_jacobian(CAL, p) - num)) < FD_TOL


def test_triangulation_recovers_point_and_reports_checks():
    rng = np.random.default_rng(2)
    R_w_i, p_w_i, R_i_c, p_i_c, f = _scene(rng, 6)
    R_w_c = R_w_i @ R_i_c
    p_w_c = p_w_i + np.einsum("mij,j->mi", R_w_i, p_i_c)
    uv = project(CAL, camera_point(R_w_i, p_w_i, R_i_c, p_i_c, f))
    # noiseless pixels: the linear start plus Gauss-Newton returns the point
    tri = triangulate(CAL, R_w_c, p_w_c, uv, max_iterations=10, step_tol=1e-10)
    assert tri is not None and tri.converged
    assert np.linalg.norm(tri.point_w - f) < TRI_TOL_M
    assert np.all(tri.depths_m > 0) and np.max(tri.reprojection_px) < 1e-6
    # parallax: the largest angle between two viewing rays, from the camera centres
    rays = f - p_w_c
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    assert np.isclose(tri.parallax_rad, np.arccos(np.clip(rays @ rays.T, -1, 1)).max(), atol=1e-6)
    # one outlier pixel shows up in the reprojection errors of the triangulated point
    uv_bad = uv.copy()
    uv_bad[3] += (15.0, -10.0)
    bad = triangulate(CAL, R_w_c, p_w_c, uv_bad, max_iterations=10, step_tol=1e-10)
    assert bad is not None and np.max(bad.reprojection_px) > 5.0


def test_triangulation_rejects_point_behind_cameras():
    rng = np.random.default_rng(3)
    R_w_i, p_w_i, R_i_c, p_i_c, f = _scene(rng, 4)
    R_w_c = R_w_i @ R_i_c
    p_w_c = p_w_i + np.einsum("mij,j->mi", R_w_i, p_i_c)
    # the mirrored point (behind every camera) projects to the same pixels up to sign of depth
    f_back = 2 * p_w_c.mean(axis=0) - f
    p_c = camera_point(R_w_i, p_w_i, R_i_c, p_i_c, f_back)
    assert np.all(p_c[:, 2] < 0)
    tri = triangulate(CAL, R_w_c, p_w_c, project(CAL, p_c), max_iterations=10, step_tol=1e-10)
    assert tri is None or np.any(tri.depths_m <= 0)


def test_inverse_depth_jacobian_matches_central_differences():
    """The Gauss-Newton Jacobian of the triangulation, d proj / d(alpha, beta, rho), at a point off the
    solution."""
    from factors.monocular import inverse_depth_residual

    rng = np.random.default_rng(4)
    R_w_i, p_w_i, R_i_c, p_i_c, f = _scene(rng, 5)
    R_w_c = R_w_i @ R_i_c
    p_w_c = p_w_i + np.einsum("mij,j->mi", R_w_i, p_i_c)
    uv = project(CAL, camera_point(R_w_i, p_w_i, R_i_c, p_i_c, f))
    R_rel = np.einsum("mji,jk->mik", R_w_c, R_w_c[0])
    t_rel = np.einsum("mji,mj->mi", R_w_c, p_w_c[0] - p_w_c)
    q = R_w_c[0].T @ (f - p_w_c[0])
    x = np.array([q[0] / q[2] + 0.01, q[1] / q[2] - 0.02, 1.0 / q[2] * 1.3])  # perturbed
    ok, res, J = inverse_depth_residual(CAL.fx_px, CAL.fy_px, CAL.cx_px, CAL.cy_px, R_rel, t_rel, uv, x)
    assert ok

    def proj(d):
        return uv.ravel() - inverse_depth_residual(CAL.fx_px, CAL.fy_px, CAL.cx_px, CAL.cy_px, R_rel, t_rel, uv,
                                                   x + d)[1]

    num = _numeric(proj, None, 3)
    assert np.max(np.abs(J - num)) < FD_TOL
    bad = J.copy()
    bad[:, 2] *= -1  # a sign error in the inverse-depth column
    assert np.max(np.abs(bad - num)) > WRONG_JACOBIAN_MIN_ERR

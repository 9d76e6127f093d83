"""Photometric kernels: analytic Jacobians vs central differences under T <- exp(delta^) T, robust weights
and scale estimates, the normal equations."""
import numpy as np
import pytest

from factors import photometric as ph
from factors.se3 import exp_se3, odot

FX, FY, CX, CY = 300.0, 310.0, 80.3, 60.7
H_IMG, W_IMG = 120, 160
STEP = 1e-6  # central-difference step in the twist; residuals are O(1), so O(STEP^2) truncation


def _T0():
    return exp_se3(np.array([0.02, -0.01, 0.03, 0.01, -0.02, 0.015]))


def _points(n=200, seed=0):
    rng = np.random.default_rng(seed)
    u = rng.uniform(20, W_IMG - 20, n)
    v = rng.uniform(15, H_IMG - 15, n)
    z = rng.uniform(1.0, 3.0, n)
    return np.stack([(u - CX) / FX * z, (v - CY) / FY * z, z], axis=1), rng.uniform(0, 1, n)


def _target(kind):
    u, v = np.meshgrid(np.arange(W_IMG, dtype=float), np.arange(H_IMG, dtype=float))
    if kind == "linear":  # bilinear interpolation and central differences are exact; dyadic
        gray = 0.25 + u / 256.0 - v / 512.0  # coefficients keep the float32 samples exact
        depth = 2.0 + u / 256.0 + v / 512.0
    else:  # smooth: interpolated central-difference gradients approximate the derivative to ~1%
        gray = 0.5 + 0.3 * np.sin(u / 9.0) * np.cos(v / 11.0)
        depth = 2.0 + 0.3 * np.sin(u / 25.0 + v / 30.0)
    gray = gray.astype(np.float32)
    depth = depth.astype(np.float32)
    gx, gy = ph.image_gradients(gray)
    dzx, dzy = ph.depth_gradients(depth)
    return ph.pack_target(gray, gx, gy, depth), depth, dzx, dzy


def _residuals(T, pts, inten, tgt, occl_rel_tol=0.0):
    """Stored residuals; the occlusion gate is off by default (these targets' depth is not the depth of the
    warped points: the tests of the derivatives would lose most pixels to it)."""
    tp, depth, dzx, dzy = tgt
    n = pts.shape[0]
    r, rd, zw = np.zeros(n), np.zeros(n), np.zeros(n)
    J, Jd = np.zeros((n, 6)), np.zeros((n, 6))
    flags = np.zeros(n, np.uint8)
    ph.warp_residuals(pts, inten, T, FX, FY, CX, CY, tp, depth, dzx, dzy, True, r, J, rd, Jd, zw, flags,
                      occl_rel_tol)
    return r, J, rd, Jd, flags


def _numeric_jacobians(T, pts, inten, tgt):
    n = pts.shape[0]
    Jn, Jdn = np.zeros((n, 6)), np.zeros((n, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = STEP
        rp, _, rdp, _, _ = _residuals(exp_se3(d) @ T, pts, inten, tgt)
        rm, _, rdm, _, _ = _residuals(exp_se3(-d) @ T, pts, inten, tgt)
        Jn[:, k] = (rp - rm) / (2 * STEP)
        Jdn[:, k] = (rdp - rdm) / (2 * STEP)
    return Jn, Jdn


def test_jacobians_exact_on_linear_images():
    pts, inten = _points()
    tgt = _target("linear")
    T = _T0()
    r, J, rd, Jd, flags = _residuals(T, pts, inten, tgt)
    assert np.all(flags == ph.FLAG_PHOTO | ph.FLAG_DEPTH)
    Jn, Jdn = _numeric_jacobians(T, pts, inten, tgt)
    # exact: only the O(STEP^2) truncation and rounding of the differences remain
    np.testing.assert_allclose(J, Jn, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(Jd, Jdn, rtol=1e-6, atol=1e-8)


def test_jacobians_on_smooth_images():
    pts, inten = _points(seed=1)
    tgt = _target("smooth")
    T = _T0()
    _, J, _, Jd, flags = _residuals(T, pts, inten, tgt)
    ok = flags == 3
    assert ok.mean() > 0.9
    Jn, Jdn = _numeric_jacobians(T, pts, inten, tgt)
    # gradients of sampled images vs the derivative of their bilinear interpolant: a few % per pixel,
    # much closer on average; the warp part of the chain rule is exact
    scale = np.abs(Jn[ok]).max(axis=0)
    assert np.median(np.abs(J[ok] - Jn[ok]) / scale) < 0.02
    scale_d = np.abs(Jdn[ok]).max(axis=0)
    assert np.median(np.abs(Jd[ok] - Jdn[ok]) / scale_d) < 0.02


def test_jacobian_matches_chain_rule_with_odot():
    # independent form: J = grad I . d pi / d P' . d(exp(delta^) P')/d delta, the last factor from odot
    pts, inten = _points(n=20, seed=2)
    tgt = _target("smooth")
    T = _T0()
    _, J, _, _, flags = _residuals(T, pts, inten, tgt)
    tp = tgt[0]
    for i in range(len(pts)):
        P = T @ np.append(pts[i], 1.0)
        X, Y, Z = P[:3]
        u, v = FX * X / Z + CX, FY * Y / Z + CY
        gx = ph.bilinear(np.ascontiguousarray(tp[:, :, 1]), u, v)
        gy = ph.bilinear(np.ascontiguousarray(tp[:, :, 2]), u, v)
        dpi = np.array([[FX / Z, 0, -FX * X / Z**2], [0, FY / Z, -FY * Y / Z**2]])
        expected = np.array([gx, gy]) @ dpi @ odot(P)[:3]
        np.testing.assert_allclose(J[i], expected, rtol=1e-9, atol=1e-12)


def test_invalid_warps_are_flagged():
    pts = np.array([[0.0, 0.0, 2.0], [5.0, 0.0, 1.0], [0.0, 0.0, -1.0], [np.nan, 0.0, 1.0]])
    r, J, rd, Jd, flags = _residuals(np.eye(4), pts, np.zeros(4), _target("linear"))
    assert list(flags) == [3, 0, 0, 0]  # inside; right of the image; behind the camera; NaN


def test_depth_term_needs_four_valid_neighbours():
    tp, depth, _, _ = _target("linear")
    depth = depth.copy()
    depth[60, 80] = 0.0  # a hole next to where the point lands
    dzx, dzy = ph.depth_gradients(depth)
    pts = np.array([[(80.5 - CX) / FX * 2.0, (60.5 - CY) / FY * 2.0, 2.0]])
    r, J, rd, Jd, flags = _residuals(np.eye(4), pts, np.zeros(1), (tp, depth, dzx, dzy))
    assert flags[0] == ph.FLAG_PHOTO


def test_occlusion_gate_reads_the_four_bilinear_neighbours():
    """A warped point is dropped when one of the four target pixels its bilinear look-up reads has a valid
    depth off its own by more than ``occl_rel_tol`` (relative); target holes do not gate."""
    gray = np.full((H_IMG, W_IMG), 0.5, np.float32)
    gx, gy = ph.image_gradients(gray)
    z = 2.0
    pts = np.array([[(80.5 - CX) / FX * z, (60.5 - CY) / FY * z, z]])  # lands between pixels 80..81, 60..61

    def flags_with(depth_nb, tol):
        depth = np.full((H_IMG, W_IMG), z, np.float32)
        depth[61, 81] = depth_nb  # one of the four neighbours
        tgt = (ph.pack_target(gray, gx, gy, depth), depth, *ph.depth_gradients(depth))
        return _residuals(np.eye(4), pts, np.zeros(1), tgt, occl_rel_tol=tol)[4][0]

    tol = ph.OCCLUSION_REL_TOL
    assert flags_with(z * (1 - 2 * tol), tol) == 0  # a nearer surface there: occluded / mixed pixel
    assert flags_with(z * (1 + 2 * tol), tol) == 0  # a farther surface there: mixed pixel across an edge
    assert flags_with(z * (1 + 0.5 * tol), tol) & ph.FLAG_PHOTO  # within the tolerance (noise, slant)
    assert flags_with(0.0, tol) == ph.FLAG_PHOTO  # a hole gates nothing (the depth term needs all four)
    assert flags_with(z * (1 - 2 * tol), 0.0) & ph.FLAG_PHOTO  # gate off


def _rho_huber(x, k):
    return np.where(np.abs(x) <= k, 0.5 * x**2, k * np.abs(x) - 0.5 * k**2)


def _rho_student(x, nu):
    return 0.5 * (nu + 1.0) * np.log1p(x**2 / nu)


@pytest.mark.parametrize("x", [-4.0, -1.2, -0.3, 0.2, 0.9, 2.5, 7.0])
def test_robust_weights_are_irls_weights(x):
    # IRLS weight = rho'(x) / x for the Huber and Student-t negative log-likelihoods
    h = 1e-6
    for kind, param, rho in ((ph.ROBUST_HUBER, 1.345, _rho_huber), (ph.ROBUST_STUDENT_T, 5.0, _rho_student)):
        drho = (rho(x + h, param) - rho(x - h, param)) / (2 * h)
        assert ph.robust_weight(kind, x, param) == pytest.approx(drho / x, rel=1e-6)
    assert ph.robust_weight(ph.ROBUST_NONE, x, 0.0) == 1.0
    assert ph.huber_weight(0.5, 1.0) == 1.0 and ph.huber_weight(4.0, 1.0) == 0.25


def test_student_t_scale_recovers_sigma():
    rng = np.random.default_rng(3)
    sigma, nu = 0.03, 5.0
    r = sigma * rng.standard_t(nu, 200_000)
    flags = np.ones(r.size, np.uint8)
    est = ph.student_t_scale(r, flags, ph.FLAG_PHOTO, nu, 0.0, 100, 1e-8)
    assert est == pytest.approx(sigma, rel=0.01)
    # unflagged residuals are ignored, an empty set gives 0
    flags[::2] = 0
    r[::2] = 1e3
    assert ph.student_t_scale(r, flags, ph.FLAG_PHOTO, nu, 0.0, 100, 1e-8) == pytest.approx(sigma, rel=0.02)
    assert ph.student_t_scale(r, np.zeros_like(flags), ph.FLAG_PHOTO, nu, 0.0, 10, 1e-6) == 0.0
    assert ph.median_abs(np.array([-3.0, 1.0, 2.0]), np.ones(3, np.uint8), 1) == 2.0


def test_normal_equations_fused_equals_stored():
    pts, inten = _points(n=3000, seed=4)
    tp, depth, dzx, dzy = _target("smooth")
    T = _T0()
    r, J, rd, Jd, flags = _residuals(T, pts, inten, (tp, depth, dzx, dzy))
    zw = (T[:3, :3] @ pts.T + T[:3, 3:]).T[:, 2].copy()
    for kind, param in ((ph.ROBUST_NONE, 0.0), (ph.ROBUST_HUBER, 1.345), (ph.ROBUST_STUDENT_T, 5.0)):
        stored = ph.accumulate_normal_equations(r, J, rd, Jd, zw, flags, kind, param, 0.1, 0.5, 0.01, 7)
        fused = ph.warp_accumulate(pts, inten, T, FX, FY, CX, CY, tp, depth, dzx, dzy, True,
                                   kind, param, 0.1, 0.5, 0.01, 3, 0.0)
        for a, b in zip(stored, fused):
            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-10)
        # against a plain numpy computation
        x = r / 0.1
        w = {ph.ROBUST_NONE: np.ones_like(x), ph.ROBUST_HUBER: np.minimum(1.0, 1.345 / np.abs(x)),
             ph.ROBUST_STUDENT_T: 6.0 / (5.0 + x**2)}[kind]
        m = (flags & 1) > 0
        sd = 0.01 * zw**2
        xd = rd / sd
        wd = {ph.ROBUST_NONE: np.ones_like(xd), ph.ROBUST_HUBER: np.minimum(1.0, 1.345 / np.abs(xd)),
              ph.ROBUST_STUDENT_T: 6.0 / (5.0 + xd**2)}[kind]
        md = (flags & 2) > 0
        H = (J[m].T * (w[m] / 0.01)) @ J[m] + (Jd[md].T * (0.5 * wd[md] / sd[md] ** 2)) @ Jd[md]
        g = J[m].T @ (w[m] * r[m] / 0.01) + Jd[md].T @ (0.5 * wd[md] * rd[md] / sd[md] ** 2)
        np.testing.assert_allclose(stored[0], H, rtol=1e-9)
        np.testing.assert_allclose(stored[1], g, rtol=1e-9, atol=1e-9)
        assert stored[4] == m.sum() and stored[5] == md.sum()


def test_depth_gradients_drop_edges_and_holes():
    depth = np.full((5, 6), 2.0, np.float32)
    depth[:, 3:] = 3.0  # a 1 m step between columns 2 and 3
    depth[0, 0] = 0.0
    gx, gy = ph.depth_gradients(depth)
    assert np.isnan(gx[2, 2]) and np.isnan(gx[2, 3])  # neighbours straddle the edge
    assert gx[2, 1] == 0.0 and gx[2, 4] == 0.0 and gy[2, 4] == 0.0
    assert np.isnan(gy[1, 0]) and np.isnan(gx[0, 2])  # next to the hole; image border
    ramp = (2.0 + 0.01 * np.arange(6, dtype=np.float32))[None].repeat(5, 0)  # a slanted surface stays
    assert ph.depth_gradients(ramp)[0][2, 2] == pytest.approx(0.01, rel=1e-4)


# the compiled update against factors.se3 / numpy: same formulas, so only rounding differs
EXP_SE3_TOL = 1e-14
GN_STEP_TOL = 1e-12


@pytest.mark.parametrize("scale", [1e-7, 1e-3, 0.3, 0.99, 1.01, 2.5])
def test_compiled_exp_se3_equals_factors_se3(scale):
    # both sides of SERIES_ANGLE_RAD (1 rad): the Taylor series and the closed forms
    xi = np.random.default_rng(int(scale * 1e7)).normal(size=6)
    xi[3:] *= scale / np.linalg.norm(xi[3:])
    np.testing.assert_allclose(ph.exp_se3_nb(xi), exp_se3(xi), rtol=0, atol=EXP_SE3_TOL)


@pytest.mark.parametrize("lam", [0.0, 1e-3])
def test_gauss_newton_update_is_the_damped_newton_step(lam):
    rng = np.random.default_rng(7)
    A = rng.normal(size=(6, 6))
    H = A @ A.T + 0.1 * np.eye(6)
    g = rng.normal(size=6)
    T = _T0()
    ok, T_new, norm = ph.gauss_newton_update(H, g, lam, T)
    delta = -np.linalg.solve(H + lam * np.diag(np.diag(H)), g)
    assert ok
    np.testing.assert_allclose(T_new, exp_se3(delta) @ T, rtol=0, atol=GN_STEP_TOL)
    assert norm == pytest.approx(np.linalg.norm(delta), rel=GN_STEP_TOL)


def test_gauss_newton_update_refuses_what_cholesky_refuses():
    H = np.diag([1.0, 1.0, 1.0, 1.0, 1.0, -1e-3])  # not positive definite: numpy's Cholesky raises
    with pytest.raises(np.linalg.LinAlgError):
        np.linalg.cholesky(H)
    assert not ph.gauss_newton_update(H, np.ones(6), 0.0, np.eye(4))[0]
    assert not ph.gauss_newton_update(np.full((6, 6), np.nan), np.ones(6), 0.0, np.eye(4))[0]


def test_residuals_only_equal_the_stored_residuals():
    pts, inten = _points(400, seed=5)
    pts[:20, 2] = -1.0  # behind the camera: invalid
    for kind in ("linear", "smooth"):
        tp, depth, dzx, dzy = tgt = _target(kind)
        for occl in (0.0, ph.OCCLUSION_REL_TOL):
            r, _, rd, _, flags = _residuals(_T0(), pts, inten, tgt, occl)
            n = pts.shape[0]
            r2, rd2, zw2, fl2 = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n, np.uint8)
            cnt = ph.warp_residuals_only(pts, inten, _T0(), FX, FY, CX, CY, tp, depth, dzx, dzy, True,
                                         r2, rd2, zw2, fl2, occl)
            np.testing.assert_array_equal(fl2, flags)
            assert cnt == int(np.count_nonzero(flags & ph.FLAG_PHOTO)) > 0
            m = (flags & ph.FLAG_PHOTO) > 0
            np.testing.assert_array_equal(r2[m], r[m])
            md = (flags & ph.FLAG_DEPTH) > 0
            np.testing.assert_array_equal(rd2[md], rd[md])

"""Monocular pinhole observation model, analytic Jacobians and inverse-depth triangulation.

Shared by the error-state EKF (:mod:`app.vislam.msckf`) and the GTSAM graph's landmark checks. Pixels are
undistorted: ``uv = [fx x/z + cx, fy y/z + cy]`` for a camera-frame point ``(x, y, z)`` (camera x right,
y down, z forward), the same as ``gtsam.PinholeCameraCal3_S2(pose, Cal3_S2(fx, fy, 0, cx, cy)).project``.

Frames: ``w`` world, ``i`` IMU/body, ``c`` camera; ``T_a_b`` maps b-frame points into frame a. The state
carries the IMU pose ``(R_w_i, p_w_i)``; the camera is ``T_w_c = T_w_i T_i_c``, so a world point ``f``
is at ``p_c = R_i_c^T (R_w_i^T (f - p_w_i) - p_i_c)``.

Error convention of :func:`observe` (the filter's): ``R_w_i = R_hat Exp(dtheta)`` (body-frame rotation
error), ``p_w_i = p_hat + dp`` and ``f = f_hat + df`` (world-frame additive). Then

    dp_c/ddtheta = R_i_c^T hat3(R_hat^T (f - p_hat)),  dp_c/ddp = -R_i_c^T R_hat^T,  dp_c/ddf = R_i_c^T R_hat^T

and every Jacobian is ``dproj/dp_c`` (:func:`projection_jacobian`) times these.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from factors.se3 import hat3


@dataclass(frozen=True)
class PinholeCalib:
    """Undistorted pinhole intrinsics [px] (no skew)."""

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @classmethod
    def from_K(cls, K: np.ndarray) -> PinholeCalib:
        K = np.asarray(K, dtype=float)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])


def project(cal: PinholeCalib, p_c: np.ndarray) -> np.ndarray:
    """``(..., 3)`` camera-frame points -> ``(..., 2)`` pixels (no cheirality check: see ``p_c[..., 2]``)."""
    p_c = np.asarray(p_c, dtype=float)
    z = p_c[..., 2]
    return np.stack([cal.fx_px * p_c[..., 0] / z + cal.cx_px, cal.fy_px * p_c[..., 1] / z + cal.cy_px], axis=-1)


def projection_jacobian(cal: PinholeCalib, p_c: np.ndarray) -> np.ndarray:
    """``(..., 3) -> (..., 2, 3)`` d uv / d p_c."""
    p_c = np.asarray(p_c, dtype=float)
    x, y, z = p_c[..., 0], p_c[..., 1], p_c[..., 2]
    iz = 1.0 / z
    J = np.zeros(p_c.shape[:-1] + (2, 3))
    J[..., 0, 0] = cal.fx_px * iz
    J[..., 0, 2] = -cal.fx_px * x * iz * iz
    J[..., 1, 1] = cal.fy_px * iz
    J[..., 1, 2] = -cal.fy_px * y * iz * iz
    return J


def camera_point(R_w_i: np.ndarray, p_w_i: np.ndarray, R_i_c: np.ndarray, p_i_c: np.ndarray,
                 f_w: np.ndarray) -> np.ndarray:
    """World point(s) ``f_w`` in the camera of IMU pose(s) ``(R_w_i, p_w_i)``; broadcasts over leading axes."""
    d = np.einsum("...ji,...j->...i", R_w_i, np.asarray(f_w, dtype=float) - p_w_i)  # R_w_i^T (f - p)
    return np.einsum("ji,...j->...i", R_i_c, d - p_i_c)


def observe(cal: PinholeCalib, R_w_i: np.ndarray, p_w_i: np.ndarray, R_i_c: np.ndarray, p_i_c: np.ndarray,
            f_w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Predicted pixels of ``f_w`` from IMU poses ``(R_w_i (m, 3, 3), p_w_i (m, 3))`` and Jacobians.

    Returns ``(uv (m, 2), H_theta (m, 2, 3), H_p (m, 2, 3), H_f (m, 2, 3), depth (m,))`` in the error
    convention of the module docstring; ``depth`` is the camera z (cheirality: > 0)."""
    R_w_i = np.asarray(R_w_i, dtype=float)
    d = np.einsum("mji,mj->mi", R_w_i, np.asarray(f_w, dtype=float) - p_w_i)  # R_hat^T (f - p_hat)
    p_c = (d - p_i_c) @ R_i_c  # rows R_i_c^T (d - p_i_c)
    J = projection_jacobian(cal, p_c)
    JR = J @ R_i_c.T  # d uv / d d
    H_f = JR @ np.swapaxes(R_w_i, 1, 2)
    H_theta = JR @ hat3(d)
    return project(cal, p_c), H_theta, -H_f, H_f, p_c[:, 2]


@dataclass(frozen=True)
class Triangulation:
    """A triangulated point and what the acceptance checks need.

    point_w (3,): world point; depths_m (m,): camera z in each view; reprojection_px (m,): pixel error norm
    per view; parallax_rad: largest angle between the viewing rays; iterations: Gauss-Newton iterations
    run; converged: the last step was below the tolerance."""

    point_w: np.ndarray
    depths_m: np.ndarray
    reprojection_px: np.ndarray
    parallax_rad: float
    iterations: int
    converged: bool


@njit(cache=True)
def inverse_depth_residual(fx, fy, cx, cy, R_rel, t_rel, uv, x):
    """Pixel residuals ``uv - proj(p_cj)`` (2m,) of an inverse-depth point ``x = (alpha, beta, rho)``
    anchored in view 0, and their Jacobian (2m, 3) ``d proj / d x``; views j see ``rho p_cj = R_rel[j]
    (alpha, beta, 1) + rho t_rel[j]`` (``R_rel[j] = R_w_cj^T R_w_c0``, ``t_rel[j] = R_w_cj^T (p_c0 - p_cj)``).
    ``ok`` False when a view has the point at or behind it."""
    m = uv.shape[0]
    res = np.empty(2 * m)
    J = np.empty((2 * m, 3))
    for j in range(m):
        h = R_rel[j, :, 0] * x[0] + R_rel[j, :, 1] * x[1] + R_rel[j, :, 2] + x[2] * t_rel[j]
        if h[2] <= 0:
            return False, res, J
        iz = 1.0 / h[2]
        xn, yn = h[0] * iz, h[1] * iz
        res[2 * j] = uv[j, 0] - (fx * xn + cx)
        res[2 * j + 1] = uv[j, 1] - (fy * yn + cy)
        for c in range(3):
            d = R_rel[j, :, c] if c < 2 else t_rel[j]  # dh / dx_c
            J[2 * j, c] = fx * iz * (d[0] - xn * d[2])
            J[2 * j + 1, c] = fy * iz * (d[1] - yn * d[2])
    return True, res, J


@njit(cache=True)
def _triangulate_kernel(fx, fy, cx, cy, R_w_c, p_w_c, uv, max_iterations, step_tol):
    """Compiled body of :func:`triangulate`: ``(ok, point, depths, reprojection, parallax, iterations,
    converged)``."""
    m = uv.shape[0]
    b = np.empty((m, 3))
    for j in range(m):
        bc = np.array([(uv[j, 0] - cx) / fx, (uv[j, 1] - cy) / fy, 1.0])
        bw = R_w_c[j] @ bc
        b[j] = bw / np.sqrt(bw @ bw)
    cmin = 1.0
    for j in range(m):
        for i in range(j + 1, m):
            c = b[j] @ b[i]
            if c < cmin:
                cmin = c
    parallax = np.arccos(max(-1.0, min(1.0, cmin)))
    A = np.zeros((3, 3))
    rhs = np.zeros(3)
    for j in range(m):
        Pj = np.eye(3) - np.outer(b[j], b[j])  # projector orthogonal to ray j
        A += Pj
        rhs += Pj @ p_w_c[j]
    empty = np.zeros(0)
    if abs(np.linalg.det(A)) < 1e-12:
        return False, np.zeros(3), empty, empty, parallax, 0, False
    f = np.linalg.solve(A, rhs)
    R0 = R_w_c[0]
    p0 = p_w_c[0]
    q = R0.T @ (f - p0)
    if not q[2] > 0:
        return False, f, empty, empty, parallax, 0, False
    x = np.array([q[0] / q[2], q[1] / q[2], 1.0 / q[2]])
    # every view relative to the anchor: rho p_cj = R_rel (alpha, beta, 1) + rho t_rel
    R_rel = np.empty((m, 3, 3))
    t_rel = np.empty((m, 3))
    for j in range(m):
        R_rel[j] = R_w_c[j].T @ R0
        t_rel[j] = R_w_c[j].T @ (p0 - p_w_c[j])
    converged = False
    it = 0
    for it in range(1, max_iterations + 1):
        ok, res, J = inverse_depth_residual(fx, fy, cx, cy, R_rel, t_rel, uv, x)
        if not ok:
            break
        JtJ = J.T @ J
        if abs(np.linalg.det(JtJ)) < 1e-300:
            break
        step = np.linalg.solve(JtJ, J.T @ res)
        x = x + step
        if np.max(np.abs(step)) < step_tol:
            converged = True
            break
    if not x[2] > 0:
        return False, f, empty, empty, parallax, it, False
    f = p0 + R0 @ np.array([x[0], x[1], 1.0]) / x[2]
    depths = np.empty(m)
    reproj = np.empty(m)
    for j in range(m):
        pc = R_w_c[j].T @ (f - p_w_c[j])
        depths[j] = pc[2]
        if pc[2] > 0:
            du = uv[j, 0] - (fx * pc[0] / pc[2] + cx)
            dv = uv[j, 1] - (fy * pc[1] / pc[2] + cy)
            reproj[j] = np.sqrt(du * du + dv * dv)
        else:
            reproj[j] = np.inf
    return True, f, depths, reproj, parallax, it, converged


def triangulate(cal: PinholeCalib, R_w_c: np.ndarray, p_w_c: np.ndarray, uv: np.ndarray,
                max_iterations: int, step_tol: float) -> Triangulation | None:
    """Triangulate one track seen from camera poses ``(R_w_c (m, 3, 3), p_w_c (m, 3))`` at pixels ``uv``.

    Linear start (the point minimising the summed squared distances to the rays), then Gauss-Newton on
    the pixel reprojection error in inverse-depth coordinates ``(alpha, beta, rho)`` anchored in the
    first view: ``f = p_0 + R_0 [alpha, beta, 1] / rho``. Stops when the step's largest component is below
    ``step_tol`` (alpha, beta unitless; rho in 1/m). None when the linear system is singular or the
    point ends behind the anchor. Compiled with numba (a track costs ~100 numpy calls otherwise)."""
    f = lambda x: np.ascontiguousarray(x, dtype=float)  # noqa: E731
    ok, point, depths, reproj, parallax, it, conv = _triangulate_kernel(
        cal.fx_px, cal.fy_px, cal.cx_px, cal.cy_px, f(R_w_c), f(p_w_c), f(uv), int(max_iterations), float(step_tol))
    if not ok:
        return None
    return Triangulation(point, depths, reproj, float(parallax), int(it), bool(conv))

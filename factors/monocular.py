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


def triangulate(cal: PinholeCalib, R_w_c: np.ndarray, p_w_c: np.ndarray, uv: np.ndarray,
                max_iterations: int, step_tol: float) -> Triangulation | None:
    """Triangulate one track seen from camera poses ``(R_w_c (m, 3, 3), p_w_c (m, 3))`` at pixels ``uv``.

    Linear start (the point minimising the summed squared distances to the rays), then Gauss-Newton on
    the pixel reprojection error in inverse-depth coordinates ``(alpha, beta, rho)`` anchored in the
    first view: ``f = p_0 + R_0 [alpha, beta, 1] / rho``. Stops when the step's largest component is below
    ``step_tol`` (alpha, beta unitless; rho in 1/m). None when the linear system is singular or the
    start is behind the anchor."""
    m = len(uv)
    bear_c = np.column_stack([(uv[:, 0] - cal.cx_px) / cal.fx_px, (uv[:, 1] - cal.cy_px) / cal.fy_px, np.ones(m)])
    b = np.einsum("mij,mj->mi", R_w_c, bear_c)
    b /= np.linalg.norm(b, axis=1, keepdims=True)
    # parallax: the largest angle between any ray and the anchor's ray, or the pair of extreme rays
    cosang = np.clip(b @ b.T, -1.0, 1.0)
    parallax = float(np.arccos(cosang.min()))
    Pm = np.eye(3)[None] - b[:, :, None] * b[:, None, :]  # projectors orthogonal to each ray
    A = Pm.sum(axis=0)
    rhs = np.einsum("mij,mj->i", Pm, p_w_c)
    try:
        f = np.linalg.solve(A, rhs)
    except np.linalg.LinAlgError:
        return None
    R0, p0 = R_w_c[0], p_w_c[0]
    q = R0.T @ (f - p0)
    if not q[2] > 0:
        return None
    x = np.array([q[0] / q[2], q[1] / q[2], 1.0 / q[2]])
    # relative poses of every view w.r.t. the anchor: p_c = R_cj_c0 (a, b, 1) + rho t, scaled by 1/rho
    R_rel = np.einsum("mji,jk->mik", R_w_c, R0)  # R_w_cj^T R_w_c0
    t_rel = np.einsum("mji,mj->mi", R_w_c, p0 - p_w_c)  # R_w_cj^T (p0 - pj)
    converged = False
    it = 0
    fx, fy = cal.fx_px, cal.fy_px
    Jx = np.empty((m, 2, 3))
    dh = np.stack([R_rel[:, :, 0], R_rel[:, :, 1], t_rel], axis=2)  # (m, 3, 3) dh / d(alpha, beta, rho)
    for it in range(1, max_iterations + 1):
        # h = rho * p_cj = R_rel (alpha, beta, 1) + rho t_rel; the projection of h is that of p_cj
        h = R_rel[:, :, 0] * x[0] + R_rel[:, :, 1] * x[1] + R_rel[:, :, 2] + x[2] * t_rel
        if np.any(h[:, 2] <= 0):
            break
        iz = 1.0 / h[:, 2]
        xn, yn = h[:, 0] * iz, h[:, 1] * iz
        res = np.column_stack([uv[:, 0] - (fx * xn + cal.cx_px), uv[:, 1] - (fy * yn + cal.cy_px)]).ravel()
        # d uv / d(alpha, beta, rho): the projection Jacobian times dh
        Jx[:, 0, :] = (fx * iz)[:, None] * (dh[:, 0, :] - xn[:, None] * dh[:, 2, :])
        Jx[:, 1, :] = (fy * iz)[:, None] * (dh[:, 1, :] - yn[:, None] * dh[:, 2, :])
        J2 = Jx.reshape(2 * m, 3)
        try:
            step = np.linalg.solve(J2.T @ J2, J2.T @ res)
        except np.linalg.LinAlgError:
            return None
        x = x + step
        if np.max(np.abs(step)) < step_tol:
            converged = True
            break
    if not x[2] > 0:
        return None
    f = p0 + R0 @ np.array([x[0], x[1], 1.0]) / x[2]
    p_c = np.einsum("mji,mj->mi", R_w_c, f - p_w_c)
    with np.errstate(divide="ignore", invalid="ignore"):
        reproj = np.linalg.norm(uv - project(cal, p_c), axis=1)
    return Triangulation(f, p_c[:, 2], np.where(p_c[:, 2] > 0, reproj, np.inf), parallax, it, converged)

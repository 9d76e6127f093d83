"""Stereo track errors as AR(1): the graphs' stereo residual and its prewhitened (Prais-Winsten) form.

The graphs' stereo factor is GTSAM's ``GenericStereoFactor3D(StereoPoint2(uL, uR, v), noise, X, L,
Cal3_S2Stereo(fx, fy, 0, cx, cy, b), body_P_sensor = T_i_c)``; its unwhitened error is the predicted minus the
measured stereo point::

    r(T_w_i, m_w) = proj(T_c_i T_w_i^-1 m_w) - z,   proj(x, y, z) = (fx x / z + cx, fx (x - b) / z + cx, fy y / z + cy).

If the pixel errors of one track are AR(1) across consecutive frames, e_k = rho e_{k-1} + eta_k with eta white of
sigma_eta = sigma sqrt(1 - rho^2) (sigma the marginal sigma), the exact likelihood of the track is the
prewhitened one: its first observation keeps the factor r_1 with the marginal sigma, every later observation k
(seen at frames k-1 and k of the same track) becomes

    e_k = r_k(X_k, L) - rho r_{k-1}(X_{k-1}, L),   sigma_eta per row,

a function of (X_{k-1}, X_k, L). A gap in the track (not consecutive frames) restarts with a marginal factor.

Jacobians are w.r.t. GTSAM's Pose3 retraction, a RIGHT increment ``X' = X Exp(xi)`` with ``xi = [w; v]``
(rotation first), and the Point3 landmark's additive increment. With ``p_i = X^-1 m`` (the point in the IMU frame)
``X'^-1 m = Exp(-xi) p_i ~ p_i + hat(p_i) w - v``, so ``dp_c/dxi = R_c_i [hat(p_i), -I]`` and ``dp_c/dm = R_c_i
R_w_i^T``. A point behind the camera (depth <= 0) gives GTSAM's behaviour without cheirality exceptions: the
constant error ``2 fx`` on every row and zero Jacobians.
"""
from __future__ import annotations

import gtsam
import numpy as np

from factors.se3 import hat3


def _pose_parts(T_w_i) -> tuple[np.ndarray, np.ndarray]:
    """(R_w_i, t_w_i) of a 4x4 array or a gtsam.Pose3."""
    M = T_w_i.matrix() if isinstance(T_w_i, gtsam.Pose3) else np.asarray(T_w_i, dtype=float)
    return M[:3, :3], M[:3, 3]


def stereo_residual(K: np.ndarray, T_c_i: np.ndarray, T_w_i, m_w: np.ndarray, z3: np.ndarray,
                    jacobians: bool = True) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None, bool]:
    """GenericStereoFactor3D's unwhitened error (3,) of one observation z3 = (uL, uR, v) [px] of the world point
    m_w (3,) [m] from the IMU pose T_w_i (4x4 or Pose3), camera extrinsic T_c_i (4x4: IMU -> camera).

    ``K = (fx, fy, cx, cy, b)`` [px, px, px, px, m]. Returns ``(r, H_pose (3, 6) in [w; v] right-increment
    coordinates, H_m (3, 3), front)``; ``front`` False: the point is not in front of the camera (constant error
    2 fx, zero Jacobians, as GTSAM without cheirality exceptions)."""
    fx, fy, cx, cy, b = K
    R_w_i, t_w_i = _pose_parts(T_w_i)
    p_i = R_w_i.T @ (np.asarray(m_w, dtype=float) - t_w_i)
    R_c_i = T_c_i[:3, :3]
    p_c = R_c_i @ p_i + T_c_i[:3, 3]
    x, y, d = p_c
    if d <= 0.0:
        r = np.full(3, 2.0 * fx)
        return r, (np.zeros((3, 6)) if jacobians else None), (np.zeros((3, 3)) if jacobians else None), False
    inv_d = 1.0 / d
    r = np.array([fx * x * inv_d + cx, fx * (x - b) * inv_d + cx, fy * y * inv_d + cy]) - np.asarray(z3, dtype=float)
    if not jacobians:
        return r, None, None, True
    D = np.array([[fx * inv_d, 0.0, -fx * x * inv_d**2],
                  [fx * inv_d, 0.0, -fx * (x - b) * inv_d**2],
                  [0.0, fy * inv_d, -fy * y * inv_d**2]])
    DR = D @ R_c_i
    H_pose = np.hstack([DR @ hat3(p_i), -DR])
    H_m = DR @ R_w_i.T
    return r, H_pose, H_m, True


def prewhitened_stereo_residual(K: np.ndarray, T_c_i: np.ndarray, T_w_i_prev, T_w_i, m_w: np.ndarray,
                                z3_prev: np.ndarray, z3: np.ndarray, rho: float, jacobians: bool = True):
    """The prewhitened residual ``r_k - rho r_{k-1}`` (3,) of a track's observation z3 at pose T_w_i following its
    observation z3_prev at T_w_i_prev (the previous frame), with its Jacobians w.r.t. the previous pose, the pose
    (3, 6 each, [w; v] right increments) and the landmark (3, 3). Either point behind its camera: the constant
    error 2 fx on every row and zero Jacobians (GTSAM's stereo factor's behaviour). Returns
    ``(e, H_prev, H_pose, H_m, front)``."""
    r1, Hp1, Hm1, f1 = stereo_residual(K, T_c_i, T_w_i_prev, m_w, z3_prev, jacobians)
    r2, Hp2, Hm2, f2 = stereo_residual(K, T_c_i, T_w_i, m_w, z3, jacobians)
    if not (f1 and f2):
        z = (lambda *s: np.zeros(s)) if jacobians else (lambda *s: None)
        return np.full(3, 2.0 * K[0]), z(3, 6), z(3, 6), z(3, 3), False
    e = r2 - rho * r1
    if not jacobians:
        return e, None, None, None, True
    return e, -rho * Hp1, Hp2, Hm2 - rho * Hm1, True


def calib_tuple(K: gtsam.Cal3_S2Stereo) -> np.ndarray:
    """(fx, fy, cx, cy, b) of a GTSAM stereo calibration (its skew must be 0, the graphs' calibration)."""
    if K.skew() != 0.0:
        raise ValueError("the stereo residual assumes a zero skew calibration")
    return np.array([K.fx(), K.fy(), K.px(), K.py(), K.baseline()])


def prewhitened_stereo_factor(noise, key_prev: int, key_pose: int, key_landmark: int, z3_prev: np.ndarray,
                              z3: np.ndarray, rho: float, K: gtsam.Cal3_S2Stereo, body_P_sensor) -> gtsam.CustomFactor:
    """A ``gtsam.CustomFactor`` on (X_{k-1}, X_k, L_j) with error :func:`prewhitened_stereo_residual` and
    ``noise`` (sigma_eta per row, under the graphs' robust kernel: the kernel acts on this prewhitened residual
    in its whitened units). ``body_P_sensor``: the camera in the IMU frame, T_i_c, as the Pose3 the graphs' own
    GenericStereoFactor3D gets (a 4x4 array is converted the same way: GTSAM's Pose3 of a slightly non-orthonormal
    matrix differs from it at 1e-6, so the residual uses GTSAM's)."""
    Kt = calib_tuple(K)
    bPs = body_P_sensor if isinstance(body_P_sensor, gtsam.Pose3) else gtsam.Pose3(np.asarray(body_P_sensor, float))
    T_c_i = bPs.inverse().matrix()
    z_prev = np.asarray(z3_prev, dtype=float).copy()
    z_cur = np.asarray(z3, dtype=float).copy()
    rho = float(rho)

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jac) -> np.ndarray:
        kp, kx, kl = this.keys()
        e, Hp, Hx, Hm, _ = prewhitened_stereo_residual(Kt, T_c_i, values.atPose3(kp), values.atPose3(kx),
                                                       values.atPoint3(kl), z_prev, z_cur, rho, jac is not None)
        if jac is not None:
            jac[0], jac[1], jac[2] = Hp, Hx, Hm
        return e

    return gtsam.CustomFactor(noise, gtsam.KeyVector([key_prev, key_pose, key_landmark]), error)

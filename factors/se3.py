"""SE(3)/SO(3) tools shared by the RGB-D frontend, the pose-graph optimiser and the visual-inertial EKF.

Conventions (used everywhere in slamlab):
- a twist is ``xi = [v; w]`` (translation part first, as in the exercise and the ECE 276A report),
- ``hat(xi)`` is the 4x4 matrix ``[[hat3(w), v], [0, 0]]``, ``exp_se3(xi) = expm(hat(xi))``,
- increments are left-multiplied: ``T <- exp_se3(delta) @ T``,
- ``adjoint(T)`` is the 6x6 matrix with ``exp(hat(Ad_T xi)) = T exp(hat(xi)) T^-1`` for ``xi = [v; w]``,
- ``odot(p)`` for a homogeneous point p = [s; 1]: ``hat(xi) @ p == odot(p) @ xi`` (4x6).
Closed forms with Taylor fallbacks near zero rotation; all functions are pure numpy.
"""
from __future__ import annotations

import numpy as np

_SMALL_ANGLE_RAD = 1e-8  # log_so3: below this the skew part is the exact answer to double precision
# Below this angle the Jacobian coefficients use Taylor series to theta^4: the truncation error is
# O(theta^6) < 1e-12, while the closed forms lose digits to cancellation (1 - cos) near zero.
_SERIES_ANGLE_RAD = 1e-2


def _coeffs(th: float) -> tuple[float, float, float]:
    """sin(t)/t, (1 - cos t)/t^2, (t - sin t)/t^3 — stable for every t >= 0."""
    if th < _SERIES_ANGLE_RAD:
        t2 = th * th
        return 1.0 - t2 / 6.0 + t2 * t2 / 120.0, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
    return np.sin(th) / th, (1.0 - np.cos(th)) / th**2, (th - np.sin(th)) / th**3


def hat3(w: np.ndarray) -> np.ndarray:
    """Skew-symmetric 3x3 matrix with ``hat3(w) @ x == cross(w, x)``."""
    wx, wy, wz = np.asarray(w, dtype=float).reshape(3)
    return np.array([[0.0, -wz, wy], [wz, 0.0, -wx], [-wy, wx, 0.0]])


def vee3(W: np.ndarray) -> np.ndarray:
    return np.array([W[2, 1], W[0, 2], W[1, 0]], dtype=float)


def hat(xi: np.ndarray) -> np.ndarray:
    """4x4 twist matrix of ``xi = [v; w]``."""
    xi = np.asarray(xi, dtype=float).reshape(6)
    M = np.zeros((4, 4))
    M[:3, :3] = hat3(xi[3:])
    M[:3, 3] = xi[:3]
    return M


def vee(M: np.ndarray) -> np.ndarray:
    return np.concatenate([M[:3, 3], vee3(M[:3, :3])])


def exp_so3(w: np.ndarray) -> np.ndarray:
    w = np.asarray(w, dtype=float).reshape(3)
    W = hat3(w)
    a, b, _ = _coeffs(float(np.linalg.norm(w)))
    return np.eye(3) + a * W + b * (W @ W)


def log_so3(R: np.ndarray) -> np.ndarray:
    R = np.asarray(R, dtype=float)
    cos_th = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    th = float(np.arccos(cos_th))
    if th < _SMALL_ANGLE_RAD:
        return vee3(R - R.T) / 2.0
    if np.pi - th < 1e-6:
        # near pi: axis from the symmetric part, sign from the skew part
        B = (R + np.eye(3)) / 2.0
        axis = np.sqrt(np.clip(np.diag(B), 0.0, None))
        k = int(np.argmax(axis))
        axis = B[k] / axis[k]
        axis /= np.linalg.norm(axis)
        s = vee3(R - R.T)
        if np.dot(axis, s) < 0:
            axis = -axis
        return th * axis
    return th / (2.0 * np.sin(th)) * vee3(R - R.T)


def left_jacobian_so3(w: np.ndarray) -> np.ndarray:
    """J_l(w) with ``exp(w + dw) ~= exp(J_l dw) exp(w)``; also the V matrix of exp_se3."""
    w = np.asarray(w, dtype=float).reshape(3)
    W = hat3(w)
    _, b, c = _coeffs(float(np.linalg.norm(w)))
    return np.eye(3) + b * W + c * (W @ W)


def left_jacobian_inv_so3(w: np.ndarray) -> np.ndarray:
    w = np.asarray(w, dtype=float).reshape(3)
    th = float(np.linalg.norm(w))
    W = hat3(w)
    if th < _SERIES_ANGLE_RAD:
        t2 = th * th
        coef = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0
    else:
        coef = (1.0 / th**2) * (1.0 - (th * np.sin(th)) / (2.0 * (1.0 - np.cos(th))))
    return np.eye(3) - 0.5 * W + coef * (W @ W)


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """Closed-form exponential of ``xi = [v; w]``: 4x4 homogeneous transform."""
    xi = np.asarray(xi, dtype=float).reshape(6)
    T = np.eye(4)
    T[:3, :3] = exp_so3(xi[3:])
    T[:3, 3] = left_jacobian_so3(xi[3:]) @ xi[:3]
    return T


def log_se3(T: np.ndarray) -> np.ndarray:
    """Inverse of :func:`exp_se3`: returns ``[v; w]``."""
    T = np.asarray(T, dtype=float)
    w = log_so3(T[:3, :3])
    v = left_jacobian_inv_so3(w) @ T[:3, 3]
    return np.concatenate([v, w])


def inv_se3(T: np.ndarray) -> np.ndarray:
    T = np.asarray(T, dtype=float)
    Ti = np.eye(4)
    Ti[:3, :3] = T[:3, :3].T
    Ti[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return Ti


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint for ``[v; w]`` twists: ``[[R, hat3(t) R], [0, R]]``."""
    T = np.asarray(T, dtype=float)
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[:3, 3:] = hat3(t) @ R
    A[3:, 3:] = R
    return A


def curly_hat(xi: np.ndarray) -> np.ndarray:
    """6x6 ``ad`` matrix of a twist (the report's ``u`` curly-hat): ``[[hat3(w), hat3(v)], [0, hat3(w)]]``."""
    xi = np.asarray(xi, dtype=float).reshape(6)
    A = np.zeros((6, 6))
    A[:3, :3] = hat3(xi[3:])
    A[:3, 3:] = hat3(xi[:3])
    A[3:, 3:] = hat3(xi[3:])
    return A


def odot(p: np.ndarray) -> np.ndarray:
    """4x6 matrix with ``hat(xi) @ p == odot(p) @ xi`` for a homogeneous point ``p = [s; lam]``."""
    p = np.asarray(p, dtype=float).reshape(4)
    M = np.zeros((4, 6))
    M[:3, :3] = p[3] * np.eye(3)
    M[:3, 3:] = -hat3(p[:3])
    return M


def project_se3(T: np.ndarray) -> np.ndarray:
    """Nearest rigid transform: the rotation block replaced by its closest rotation (SVD, det +1).

    Chains of products (``T_w_kf @ T_r_t``, constant-velocity predictions ``T @ inv(T2) @ T``) slowly
    lose orthonormality, and ``inv_se3`` (a transpose) then amplifies the defect: re-project such chains.
    """
    T = np.array(T, dtype=float)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    T[:3, :3] = U @ D @ Vt
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T

"""SE(3) between-factor maths for pose-graph optimisation, batched over edges (pure numpy).

Conventions are those of :mod:`factors.se3`: twists ``xi = [v; w]``, left-multiplied increments
``T <- exp(delta^) T``, ``Ad_T = [[R, t^ R], [0, R]]``.

Residual of an edge (i, j) with measurement ``Z_ij`` (the pose of j in i's frame)::

    E_ij = Z_ij^-1 T_i^-1 T_j,        r_ij = log(E_ij)  (6-vector [v; w])

Jacobians wrt left increments (derivation in docs/pose_graph.md)::

    T_j <- exp(d_j) T_j:  E <- Z^-1 T_i^-1 exp(d_j) T_j = E exp(Ad_{T_j^-1} d_j)
    T_i <- exp(d_i) T_i:  E <- Z^-1 T_i^-1 exp(-d_i) T_j = E exp(-Ad_{T_j^-1} d_i)
    log(E exp(eps)) = r + J_r^-1(r) eps + O(eps^2),   J_r^-1(r) = J_l^-1(-r)

    dr/dd_j =  J_r^-1(r) Ad_{T_j^-1}        dr/dd_i = -J_r^-1(r) Ad_{T_j^-1}

``jacobian_mode="exact"`` uses the closed-form SE(3) inverse left Jacobian
``J_l^-1(xi) = [[A, -A Q A], [0, A]]`` with ``A = J_l^-1_SO3(w)`` and Barfoot's ``Q(v, w)``;
``"first_order"`` uses the common approximation ``J_r^-1(r) ~= I + 1/2 ad(r)`` (exact to O(|r|^2),
which is tiny at convergence). The optimiser (:mod:`app.rgbd.backend.gauss_newton`) defaults to "exact".
"""
from __future__ import annotations

from typing import Literal

import numpy as np

JacobianMode = Literal["exact", "first_order"]

# Below this rotation angle the closed-form coefficients (which suffer cancellation, e.g.
# (2t - 3 sin t + t cos t) / t^5) are replaced by their Taylor series; truncation error at 0.1 rad
# is < 1e-13 relative, the closed forms' rounding error there is ~1e-10 relative.
_TAYLOR_ANGLE_RAD = 0.1


def skew(w: np.ndarray) -> np.ndarray:
    """(N,3) -> (N,3,3) skew matrices."""
    w = np.asarray(w, dtype=float)
    S = np.zeros(w.shape[:-1] + (3, 3))
    S[..., 0, 1] = -w[..., 2]
    S[..., 0, 2] = w[..., 1]
    S[..., 1, 0] = w[..., 2]
    S[..., 1, 2] = -w[..., 0]
    S[..., 2, 0] = -w[..., 1]
    S[..., 2, 1] = w[..., 0]
    return S


def _coeffs(theta: np.ndarray, closed, series) -> np.ndarray:
    """Evaluate a coefficient with its closed form for large angles and its series for small ones."""
    small = theta < _TAYLOR_ANGLE_RAD
    t_safe = np.where(small, 1.0, theta)
    return np.where(small, series(theta), closed(t_safe))


def _sinc(t):
    return _coeffs(t, lambda x: np.sin(x) / x, lambda x: 1 - x**2 / 6 + x**4 / 120 - x**6 / 5040)


def _c_one_minus_cos(t):  # (1 - cos t) / t^2
    return _coeffs(t, lambda x: (1 - np.cos(x)) / x**2,
                   lambda x: 0.5 - x**2 / 24 + x**4 / 720 - x**6 / 40320)


def _c_t_minus_sin(t):  # (t - sin t) / t^3
    return _coeffs(t, lambda x: (x - np.sin(x)) / x**3,
                   lambda x: 1 / 6 - x**2 / 120 + x**4 / 5040 - x**6 / 362880)


def _c_jl_inv(t):  # (1/t^2) (1 - t sin t / (2 (1 - cos t)))
    return _coeffs(t, lambda x: (1 - x * np.sin(x) / (2 * (1 - np.cos(x)))) / x**2,
                   lambda x: 1 / 12 + x**2 / 720 + x**4 / 30240)


def _c_q2(t):  # (t^2 + 2 cos t - 2) / (2 t^4)
    return _coeffs(t, lambda x: (x**2 + 2 * np.cos(x) - 2) / (2 * x**4),
                   lambda x: 1 / 24 - x**2 / 720 + x**4 / 40320)


def _c_q3(t):  # (2 t - 3 sin t + t cos t) / (2 t^5)
    return _coeffs(t, lambda x: (2 * x - 3 * np.sin(x) + x * np.cos(x)) / (2 * x**5),
                   lambda x: 1 / 120 - x**2 / 2520 + x**4 / 120960)


def exp_so3(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w, axis=-1)
    W = skew(w)
    return np.eye(3) + _sinc(th)[..., None, None] * W + _c_one_minus_cos(th)[..., None, None] * (W @ W)


def jl_so3(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w, axis=-1)
    W = skew(w)
    return (np.eye(3) + _c_one_minus_cos(th)[..., None, None] * W
            + _c_t_minus_sin(th)[..., None, None] * (W @ W))


def jl_inv_so3(w: np.ndarray) -> np.ndarray:
    th = np.linalg.norm(w, axis=-1)
    W = skew(w)
    return np.eye(3) - 0.5 * W + _c_jl_inv(th)[..., None, None] * (W @ W)


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """(N,3,3) -> (N,4) unit quaternions [x, y, z, w] with w >= 0 (Shepperd's method, robust)."""
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    cand = np.stack([tr, m00, m11, m22], axis=-1)
    k = np.argmax(cand, axis=-1)
    q = np.empty(R.shape[:-2] + (4,))
    # case w largest
    s = np.sqrt(np.maximum(1.0 + tr, 1e-300)) * 2
    qw = np.stack([(R[..., 2, 1] - R[..., 1, 2]) / s, (R[..., 0, 2] - R[..., 2, 0]) / s,
                   (R[..., 1, 0] - R[..., 0, 1]) / s, 0.25 * s], axis=-1)
    s = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, 1e-300)) * 2
    qx = np.stack([0.25 * s, (R[..., 0, 1] + R[..., 1, 0]) / s, (R[..., 0, 2] + R[..., 2, 0]) / s,
                   (R[..., 2, 1] - R[..., 1, 2]) / s], axis=-1)
    s = np.sqrt(np.maximum(1.0 - m00 + m11 - m22, 1e-300)) * 2
    qy = np.stack([(R[..., 0, 1] + R[..., 1, 0]) / s, 0.25 * s, (R[..., 1, 2] + R[..., 2, 1]) / s,
                   (R[..., 0, 2] - R[..., 2, 0]) / s], axis=-1)
    s = np.sqrt(np.maximum(1.0 - m00 - m11 + m22, 1e-300)) * 2
    qz = np.stack([(R[..., 0, 2] + R[..., 2, 0]) / s, (R[..., 1, 2] + R[..., 2, 1]) / s, 0.25 * s,
                   (R[..., 1, 0] - R[..., 0, 1]) / s], axis=-1)
    q = np.where((k == 0)[..., None], qw, np.where((k == 1)[..., None], qx,
                 np.where((k == 2)[..., None], qy, qz)))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """(N,4) [x, y, z, w] (normalised here) -> (N,3,3)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - z * w)
    R[..., 0, 2] = 2 * (x * z + y * w)
    R[..., 1, 0] = 2 * (x * y + z * w)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - x * w)
    R[..., 2, 0] = 2 * (x * z - y * w)
    R[..., 2, 1] = 2 * (y * z + x * w)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def log_so3(R: np.ndarray) -> np.ndarray:
    """(N,3,3) -> (N,3) rotation vectors, angle in [0, pi], robust near 0 and pi (via quaternions)."""
    q = rotation_to_quaternion(R)
    n = np.linalg.norm(q[..., :3], axis=-1)
    qw = q[..., 3]
    small = n < 1e-8
    # angle = 2 atan2(n, qw); factor = angle / n; for small n, 2/qw (1 - n^2/(3 qw^2))
    factor = np.where(small, 2.0 / np.maximum(qw, 1e-300) * (1 - n**2 / (3 * qw**2)),
                      2.0 * np.arctan2(n, qw) / np.where(small, 1.0, n))
    return factor[..., None] * q[..., :3]


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """(N,6) [v; w] -> (N,4,4)."""
    xi = np.asarray(xi, dtype=float)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = exp_so3(xi[..., 3:])
    T[..., :3, 3] = np.einsum("...ij,...j->...i", jl_so3(xi[..., 3:]), xi[..., :3])
    T[..., 3, 3] = 1.0
    return T


def log_se3(T: np.ndarray) -> np.ndarray:
    """(N,4,4) -> (N,6) [v; w]."""
    w = log_so3(T[..., :3, :3])
    v = np.einsum("...ij,...j->...i", jl_inv_so3(w), T[..., :3, 3])
    return np.concatenate([v, w], axis=-1)


def inv_se3(T: np.ndarray) -> np.ndarray:
    Ti = np.zeros_like(T)
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, T[..., :3, 3])
    Ti[..., 3, 3] = 1.0
    return Ti


def adjoint(T: np.ndarray) -> np.ndarray:
    """(N,4,4) -> (N,6,6) ``[[R, t^ R], [0, R]]``."""
    R, t = T[..., :3, :3], T[..., :3, 3]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., :3, 3:] = skew(t) @ R
    A[..., 3:, 3:] = R
    return A


def curly_hat(xi: np.ndarray) -> np.ndarray:
    """(N,6) -> (N,6,6) ``ad(xi) = [[w^, v^], [0, w^]]``."""
    A = np.zeros(np.shape(xi)[:-1] + (6, 6))
    W = skew(xi[..., 3:])
    A[..., :3, :3] = W
    A[..., :3, 3:] = skew(xi[..., :3])
    A[..., 3:, 3:] = W
    return A


def q_matrix(xi: np.ndarray) -> np.ndarray:
    """Barfoot's Q(v, w) (upper-right block of the SE(3) left Jacobian), (N,6) -> (N,3,3)."""
    xi = np.asarray(xi, dtype=float)
    P = skew(xi[..., :3])
    W = skew(xi[..., 3:])
    th = np.linalg.norm(xi[..., 3:], axis=-1)
    WP, PW = W @ P, P @ W
    WPW = WP @ W
    c1 = _c_t_minus_sin(th)[..., None, None]
    c2 = _c_q2(th)[..., None, None]
    c3 = _c_q3(th)[..., None, None]
    return (0.5 * P + c1 * (WP + PW + WPW) + c2 * (W @ WP + PW @ W - 3 * WPW)
            + c3 * (WPW @ W + W @ WPW))


def jl_se3(xi: np.ndarray) -> np.ndarray:
    """SE(3) left Jacobian ``[[J, Q], [0, J]]`` (exp(xi + d) ~= exp(J_l d) exp(xi)), (N,6) -> (N,6,6)."""
    J = jl_so3(xi[..., 3:])
    out = np.zeros(np.shape(xi)[:-1] + (6, 6))
    out[..., :3, :3] = J
    out[..., 3:, 3:] = J
    out[..., :3, 3:] = q_matrix(xi)
    return out


def jl_inv_se3(xi: np.ndarray) -> np.ndarray:
    """Exact SE(3) inverse left Jacobian ``[[A, -A Q A], [0, A]]``, A = J_l^-1_SO3(w); (N,6) -> (N,6,6)."""
    A = jl_inv_so3(xi[..., 3:])
    out = np.zeros(np.shape(xi)[:-1] + (6, 6))
    out[..., :3, :3] = A
    out[..., 3:, 3:] = A
    out[..., :3, 3:] = -A @ q_matrix(xi) @ A
    return out


def jr_inv_se3(xi: np.ndarray, mode: JacobianMode = "exact") -> np.ndarray:
    """Inverse right Jacobian ``J_r^-1(xi) = J_l^-1(-xi)``; "first_order": ``I + 1/2 ad(xi)``."""
    if mode == "exact":
        return jl_inv_se3(-np.asarray(xi, dtype=float))
    if mode == "first_order":
        return np.eye(6) + 0.5 * curly_hat(xi)
    raise ValueError(f"unknown jacobian mode {mode!r} (exact, first_order)")


def between_residuals(T_i: np.ndarray, T_j: np.ndarray, Z_ij: np.ndarray) -> np.ndarray:
    """r = log(Z^-1 T_i^-1 T_j) for (N,4,4) stacks; (N,6) [v; w]."""
    E = inv_se3(Z_ij) @ inv_se3(T_i) @ T_j
    return log_se3(E)


def between_residuals_and_jacobians(
    T_i: np.ndarray, T_j: np.ndarray, Z_ij: np.ndarray, mode: JacobianMode = "exact"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals (N,6) and Jacobians (N,6,6) wrt left increments on T_i and on T_j."""
    r = between_residuals(T_i, T_j, Z_ij)
    J_j = jr_inv_se3(r, mode) @ adjoint(inv_se3(T_j))
    return r, -J_j, J_j

"""SE(3) between factor for pose-graph optimisation: residual and Jacobians, batched over edges.

Lie maths and conventions are those of :mod:`factors.se3`: twists ``xi = [v; w]``, left-multiplied
increments ``T <- exp(delta^) T``, ``Ad_T = [[R, t^ R], [0, R]]``.

Residual of an edge (i, j) with measurement ``Z_ij`` (the pose of j in i's frame)::

    E_ij = Z_ij^-1 T_i^-1 T_j,        r_ij = log(E_ij)  (6-vector [v; w])

Jacobians wrt left increments (derivation in docs/pose_graph.md)::

    T_j <- exp(d_j) T_j:  E <- Z^-1 T_i^-1 exp(d_j) T_j = E exp(Ad_{T_j^-1} d_j)
    T_i <- exp(d_i) T_i:  E <- Z^-1 T_i^-1 exp(-d_i) T_j = E exp(-Ad_{T_j^-1} d_i)
    log(E exp(eps)) = r + J_r^-1(r) eps + O(eps^2),   J_r^-1(r) = J_l^-1(-r)

    dr/dd_j =  J_r^-1(r) Ad_{T_j^-1}        dr/dd_i = -J_r^-1(r) Ad_{T_j^-1}

``jacobian_mode="exact"`` uses the closed-form SE(3) inverse right Jacobian
(:func:`factors.se3.right_jacobian_inv_se3`); ``"first_order"`` uses the common approximation
``J_r^-1(r) ~= I + 1/2 ad(r)`` (exact to O(|r|^2), which is tiny at convergence). The optimiser
(:mod:`app.rgbd.backend.gauss_newton`) defaults to "exact".
"""
from __future__ import annotations

from typing import Literal

import numpy as np

from factors.se3 import adjoint, curly_hat, inv_se3, log_se3, right_jacobian_inv_se3

JacobianMode = Literal["exact", "first_order"]


def residual_jacobian(r: np.ndarray, mode: JacobianMode = "exact") -> np.ndarray:
    """``d log(E exp(eps)) / d eps`` at ``log(E) = r``: ``J_r^-1(r)`` ("exact") or ``I + ad(r)/2``
    ("first_order"); ``(..., 6) -> (..., 6, 6)``."""
    if mode == "exact":
        return right_jacobian_inv_se3(r)
    if mode == "first_order":
        return np.eye(6) + 0.5 * curly_hat(r)
    raise ValueError(f"unknown jacobian mode {mode!r} (exact, first_order)")


def between_residuals(T_i: np.ndarray, T_j: np.ndarray, Z_ij: np.ndarray) -> np.ndarray:
    """``r = log(Z^-1 T_i^-1 T_j)`` for ``(..., 4, 4)`` stacks; ``(..., 6)`` ``[v; w]``."""
    return log_se3(inv_se3(Z_ij) @ inv_se3(T_i) @ T_j)


def between_residuals_and_jacobians(
    T_i: np.ndarray, T_j: np.ndarray, Z_ij: np.ndarray, mode: JacobianMode = "exact"
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Residuals ``(..., 6)`` and Jacobians ``(..., 6, 6)`` wrt left increments on T_i and on T_j."""
    r = between_residuals(T_i, T_j, Z_ij)
    J_j = residual_jacobian(r, mode) @ adjoint(inv_se3(T_j))
    return r, -J_j, J_j


def biased_motion_error_gtsam(X_i, X_j, u: np.ndarray, tau_s: float, b_radps: np.ndarray, jacobians: bool = True):
    """The velocity-input motion error with a gyro bias b (body frame, rad/s) on the measured twist
    ``u = [v; w]`` (slamlab order) held over ``tau_s``, on ``gtsam.Pose3`` X_i, X_j, in GTSAM's conventions
    (tangent order [w; v], right increments ``X <- X Exp(d)``: Pose3's retraction)::

        xi = tau (u - [0; b])  (as [w - b; v]),   M = Exp(xi)^-1 X_i^-1 X_j,   e = Log(M)

    Jacobians, with ``H = X_i^-1 X_j``, ``J_r^-1(e)`` = ``Pose3.LogmapDerivative(M)``, ``J_r(xi)`` =
    ``Pose3.ExpmapDerivative(xi)``::

        de/dd_j = J_r^-1(e)
        de/dd_i = -J_r^-1(e) Ad_{H^-1}                          (X_i^-1 <- Exp(-d_i) X_i^-1)
        de/db   = tau J_r^-1(e) Ad_{M^-1} J_r(xi) [I; 0]         (Exp(xi - tau [db; 0]) = Exp(xi) Exp(-tau J_r(xi) [db; 0]),
                                                                 Exp(a) M = M Exp(Ad_{M^-1} a))

    Returns e (6,) and, with ``jacobians``, de/dd_i (6, 6), de/dd_j (6, 6), de/db (6, 3) (else None). At b = 0, e is
    BetweenFactorPose3's error with the measurement Exp(tau u)."""
    import gtsam

    u = np.asarray(u, dtype=float)
    xi = tau_s * np.r_[u[3:] - np.asarray(b_radps, dtype=float), u[:3]]
    H = X_i.between(X_j)
    M = gtsam.Pose3.Expmap(xi).between(H)
    e = gtsam.Pose3.Logmap(M)
    if not jacobians:
        return e, None, None, None
    J_j = gtsam.Pose3.LogmapDerivative(M)
    J_i = -J_j @ H.inverse().AdjointMap()
    J_b = tau_s * J_j @ M.inverse().AdjointMap() @ gtsam.Pose3.ExpmapDerivative(xi)[:, :3]
    return e, J_i, J_j, J_b

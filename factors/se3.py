"""SE(3)/SO(3) Lie-group maths of slamlab, batched over leading dimensions (pure numpy).

Conventions (used everywhere in slamlab):

- a twist is ``xi = [v; w]`` (translation part first, as in the exercise and the ECE 276A report);
  GTSAM's Pose3 tangent is ``[w; v]`` (:mod:`factors.gtsam_adapters` reorders);
- ``hat(xi)`` is the 4x4 matrix ``[[hat3(w), v], [0, 0]]``, ``exp_se3(xi) = expm(hat(xi))``;
- increments are left-multiplied: ``T <- exp_se3(delta) @ T``;
- ``adjoint(T)`` is the 6x6 matrix with ``exp(hat(Ad_T xi)) = T exp(hat(xi)) T^-1``: ``[[R, hat3(t) R], [0, R]]``;
- ``curly_hat(xi)`` is ``ad(xi) = [[hat3(w), hat3(v)], [0, hat3(w)]]`` (``d/ds Ad(exp(s xi)) = ad(xi)`` at 0);
- left Jacobians: ``exp(xi + d) ~= exp(J_l(xi) d) exp(xi)``; right ones ``J_r(xi) = J_l(-xi)``;
- ``odot(p)`` for a homogeneous point ``p = [s; lam]``: ``hat(xi) @ p == odot(p) @ xi`` (4x6);
- quaternions are ``[x, y, z, w]`` (TUM, scipy, g2o), returned with ``w >= 0``.

Shapes: every function takes stacks — ``w (..., 3)``, ``xi (..., 6)``, ``R (..., 3, 3)``, ``T (..., 4, 4)``,
``q (..., 4)``, ``p (..., 4)`` — and returns the same leading dimensions; a single input gives a single
output (``exp_se3(xi)`` of a (6,) twist is one 4x4 matrix).

Series policy (one for every coefficient): the Jacobian and exponential coefficients are evaluated by
their closed forms at rotation angles ``theta >= SERIES_ANGLE_RAD`` and by their Taylor series in
``theta^2`` (``SERIES_TERMS`` terms, Horner) below it. The closed forms divide a cancelling difference
by a power of theta (``(2t - 3 sin t + t cos t) / (2 t^5)``'s numerator is ~t^5/60): measured against
50-digit arithmetic their relative error is < 1e-15 for the exponential's coefficients at every angle,
but at 0.1 rad it is 2e-11 (J_l^-1) and 5e-10 (Q), at 1 rad <= 2.3e-14. The series with 10 terms is
exact to < 2e-16 relative up to 1 rad (the slowest, J_l^-1's Bernoulli series, converges like
(t / 2 pi)^(2k)). Hence the switch at 1 rad: the worst relative error of any coefficient is ~2e-14
(Q's closed form just above 1 rad).

The logarithm goes through the unit quaternion (Shepperd's method) and ``angle = 2 atan2(|q_xyz|, q_w)``:
exact to double precision at every angle including 0 and pi, where ``arccos((tr R - 1) / 2)`` loses
half the digits (at pi - 1e-6 the arccos form was 4e-5 relative off; measured, see tests/test_se3.py).
"""
from __future__ import annotations

from fractions import Fraction
from math import factorial

import numpy as np

# ------------------------------------------------------------------------- series coefficients

# See the module docstring: below this rotation angle every coefficient uses its Taylor series.
SERIES_ANGLE_RAD = 1.0
# Terms of each series in theta^2: the first omitted term is < 2e-16 relative at SERIES_ANGLE_RAD.
SERIES_TERMS = 10

# |B_2n| / (2n)! (Bernoulli numbers B_2 .. B_20): the series of (1 - (t/2) cot(t/2)) / t^2
_BERNOULLI_2N = (Fraction(1, 6), Fraction(1, 30), Fraction(1, 42), Fraction(1, 30), Fraction(5, 66),
                 Fraction(691, 2730), Fraction(7, 6), Fraction(3617, 510), Fraction(43867, 798),
                 Fraction(174611, 330))


def _taylor(term) -> tuple[float, ...]:
    return tuple(float(term(k)) for k in range(SERIES_TERMS))


# coefficient of theta^(2k) in each series
_SER_SINC = _taylor(lambda k: Fraction((-1) ** k, factorial(2 * k + 1)))        # sin t / t
_SER_COS = _taylor(lambda k: Fraction((-1) ** k, factorial(2 * k + 2)))         # (1 - cos t) / t^2
_SER_SIN3 = _taylor(lambda k: Fraction((-1) ** k, factorial(2 * k + 3)))        # (t - sin t) / t^3
_SER_JLINV = _taylor(lambda k: _BERNOULLI_2N[k] / factorial(2 * k + 2))         # (1 - t sin t / (2 (1 - cos t))) / t^2
_SER_Q2 = _taylor(lambda k: Fraction((-1) ** k, factorial(2 * k + 4)))          # (t^2 + 2 cos t - 2) / (2 t^4)
_SER_Q3 = _taylor(lambda k: Fraction((-1) ** k * (k + 1), factorial(2 * k + 5)))  # (2t - 3 sin t + t cos t) / (2 t^5)


def _horner(series: tuple[float, ...], t2):
    acc = series[-1]
    for c in series[-2::-1]:
        acc = acc * t2 + c
    return acc


def _coefficient(theta: np.ndarray, closed, series: tuple[float, ...]) -> np.ndarray:
    """``closed(theta)`` for theta >= SERIES_ANGLE_RAD, the Taylor series below. Arrays evaluate both
    branches on safe arguments (neither divides by zero nor overflows); a single angle takes one branch
    in scalar arithmetic (the same formulas, without the array overhead)."""
    theta = np.asarray(theta, dtype=float)
    if theta.ndim == 0:
        t = float(theta)
        return np.float64(_horner(series, t * t) if t < SERIES_ANGLE_RAD else closed(t))
    small = theta < SERIES_ANGLE_RAD
    acc = _horner(series, np.where(small, theta * theta, 0.0))
    return np.where(small, acc, closed(np.where(small, SERIES_ANGLE_RAD, theta)))


def _sinc(t):
    return _coefficient(t, lambda x: np.sin(x) / x, _SER_SINC)


def _one_minus_cos(t):
    return _coefficient(t, lambda x: (1.0 - np.cos(x)) / x**2, _SER_COS)


def _t_minus_sin(t):
    return _coefficient(t, lambda x: (x - np.sin(x)) / x**3, _SER_SIN3)


def _jl_inv_coefficient(t):
    return _coefficient(t, lambda x: (1.0 - x * np.sin(x) / (2.0 * (1.0 - np.cos(x)))) / x**2, _SER_JLINV)


def _q2(t):
    return _coefficient(t, lambda x: (x**2 + 2.0 * np.cos(x) - 2.0) / (2.0 * x**4), _SER_Q2)


def _q3(t):
    return _coefficient(t, lambda x: (2.0 * x - 3.0 * np.sin(x) + x * np.cos(x)) / (2.0 * x**5), _SER_Q3)


def _arg(x, core: tuple[int, ...]) -> np.ndarray:
    """``x`` as a float array whose trailing dimensions are ``core`` (a (3, 1) column is not a (3,)
    vector here: it would be read as three 1-vectors)."""
    x = np.asarray(x, dtype=float)
    if x.shape[x.ndim - len(core):] != core:
        raise ValueError(f"expected an array of shape (..., {', '.join(map(str, core))}), got {x.shape}")
    return x


def _angle(w: np.ndarray) -> np.ndarray:
    return np.linalg.norm(w, axis=-1)


def _bcast(c: np.ndarray) -> np.ndarray:
    """Per-element coefficients ``(...)`` -> ``(..., 1, 1)``, to scale a stack of matrices."""
    return np.asarray(c)[..., None, None]


def _mv(M: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Batched matrix-vector product ``M @ x`` over leading dimensions."""
    return np.einsum("...ij,...j->...i", M, x)


# ------------------------------------------------------------------------------------ SO(3)


def hat3(w: np.ndarray) -> np.ndarray:
    """``(..., 3) -> (..., 3, 3)`` skew-symmetric matrices with ``hat3(w) @ x == cross(w, x)``."""
    w = _arg(w, (3,))
    W = np.zeros(w.shape + (3,))
    W[..., 0, 1], W[..., 0, 2] = -w[..., 2], w[..., 1]
    W[..., 1, 0], W[..., 1, 2] = w[..., 2], -w[..., 0]
    W[..., 2, 0], W[..., 2, 1] = -w[..., 1], w[..., 0]
    return W


def vee3(W: np.ndarray) -> np.ndarray:
    """``(..., 3, 3) -> (..., 3)``, the inverse of :func:`hat3` (reads ``W[2, 1], W[0, 2], W[1, 0]``)."""
    W = _arg(W, (3, 3))
    return np.stack([W[..., 2, 1], W[..., 0, 2], W[..., 1, 0]], axis=-1)


def _so3_parts(w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(theta, W, W^2)`` of rotation vectors ``(..., 3)``."""
    w = _arg(w, (3,))
    W = hat3(w)
    return _angle(w), W, W @ W


def _quadratic(W: np.ndarray, W2: np.ndarray, a, b) -> np.ndarray:
    """``I + a W + b W^2`` with per-element coefficients ``a``, ``b`` (the form of every SO(3) map here)."""
    return np.eye(3) + _bcast(a) * W + _bcast(b) * W2


def exp_so3(w: np.ndarray) -> np.ndarray:
    """``(..., 3) -> (..., 3, 3)``: Rodrigues, ``I + sin(t)/t W + (1 - cos t)/t^2 W^2``."""
    th, W, W2 = _so3_parts(w)
    return _quadratic(W, W2, _sinc(th), _one_minus_cos(th))


# floor under 1 + (diagonal combination) in Shepperd's branches, so that the branches not taken for some
# elements of a stack stay finite
_TINY = float(np.finfo(float).tiny)


def _quaternion_branch(m, k: int) -> np.ndarray:
    """Shepperd's branch ``k`` of the quaternion ``[x, y, z, w]``, the one that divides by ``s = 4 |q_c|``
    of the component ``c`` = w, x, y, z for k = 0, 1, 2, 3 (well conditioned where that component is the
    largest). ``m(i, j)`` reads entry (i, j) of the rotation(s): floats for one rotation, arrays for a
    stack."""
    m00, m11, m22 = m(0, 0), m(1, 1), m(2, 2)
    big = (m00 + m11 + m22, m00 - m11 - m22, m11 - m00 - m22, m22 - m00 - m11)[k]
    s = 2.0 * np.sqrt(np.maximum(1.0 + big, _TINY))
    d21, d02, d10 = m(2, 1) - m(1, 2), m(0, 2) - m(2, 0), m(1, 0) - m(0, 1)
    s01, s02, s12 = m(0, 1) + m(1, 0), m(0, 2) + m(2, 0), m(1, 2) + m(2, 1)
    comps = ((d21 / s, d02 / s, d10 / s, 0.25 * s), (0.25 * s, s01 / s, s02 / s, d21 / s),
             (s01 / s, 0.25 * s, s12 / s, d02 / s), (s02 / s, s12 / s, 0.25 * s, d10 / s))[k]
    q = np.array(comps, dtype=float)  # (4, ...)
    return q if q.ndim == 1 else np.moveaxis(q, 0, -1)


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """``(..., 3, 3) -> (..., 4)`` unit quaternions ``[x, y, z, w]`` with ``w >= 0`` (Shepperd's method:
    each rotation takes the branch of its largest of ``tr R, R_00, R_11, R_22``, so no division by a
    small number)."""
    R = _arg(R, (3, 3))
    if R.ndim == 2:  # one rotation: the chosen branch only, in float arithmetic
        rows = R.tolist()
        diag = (rows[0][0] + rows[1][1] + rows[2][2], rows[0][0], rows[1][1], rows[2][2])
        q = _quaternion_branch(lambda i, j: rows[i][j], diag.index(max(diag)))
    else:
        k = np.argmax(np.stack([np.trace(R, axis1=-2, axis2=-1), R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]],
                               axis=-1), axis=-1)[..., None]

        def entry(i, j):
            return R[..., i, j]

        q = _quaternion_branch(entry, 3)
        for b in (2, 1, 0):
            q = np.where(k == b, _quaternion_branch(entry, b), q)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., 3:4] < 0, -q, q)


def quaternion_to_rotation(q: np.ndarray) -> np.ndarray:
    """``(..., 4)`` ``[x, y, z, w]`` (normalised here) ``-> (..., 3, 3)``."""
    q = _arg(q, (4,))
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
    """``(..., 3, 3) -> (..., 3)`` rotation vectors with angle in [0, pi], via the quaternion:
    ``w = 2 atan2(|q_xyz|, q_w) q_xyz / |q_xyz|`` (exact near 0 and near pi)."""
    q = rotation_to_quaternion(R)
    n = np.linalg.norm(q[..., :3], axis=-1)
    qw = q[..., 3]
    zero = n == 0.0  # the identity (q_w = 1): 2 atan2(n, q_w) / n -> 2 / q_w
    factor = np.where(zero, 2.0 / np.where(zero, qw, 1.0),
                      2.0 * np.arctan2(n, qw) / np.where(zero, 1.0, n))
    return factor[..., None] * q[..., :3]


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Rotation angle in [0, pi] [rad] of ``(..., 3, 3)`` rotations (or the rotation block of
    ``(..., 4, 4)`` transforms): ``atan2(|vee(R - R^T)| / 2, (tr R - 1) / 2)``, accurate to ~1e-16 rad
    at every angle (``arccos`` of the trace alone is ill-conditioned near 0 and pi)."""
    R = np.asarray(R, dtype=float)[..., :3, :3]
    sin_th = 0.5 * np.linalg.norm(vee3(R - np.swapaxes(R, -1, -2)), axis=-1)
    cos_th = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(sin_th, cos_th)


def left_jacobian_so3(w: np.ndarray) -> np.ndarray:
    """``(..., 3) -> (..., 3, 3)`` ``J_l(w)`` with ``exp(w + dw) ~= exp(J_l dw) exp(w)``; also the V matrix
    of :func:`exp_se3`: ``I + (1 - cos t)/t^2 W + (t - sin t)/t^3 W^2``."""
    th, W, W2 = _so3_parts(w)
    return _quadratic(W, W2, _one_minus_cos(th), _t_minus_sin(th))


def left_jacobian_inv_so3(w: np.ndarray) -> np.ndarray:
    """``(..., 3) -> (..., 3, 3)`` ``J_l(w)^-1 = I - W/2 + (1 - t sin t / (2 (1 - cos t)))/t^2 W^2``
    (singular at |w| = 2 pi)."""
    th, W, W2 = _so3_parts(w)
    return _quadratic(W, W2, -0.5, _jl_inv_coefficient(th))


# ------------------------------------------------------------------------------------ SE(3)


def hat(xi: np.ndarray) -> np.ndarray:
    """``(..., 6) -> (..., 4, 4)`` twist matrices of ``xi = [v; w]``."""
    xi = _arg(xi, (6,))
    M = np.zeros(xi.shape[:-1] + (4, 4))
    M[..., :3, :3] = hat3(xi[..., 3:])
    M[..., :3, 3] = xi[..., :3]
    return M


def vee(M: np.ndarray) -> np.ndarray:
    """``(..., 4, 4) -> (..., 6)`` ``[v; w]``, the inverse of :func:`hat`."""
    M = _arg(M, (4, 4))
    return np.concatenate([M[..., :3, 3], vee3(M[..., :3, :3])], axis=-1)


def exp_se3(xi: np.ndarray) -> np.ndarray:
    """``(..., 6) -> (..., 4, 4)``: ``[[exp_so3(w), J_l(w) v], [0, 1]]`` for ``xi = [v; w]``."""
    xi = _arg(xi, (6,))
    th, W, W2 = _so3_parts(xi[..., 3:])
    b = _one_minus_cos(th)
    T = np.zeros(xi.shape[:-1] + (4, 4))
    T[..., :3, :3] = _quadratic(W, W2, _sinc(th), b)
    T[..., :3, 3] = _mv(_quadratic(W, W2, b, _t_minus_sin(th)), xi[..., :3])
    T[..., 3, 3] = 1.0
    return T


def log_se3(T: np.ndarray) -> np.ndarray:
    """``(..., 4, 4) -> (..., 6)`` ``[v; w]``, the inverse of :func:`exp_se3` (rotation angle <= pi)."""
    T = _arg(T, (4, 4))
    w = log_so3(T[..., :3, :3])
    return np.concatenate([_mv(left_jacobian_inv_so3(w), T[..., :3, 3]), w], axis=-1)


def inv_se3(T: np.ndarray) -> np.ndarray:
    """``(..., 4, 4)`` rigid transforms inverted in closed form: ``[[R^T, -R^T t], [0, 1]]``."""
    T = _arg(T, (4, 4))
    Rt = np.swapaxes(T[..., :3, :3], -1, -2)
    Ti = np.zeros(T.shape)
    Ti[..., :3, :3] = Rt
    Ti[..., :3, 3] = -_mv(Rt, T[..., :3, 3])
    Ti[..., 3, 3] = 1.0
    return Ti


def adjoint(T: np.ndarray) -> np.ndarray:
    """``(..., 4, 4) -> (..., 6, 6)`` adjoint for ``[v; w]`` twists: ``[[R, hat3(t) R], [0, R]]``."""
    T = _arg(T, (4, 4))
    R, t = T[..., :3, :3], T[..., :3, 3]
    A = np.zeros(T.shape[:-2] + (6, 6))
    A[..., :3, :3] = R
    A[..., :3, 3:] = hat3(t) @ R
    A[..., 3:, 3:] = R
    return A


def curly_hat(xi: np.ndarray) -> np.ndarray:
    """``(..., 6) -> (..., 6, 6)`` ``ad(xi) = [[hat3(w), hat3(v)], [0, hat3(w)]]`` (the report's curly hat)."""
    xi = _arg(xi, (6,))
    A = np.zeros(xi.shape[:-1] + (6, 6))
    W = hat3(xi[..., 3:])
    A[..., :3, :3] = W
    A[..., :3, 3:] = hat3(xi[..., :3])
    A[..., 3:, 3:] = W
    return A


def odot(p: np.ndarray) -> np.ndarray:
    """``(..., 4) -> (..., 4, 6)`` with ``hat(xi) @ p == odot(p) @ xi`` for homogeneous ``p = [s; lam]``."""
    p = _arg(p, (4,))
    M = np.zeros(p.shape[:-1] + (4, 6))
    M[..., :3, :3] = p[..., 3, None, None] * np.eye(3)
    M[..., :3, 3:] = -hat3(p[..., :3])
    return M


def q_matrix(xi: np.ndarray) -> np.ndarray:
    """Barfoot's ``Q(v, w)``, the upper-right block of the SE(3) left Jacobian, ``(..., 6) -> (..., 3, 3)``::

        Q = 1/2 V + c1 (W V + V W + W V W) + c2 (W W V + V W W - 3 W V W) + c3 (W V W W + W W V W)
        c1 = (t - sin t)/t^3,  c2 = (t^2 + 2 cos t - 2)/(2 t^4),  c3 = (2t - 3 sin t + t cos t)/(2 t^5)

    with ``V = hat3(v)``, ``W = hat3(w)``, ``t = |w|``."""
    xi = _arg(xi, (6,))
    V, W = hat3(xi[..., :3]), hat3(xi[..., 3:])
    th = _angle(xi[..., 3:])
    WV, VW = W @ V, V @ W
    WVW = WV @ W
    return (0.5 * V + _bcast(_t_minus_sin(th)) * (WV + VW + WVW)
            + _bcast(_q2(th)) * (W @ WV + VW @ W - 3.0 * WVW) + _bcast(_q3(th)) * (WVW @ W + W @ WVW))


def left_jacobian_se3(xi: np.ndarray) -> np.ndarray:
    """``(..., 6) -> (..., 6, 6)`` ``J_l(xi) = [[J, Q], [0, J]]`` (``J = J_l_SO3(w)``) with
    ``exp(xi + d) ~= exp(J_l d) exp(xi)``; equals ``sum_n ad(xi)^n / (n + 1)!``."""
    xi = _arg(xi, (6,))
    J = left_jacobian_so3(xi[..., 3:])
    out = np.zeros(xi.shape[:-1] + (6, 6))
    out[..., :3, :3] = J
    out[..., 3:, 3:] = J
    out[..., :3, 3:] = q_matrix(xi)
    return out


def left_jacobian_inv_se3(xi: np.ndarray) -> np.ndarray:
    """``(..., 6) -> (..., 6, 6)`` closed-form ``J_l(xi)^-1 = [[A, -A Q A], [0, A]]``, ``A = J_l_SO3(w)^-1``."""
    xi = _arg(xi, (6,))
    A = left_jacobian_inv_so3(xi[..., 3:])
    out = np.zeros(xi.shape[:-1] + (6, 6))
    out[..., :3, :3] = A
    out[..., 3:, 3:] = A
    out[..., :3, 3:] = -A @ q_matrix(xi) @ A
    return out


def right_jacobian_inv_se3(xi: np.ndarray) -> np.ndarray:
    """``J_r(xi)^-1 = J_l(-xi)^-1``: ``log(exp(xi) exp(eps)) ~= xi + J_r^-1(xi) eps``."""
    return left_jacobian_inv_se3(-np.asarray(xi, dtype=float))


def project_se3(T: np.ndarray) -> np.ndarray:
    """Nearest rigid transforms of ``(..., 4, 4)``: each rotation block replaced by its closest rotation
    (SVD, det +1), the last row set to ``[0, 0, 0, 1]``.

    Chains of products (``T_w_kf @ T_r_t``, constant-velocity predictions ``T @ inv(T2) @ T``) slowly
    lose orthonormality, and ``inv_se3`` (a transpose) then amplifies the defect: re-project such chains.
    """
    T = np.array(T, dtype=float)
    U, _, Vt = np.linalg.svd(T[..., :3, :3])
    U[..., :, 2] *= np.sign(np.linalg.det(U @ Vt))[..., None]
    T[..., :3, :3] = U @ Vt
    T[..., 3, :] = (0.0, 0.0, 0.0, 1.0)
    return T

"""Strapdown IMU kinematics of the error-state EKF: one sample interval, its transition Jacobian and noise.

Nominal state ``(R_w_i, v_w, p_w, b_g, b_a)``: IMU attitude, world velocity [m/s] and position [m], gyro
[rad/s] and accelerometer [m/s^2] biases; the world is z-up with gravity ``g_w = (0, 0, -g)``. The IMU
measures body angular rate ``w_m = w + b_g + n_g`` and specific force ``a_m = R^T (a_w - g_w) + b_a + n_a``.

One interval ``dt`` with the rate and specific force held constant (the same discretisation as GTSAM's
preintegration, ``NavState`` update)::

    w = w_m - b_g,  a = a_m - b_a,  a_w = R a + g_w
    R' = R Exp(w dt),  v' = v + a_w dt,  p' = p + v dt + a_w dt^2 / 2

Error state (15,) ``x = [dtheta, dv, dp, db_g, db_a]`` with ``R = R_hat Exp(dtheta)`` (body frame) and the
rest additive. The exact linearisation of the step above is ``x' = Phi x + G n``::

    dtheta' = Exp(w dt)^T dtheta - J_r(w dt) dt (db_g + n_g)
    dv'     = dv - R hat3(a) dt dtheta - R dt (db_a + n_a)
    dp'     = dp + dv dt - R hat3(a) dt^2/2 dtheta - R dt^2/2 (db_a + n_a)
    db_g'   = db_g + dt n_wg,   db_a' = db_a + dt n_wa

with white noises of continuous densities ``sigma`` (config ``noise.*_density``) sampled as discrete
variances ``sigma^2 / dt``, so ``Q = G diag(sigma^2 / dt) G^T``.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from factors.se3 import exp_so3, hat3, left_jacobian_so3

STATE_DIM = 15
TH, VEL, POS, BG, BA = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)


def gravity_vector(gravity_mps2: float) -> np.ndarray:
    """``g_w`` of a z-up world."""
    return np.array([0.0, 0.0, -gravity_mps2])


def imu_step(R: np.ndarray, v: np.ndarray, p: np.ndarray, b_g: np.ndarray, b_a: np.ndarray,
             w_m: np.ndarray, a_m: np.ndarray, dt: float, g_w: np.ndarray):
    """The nominal state after one interval: ``(R', v', p')`` (biases are constant)."""
    w = w_m - b_g
    a = a_m - b_a
    a_w = R @ a + g_w
    return R @ exp_so3(w * dt), v + a_w * dt, p + v * dt + 0.5 * dt * dt * a_w


def imu_step_jacobians(R: np.ndarray, b_g: np.ndarray, b_a: np.ndarray, w_m: np.ndarray, a_m: np.ndarray,
                       dt: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Phi (15, 15), G (15, 12))`` of one interval at the state BEFORE it; ``G`` columns are the noises
    ``[n_g, n_a, n_wg, n_wa]`` (discrete samples)."""
    w = w_m - b_g
    a = a_m - b_a
    Phi = np.eye(STATE_DIM)
    G = np.zeros((STATE_DIM, 12))
    Jr = left_jacobian_so3(-w * dt)  # J_r(x) = J_l(-x)
    dR = exp_so3(w * dt)
    RA = R @ hat3(a)
    Phi[TH, TH] = dR.T
    Phi[TH, BG] = -Jr * dt
    Phi[VEL, TH] = -RA * dt
    Phi[VEL, BA] = -R * dt
    Phi[POS, TH] = -0.5 * dt * dt * RA
    Phi[POS, VEL] = np.eye(3) * dt
    Phi[POS, BA] = -0.5 * dt * dt * R
    G[TH, 0:3] = -Jr * dt
    G[VEL, 3:6] = -R * dt
    G[POS, 3:6] = -0.5 * dt * dt * R
    G[BG, 6:9] = np.eye(3) * dt
    G[BA, 9:12] = np.eye(3) * dt
    return Phi, G


def imu_noise_variances(dt: float, gyro_density: float, accel_density: float, gyro_rw_density: float,
                        accel_rw_density: float) -> np.ndarray:
    """(12,) discrete variances of ``[n_g, n_a, n_wg, n_wa]`` for an interval ``dt``: ``density^2 / dt``."""
    return np.repeat(np.array([gyro_density, accel_density, gyro_rw_density, accel_rw_density]) ** 2 / dt, 3)


@njit(cache=True)
def _skew(x):
    S = np.zeros((3, 3))
    S[0, 1], S[0, 2] = -x[2], x[1]
    S[1, 0], S[1, 2] = x[2], -x[0]
    S[2, 0], S[2, 1] = -x[1], x[0]
    return S


@njit(cache=True)
def _exp_and_right_jacobian(phi):
    """``(Exp(phi), J_r(phi))`` (Rodrigues; Taylor terms below 1e-6 rad)."""
    th = np.sqrt(phi[0] ** 2 + phi[1] ** 2 + phi[2] ** 2)
    W = _skew(phi)
    W2 = W @ W
    if th < 1e-6:
        a, b, c = 1.0 - th * th / 6.0, 0.5 - th * th / 24.0, 1.0 / 6.0 - th * th / 120.0
    else:
        a, b, c = np.sin(th) / th, (1.0 - np.cos(th)) / (th * th), (th - np.sin(th)) / th**3
    E = np.eye(3) + a * W + b * W2
    Jr = np.eye(3) - b * W + c * W2
    return E, Jr


@njit(cache=True)
def _propagate_kernel(R, v, p, b_g, b_a, w_m, a_m, dt, g_w, var):
    n = dt.shape[0]
    Phi_tot = np.eye(STATE_DIM)
    Q_tot = np.zeros((STATE_DIM, STATE_DIM))
    R = R.copy()
    v = v.copy()
    p = p.copy()
    for j in range(n):
        t = dt[j]
        w = w_m[j] - b_g
        a = a_m[j] - b_a
        dR, Jr = _exp_and_right_jacobian(w * t)
        RA = R @ _skew(a)
        Phi = np.eye(STATE_DIM)
        Phi[0:3, 0:3] = dR.T
        Phi[0:3, 9:12] = -Jr * t
        Phi[3:6, 0:3] = -RA * t
        Phi[3:6, 12:15] = -R * t
        Phi[6:9, 0:3] = -0.5 * t * t * RA
        Phi[6:9, 3:6] = np.eye(3) * t
        Phi[6:9, 12:15] = -0.5 * t * t * R
        Qj = np.zeros((STATE_DIM, STATE_DIM))
        Qj[0:3, 0:3] = var[0] * t * (Jr @ Jr.T)
        for k in range(3):
            Qj[3 + k, 3 + k] = var[1] * t
            Qj[3 + k, 6 + k] = 0.5 * var[1] * t * t
            Qj[6 + k, 3 + k] = 0.5 * var[1] * t * t
            Qj[6 + k, 6 + k] = 0.25 * var[1] * t**3
            Qj[9 + k, 9 + k] = var[2] * t
            Qj[12 + k, 12 + k] = var[3] * t
        a_w = R @ a + g_w
        p = p + v * t + 0.5 * t * t * a_w
        v = v + a_w * t
        R = R @ dR
        Phi_tot = Phi @ Phi_tot
        Q_tot = Phi @ Q_tot @ Phi.T + Qj
    return R, v, p, Phi_tot, Q_tot


def propagate(R: np.ndarray, v: np.ndarray, p: np.ndarray, b_g: np.ndarray, b_a: np.ndarray,
              w_m: np.ndarray, a_m: np.ndarray, dt: np.ndarray, g_w: np.ndarray, densities: tuple[float, float, float, float]):
    """Several intervals (``w_m``, ``a_m`` (n, 3), ``dt`` (n,)): ``(R, v, p, Phi, Q)`` with ``Phi`` the
    product of the interval transitions and ``Q`` the accumulated noise, so that the 15x15 core covariance
    becomes ``Phi P Phi^T + Q`` and its cross-covariances ``Phi P_x``.

    The steps of :func:`imu_step` / :func:`imu_step_jacobians` one after the other with
    ``Q_j = G diag(sigma^2 / dt) G^T`` in closed form (``R R^T = I``), compiled with numba (a camera frame's
    10 intervals cost ~20 numpy calls each otherwise)."""
    f = lambda x: np.ascontiguousarray(x, dtype=float)  # noqa: E731
    var = np.asarray(densities, dtype=float) ** 2
    return _propagate_kernel(f(R), f(v), f(p), f(b_g), f(b_a), f(w_m), f(a_m), f(dt), f(g_w), var)

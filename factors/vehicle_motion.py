"""Velocity-input motion model of a ground vehicle: the measured body velocity, optionally fused with the
non-holonomic constraint (NHC), and the per-step motion sigmas the filter, the graphs and the track gate share.

Body (IMU) frame: x forward, y left, z up. A car neither slides sideways nor leaves the road, so its body-frame
lateral (y) and vertical (z) velocities are ~0: the NHC of ground-vehicle navigation, here a zero-velocity
pseudo-measurement ``0 = v_a + n``, ``n ~ N(0, s_n^2)`` per axis ``a`` in (y, z). With the measured velocity
``v_a`` of sigma ``s_m`` (independent per-axis Gaussians) the fusion is exact:

    v_a' = v_a s_n^2 / (s_m^2 + s_n^2),   s_a'^2 = s_m^2 s_n^2 / (s_m^2 + s_n^2)

(the information form: ``1/s'^2 = 1/s_m^2 + 1/s_n^2``, ``v'/s'^2 = v/s_m^2 + 0/s_n^2``). The forward axis keeps
its measurement and sigma. ``nonholonomic_sigma_mps`` None: no constraint, the measurement unchanged.

factors imports nothing from app: the functions take the numbers of the config (``noise.motion_sigma_v_mps``,
``noise.motion_sigma_w_radps``, ``noise.nonholonomic_sigma_mps``).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

# the body axes the NHC constrains (y lateral, z vertical)
NHC_AXES = (1, 2)


def nonholonomic_velocity(v_mps: np.ndarray, sigma_v_mps: float, nonholonomic_sigma_mps: Sequence[float] | None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """The body velocity fused with the NHC and its per-axis sigma: ``(v' (..., 3) [m/s], sigma' (3,) [m/s])``.

    ``v_mps`` (..., 3) measured body velocities of sigma ``sigma_v_mps`` per axis; ``nonholonomic_sigma_mps``
    ``(sigma_lateral, sigma_vertical)`` of the zero pseudo-measurement, or None (``v_mps`` returned as given,
    sigma ``sigma_v_mps`` on every axis)."""
    sigma = np.full(3, float(sigma_v_mps))
    if nonholonomic_sigma_mps is None:
        return v_mps, sigma
    s_n = np.asarray(nonholonomic_sigma_mps, dtype=float)
    if s_n.shape != (2,) or not np.all(s_n > 0):
        raise ValueError(f"nonholonomic_sigma_mps must be two positive sigmas (lateral, vertical), got {s_n}")
    s_m2, s_n2 = sigma_v_mps ** 2, s_n ** 2
    gain = np.ones(3)
    gain[list(NHC_AXES)] = s_n2 / (s_m2 + s_n2)
    sigma[list(NHC_AXES)] = np.sqrt(s_m2 * s_n2 / (s_m2 + s_n2))
    return np.asarray(v_mps, dtype=float) * gain, sigma


def velocity_sigmas_mps(sigma_v_mps: float, nonholonomic_sigma_mps: Sequence[float] | None) -> np.ndarray:
    """The per-axis body-velocity sigma (3,) [m/s] of :func:`nonholonomic_velocity`."""
    return nonholonomic_velocity(np.zeros(3), sigma_v_mps, nonholonomic_sigma_mps)[1]


def motion_step_sigmas(tau_s: float, sigma_v_xyz_mps: np.ndarray, sigma_w_radps: float) -> np.ndarray:
    """Per-step sigmas (6,) of the body-frame motion error ``[v; w]`` over ``tau_s`` of velocity-input motion
    ``exp(tau [v; w])``: ``tau * sigma`` per axis ([m] x3, [rad] x3), per-sample (discrete) velocity noise.
    The EKF's W is their square on the diagonal; the graphs' between factor takes them in GTSAM's [w; v] order."""
    return np.r_[tau_s * np.asarray(sigma_v_xyz_mps, dtype=float), np.full(3, tau_s * sigma_w_radps)]

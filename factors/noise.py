"""Noise models built from ONE :class:`PlanarNoiseConfig` for both the EKF and the GTSAM graphs.

The config holds VARIANCES (sigma^2). numpy builders return covariance matrices; GTSAM builders are
constructed with ``noiseModel.Diagonal.Variances`` / ``noiseModel.Gaussian.Covariance`` only — never
``Sigmas`` — so a variance is never mistaken for a standard deviation.

Frames (derivation in ``docs/planar_models.md``):
* EKF motion noise is additive in world ``(x, y, theta)``. A GTSAM ``BetweenFactorPose2(X_i, X_j, M)``
  has error ``Log(M^-1 X_i^-1 X_j)``, which to first order is ``(R(theta_j)^T dp_w, dtheta)`` for a world
  perturbation ``(dp_w, dtheta)`` of ``X_j``. Its covariance is therefore
  ``blkdiag(R(theta_j)^T Sigma_xy R(theta_j), sigma_theta^2)`` (cross terms rotate likewise).
* GTSAM ``BearingRange`` measurements are ordered (bearing, range); the config (and the EKF) use
  (range, bearing). :func:`gtsam_bearing_range_noise` swaps.
* A Pose2 prior's error ``Log(prior^-1 X)`` is body-frame too: same rotation with the prior's heading.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from factors.planar import pose_cov_world_to_body


class PlanarNoiseConfig(Protocol):
    """The variances the builders read (``app.planar.config.PlanarNoiseConfig`` is one; factors
    imports nothing from app, so the shape is stated here)."""

    motion_var: Sequence[float]  # (x [m^2], y [m^2], theta [rad^2]), world-additive
    meas_var: Sequence[float]  # (range [m^2], bearing [rad^2])
    prior_var: Sequence[float]  # (x [m^2], y [m^2], theta [rad^2])

# Below this relative anisotropy of the translational block it is treated as isotropic (rotation
# invariant), and a diagonal model is built (exact, and cheaper in GTSAM).
ISOTROPY_RTOL = 1e-12


def motion_cov(cfg: PlanarNoiseConfig) -> np.ndarray:
    """3x3 covariance of the additive world-frame motion noise on ``(x [m], y [m], theta [rad])``."""
    return np.diag(np.asarray(cfg.motion_var, dtype=float))


def meas_cov(cfg: PlanarNoiseConfig) -> np.ndarray:
    """2x2 covariance of one observation ``(range [m], bearing [rad])``."""
    return np.diag(np.asarray(cfg.meas_var, dtype=float))


def prior_cov(cfg: PlanarNoiseConfig) -> np.ndarray:
    """3x3 covariance of the initial pose in world ``(x, y, theta)``."""
    return np.diag(np.asarray(cfg.prior_var, dtype=float))


def is_rotation_invariant(cov_world: np.ndarray) -> bool:
    """True if the translational block of a 3x3 pose covariance is ``s I`` with no x/y-theta cross
    terms, so that ``J^T cov J`` with ``J = blkdiag(R, 1)`` equals ``cov`` for every rotation."""
    var_x, var_y = cov_world[0, 0], cov_world[1, 1]
    diagonal = np.count_nonzero(cov_world - np.diag(np.diag(cov_world))) == 0
    return bool(diagonal and abs(var_x - var_y) <= ISOTROPY_RTOL * max(var_x, var_y))


def _pose_noise_from_world_cov(cov_world: np.ndarray, theta_rad: float):
    import gtsam  # local: the numpy EKF imports this module and must not pay for gtsam

    if is_rotation_invariant(cov_world):
        # R^T (s I) R = s I: the body-frame covariance equals the world one.
        return gtsam.noiseModel.Diagonal.Variances(np.diag(cov_world).copy())
    return gtsam.noiseModel.Gaussian.Covariance(pose_cov_world_to_body(cov_world, theta_rad))


def gtsam_odometry_noise(cfg: PlanarNoiseConfig, theta_rad: float):
    """Noise model of the ``BetweenFactorPose2(X_i, X_j)`` equivalent to the EKF's world-additive
    motion noise, to first order: ``blkdiag(R(theta_j)^T Sigma_xy R(theta_j), var_theta)``.

    ``theta_rad`` is the heading of the END pose ``X_j`` (use its initial estimate, e.g. dead
    reckoning; the noise model is fixed once the factor is built). Isotropic ``Sigma_xy`` is rotation
    invariant and gives a ``Diagonal`` model; otherwise a full ``Gaussian`` model.
    """
    return _pose_noise_from_world_cov(motion_cov(cfg), float(theta_rad))


def gtsam_bearing_range_noise(cfg: PlanarNoiseConfig):
    """Noise model of a ``BearingRangeFactor2D``: variances in GTSAM's (bearing, range) order."""
    import gtsam

    var_range, var_bearing = cfg.meas_var
    return gtsam.noiseModel.Diagonal.Variances(np.array([var_bearing, var_range], dtype=float))


def gtsam_prior_noise(cfg: PlanarNoiseConfig, theta_rad: float = 0.0):
    """Noise model of the ``PriorFactorPose2`` on ``X(0)`` whose heading is ``theta_rad``: the world
    prior covariance rotated into the prior pose's body frame (same argument as the odometry)."""
    return _pose_noise_from_world_cov(prior_cov(cfg), float(theta_rad))

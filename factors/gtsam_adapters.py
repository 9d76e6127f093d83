"""Between slamlab's SE(3) conventions and GTSAM's Pose3.

slamlab's tangent order is ``[v; w]`` (translation first, :mod:`factors.se3`); GTSAM's Pose3 tangent
(``Pose3.Expmap/Logmap``, ``noiseModel`` rows, ``Marginals``) is ``[w; v]``. Both describe the same
twist, so a vector is reordered with :func:`twist_vw_wv` and a 6x6 information or covariance with
:func:`reorder_vw_wv` (``P^T M P``); both are involutions, so the same call converts back.

``pose3(T)`` wraps a 4x4 matrix; ``pose_matrix(pose)`` unwraps (``Pose3.matrix()``). gtsam is imported
inside the functions that need it, so the reorderings cost no gtsam import.
"""
from __future__ import annotations

import numpy as np

# Permutation between [v; w] and [w; v] (it is its own inverse).
PERM_VW_WV = (3, 4, 5, 0, 1, 2)


def twist_vw_wv(xi: np.ndarray) -> np.ndarray:
    """Reorder ``(..., 6)`` tangent vectors between ``[v; w]`` and ``[w; v]`` (an involution)."""
    return np.asarray(xi, dtype=float)[..., PERM_VW_WV]


def reorder_vw_wv(M: np.ndarray) -> np.ndarray:
    """Reorder ``(..., 6, 6)`` matrices (information or covariance) between ``[v; w]`` and ``[w; v]``
    (an involution)."""
    return np.asarray(M, dtype=float)[..., PERM_VW_WV, :][..., PERM_VW_WV]


def pose3(T: np.ndarray):
    """``gtsam.Pose3`` of a 4x4 rigid transform."""
    import gtsam

    return gtsam.Pose3(np.asarray(T, dtype=float))


def pose_matrix(pose) -> np.ndarray:
    """4x4 matrix of a ``gtsam.Pose3``."""
    return np.asarray(pose.matrix(), dtype=float)


def gaussian_noise(information_vw: np.ndarray):
    """``noiseModel.Gaussian.Information`` of a 6x6 information in OUR order ``[v; w]`` (symmetrised)."""
    import gtsam

    info = reorder_vw_wv(information_vw)
    return gtsam.noiseModel.Gaussian.Information(0.5 * (info + info.T))


def between_factor(key_i: int, key_j: int, T_i_j: np.ndarray, information_vw: np.ndarray, robust=None):
    """``BetweenFactorPose3(key_i, key_j, Pose3(T_i_j), Gaussian.Information(P^T Omega P))``: its error
    ``Logmap(T_i_j^-1 X_i^-1 X_j)`` is slamlab's between residual in GTSAM's order. ``robust``: an
    optional ``noiseModel.mEstimator`` wrapped around the Gaussian."""
    import gtsam

    noise = gaussian_noise(information_vw)
    if robust is not None:
        noise = gtsam.noiseModel.Robust.Create(robust, noise)
    return gtsam.BetweenFactorPose3(key_i, key_j, pose3(T_i_j), noise)


def prior_factor(key: int, T: np.ndarray, sigma: float):
    """``PriorFactorPose3`` on ``T`` with an isotropic sigma (m and rad)."""
    import gtsam

    return gtsam.PriorFactorPose3(key, pose3(T), gtsam.noiseModel.Isotropic.Sigma(6, sigma))

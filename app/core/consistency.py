"""Filter consistency: normalised estimation error squared (NEES) and its chi-square band."""
from __future__ import annotations

import numpy as np
from scipy.stats import chi2

from factors.planar import wrap_angle
from factors.se3 import inv_se3, log_se3

NEES_BAND_PROBABILITY = 0.95


def planar_pose_nees(est: np.ndarray, gt: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """Per-step NEES of (N,3) planar poses with (N,3,3) world-frame covariances (heading wrapped)."""
    e = np.asarray(est, float) - np.asarray(gt, float)
    e[:, 2] = wrap_angle(e[:, 2])
    covs = np.asarray(covs, float)
    sol = np.linalg.solve(covs, e[:, :, None])[:, :, 0]
    return np.einsum("ni,ni->n", e, sol)


def nees_band(dof: int, runs: int, probability: float = NEES_BAND_PROBABILITY) -> tuple[float, float]:
    """Two-sided band for the NEES averaged over ``runs`` independent runs (chi2 with runs*dof / runs)."""
    if dof < 1 or runs < 1 or not 0.0 < probability < 1.0:
        raise ValueError(f"need dof >= 1, runs >= 1, 0 < probability < 1; got {dof}, {runs}, {probability}")
    lo, hi = chi2.ppf([(1 - probability) / 2, (1 + probability) / 2], runs * dof)
    return float(lo / runs), float(hi / runs)


def se3_left_nees(est: np.ndarray, gt: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """Per-pose NEES of (N,4,4) poses against ground truth with (N,6,6) covariances of a world-frame LEFT
    perturbation ``T_est = exp(e^) T_gt``, ``e = [v; w]`` (m, rad) — the pose-graph back end's convention."""
    est, gt, covs = (np.asarray(a, dtype=float) for a in (est, gt, covs))
    if est.shape != gt.shape or est.shape[1:] != (4, 4) or covs.shape != (len(est), 6, 6):
        raise ValueError(f"se3_left_nees: shapes {est.shape}, {gt.shape}, {covs.shape} do not match "
                         "(N,4,4), (N,4,4), (N,6,6)")
    e = log_se3(est @ inv_se3(gt))
    sol = np.linalg.solve(covs, e[:, :, None])[:, :, 0]
    return np.einsum("ni,ni->n", e, sol)


def nees_of_errors(errors: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """Per-step NEES ``e^T P^-1 e`` of (N,d) errors with (N,d,d) covariances (same tangent order)."""
    e, covs = np.asarray(errors, dtype=float), np.asarray(covs, dtype=float)
    if e.ndim != 2 or covs.shape != (len(e), e.shape[1], e.shape[1]):
        raise ValueError(f"nees_of_errors: shapes {e.shape}, {covs.shape} do not match (N,d), (N,d,d)")
    sol = np.linalg.solve(covs, e[:, :, None])[:, :, 0]
    return np.einsum("ni,ni->n", e, sol)


def block_nees(errors: np.ndarray, covs: np.ndarray, blocks: dict[str, slice]) -> dict[str, np.ndarray]:
    """Per-step NEES of each named block of the error vector against its MARGINAL covariance block
    (``P[b, b]``, the block's own uncertainty with the other components unknown), e.g.
    ``{"position": slice(0, 3), "attitude": slice(3, 6)}`` for ``[v; w]`` pose errors; each is chi-square with
    the block's size as dof when the whole is consistent."""
    e, covs = np.asarray(errors, dtype=float), np.asarray(covs, dtype=float)
    return {name: nees_of_errors(e[:, b], covs[:, b, b]) for name, b in blocks.items()}

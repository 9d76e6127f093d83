"""Calibrated information of a direct alignment: a cluster-robust (sandwich) covariance over image blocks.

The Gauss-Newton matrix ``H = sum_i w_i J_i^T J_i / sigma^2`` of the alignment is the inverse covariance of
the pose only if every pixel residual were an independent draw of the fitted noise. They are not: the
pyramid averages 2x2 blocks, the target is interpolated bilinearly, real and rendered images have blur
and compression, and what the model does not explain (mixed pixels at depth edges, specularities,
depth noise seen through the intensity gradient) is spatially coherent. docs/rgbd_covariance.md has the
measurements; this module has the model.

At the optimum of the robust cost the estimate solves ``sum_i s_i(delta) = 0`` with the per-pixel scores
``s_i = w_i J_i^T r_i / sigma^2``, so to first order ``delta = -H^-1 sum_i s_i`` and

    Cov(delta) = H^-1  Cov(sum_i s_i)  H^-1.

For independent pixels with the fitted noise ``Cov(sum s_i) = H`` (up to the robust weights) and the
covariance is ``H^-1``. Without independence, grouping the pixels into blocks of ``block_px x block_px``
reference pixels and treating blocks as independent gives the cluster-robust estimate (Liang & Zeger
1986; the "sandwich" of M-estimation):

    S = n_b / (n_b - 6) * sum_b g_b g_b^T,   g_b = sum_{i in b} s_i,

(the factor corrects for the 6 fitted parameters) and the information ``I = H S^-1 H``. It is estimated
from the residuals of the pair itself: it scales with the actual residual variance (not the fitted
robust scale alone), counts correlated pixels inside a block once (the effective number of independent
pixels), and inflates exactly the directions along which the unexplained residuals are coherent.

``inflation = trace(H^-1 S) / 6`` (1 for independent pixels) is reported with every alignment.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# fewer non-empty blocks than this: too few samples for a 6x6 score covariance (21 unknowns); the raw H
# is returned with inflation NaN
MIN_BLOCKS = 30


@dataclass
class CalibratedInformation:
    information: np.ndarray  # 6x6, [v; w]
    inflation: float  # trace(H^-1 S) / 6
    blocks: int  # non-empty blocks used


def sandwich_information(H: np.ndarray, G: np.ndarray, counts: np.ndarray) -> CalibratedInformation:
    """``H S^-1 H`` from the block score sums ``G`` (n_blocks, 6) (see the module docstring)."""
    H = np.asarray(H, dtype=float)
    keep = np.asarray(counts) > 0
    Gk = np.asarray(G, dtype=float)[keep]
    nb = int(Gk.shape[0])
    if nb < MIN_BLOCKS:
        return CalibratedInformation(H.copy(), float("nan"), nb)
    S = (Gk.T @ Gk) * (nb / (nb - 6.0))
    try:
        L = np.linalg.cholesky(S)
    except np.linalg.LinAlgError:
        return CalibratedInformation(H.copy(), float("nan"), nb)
    X = np.linalg.solve(L, H)  # L^-1 H, so X^T X = H S^-1 H
    info = X.T @ X
    info = 0.5 * (info + info.T)
    inflation = float(np.trace(np.linalg.solve(H, S)) / 6.0)
    return CalibratedInformation(info, inflation, nb)


def entropy(information: np.ndarray) -> float:
    """Differential entropy of N(0, Omega^-1) in nats (inf for a singular information)."""
    sign, logdet = np.linalg.slogdet(np.asarray(information, dtype=float))
    if sign <= 0:
        return float("inf")
    n = information.shape[0]
    return 0.5 * (n * np.log(2 * np.pi * np.e) - logdet)


def covariance_of(information: np.ndarray) -> np.ndarray | None:
    """The covariance ``information^-1`` (by eigen-decomposition); None for a singular or non-finite
    information (a lost edge, no measurement)."""
    w, V = np.linalg.eigh(np.asarray(information, dtype=float))
    if not np.isfinite(w).all() or w[0] <= 0:
        return None
    return (V / w) @ V.T


def add_covariance(information: np.ndarray, Q: np.ndarray) -> np.ndarray:
    """Information of ``inv(information) + Q`` (a model-error covariance added to a measurement's); a singular
    information (no measurement) and a zero ``Q`` return the information unchanged (a copy)."""
    C = covariance_of(information)
    if C is None or not Q.any():
        return np.asarray(information, dtype=float).copy()
    M = C + Q
    return np.linalg.inv(0.5 * (M + M.T))

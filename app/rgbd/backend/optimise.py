"""One entry point over the three pose-graph solvers, and the keyframe-graph API for pipelines.

``optimise_pose_graph(graph, cfg)`` runs ``gauss-newton`` (ours), ``gtsam-lm`` or ``gtsam-isam2`` and
returns a :class:`PGOResult` whose errors are all the same quantity: GTSAM's ``graph.error`` of the
between factors, ``sum rho(d)`` (``1/2 sum r^T Omega r`` without a robust kernel).

``optimise_keyframe_graph(keyframes, constraints, config)`` is what the RGB-D pipeline calls: keyframe
poses ``T_w_c`` (initial, e.g. VO) and relative constraints (odometry + loop closures, each with a 6x6
information in [v; w]) in, optimised poses out.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Literal, Sequence

import numpy as np
from pydantic import Field

from app.rgbd.backend.gauss_newton import GaussNewtonConfig
from app.rgbd.backend.gauss_newton import optimise as gn_optimise
from app.rgbd.backend.gtsam_solver import (GtsamLMConfig, Isam2Config, marginal_covariances, optimise_isam2,
                                   optimise_lm)
from app.rgbd.backend.graph import (ROBUST_KERNEL_DEFAULT, ROBUST_ON_DEFAULT, ROBUST_THRESHOLD_DEFAULT, PoseGraph,
                                    RobustEdges, RobustKernelName, RobustThreshold, robust_settings)
from app.core.config import StrictModel
from app.core.errors import EstimatorFailed, one_line

Solver = Literal["gauss-newton", "gtsam-lm", "gtsam-isam2"]
SOLVERS: tuple[str, ...] = ("gauss-newton", "gtsam-lm", "gtsam-isam2")


class PGOConfig(StrictModel):
    solver: Solver = Field(
        "gauss-newton", description="'gauss-newton': our sparse Gauss-Newton on SE(3); 'gtsam-lm': GTSAM "
        "Levenberg-Marquardt (batch); 'gtsam-isam2': GTSAM iSAM2 (incremental). In an RGB-D estimator it is "
        "set from the estimator's `kind`.")
    gauss_newton: GaussNewtonConfig = Field(
        default_factory=GaussNewtonConfig, description="Settings of the 'gauss-newton' solver.")
    gtsam_lm: GtsamLMConfig = Field(default_factory=GtsamLMConfig, description="Settings of the 'gtsam-lm' solver.")
    isam2: Isam2Config = Field(default_factory=Isam2Config, description="Settings of the 'gtsam-isam2' solver.")
    robust_kernel: RobustKernelName = Field(
        ROBUST_KERNEL_DEFAULT, description="Robust loss on the edges, for every solver (replaces the solver "
        "sections' own robust_* keys): 'none' = plain least squares, 'huber' or 'cauchy' (GTSAM's mEstimator "
        "losses).")
    robust_threshold: RobustThreshold = Field(
        ROBUST_THRESHOLD_DEFAULT, description="Robust kernel parameter k, in units of the edge's Mahalanobis "
        "distance (dimensionless).")
    robust_on: RobustEdges = Field(
        ROBUST_ON_DEFAULT, description="Edges the robust kernel applies to: 'loops' = loop-closure edges only "
        "(odometry stays Gaussian), 'all' = every edge.")
    marginals: bool = Field(
        False, description="Also compute marginal pose covariances with GTSAM's Marginals (world-frame left "
        "perturbation, [v; w] in m and rad). In the RGB-D pipeline: once at the result, for every solver "
        "alike; written to trajectories/<name>_keyframe_covariances.txt and evaluated as keyframe NEES "
        "against ground truth (metrics nees_mean, nees_median).")


@dataclass
class PGOResult:
    solver: str
    poses: dict[int, np.ndarray]
    initial_error: float
    final_error: float
    iterations: int
    runtime_s: float
    converged: bool = True
    log: list[dict] = field(default_factory=list)
    covariances: dict[int, np.ndarray] = field(default_factory=dict)  # left perturbation, [v; w]
    edge_weights: np.ndarray | None = None

    def metrics(self) -> dict[str, Any]:
        return {"solver": self.solver, "initial_error": self.initial_error,
                "final_error": self.final_error, "iterations": self.iterations,
                "runtime_s": self.runtime_s, "converged": self.converged}


# what the solvers raise on a problem they cannot solve (gtsam: IndeterminantLinearSystemException and its
# other errors are RuntimeErrors; numpy / SciPy: LinAlgError, a ValueError; overflow)
SOLVER_FAILURES: tuple[type[BaseException], ...] = (RuntimeError, ValueError, ArithmeticError)


def divergence(res: PGOResult) -> str | None:
    """Why a solve's result is no result, or None: a non-finite or negative error (a robust cost is never
    negative), non-finite poses."""
    for what, value in (("initial error", res.initial_error), ("final error", res.final_error)):
        if not np.isfinite(value):
            return f"{what} is {value}"
        if value < 0:
            return f"{what} is negative ({value:.6g})"
    bad = [k for k, T in res.poses.items() if not np.all(np.isfinite(T))]
    if bad:
        return f"{len(bad)} of {len(res.poses)} poses are not finite (first: {bad[0]})"
    return None


def optimise_pose_graph(graph: PoseGraph, cfg: PGOConfig | None = None) -> PGOResult:
    """Optimise ``graph`` with ``cfg.solver``. Raises :class:`~app.core.errors.EstimatorFailed` (naming the
    solver) when the solver raises on the problem (numerically singular, e.g. marginals of a graph with
    variances ~1e-18) or its result diverged (:func:`divergence`)."""
    cfg = cfg or PGOConfig()
    with np.errstate(over="ignore", invalid="ignore"):
        start = graph.error() if graph.poses else 0.0
    if not np.isfinite(start):  # overflow (values like 1e300): no solver can start from here
        raise EstimatorFailed(f"pose-graph solver {cfg.solver} diverged: the error at the initial poses is "
                              f"{start} (poses or information too large)")
    try:
        res = _optimise(graph, cfg)
    except SOLVER_FAILURES as exc:
        raise EstimatorFailed(f"pose-graph solver {cfg.solver} failed: {one_line(exc)}") from exc
    why = divergence(res)
    if why is not None:
        raise EstimatorFailed(f"pose-graph solver {cfg.solver} diverged: {why}")
    return res


def _optimise(graph: PoseGraph, cfg: PGOConfig) -> PGOResult:
    rk = robust_settings(cfg)
    if cfg.solver == "gauss-newton":
        gcfg = cfg.gauss_newton.model_copy(update=rk)
        r = gn_optimise(graph, gcfg)
        # marginals at our optimum from GTSAM's Marginals (same graph, same convention as below)
        cov = marginal_covariances(graph, r.poses) if cfg.marginals else {}
        return PGOResult("gauss-newton", r.poses, r.initial_error, r.final_error, r.iterations,
                         r.runtime_s, r.converged, r.log_dicts(), cov, r.edge_weights)
    if cfg.solver == "gtsam-lm":
        r = optimise_lm(graph, cfg.gtsam_lm.model_copy(update=rk), covariances=cfg.marginals)
    elif cfg.solver == "gtsam-isam2":
        r = optimise_isam2(graph, cfg.isam2.model_copy(update=rk), covariances=cfg.marginals)
    else:  # pragma: no cover - Literal-validated
        raise ValueError(cfg.solver)
    return PGOResult(r.solver, r.poses, r.initial_error, r.final_error, r.iterations, r.runtime_s,
                     True, [{"step_s": s} for s in r.step_s], r.covariances)


@dataclass
class KeyframeConstraint:
    """Relative pose ``T_i_j`` between keyframes i and j (indices into the keyframe list)."""

    i: int
    j: int
    T_i_j: np.ndarray
    information: np.ndarray  # 6x6, [v; w]
    kind: str = "odometry"  # "odometry" | "loop"


def optimise_keyframe_graph(keyframe_poses: Sequence[np.ndarray] | np.ndarray,
                            constraints: Sequence[KeyframeConstraint],
                            config: PGOConfig | None = None) -> PGOResult:
    """Optimise keyframe poses ``T_w_c`` (N,4,4) with the constraints; keyframe 0 is the gauge.

    Returns a PGOResult whose ``poses`` dict is keyed by keyframe index; ``np.stack([res.poses[k]
    for k in range(N)])`` gives the (N,4,4) array.
    """
    t0 = time.perf_counter()
    res = optimise_pose_graph(keyframe_pose_graph(keyframe_poses, constraints), config)
    res.runtime_s = max(res.runtime_s, time.perf_counter() - t0)
    return res


def keyframe_pose_graph(keyframe_poses: Sequence[np.ndarray] | np.ndarray,
                        constraints: Sequence[KeyframeConstraint]) -> PoseGraph:
    """The pose graph of keyframes ``0..N-1`` (keyframe 0 the gauge) with the given constraints."""
    graph = PoseGraph(gauge_id=0)
    for k, T in enumerate(keyframe_poses):
        graph.add_pose(k, T)
    for c in constraints:
        graph.add_edge(c.i, c.j, c.T_i_j, c.information, c.kind)
    return graph


def keyframe_marginals(keyframe_poses: np.ndarray, constraints: Sequence[KeyframeConstraint]) -> np.ndarray:
    """(N, 6, 6) marginal covariances (world-frame left perturbation, [v; w] in m and rad) of the keyframes
    at ``keyframe_poses`` — GTSAM's Marginals on the same graph, whichever solver produced the poses."""
    poses = {k: np.asarray(T, dtype=float) for k, T in enumerate(keyframe_poses)}
    cov = marginal_covariances(keyframe_pose_graph(keyframe_poses, constraints), poses)
    return np.stack([cov[k] for k in range(len(poses))])

"""GTSAM pose-graph solvers: Levenberg-Marquardt (batch), iSAM2 (incremental), marginal covariances.

The graph is built by :func:`app.rgbd.backend.graph.to_gtsam` (BetweenFactorPose3 with the
information reordered to GTSAM's [w; v], a tight PriorFactorPose3 gauge on the fixed pose).
Errors reported here are those of the between factors only (``graph.error`` without the gauge
prior), i.e. exactly :func:`app.rgbd.backend.graph.error_of` / our Gauss-Newton's error.

Covariances are returned in OUR convention: left (world-frame) perturbation ``T = exp(eps^) T_hat``,
``eps = [v; w]``. GTSAM's ``marginalCovariance`` is for the right (body-frame) perturbation
``T = T_hat exp(eps^)`` in [w; v]: ``Sigma_left = Ad(T_hat) P Sigma_gtsam P^T Ad(T_hat)^T``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import Field

from app.rgbd.backend.graph import (PoseGraph, SolverRobustKeys, edge_factor, gauge_prior, to_gtsam,
                                    values_to_poses)
from factors.gtsam_adapters import pose3, pose_matrix, reorder_vw_wv
from factors.se3 import adjoint


class GtsamLMConfig(SolverRobustKeys):
    max_iterations: int = Field(100, ge=1, description="Cap on Levenberg-Marquardt iterations (setMaxIterations).")
    rel_error_tol: float = Field(
        1e-5, ge=0.0, description="Converged when the relative error decrease is below this (GTSAM relativeErrorTol, "
        "its default).")
    abs_error_tol: float = Field(
        1e-5, ge=0.0, description="Converged when the absolute error decrease is below this (GTSAM absoluteErrorTol, "
        "its default).")


class Isam2Config(SolverRobustKeys):
    relinearize_threshold: float = Field(
        0.1, ge=0.0, description="iSAM2 relinearises a variable whose tangent-space update exceeds this "
        "[rad for rotation, m for translation].")
    relinearize_skip: int = Field(1, ge=1, description="iSAM2 checks for relinearisation every N update() calls.")
    final_updates: int = Field(
        5, ge=0, description="Extra update() calls without new factors after the last pose (and closure), to let "
        "relinearisation settle.")


@dataclass
class GtsamResult:
    poses: dict[int, np.ndarray]
    initial_error: float
    final_error: float
    iterations: int  # LM iterations, or iSAM2 update() calls
    runtime_s: float
    solver: str
    step_s: list[float] = field(default_factory=list)
    covariances: dict[int, np.ndarray] = field(default_factory=dict)  # left, [v; w]


def robust_estimator(kernel: str, k: float):
    import gtsam

    if kernel == "none":
        return None
    if kernel == "huber":
        return gtsam.noiseModel.mEstimator.Huber.Create(k)
    if kernel == "cauchy":
        return gtsam.noiseModel.mEstimator.Cauchy.Create(k)
    raise ValueError(f"unknown robust kernel {kernel!r}")


def covariance_to_left_vw(cov_gtsam: np.ndarray, T: np.ndarray) -> np.ndarray:
    """GTSAM Pose3 marginal (right perturbation, [w; v]) -> ours (left perturbation, [v; w])."""
    Ad = adjoint(T)
    return Ad @ reorder_vw_wv(cov_gtsam) @ Ad.T


def marginal_covariances(graph: PoseGraph, poses: dict[int, np.ndarray],
                         ids: list[int] | None = None) -> dict[int, np.ndarray]:
    """Marginal covariances (left, [v; w]) of the poses ``ids`` at the estimate ``poses``."""
    import gtsam

    g = graph.copy()
    g.poses = {k: v.copy() for k, v in poses.items()}
    fg, values = to_gtsam(g, with_prior=True)
    marg = gtsam.Marginals(fg, values)
    ids = g.ids() if ids is None else ids
    return {k: covariance_to_left_vw(marg.marginalCovariance(k), poses[k]) for k in ids}


def optimise_lm(graph: PoseGraph, cfg: GtsamLMConfig | None = None,
                covariances: bool = False) -> GtsamResult:
    import gtsam

    cfg = cfg or GtsamLMConfig()
    t0 = time.perf_counter()
    robust = robust_estimator(cfg.robust_kernel, cfg.robust_threshold)
    fg, values = to_gtsam(graph, with_prior=True, robust=robust, robust_on=cfg.robust_on)
    fg_edges, _ = to_gtsam(graph, with_prior=False, robust=robust, robust_on=cfg.robust_on)
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(cfg.max_iterations)
    params.setRelativeErrorTol(cfg.rel_error_tol)
    params.setAbsoluteErrorTol(cfg.abs_error_tol)
    opt = gtsam.LevenbergMarquardtOptimizer(fg, values, params)
    result = opt.optimize()
    runtime = time.perf_counter() - t0
    poses = values_to_poses(result, graph.ids())
    out = GtsamResult(poses, fg_edges.error(values), fg_edges.error(result), opt.iterations(),
                      runtime, "gtsam-lm")
    if covariances:
        marg = gtsam.Marginals(fg, result)
        out.covariances = {k: covariance_to_left_vw(marg.marginalCovariance(k), poses[k])
                           for k in graph.ids()}
    return out


class IncrementalPoseGraph:
    """iSAM2 wrapper: one ``update`` per new keyframe with its edges (odometry + closures)."""

    def __init__(self, cfg: Isam2Config | None = None) -> None:
        import gtsam

        self.cfg = cfg or Isam2Config()
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.cfg.relinearize_threshold)
        params.relinearizeSkip = self.cfg.relinearize_skip
        self.isam = gtsam.ISAM2(params)
        self.robust = robust_estimator(self.cfg.robust_kernel, self.cfg.robust_threshold)
        self.known: set[int] = set()
        self.updates = 0

    def add(self, new_poses: dict[int, np.ndarray], edges, prior_id: int | None = None,
            prior_pose: np.ndarray | None = None) -> None:
        """Add poses (initial estimates) and edges (PoseEdge list) in one iSAM2 update."""
        import gtsam

        fg = gtsam.NonlinearFactorGraph()
        vals = gtsam.Values()
        if prior_id is not None:
            fg.add(gauge_prior(prior_id, prior_pose))
        for e in edges:
            fg.add(edge_factor(e, self.robust, self.cfg.robust_on))
        for k, T in new_poses.items():
            vals.insert(k, pose3(T))
            self.known.add(k)
        self.isam.update(fg, vals)
        self.updates += 1

    def settle(self, n: int) -> None:
        for _ in range(n):
            self.isam.update()
            self.updates += 1

    def estimate(self) -> dict[int, np.ndarray]:
        est = self.isam.calculateEstimate()
        return values_to_poses(est, sorted(self.known))

    def covariance(self, k: int) -> np.ndarray:
        T = pose_matrix(self.isam.calculateEstimate().atPose3(k))
        return covariance_to_left_vw(self.isam.marginalCovariance(k), T)


def optimise_isam2(graph: PoseGraph, cfg: Isam2Config | None = None,
                   covariances: bool = False) -> GtsamResult:
    """Feed the graph to iSAM2 pose by pose (in id order): each update adds the next pose and all
    edges whose newer end it is. A new pose is initialised from the current estimate of its
    odometry predecessor composed with the odometry edge (as online SLAM would), else from the file."""
    cfg = cfg or Isam2Config()
    t0 = time.perf_counter()
    inc = IncrementalPoseGraph(cfg)
    ids = graph.ids()
    root = graph.fixed_id
    order = [root] + [k for k in ids if k != root]
    # an edge is added in the update of whichever of its ends comes later in `order`
    rank = {k: n for n, k in enumerate(order)}
    by_later: dict[int, list] = {}
    for e in graph.edges:
        by_later.setdefault(order[max(rank[e.i], rank[e.j])], []).append(e)
    step_s = []
    for k in order:
        ts = time.perf_counter()
        edges = by_later.get(k, [])
        init = graph.poses[k]
        odo = [e for e in edges if e.j == k and e.i in inc.known]
        if odo:
            init = pose_matrix(inc.isam.calculateEstimatePose3(odo[0].i)) @ odo[0].Z_ij
        inc.add({k: init}, edges, prior_id=root if k == root else None,
                prior_pose=graph.poses[root] if k == root else None)
        step_s.append(time.perf_counter() - ts)
    inc.settle(cfg.final_updates)
    poses = inc.estimate()
    runtime = time.perf_counter() - t0
    robust = inc.robust
    fg_edges, values0 = to_gtsam(graph, with_prior=False, robust=robust, robust_on=cfg.robust_on)
    g_opt = graph.copy()
    g_opt.poses = poses
    _, values = to_gtsam(g_opt, with_prior=False)
    out = GtsamResult(poses, fg_edges.error(values0), fg_edges.error(values), inc.updates, runtime,
                      "gtsam-isam2", step_s)
    if covariances:
        out.covariances = {k: inc.covariance(k) for k in ids}
    return out

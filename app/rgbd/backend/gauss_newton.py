"""Our pose-graph optimiser: Gauss-Newton on SE(3) with left-multiplied increments.

All poses are solved at once from the sparse normal equations ``H delta = -b`` in a block
minimum-degree order of the poses: by default with our 6x6-block sparse Cholesky
(:mod:`app.rgbd.backend.block_cholesky`: symbolic analysis once per graph, one numeric factorisation
per linear solve); SciPy SuperLU or CHOLMOD (scikit-sparse, if installed) on request. Residuals and
Jacobians of all edges are computed batched in numpy
(:func:`factors.between.between_residuals_and_jacobians`) and added into the factor's block storage
(or COO triplets for the scalar solvers).

- Gauge: the graph's fixed pose is removed from the unknowns (exactly fixed; GTSAM gets a tight prior).
- Error: ``sum_k rho(d_k)``, ``d_k^2 = r_k^T Omega_k r_k``, ``rho(d) = d^2 / 2`` without a robust kernel,
  i.e. GTSAM's ``graph.error(values)`` (Huber / Cauchy as GTSAM's ``mEstimator`` losses).
- Robust kernels by IRLS: weights ``w(d) = rho'(d) / d`` re-computed at every iteration.
- Steps: a pure GN step is tried first; if the error increases, the step is retried with LM damping
  ``(H + lambda diag(H)) delta = -b`` (lambda x10 per rejection; after an accepted damped step lambda
  /10, back to pure GN below ``lm_lambda_min``), or with step halving (``divergence="halving"``).
  Every rejection is logged.
- Convergence (GTSAM's rules and defaults): relative error decrease <= ``rel_error_tol``, absolute
  decrease <= ``abs_decrease_tol``, error <= ``abs_error_tol``, or ``max |delta| < step_tol``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from pydantic import Field
from threadpoolctl import threadpool_limits

from app.rgbd.backend.block_cholesky import BlockCholesky
from app.rgbd.backend.graph import PoseGraph, SolverRobustKeys, robust_applies
from factors.between import between_residuals, between_residuals_and_jacobians
from factors.se3 import exp_se3


class GaussNewtonConfig(SolverRobustKeys):
    max_iterations: int = Field(100, ge=1, description="Cap on Gauss-Newton iterations.")
    # stopping rules as GTSAM's NonlinearOptimizerParams defaults (relativeErrorTol,
    # absoluteErrorTol, errorTol), so both stop at comparable points of a flat valley:
    rel_error_tol: float = Field(
        1e-5, ge=0.0, description="Converged when the relative error decrease (E_old - E_new) / E_old <= this "
        "(GTSAM's relativeErrorTol default).")
    abs_decrease_tol: float = Field(
        1e-5, ge=0.0, description="Converged when the absolute error decrease E_old - E_new <= this "
        "(GTSAM's absoluteErrorTol default).")
    abs_error_tol: float = Field(0.0, ge=0.0, description="Converged when the error itself <= this (GTSAM's errorTol).")
    step_tol: float = Field(
        1e-9, ge=0.0, description="Converged when the largest increment component max |delta| is below this "
        "[m or rad, mixed].")
    jacobian_mode: Literal["exact", "first_order"] = Field(
        "exact", description="Between-factor Jacobians: 'exact' = closed-form SE(3) inverse Jacobian; "
        "'first_order' = the approximation J_r^-1(r) ~ I + ad(r)/2.")
    divergence: Literal["lm", "halving"] = Field(
        "lm", description="When a Gauss-Newton step increases the error: 'lm' = retry with Levenberg-Marquardt "
        "damping (H + lambda diag(H)); 'halving' = retry with the step halved.")
    lm_lambda_init: float = Field(
        1e-4, gt=0.0, description="First damping lambda after a rejected step (relative to diag(H)); x10 per further "
        "rejection.")
    lm_lambda_min: float = Field(
        1e-7, ge=0.0, description="After accepted damped steps lambda is divided by 10; below this the damping is "
        "dropped (pure Gauss-Newton again).")
    max_rejections: int = Field(
        20, ge=0, description="Rejected steps allowed per iteration before the solve stops as not converged.")
    linear_solver: Literal["block_cholesky", "splu", "cholmod"] = Field(
        "block_cholesky", description="Sparse solver of the normal equations (all in the block minimum-degree "
        "order): 'block_cholesky' = our 6x6-block Cholesky, symbolic analysis once per graph; 'splu' = SciPy "
        "SuperLU; 'cholmod' = CHOLMOD via scikit-sparse (optional dependency, not installed by the project).")


@dataclass
class IterationLog:
    iteration: int
    error_before: float
    error_after: float
    max_abs_delta: float
    lambda_: float
    rejections: int
    time_s: float


@dataclass
class GaussNewtonResult:
    poses: dict[int, np.ndarray]
    initial_error: float
    final_error: float
    iterations: int
    converged: bool
    reason: str
    runtime_s: float
    log: list[IterationLog] = field(default_factory=list)
    edge_weights: np.ndarray | None = None  # final IRLS weights (1 without a robust kernel)

    def log_dicts(self) -> list[dict]:
        return [vars(x).copy() for x in self.log]


def robust_loss_and_weight(d: np.ndarray, kernel: str, k: float) -> tuple[np.ndarray, np.ndarray]:
    """(rho(d), w(d) = rho'(d)/d) for Mahalanobis distances d >= 0 (GTSAM's mEstimator definitions)."""
    if kernel == "none":
        return 0.5 * d**2, np.ones_like(d)
    if kernel == "huber":
        inside = d <= k
        rho = np.where(inside, 0.5 * d**2, k * d - 0.5 * k**2)
        w = np.where(inside, 1.0, k / np.maximum(d, 1e-300))
        return rho, w
    if kernel == "cauchy":
        return 0.5 * k**2 * np.log1p(d**2 / k**2), 1.0 / (1.0 + d**2 / k**2)
    raise ValueError(f"unknown robust kernel {kernel!r}")


class _Problem:
    """Fixed structure of one graph: indices, measurements, sparsity pattern."""

    def __init__(self, graph: PoseGraph, cfg: GaussNewtonConfig) -> None:
        self.cfg = cfg
        self.ids = graph.ids()
        self.ii, self.jj, self.Z, self.Om = graph.edge_arrays(self.ids)
        n = len(self.ids)
        fixed = self.ids.index(graph.fixed_id)
        free = np.ones(n, dtype=bool)
        free[fixed] = False
        self.free_index = np.full(n, -1, dtype=np.int64)
        self.n_free = int(free.sum())
        self.free_index[free] = _block_ordering(
            np.flatnonzero(free), self.ii, self.jj, self.n_free, n)
        # COO pattern for the 4 blocks per edge (ii, ij, ji, jj), each 6x6
        fi, fj = self.free_index[self.ii], self.free_index[self.jj]
        block_r = np.stack([fi, fi, fj, fj], axis=1)  # (E,4)
        block_c = np.stack([fi, fj, fi, fj], axis=1)
        off = np.arange(6)
        rows = 6 * block_r[:, :, None, None] + off[None, None, :, None]
        cols = 6 * block_c[:, :, None, None] + off[None, None, None, :]
        rows = np.broadcast_to(rows, block_r.shape + (6, 6))
        cols = np.broadcast_to(cols, block_c.shape + (6, 6))
        keep = ((block_r >= 0) & (block_c >= 0))[:, :, None, None]
        self.keep = np.broadcast_to(keep, rows.shape).ravel()
        self.rows = rows.ravel()[self.keep]
        self.cols = cols.ravel()[self.keep]
        self.fi, self.fj = fi, fj
        self.robust_mask = np.array([robust_applies(e.kind, cfg.robust_on) for e in graph.edges], dtype=bool)

    def loss_and_weight(self, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rho, w = robust_loss_and_weight(d, self.cfg.robust_kernel, self.cfg.robust_threshold)
        if self.cfg.robust_kernel != "none" and not self.robust_mask.all():
            rho = np.where(self.robust_mask, rho, 0.5 * d**2)
            w = np.where(self.robust_mask, w, 1.0)
        return rho, w

    def evaluate(self, poses: np.ndarray):
        r, Ji, Jj = between_residuals_and_jacobians(
            poses[self.ii], poses[self.jj], self.Z, self.cfg.jacobian_mode)
        return r, Ji, Jj

    def error(self, poses: np.ndarray) -> tuple[float, np.ndarray]:
        r = between_residuals(poses[self.ii], poses[self.jj], self.Z)
        d = np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", r, self.Om, r), 0.0))
        rho, _ = self.loss_and_weight(d)
        return float(rho.sum()), d

    def edge_blocks(self, r, Ji, Jj, weights):
        """(Hii, Hij, Hjj) (E,6,6) of every edge and the gradient b = sum J^T W Omega r (6 n_free,).

        Uses ``dr/dd_i = -dr/dd_j``, exact for the between factor with left increments
        (factors/between.py returns ``Ji = -Jj``; tested): ``Hii = Hjj = -Hij = Jj^T W Omega Jj``,
        ``gi = -gj`` -- two batched products instead of five."""
        Omw = self.Om * weights[:, None, None]
        A = np.swapaxes(Jj, 1, 2) @ (Omw @ Jj)
        gj = np.einsum("nji,nj->ni", Jj, np.einsum("nij,nj->ni", Omw, r))  # Jj^T W Omega r
        b = np.zeros((self.n_free, 6))
        mi, mj = self.fi >= 0, self.fj >= 0
        np.add.at(b, self.fi[mi], -gj[mi])
        np.add.at(b, self.fj[mj], gj[mj])
        return (A, -A, A), b.ravel()

    def normal_equations(self, r, Ji, Jj, weights):
        """(H as scipy CSC, b) for the scalar sparse solvers."""
        (Hii, Hij, Hjj), b = self.edge_blocks(r, Ji, Jj, weights)
        blocks = np.stack([Hii, Hij, np.swapaxes(Hij, 1, 2), Hjj], axis=1)  # (E,4,6,6)
        H = sp.coo_matrix((blocks.ravel()[self.keep], (self.rows, self.cols)),
                          shape=(6 * self.n_free, 6 * self.n_free)).tocsc()
        return H, b

    def retract(self, poses: np.ndarray, delta: np.ndarray) -> np.ndarray:
        out = poses.copy()
        free = self.free_index >= 0
        out[free] = exp_se3(delta.reshape(-1, 6)[self.free_index[free]]) @ poses[free]
        return out


def _block_ordering(free_ids, ii, jj, n_free, n) -> np.ndarray:
    """Fill-reducing position of every free pose: minimum degree on the BLOCK (pose) graph.

    SuperLU's own orderings on the 6n x 6n scalar matrix are poor here (COLAMD fills 3.5M entries
    on sphere2500, MMD takes > 1 min); minimum degree on the n x n pose graph (SuperLU's
    MMD_AT_PLUS_A on a diagonally dominant matrix of that pattern, milliseconds) expanded to 6x6
    blocks gives 1.3M and a 0.1 s factorisation; it is computed once per graph.
    """
    pos = np.full(n, -1, dtype=np.int64)
    pos[free_ids] = np.arange(n_free)
    a, b = pos[ii], pos[jj]
    m = (a >= 0) & (b >= 0) & (a != b)
    a, b = a[m], b[m]
    pattern = sp.coo_matrix((np.ones(2 * len(a)), (np.r_[a, b], np.r_[b, a])),
                            shape=(n_free, n_free)).tocsr()
    degree = np.asarray(pattern.sum(axis=1)).ravel()
    pattern = (pattern + sp.diags(degree + 1.0)).tocsc()
    lu = spla.splu(pattern, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
    # SuperLU's perm_c[old] is the new position of column ``old`` (checked: argsort(perm_c) as a
    # gather order reproduces its fill)
    return np.asarray(lu.perm_c, dtype=np.int64)


class _LinearSolver:
    """Solves ``(H + lam diag(H)) delta = -b`` with the configured solver; for 'block_cholesky' the
    symbolic analysis is done once (constructor) and reused by every factorisation."""

    def __init__(self, prob: _Problem, solver: str) -> None:
        self.prob, self.solver = prob, solver
        self.chol = BlockCholesky(prob.n_free, prob.fi, prob.fj) if solver == "block_cholesky" else None

    def linearise(self, r, Ji, Jj, weights) -> None:
        """Assemble H and b at the current linearisation point."""
        if self.chol is not None:
            # Ji = -Jj exactly (factors/between.py; tested): one fused pass over the edges
            self.V, self.b = self.chol.assemble_opposite(Jj, self.prob.Om * weights[:, None, None], r)
            self.diag = self.chol.diagonal(self.V)
        else:
            self.H, self.b = self.prob.normal_equations(r, Ji, Jj, weights)
            self.diag = self.H.diagonal()

    def step(self, lam: float) -> np.ndarray:
        """delta; raises RuntimeError (NotPositiveDefinite / SuperLU's "exactly singular") if singular."""
        damp = lam * np.maximum(self.diag, 1e-12) if lam > 0 else None
        if self.chol is not None:
            self.chol.factorise(self.V, damp)
            return -self.chol.solve(self.b)
        H = self.H if damp is None else self.H + sp.diags(damp, format="csc")
        if self.solver == "cholmod":
            try:
                from sksparse.cholmod import cholesky  # optional dependency
            except ImportError as exc:
                raise RuntimeError("linear_solver 'cholmod' needs scikit-sparse (not installed); "
                                   "use 'block_cholesky'") from exc
            return -cholesky(H)(self.b)
        # the unknowns are already in fill-reducing block order (_block_ordering): keep it
        lu = spla.splu(H, permc_spec="NATURAL", options={"SymmetricMode": True, "DiagPivotThresh": 0.0})
        return -lu.solve(self.b)


# BLAS threads of the factorisation: its dense products are small (at most a few hundred rows on
# sphere2500) and a second OpenBLAS thread spin-waits between them; measured under load 6 on 2 cores:
# factorisation 0.13 s single-threaded vs 0.55-2.8 s with OpenBLAS's default 2 threads
SOLVER_BLAS_THREADS = 1
# below this many poses the products stay under OpenBLAS's own single-thread size threshold, and setting
# the limit (threadpoolctl scans the loaded libraries: ~2-9 ms per call) would cost more than the solve of
# a keyframe graph, which the keyframe SLAM re-optimises after every accepted closure
SOLVER_BLAS_LIMIT_MIN_POSES = 500


def optimise(graph: PoseGraph, cfg: GaussNewtonConfig | None = None) -> GaussNewtonResult:
    """Optimise all poses of ``graph`` (not modified); returns the optimised poses and the log."""
    if len(graph.poses) < SOLVER_BLAS_LIMIT_MIN_POSES:
        return _optimise(graph, cfg)
    with threadpool_limits(limits=SOLVER_BLAS_THREADS, user_api="blas"):
        return _optimise(graph, cfg)


def _optimise(graph: PoseGraph, cfg: GaussNewtonConfig | None) -> GaussNewtonResult:
    cfg = cfg or GaussNewtonConfig()
    t0 = time.perf_counter()
    prob = _Problem(graph, cfg)
    poses = graph.pose_array(prob.ids)
    err, d = prob.error(poses)
    initial_error = err
    log: list[IterationLog] = []
    lam = 0.0
    converged, reason = False, "max_iterations"
    weights = prob.loss_and_weight(d)[1]
    if len(prob.ii) == 0 or prob.n_free == 0:
        return GaussNewtonResult({k: poses[n] for n, k in enumerate(prob.ids)}, err, err, 0, True,
                                 "nothing to optimise", time.perf_counter() - t0, [], weights)
    solver = _LinearSolver(prob, cfg.linear_solver)
    it = 0
    for it in range(1, cfg.max_iterations + 1):
        t_it = time.perf_counter()
        r, Ji, Jj = prob.evaluate(poses)
        solver.linearise(r, Ji, Jj, weights)
        rejections, halvings = 0, 0
        delta_gn = None  # the undamped step, reused by step halving
        while True:
            try:
                if lam > 0:
                    delta = solver.step(lam)
                else:
                    if delta_gn is None:
                        delta_gn = solver.step(0.0)
                    delta = delta_gn * 0.5**halvings
            except RuntimeError:  # singular / indefinite -> damp (also in halving mode)
                delta = np.zeros_like(solver.b)
                new_err, new_d = np.inf, d
            else:
                new_poses = prob.retract(poses, delta)
                new_err, new_d = prob.error(new_poses)
            if np.isfinite(new_err) and new_err <= err:
                break
            rejections += 1
            if rejections > cfg.max_rejections:
                break
            if cfg.divergence == "lm" or not np.isfinite(new_err):
                lam = cfg.lm_lambda_init if lam == 0 else lam * 10.0
            else:
                halvings += 1
        step = float(np.max(np.abs(delta))) if delta.size else 0.0
        accepted = rejections <= cfg.max_rejections
        log.append(IterationLog(it, err, new_err if accepted else err, step,
                                lam if cfg.divergence == "lm" else 0.5**halvings, rejections,
                                time.perf_counter() - t_it))
        if not accepted:
            converged, reason = False, f"no decreasing step after {rejections - 1} rejections"
            break
        rel = (err - new_err) / max(err, 1e-300)
        poses, err = new_poses, new_err
        weights = prob.loss_and_weight(new_d)[1]
        if lam > 0:
            lam = lam / 10.0 if lam / 10.0 >= cfg.lm_lambda_min else 0.0
        if err <= cfg.abs_error_tol:
            converged, reason = True, "abs_error_tol"
            break
        if rel <= cfg.rel_error_tol:
            converged, reason = True, "rel_error_tol"
            break
        if log[-1].error_before - err <= cfg.abs_decrease_tol:
            converged, reason = True, "abs_decrease_tol"
            break
        if step < cfg.step_tol:
            converged, reason = True, "step_tol"
            break
    return GaussNewtonResult({k: poses[n] for n, k in enumerate(prob.ids)}, initial_error, err, it,
                             converged, reason, time.perf_counter() - t0, log, weights)

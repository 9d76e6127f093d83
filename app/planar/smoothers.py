"""GTSAM smoothers for planar range-bearing SLAM: batch Levenberg–Marquardt and iSAM2.

Graph (same measurements, the same models of ``factors.planar`` in their factor form, and the same
:class:`PlanarNoiseConfig` as the EKF, via ``factors.noise``):

* ``X(i)`` Pose2 for poses 0..T, ``L(id)`` Point2 per landmark;
* ``PriorFactorPose2`` on ``X(0)`` at the sequence's initial pose (the gauge);
* ``BetweenFactorPose2(X(i), X(i+1))`` per step with the odometry ``[r1, t, r2]`` as the relative pose
  ``(t cos r1, t sin r1, r1 + r2)`` and the world-additive motion noise rotated into the factor's
  tangent frame (``gtsam_odometry_noise`` with the heading of the end pose's initial estimate);
* ``BearingRangeFactor2D(X(i), L(id), Rot2(bearing), range)`` per measurement, (bearing, range) noise.

Initial values: poses by chaining the odometry (batch: dead reckoning; iSAM2: the current online
estimate composed with the step), a landmark from its first observation (inverse observation model).
One range-bearing measurement (range > 0) fully determines a 2-D point, so a landmark seen once does
not make the linear system indeterminate.

Covariances: GTSAM's Pose2 marginals are in the body-frame tangent; they are rotated into the
world-additive ``(x, y, theta)`` convention with ``J = blkdiag(R(theta), 1)`` so NEES compares like
with like. Point2 marginals are world-frame already. ``marginals``: ``"all"`` every pose,
``"final"`` only the last pose (the other rows of ``pose_covs`` are NaN), ``"none"`` no covariances;
landmark covariances are computed for ``"all"`` and ``"final"``.

Both follow the estimator protocol (``start`` / ``step`` / ``finish``, timed by
:func:`app.core.estimator.run_estimator`): iSAM2 updates in ``step``; the batch smoother only adds the
step's factors in ``step`` and solves in ``finish``, timing its LM iterations itself into
``extra["iteration_ms"]`` (the pipeline reports them as their own ``iteration_ms``, never as steps).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from app.planar.config import GtsamBatchEstimatorConfig, GtsamIsam2EstimatorConfig, PlanarNoiseConfig
from app.planar.sequence import PlanarSequence, PlanarStep
from app.core.estimator import Estimator, EstimatorResult, run_estimator
from factors import noise
from factors.planar import (
    as_control,
    as_pose,
    gtsam_bearing_range_factor,
    gtsam_odometry_factor,
    landmark_from_observation,
    odometry_to_relative_pose,
    pose_cov_body_to_world,
)


def _pose2(v: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(float(v[0]), float(v[1]), float(v[2]))


def _vec(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


def _check_step(step: PlanarStep, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    u = as_control(step.odometry, f"{where}: odometry")
    z = np.asarray(step.z, dtype=float)
    ids = np.asarray(step.landmark_ids)
    if z.ndim != 2 or z.shape[1] != 2:
        raise ValueError(f"{where}: z must have shape (M, 2), got {z.shape}")
    if ids.shape != (z.shape[0],):
        raise ValueError(f"{where}: landmark_ids must have shape ({z.shape[0]},), got {ids.shape}")
    if not np.all(np.isfinite(z)):
        raise ValueError(f"{where}: z contains NaN or inf")
    if np.any(z[:, 0] <= 0.0):
        raise ValueError(f"{where}: ranges must be > 0 m, got {z[z[:, 0] <= 0.0, 0].tolist()}")
    return u, z, ids.astype(np.int64)


@dataclass
class _Models:
    """Noise models built once from the config (the odometry one depends on the heading)."""

    cfg: PlanarNoiseConfig

    def __post_init__(self) -> None:
        self.bearing_range = noise.gtsam_bearing_range_noise(self.cfg)
        # rotation-invariant motion noise: one shared model (the heading does not matter)
        invariant = noise.is_rotation_invariant(noise.motion_cov(self.cfg))
        self._odo_fixed = noise.gtsam_odometry_noise(self.cfg, 0.0) if invariant else None

    def odometry(self, theta_end: float):
        return self._odo_fixed if self._odo_fixed is not None else noise.gtsam_odometry_noise(self.cfg, theta_end)


def _measurement_factors(
    graph: gtsam.NonlinearFactorGraph, i: int, z: np.ndarray, ids: np.ndarray, model
) -> None:
    for zi, lid in zip(z, ids.tolist()):
        graph.add(gtsam_bearing_range_factor(X(i), L(lid), zi, model))


def _add_step(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, step: PlanarStep, k: int, where: str,
              previous: gtsam.Pose2, models: "_Models", seen: set[int]) -> gtsam.Pose2:
    """Factors and initial values of step k: odometry X(k)->X(k+1), its measurements, new landmarks.

    ``previous`` is the current estimate of X(k); returns the guess for X(k+1). ``seen`` is updated.
    ``where`` names the step in errors.
    """
    u, z, ids = _check_step(step, where)
    guess = previous.compose(_pose2(odometry_to_relative_pose(u)))
    graph.add(gtsam_odometry_factor(X(k), X(k + 1), u, models.odometry(guess.theta())))
    values.insert(X(k + 1), guess)
    _measurement_factors(graph, k + 1, z, ids, models.bearing_range)
    gv = _vec(guess)
    for zi, lid in zip(z, ids.tolist()):
        if lid not in seen:
            seen.add(lid)
            values.insert(L(lid), landmark_from_observation(gv, zi))
    return guess


def _marginals_into_result(
    get_cov, estimate: gtsam.Values, n_poses: int, lm_ids: list[int], mode: str
) -> tuple[np.ndarray | None, dict[int, np.ndarray]]:
    """Pose covariances (world-additive) and landmark covariances for ``mode`` all/final/none."""
    if mode == "none":
        return None, {}
    covs = np.full((n_poses, 3, 3), np.nan)
    rows = range(n_poses) if mode == "all" else [n_poses - 1]
    for i in rows:
        theta = estimate.atPose2(X(i)).theta()
        covs[i] = pose_cov_body_to_world(get_cov(X(i)), theta)
    lm_covs = {lid: np.asarray(get_cov(L(lid))) for lid in lm_ids}
    return covs, lm_covs


def _result_landmarks(estimate: gtsam.Values, lm_ids: list[int]) -> dict[int, np.ndarray]:
    return {lid: np.asarray(estimate.atPoint2(L(lid)), dtype=float).copy() for lid in lm_ids}


def _smoother_result(est: Estimator, stamps_s: np.ndarray, estimate: gtsam.Values, n_poses: int,
                     lm_ids: list[int], pose_covs: np.ndarray | None, lm_covs: dict[int, np.ndarray],
                     extra: dict) -> EstimatorResult:
    """The result of a GTSAM smoother: poses X(0) .. X(n_poses - 1) and landmarks ``lm_ids`` read from
    ``estimate``, with their marginals (:func:`_marginals_into_result`) and the smoother's own ``extra``."""
    return EstimatorResult(
        name=est.name,
        kind=est.kind,
        stamps_s=stamps_s,
        poses=np.array([_vec(estimate.atPose2(X(i))) for i in range(n_poses)]),
        pose_covs=pose_covs,
        landmarks=_result_landmarks(estimate, lm_ids),
        landmark_covs=lm_covs,
        step_unit="step",
        extra=extra,
    )


def _check_kind(cfg: GtsamBatchEstimatorConfig | GtsamIsam2EstimatorConfig, kind: str, cls: str) -> None:
    if cfg.kind != kind:
        raise ValueError(f"{cls} needs an estimator config of kind {kind!r}, got {cfg.kind!r}")


class _GraphBuilder:
    """The smoothing graph grown step by step: the gauge prior on X(0) at the sequence's initial pose,
    then per step its odometry factor, measurement factors and new initial values."""

    def __init__(self, noise_cfg: PlanarNoiseConfig, sequence: PlanarSequence) -> None:
        self.models = _Models(noise_cfg)
        self.name = sequence.name
        x0 = as_pose(sequence.initial_pose, f"{sequence.name}: initial pose")
        self.x0 = x0
        self.graph = gtsam.NonlinearFactorGraph()
        self.values = gtsam.Values()
        self.graph.add(gtsam.PriorFactorPose2(X(0), _pose2(x0), noise.gtsam_prior_noise(noise_cfg, x0[2])))
        self.values.insert(X(0), _pose2(x0))
        self.seen: set[int] = set()
        self.num_steps = 0

    def add(self, k: int, frame: PlanarStep, previous: gtsam.Pose2) -> gtsam.Pose2:
        """Step k's factors and values, X(k+1) guessed from ``previous`` (the estimate of X(k))."""
        guess = _add_step(self.graph, self.values, frame, k, f"{self.name} step {k}", previous, self.models,
                          self.seen)
        self.num_steps = k + 1
        return guess


def build_graph(sequence: PlanarSequence, noise_cfg: PlanarNoiseConfig
                ) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, list[int]]:
    """The full smoothing graph of a sequence, its dead-reckoning initial values and the landmark ids
    (what the batch smoother solves; evaluation scores every estimator's result on it)."""
    b = _GraphBuilder(noise_cfg, sequence)
    pose = _pose2(b.x0)
    for k, frame in enumerate(sequence):
        pose = b.add(k, frame, pose)
    return b.graph, b.values, sorted(b.seen)


class PlanarGtsamBatch(Estimator):
    """Batch Levenberg–Marquardt over the whole graph. Kind ``"gtsam_batch"``.

    ``step`` adds one step's factors and dead-reckoning initial values (bookkeeping, timed as
    ``step_s`` like every estimator's step); ``finish`` runs the optional iSAM2 init pass, the LM
    iterations (each timed into ``extra["iteration_ms"]``) and the marginals.
    ``cfg.init``: ``"dead_reckoning"`` (chained odometry + first observations) or ``"isam2"`` (start LM
    from an iSAM2 pass over the same steps: LM from dead reckoning stalls in a local minimum on long
    loopy runs such as Victoria Park); the pass is timed in ``extra["init_s"]``."""

    kind = "gtsam_batch"

    def __init__(self, name: str, cfg: GtsamBatchEstimatorConfig, noise_cfg: PlanarNoiseConfig,
                 init_pass: EstimatorResult | None = None) -> None:
        super().__init__(name)
        _check_kind(cfg, self.kind, type(self).__name__)
        self.cfg = cfg
        self.noise_cfg = noise_cfg
        self.init_pass: EstimatorResult | None = None
        self.use_init_pass(init_pass)

    def use_init_pass(self, init_pass: EstimatorResult | None) -> None:
        """init: isam2 with the result of an iSAM2 estimator that already ran on the same measurements with
        the init pass's relinearisation threshold: its estimate (poses, landmarks; computed before any
        marginals) IS the init pass's, so the pass is not run a second time (see reusable_init_pass).
        None: run the pass in ``finish``."""
        if init_pass is not None and (self.cfg.init != "isam2" or init_pass.kind != PlanarGtsamISAM2.kind):
            raise ValueError(f"{self.name}: an iSAM2 pass is reused only by init: isam2 (got init "
                             f"{self.cfg.init!r}, a {init_pass.kind!r} result)")
        self.init_pass = init_pass

    def start(self, sequence: PlanarSequence) -> None:
        self._builder = _GraphBuilder(self.noise_cfg, sequence)
        self._pose = _pose2(self._builder.x0)
        self._sequence = sequence  # measurements only: replayed by the iSAM2 init pass
        self._stamps_s = np.asarray(sequence.stamps_s, dtype=float)

    def step(self, k: int, frame: PlanarStep) -> None:
        self._pose = self._builder.add(k, frame, self._pose)

    def _isam2_initial_values(self) -> gtsam.Values:
        """Initial values from an iSAM2 pass over the same steps (marginals skipped), or from the reused
        pass given as ``init_pass``."""
        seed = self.init_pass
        if seed is None:
            isam_cfg = GtsamIsam2EstimatorConfig(name=f"{self.name}_init", kind="gtsam_isam2",
                                                 marginals="none", relinearize_threshold=self.cfg.init_threshold)
            seed = run_estimator(PlanarGtsamISAM2(isam_cfg.name, isam_cfg, self.noise_cfg), self._sequence)
        elif len(seed.poses) != self._builder.num_steps + 1:
            raise ValueError(f"{self.name}: the reused iSAM2 pass has {len(seed.poses)} poses, the graph "
                             f"{self._builder.num_steps + 1}")
        initial = gtsam.Values()
        for i, pose in enumerate(seed.poses):
            initial.insert(X(i), _pose2(pose))
        for lid, pt in seed.landmarks.items():
            initial.insert(L(lid), np.asarray(pt, dtype=float))
        return initial

    def finish(self) -> EstimatorResult:
        b = self._builder
        graph, initial, lm_ids = b.graph, b.values, sorted(b.seen)
        init_s = 0.0
        if self.cfg.init == "isam2":
            t_init = time.perf_counter()
            initial = self._isam2_initial_values()
            init_s = time.perf_counter() - t_init
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.cfg.max_iterations)
        params.setRelativeErrorTol(self.cfg.relative_error_tol)
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
        initial_error = optimizer.error()
        iteration_ms: list[float] = []
        converged = False
        prev = initial_error
        for _ in range(self.cfg.max_iterations):
            t0 = time.perf_counter()
            optimizer.iterate()
            iteration_ms.append(1e3 * (time.perf_counter() - t0))
            new = optimizer.error()
            if gtsam.checkConvergence(params, prev, new):
                converged = True
                break
            prev = new
        estimate = optimizer.values()
        n_poses = b.num_steps + 1
        t_marg = time.perf_counter()
        if self.cfg.marginals != "none":
            marginals = gtsam.Marginals(graph, estimate)
            pose_covs, lm_covs = _marginals_into_result(
                marginals.marginalCovariance, estimate, n_poses, lm_ids, self.cfg.marginals
            )
        else:
            pose_covs, lm_covs = None, {}
        marginals_s = time.perf_counter() - t_marg
        return _smoother_result(
            self, self._stamps_s, estimate, n_poses, lm_ids, pose_covs, lm_covs,
            extra={
                "iterations": int(optimizer.iterations()),
                "iteration_ms": iteration_ms,
                "converged": converged,
                "initial_error": float(initial_error),
                "final_error": float(optimizer.error()),
                "num_factors": int(graph.size()),
                "num_landmarks": len(lm_ids),
                "marginals_s": marginals_s,
                "init_from": self.cfg.init,
                "init_s": init_s,
                # the iSAM2 estimator whose pass was reused (its runtime_s is that pass's cost), else null
                "init_reused_from": None if self.init_pass is None else self.init_pass.name,
            },
        )


class PlanarGtsamISAM2(Estimator):
    """iSAM2, one ``update`` per time step (in ``step``) with that step's new factors and values. Kind
    ``"gtsam_isam2"``. ``poses`` is the final smoothed trajectory; ``extra["online_poses"]`` holds the
    at-the-time estimate of pose k right after update k (index 0 = the initial pose)."""

    kind = "gtsam_isam2"

    def __init__(self, name: str, cfg: GtsamIsam2EstimatorConfig, noise_cfg: PlanarNoiseConfig) -> None:
        super().__init__(name)
        _check_kind(cfg, self.kind, type(self).__name__)
        self.cfg = cfg
        self.noise_cfg = noise_cfg

    def start(self, sequence: PlanarSequence) -> None:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.cfg.relinearize_threshold)
        self._isam = gtsam.ISAM2(params)
        # the builder's graph / values hold the factors not yet handed to iSAM2 (the prior at first)
        self._builder = _GraphBuilder(self.noise_cfg, sequence)
        self._current = _pose2(self._builder.x0)
        self._online = [self._builder.x0.copy()]
        self._stamps_s = np.asarray(sequence.stamps_s, dtype=float)

    def step(self, k: int, frame: PlanarStep) -> None:
        b = self._builder
        b.add(k, frame, self._current)
        try:
            self._isam.update(b.graph, b.values)
        except RuntimeError as err:
            # e.g. gtsam's IndeterminantLinearSystemException: name the step, keep the cause
            raise RuntimeError(f"{b.name} step {k}: iSAM2 update failed: {err}") from err
        self._current = self._isam.calculateEstimatePose2(X(k + 1))
        b.graph = gtsam.NonlinearFactorGraph()
        b.values = gtsam.Values()
        self._online.append(_vec(self._current))

    def finish(self) -> EstimatorResult:
        b, isam = self._builder, self._isam
        n = b.num_steps
        if n == 0:
            isam.update(b.graph, b.values)
        estimate = isam.calculateEstimate()
        lm_ids = sorted(b.seen)
        t_marg = time.perf_counter()
        pose_covs, lm_covs = _marginals_into_result(
            isam.marginalCovariance, estimate, n + 1, lm_ids, self.cfg.marginals
        )
        marginals_s = time.perf_counter() - t_marg
        return _smoother_result(
            self, self._stamps_s, estimate, n + 1, lm_ids, pose_covs, lm_covs,
            extra={
                "relinearize_threshold": float(self.cfg.relinearize_threshold),
                "online_poses": np.array(self._online).tolist(),
                "final_error": float(isam.getFactorsUnsafe().error(estimate)),
                "num_landmarks": len(lm_ids),
                "marginals_s": marginals_s,
            },
        )


def reusable_init_pass(cfg: GtsamBatchEstimatorConfig, done: list[EstimatorResult]) -> EstimatorResult | None:
    """Among the results ``done`` of one sequence, an iSAM2 estimator's whose estimate equals the iSAM2 init
    pass of ``cfg`` (init: isam2, the same relinearisation threshold: the same updates on the same
    measurements and noise), or None (the batch smoother then runs its own pass)."""
    if cfg.init != "isam2":
        return None
    for r in done:
        if r.kind == PlanarGtsamISAM2.kind and r.extra.get("relinearize_threshold") == float(cfg.init_threshold):
            return r
    return None

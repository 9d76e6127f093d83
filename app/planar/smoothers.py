"""GTSAM smoothers for planar range-bearing SLAM: batch Levenberg–Marquardt and iSAM2.

Graph (same measurements and the same :class:`PlanarNoiseConfig` as the EKF, via ``factors.noise``):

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
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import L, X

from app.planar.config import PlanarEstimatorConfig, PlanarNoiseConfig
from app.planar.sequence import PlanarSequence
from app.core.estimator import Estimator, EstimatorResult, StepCallback
from factors import noise
from factors.planar import (
    as_control,
    as_pose,
    landmark_from_observation,
    odometry_to_relative_pose,
    pose_cov_body_to_world,
)


def _pose2(v: np.ndarray) -> gtsam.Pose2:
    return gtsam.Pose2(float(v[0]), float(v[1]), float(v[2]))


def _vec(p: gtsam.Pose2) -> np.ndarray:
    return np.array([p.x(), p.y(), p.theta()])


def _check_step(sequence: PlanarSequence, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    step = sequence.steps[k]
    where = f"{sequence.name} step {k}"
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
    for (rng, brg), lid in zip(z.tolist(), ids.tolist()):
        graph.add(gtsam.BearingRangeFactor2D(X(i), L(lid), gtsam.Rot2(brg), rng, model))


def _add_step(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, sequence: PlanarSequence, k: int,
              previous: gtsam.Pose2, models: "_Models", seen: set[int]) -> gtsam.Pose2:
    """Factors and initial values of step k: odometry X(k)->X(k+1), its measurements, new landmarks.

    ``previous`` is the current estimate of X(k); returns the guess for X(k+1). ``seen`` is updated.
    """
    u, z, ids = _check_step(sequence, k)
    rel = _pose2(odometry_to_relative_pose(u))
    guess = previous.compose(rel)
    graph.add(gtsam.BetweenFactorPose2(X(k), X(k + 1), rel, models.odometry(guess.theta())))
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


def _check_kind(cfg: PlanarEstimatorConfig, kind: str, cls: str) -> None:
    if cfg.kind != kind:
        raise ValueError(f"{cls} needs an estimator config of kind {kind!r}, got {cfg.kind!r}")


class PlanarGtsamBatch(Estimator):
    """Batch Levenberg–Marquardt over the whole graph. Kind ``"gtsam_batch"``; one step = one LM
    iteration (``step_unit="lm_iteration"``)."""

    kind = "gtsam_batch"

    def __init__(
        self,
        name: str,
        cfg: PlanarEstimatorConfig,
        noise_cfg: PlanarNoiseConfig,
        init_from: str = "dead_reckoning",
    ) -> None:
        """``init_from``: ``"dead_reckoning"`` (default; chained odometry + first observations) or
        ``"isam2"`` (start LM from an iSAM2 pass over the same graph: LM from dead reckoning stalls in
        a local minimum on long loopy runs such as Victoria Park). The iSAM2 pass is timed in
        ``extra["init_s"]`` and included in ``runtime_s``, not in ``step_s``."""
        super().__init__(name)
        _check_kind(cfg, self.kind, type(self).__name__)
        if init_from not in ("dead_reckoning", "isam2"):
            raise ValueError(f"init_from must be 'dead_reckoning' or 'isam2', got {init_from!r}")
        self.cfg = cfg
        self.noise_cfg = noise_cfg
        self.init_from = init_from

    def build(self, sequence: PlanarSequence) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, list[int]]:
        """The factor graph, the initial values (dead reckoning + first observations), landmark ids."""
        models = _Models(self.noise_cfg)
        x0 = as_pose(sequence.initial_pose, f"{sequence.name}: initial pose")
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        graph.add(gtsam.PriorFactorPose2(X(0), _pose2(x0), noise.gtsam_prior_noise(self.noise_cfg, x0[2])))
        pose = _pose2(x0)
        values.insert(X(0), pose)
        seen: set[int] = set()
        for k in range(sequence.num_steps):
            pose = _add_step(graph, values, sequence, k, pose, models, seen)
        return graph, values, sorted(seen)

    def run(self, sequence: PlanarSequence, on_step: StepCallback | None = None) -> EstimatorResult:
        t_start = time.perf_counter()
        graph, initial, lm_ids = self.build(sequence)
        init_s = 0.0
        if self.init_from == "isam2":
            t_init = time.perf_counter()
            isam_cfg = self.cfg.model_copy(update={"kind": "gtsam_isam2", "marginals": "none"})
            seed = PlanarGtsamISAM2(f"{self.name}_init", isam_cfg, self.noise_cfg).run(sequence)
            initial = gtsam.Values()
            for i, pose in enumerate(seed.poses):
                initial.insert(X(i), _pose2(pose))
            for lid, pt in seed.landmarks.items():
                initial.insert(L(lid), np.asarray(pt, dtype=float))
            init_s = time.perf_counter() - t_init
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.cfg.max_iterations)
        params.setRelativeErrorTol(self.cfg.relative_error_tol)
        optimizer = gtsam.LevenbergMarquardtOptimizer(graph, initial, params)
        initial_error = optimizer.error()
        step_s: list[float] = []
        converged = False
        prev = initial_error
        for _ in range(self.cfg.max_iterations):
            t0 = time.perf_counter()
            optimizer.iterate()
            step_s.append(time.perf_counter() - t0)
            if on_step is not None:
                on_step()
            new = optimizer.error()
            if gtsam.checkConvergence(params, prev, new):
                converged = True
                break
            prev = new
        estimate = optimizer.values()
        n_poses = sequence.num_steps + 1
        poses = np.array([_vec(estimate.atPose2(X(i))) for i in range(n_poses)])
        t_marg = time.perf_counter()
        if self.cfg.marginals != "none":
            marginals = gtsam.Marginals(graph, estimate)
            pose_covs, lm_covs = _marginals_into_result(
                marginals.marginalCovariance, estimate, n_poses, lm_ids, self.cfg.marginals
            )
        else:
            pose_covs, lm_covs = None, {}
        marginals_s = time.perf_counter() - t_marg
        return EstimatorResult(
            name=self.name,
            kind=self.kind,
            stamps_s=np.asarray(sequence.stamps_s, dtype=float),
            poses=poses,
            step_s=np.asarray(step_s),
            runtime_s=time.perf_counter() - t_start,
            pose_covs=pose_covs,
            landmarks=_result_landmarks(estimate, lm_ids),
            landmark_covs=lm_covs,
            step_unit="lm_iteration",
            extra={
                "iterations": int(optimizer.iterations()),
                "converged": converged,
                "initial_error": float(initial_error),
                "final_error": float(optimizer.error()),
                "num_factors": int(graph.size()),
                "num_landmarks": len(lm_ids),
                "marginals_s": marginals_s,
                "init_from": self.init_from,
                "init_s": init_s,
            },
        )


class PlanarGtsamISAM2(Estimator):
    """iSAM2, one ``update`` per time step with that step's new factors and values. Kind
    ``"gtsam_isam2"``. ``poses`` is the final smoothed trajectory; ``extra["online_poses"]`` holds the
    at-the-time estimate of pose k right after update k (index 0 = the initial pose)."""

    kind = "gtsam_isam2"

    def __init__(self, name: str, cfg: PlanarEstimatorConfig, noise_cfg: PlanarNoiseConfig) -> None:
        super().__init__(name)
        _check_kind(cfg, self.kind, type(self).__name__)
        self.cfg = cfg
        self.noise_cfg = noise_cfg

    def run(self, sequence: PlanarSequence, on_step: StepCallback | None = None) -> EstimatorResult:
        t_start = time.perf_counter()
        models = _Models(self.noise_cfg)
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.cfg.relinearize_threshold)
        isam = gtsam.ISAM2(params)
        x0 = as_pose(sequence.initial_pose, f"{sequence.name}: initial pose")
        n = sequence.num_steps
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        graph.add(gtsam.PriorFactorPose2(X(0), _pose2(x0), noise.gtsam_prior_noise(self.noise_cfg, x0[2])))
        values.insert(X(0), _pose2(x0))
        current = _pose2(x0)
        online = [x0.copy()]
        seen: set[int] = set()
        step_s = np.empty(n)
        for k in range(n):
            t0 = time.perf_counter()
            _add_step(graph, values, sequence, k, current, models, seen)
            try:
                isam.update(graph, values)
            except RuntimeError as err:
                # e.g. gtsam's IndeterminantLinearSystemException: name the step, keep the cause
                raise RuntimeError(f"{sequence.name} step {k}: iSAM2 update failed: {err}") from err
            current = isam.calculateEstimatePose2(X(k + 1))
            graph = gtsam.NonlinearFactorGraph()
            values = gtsam.Values()
            step_s[k] = time.perf_counter() - t0
            online.append(_vec(current))
            if on_step is not None:
                on_step()
        if n == 0:
            isam.update(graph, values)
        estimate = isam.calculateEstimate()
        lm_ids = sorted(seen)
        poses = np.array([_vec(estimate.atPose2(X(i))) for i in range(n + 1)])
        t_marg = time.perf_counter()
        pose_covs, lm_covs = _marginals_into_result(
            isam.marginalCovariance, estimate, n + 1, lm_ids, self.cfg.marginals
        )
        marginals_s = time.perf_counter() - t_marg
        return EstimatorResult(
            name=self.name,
            kind=self.kind,
            stamps_s=np.asarray(sequence.stamps_s, dtype=float),
            poses=poses,
            step_s=step_s,
            runtime_s=time.perf_counter() - t_start,
            pose_covs=pose_covs,
            landmarks=_result_landmarks(estimate, lm_ids),
            landmark_covs=lm_covs,
            step_unit="step",
            extra={
                "online_poses": np.array(online).tolist(),
                "final_error": float(isam.getFactorsUnsafe().error(estimate)),
                "num_landmarks": len(lm_ids),
                "marginals_s": marginals_s,
            },
        )

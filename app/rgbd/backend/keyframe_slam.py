"""Keyframe pose-graph SLAM on top of the direct VO: odometry graph + loop closures + optimisation.

For the RGB-D pipeline's estimators ``pose_graph_gn`` / ``pose_graph_gtsam_lm`` / ``pose_graph_isam2``
(loop closure none / manual / auto)::

    est = DirectVO(cfg); est.run(sequence); vo_result = est.last_vo   # app.rgbd.frontend.tracker.VOResult
    align_fn = make_sequence_aligner(sequence.read_frame, sequence.K, vo_alignment_config)
    res = run_keyframe_slam(vo_result, align_fn, KeyframeSLAMConfig(...))
    res.frame_T_w_c      # (N,4,4) every frame, re-anchored on its optimised keyframe
    res.keyframe_T_w_c   # (K,4,4) optimised keyframes
    res.metrics()        # keyframes, closures found/accepted/rejected, PGO errors, runtime

Keyframes are processed in order (as online): odometry edge, new pose predicted from the current
estimate; in ``auto`` mode candidates are searched and verified against the CURRENT estimate, and
each accepted closure is optimised in at once (iSAM2 update, or a batch re-solve of the graph so far
for Gauss-Newton / LM). ``manual`` closures are verified at the end of the trajectory. A final batch
optimisation (or iSAM2 settling) gives the result.
"""
from __future__ import annotations

import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import Field

from app.core.config import StrictModel
from app.rgbd.backend import loop_closure as lc
from app.rgbd.backend.graph import PoseEdge, error_of, robust_settings
from app.rgbd.backend.gtsam_solver import IncrementalPoseGraph
from app.rgbd.backend.optimise import (KeyframeConstraint, PGOConfig, PGOResult, keyframe_marginals,
                                       keyframe_pose_graph, optimise_keyframe_graph)
from factors.se3 import inv_se3


# a VO pose farther than this from the origin has diverged (the constant-velocity prior of a lost
# tracker runs away); such keyframes and everything after them are left out of the graph
MAX_ABS_POSITION_M = 1e4


class KeyframeSLAMConfig(StrictModel):
    pgo: PGOConfig = Field(default_factory=PGOConfig)
    loop_closure: lc.LoopClosureConfig = Field(default_factory=lc.LoopClosureConfig)
    # information of an odometry edge whose alignment failed (VO used its motion prior): weak, so
    # the graph stays connected; variance per axis in m^2 / rad^2
    lost_edge_var: float = Field(1.0, gt=0.0, description="Variance per axis [m^2 / rad^2] of a lost odometry edge.")
    odometry_measurement: Literal["alignment", "keyframe_poses"] = Field(
        "keyframe_poses", description="Measurement of a successful odometry edge: 'alignment' = the keyframe's "
        "own alignment against its predecessor; 'keyframe_poses' = the VO's relative keyframe pose, which the "
        "windowed refinement (tracking.window_keyframes) re-estimated from that alignment and the alignments "
        "against earlier keyframes. Either way the edge keeps the information of the one odometry alignment: "
        "the window's alignments re-use the keyframe's image, their errors are correlated with it, and counting "
        "them as extra edges made the 7-Scenes keyframe NEES 125 -> 478. Without a window both are the same.")


@dataclass
class KeyframeSLAMResult:
    keyframe_T_w_c_initial: np.ndarray  # (K,4,4) from the VO
    keyframe_T_w_c: np.ndarray  # (K,4,4) optimised
    frame_T_w_c: np.ndarray  # (N,4,4) all frames, re-anchored on their keyframe
    constraints: list[KeyframeConstraint]
    loops: list[lc.LoopConstraint]
    loop_stats: lc.LoopClosureStats
    pgo: PGOResult
    runtime_s: float
    optimisations: int = 0  # solves / iSAM2 updates triggered by accepted closures
    error_at_vo: float = float("nan")  # final graph's error (no kernel) at the VO keyframe poses
    error_at_result: float = float("nan")  # ... and at the optimised poses
    extra: dict[str, Any] = field(default_factory=dict)
    # (K', 6, 6) marginals of the keyframes in the graph at the result (left, [v; w]); pgo.marginals only
    keyframe_covariances: np.ndarray | None = None

    def metrics(self) -> dict[str, Any]:
        return {"keyframes": int(len(self.keyframe_T_w_c)),
                "loop_closures": {k: v for k, v in self.loop_stats.as_dict().items() if k != "records"},
                "pgo": self.pgo.metrics(), "closure_optimisations": self.optimisations,
                "backend_runtime_s": self.runtime_s, "graph_error_at_vo": self.error_at_vo,
                "graph_error_at_result": self.error_at_result, **self.extra}


def odometry_from_vo(vo: Any, lost_edge_var: float = 1.0, measurement: str = "alignment"):
    """(keyframe poses (K,4,4), odometry constraints, per-keyframe odometry information list with
    entry k for edge (k-1, k), None for k = 0) from a VOResult (keyframes + KeyframeEdge list).
    ``measurement`` (KeyframeSLAMConfig.odometry_measurement): 'keyframe_poses' takes a successful edge's
    relative pose from the VO's keyframe poses (the windowed refinement's), 'alignment' from the edge."""
    index = {kf.id: n for n, kf in enumerate(vo.keyframes)}
    poses = np.stack([np.asarray(kf.T_w_c, dtype=float) for kf in vo.keyframes])
    infos: list[np.ndarray | None] = [None] * len(poses)
    cons = []
    for e in vo.edges:
        i, j = index[e.from_kf], index[e.to_kf]
        info = np.asarray(e.information, dtype=float)
        good = e.success and np.linalg.eigvalsh(info)[0] > lc.MIN_INFO_EIG
        if not good:
            info = np.eye(6) / lost_edge_var
        T_i_j = inv_se3(poses[i]) @ poses[j] if good and measurement == "keyframe_poses" else inv_se3(e.T_to_from)
        cons.append(KeyframeConstraint(i, j, T_i_j, info, "odometry"))
        if j == i + 1:
            infos[j] = info
    return poses, cons, infos


def make_sequence_aligner(read_frame: Callable[[int], tuple[float, np.ndarray, np.ndarray]],
                          K: np.ndarray, alignment_config: Any = None, levels: int | None = None,
                          cache_size: int = 32, first_level: int = 0) -> lc.AlignFn:
    """Alignment callable for loop closure over keyframes with a ``frame_index`` (the tracker's
    Keyframe): builds (and caches, LRU) the pyramids of the frames ``read_frame(i) -> (stamp,
    gray, depth_m)`` and calls :func:`app.rgbd.frontend.alignment.align`. ``first_level > 0``: ``read_frame``
    returns pyramid level ``first_level`` of the frame (e.g. ``RgbdFrames.read_frame_at_level``, the images the
    tracker aligned) and ``K`` stays the full-resolution intrinsics; at most the alignment's finest level."""
    from app.rgbd.frontend.alignment import DirectAlignmentConfig, align
    from app.rgbd.frontend.pyramid import build_pyramid

    cfg = alignment_config or DirectAlignmentConfig()
    n_levels = levels or cfg.levels
    if not 0 <= first_level <= cfg.finest_level:
        raise ValueError(f"first_level {first_level} must be in [0, finest_level={cfg.finest_level}]")
    cache: OrderedDict[int, Any] = OrderedDict()

    def pyramid(frame_index: int):
        if frame_index in cache:
            cache.move_to_end(frame_index)
            return cache[frame_index]
        _, gray, depth = read_frame(frame_index)
        pyr = build_pyramid(gray, depth, K, n_levels, first_level=first_level)
        cache[frame_index] = pyr
        if len(cache) > cache_size:
            cache.popitem(last=False)
        return pyr

    def align_fn(ref_kf, tgt_kf, T_init):
        return align(pyramid(ref_kf.frame_index), pyramid(tgt_kf.frame_index), cfg, T_init)

    return align_fn


def reanchor_frames(frame_T_w_c: np.ndarray, frame_kf_index: np.ndarray, kf_old: np.ndarray,
                    kf_new: np.ndarray) -> np.ndarray:
    """Move every frame with its keyframe: ``T_new = T_kf_new T_kf_old^-1 T_old``. ``frame_kf_index``
    (keyframe list index per frame, -1 = none) falls back to the latest keyframe at or before it."""
    n = len(frame_T_w_c)
    idx = np.asarray(frame_kf_index, dtype=np.int64).copy()
    last = 0
    for f in range(n):
        if idx[f] < 0:
            idx[f] = last
        last = idx[f]
    corr = kf_new @ inv_se3(kf_old)  # (K,4,4)
    return corr[idx] @ frame_T_w_c


def _graph_error(poses: np.ndarray, constraints: list[KeyframeConstraint]) -> float:
    """Between-factor error 1/2 sum r^T Omega r of the keyframe graph at ``poses`` (no kernel)."""
    return float(error_of(keyframe_pose_graph(poses, constraints), poses))


def run_keyframe_slam(vo: Any, align_fn: lc.AlignFn | None, cfg: KeyframeSLAMConfig | None = None
                      ) -> KeyframeSLAMResult:
    """Pose-graph SLAM over the VO's keyframes (see the module docstring)."""
    cfg = cfg or KeyframeSLAMConfig()
    lcfg = cfg.loop_closure
    if lcfg.mode != "none" and align_fn is None:
        raise ValueError("loop closure needs an alignment callable")
    t0 = time.perf_counter()
    kf_init, odo, infos = odometry_from_vo(vo, cfg.lost_edge_var, cfg.odometry_measurement)
    # the frontend's model-error covariance (tracking.model_error), already in the odometry edges: closure
    # alignments get it too
    Q = getattr(vo, "model_error_cov", None)
    # a diverged VO leaves non-finite poses: the graph is built over the finite prefix only, later
    # keyframes (and their frames) keep the VO's poses (the pipeline drops non-finite ones)
    finite = np.isfinite(kf_init).all(axis=(1, 2)) & (
        np.abs(kf_init[:, :3, 3]).max(axis=1) < MAX_ABS_POSITION_M)
    n_kf = int(np.argmin(finite)) if not finite.all() else len(kf_init)
    odo = [c for c in odo if c.i < n_kf and c.j < n_kf and np.isfinite(c.T_i_j).all()
           and np.isfinite(c.information).all()]
    infos = [x if (x is None or np.isfinite(x).all()) else None for x in infos]
    by_target: dict[int, list[KeyframeConstraint]] = {}
    for c in odo:
        by_target.setdefault(max(c.i, c.j), []).append(c)
    want_marginals = cfg.pgo.marginals
    # every solve without marginals (intermediate closure solves would pay for them each time); the
    # marginals are computed once, at the result, for every solver alike (below)
    cfg = cfg.model_copy(update={"pgo": cfg.pgo.model_copy(update={"marginals": False})})
    isam2 = cfg.pgo.solver == "gtsam-isam2"
    inc = IncrementalPoseGraph(cfg.pgo.isam2.model_copy(update=robust_settings(cfg.pgo))) if isam2 else None
    est = kf_init.copy()
    constraints: list[KeyframeConstraint] = []
    loops: list[lc.LoopConstraint] = []
    stats = lc.LoopClosureStats()
    optimisations = 0
    processed = 0  # keyframes 0..processed-1 are in the graph so far

    def as_edges(cs):
        return [PoseEdge(c.i, c.j, c.T_i_j, c.information, c.kind) for c in cs]

    def add_loop(c: lc.LoopConstraint) -> None:
        nonlocal optimisations
        kc = KeyframeConstraint(c.i, c.j, c.T_i_j, c.information, "loop")
        constraints.append(kc)
        loops.append(c)
        optimisations += 1
        if inc is not None:
            inc.add({}, as_edges([kc]))
            cur = inc.estimate()
            for k, T in cur.items():
                est[k] = T
        else:
            # the whole graph so far (in manual mode: every keyframe, so none is left behind at its
            # VO pose while its neighbours move)
            m = processed
            sub = [x for x in constraints if x.i < m and x.j < m]
            r = optimise_keyframe_graph(est[:m], sub, cfg.pgo)
            est[:m] = np.stack([r.poses[k] for k in range(m)])

    for j in range(n_kf):
        processed = j + 1
        new = by_target.get(j, [])
        constraints.extend(new)
        pred = [c for c in new if c.j == j and c.i < j]
        if pred:  # predict from the current estimate of the predecessor (keeps closures' corrections)
            est[j] = est[pred[0].i] @ pred[0].T_i_j
        if inc is not None:
            inc.add({j: est[j]}, as_edges(new), prior_id=0 if j == 0 else None,
                    prior_pose=est[0] if j == 0 else None)
        if lcfg.mode == "auto":
            for i in lc.find_candidates(est[: j + 1], j, lcfg):
                c, rec = lc.verify(i, j, vo.keyframes, est, infos, align_fn, lcfg, model_error_cov=Q)
                lc.record(stats, rec)
                if c is not None:
                    add_loop(c)
    if lcfg.mode == "manual":
        for i, j in lc.manual_pairs(vo.keyframes, lcfg):
            c, rec = lc.verify(i, j, vo.keyframes, est, infos, align_fn, lcfg, tests=lcfg.verify_manual,
                               model_error_cov=Q)
            lc.record(stats, rec)
            if c is not None:
                add_loop(c)
    if inc is not None:
        t_set = time.perf_counter()
        inc.settle(cfg.pgo.isam2.final_updates)
        cur = inc.estimate()
        final = kf_init.copy()
        final[:n_kf] = np.stack([cur[k] for k in range(n_kf)])
        # errors of the same graph, evaluated the same way as for the batch solvers
        pgo = PGOResult("gtsam-isam2", {k: final[k] for k in range(n_kf)},
                        _graph_error(kf_init[:n_kf], constraints), _graph_error(final[:n_kf], constraints),
                        inc.updates, time.perf_counter() - t_set)
    else:
        pgo = optimise_keyframe_graph(est[:n_kf], constraints, cfg.pgo)
        final = kf_init.copy()
        final[:n_kf] = np.stack([pgo.poses[k] for k in range(n_kf)])
    index = {kf.id: n for n, kf in enumerate(vo.keyframes)}
    frame_kf = np.array([index.get(int(k), -1) for k in vo.frame_kf])
    frames = reanchor_frames(np.asarray(vo.T_w_c, dtype=float), frame_kf, kf_init, final)
    for n, kf in enumerate(vo.keyframes):  # a keyframe's own frame IS the keyframe
        if 0 <= kf.frame_index < len(frames):
            frames[kf.frame_index] = final[n]
    res = KeyframeSLAMResult(kf_init, final, frames, constraints, loops, stats, pgo,
                             time.perf_counter() - t0, optimisations)
    # the final graph's error at the VO poses: the same starting point for every solver (pgo's own
    # initial_error is that of its last solve, which starts after the closures were optimised in)
    res.error_at_vo = _graph_error(kf_init[:n_kf], constraints)
    # and at the result, without a robust kernel: comparable between solvers whatever their kernel
    res.error_at_result = _graph_error(final[:n_kf], constraints)
    if want_marginals and n_kf:
        res.keyframe_covariances = keyframe_marginals(final[:n_kf], constraints)
    if n_kf < len(kf_init):
        res.extra["keyframes_in_graph"] = n_kf
        res.extra["non_finite_vo_keyframes"] = int(len(kf_init) - n_kf)
    return res

"""RGB-D keyframe pose-graph SLAM estimators: direct VO (helper-3's DirectVO) + our back end.

Kinds ``pose_graph_gn`` (our Gauss-Newton), ``pose_graph_gtsam_lm`` (GTSAM LM), ``pose_graph_isam2``
(GTSAM iSAM2, one update per keyframe / accepted closure); loop closure ``none | manual | auto``
(:class:`app.rgbd.backend.loop_closure.LoopClosureConfig`).

To plug into the RGB-D family (owners of app/rgbd/config.py and app/rgbd/pipeline.py):
``RgbdEstimatorConfig = Annotated[DirectVOEstimatorConfig | Open3DOdometryConfig |
PoseGraphEstimatorConfig, Field(discriminator="kind")]`` and in ``make_rgbd_estimator``:
``if isinstance(est_cfg, PoseGraphEstimatorConfig): return PoseGraphSLAM(est_cfg.model_copy(update=
{"keyframes": kf}))``. The TSDF map of an estimator's result: :func:`export_result_map`.

One VO run is shared (``vo_cache``, a dict owned by the caller for one sequence) between estimators
whose frontend settings (alignment, tracking, resolved keyframe policy, start pose) are identical --
the pose-graph variants, and the plain ``direct_vo`` estimator (:func:`register_vo`) -- so GN, GTSAM LM
and iSAM2 optimise the same graph and the VO is paid once.
"""
from __future__ import annotations

import hashlib
import json
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from app.rgbd.backend.keyframe_slam import (
    KeyframeSLAMConfig,
    make_sequence_aligner,
    run_keyframe_slam,
)
from app.rgbd.backend.loop_closure import LoopClosureConfig
from app.rgbd.backend.optimise import PGOConfig
from app.rgbd.backend.tsdf import TSDFMapConfig
from app.core.config import StrictModel
from app.core.errors import ConfigError
from app.core.estimator import Estimator, EstimatorResult, StepCallback
from app.rgbd.frontend.keyframe_policy import KeyframePolicyConfig
from app.rgbd.frontend.alignment import DirectAlignmentConfig
from app.rgbd.frontend.tracker import DirectVO, TrackingConfig

_SOLVER = {"pose_graph_gn": "gauss-newton", "pose_graph_gtsam_lm": "gtsam-lm",
           "pose_graph_isam2": "gtsam-isam2"}


class PoseGraphEstimatorConfig(StrictModel):
    kind: Literal["pose_graph_gn", "pose_graph_gtsam_lm", "pose_graph_isam2"] = Field(
        "pose_graph_gn", description="Selects this section (keyframe pose-graph SLAM on the direct VO) and its "
        "solver: 'pose_graph_gn' = our Gauss-Newton, 'pose_graph_gtsam_lm' = GTSAM Levenberg-Marquardt, "
        "'pose_graph_isam2' = GTSAM iSAM2 (one update per keyframe / accepted closure).")
    name: str = Field(
        "pose_graph_gn", description="The estimator's key in metrics.json and its trajectory file name "
        "(trajectories/<name>.tum); unique per experiment.")
    alignment: DirectAlignmentConfig = Field(
        default_factory=DirectAlignmentConfig, description="Direct RGB-D alignment of the VO frontend "
        "(each frame against its reference).")
    tracking: TrackingConfig = Field(
        default_factory=TrackingConfig, description="VO tracking: keyframe or frame-to-frame mode, motion "
        "prior, overlap limits.")
    keyframes: KeyframePolicyConfig | None = Field(None, description="null = the experiment's keyframes.")
    loop_closure: LoopClosureConfig = Field(
        default_factory=LoopClosureConfig, description="Loop-closure edges between keyframes: none, manual "
        "pairs or automatic search with verification.")
    loop_alignment: DirectAlignmentConfig | None = Field(
        None, description="Alignment settings for closure candidates (null = `alignment`).")
    pgo: PGOConfig = Field(default_factory=PGOConfig, description="`solver` is set from `kind`.")
    lost_edge_var: float = Field(
        1.0, description="Variance per axis [m^2 / rad^2] of an odometry edge whose alignment failed (or whose "
        "information is singular): weak, so the graph stays connected.")
    export_map: bool = Field(False, description="Fuse this estimator's keyframes into a TSDF map (mesh + "
                             "cloud PLY, top-view PNG in the report).")
    map: TSDFMapConfig = Field(default_factory=TSDFMapConfig, description="TSDF settings of the map export.")


def frontend_key(cfg: Any, T_w_c0: np.ndarray | None = None) -> str:
    """Hash of what determines a DirectVO run on a given sequence: alignment, tracking, keyframe
    policy (resolved: call on the config the estimator was built with) and the start pose."""
    from app.rgbd.frontend.tracker import TrackingConfig

    tracking = getattr(cfg, "tracking", None) or TrackingConfig()
    kf = cfg.keyframes.model_dump(mode="json") if cfg.keyframes is not None else None
    blob = json.dumps({"alignment": cfg.alignment.model_dump(mode="json"),
                       "tracking": tracking.model_dump(mode="json"), "keyframes": kf}, sort_keys=True)
    h = hashlib.sha256(blob.encode())
    if T_w_c0 is not None:
        h.update(np.ascontiguousarray(T_w_c0, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def _closure_key(cfg: PoseGraphEstimatorConfig) -> str:
    """Hash of the closure settings and robust kernel: estimators that differ only in the solver
    (kind) build the same graph."""
    p = cfg.pgo
    blob = json.dumps({"loop_closure": cfg.loop_closure.model_dump(mode="json"),
                       "loop_alignment": cfg.loop_alignment.model_dump(mode="json") if cfg.loop_alignment else None,
                       "robust": [p.robust_kernel, p.robust_threshold, p.robust_on],
                       "lost_edge_var": cfg.lost_edge_var}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class CachedVO:
    result: EstimatorResult  # the VO's own EstimatorResult (a private copy)
    vo: Any  # helper-3's VOResult
    runtime_s: float  # VO tracking time (JIT warm-up excluded)
    owner: str  # name of the estimator that ran it


def register_vo(vo_cache: dict | None, estimator: Any, result: EstimatorResult,
                T_w_c0: np.ndarray | None = None) -> None:
    """Offer a finished plain DirectVO run (the ``direct_vo`` estimator's) to later pose-graph estimators
    with the same frontend settings; other estimators are ignored. Call before anything modifies
    ``result``."""
    if vo_cache is None or type(estimator) is not DirectVO or estimator.last_vo is None:
        return
    key = frontend_key(estimator.cfg, T_w_c0)
    if key not in vo_cache:
        vo_cache[key] = CachedVO(replace(result, extra=dict(result.extra)), estimator.last_vo,
                                 result.runtime_s, result.name)


class PoseGraphSLAM(Estimator):
    kind = "pose_graph"

    def __init__(self, cfg: PoseGraphEstimatorConfig, K: np.ndarray | None = None) -> None:
        super().__init__(cfg.name)
        self.cfg = cfg
        self.vo = DirectVO(cfg, K)
        self.last_slam = None

    def run(self, sequence: Any, on_step: StepCallback | None = None,
            T_w_c0: np.ndarray | None = None, vo_cache: dict | None = None) -> EstimatorResult:
        """VO (or the cached run of an estimator with the same frontend settings), then the back end.
        ``runtime_s`` = VO tracking time + back-end time, also when the VO was shared."""
        key = frontend_key(self.cfg, T_w_c0)
        cached = vo_cache.get(key) if vo_cache is not None else None
        if cached is None:
            vo_res = self.vo.run(sequence, on_step=on_step, T_w_c0=T_w_c0)
            cached = CachedVO(replace(vo_res, extra=dict(vo_res.extra)), self.vo.last_vo, vo_res.runtime_s,
                              self.name)
            if vo_cache is not None:
                vo_cache[key] = cached
            shared_from = None
        else:
            self.vo.last_vo = cached.vo
            shared_from = cached.owner
        vo_res, vo, t_vo = cached.result, cached.vo, cached.runtime_s
        lcfg = self.cfg.loop_closure
        align_fn = None
        if lcfg.mode != "none":
            if not hasattr(sequence, "read_frame"):
                raise ConfigError(f"estimator {self.name}: loop closure needs a sequence with "
                                  "random access (read_frame), e.g. a TumSequence")
            align_fn = make_sequence_aligner(sequence.read_frame, np.asarray(sequence.K, float),
                                             self.cfg.loop_alignment or self.cfg.alignment)
        pgo = self.cfg.pgo.model_copy(update={"solver": _SOLVER[self.cfg.kind]})
        t_be = time.perf_counter()
        slam = run_keyframe_slam(vo, align_fn, KeyframeSLAMConfig(
            pgo=pgo, loop_closure=lcfg, lost_edge_var=self.cfg.lost_edge_var))
        t_be = time.perf_counter() - t_be
        self.last_slam = slam
        extra = dict(vo_res.extra)
        extra.update(slam.metrics())
        extra.update(vo_runtime_s=t_vo, backend_runtime_s=t_be, vo_shared_from=shared_from,
                     vo_frontend_key=key, loop_closure_mode=lcfg.mode, closure_key=_closure_key(self.cfg),
                     graph_initial_error=slam.error_at_vo, graph_final_error=slam.error_at_result,
                     loop_records=slam.loop_stats.records)
        pose_covs = None
        if slam.keyframe_covariances is not None:  # pgo.marginals: keyframe frames only, NaN elsewhere
            pose_covs = np.full((len(vo_res.stamps_s), 6, 6), np.nan)
            for kf, cov in zip(vo.keyframes, slam.keyframe_covariances):
                if 0 <= kf.frame_index < len(pose_covs):
                    pose_covs[kf.frame_index] = cov
        return EstimatorResult(
            name=self.name, kind=self.cfg.kind, stamps_s=vo_res.stamps_s, poses=slam.frame_T_w_c,
            step_s=vo_res.step_s, runtime_s=t_vo + t_be, pose_covs=pose_covs, step_unit="frame", extra=extra)


def export_result_map(sequence: Any, estimator: PoseGraphSLAM, out_dir, cfg=None, name: str = "map"):
    """TSDF map (mesh, cloud, top view) of the last run's keyframes at their optimised poses."""
    from app.rgbd.backend.tsdf import MapFrame, build_and_export

    slam, vo = estimator.last_slam, estimator.vo.last_vo
    if slam is None:
        raise RuntimeError("run the estimator first")
    K = np.asarray(sequence.K, float)
    frames = (MapFrame(sequence.read_rgb(kf.frame_index), sequence.read_depth(kf.frame_index), K, T)
              for kf, T in zip(vo.keyframes, slam.keyframe_T_w_c))
    return build_and_export(frames, out_dir, cfg, name)


def export_map_to_run(sequence: Any, estimator: PoseGraphSLAM, run_dir: Path, cfg: PoseGraphEstimatorConfig
                      ) -> dict[str, Any]:
    """Export the estimator's map into ``run_dir/map/`` (files ``<name>_mesh.ply``, ``_cloud.ply``,
    ``_top.png``); returns the figures for metrics.json (paths relative to ``run_dir``)."""
    t0 = time.perf_counter()
    out = export_result_map(sequence, estimator, Path(run_dir) / "map", cfg.map, cfg.name)
    d = out.as_dict()
    for k in ("mesh_ply", "cloud_ply", "top_view_png"):
        d[k] = str(Path(d[k]).resolve().relative_to(Path(run_dir).resolve()))
    d["export_s"] = time.perf_counter() - t0
    return d


def _agree(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), abs(b), 1e-12)


def _accepted_pairs(m: dict[str, Any]) -> list[tuple[int, int]]:
    return sorted((r["i"], r["j"]) for r in m.get("loop_records", []) if r.get("accepted"))


def pose_graph_notes(estimators: dict[str, dict[str, Any]]) -> list[str]:
    """Report notes: per pose-graph estimator the keyframes, closures, graph errors and the VO / back-end
    split; and the relative final-error gap between solvers on the same frontend and closure mode."""
    notes = []
    groups: dict[tuple, list[str]] = {}
    for name, m in estimators.items():
        if not str(m.get("kind", "")).startswith("pose_graph"):
            continue
        lc = m.get("loop_closures", {})
        ate_v = m.get("ate_rmse_m")
        shared = f" (shared with {m['vo_shared_from']})" if m.get("vo_shared_from") else ""
        notes.append(
            f"{name}: {m.get('keyframes')} keyframes, closures ({m.get('loop_closure_mode')}) found "
            f"{lc.get('found', 0)} / accepted {lc.get('accepted', 0)} / rejected {lc.get('rejected', 0)} "
            f"{lc.get('rejected_by', {}) or ''}; graph error {m.get('graph_initial_error', float('nan')):.6g} -> "
            f"{m.get('graph_final_error', float('nan')):.6g}; VO {m.get('vo_runtime_s', 0.0):.2f} s{shared}"
            f" + back end {m.get('backend_runtime_s', 0.0):.3f} s; ATE "
            + (f"{100 * ate_v:.2f} cm" if ate_v is not None else "n/a"))
        groups.setdefault((m.get("vo_frontend_key"), m.get("closure_key"), m.get("loop_closure_mode")),
                          []).append(name)
    for (_, _, mode), names in groups.items():
        if len(names) < 2:
            continue
        ref = names[0]
        for other in names[1:]:
            a, b = estimators[ref], estimators[other]
            same = _accepted_pairs(a) == _accepted_pairs(b)
            notes.append(
                f"solvers on one VO graph ({mode} closure): final error {ref} {a['graph_final_error']:.10g} vs {other} "
                f"{b['graph_final_error']:.10g}, relative gap {_agree(a['graph_final_error'], b['graph_final_error']):.2e}"
                + ("" if same else " (different accepted closures: not the same graph)"))
    return notes

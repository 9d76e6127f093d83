"""RGB-D keyframe pose-graph SLAM estimators: the direct VO frontend + our pose-graph back end.

Kinds ``pose_graph_gn`` (our Gauss-Newton), ``pose_graph_gtsam_lm`` (GTSAM LM), ``pose_graph_isam2``
(GTSAM iSAM2, one update per keyframe / accepted closure); loop closure ``none | manual | auto``
(:class:`app.rgbd.backend.loop_closure.LoopClosureConfig`). The TSDF map of an estimator's result:
:func:`export_result_map`.

Per frame (``step``) an estimator runs its own frame-to-keyframe tracking step (the direct VO's), so
its ``step_s`` is its own tracking time and ``fps`` is end to end. The back end -- odometry graph,
loop-closure search and verification, optimisation, marginals -- runs once in ``finish`` (its time is
``finish_s``). Estimators that differ only in the solver therefore track the same frames with the same
settings; the VO is deterministic, and ``odometry_graph_key`` (a hash of the keyframes and odometry
edges) lets the report check that they optimised the same graph instead of assuming it.

The `pgo` section of each kind holds only what that solver uses: the robust kernel (``pgo.robust_*``,
for every solver), ``pgo.marginals`` and the settings section of the kind's solver
(``gauss_newton`` | ``gtsam_lm`` | ``isam2``, without the solver sections' own ``robust_*`` keys, which
``pgo.robust_*`` replaces). The solver itself is the ``kind``; there is no ``pgo.solver`` key.
"""
from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, Field, create_model, model_validator

from app.rgbd.backend.gauss_newton import GaussNewtonConfig
from app.rgbd.backend.gtsam_solver import GtsamLMConfig, Isam2Config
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
from app.core.estimator import Estimator, EstimatorResult
from app.rgbd.frontend.keyframe_policy import KeyframePolicyConfig
from app.rgbd.frontend.alignment import DirectAlignmentConfig
from app.rgbd.frontend.tracker import DirectVO, TrackingConfig

# the solver of each pose-graph kind, and the PGOConfig section holding its settings
_SOLVER = {"pose_graph_gn": "gauss-newton", "pose_graph_gtsam_lm": "gtsam-lm",
           "pose_graph_isam2": "gtsam-isam2"}
_SECTION = {"pose_graph_gn": "gauss_newton", "pose_graph_gtsam_lm": "gtsam_lm", "pose_graph_isam2": "isam2"}
_BACKEND_SECTION = {"gauss_newton": GaussNewtonConfig, "gtsam_lm": GtsamLMConfig, "isam2": Isam2Config}
# keys of the solver sections that pgo.robust_* replaces (not accepted inside a pose-graph estimator)
_NESTED_ROBUST_KEYS = ("robust_kernel", "robust_threshold", "robust_on")
# PGOConfig keys that apply to every solver
_COMMON_PGO_KEYS = ("robust_kernel", "robust_threshold", "robust_on", "marginals")


def _fields_of(model: type[BaseModel], keep) -> dict[str, Any]:
    return {n: (f.annotation, f) for n, f in model.model_fields.items() if keep(n)}


def _solver_section(model: type[BaseModel], name: str) -> type[StrictModel]:
    """``model``'s keys without the nested ``robust_*`` ones (pgo.robust_* is the one robust setting)."""
    return create_model(name, __base__=StrictModel, __doc__=f"{model.__name__} without the robust_* keys "
                        "(set by pgo.robust_*).",
                        **_fields_of(model, lambda n: n not in _NESTED_ROBUST_KEYS))


GaussNewtonSection = _solver_section(GaussNewtonConfig, "GaussNewtonSection")
GtsamLMSection = _solver_section(GtsamLMConfig, "GtsamLMSection")
Isam2Section = _solver_section(Isam2Config, "Isam2Section")
class _RejectReplacedKeys(StrictModel):
    """Says why ``pgo.solver`` and a solver section's ``robust_*`` are not keys here (instead of the
    generic unknown-key message)."""

    @model_validator(mode="before")
    @classmethod
    def _replaced(cls, data: Any) -> Any:
        if isinstance(data, dict):
            if "solver" in data:
                raise ValueError("'solver' is not a key of a pose-graph estimator's pgo: the estimator's kind "
                                 "(pose_graph_gn | pose_graph_gtsam_lm | pose_graph_isam2) is its solver")
            for section in _SECTION.values():
                nested = data.get(section)
                if isinstance(nested, dict) and any(k in nested for k in _NESTED_ROBUST_KEYS):
                    raise ValueError(f"{section}.robust_* are not keys here: pgo.robust_kernel, "
                                     "pgo.robust_threshold and pgo.robust_on apply to every solver")
        return data


_PGOCommon = create_model("PoseGraphPGOCommon", __base__=_RejectReplacedKeys,
                          **_fields_of(PGOConfig, lambda n: n in _COMMON_PGO_KEYS))


class GaussNewtonPGO(_PGOCommon):
    """Back-end settings of ``pose_graph_gn``."""

    gauss_newton: GaussNewtonSection = Field(default_factory=GaussNewtonSection,
                                             description="Settings of our Gauss-Newton solver.")


class GtsamLMPGO(_PGOCommon):
    """Back-end settings of ``pose_graph_gtsam_lm``."""

    gtsam_lm: GtsamLMSection = Field(default_factory=GtsamLMSection,
                                     description="Settings of GTSAM's Levenberg-Marquardt solver.")


class Isam2PGO(_PGOCommon):
    """Back-end settings of ``pose_graph_isam2``."""

    isam2: Isam2Section = Field(default_factory=Isam2Section, description="Settings of GTSAM's iSAM2.")


def _vignetting_corrected(read: Any, K: np.ndarray, level: int, vcfg: Any) -> Any:
    """``read`` whose grey image is divided by the vignetting gain, as the tracker divides its own
    (``tracking.vignetting``): loop-closure alignments then see the images the odometry aligned."""
    from app.rgbd.frontend.tracker import _to_gray
    from app.rgbd.frontend.vignetting import correct_gray, gain_image

    gains: dict[tuple[int, ...], np.ndarray] = {}

    def corrected(i: int):
        stamp, img, depth = read(i)
        gray = _to_gray(img)
        if gray.shape not in gains:
            gains[gray.shape] = gain_image(gray.shape, K, level, vcfg)
        return stamp, correct_gray(gray, gains[gray.shape]), depth

    return corrected


class PoseGraphEstimatorConfig(StrictModel):
    """Keyframe pose-graph SLAM on the direct VO; the subclasses fix the solver (``kind``) and the
    matching `pgo` section."""

    kind: str = Field(description="The pose-graph kind (set by each subclass).")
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
    lost_edge_var: float = Field(
        1.0, gt=0.0, description="Variance per axis [m^2 / rad^2] of an odometry edge whose alignment failed (or whose "
        "information is singular): weak, so the graph stays connected.")
    odometry_measurement: Literal["alignment", "keyframe_poses"] = Field(
        "keyframe_poses", description=KeyframeSLAMConfig.model_fields["odometry_measurement"].description)
    export_map: bool = Field(False, description="Fuse this estimator's keyframes into a TSDF map (mesh + "
                             "cloud PLY, top-view PNG in the report).")
    map: TSDFMapConfig = Field(default_factory=TSDFMapConfig, description="TSDF settings of the map export.")
    pgo: _PGOCommon = Field(default_factory=_PGOCommon, description="Back end (set by each subclass).")

    def pgo_config(self) -> PGOConfig:
        """The back end's PGOConfig: the solver of ``kind``, the common keys and the kind's section."""
        section = _SECTION[self.kind]
        backend_section = _BACKEND_SECTION[section]
        return PGOConfig(solver=_SOLVER[self.kind],
                         **{k: getattr(self.pgo, k) for k in _COMMON_PGO_KEYS},
                         **{section: backend_section(**getattr(self.pgo, section).model_dump())})


class PoseGraphGNConfig(PoseGraphEstimatorConfig):
    kind: Literal["pose_graph_gn"] = Field(
        "pose_graph_gn", description="Selects this section: keyframe pose-graph SLAM on the direct VO, "
        "optimised by our Gauss-Newton (pose_graph_gtsam_lm: GTSAM Levenberg-Marquardt, pose_graph_isam2: "
        "GTSAM iSAM2, one update per keyframe / accepted closure).")
    pgo: GaussNewtonPGO = Field(default_factory=GaussNewtonPGO, description="Back end: robust kernel, "
                                "marginals, Gauss-Newton settings.")


class PoseGraphLMConfig(PoseGraphEstimatorConfig):
    kind: Literal["pose_graph_gtsam_lm"] = Field(
        "pose_graph_gtsam_lm", description="Selects this section: keyframe pose-graph SLAM on the direct VO, "
        "optimised by GTSAM Levenberg-Marquardt (batch).")
    name: str = Field("pose_graph_gtsam_lm", description=PoseGraphEstimatorConfig.model_fields["name"].description)
    pgo: GtsamLMPGO = Field(default_factory=GtsamLMPGO, description="Back end: robust kernel, marginals, "
                            "GTSAM LM settings.")


class PoseGraphIsam2Config(PoseGraphEstimatorConfig):
    kind: Literal["pose_graph_isam2"] = Field(
        "pose_graph_isam2", description="Selects this section: keyframe pose-graph SLAM on the direct VO, "
        "optimised by GTSAM iSAM2 (one update per keyframe / accepted closure).")
    name: str = Field("pose_graph_isam2", description=PoseGraphEstimatorConfig.model_fields["name"].description)
    pgo: Isam2PGO = Field(default_factory=Isam2PGO, description="Back end: robust kernel, marginals, "
                          "iSAM2 settings.")


POSE_GRAPH_CONFIGS = (PoseGraphGNConfig, PoseGraphLMConfig, PoseGraphIsam2Config)


def frontend_key(cfg: Any, T_w_c0: np.ndarray | None = None) -> str:
    """Hash of what determines a DirectVO run on a given sequence: alignment, tracking, keyframe
    policy (resolved: call on the config the estimator was built with) and the start pose."""
    tracking = getattr(cfg, "tracking", None) or TrackingConfig()
    kf = cfg.keyframes.model_dump(mode="json") if cfg.keyframes is not None else None
    blob = json.dumps({"alignment": cfg.alignment.model_dump(mode="json"),
                       "tracking": tracking.model_dump(mode="json"), "keyframes": kf}, sort_keys=True)
    h = hashlib.sha256(blob.encode())
    if T_w_c0 is not None:
        h.update(np.ascontiguousarray(T_w_c0, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def odometry_graph_key(vo: Any) -> str:
    """Hash of a VO run's keyframes (frame index, pose) and odometry edges (measurement, information):
    equal keys = the back ends start from the same odometry graph."""
    h = hashlib.sha256()
    for kf in vo.keyframes:
        h.update(np.int64(kf.frame_index).tobytes())
        h.update(np.ascontiguousarray(kf.T_w_c, dtype=np.float64).tobytes())
    for e in vo.edges:
        h.update(np.array([e.from_kf, e.to_kf, e.success], dtype=np.int64).tobytes())
        h.update(np.ascontiguousarray(e.T_to_from, dtype=np.float64).tobytes())
        h.update(np.ascontiguousarray(e.information, dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def _closure_key(cfg: PoseGraphEstimatorConfig) -> str:
    """Hash of the closure settings and robust kernel: estimators that differ only in the solver
    (kind) build the same graph."""
    p = cfg.pgo
    blob = json.dumps({"loop_closure": cfg.loop_closure.model_dump(mode="json"),
                       "loop_alignment": cfg.loop_alignment.model_dump(mode="json") if cfg.loop_alignment else None,
                       "robust": [p.robust_kernel, p.robust_threshold, p.robust_on],
                       "lost_edge_var": cfg.lost_edge_var,
                       "odometry_measurement": cfg.odometry_measurement}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


class PoseGraphSLAM(Estimator):
    """Per frame: the direct VO's tracking step (:class:`DirectVO`); in ``finish``: the keyframe graph,
    loop closures and the optimisation (:func:`run_keyframe_slam`).

    What the back end receives is built here, once: ``slam_cfg`` (the kind's solver and settings, loop
    closure, lost-edge variance) and ``loop_alignment``.
    """

    kind = "pose_graph"

    def __init__(self, cfg: PoseGraphEstimatorConfig, K: np.ndarray | None = None,
                 T_w_c0: np.ndarray | None = None) -> None:
        super().__init__(cfg.name)
        self.cfg = cfg
        self.vo = DirectVO(cfg, K, T_w_c0)
        self.slam_cfg = KeyframeSLAMConfig(pgo=cfg.pgo_config(), loop_closure=cfg.loop_closure,
                                           lost_edge_var=cfg.lost_edge_var,
                                           odometry_measurement=cfg.odometry_measurement)
        self.loop_alignment: DirectAlignmentConfig = cfg.loop_alignment or cfg.alignment
        self.last_slam = None
        self._align_fn = None

    def frames(self, sequence: Any):
        return self.vo.frames(sequence)

    def start(self, sequence: Any) -> None:
        self.vo.start(sequence)
        self.last_slam = None
        self._align_fn = None
        if self.slam_cfg.loop_closure.mode != "none":
            if not hasattr(sequence, "read_frame"):
                raise ConfigError(f"estimator {self.name}: loop closure needs a sequence with "
                                  "random access (read_frame), e.g. RgbdFrames")
            # keyframes are re-read by frame index when a closure candidate is aligned (in finish), at the
            # level the tracker decoded (the same images as its alignments) when the sequence can decode there
            level = self.loop_alignment.finest_level if self.vo.tracking.decode_at_finest_level else 0
            if level > 0 and hasattr(sequence, "read_frame_at_level"):
                def read(i: int, _level: int = level):
                    return sequence.read_frame_at_level(i, _level)
            else:
                read, level = sequence.read_frame, 0
            if self.vo.tracking.vignetting.mode != "off":
                read = _vignetting_corrected(read, np.asarray(sequence.K, float), level, self.vo.tracking.vignetting)
            self._align_fn = make_sequence_aligner(read, np.asarray(sequence.K, float), self.loop_alignment,
                                                   first_level=level)

    def step(self, k: int, frame: Any) -> None:
        self.vo.step(k, frame)

    def finish(self) -> EstimatorResult:
        vo_res = self.vo.finish()
        vo = self.vo.last_vo
        slam = self.last_slam = run_keyframe_slam(vo, self._align_fn, self.slam_cfg)
        extra = dict(vo_res.extra)
        extra.update(slam.metrics())
        extra.pop("backend_runtime_s", None)  # the back end is this estimator's finish: finish_s
        lcfg = self.slam_cfg.loop_closure
        extra.update(vo_frontend_key=frontend_key(self.cfg, self.vo.T_w_c0), odometry_graph_key=odometry_graph_key(vo),
                     loop_closure_mode=lcfg.mode, closure_key=_closure_key(self.cfg),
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
            pose_covs=pose_covs, step_unit="frame", extra=extra)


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
    """Report notes: per pose-graph estimator the keyframes, closures, graph errors and the tracking /
    back-end split; and the relative final-error gap between solvers that optimised the same odometry
    graph (equal ``odometry_graph_key``) with the same closure settings."""
    notes = []
    groups: dict[tuple, list[str]] = {}
    for name, m in estimators.items():
        if not str(m.get("kind", "")).startswith("pose_graph"):
            continue
        lc = m.get("loop_closures", {})
        ate_v = m.get("ate_rmse_m")
        notes.append(
            f"{name}: {m.get('keyframes')} keyframes, closures ({m.get('loop_closure_mode')}) found "
            f"{lc.get('found', 0)} / accepted {lc.get('accepted', 0)} / rejected {lc.get('rejected', 0)} "
            f"{lc.get('rejected_by', {}) or ''}; graph error {m.get('graph_initial_error', float('nan')):.6g} -> "
            f"{m.get('graph_final_error', float('nan')):.6g}; tracking {m.get('tracking_s', float('nan')):.2f} s"
            f" + back end {m.get('finish_s', float('nan')):.3f} s; ATE "
            + (f"{100 * ate_v:.2f} cm" if ate_v is not None else "n/a"))
        groups.setdefault((m.get("odometry_graph_key"), m.get("closure_key"), m.get("loop_closure_mode")),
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

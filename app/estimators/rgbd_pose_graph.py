"""RGB-D keyframe pose-graph SLAM estimators: direct VO (helper-3's DirectVO) + our back end.

Kinds ``pose_graph_gn`` (our Gauss-Newton), ``pose_graph_gtsam_lm`` (GTSAM LM), ``pose_graph_isam2``
(GTSAM iSAM2, one update per keyframe / accepted closure); loop closure ``none | manual | auto``
(:class:`app.backend.loop_closure.LoopClosureConfig`).

To plug into the RGB-D family (owners of app/config/rgbd.py and app/pipeline/rgbd.py):
``RgbdEstimatorConfig = Annotated[DirectVOEstimatorConfig | Open3DOdometryConfig |
PoseGraphEstimatorConfig, Field(discriminator="kind")]`` and in ``make_rgbd_estimator``:
``if isinstance(est_cfg, PoseGraphEstimatorConfig): return PoseGraphSLAM(est_cfg.model_copy(update=
{"keyframes": kf}))``. The TSDF map of an estimator's result: :func:`export_result_map`.
"""
from __future__ import annotations

import time
from typing import Any, Literal

import numpy as np
from pydantic import Field

from app.backend.keyframe_slam import KeyframeSLAMConfig, make_sequence_aligner, run_keyframe_slam
from app.backend.loop_closure import LoopClosureConfig
from app.backend.optimise import PGOConfig
from app.config.base import StrictModel
from app.errors import ConfigError
from app.estimators.base import Estimator, EstimatorResult, StepCallback
from app.estimators.keyframe_policy import KeyframePolicyConfig
from app.frontend.direct_alignment import DirectAlignmentConfig
from app.frontend.vo import DirectVO, TrackingConfig

_SOLVER = {"pose_graph_gn": "gauss-newton", "pose_graph_gtsam_lm": "gtsam-lm",
           "pose_graph_isam2": "gtsam-isam2"}


class PoseGraphEstimatorConfig(StrictModel):
    kind: Literal["pose_graph_gn", "pose_graph_gtsam_lm", "pose_graph_isam2"] = "pose_graph_gn"
    name: str = "pose_graph_gn"
    alignment: DirectAlignmentConfig = Field(default_factory=DirectAlignmentConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    keyframes: KeyframePolicyConfig | None = Field(None, description="null = the experiment's keyframes.")
    loop_closure: LoopClosureConfig = Field(default_factory=LoopClosureConfig)
    loop_alignment: DirectAlignmentConfig | None = Field(
        None, description="Alignment settings for closure candidates (null = `alignment`).")
    pgo: PGOConfig = Field(default_factory=PGOConfig, description="`solver` is set from `kind`.")
    lost_edge_var: float = 1.0  # m^2 / rad^2 per axis for odometry edges of failed alignments


class PoseGraphSLAM(Estimator):
    kind = "pose_graph"

    def __init__(self, cfg: PoseGraphEstimatorConfig, K: np.ndarray | None = None) -> None:
        super().__init__(cfg.name)
        self.cfg = cfg
        self.vo = DirectVO(cfg, K)
        self.last_slam = None

    def run(self, sequence: Any, on_step: StepCallback | None = None,
            T_w_c0: np.ndarray | None = None) -> EstimatorResult:
        t0 = time.perf_counter()
        vo_res = self.vo.run(sequence, on_step=on_step, T_w_c0=T_w_c0)
        vo = self.vo.last_vo
        t_vo = time.perf_counter() - t0
        lcfg = self.cfg.loop_closure
        align_fn = None
        if lcfg.mode != "none":
            if not hasattr(sequence, "read_frame"):
                raise ConfigError(f"estimator {self.name}: loop closure needs a sequence with "
                                  "random access (read_frame), e.g. a TumSequence")
            align_fn = make_sequence_aligner(sequence.read_frame, np.asarray(sequence.K, float),
                                             self.cfg.loop_alignment or self.cfg.alignment)
        pgo = self.cfg.pgo.model_copy(update={"solver": _SOLVER[self.cfg.kind]})
        slam = run_keyframe_slam(vo, align_fn, KeyframeSLAMConfig(
            pgo=pgo, loop_closure=lcfg, lost_edge_var=self.cfg.lost_edge_var))
        self.last_slam = slam
        runtime = time.perf_counter() - t0
        extra = dict(vo_res.extra)
        extra.update(slam.metrics())
        extra.update(vo_runtime_s=t_vo, loop_closure_mode=lcfg.mode,
                     loop_records=slam.loop_stats.records)
        return EstimatorResult(
            name=self.name, kind=self.cfg.kind, stamps_s=vo_res.stamps_s, poses=slam.frame_T_w_c,
            step_s=vo_res.step_s, runtime_s=runtime, step_unit="frame", extra=extra)


def export_result_map(sequence: Any, estimator: PoseGraphSLAM, out_dir, cfg=None, name: str = "map"):
    """TSDF map (mesh, cloud, top view) of the last run's keyframes at their optimised poses."""
    from app.backend.tsdf_map import MapFrame, build_and_export

    slam, vo = estimator.last_slam, estimator.vo.last_vo
    if slam is None:
        raise RuntimeError("run the estimator first")
    K = np.asarray(sequence.K, float)
    frames = (MapFrame(sequence.read_rgb(kf.frame_index), sequence.read_depth(kf.frame_index), K, T)
              for kf, T in zip(vo.keyframes, slam.keyframe_T_w_c))
    return build_and_export(frames, out_dir, cfg, name)

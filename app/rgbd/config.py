"""Config schema of the RGB-D family: TUM-format sequences (real or rendered), our direct keyframe VO,
keyframe pose-graph SLAM on it and the Open3D peer, with one shared keyframe policy."""
from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import Field, model_validator

from app.core.config import PathName, StrictModel, check_estimator_names
from app.rgbd.tum import TumDatasetConfig
from app.rgbd.frontend.keyframe_policy import KeyframePolicyConfig
from app.rgbd.open3d_peer import Open3DOdometryConfig
from app.rgbd.frontend.alignment import DirectAlignmentConfig
from app.rgbd.frontend.tracker import TrackingConfig
from app.rgbd.render import RenderConfig
from app.rgbd.slam_estimator import (
    PoseGraphEstimatorConfig,
    PoseGraphGNConfig,
    PoseGraphIsam2Config,
    PoseGraphLMConfig,
)


class SyntheticDatasetConfig(StrictModel):
    """Render a TUM-format sequence along a trajectory first (cached by config hash), then load it."""

    kind: Literal["synthetic"] = Field(
        "synthetic", description="Selects this dataset section: a TUM-format sequence rendered from a trajectory "
        "(cached), then loaded like tum_rgbd.")
    trajectory: str = Field(
        "tum_rgbd/rgbd_dataset_freiburg2_desk/groundtruth.txt",
        description="TUM trajectory (camera-to-world), relative to the data root; 'builtin:orbit' = a "
        "10 s orbit around the desk that needs no data.",
    )
    render: RenderConfig = Field(default_factory=RenderConfig, description="Scene, camera and sensor model.")
    cache_dir: str | None = Field(
        None, description="Folder for renders, re-used when config + trajectory hash match (relative to the "
        "current directory); null = the run folder's cache/ (never re-used).",
    )
    max_time_diff_s: float = Field(0.02, gt=0.0, description="rgb<->depth association window [s].")
    start: int = Field(0, ge=0, description="First rendered frame used.")
    max_frames: int | None = Field(
        None, ge=1, description="Use at most this many frames (counted after start and stride); null = all.")
    stride: int = Field(1, ge=1, description="Use every N-th rendered frame from start.")


RgbdDatasetConfig = Annotated[TumDatasetConfig | SyntheticDatasetConfig, Field(discriminator="kind")]


class DirectVOEstimatorConfig(StrictModel):
    """Our frame-to-keyframe direct VO (app.rgbd.frontend.tracker), no back end."""

    kind: Literal["direct_vo"] = Field(
        "direct_vo", description="Selects this section: our frame-to-keyframe direct RGB-D visual odometry "
        "(app.rgbd.frontend.tracker.DirectVO), no back end.")
    name: str = Field(
        "direct_vo", description="The estimator's key in metrics.json and its trajectory file name "
        "(trajectories/<name>.tum); unique per experiment.")
    alignment: DirectAlignmentConfig = Field(
        default_factory=DirectAlignmentConfig, description="Direct photometric (+ depth) alignment of a frame "
        "against its reference.")
    tracking: TrackingConfig = Field(default_factory=TrackingConfig, description="Keyframe or frame-to-frame mode, "
                                     "motion prior, overlap limits.")
    keyframes: KeyframePolicyConfig | None = Field(None, description="null = the experiment's keyframes.")


RgbdEstimatorConfig = Annotated[DirectVOEstimatorConfig | Open3DOdometryConfig | PoseGraphGNConfig
                                | PoseGraphLMConfig | PoseGraphIsam2Config, Field(discriminator="kind")]


def _default_estimators() -> list:
    return [DirectVOEstimatorConfig(), Open3DOdometryConfig()]


class RgbdPlotConfig(StrictModel):
    trajectories: bool = Field(True, description="Top view + xyz vs time against ground truth.")


class RgbdExperimentConfig(StrictModel):
    family: Literal["rgbd"] = Field("rgbd", description="Experiment family (picks this schema).")
    experiment: PathName = Field("rgbd", description="Name used for the run folder and reports.")
    dataset: RgbdDatasetConfig = Field(
        default_factory=SyntheticDatasetConfig, description="Tagged by `kind`: tum_rgbd | synthetic."
    )
    keyframes: KeyframePolicyConfig = Field(
        default_factory=KeyframePolicyConfig, description="Shared by every estimator unless it overrides it."
    )
    estimators: list[RgbdEstimatorConfig] = Field(
        default_factory=_default_estimators, description="Estimators run on the same sequence, each tagged by "
        "`kind`: direct_vo | open3d_rgbd_odometry | pose_graph_gn | pose_graph_gtsam_lm | pose_graph_isam2.")
    initialise_from_ground_truth: bool = Field(
        False, description="Start every estimate at the ground-truth pose of the first frame instead of the "
        "identity (the only ground truth an estimator then receives; metrics.json `initialised_from_ground_"
        "truth` and a report note say so). ATE and RPE are the same either way (SE(3) alignment, relative "
        "poses); only the written trajectories' frame changes.",
    )
    plots: RgbdPlotConfig = Field(default_factory=RgbdPlotConfig, description="Which figures are written.")

    @model_validator(mode="before")
    @classmethod
    def _no_seed(cls, data: Any) -> Any:
        if isinstance(data, dict) and "seed" in data:
            raise ValueError("'seed' is not an RGB-D key: a synthetic sequence is seeded by dataset.render.seed "
                             "(scene, textures and sensor noise; vary it with a sweep grid over that key), and "
                             "a recorded TUM sequence has nothing to seed")
        return data

    @model_validator(mode="after")
    def _unique_names(self) -> RgbdExperimentConfig:
        check_estimator_names([e.name for e in self.estimators])
        return self

    def keyframes_for(self, est: DirectVOEstimatorConfig | Open3DOdometryConfig | PoseGraphEstimatorConfig
                      ) -> KeyframePolicyConfig:
        """The estimator's own keyframe policy, or the experiment's."""
        return est.keyframes if est.keyframes is not None else self.keyframes

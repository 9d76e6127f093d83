"""Config schema of the planar landmark-SLAM family (exercise 4.1)."""
from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field, model_validator

from app.core.config import PathName, StrictModel, check_estimator_names

PositiveFloat = Annotated[float, Field(gt=0.0)]
# upper bounds of the simulator's sizes, far above any experiment here (the shipped configs: 150-300 steps,
# 40 landmarks, 20 seeds) and low enough that the arrays fit in memory: the EKF's dense covariance of
# 3 + 2 * 5000 states is 0.8 GB; 10^6 steps of poses and odometry are ~50 MB. Above them numpy fails
# mid-run ("Maximum allowed dimension exceeded", MemoryError) instead of the config naming the key.
MAX_SIM_STEPS = 1_000_000
MAX_SIM_LANDMARKS = 5_000
MAX_MONTE_CARLO_RUNS = 10_000


class PlanarNoiseConfig(StrictModel):
    """One noise configuration shared by the EKF and the GTSAM graphs.

    All values are VARIANCES (sigma^2), as in the exercise sheet's Sigma_d and Sigma_m.
    """

    motion_var: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = Field(
        (0.1, 0.1, 0.01),
        description="Sigma_d diagonal: variances of the additive world-frame motion noise on "
        "(x [m^2], y [m^2], theta [rad^2]) per step.",
    )
    meas_var: tuple[PositiveFloat, PositiveFloat] = Field(
        (0.1, 0.1),
        description="Sigma_m diagonal per landmark: variances of (range [m^2], bearing [rad^2]).",
    )
    prior_var: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = Field(
        (1e-6, 1e-6, 1e-8),
        description="Variances of the prior on the initial pose (x [m^2], y [m^2], theta [rad^2]); "
        "the EKF starts with this covariance, the smoother uses it as its gauge prior.",
    )


class FreiburgDatasetConfig(StrictModel):
    kind: Literal["freiburg"] = Field("freiburg", description="Freiburg EKF-SLAM files (sensor_data.dat, world.dat).")
    sensor_file: str = Field("freiburg_ekf/sensor_data.dat", description="Relative to the data root.")
    world_file: str | None = Field("freiburg_ekf/world.dat", description="Ground-truth landmarks, or null.")
    negative_range: Literal["drop", "error"] = Field(
        "drop",
        description="What to do with a SENSOR line whose range is negative (the last line of the "
        "original file): 'drop' the measurement (logged and counted in metrics) or raise an error.",
    )
    max_steps: int | None = Field(None, ge=1, description="Use only the first N steps.")


class VictoriaParkDatasetConfig(StrictModel):
    kind: Literal["victoria_park"] = Field("victoria_park", description="Victoria Park in gtsam's text format.")
    file: str = Field(
        "gtsam:victoria_park.txt",
        description="'gtsam:NAME' = gtsam.findExampleDataFile(NAME); otherwise relative to the data root.",
    )
    max_steps: int | None = Field(None, ge=1, description="Use only the first N odometry steps.")


class PlanarSimDatasetConfig(StrictModel):
    kind: Literal["planar_sim"] = Field("planar_sim", description="Seeded simulator with exact ground truth.")
    num_steps: int = Field(200, ge=1, le=MAX_SIM_STEPS, description="Time steps (odometry + measurements each).")
    num_landmarks: int = Field(40, ge=1, le=MAX_SIM_LANDMARKS, description="Landmarks placed in the world.")
    world_size_m: PositiveFloat = Field(20.0, description="Landmarks uniform in a square of this side [m].")
    trajectory: Literal["loop", "random"] = Field(
        "loop", description="'loop': counter-clockwise laps of a circle of radius 0.3 * world_size_m about the "
        "centre (repeated laps = loop closures); 'random': heading changes of sigma 0.3 rad per step, turning "
        "back towards the centre outside the central box.")
    speed_m_per_step: PositiveFloat = Field(0.5, description="Commanded translation per step [m].")
    sensor_range_m: PositiveFloat = Field(8.0, description="Maximum measured range [m].")
    fov_rad: Annotated[float, Field(gt=0.0, le=6.2832)] = Field(
        3.1416, description="Full field of view centred on the heading [rad]."
    )
    noise_free: bool = Field(False, description="True: odometry and measurements exact (tests).")


PlanarDatasetConfig = Annotated[
    FreiburgDatasetConfig | VictoriaParkDatasetConfig | PlanarSimDatasetConfig,
    Field(discriminator="kind"),
]


Marginals = Literal["all", "final", "none"]
DEFAULT_RELINEARIZE_THRESHOLD = 0.01  # the planar iSAM2 default (gtsam's own ISAM2Params default is 0.1)
_MARGINALS_DESCRIPTION = ("Marginal covariances for every pose / only the last / none (landmark covariances "
                          "with 'all' and 'final').")


class EkfEstimatorConfig(StrictModel):
    """The numpy EKF-SLAM (app/planar/ekf.py); its noise is the experiment's ``noise`` section."""

    name: PathName = Field(description="Name in metrics.json and trajectories/<name>.tum.")
    kind: Literal["ekf"] = Field(description="numpy EKF-SLAM with known data association.")
    initial_capacity: int = Field(
        64, ge=1, description="Landmarks preallocated in the state before the first growth (storage "
        "doubles when full; results do not depend on it, only the number of reallocations does).")


class GtsamBatchEstimatorConfig(StrictModel):
    """GTSAM Levenberg–Marquardt over the whole graph, solved once in ``finish``."""

    name: PathName = Field(description="Name in metrics.json and trajectories/<name>.tum.")
    kind: Literal["gtsam_batch"] = Field(description="GTSAM batch Levenberg–Marquardt.")
    marginals: Marginals = Field("all", description=_MARGINALS_DESCRIPTION)
    max_iterations: int = Field(100, ge=1, description="LM iteration cap.")
    relative_error_tol: PositiveFloat = Field(1e-6, description="LM convergence: relative error decrease.")
    init: Literal["dead_reckoning", "isam2"] = Field(
        "dead_reckoning",
        description="LM initial values: chained odometry, or an iSAM2 pass over the same measurements "
        "first (timed inside finish; LM from dead reckoning stalls in a local minimum on Victoria Park).",
    )
    init_relinearize_threshold: PositiveFloat | None = Field(
        None, description="iSAM2 relinearisation threshold of the init pass (init: isam2 only; "
        "null = 0.01, the gtsam_isam2 default).")

    @model_validator(mode="after")
    def _init_keys(self) -> "GtsamBatchEstimatorConfig":
        if self.init != "isam2" and self.init_relinearize_threshold is not None:
            raise ValueError("init_relinearize_threshold applies only with init: isam2")
        return self

    @property
    def init_threshold(self) -> float:
        """The iSAM2 init pass's relinearisation threshold (default when the key is null)."""
        return DEFAULT_RELINEARIZE_THRESHOLD if self.init_relinearize_threshold is None \
            else self.init_relinearize_threshold


class GtsamIsam2EstimatorConfig(StrictModel):
    """GTSAM iSAM2, one update per step."""

    name: PathName = Field(description="Name in metrics.json and trajectories/<name>.tum.")
    kind: Literal["gtsam_isam2"] = Field(description="GTSAM iSAM2, one update per step.")
    marginals: Marginals = Field("all", description=_MARGINALS_DESCRIPTION)
    relinearize_threshold: PositiveFloat = Field(DEFAULT_RELINEARIZE_THRESHOLD,
                                                 description="iSAM2 relinearisation threshold.")


PlanarEstimatorConfig = Annotated[
    EkfEstimatorConfig | GtsamBatchEstimatorConfig | GtsamIsam2EstimatorConfig,
    Field(discriminator="kind"),
]


class MonteCarloConfig(StrictModel):
    runs: int = Field(1, ge=1, le=MAX_MONTE_CARLO_RUNS, description="Number of seeds (seed, seed+1, ...); more than 1 only for the "
                      "simulator (a real dataset is one run).")


class OutputConfig(StrictModel):
    video: bool = Field(True, description="MP4 of the state estimate with covariance ellipses per step "
                        "(PNG frames too with video_frames_png).")
    video_stride: int = Field(1, ge=1, description="Render every N-th step.")
    video_max_frames: int | None = Field(None, ge=1, description="Cap on rendered frames (long runs).")
    fps: int = Field(15, ge=1, description="Video frame rate [frames/s].")
    video_frames_png: bool = Field(False, description="Also write every video frame as a PNG file "
                                   "(plots/frames_<estimator>/); off: the MP4 only (the frames made most "
                                   "of a long run's folder).")


def _default_planar_estimators() -> list[PlanarEstimatorConfig]:
    return [
        EkfEstimatorConfig(name="ekf", kind="ekf"),
        GtsamBatchEstimatorConfig(name="gtsam_batch", kind="gtsam_batch"),
        GtsamIsam2EstimatorConfig(name="gtsam_isam2", kind="gtsam_isam2"),
    ]


class PlanarExperimentConfig(StrictModel):
    family: Literal["planar"] = Field("planar", description="Experiment family (picks this schema).")
    experiment: PathName = Field("planar_sim", description="Name used for the run folder and reports.")
    seed: int = Field(0, ge=0, description="Seeds the simulator (Monte Carlo run k uses seed + k); real datasets have "
                      "no randomness and accept only 0.")
    dataset: PlanarDatasetConfig = Field(
        default_factory=PlanarSimDatasetConfig, description="Tagged by `kind`: freiburg | victoria_park | planar_sim."
    )
    noise: PlanarNoiseConfig = Field(
        default_factory=PlanarNoiseConfig, description="One noise config for the simulator, the EKF and GTSAM."
    )
    estimators: list[PlanarEstimatorConfig] = Field(
        default_factory=_default_planar_estimators,
        description="Estimators run on identical inputs, each tagged by `kind`: ekf | gtsam_batch | gtsam_isam2 "
        "(a key of another kind is rejected).",
    )
    monte_carlo: MonteCarloConfig = Field(default_factory=MonteCarloConfig, description="Seeds for simulated data.")
    output: OutputConfig = Field(default_factory=OutputConfig, description="Video rendering.")

    @model_validator(mode="after")
    def _unique_names(self) -> "PlanarExperimentConfig":
        check_estimator_names([e.name for e in self.estimators])
        return self

    @model_validator(mode="after")
    def _simulator_only_keys(self) -> "PlanarExperimentConfig":
        # Accepting these for a real dataset would give N identical runs (or one run labelled otherwise).
        if not isinstance(self.dataset, PlanarSimDatasetConfig):
            if self.seed != 0:
                raise ValueError(f"seed applies only to dataset kind planar_sim (the {self.dataset.kind} data "
                                 f"has no randomness), got seed={self.seed}")
            if self.monte_carlo.runs != 1:
                raise ValueError(f"monte_carlo.runs > 1 applies only to dataset kind planar_sim, got "
                                 f"{self.monte_carlo.runs} for {self.dataset.kind}")
        return self

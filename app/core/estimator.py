"""Estimator stage: an abstract base and the result object every estimator returns."""
from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# Called once per processed step (a progress bar advances); estimators never print.
StepCallback = Callable[[], None]


@dataclass
class EstimatorResult:
    """What an estimator hands to evaluation and reports.

    poses: planar (N, 3) ``[x_m, y_m, theta_rad]``; 3-D (N, 4, 4) ``T_w_b``.
    pose_covs: (N, d, d) marginal covariances. Planar: in world-additive ``(x, y, theta)``
        coordinates, the EKF's convention (GTSAM's body-frame Pose2 covariances are rotated into it).
    landmarks / landmark_covs: id -> position / covariance in the world frame.
    step_s: wall-clock seconds per step (``step_unit`` says what a step is: a time step, a frame,
        or an LM iteration for batch solvers).
    extra: estimator-specific JSON-serialisable figures merged into ``metrics.json``.
    """

    name: str
    kind: str
    stamps_s: np.ndarray
    poses: np.ndarray
    step_s: np.ndarray
    runtime_s: float
    pose_covs: np.ndarray | None = None
    landmarks: dict[int, np.ndarray] = field(default_factory=dict)
    landmark_covs: dict[int, np.ndarray] = field(default_factory=dict)
    step_unit: str = "step"
    extra: dict[str, Any] = field(default_factory=dict)
    # Optional per-pose landmark snapshots for videos: entry k is {id: (mean, cov)} or None
    # where not recorded. Not written to metrics.json.
    landmark_history: list[dict[int, tuple[np.ndarray, np.ndarray]] | None] | None = None


class Estimator(ABC):
    """A SLAM estimator. It knows nothing about files, the CLI or reports."""

    kind: str = "abstract"

    def __init__(self, name: str) -> None:
        self.name = name

    @abstractmethod
    def run(self, sequence: Any, on_step: StepCallback | None = None) -> EstimatorResult:
        """Process a whole sequence and return the result."""

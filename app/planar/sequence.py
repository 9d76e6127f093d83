"""Dataset containers: the measurements estimators receive and the ground truth only evaluation sees.

Loaders and the simulator return a ``(PlanarSequence, PlanarGroundTruth)`` pair. Estimators receive the
sequence and nothing else (they never read files, kiss-icp style, and never see the truth); evaluation
and plots receive the ground truth. Units and frames are in the field names: ``*_m`` metres, ``*_rad``
radians.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np


@dataclass(frozen=True)
class PlanarStep:
    """One time step of a planar landmark-SLAM sequence.

    odometry: (3,) ``[r1_rad, t_m, r2_rad]`` — rotate r1, translate t, rotate r2 (Freiburg order).
    landmark_ids: (M,) int landmark identifiers (known association).
    z: (M, 2) ``[range_m, bearing_rad]``, bearing wrapped to [-pi, pi).
    """

    odometry: np.ndarray
    landmark_ids: np.ndarray
    z: np.ndarray


@dataclass
class PlanarSequence:
    """The measurements of a planar landmark-SLAM run: T steps, poses indexed 0..T (0 = before the first step).

    stamps_s: (T+1,) seconds.
    initial_pose: (3,) ``[x_m, y_m, theta_rad]`` — the gauge: every estimator anchors pose 0 here (EKF
        initial mean, smoother prior), so all estimates are expressed in one frame. Where it comes from
        is dataset-specific and stated in ``info["initial_pose"]`` (``docs/planar_models.md`` §0).
    info: JSON-serialisable description written to ``metrics.json["dataset"]``.
    Iterating a sequence yields its steps (the frames :func:`app.core.estimator.run_estimator` feeds
    to ``step``).
    """

    name: str
    steps: list[PlanarStep]
    stamps_s: np.ndarray
    initial_pose: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)

    def __iter__(self):
        return iter(self.steps)

    @property
    def num_steps(self) -> int:
        return len(self.steps)

    @property
    def landmark_ids(self) -> list[int]:
        ids: set[int] = set()
        for s in self.steps:
            ids.update(int(i) for i in s.landmark_ids)
        return sorted(ids)


@dataclass
class PlanarGroundTruth:
    """What evaluation compares against; never handed to an estimator.

    poses: (T+1, 3) ``[x_m, y_m, theta_rad]`` at the sequence's stamps, or None (real datasets).
    landmarks: id -> (2,) world position [m], or None.
    info: JSON-serialisable facts about the truth (for the simulator: the noise it drew with),
        merged into ``metrics.json["dataset"]`` by evaluation.
    """

    poses: np.ndarray | None = None
    landmarks: dict[int, np.ndarray] | None = None
    info: dict[str, Any] = field(default_factory=dict)

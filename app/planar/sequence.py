"""Dataset containers shared by loaders, simulators and estimators.

Estimators receive these objects and nothing else: they never read files (kiss-icp style).
Units and frames are in the field names: ``*_m`` metres, ``*_rad`` radians, ``T_a_b`` maps b-frame
points into frame a.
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
    """A planar landmark-SLAM sequence: T steps, poses indexed 0..T (0 = before the first step).

    stamps_s: (T+1,) seconds; initial_pose: (3,) ``[x_m, y_m, theta_rad]`` (the gauge, known).
    gt_poses: (T+1, 3) ground-truth poses or None; gt_landmarks: id -> (2,) position or None.
    info: JSON-serialisable description written to ``metrics.json["dataset"]``.
    """

    name: str
    steps: list[PlanarStep]
    stamps_s: np.ndarray
    initial_pose: np.ndarray
    gt_poses: np.ndarray | None = None
    gt_landmarks: dict[int, np.ndarray] | None = None
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return len(self.steps)

    @property
    def landmark_ids(self) -> list[int]:
        ids: set[int] = set()
        for s in self.steps:
            ids.update(int(i) for i in s.landmark_ids)
        return sorted(ids)

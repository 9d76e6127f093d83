"""Estimator stage: the base every estimator implements and the result object it returns.

One uniform per-frame call, timed by the pipeline and not by the estimator (kiss-icp): an estimator
is ``start(sequence)`` once, ``step(k, frame)`` per frame of ``frames(sequence)``, ``finish()`` once.
:func:`run_estimator` owns the clock, so ``step_s`` means the same for every estimator: the wall time
of one ``step`` call (a filter's predict + update, an incremental smoother's update, a batch smoother's
bookkeeping of one frame's factors). Work done once at the end (a batch solve, marginals) is timed as
``finish_s``; a batch solver's per-iteration times go in its own ``extra["iteration_ms"]``.

Estimators receive measurements only: a sequence given to ``start`` carries no ground truth (loaders
return ground truth as a separate object, which only evaluation sees).
"""
from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

# Called once per processed frame (a progress bar advances); estimators never print.
StepCallback = Callable[[], None]


@dataclass
class EstimatorResult:
    """What an estimator hands to evaluation and reports.

    poses: planar (N, 3) ``[x_m, y_m, theta_rad]``; 3-D (N, 4, 4) ``T_w_b``.
    pose_covs: (N, d, d) marginal covariances. Planar: in world-additive ``(x, y, theta)``
        coordinates, the EKF's convention (GTSAM's body-frame Pose2 covariances are rotated into it).
    landmarks / landmark_covs: id -> position / covariance in the world frame.
    step_s: wall-clock seconds of each ``step`` call, set by :func:`run_estimator`; read_s: of fetching
        each frame from ``frames(sequence)`` (image decoding of lazy sequences), kept apart.
    finish_s: wall-clock seconds of ``finish`` (batch solve, marginals), set by :func:`run_estimator`.
    runtime_s: start + every step + finish, set by :func:`run_estimator`.
    extra: estimator-specific JSON-serialisable figures merged into ``metrics.json``.
    """

    name: str
    kind: str
    stamps_s: np.ndarray
    poses: np.ndarray
    step_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    runtime_s: float = 0.0
    pose_covs: np.ndarray | None = None
    landmarks: dict[int, np.ndarray] = field(default_factory=dict)
    landmark_covs: dict[int, np.ndarray] = field(default_factory=dict)
    step_unit: str = "frame"
    finish_s: float = 0.0
    read_s: np.ndarray = field(default_factory=lambda: np.zeros(0))  # fetching each frame, outside step_s
    extra: dict[str, Any] = field(default_factory=dict)
    # Optional per-pose landmark snapshots for videos: entry k is {id: (mean, cov)} or None
    # where not recorded. Not written to metrics.json.
    landmark_history: list[dict[int, tuple[np.ndarray, np.ndarray]] | None] | None = None


class Estimator(ABC):
    """A SLAM estimator. It knows nothing about files, the CLI, reports or the clock."""

    kind: str = "abstract"

    def __init__(self, name: str) -> None:
        self.name = name

    def frames(self, sequence: Any) -> Iterable[Any]:
        """The per-frame inputs of ``sequence``, in order (default: iterate the sequence)."""
        return iter(sequence)

    @abstractmethod
    def start(self, sequence: Any) -> None:
        """Initialise from the sequence's calibration and first state (measurements only)."""

    @abstractmethod
    def step(self, k: int, frame: Any) -> None:
        """Process frame ``k`` (the one call the pipeline times per frame)."""

    @abstractmethod
    def finish(self) -> EstimatorResult:
        """Final solve / marginals; the result (timing fields are filled in by :func:`run_estimator`)."""

    def run(self, sequence: Any, on_step: StepCallback | None = None) -> EstimatorResult:
        """Process a whole sequence: :func:`run_estimator` on ``self``."""
        return run_estimator(self, sequence, on_step)


def run_estimator(est: Estimator, sequence: Any, on_step: StepCallback | None = None,
                  clock: Callable[[], float] = time.perf_counter) -> EstimatorResult:
    """start -> step per frame -> finish, with the clock around each call (the one place that times)."""
    t_start = clock()
    est.start(sequence)
    step_s: list[float] = []
    read_s: list[float] = []
    frames = iter(est.frames(sequence))
    k = 0
    while True:
        t0 = clock()
        try:
            frame = next(frames)  # reading / decoding the frame's inputs (lazy sequences)
        except StopIteration:
            break
        t1 = clock()
        est.step(k, frame)
        step_s.append(clock() - t1)
        read_s.append(t1 - t0)
        k += 1
        if on_step is not None:
            on_step()
    t0 = clock()
    result = est.finish()
    result.finish_s = clock() - t0
    result.step_s = np.asarray(step_s, dtype=float)
    result.read_s = np.asarray(read_s, dtype=float)
    result.runtime_s = clock() - t_start
    return result

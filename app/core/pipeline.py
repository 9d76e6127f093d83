"""Pipeline stage: a fixed sequence of steps, the same for every experiment family (kiss-icp style).

``run()`` = load -> estimate -> evaluate -> plot -> write trajectories, metrics.json and reports.
Families implement the first four; the base owns the run-folder outputs so every family's run
folder has the same layout.

:meth:`Pipeline.check_inputs` runs before the run folder exists (the runner calls it right after the
config validated), so a missing data file is reported without creating any folder.
"""
from __future__ import annotations

import time
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

import numpy as np

from app.core.errors import DataError
from app.core.estimator import EstimatorResult
from app.core.trajectory_metrics import as_se3
from app.core.report import render_run_report
from app.core.run_folder import RunFolder


class Pipeline(ABC):
    def __init__(self, cfg: Any, data_root: Path, run: RunFolder) -> None:
        self.cfg = cfg
        self.data_root = Path(data_root)
        self.run_folder = run
        self.log = run.log

    @classmethod
    def check_inputs(cls, cfg: Any, data_root: Path) -> None:
        """Raise :class:`~app.core.errors.DataError` for an input the run would fail on (a data file or
        folder named in ``cfg`` that is not there), before any run folder is created. The default checks
        nothing; a family lists its config's data paths with :func:`require_paths`."""

    def run(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        data = self.load()
        results = self.estimate(data)
        metrics = self.evaluate(data, results)
        self.plot(data, results, metrics)
        self.write_trajectories(data, results)
        metrics["wall_time_s"] = time.perf_counter() - t0
        # the report from the document metrics.json will hold; metrics.json itself is written last, so a
        # folder that has it is complete
        render_run_report(self.run_folder.path, self.run_folder.metrics_document(metrics))
        self.log.info("run finished in %.2f s", metrics["wall_time_s"])
        self.run_folder.write_metrics(metrics)
        return metrics

    @abstractmethod
    def load(self) -> Any:
        """Read or generate the dataset(s)."""

    @abstractmethod
    def estimate(self, data: Any) -> list[EstimatorResult]:
        """Run every configured estimator on the same inputs."""

    @abstractmethod
    def evaluate(self, data: Any, results: list[EstimatorResult]) -> dict[str, Any]:
        """Return the metrics dict: {"experiment", "dataset": {...}, "estimators": {name: {...}}}."""

    @abstractmethod
    def plot(self, data: Any, results: list[EstimatorResult], metrics: dict[str, Any]) -> None:
        """Write plots through ``self.run_folder.add_plot``."""

    def ground_truth(self, data: Any) -> tuple[np.ndarray, np.ndarray] | None:
        """(stamps_s, poses) of the ground truth, if the dataset has one (written as a trajectory)."""
        return None

    def write_trajectories(self, data: Any, results: list[EstimatorResult]) -> None:
        for r in results:
            self.run_folder.write_trajectory_tum(r.name, r.stamps_s, as_se3(r.poses))
        gt = self.ground_truth(data)
        if gt is not None:
            self.run_folder.write_trajectory_tum("ground_truth", gt[0], as_se3(gt[1]))


def require_paths(data_root: Path, paths: dict[str, str | Path | None]) -> None:
    """``paths``: config key -> path relative to ``data_root`` (None: the key is not set). Raises
    :class:`~app.core.errors.DataError` for the first path that does not exist; its ``path`` is the
    missing file or folder, from which the command line finds the key to name and adds the data root in use
    (as for a loader's "file not found")."""
    for key, rel in paths.items():
        if rel is None:
            continue
        path = Path(data_root) / rel
        if not path.exists():
            raise DataError(path, "not found")

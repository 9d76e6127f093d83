"""Pipeline stage: a fixed sequence of steps, the same for every experiment family (kiss-icp style).

``run()`` = load -> estimate -> evaluate -> plot -> write trajectories, metrics.json and reports.
Families implement the first four; the base owns the run-folder outputs so every family's run
folder has the same layout.
"""
from __future__ import annotations

import time
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

import numpy as np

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

    def run(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        data = self.load()
        results = self.estimate(data)
        metrics = self.evaluate(data, results)
        self.plot(data, results, metrics)
        self.write_trajectories(data, results)
        metrics["wall_time_s"] = time.perf_counter() - t0
        self.run_folder.write_metrics(metrics)
        render_run_report(self.run_folder.path, _reload(self.run_folder.path))
        self.log.info("run finished in %.2f s", metrics["wall_time_s"])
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


def _reload(path: Path) -> dict[str, Any]:
    import json

    return json.loads((path / "metrics.json").read_text())

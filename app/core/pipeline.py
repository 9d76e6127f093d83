"""Pipeline stage: a fixed sequence of steps, the same for every experiment family (kiss-icp style).

``run()`` = load -> estimate -> evaluate -> plot -> write trajectories (each with its ground truth), evo
result files, reports and, last, metrics.json. Families implement the first four; the base owns the
run-folder outputs so every family's run folder has the same layout.

:meth:`Pipeline.check_inputs` runs before the run folder exists (the runner calls it right after the
config validated), so a missing data file is reported without creating any folder.
"""
from __future__ import annotations

import time
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any

import numpy as np
from evo import EvoException
from evo.tools.file_interface import save_res_file

from app.core.errors import DataError
from app.core.estimator import EstimatorResult
from app.core.trajectory_metrics import EVO_APE_ARGS, as_se3, evo_ape_command, evo_ape_result
from app.core.report import render_run_report
from app.core.run_folder import RunFolder

EVO_RESULTS_DIR = "evo"


class Pipeline(ABC):
    def __init__(self, cfg: Any, data_root: Path, run: RunFolder) -> None:
        self.cfg = cfg
        self.data_root = Path(data_root)
        self.run_folder = run
        self.log = run.log
        self._evo_pairs: list[tuple[str, Path, Path]] = []  # (result name, ground truth TUM, estimate TUM)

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
        metrics["evo_ape"] = self.write_evo_results()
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

    def ground_truth_for(self, data: Any, result: EstimatorResult) -> tuple[str, np.ndarray, np.ndarray] | None:
        """(file stem, stamps_s, poses) of the ground truth ``result`` is scored against, written as
        ``trajectories/<stem>.tum`` and paired with the result's trajectory in its evo result file. A family
        with Monte Carlo runs (results carrying ``extra["run_index"]``) returns each run's own ground truth
        (e.g. ``ground_truth_seed<seed>``). Default: :meth:`ground_truth` as ``ground_truth`` for the first
        run's results and None (no pairing, no evo result) for another run's, whose ground truth it is not."""
        if result.extra.get("run_index", 0) != 0:
            return None
        gt = self.ground_truth(data)
        return None if gt is None else ("ground_truth", gt[0], gt[1])

    def write_trajectories(self, data: Any, results: list[EstimatorResult]) -> None:
        """Every result's ``trajectories/<name>.tum`` and the ground truth of each (one file per distinct
        ground truth, see :meth:`ground_truth_for`)."""
        written: dict[str, Path] = {}
        gt = self.ground_truth(data)
        if gt is not None:
            written["ground_truth"] = self.run_folder.write_trajectory_tum("ground_truth", gt[0], as_se3(gt[1]))
        self._evo_pairs = []
        for r in results:
            est = self.run_folder.write_trajectory_tum(r.name, r.stamps_s, as_se3(r.poses))
            own = self.ground_truth_for(data, r)
            if own is None:
                continue
            stem, stamps_s, poses = own
            if stem not in written:
                written[stem] = self.run_folder.write_trajectory_tum(stem, stamps_s, as_se3(poses))
            self._evo_pairs.append((r.name, written[stem], est))

    def write_evo_results(self) -> dict[str, Any]:
        """``evo/<name>.zip`` for every trajectory written with a ground truth: the result file that
        ``evo_ape tum trajectories/<ground truth>.tum trajectories/<name>.tum -a --t_max_diff 0.02
        --save_results evo/<name>.zip`` saves in the run folder (names: those two relative paths), for
        ``evo_res`` to compare estimators and seeds (and runs, with ``--use_filenames``). Returns what
        metrics.json lists under ``evo_ape``."""
        folder = self.run_folder.path / EVO_RESULTS_DIR
        base = self.run_folder.path
        listed: dict[str, Any] = {}
        for name, ref, est in self._evo_pairs:
            ref_rel, est_rel = str(ref.relative_to(base)), str(est.relative_to(base))
            try:
                result = evo_ape_result(ref, est, names=(ref_rel, est_rel))
            except (EvoException, ValueError) as exc:  # no association / alignment; SVD of NaN poses
                self.log.warning("%s: no evo result file (%s: %s)", name, type(exc).__name__,
                                 " ".join(str(exc).split()))
                continue
            folder.mkdir(exist_ok=True)
            path = folder / f"{name}.zip"
            save_res_file(path, result)
            listed[name] = {"estimate": est_rel, "reference": ref_rel, "result": str(path.relative_to(base)),
                            "rmse_m": float(result.stats["rmse"])}
        return {"command": evo_ape_command("<reference>", "<estimate>"), "args": list(EVO_APE_ARGS),
                "pose_relation": "translation_part", "align": "se3", "results": listed}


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

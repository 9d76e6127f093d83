"""Pipeline stage: a fixed sequence of steps, the same for every experiment family (kiss-icp style).

``run()`` = load -> estimate -> evaluate -> plot -> write trajectories (each with its ground truth), evo
result files, reports and, last, metrics.json. Families implement the first four; the base owns the
run-folder outputs so every family's run folder has the same layout.

One estimator failing does not fail the run: a family's ``estimate`` runs each estimator through
:meth:`Pipeline.guarded`, which records an estimator that raises on its input (a numerically singular
problem: gtsam's indeterminant-system error, a Cholesky of a matrix that is not positive definite; an
overflow) or whose result diverged (:func:`divergence`: non-finite poses, a non-finite or negative
error) as failed and goes on with the others. ``run`` writes each failure into metrics.json
(``estimators.<name>``: ``kind``, ``status: failed``, ``error``; ``failed_estimators``) and the report's
notes; ``slamlab run`` then exits with code 3. When every estimator failed there is no result to evaluate:
the run fails with :class:`~app.core.errors.EstimatorFailed`.

An estimator that ran but whose figures mean less than they seem (ATE not scored, no measurement used,
little ground truth) carries ``estimators.<name>.flags`` / ``flag_reasons`` (:meth:`Pipeline.record_flags`:
logged as WARNINGs, noted in the report, listed in ``flagged_estimators``).

:meth:`Pipeline.check_inputs` runs before the run folder exists (the runner calls it right after the
config validated), so a missing data file is reported without creating any folder.
"""
from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from evo import EvoException
from evo.tools.file_interface import save_res_file

from app.core.errors import DataError, EstimatorFailed, one_line
from app.core.estimator import EstimatorResult
from app.core.trajectory_metrics import EVO_APE_ARGS, add_flag, as_se3, evo_ape_command, evo_ape_result
from app.core.report import render_run_report
from app.core.run_folder import RunFolder, safe_component

EVO_RESULTS_DIR = "evo"
# What an estimator raises on a problem it cannot solve: gtsam's IndeterminantLinearSystemException and
# other solver errors are RuntimeErrors, numpy's LinAlgError (Cholesky of a matrix that is not positive
# definite) a ValueError, overflow an ArithmeticError, a pose-graph solve that diverged EstimatorFailed.
# Anything else (a TypeError: a bug; another SlamlabError: bad input data; KeyboardInterrupt) fails the run.
ESTIMATOR_FAILURES: tuple[type[BaseException], ...] = (RuntimeError, ValueError, ArithmeticError, EstimatorFailed)
# keys of EstimatorResult.extra holding the estimator's own objective at its result: non-finite or negative
# means it diverged (a negative robust cost came from a negative kernel threshold)
OBJECTIVE_KEYS: tuple[str, ...] = ("final_error", "graph_error_at_result")
FAILED_STATUS = "failed"
# a failure's reason in metrics.json, the report and the console is cut to this (gtsam's messages run to
# ~600 characters of generic advice); log.txt has it whole
FAILURE_MAX_CHARS = 240


@dataclass(frozen=True)
class EstimatorFailure:
    """An estimator that failed: its name and kind, and why (``Type: message`` on one line)."""

    name: str
    kind: str
    error: str


def shorten(text: str, max_chars: int = FAILURE_MAX_CHARS) -> str:
    return text if len(text) <= max_chars else text[: max_chars - 4].rstrip() + " ..."


def divergence(result: EstimatorResult, finite_poses: bool = True) -> str | None:
    """Why ``result`` diverged, or None: non-finite poses (``finite_poses``: a family whose estimators mark
    lost frames with NaN poses passes False), a non-finite or negative objective (:data:`OBJECTIVE_KEYS`)."""
    poses = np.asarray(result.poses, dtype=float)
    if finite_poses and poses.size and not np.all(np.isfinite(poses)):
        bad = int(np.sum(~np.all(np.isfinite(poses.reshape(len(poses), -1)), axis=1)))
        return f"diverged: {bad} of {len(poses)} poses are not finite"
    for key in OBJECTIVE_KEYS:
        value = result.extra.get(key)
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not math.isfinite(value):
                return f"diverged: {key} is {value}"
            if value < 0:
                return f"diverged: {key} is negative ({value:.6g}; a negative robust cost)"
    return None


class Pipeline(ABC):
    def __init__(self, cfg: Any, data_root: Path, run: RunFolder) -> None:
        self.cfg = cfg
        self.data_root = Path(data_root)
        self.run_folder = run
        self.log = run.log
        self._evo_pairs: list[tuple[str, Path, Path]] = []  # (result name, ground truth TUM, estimate TUM)
        self.failures: list[EstimatorFailure] = []  # estimators that failed (see guarded)

    @classmethod
    def check_inputs(cls, cfg: Any, data_root: Path) -> None:
        """Raise :class:`~app.core.errors.DataError` for an input the run would fail on (a data file or
        folder named in ``cfg`` that is not there), before any run folder is created. The default checks
        nothing; a family lists its config's data paths with :func:`require_paths`."""

    def run(self) -> dict[str, Any]:
        t0 = time.perf_counter()
        data = self.load()
        results = self.estimate(data)
        if not results and self.failures:
            first = self.failures[0]
            raise EstimatorFailed(f"every estimator failed ({', '.join(f.name for f in self.failures)}); "
                                  f"{first.name}: {first.error} (all reasons in log.txt)")
        metrics = self.evaluate(data, results)
        self.plot(data, results, metrics)
        self.record_failures(metrics)
        self.record_flags(metrics)
        self.write_trajectories(data, results)
        metrics["evo_ape"] = self.write_evo_results()
        metrics["wall_time_s"] = time.perf_counter() - t0
        # the report from the document metrics.json will hold; metrics.json itself is written last, so a
        # folder that has it is complete
        render_run_report(self.run_folder.path, self.run_folder.metrics_document(metrics))
        self.log.info("run finished in %.2f s", metrics["wall_time_s"])
        self.run_folder.write_metrics(metrics)
        return metrics

    def guarded(self, name: str, kind: str, run: Callable[[], EstimatorResult],
                finite_poses: bool = True) -> EstimatorResult | None:
        """``run()`` (build one estimator and :func:`~app.core.estimator.run_estimator` it) with its failure
        recorded instead of failing the run: an exception of :data:`ESTIMATOR_FAILURES`, or a result that
        :func:`divergence` rejects, is logged as an error, kept in :attr:`failures` and gives None (the
        family goes on with its other estimators). ``name`` / ``kind``: the estimator's, for the record."""
        try:
            result = run()
        except ESTIMATOR_FAILURES as exc:
            return self._failed(name, kind, one_line(exc))
        why = divergence(result, finite_poses)
        return result if why is None else self._failed(name, kind, why)

    def _failed(self, name: str, kind: str, error: str) -> None:
        failure = EstimatorFailure(name, kind, shorten(error))
        self.log.error("estimator %s (%s) failed: %s", name, kind, failure.error)
        if failure.error != error:
            self.log.info("estimator %s: the whole reason: %s", name, error)
        self.failures.append(failure)
        return None

    def record_failures(self, metrics: dict[str, Any]) -> None:
        """Each failed estimator into ``metrics``: ``estimators.<name>`` (kind, status, error), the
        ``failed_estimators`` list and a note for the report."""
        if not self.failures:
            return
        estimators = metrics.setdefault("estimators", {})
        notes = metrics.setdefault("notes", [])
        for f in self.failures:
            # an entry of that name (a family's aggregate over runs the estimator did not fail) keeps its
            # figures and is marked
            estimators[f.name] = {**estimators.get(f.name, {}), "kind": f.kind, "status": FAILED_STATUS,
                                  "error": f.error}
            notes.append(f"{f.name} ({f.kind}) FAILED: {f.error}. It has no results; the other estimators' "
                         "results are kept (the run's exit code is 3).")
        metrics["failed_estimators"] = [f.name for f in self.failures]

    def record_flags(self, metrics: dict[str, Any]) -> None:
        """Every estimator's flags made visible: an ATE flag (``ate_flag`` / ``ate_flag_reason``) joins the
        estimator's ``flags`` list (see :func:`app.core.trajectory_metrics.add_flag`); each flag is logged as
        a WARNING and noted in the report, and ``flagged_estimators`` ({name: [flags]}) lists them all."""
        flagged: dict[str, list[str]] = {}
        notes = metrics.setdefault("notes", [])
        for name, entry in metrics.get("estimators", {}).items():
            if not isinstance(entry, dict) or entry.get("status") == FAILED_STATUS:
                continue
            if entry.get("ate_flag"):
                add_flag(entry, entry["ate_flag"], entry.get("ate_flag_reason") or "ATE not scored")
            for flag in entry.get("flags", []):
                reason = entry.get("flag_reasons", {}).get(flag, "")
                self.log.warning("estimator %s flagged %s: %s", name, flag, reason)
                notes.append(f"{name} FLAGGED {flag}: {reason}")
            if entry.get("flags"):
                flagged[name] = list(entry["flags"])
        if flagged:
            metrics["flagged_estimators"] = flagged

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
            path = folder / f"{safe_component(name)}.zip"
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

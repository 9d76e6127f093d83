"""Run one experiment: config -> checks -> staging folder -> family pipeline -> reports -> run folder.

Nothing is created before the config validated and the family's input check passed; the run writes into a
staging folder beside ``--out`` and is renamed into place only when complete (see :mod:`app.core.run_folder`),
so a failed or killed run is kept, marked, beside ``--out`` and never blocks its retry.
"""
from __future__ import annotations

import datetime as _dt
import importlib.metadata
import logging
import math
import os
import platform
import shlex
import subprocess
import sys
import time
import traceback
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from threadpoolctl import threadpool_limits

from app.experiment import config_to_yaml, load_config
from app.experiment import pipeline_class
from app.core.run_folder import RunFolder, keep_failed, place_run, plan_run_folder


BLAS_THREADS = 1
# distributions whose versions metrics.json records (alternatives: the first one installed)
PROVENANCE_PACKAGES: tuple[tuple[str, ...], ...] = (
    ("numpy",), ("scipy",), ("gtsam",), ("evo",), ("open3d", "open3d-cpu"), ("numba",))
OPEN3D_BUILDS = ("open3d-cpu", "open3d")  # distributions of the module open3d (provenance names the installed one)
SOURCE_DIR = Path(__file__).resolve().parent.parent  # the checkout (or install) the code ran from
GIT_TIMEOUT_S = 10.0
# the console summary: (header, metrics key in an estimator's entry; a dot goes one level down)
SUMMARY_COLUMNS: tuple[tuple[str, str], ...] = (
    ("ATE [m]", "ate_rmse_m"), ("RPE [m/s]", "rpe_trans_rmse_m_per_s"), ("NEES", "nees_mean"),
    ("ms/frame", "step_ms.median"))
SUMMARY_MAX_WARNINGS = 20  # more are counted, all are in log.txt and metrics.json
# what log.txt and the FAILED marker of a run stopped by Ctrl-C (SIGINT) say
# the note a failed run's exception gets (after "the failed run's " / "the interrupted run's "), then the path
KEPT_FOLDER_NOTE = "folder is kept for inspection: "
INTERRUPTED = "interrupted (SIGINT / Ctrl-C): the run is incomplete, nothing of it is a result"


@dataclass
class RunResult:
    path: Path
    metrics: dict[str, Any]
    warnings: list[str] = field(default_factory=list)

    @property
    def failed(self) -> list[str]:
        """The estimators that failed (the run is complete; ``slamlab run`` exits with code 3)."""
        return list(self.metrics.get("failed_estimators", []))

    @property
    def summary_lines(self) -> list[str]:
        """What the console shows at the end of a run: results table, warnings, report path."""
        return summary_lines(self.metrics, self.warnings, self.path / "report.html")


def _version(*names: str) -> str | None:
    for name in names:
        try:
            return importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            continue
    return None


def _git(*args: str) -> str | None:
    """``git <args>`` in the source folder; None when it is no checkout or git is not there."""
    try:
        done = subprocess.run(["git", *args], cwd=SOURCE_DIR, capture_output=True, text=True,
                              timeout=GIT_TIMEOUT_S, check=False)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return done.stdout.strip() if done.returncode == 0 else None


def provenance(command_line: list[str]) -> dict[str, Any]:
    """How a run was made: command line, slamlab version, git commit of the source (None outside a checkout;
    ``git_dirty``: tracked files differ from it), Python and library versions, CPU count."""
    commit = _git("rev-parse", "HEAD")
    status = _git("status", "--porcelain", "--untracked-files=no") if commit is not None else None
    affinity = getattr(os, "sched_getaffinity", None)
    return {
        "command_line": shlex.join(command_line),
        "started": _dt.datetime.now().astimezone().isoformat(timespec="seconds"),
        "slamlab_version": _version("slamlab"),
        "git_commit": commit,
        "git_dirty": None if status is None else bool(status),
        "python": platform.python_version(),
        "packages": {names[0]: _version(*names) for names in PROVENANCE_PACKAGES},
        "open3d_distribution": next((d for d in OPEN3D_BUILDS if _version(d) is not None), None),
        "cpu_count": os.cpu_count(),
        "cpus_usable": len(affinity(0)) if affinity is not None else os.cpu_count(),
        "platform": platform.platform(),
    }


def _entry_value(entry: dict[str, Any], key: str) -> Any:
    for part in key.split("."):
        if not isinstance(entry, dict):
            return None
        entry = entry.get(part)
    return entry


def _cell(v: Any) -> str:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        return "–"
    return f"{v:.4g}"


def summary_lines(metrics: dict[str, Any], warnings_: list[str], report: Path | None = None) -> list[str]:
    """The end-of-run console summary: one row per estimator (ATE RMSE, RPE, mean NEES, median step time;
    a column no estimator has is left out), then the run's warnings, then the report's path."""
    ests = metrics.get("estimators", {})
    cols = [(h, k) for h, k in SUMMARY_COLUMNS if any(_cell(_entry_value(e, k)) != "–" for e in ests.values())]
    rows = [["estimator", *(h for h, _ in cols)]]
    rows += [[name, *(_cell(_entry_value(e, k)) for _, k in cols)] for name, e in ests.items()]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))).rstrip()
             for r in rows]
    failed = {name: e.get("error", "") for name, e in ests.items() if isinstance(e, dict) and e.get("status") == "failed"}
    if failed:
        lines.append(f"FAILED ({len(failed)} of {len(ests)} estimators; the others' results are kept):")
        lines += [f"  {name}: {error}" for name, error in failed.items()]
    runs = (metrics.get("dataset") or {}).get("monte_carlo_runs")
    if isinstance(runs, int) and runs > 1:
        lines.append(f"(means over {runs} Monte Carlo runs)")
    if warnings_:
        lines.append(f"warnings ({len(warnings_)}, also in log.txt):")
        lines += [f"  {w}" for w in warnings_[:SUMMARY_MAX_WARNINGS]]
        if len(warnings_) > SUMMARY_MAX_WARNINGS:
            lines.append(f"  ... and {len(warnings_) - SUMMARY_MAX_WARNINGS} more")
    if report is not None:
        lines.append(f"report: {report}")
    return lines


def _warnings_to(log: logging.Logger):
    """A ``warnings.showwarning`` that puts Python warnings into the run log (and so the summary)."""
    def show(message, category, filename, lineno, file=None, line=None):  # noqa: ARG001 - showwarning's signature
        log.warning("%s:%d: %s: %s", filename, lineno, category.__name__, message)
    return show


def error_line(exc: BaseException) -> str:
    """``Type: message`` on one line (the first line of a failed run's FAILED marker)."""
    text = " ".join(str(exc).split())
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def run_experiment(config_path: Path | None, overrides: list[str], data_root: Path,
                   out: Path | None = None, force: bool = False,
                   command_line: list[str] | None = None) -> RunResult:
    """Run the experiment of ``config_path`` with ``overrides`` into ``out`` (None: a new folder under
    ``results/``). ``command_line``: what the run folder records as the command (default ``sys.argv``).

    A run that raises is kept as ``<out>.failed-<time>`` (FAILED marker: error and traceback) and the
    exception propagates with a note naming that folder."""
    # everything that can be checked without running is checked before a folder is created
    cfg = load_config(config_path, overrides)
    pipeline_cls = pipeline_class(cfg.family)
    pipeline_cls.check_inputs(cfg, data_root)
    command = list(sys.argv if command_line is None else command_line)
    placement = plan_run_folder(out, cfg.experiment, force=force, started=shlex.join(command))
    run = RunFolder(placement.staging, provenance=provenance(command))
    try:
        run.write_config(config_to_yaml(cfg))
        run.log.info("slamlab run %s (data root %s) started %s", config_path, data_root, time.ctime())
        # Small dense linear algebra (EKF updates of a few hundred states) is several times slower
        # with multi-threaded BLAS on this class of machine; estimators run single-threaded BLAS.
        with threadpool_limits(limits=BLAS_THREADS, user_api="blas"), warnings.catch_warnings():
            warnings.showwarning = _warnings_to(run.log)  # restored when catch_warnings exits
            metrics = pipeline_cls(cfg, data_root, run).run()
    except BaseException as exc:  # noqa: BLE001 - Ctrl-C too: the folder is marked, then the exception goes on
        if isinstance(exc, KeyboardInterrupt):
            run.log.error("%s", INTERRUPTED)
            reason = f"{INTERRUPTED}\n\n{traceback.format_exc()}"
        else:
            run.log.exception("run failed: %s", exc)
            reason = f"{error_line(exc)}\n\n{traceback.format_exc()}"
        run.close()
        kept = keep_failed(placement, reason)
        what = "interrupted" if isinstance(exc, KeyboardInterrupt) else "failed"
        exc.add_note(f"the {what} run's {KEPT_FOLDER_NOTE}{kept}")
        raise
    run.close()
    return RunResult(place_run(placement), metrics, run.warnings)

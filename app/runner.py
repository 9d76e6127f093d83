"""Run one experiment: config -> checks -> staging folder -> family pipeline -> reports -> run folder.

Nothing is created before the config validated and the family's input check passed; the run writes into a
staging folder beside ``--out`` and is renamed into place only when complete (see :mod:`app.core.run_folder`),
so a failed or killed run is kept, marked, beside ``--out`` and never blocks its retry.
"""
from __future__ import annotations

import shlex
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from threadpoolctl import threadpool_limits

from app.experiment import config_to_yaml, load_config
from app.experiment import pipeline_class
from app.core.run_folder import RunFolder, keep_failed, place_run, plan_run_folder


BLAS_THREADS = 1


@dataclass
class RunResult:
    path: Path
    metrics: dict[str, Any]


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
    run = RunFolder(placement.staging)
    try:
        run.write_config(config_to_yaml(cfg))
        run.log.info("slamlab run %s (data root %s) started %s", config_path, data_root, time.ctime())
        # Small dense linear algebra (EKF updates of a few hundred states) is several times slower
        # with multi-threaded BLAS on this class of machine; estimators run single-threaded BLAS.
        with threadpool_limits(limits=BLAS_THREADS, user_api="blas"):
            metrics = pipeline_cls(cfg, data_root, run).run()
    except BaseException as exc:  # noqa: BLE001 - Ctrl-C too: the folder is marked, then the exception goes on
        run.log.exception("run failed: %s", exc)
        run.close()
        kept = keep_failed(placement, f"{error_line(exc)}\n\n{traceback.format_exc()}")
        exc.add_note(f"the failed run's folder is kept for inspection: {kept}")
        raise
    run.close()
    return RunResult(place_run(placement), metrics)

"""Run one experiment: config -> run folder -> family pipeline -> reports."""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from threadpoolctl import threadpool_limits

from app.experiment import config_to_yaml, load_config
from app.experiment import pipeline_class
from app.core.run_folder import RunFolder, prepare_output_dir


BLAS_THREADS = 1


@dataclass
class RunResult:
    path: Path
    metrics: dict[str, Any]


def run_experiment(config_path: Path | None, overrides: list[str], data_root: Path,
                   out: Path | None = None, force: bool = False) -> RunResult:
    # everything that can be checked without running is checked before a folder is created
    cfg = load_config(config_path, overrides)
    pipeline_cls = pipeline_class(cfg.family)
    pipeline_cls.check_inputs(cfg, data_root)
    out_dir = prepare_output_dir(out, cfg.experiment, force=force)
    run = RunFolder(out_dir)
    try:
        run.write_config(config_to_yaml(cfg))
        run.log.info("slamlab run %s (data root %s) started %s", config_path, data_root, time.ctime())
        # Small dense linear algebra (EKF updates of a few hundred states) is several times slower
        # with multi-threaded BLAS on this class of machine; estimators run single-threaded BLAS.
        with threadpool_limits(limits=BLAS_THREADS, user_api="blas"):
            metrics = pipeline_cls(cfg, data_root, run).run()
    except Exception as exc:
        run.log.exception("run failed: %s", exc)
        raise
    finally:
        run.close()
    return RunResult(out_dir, metrics)

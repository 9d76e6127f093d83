"""The process that runs ONE experiment of a sweep (so a hung or crashing run can be killed alone).

Started by :func:`app.sweep.executor.start_child`, either forked from a preloaded fork server
(cheap: numpy/gtsam/matplotlib are imported once) or, inside daemonic processes such as Dask
workers, as ``python -m app.sweep.child TASK.json``. With its own pid it writes the run folder
into ``<runs_dir>/.tmp-<id>-<pid>/`` and its outcome (ok / failed + one-line error) to
``.tmp-<id>-<pid>.outcome.json`` beside it (see :func:`tmp_paths`); stdout and stderr
(tracebacks included) are appended to the per-run log ``task["log_file"]``.
"""
from __future__ import annotations

import ctypes
import json
import os
import signal
import sys
import time
import traceback
from pathlib import Path
from typing import Any

PR_SET_PDEATHSIG = 1  # linux/prctl.h


def _die_with_parent() -> None:
    """Linux: get SIGKILL when the supervising process dies (no orphaned runs after a crash)."""
    if not sys.platform.startswith("linux"):
        return
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)


def _redirect_output(log_file: Path) -> None:
    fd = os.open(log_file, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    sys.stdout.flush()
    sys.stderr.flush()
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)


def _write_outcome(path: Path, outcome: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(outcome))
    os.replace(tmp, path)


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    from app.core.errors import SlamlabError

    return text if isinstance(exc, SlamlabError) and text else f"{type(exc).__name__}: {text}"


def tmp_paths(runs_dir: Path, run_id: str, pid: int) -> dict[str, Path]:
    """Where the run process with ``pid`` writes: run folder, resolved config, outcome."""
    base = Path(runs_dir) / f".tmp-{run_id}-{pid}"
    return {"dir": base, "config": base.with_name(base.name + ".config.yaml"),
            "outcome": base.with_name(base.name + ".outcome.json")}


def limit_compute_threads(n: int | None) -> None:
    """At most ``n`` threads for numba's parallel kernels in this run process (None: numba's default, one per
    core). The sweep's parallelism is across runs: with several runs on a 2-core machine, kernels that
    each start one thread per core oversubscribe it, and their barriers then wait for descheduled threads
    (two 7-Scenes VO runs at once with 2 threads each took 70 s each, with 1 thread each 7.6 s; docs/sweeps.md).
    BLAS is limited per run already."""
    if not n:
        return
    if "numba" in sys.modules:  # preloaded by the fork server: set the number of threads used from now on
        import numba

        numba.set_num_threads(max(1, min(int(n), numba.config.NUMBA_NUM_THREADS)))
    else:
        os.environ["NUMBA_NUM_THREADS"] = str(max(1, int(n)))


def child_main(task: dict[str, Any]) -> None:
    """Entry point of the run process; exits 0 after writing the outcome, whatever the run did."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the sweep driver's to handle
    _die_with_parent()
    os.environ.setdefault("MPLBACKEND", "Agg")
    _redirect_output(Path(task["log_file"]))
    print(f"== run {task['id']} attempt {task['attempt']} pid {os.getpid()} {time.ctime()}", flush=True)
    paths = tmp_paths(Path(task["runs_dir"]), task["id"], os.getpid())
    outcome_file = paths["outcome"]
    limit_compute_threads(task.get("compute_threads"))
    t0 = time.perf_counter()
    try:
        from app.core.paths import resolve_data_root
        from app.runner import run_experiment

        paths["config"].write_text(task["config_yaml"])
        data_root = resolve_data_root(Path(task["data_root"]) if task.get("data_root") else None)
        print(f"data root {data_root}", flush=True)
        result = run_experiment(paths["config"], [], data_root, out=paths["dir"], force=False)
    except BaseException as exc:  # noqa: BLE001 - every failure becomes the run's outcome, then we exit
        traceback.print_exc()
        _write_outcome(outcome_file, {"status": "failed", "error": one_line(exc),
                                      "runtime_s": time.perf_counter() - t0})
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    failed = f"estimators failed: {', '.join(result.failed)}" if result.failed else ""  # complete run, exit 3
    _write_outcome(outcome_file, {"status": "ok", "error": failed, "runtime_s": time.perf_counter() - t0})
    print(f"== run {task['id']} finished in {time.perf_counter() - t0:.2f} s", flush=True)
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


def main(argv: list[str]) -> None:
    child_main(json.loads(Path(argv[0]).read_text()))


if __name__ == "__main__":
    main(sys.argv[1:])

"""Executors of sweep runs: a local pool of worker slots, or a Dask distributed cluster.

Each run is its own process (:mod:`app.sweep.child`), watched by :func:`supervise`: a run that
hangs past its timeout is killed, a run process that dies (segfault, OOM killer, ``kill -9``) is
reported as failed, and neither touches the other runs.

- ``local`` (default): ``concurrent.futures.ThreadPoolExecutor`` with N slots; each slot supervises
  one run process at a time, forked from a ``multiprocessing`` fork server that has the pipeline
  modules preloaded. (A ``ProcessPoolExecutor`` cannot kill one hung task, and one dead worker
  breaks the whole pool: hence a process per run.)
- ``dask``: ``dask.distributed.Client`` on a ``LocalCluster`` (tests, laptops) or on a scheduler
  address (a cluster). Every Dask task supervises its run process in the same way, on the worker.
"""
from __future__ import annotations

import concurrent.futures as cf
import json
import multiprocessing
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Protocol

from app.core.errors import SlamlabError
from app.sweep.child import child_main, tmp_paths

POLL_S = 0.05             # how often a supervisor checks its run process (timeout / cancel latency)
TERM_GRACE_S = 2.0        # SIGTERM, then SIGKILL after this long
DASK_WORKER_START_S = 120  # waiting for a LocalCluster's worker processes (slow on a loaded 2-core box)

TaskFn = Callable[[dict[str, Any], Any], dict[str, Any]]


class _Child(Protocol):
    pid: int

    def poll(self) -> int | None: ...
    def terminate(self) -> None: ...
    def kill(self) -> None: ...


class _MpChild:
    def __init__(self, proc: multiprocessing.process.BaseProcess) -> None:
        self._p = proc
        assert proc.pid is not None
        self.pid = proc.pid
        self._code: int | None = None

    def poll(self) -> int | None:
        return self._code if self._code is not None else self._p.exitcode

    def terminate(self) -> None:
        self._p.terminate()

    def kill(self) -> None:
        self._p.kill()

    def reap(self) -> None:
        self._p.join()
        self._code = self._p.exitcode
        self._p.close()


class _PopenChild:
    def __init__(self, proc: subprocess.Popen[bytes], task_file: Path) -> None:
        self._p = proc
        self.pid = proc.pid
        self._task_file = task_file

    def poll(self) -> int | None:
        return self._p.poll()

    def terminate(self) -> None:
        self._p.terminate()

    def kill(self) -> None:
        self._p.kill()

    def reap(self) -> None:
        self._p.wait()
        self._task_file.unlink(missing_ok=True)


def _forkserver(preload: list[str]) -> multiprocessing.context.BaseContext:
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(["app.sweep.child", "app.runner", *preload, "app.sweep.preload"])
    return ctx


def start_child(task: dict[str, Any]) -> _MpChild | _PopenChild:
    """Start the run process: forked from the fork server, or a fresh interpreter in a daemonic
    process (Dask workers are daemonic by default and may not have multiprocessing children)."""
    if not multiprocessing.current_process().daemon:
        proc = _forkserver(list(task.get("preload", []))).Process(target=child_main, args=(task,), daemon=False)
        proc.start()
        return _MpChild(proc)
    runs_dir = Path(task["runs_dir"])
    task_file = runs_dir / f".task-{task['id']}-{os.getpid()}-{threading.get_ident()}.json"
    task_file.write_text(json.dumps(task))
    with open(task["log_file"], "ab") as log:
        proc = subprocess.Popen([sys.executable, "-m", "app.sweep.child", str(task_file)],
                                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT)
    return _PopenChild(proc, task_file)


def _stop(child: _MpChild | _PopenChild) -> None:
    child.terminate()
    deadline = time.monotonic() + TERM_GRACE_S
    while child.poll() is None and time.monotonic() < deadline:
        time.sleep(POLL_S)
    if child.poll() is None:
        child.kill()


def _signal_name(code: int) -> str:
    try:
        return signal.Signals(-code).name
    except ValueError:
        return f"signal {-code}"


def supervise(task: dict[str, Any], cancel: threading.Event | None = None) -> dict[str, Any]:
    """Run ``task`` in its own process; returns the outcome and the paths the process wrote.

    Outcome ``status``: ok | failed | timeout | interrupted (``cancel`` was set).
    """
    timeout = task.get("timeout_s")
    child = start_child(task)  # the first call also starts the fork server: not the run's time
    t0 = time.monotonic()
    paths = tmp_paths(Path(task["runs_dir"]), task["id"], child.pid)
    status: str | None = None
    error = ""
    try:
        while child.poll() is None:
            if cancel is not None and cancel.is_set():
                status, error = "interrupted", "sweep interrupted"
                _stop(child)
                break
            if timeout is not None and time.monotonic() - t0 > timeout:
                status, error = "timeout", f"timed out after {timeout:g} s (run process killed)"
                _stop(child)
                break
            time.sleep(POLL_S)
    finally:
        if child.poll() is None:
            child.kill()
        child.reap()
    code = child.poll()
    runtime = time.monotonic() - t0
    if status is None:
        if paths["outcome"].is_file():
            reported = json.loads(paths["outcome"].read_text())
            status, error = reported["status"], reported["error"]
        elif code is not None and code < 0:
            status, error = "failed", f"run process died: killed by {_signal_name(code)}"
        else:
            status, error = "failed", f"run process exited with code {code} without a result"
    return {"status": status, "error": error, "runtime_s": runtime, "pid": child.pid,
            "tmp": {k: str(v) for k, v in paths.items()}}


class Executor(Protocol):
    def submit(self, fn: TaskFn, task: dict[str, Any]) -> Any: ...
    def wait_any(self, futures: Iterable[Any]) -> set[Any]: ...
    def outcome(self, future: Any) -> dict[str, Any]: ...
    def interrupt(self, futures: Iterable[Any]) -> None: ...
    def close(self) -> None: ...


class LocalExecutor:
    """N worker slots (threads); every run is a separate, killable process."""

    name = "local"

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise SlamlabError(f"--workers must be >= 1, got {workers}")
        self.workers = workers
        self._pool = cf.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="sweep-slot")
        self._cancel = threading.Event()

    def submit(self, fn: TaskFn, task: dict[str, Any]) -> cf.Future[dict[str, Any]]:
        return self._pool.submit(fn, task, self._cancel)

    def wait_any(self, futures: Iterable[cf.Future[dict[str, Any]]]) -> set[cf.Future[dict[str, Any]]]:
        done, _ = cf.wait(list(futures), return_when=cf.FIRST_COMPLETED)
        return set(done)

    def outcome(self, future: cf.Future[dict[str, Any]]) -> dict[str, Any]:
        exc = future.exception()
        if exc is not None:
            return {"status": "failed", "error": f"sweep slot error: {type(exc).__name__}: {exc}", "runtime_s": 0.0}
        return future.result()

    def interrupt(self, futures: Iterable[Any]) -> None:
        self._cancel.set()

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


DASK_CONNECT_TIMEOUT_S = 30.0  # a remote scheduler may be slow to answer; an absent one fails after this


class DaskExecutor:
    """Runs on a Dask cluster: a LocalCluster of N worker processes, or the scheduler at ``address``."""

    name = "dask"

    def __init__(self, workers: int, address: str | None = None,
                 connect_timeout_s: float = DASK_CONNECT_TIMEOUT_S) -> None:
        try:
            from dask.distributed import Client, LocalCluster
        except ImportError as exc:  # pragma: no cover - dask is a declared dependency
            raise SlamlabError(f"--executor dask needs dask[distributed]: {exc}") from None
        self._cluster = None
        if address:
            try:
                self._client = Client(address, timeout=f"{connect_timeout_s}s")
            except (OSError, TimeoutError) as exc:  # dask raises OSError("Timed out trying to connect ...")
                raise SlamlabError(f"--scheduler {address}: no Dask scheduler answered within "
                                   f"{connect_timeout_s:g} s ({exc}); start it (dask scheduler) or check the "
                                   "address; no run was started, and the same command resumes the sweep") from None
        else:
            self._cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                         dashboard_address=None, silence_logs=40)
            self._client = Client(self._cluster)
            self._client.wait_for_workers(workers, timeout=DASK_WORKER_START_S)
        self.workers = workers

    def submit(self, fn: TaskFn, task: dict[str, Any]) -> Any:
        key = f"slamlab-run-{task['id']}-{task['attempt']}-{time.time_ns()}"
        return self._client.submit(fn, task, None, key=key, pure=False)

    def wait_any(self, futures: Iterable[Any]) -> set[Any]:
        from dask.distributed import wait

        done, _ = wait(list(futures), return_when="FIRST_COMPLETED")
        return set(done)

    def outcome(self, future: Any) -> dict[str, Any]:
        if future.status == "error":
            exc = future.exception()
            return {"status": "failed", "error": f"dask task failed: {type(exc).__name__}: {exc}", "runtime_s": 0.0}
        if future.status == "cancelled":
            return {"status": "interrupted", "error": "dask task cancelled", "runtime_s": 0.0}
        return future.result()

    def interrupt(self, futures: Iterable[Any]) -> None:
        # queued tasks are dropped; a LocalCluster's workers are stopped by close() and their run
        # processes die with them; on a remote cluster a running task may still finish and rename
        # its folder into place, which a resumed sweep then counts as done
        self._client.cancel(list(futures))

    def close(self) -> None:
        self._client.close()
        if self._cluster is not None:
            self._cluster.close()


def make_executor(kind: str, workers: int, scheduler: str | None = None) -> LocalExecutor | DaskExecutor:
    if kind == "local":
        if scheduler:
            raise SlamlabError("--scheduler needs --executor dask")
        return LocalExecutor(workers)
    if kind == "dask":
        return DaskExecutor(workers, scheduler)
    raise SlamlabError(f"--executor must be local or dask, got {kind!r}")

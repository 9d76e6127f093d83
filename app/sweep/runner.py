"""Run a sweep: expand, skip finished runs, execute the rest, keep an index that is always consistent.

Output folder::

    <out>/index.json, index.csv    one row per run: id, labels, overrides, status, error, runtime, path
    <out>/sweep.json               the sweep's name, file and settings (read by the sweep report)
    <out>/runs/<id>/               finished run folders (renamed into place only when complete)
    <out>/runs/.tmp-<id>-<pid>/    a run in progress (never counted as finished); the run writes it via
                                   its own staging folder beside it (``.tmp-<id>-<pid>.incomplete-*``,
                                   ``.failed-*`` when it raised: app.core.run_folder), whose log.txt goes
                                   into the run's log before it is removed
    <out>/logs/<id>.log            per-run log: every attempt's output and traceback

A run is finished iff ``runs/<id>/metrics.json`` exists and is a valid JSON object
(:func:`app.core.run_folder.is_finished_run`); re-running the same command skips those and retries
everything else. A ``runs/<id>/`` whose metrics.json is missing, empty or not valid JSON (a full disk, a
copy that stopped) is moved aside to ``runs/<id>.stale-<time>`` and its run is done again. The index is
rewritten atomically after every run, so Ctrl-C (or a crash of the driver) leaves it consistent with the
folders.
"""
from __future__ import annotations

import csv
import fcntl
import io
import json
import os
import shutil
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from app.core.errors import SlamlabError
from app.core.output_guard import (check_output_location, move_aside, refuse_dataset_collection,
                                   refuse_dataset_folder)
from app.core.run_folder import is_finished_run, json_text, metrics_problem, unfinished_beside
from app.core.progress import progress
from app.sweep.executor import Executor, make_executor, supervise
from app.sweep.spec import RunSpec, Sweep, expand

INDEX_COLUMNS = ("id", "dataset", "estimators", "params", "seed", "status", "error", "runtime_s",
                 "attempts", "path", "overrides")
STATUSES = ("ok", "failed", "timeout", "pending")
LOCK_FILE = ".sweep.lock"
STALE_LABEL = "stale"  # runs/<id>.stale-<time>: a run folder whose metrics.json is missing or broken


class SweepInterrupted(SlamlabError):
    """Ctrl-C during a sweep: the index is consistent; re-run the same command to resume."""


@dataclass
class SweepResult:
    out: Path
    index: list[dict[str, Any]]

    def count(self, status: str) -> int:
        return sum(1 for r in self.index if r["status"] == status)


def is_sweep_folder(path: Path) -> bool:
    return (Path(path) / "index.json").is_file() and (Path(path) / "sweep.json").is_file()


def execute_run(task: dict[str, Any], cancel: threading.Event | None = None) -> dict[str, Any]:
    """Run one cell (on a local slot or a Dask worker): temporary folder, then rename when complete."""
    runs_dir = Path(task["runs_dir"])
    final = runs_dir / task["id"]
    if is_finished_run(final):  # finished meanwhile (e.g. by an earlier, interrupted sweep)
        return {"status": "ok", "error": "", "runtime_s": 0.0, "path": str(final)}
    if final.exists():  # a broken folder (no valid metrics.json) would make the rename fail
        move_aside(final, STALE_LABEL)
    outcome = supervise(task, cancel)
    tmp = {k: Path(v) for k, v in outcome.pop("tmp").items()}
    log_file = Path(task["log_file"])
    try:
        if outcome["status"] == "ok" and not (tmp["dir"] / "metrics.json").is_file():
            outcome.update(status="failed", error="run finished without writing metrics.json")
        if outcome["status"] == "ok":
            try:
                os.rename(tmp["dir"], final)
            except OSError:
                if not is_finished_run(final):
                    raise
                # another attempt got there first; keep the first complete folder
            outcome["path"] = str(final)
        else:
            _append_run_log(log_file, [tmp["dir"], *unfinished_beside(tmp["dir"])], outcome)
    finally:
        for leftover in (tmp["dir"], tmp["config"], tmp["outcome"], *unfinished_beside(tmp["dir"])):
            if leftover.is_dir():
                shutil.rmtree(leftover)
            else:
                leftover.unlink(missing_ok=True)
    return outcome


def _append_run_log(log_file: Path, run_dirs: list[Path], outcome: dict[str, Any]) -> None:
    """The log.txt of each folder the failed attempt left (failed, killed), then its outcome."""
    with open(log_file, "a") as f:
        for run_dir in run_dirs:
            run_log = run_dir / "log.txt"
            if run_log.is_file():
                f.write(f"-- run folder log.txt ({run_dir.name}):\n")
                f.write(run_log.read_text())
        f.write(f"== {outcome['status']}: {outcome['error']}\n")


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_index(out: Path, rows: list[dict[str, Any]], meta: dict[str, Any]) -> None:
    _atomic_write(out / "index.json", json_text({**meta, "runs": rows}))  # non-finite runtimes as null
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=INDEX_COLUMNS, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({**r, "params": json.dumps(r["params"]), "overrides": " ".join(r["overrides"]),
                    "runtime_s": "" if r["runtime_s"] is None else f"{r['runtime_s']:.3f}"})
    _atomic_write(out / "index.csv", buf.getvalue())


def read_index(out: Path) -> dict[str, Any]:
    path = Path(out) / "index.json"
    if not path.is_file():
        return {"runs": []}
    return json.loads(path.read_text())


@contextmanager
def _sweep_lock(out: Path) -> Iterator[None]:
    with open(out / LOCK_FILE, "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise SlamlabError(f"{out}: another slamlab sweep is writing into this folder") from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _clean_stale(runs_dir: Path) -> None:
    """Leftovers of an earlier sweep that was killed (we hold the lock: nothing of ours is running)."""
    for p in runs_dir.glob(".tmp-*"):
        if p.is_dir():
            shutil.rmtree(p)
        else:
            p.unlink(missing_ok=True)
    for p in runs_dir.glob(".task-*"):
        p.unlink(missing_ok=True)


def _row(run: RunSpec, previous: dict[str, Any] | None) -> dict[str, Any]:
    prev = previous or {}
    return {"id": run.id, **run.labels(), "overrides": run.overrides, "status": "pending", "error": "",
            "runtime_s": prev.get("runtime_s"), "attempts": int(prev.get("attempts", 0)), "path": "",
            "attempt_errors": list(prev.get("attempt_errors", []))}


def _check_unchanged(run: RunSpec, folder: Path) -> None:
    saved = folder / "config.yaml"
    if saved.is_file() and saved.read_text() != run.config_yaml:
        raise SlamlabError(
            f"{folder}: finished with a different config than the sweep now gives (was the base "
            "config changed?); use a new --out, or delete that run folder to re-run it")


def _preload_modules(sweep: Sweep) -> list[str]:
    from app.experiment import PIPELINES

    return sorted({PIPELINES[r.family].partition(":")[0] for r in sweep.runs if r.family in PIPELINES})


def run_sweep(sweep_path: Path, out: Path, executor: str = "local", workers: int = 2,
              scheduler: str | None = None, data_root: Path | None = None,
              overrides: list[str] | None = None, show_progress: bool | None = None,
              log: Callable[[str], None] = lambda _msg: None,
              make: Callable[..., Executor] = make_executor) -> SweepResult:
    """Expand ``sweep_path`` and run every unfinished cell into ``out``.

    ``data_root`` None: each run process resolves it itself ($SLAMLAB_DATA on the worker, else ./data);
    given: shipped with every task (it must then be the same path on every worker).
    Raises :class:`SweepInterrupted` on Ctrl-C after leaving a consistent index.
    """
    # every option and the output folder are checked before anything is written
    if workers < 1:
        raise SlamlabError(f"--workers must be >= 1, got {workers}")
    sweep = expand(sweep_path, overrides)  # a bad key fails here, before anything runs
    given = Path(out)
    if given.exists() and not given.is_dir():
        raise SlamlabError(f"{given}: exists and is not a folder")
    refuse_dataset_folder(given)
    refuse_dataset_collection(given)
    check_output_location(given)  # after: its probe file must not land in a dataset
    out = given.resolve()
    if out.is_dir() and any(out.iterdir()) and not (out / "index.json").is_file():
        raise SlamlabError(f"{out}: not empty and not a sweep folder; choose another --out")
    runs_dir, logs_dir = out / "runs", out / "logs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    logs_dir.mkdir(exist_ok=True)
    with _sweep_lock(out):
        _clean_stale(runs_dir)
        previous = {r["id"]: r for r in read_index(out).get("runs", [])}
        rows = {run.id: _row(run, previous.get(run.id)) for run in sweep.runs}
        for run in sweep.runs:
            folder = runs_dir / run.id
            if is_finished_run(folder):
                _check_unchanged(run, folder)
                rows[run.id].update(status="ok", path=f"runs/{run.id}")
            elif folder.exists():  # finished once, but its metrics.json is missing or broken: run it again
                problem = metrics_problem(folder) or "not a finished run"
                aside = move_aside(folder, STALE_LABEL)
                log(f"run {run.id}: {problem}; moved aside to {aside.name}, it runs again")
        meta = {"sweep": sweep.name, "sweep_file": str(Path(sweep_path).resolve()), "executor": executor,
                "grid_keys": list(sweep.spec.matrix.grid), "timeout_s": sweep.spec.timeout_s,
                "retries": sweep.spec.retries}
        _atomic_write(out / "sweep.json", json.dumps({**meta, "spec": sweep.spec.model_dump(mode="json")}, indent=2))
        ordered = [rows[r.id] for r in sweep.runs]
        write_index(out, ordered, meta)
        todo = [r for r in sweep.runs if rows[r.id]["status"] != "ok"]
        skipped = len(sweep.runs) - len(todo)
        log(f"sweep {sweep.name}: {len(sweep.runs)} runs, {skipped} already finished, {len(todo)} to run")
        if todo:
            preload = _preload_modules(sweep)

            def task_for(run: RunSpec) -> dict[str, Any]:
                return {"id": run.id, "config_yaml": run.config_yaml, "runs_dir": str(runs_dir),
                        "log_file": str(logs_dir / f"{run.id}.log"), "attempt": rows[run.id]["attempts"] + 1,
                        "timeout_s": sweep.spec.timeout_s, "preload": preload,
                        # local runs share this machine's cores: split them between the worker slots
                        "compute_threads": max(1, (os.cpu_count() or 1) // max(1, workers))
                        if executor == "local" else None,
                        "data_root": str(Path(data_root).resolve()) if data_root is not None else None}

            _execute(make(executor, workers, scheduler), todo, rows, task_for, sweep.spec.retries,
                     lambda: write_index(out, ordered, meta), show_progress, log)
    return SweepResult(out, ordered)


def _execute(ex: Executor, todo: list[RunSpec], rows: dict[str, dict[str, Any]],
             task_for: Callable[[RunSpec], dict[str, Any]], retries: int,
             save: Callable[[], None], show_progress: bool | None, log: Callable[[str], None]) -> None:
    by_id = {r.id: r for r in todo}
    tries_left = {r.id: retries + 1 for r in todo}
    futures: dict[Any, str] = {}

    def submit(rid: str) -> None:
        task = task_for(by_id[rid])
        tries_left[rid] -= 1
        futures[ex.submit(execute_run, task)] = rid

    def record(rid: str, outcome: dict[str, Any]) -> bool:
        """Store an outcome; True when the run is settled (ok, or out of attempts)."""
        row = rows[rid]
        status = outcome["status"]
        if status == "interrupted":
            row.update(status="pending", error="")
            return True
        row["attempts"] += 1
        row["runtime_s"] = outcome.get("runtime_s")
        if status == "ok":  # error: estimators that failed in a run that completed (its exit code 3)
            row.update(status="ok", error=outcome.get("error", ""), path=f"runs/{rid}")
            return True
        row["attempt_errors"].append(f"attempt {row['attempts']}: {status}: {outcome['error']}")
        row.update(status=status, error=outcome["error"], path="")
        return tries_left[rid] <= 0

    interrupted = False
    try:
        with progress(len(todo), "sweep") as advance:
            for r in todo:
                submit(r.id)
            while futures:
                for fut in ex.wait_any(list(futures)):
                    rid = futures.pop(fut)
                    outcome = ex.outcome(fut)
                    settled = record(rid, outcome)
                    if outcome["status"] not in ("ok", "interrupted"):
                        log(f"run {rid}: {outcome['status']}: {outcome['error']}"
                            + ("" if settled else " (retrying)"))
                    if settled:
                        advance()
                    else:
                        submit(rid)
                    save()
    except KeyboardInterrupt:
        interrupted = True
    finally:
        if interrupted:
            previous = signal.signal(signal.SIGINT, signal.SIG_IGN) if _main_thread() else None
            try:
                ex.interrupt(list(futures))
                ex.close()
                for fut, rid in futures.items():  # keep runs that completed while we stopped
                    if fut.done() and not fut.cancelled():
                        record(rid, ex.outcome(fut))
                for row in rows.values():
                    if row["status"] not in STATUSES:
                        row["status"] = "pending"
                save()
            finally:
                if previous is not None:
                    signal.signal(signal.SIGINT, previous)
        else:
            ex.close()
    if interrupted:
        raise SweepInterrupted("sweep interrupted; the index is consistent: re-run the same command to resume")


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


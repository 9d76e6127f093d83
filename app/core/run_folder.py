"""Run folders: one per experiment run, never overwriting an earlier run's results.

Layout: ``config.yaml`` (resolved), ``metrics.json``, ``trajectories/<estimator>.tum`` (and each
ground truth), ``evo/<estimator>.zip`` (evo_ape result files), ``plots/*.png``, ``report.md``,
``report.html``, ``log.txt``.

Lifecycle (:func:`plan_run_folder`, :func:`place_run`, :func:`keep_failed`): a run writes into a staging
folder ``<out>.incomplete-<time>-<pid>`` beside its ``--out``, holding an ``INCOMPLETE`` marker (start time,
pid, command line) while it runs; ``metrics.json`` is the last file written, and the marker is removed as it
is. The complete folder is then renamed to ``--out``. A run that raises keeps its folder for inspection as
``<out>.failed-<time>`` with a ``FAILED`` marker (the error and traceback); a killed run stays at its staging
name with its ``INCOMPLETE`` marker. Neither has a ``metrics.json``, so neither counts as a result: reports
and sweeps read only folders with one (:func:`check_finished` says why a folder is not a result), and
``--out`` itself is untouched, so the corrected rerun with the same ``--out`` goes ahead.
"""
from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.core.errors import RunFolderError
from app.core.output_guard import check_output_folder, check_output_location, move_aside
from factors.se3 import rotation_to_quaternion

DEFAULT_RESULTS_DIR = Path("results")
PLOT_DPI = 110
METRICS_FILE = "metrics.json"
INCOMPLETE_MARKER = "INCOMPLETE"   # present while the run runs; a killed run keeps it
FAILED_MARKER = "FAILED"           # a run that raised: its error and traceback
STAGING_INFIX = ".incomplete-"     # <out>.incomplete-<time>-<pid>: where a run writes until it is complete
FAILED_INFIX = ".failed-"          # <out>.failed-<time>[-k]: a failed run's folder, kept for inspection


def safe_component(name: str) -> str:
    """``name`` made one safe path component: path separators and control characters become ``-``, and
    ``.`` / ``..`` / empty become ``_`` (configs reject such names; this keeps any other caller inside its
    folder)."""
    text = "".join("-" if c in "/\\" or ord(c) < 32 or ord(c) == 127 else c for c in str(name))
    return "_" if text.strip() in ("", ".", "..") else text


def _timestamp() -> str:
    return _dt.datetime.now().strftime("%Y%m%d-%H%M%S")


def _is_nonempty_dir(path: Path) -> bool:
    return path.is_dir() and any(path.iterdir())


def prepare_output_dir(out: Path | None, name: str, force: bool = False,
                       results_dir: Path = DEFAULT_RESULTS_DIR) -> Path:
    """Create an output folder that is written in place (comparison reports, pgo; an experiment run
    goes through :func:`plan_run_folder` instead).

    - ``out`` None: a new ``results/<timestamp>_<name>`` (suffix ``-2``, ``-3``... if taken) and a
      ``results/latest`` symlink to it.
    - ``out`` an existing non-empty folder: refused, unless ``force`` — then the old folder is moved
      aside to ``<out>.replaced-<timestamp>`` (results are never deleted).
    """
    if out is None:
        check_output_location(results_dir / safe_component(name), in_place=False)
        results_dir.mkdir(parents=True, exist_ok=True)
        base = results_dir / f"{_timestamp()}_{safe_component(name)}"
        path, k = base, 1
        while path.exists():
            k += 1
            path = base.with_name(f"{base.name}-{k}")
        path.mkdir(parents=True)
        _update_latest(results_dir, path)
        return path
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunFolderError(f"{out}: exists and is not a folder")
    if _is_nonempty_dir(out):
        if not force:
            raise RunFolderError(
                f"{out}: folder exists and is not empty; choose another --out or pass --force "
                "(which moves the old folder aside, it never deletes it)"
            )
        aside = out.with_name(f"{out.name}.replaced-{_timestamp()}")
        k = 1
        while aside.exists():
            k += 1
            aside = out.with_name(f"{out.name}.replaced-{_timestamp()}-{k}")
        shutil.move(str(out), str(aside))
    out.mkdir(parents=True, exist_ok=True)
    return out


@dataclass(frozen=True)
class RunPlacement:
    """Where a run writes (``staging``, beside ``final``) and where it goes when complete."""

    final: Path
    staging: Path
    force: bool
    latest_in: Path | None  # the results folder whose ``latest`` link points at the run once complete


def _free(path: Path) -> Path:
    """``path``, or ``path-2``, ``path-3``... : the first name not taken."""
    found, k = path, 1
    while found.exists() or found.is_symlink():
        k += 1
        found = path.with_name(f"{path.name}-{k}")
    return found


def plan_run_folder(out: Path | None, name: str, force: bool = False, started: str = "",
                    results_dir: Path = DEFAULT_RESULTS_DIR) -> RunPlacement:
    """Check where a run goes and create its staging folder, marked ``INCOMPLETE`` (``started``: what the
    marker says besides the start time and pid, e.g. the command line).

    - ``out`` None: ``results/<timestamp>_<name>`` (suffix ``-2``, ``-3``... if taken); ``results/latest``
      points at it once it is complete.
    - ``out`` given: checked as every command checks an output folder (never a dataset folder; an existing
      non-empty folder only with ``force``, and it is moved aside only when the new run is complete).
    """
    if out is None:
        check_output_location(results_dir / safe_component(name), in_place=False)
        results_dir.mkdir(parents=True, exist_ok=True)
        final, latest_in = _free(results_dir / f"{_timestamp()}_{safe_component(name)}"), results_dir
    else:
        final, latest_in = Path(out), None
        check_output_folder(final, force, in_place=False)  # written beside it, renamed into place
        final.absolute().parent.mkdir(parents=True, exist_ok=True)
    staging = _free(final.with_name(f"{final.name}{STAGING_INFIX}{_timestamp()}-{os.getpid()}"))
    staging.mkdir()
    marker = f"started {_dt.datetime.now().isoformat(timespec='seconds')} pid {os.getpid()}\n"
    (staging / INCOMPLETE_MARKER).write_text(marker + (f"{started}\n" if started else ""))
    return RunPlacement(final, staging, force, latest_in)


def place_run(placement: RunPlacement) -> Path:
    """Rename the complete staging folder to its final name (an earlier run there moved aside with
    ``force``); returns the final path."""
    final, staging = placement.final, placement.staging
    if (staging / INCOMPLETE_MARKER).exists() or not (staging / METRICS_FILE).is_file():
        raise RunFolderError(f"{staging}: the run is not complete (no {METRICS_FILE}); not placed at {final}")
    if final.is_dir() and any(final.iterdir()):
        if not placement.force:
            raise RunFolderError(f"{final}: became non-empty while the run was running; the complete run "
                                 f"is at {staging}")
        move_aside(final)
    try:
        os.rename(staging, final)  # replaces an empty folder
    except OSError as exc:
        raise RunFolderError(f"{final}: cannot move the complete run there ({exc.strerror}); it is at "
                             f"{staging}") from None
    if placement.latest_in is not None:
        _update_latest(placement.latest_in, final)
    return final


def keep_failed(placement: RunPlacement, error: str) -> Path:
    """Mark the staging folder of a run that raised ``FAILED`` (``error``: the message and traceback) and
    rename it to ``<out>.failed-<time>``, beside ``--out`` (which stays free for the retry)."""
    staging = placement.staging
    (staging / FAILED_MARKER).write_text(error if error.endswith("\n") else error + "\n")
    (staging / INCOMPLETE_MARKER).unlink(missing_ok=True)
    final = placement.final
    kept = _free(final.with_name(f"{final.name}{FAILED_INFIX}{_timestamp()}"))
    os.rename(staging, kept)
    return kept


def metrics_problem(path: Path) -> str | None:
    """Why ``path``'s metrics.json is no finished run's (missing, empty, not valid JSON, not a JSON object:
    a disk that filled up, a copy that stopped), or None when it is one."""
    metrics = Path(path) / METRICS_FILE
    if not metrics.is_file():
        return f"no {METRICS_FILE}"
    try:
        text = metrics.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        return f"{METRICS_FILE} cannot be read ({exc})"
    if not text.strip():
        return f"{METRICS_FILE} is empty"
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        return f"{METRICS_FILE} is not valid JSON ({exc.msg} at line {exc.lineno})"
    if not isinstance(doc, dict):
        return f"{METRICS_FILE} is not a JSON object"
    return None


def is_finished_run(path: Path) -> bool:
    """A run folder that completed: no FAILED / INCOMPLETE marker and a valid metrics.json."""
    return run_status(path) == "finished" and metrics_problem(path) is None


def run_status(path: Path) -> str:
    """``"failed"`` (a FAILED marker), ``"incomplete"`` (an INCOMPLETE marker: killed, or still running),
    ``"finished"`` (metrics.json) or ``"none"`` (not a run folder)."""
    path = Path(path)
    if (path / FAILED_MARKER).is_file():
        return "failed"
    if (path / INCOMPLETE_MARKER).is_file():
        return "incomplete"
    if (path / METRICS_FILE).is_file():
        return "finished"
    return "none"


def _first_line(path: Path) -> str:
    lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    return lines[0] if lines else ""


def check_finished(path: Path) -> None:
    """Raise :class:`RunFolderError` (one line) unless ``path`` is a finished run folder: a failed or an
    incomplete (killed) run is no result."""
    path = Path(path)
    status = run_status(path)
    if status == "failed":
        raise RunFolderError(f"{path}: a failed run, not a result ({FAILED_MARKER}: "
                             f"{_first_line(path / FAILED_MARKER)})")
    if status == "incomplete":
        raise RunFolderError(f"{path}: an incomplete run (killed, or still running: "
                             f"{_first_line(path / INCOMPLETE_MARKER)}), not a result")
    if status == "none":
        raise RunFolderError(f"{path}: not a finished slamlab run folder (no {METRICS_FILE})")
    problem = metrics_problem(path)
    if problem is not None:
        raise RunFolderError(f"{path}: not a finished run: {problem}")


def unfinished_beside(out: Path) -> list[Path]:
    """The staging and failed folders of runs that were to go to ``out`` (``<out>.incomplete-*``,
    ``<out>.failed-*``), oldest name first."""
    out = Path(out)
    if not out.parent.is_dir():
        return []
    found = [p for p in out.parent.iterdir() if p.is_dir() and not p.is_symlink()
             and (p.name.startswith(out.name + STAGING_INFIX) or p.name.startswith(out.name + FAILED_INFIX))]
    return sorted(found)


def _update_latest(results_dir: Path, target: Path) -> None:
    link = results_dir / "latest"
    tmp = results_dir / f".latest-{os.getpid()}"
    if tmp.is_symlink() or tmp.exists():
        tmp.unlink()
    tmp.symlink_to(target.name)
    os.replace(tmp, link)


def poses_to_tum(stamps_s: np.ndarray, T_w_b: np.ndarray) -> np.ndarray:
    """``(N,)`` stamps and ``(N, 4, 4)`` poses -> ``(N, 8)`` TUM rows ``t x y z qx qy qz qw`` (qw >= 0)."""
    T_w_b = np.asarray(T_w_b, dtype=float)
    stamps_s = np.asarray(stamps_s, dtype=float).reshape(-1)
    if T_w_b.ndim != 3 or T_w_b.shape[1:] != (4, 4) or len(stamps_s) != len(T_w_b):
        raise ValueError(f"TUM rows need (N,4,4) poses and N stamps, got {T_w_b.shape}, {stamps_s.shape}")
    return np.column_stack([stamps_s, T_w_b[:, :3, 3], rotation_to_quaternion(T_w_b[:, :3, :3])])


def _tum_line(row: np.ndarray) -> str:
    """One TUM row, every number as its shortest round-trip repr (at most 17 significant digits)."""
    return " ".join(repr(float(v)) for v in row)


def se3_to_tum_line(stamp_s: float, T_w_b: np.ndarray) -> str:
    """The TUM line ``t x y z qx qy qz qw`` of one pose, as :func:`write_tum` writes it."""
    return _tum_line(poses_to_tum([stamp_s], np.asarray(T_w_b, dtype=float)[None])[0])


def write_tum(path: Path, stamps_s: np.ndarray, T_w_b: np.ndarray, header: str = "") -> None:
    """TUM trajectory file ``t x y z qx qy qz qw`` (quaternion x-y-z-w, qw >= 0) at full double
    precision, so reading the file gives back the same doubles. ``header`` lines are written first as
    ``# `` comments."""
    lines = [f"# {h}" for h in header.splitlines()] + ["# timestamp tx ty tz qx qy qz qw"]
    lines += [_tum_line(row) for row in poses_to_tum(stamps_s, T_w_b)]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


class _WarningList(logging.Handler):
    """Keeps the message of every WARNING-or-worse record of a run's log (for metrics.json and the console)."""

    def __init__(self) -> None:
        super().__init__(level=logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(" ".join(record.getMessage().split()))


class RunFolder:
    """The folder of one run: log, plots, trajectories, metrics and reports.

    ``provenance``: how the run was made (command line, versions; see :func:`app.runner.provenance`),
    written into metrics.json under ``provenance``; the log's warnings go there under ``warnings``."""

    def __init__(self, path: Path, provenance: dict[str, Any] | None = None) -> None:
        self.path = Path(path)
        self.plots_dir = self.path / "plots"
        self.trajectories_dir = self.path / "trajectories"
        self.plots_dir.mkdir(parents=True, exist_ok=True)
        self.trajectories_dir.mkdir(parents=True, exist_ok=True)
        self.plots: list[dict[str, str]] = []
        self.provenance = provenance
        self.log = logging.getLogger(f"slamlab.run.{id(self)}")
        self.log.setLevel(logging.INFO)
        self.log.propagate = False
        self._handler = logging.FileHandler(self.path / "log.txt")
        self._handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        self.log.addHandler(self._handler)
        self._warnings = _WarningList()
        self.log.addHandler(self._warnings)

    @property
    def warnings(self) -> list[str]:
        """The messages of the run log's warnings (and errors) so far, one line each."""
        return list(self._warnings.messages)

    def close(self) -> None:
        for handler in (self._handler, self._warnings):
            self.log.removeHandler(handler)
            handler.close()

    def record_path(self, path: Path | str) -> str:
        """How metrics.json names ``path``: relative to the run folder when it lies inside it (a run is
        written in a staging folder and renamed when complete, so an absolute path into it goes stale),
        else absolute."""
        path = Path(path).absolute()
        base = self.path.absolute()
        return str(path.relative_to(base)) if path == base or base in path.parents else str(path)

    def write_config(self, text: str) -> None:
        (self.path / "config.yaml").write_text(text)

    def add_plot(self, fig_or_path: Any, name: str, caption: str) -> Path:
        """Register a plot for the report; a matplotlib Figure is saved as ``plots/<name>.png``."""
        if isinstance(fig_or_path, (str, Path)):
            path = Path(fig_or_path)
        else:
            path = self.plots_dir / f"{safe_component(name)}.png"
            fig_or_path.savefig(path, dpi=PLOT_DPI, bbox_inches="tight")
        self.plots.append({"file": str(path.relative_to(self.path)), "caption": caption})
        return path

    def add_artifact_note(self, rel_path: str, caption: str) -> None:
        """A non-image artifact (video, mesh) listed in the report with a link."""
        self.plots.append({"file": rel_path, "caption": caption, "kind": "link"})

    def write_trajectory_tum(self, name: str, stamps_s: np.ndarray, T_w_b: np.ndarray) -> Path:
        path = self.trajectories_dir / f"{safe_component(name)}.tum"
        write_tum(path, stamps_s, T_w_b)
        return path

    def metrics_document(self, metrics: dict[str, Any]) -> dict[str, Any]:
        """What :meth:`write_metrics` writes: ``metrics`` with the plots, the log's warnings and the
        provenance, as JSON values (NaN -> null)."""
        doc = {**metrics, "plots": self.plots, "warnings": self.warnings}
        if self.provenance is not None:
            doc["provenance"] = self.provenance
        return json.loads(json.dumps(to_jsonable(doc), allow_nan=False))

    def write_metrics(self, metrics: dict[str, Any]) -> Path:
        """Write ``metrics.json``: the last file of a run (a folder with it is complete), so the
        ``INCOMPLETE`` marker goes as it is written."""
        return write_json(self.path / METRICS_FILE, self.metrics_document(metrics),
                          before_replace=lambda: (self.path / INCOMPLETE_MARKER).unlink(missing_ok=True))


def json_text(obj: Any, indent: int | None = 2) -> str:
    """``obj`` as strict JSON: numpy values as Python ones, NaN and +-inf as null (:func:`to_jsonable`);
    ``allow_nan=False`` makes a non-finite float that slipped through an error, never a bare ``Infinity``
    or ``NaN`` that JSON readers reject."""
    return json.dumps(to_jsonable(obj), indent=indent, allow_nan=False) + "\n"


def write_json(path: Path, obj: Any, indent: int | None = 2,
               before_replace: Any = None) -> Path:
    """Write ``obj`` to ``path`` as :func:`json_text`, atomically (a temporary file renamed over it: a
    reader never sees half a file); ``before_replace`` is called just before the rename."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json_text(obj, indent), encoding="utf-8")
    if before_replace is not None:
        before_replace()
    os.replace(tmp, path)
    return path


def to_jsonable(obj: Any) -> Any:
    """numpy -> Python; NaN/inf -> None (JSON has no NaN: 'null where not defined')."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if np.isfinite(f) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj

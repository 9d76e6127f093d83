"""Run folders: one per experiment run, never overwriting an earlier run's results.

Layout: ``config.yaml`` (resolved), ``metrics.json``, ``trajectories/<estimator>.tum``,
``plots/*.png``, ``report.md``, ``report.html``, ``log.txt``.
"""
from __future__ import annotations

import datetime as _dt
import json
import logging
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from app.core.errors import RunFolderError
from factors.se3 import rotation_to_quaternion

DEFAULT_RESULTS_DIR = Path("results")
PLOT_DPI = 110


def _timestamp() -> str:
    return _dt.datetime.now().strftime("%Y%m%d-%H%M%S")


def _is_nonempty_dir(path: Path) -> bool:
    return path.is_dir() and any(path.iterdir())


def prepare_output_dir(out: Path | None, name: str, force: bool = False,
                       results_dir: Path = DEFAULT_RESULTS_DIR) -> Path:
    """Create the folder a run writes into.

    - ``out`` None: a new ``results/<timestamp>_<name>`` (suffix ``-2``, ``-3``... if taken) and a
      ``results/latest`` symlink to it.
    - ``out`` an existing non-empty folder: refused, unless ``force`` — then the old folder is moved
      aside to ``<out>.replaced-<timestamp>`` (results are never deleted).
    """
    if out is None:
        results_dir.mkdir(parents=True, exist_ok=True)
        base = results_dir / f"{_timestamp()}_{name}"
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


def write_tum(path: Path, stamps_s: np.ndarray, T_w_b: np.ndarray, header: str = "") -> None:
    """TUM trajectory file ``t x y z qx qy qz qw`` (quaternion x-y-z-w, qw >= 0) at full double
    precision: every number as its shortest round-trip repr (at most 17 significant digits), so reading
    the file gives back the same doubles. ``header`` lines are written first as ``# `` comments."""
    rows = poses_to_tum(stamps_s, T_w_b)
    lines = [f"# {h}" for h in header.splitlines()] + ["# timestamp tx ty tz qx qy qz qw"]
    lines += [" ".join(repr(float(v)) for v in row) for row in rows]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


class RunFolder:
    """The folder of one run: log, plots, trajectories, metrics and reports."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self.plots_dir = self.path / "plots"
        self.trajectories_dir = self.path / "trajectories"
        self.plots_dir.mkdir(parents=True, exist_ok=True)
        self.trajectories_dir.mkdir(parents=True, exist_ok=True)
        self.plots: list[dict[str, str]] = []
        self.log = logging.getLogger(f"slamlab.run.{id(self)}")
        self.log.setLevel(logging.INFO)
        self.log.propagate = False
        self._handler = logging.FileHandler(self.path / "log.txt")
        self._handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s"))
        self.log.addHandler(self._handler)

    def close(self) -> None:
        self.log.removeHandler(self._handler)
        self._handler.close()

    def write_config(self, text: str) -> None:
        (self.path / "config.yaml").write_text(text)

    def add_plot(self, fig_or_path: Any, name: str, caption: str) -> Path:
        """Register a plot for the report; a matplotlib Figure is saved as ``plots/<name>.png``."""
        if isinstance(fig_or_path, (str, Path)):
            path = Path(fig_or_path)
        else:
            path = self.plots_dir / f"{name}.png"
            fig_or_path.savefig(path, dpi=PLOT_DPI, bbox_inches="tight")
        self.plots.append({"file": str(path.relative_to(self.path)), "caption": caption})
        return path

    def add_artifact_note(self, rel_path: str, caption: str) -> None:
        """A non-image artifact (video, mesh) listed in the report with a link."""
        self.plots.append({"file": rel_path, "caption": caption, "kind": "link"})

    def write_trajectory_tum(self, name: str, stamps_s: np.ndarray, T_w_b: np.ndarray) -> Path:
        path = self.trajectories_dir / f"{name}.tum"
        write_tum(path, stamps_s, T_w_b)
        return path

    def write_metrics(self, metrics: dict[str, Any]) -> Path:
        metrics = dict(metrics)
        metrics["plots"] = self.plots
        path = self.path / "metrics.json"
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(to_jsonable(metrics), indent=2, allow_nan=False))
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

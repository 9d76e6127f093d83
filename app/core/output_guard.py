"""What ``--out`` and ``--force`` mean for every command that writes a file or a folder:

- an existing output is refused without ``--force``; with it the old file or folder is moved aside to
  ``<name>.replaced-<timestamp>`` (the naming of :func:`app.core.run_folder.prepare_output_dir`): nothing
  is overwritten or deleted;
- nothing is ever written into a folder that holds a dataset (a folder of the data root, a TUM-format
  sequence), nor below one, ``--force`` or not.

Checks come before any work (:func:`check_output_file`, :func:`check_output_folder`); the move happens
when the result is written (:func:`prepare_output_file`, :func:`move_aside`).
"""
from __future__ import annotations

import datetime as _dt
import shutil
from pathlib import Path

from app.core.errors import RunFolderError

# A folder holding one of these holds a dataset: SOURCE.md is in every folder of the data root
# (its provenance note); the others are the index files of a TUM RGB-D sequence.
DATASET_MARKERS: tuple[str, ...] = ("SOURCE.md", "rgb.txt", "depth.txt", "groundtruth.txt", "associations.txt")
PROVENANCE_MARKER = "SOURCE.md"


def _timestamp() -> str:
    return _dt.datetime.now().strftime("%Y%m%d-%H%M%S")


def holds_dataset(folder: Path, own_marker: str | None = None) -> bool:
    """True if ``folder`` holds a dataset. ``own_marker``: a file that marks the folder as an earlier output
    of the same command (``render.json`` of a rendered sequence), which may be replaced - unless the folder
    also has a provenance note."""
    folder = Path(folder)
    if not folder.is_dir():
        return False
    present = [m for m in DATASET_MARKERS if (folder / m).exists()]
    if not present:
        return False
    if own_marker is not None and (folder / own_marker).is_file() and PROVENANCE_MARKER not in present:
        return False
    return True


def dataset_folder(path: Path, own_marker: str | None = None) -> Path | None:
    """The folder holding a dataset that ``path`` is, or lies in (the nearest one), or None.
    ``own_marker`` applies to ``path`` itself only: below an earlier output nothing is written either."""
    path = Path(path).absolute()
    if holds_dataset(path, own_marker):
        return path
    for parent in path.parents:
        if holds_dataset(parent):
            return parent
    return None


def refuse_dataset_folder(path: Path, own_marker: str | None = None) -> None:
    found = dataset_folder(path, own_marker)
    if found is not None:
        markers = ", ".join(m for m in DATASET_MARKERS if (found / m).exists())
        where = "is" if found == Path(path).absolute() else "is inside"
        raise RunFolderError(f"{path}: {where} a dataset folder ({found} holds {markers}); "
                             "slamlab never writes there, --force or not: choose another --out")


def aside_path(path: Path) -> Path:
    """A free ``<name>.replaced-<timestamp>[-k]`` beside ``path`` (files keep their suffix)."""
    path = Path(path)
    stem, suffix = (path.stem, path.suffix) if path.is_file() else (path.name, "")
    stamp = _timestamp()
    aside, k = path.with_name(f"{stem}.replaced-{stamp}{suffix}"), 1
    while aside.exists() or aside.is_symlink():
        k += 1
        aside = path.with_name(f"{stem}.replaced-{stamp}-{k}{suffix}")
    return aside


def move_aside(path: Path) -> Path:
    """Move an existing file or folder aside (never delete it); returns where it went."""
    aside = aside_path(path)
    shutil.move(str(path), str(aside))
    return aside


def check_output_file(path: Path, force: bool) -> None:
    """Refuse an output file that cannot be written as asked: a folder, below a dataset folder, or an
    existing file without ``force``. Call before doing the work."""
    path = Path(path)
    if path.is_dir():
        raise RunFolderError(f"{path}: is a folder; --out needs a file name")
    refuse_dataset_folder(path.parent)
    if path.exists() and not force:
        raise RunFolderError(f"{path}: file exists; choose another --out or pass --force "
                             "(which moves the old file aside, it never deletes it)")


def prepare_output_file(path: Path, force: bool) -> Path:
    """Checked as :func:`check_output_file`; an existing file is moved aside (``force``); the parent
    folder is created. Returns ``path``, free to be written."""
    path = Path(path)
    check_output_file(path, force)
    if path.exists() or path.is_symlink():
        move_aside(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def check_output_folder(path: Path, force: bool, own_marker: str | None = None) -> None:
    """Refuse an output folder that cannot be written as asked: a file, a dataset folder (or inside one),
    or a non-empty folder without ``force``. Call before doing the work."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise RunFolderError(f"{path}: exists and is not a folder")
    refuse_dataset_folder(path, own_marker)
    if path.is_dir() and any(path.iterdir()) and not force:
        raise RunFolderError(f"{path}: folder exists and is not empty; choose another --out or pass --force "
                             "(which moves the old folder aside, it never deletes it)")

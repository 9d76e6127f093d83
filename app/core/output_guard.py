"""What ``--out`` and ``--force`` mean for every command that writes a file or a folder:

- an existing output is refused without ``--force``; with it the old file or folder is moved aside to
  ``<name>.replaced-<timestamp>`` (the naming of :func:`app.core.run_folder.prepare_output_dir`): nothing
  is overwritten or deleted;
- nothing is ever written into a folder that holds a dataset (a folder of the data root, a TUM-format
  sequence), nor below one, ``--force`` or not; no folder with datasets below it is moved aside (the
  data root itself); and no output folder is added to a folder of datasets (``<data root>/tum_rgbd/``: a
  mistyped sequence name must not land a render among the sequences).

Checks come before any work (:func:`check_output_file`, :func:`check_output_folder`); the move happens
when the result is written (:func:`prepare_output_file`, :func:`move_aside`). They also refuse an output
that cannot be written at all (:func:`check_output_location`): ``.``, ``..``, the current folder or one
above it (``--force`` would move the working folder aside), a path below a regular file, a folder that
cannot be written (read-only, no permission: probed by creating a file, which also holds for root and
read-only mounts).
"""
from __future__ import annotations

import datetime as _dt
import os
import shutil
import tempfile
from pathlib import Path

from app.core.errors import RunFolderError

# A folder holding one of these holds a dataset: SOURCE.md is in every folder of the data root
# (its provenance note); the others are the index files of a TUM RGB-D sequence.
DATASET_MARKERS: tuple[str, ...] = ("SOURCE.md", "rgb.txt", "depth.txt", "groundtruth.txt", "associations.txt")
PROVENANCE_MARKER = "SOURCE.md"
# A sequence with this file is one slamlab rendered (app.rgbd.render.RENDER_INFO_FILE): an output, which
# --force may move aside, and next to which other renders may sit - unless it also has a provenance note.
OUTPUT_MARKERS: tuple[str, ...] = ("render.json",)
# How far below a folder that --force would move aside datasets are looked for, and the most folders
# looked at (a results tree is 2-3 levels deep; a data root's datasets sit 1-2 levels down)
SCAN_DEPTH = 3
SCAN_MAX_FOLDERS = 5000


def _timestamp() -> str:
    return _dt.datetime.now().strftime("%Y%m%d-%H%M%S")


def holds_dataset(folder: Path) -> bool:
    """True if ``folder`` itself holds a dataset (see DATASET_MARKERS, OUTPUT_MARKERS)."""
    folder = Path(folder)
    if not folder.is_dir():
        return False
    if (folder / PROVENANCE_MARKER).exists():
        return True
    if any((folder / m).exists() for m in OUTPUT_MARKERS):
        return False
    return any((folder / m).exists() for m in DATASET_MARKERS)


def dataset_folder(path: Path) -> Path | None:
    """The folder holding a dataset that ``path`` is, or lies in (the nearest one), or None."""
    path = Path(path).absolute()
    for folder in (path, *path.parents):
        if holds_dataset(folder):
            return folder
    return None


def dataset_below(folder: Path, depth: int = SCAN_DEPTH) -> Path | None:
    """A folder holding a dataset at most ``depth`` levels below ``folder`` (breadth first), or None."""
    level, seen = [Path(folder)], 0
    for _ in range(depth):
        children = []
        for parent in level:
            try:
                children += sorted(p for p in parent.iterdir() if p.is_dir() and not p.is_symlink())
            except OSError:
                continue
        for child in children:
            if holds_dataset(child):
                return child
        seen += len(children)
        if seen > SCAN_MAX_FOLDERS:
            return None
        level = children
    return None


def refuse_dataset_folder(path: Path) -> None:
    """Refuse ``path`` if it is, or lies in, a folder holding a dataset."""
    found = dataset_folder(path)
    if found is not None:
        markers = ", ".join(m for m in DATASET_MARKERS if (found / m).exists())
        where = "is" if found == Path(path).absolute() else "is inside"
        raise RunFolderError(f"{path}: {where} a dataset folder ({found} holds {markers}); "
                             "slamlab never writes there, --force or not: choose another --out")


def refuse_dataset_collection(path: Path) -> None:
    """Refuse an output folder that would replace, or be created in, a folder of datasets: an existing
    ``path`` (which --force moves aside) must have no dataset below it; a new one is created in its nearest
    existing ancestor, which must have no sub-folder holding a dataset (``<data root>/tum_rgbd/``: a
    mistyped sequence name must not land a render among the sequences)."""
    path = Path(path).absolute()
    if path.is_dir():
        found = dataset_below(path)
        if found is not None:
            raise RunFolderError(f"{path}: holds a dataset ({found}); slamlab never replaces it, --force or "
                                 "not: choose another --out")
        return
    parent = next((p for p in path.parents if p.is_dir()), None)
    found = dataset_below(parent, depth=1) if parent is not None else None
    if found is not None:
        raise RunFolderError(f"{path}: would be created in {parent}, which holds datasets ({found.name}); "
                             "slamlab adds no output there: choose another --out")


def aside_path(path: Path, label: str = "replaced") -> Path:
    """A free ``<name>.<label>-<timestamp>[-k]`` beside ``path`` (files keep their suffix)."""
    path = Path(path)
    stem, suffix = (path.stem, path.suffix) if path.is_file() else (path.name, "")
    stamp = _timestamp()
    aside, k = path.with_name(f"{stem}.{label}-{stamp}{suffix}"), 1
    while aside.exists() or aside.is_symlink():
        k += 1
        aside = path.with_name(f"{stem}.{label}-{stamp}-{k}{suffix}")
    return aside


def move_aside(path: Path, label: str = "replaced") -> Path:
    """Move an existing file or folder aside to ``<name>.<label>-<timestamp>`` (never delete it); returns
    where it went."""
    aside = aside_path(path, label)
    shutil.move(str(path), str(aside))
    return aside


def _nearest_existing(path: Path) -> Path:
    for p in (path, *path.parents):
        if p.exists() or p.is_symlink():
            return p
    return Path(path.anchor or ".")


def _writable(folder: Path) -> str | None:
    """None if a file can be created in ``folder``, else why not (a probe file: os.access says yes to root
    on a read-only folder)."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".slamlab-write-probe-", dir=folder)
    except OSError as exc:
        return exc.strerror or str(exc)
    os.close(fd)
    os.unlink(probe)
    return None


def check_output_location(path: Path, in_place: bool = True) -> None:
    """Refuse an output path that can never be written (before any work): ``.``, ``..``, a root, the
    current folder or one above it; a path below a regular file; a folder it would be created in that is not
    writable; and (``in_place``: the command writes into an existing folder itself, not beside it) an
    existing folder that is not writable."""
    path = Path(path)
    here = Path.cwd().resolve()
    resolved = path.resolve()
    if path.name in ("", ".", "..") or resolved == here or resolved in here.parents:
        raise RunFolderError(f"{path}: is the current folder or above it; --out needs a new folder's name "
                             "(e.g. results/my_run)")
    anchor = _nearest_existing(path.absolute().parent)
    if not anchor.is_dir():
        raise RunFolderError(f"{path}: cannot be created: {anchor} is a file, not a folder")
    why = _writable(anchor)
    if why is not None:
        raise RunFolderError(f"{path}: cannot be created: {anchor} is not writable ({why})")
    if in_place and path.is_dir():
        why = _writable(path)
        if why is not None:
            raise RunFolderError(f"{path}: is not writable ({why})")


def check_output_file(path: Path, force: bool, option: str = "--out") -> None:
    """Refuse an output file that cannot be written as asked: a folder, below a dataset folder, or an
    existing file without ``force``. Call before doing the work (``option``: the one that named the file)."""
    path = Path(path)
    if path.is_dir():
        raise RunFolderError(f"{path}: is a folder; {option} needs a file name")
    refuse_dataset_folder(path.parent)
    check_output_location(path, in_place=False)  # after: its probe file must not land in a dataset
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


def check_output_folder(path: Path, force: bool, in_place: bool = True) -> None:
    """Refuse an output folder that cannot be written as asked: one that can never be written
    (:func:`check_output_location`; ``in_place`` False: the command writes beside it and renames), a file,
    a dataset folder (or inside one, or holding or among datasets), or a non-empty folder without ``force``.
    Call before doing the work."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise RunFolderError(f"{path}: exists and is not a folder")
    refuse_dataset_folder(path)
    refuse_dataset_collection(path)
    check_output_location(path, in_place)  # after: its probe file must not land in a dataset
    if path.is_dir() and any(path.iterdir()) and not force:
        raise RunFolderError(f"{path}: folder exists and is not empty; choose another --out or pass --force "
                             "(which moves the old folder aside, it never deletes it)")

"""Pose files every family reads: TUM trajectories, KITTI pose lists, and a file that is either.

One reader per format for the whole tree (the RGB-D ground truth, the ECE 276A KITTI ground truth and the
simulator's trajectory file all come through here), with the same strictness as every text loader
(:mod:`app.core.parsing`: UTF-8, finite numbers as data files write them) and the same ground-truth checks
(:mod:`app.core.ground_truth`: unit quaternions, rotation blocks that are rotations). Errors name ``file:line``.
Writing is :func:`app.core.run_folder.write_tum` (full precision).

- TUM: ``timestamp tx ty tz qx qy qz qw`` per line (T_w_c, quaternion x-y-z-w). Stamps must not decrease;
  a repeated stamp keeps its first pose (the real fr2/desk file repeats 4-decimal stamps).
- KITTI: 12 numbers per line, the row-major 3x4 ``[R | t]`` of one pose, no stamps.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from app.core.errors import DataError
from app.core.ground_truth import check_quaternion_norms, check_rotation_matrices
from app.core.parsing import parse_float, read_text

TUM_FIELDS = 8
KITTI_FIELDS = 12


def data_lines(path: Path, what: str = "text file") -> list[tuple[int, list[str]]]:
    """(1-based line number, fields) of the non-comment, non-empty lines; commas count as spaces. The file
    must be UTF-8 text (:func:`app.core.parsing.read_text`: a non-UTF-8 byte is an error naming its line)."""
    path = Path(path)
    if not path.exists():
        raise DataError(path, "file not found")
    out = []
    for lineno, raw in enumerate(read_text(path, what).splitlines(), start=1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        out.append((lineno, s.replace(",", " ").split()))
    return out


def _tum_rows(path: Path, lines: list[tuple[int, list[str]]]) -> np.ndarray:
    rows = []
    for lineno, parts in lines:
        if len(parts) != TUM_FIELDS:
            raise DataError(path, f"expected 8 fields 'timestamp tx ty tz qx qy qz qw', got {len(parts)}", lineno)
        row = [parse_float(p, path, lineno, f"value {i + 1}") for i, p in enumerate(parts)]
        check_quaternion_norms(np.array(row[4:]), path, [lineno])  # a unit quaternion within the tolerance
        qn = math.sqrt(sum(q * q for q in row[4:]))
        row[4:] = [q / qn for q in row[4:]]
        if rows and row[0] < rows[-1][0]:
            raise DataError(path, f"timestamp {parts[0]} before the previous one", lineno)
        if rows and row[0] == rows[-1][0]:
            continue  # a repeated (rounded) stamp: keep the first pose
        rows.append(row)
    if not rows:
        raise DataError(path, "no poses")
    return np.asarray(rows, dtype=float)


def _kitti_poses(path: Path, lines: list[tuple[int, list[str]]]) -> np.ndarray:
    poses, linenos = [], []
    for lineno, parts in lines:
        if len(parts) != KITTI_FIELDS:
            raise DataError(path, f"expected 12 numbers, got {len(parts)}", line=lineno)
        T = np.eye(4)
        T[:3, :] = np.array([parse_float(p, path, lineno, f"value {i + 1}") for i, p in enumerate(parts)]).reshape(3, 4)
        poses.append(T)
        linenos.append(lineno)
    if not poses:
        raise DataError(path, "no poses")
    out = np.array(poses)
    check_rotation_matrices(out[:, :3, :3], path, linenos)
    return out


def read_tum_trajectory(path: str | Path) -> np.ndarray:
    """TUM trajectory -> (N, 8) float64 rows ``t x y z qx qy qz qw``, quaternions normalised."""
    path = Path(path)
    return _tum_rows(path, data_lines(path, "TUM trajectory file"))


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI odometry poses -> (N, 4, 4)."""
    path = Path(path)
    return _kitti_poses(path, data_lines(path, "KITTI poses file"))


def tum_rows_to_matrices(rows: np.ndarray) -> np.ndarray:
    """(N, 8) TUM rows -> (N, 4, 4) poses (scipy's quaternion order x, y, z, w, as TUM writes it)."""
    rows = np.asarray(rows, dtype=float).reshape(-1, TUM_FIELDS)
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(rows[:, 4:8]).as_matrix()
    T[:, :3, 3] = rows[:, 1:4]
    return T


def read_pose_file(path: str | Path) -> tuple[np.ndarray | None, np.ndarray]:
    """A TUM (8 numbers per line) or KITTI (12 numbers) file -> (stamps_s (N,) or None for KITTI, (N, 4, 4)).

    The first pose line sets the format; a line of the other format is an error (one format per file)."""
    path = Path(path)
    lines = data_lines(path, "trajectory file")
    if not lines:
        raise DataError(path, "no poses")
    first = len(lines[0][1])
    if first not in (TUM_FIELDS, KITTI_FIELDS):
        raise DataError(path, f"expected 8 (TUM) or 12 (KITTI) numbers, got {first}", line=lines[0][0])
    for lineno, parts in lines[1:]:
        if len(parts) != first:
            raise DataError(path, f"{len(parts)} numbers after lines of {first}: one format per file "
                                  "(8 = TUM, 12 = KITTI)", line=lineno)
    if first == KITTI_FIELDS:
        return None, _kitti_poses(path, lines)
    rows = _tum_rows(path, lines)
    return rows[:, 0].copy(), tum_rows_to_matrices(rows)

"""Checks every family applies to ground truth: rotation blocks that are rotations, and how much of a run
the ground truth covers.

Rotations. A pose file's rotation block (KITTI's 3x3 of a 3x4 row, a TUM quaternion) that is not a rotation
is a corrupt or mis-formatted file: scoring against it gives meaningless figures (a scaled "rotation" gave
ATE 3.7 m and NEES 1e6). :func:`check_rotation_matrices` requires ``R R^T = I`` entry-wise within
:data:`ROTATION_ORTHONORMAL_TOL` and ``det R = +1`` within :data:`ROTATION_DET_TOL` (a reflection has
det -1); :func:`check_quaternion_norms` requires a TUM quaternion's norm within
:data:`QUATERNION_NORM_TOL` of 1 (the loader then normalises it). Both raise
:class:`~app.core.errors.DataError` naming ``file:line`` of the first bad pose.

Coverage. An ATE over a few matched poses says little about a run of many frames, and a ground truth that
matches no frame at all (a folder given as the file, stamps 1000 s off) scores nothing. :func:`coverage`
is the figure metrics.json records (``matched_poses``, ``frames``, ``fraction``) and
:func:`coverage_flag` the flag an estimator gets when the fraction is below
:data:`GROUND_TRUTH_COVERAGE_MIN` (:data:`LOW_GROUND_TRUTH_COVERAGE`) or zero
(:data:`NO_GROUND_TRUTH_MATCHED`); the run logs it as a WARNING (see ``app.core.pipeline``).
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from app.core.errors import DataError

# max |(R R^T - I)_ij|: the real KITTI poses files reach 2.3e-7 (printed with 7 digits); 1e-3 also admits
# a file printed with 4 significant digits, and rejects any scaled, sheared or garbled block
ROTATION_ORTHONORMAL_TOL = 1e-3
# |det R - 1|: a reflection (det -1) is no rotation; the real KITTI files reach 2.0e-7
ROTATION_DET_TOL = 1e-3
# ||q| - 1| of a TUM quaternion: the real TUM files (4 decimals) reach 8.6e-5, 7-Scenes 5.7e-8
QUATERNION_NORM_TOL = 1e-3
# an estimate scored against ground truth at fewer than this fraction of its frames is flagged: its ATE
# describes only a part of the run (every shipped dataset covers >= 0.99 of its frames)
GROUND_TRUTH_COVERAGE_MIN = 0.9

LOW_GROUND_TRUTH_COVERAGE = "low_ground_truth_coverage"
NO_GROUND_TRUTH_MATCHED = "no_ground_truth_matched"


def rotation_problem(R: np.ndarray) -> str | None:
    """Why the 3x3 ``R`` is not a rotation (not finite, not orthonormal, a reflection), or None."""
    R = np.asarray(R, dtype=float)
    if not np.all(np.isfinite(R)):
        return "rotation block is not finite"
    err = float(np.max(np.abs(R @ R.T - np.eye(3))))
    if err > ROTATION_ORTHONORMAL_TOL:
        return (f"rotation block is not orthonormal (max |R R^T - I| = {err:.3g} > {ROTATION_ORTHONORMAL_TOL:g})")
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > ROTATION_DET_TOL:
        return f"rotation block has determinant {det:.6g}, not +1 (tolerance {ROTATION_DET_TOL:g})"
    return None


def check_rotation_matrices(R: np.ndarray, path: object, lines: Sequence[int] | None = None) -> None:
    """DataError at ``path:line`` of the first of the ``(N, 3, 3)`` blocks that is not a rotation
    (``lines[k]``: the file line of pose k; None: poses are not lines, the message gives the index)."""
    R = np.asarray(R, dtype=float).reshape(-1, 3, 3)
    with np.errstate(invalid="ignore", over="ignore"):
        err = np.max(np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)), axis=(1, 2))
        det = np.linalg.det(np.where(np.isfinite(R), R, 0.0))
    bad = ~(np.isfinite(err) & (err <= ROTATION_ORTHONORMAL_TOL) & (np.abs(det - 1.0) <= ROTATION_DET_TOL))
    if not np.any(bad):
        return
    k = int(np.flatnonzero(bad)[0])
    why = rotation_problem(R[k])
    if lines is None:
        raise DataError(path, f"pose {k}: {why}")
    raise DataError(path, why, int(lines[k]))


def check_quaternion_norms(q: np.ndarray, path: object, lines: Sequence[int] | None = None) -> None:
    """DataError at ``path:line`` of the first of the ``(N, 4)`` quaternions whose norm is not 1 within
    :data:`QUATERNION_NORM_TOL` (a unit quaternion is what a TUM file holds)."""
    q = np.asarray(q, dtype=float).reshape(-1, 4)
    with np.errstate(invalid="ignore", over="ignore"):
        dev = np.abs(np.linalg.norm(q, axis=1) - 1.0)
    bad = ~(dev <= QUATERNION_NORM_TOL)
    if not np.any(bad):
        return
    k = int(np.flatnonzero(bad)[0])
    what = (f"quaternion norm {np.linalg.norm(q[k]):.6g} is not 1 (tolerance {QUATERNION_NORM_TOL:g}): "
            "not a rotation")
    if lines is None:
        raise DataError(path, f"pose {k}: {what}")
    raise DataError(path, what, int(lines[k]))


def coverage(matched_poses: int, frames: int) -> dict[str, Any]:
    """What metrics.json records of an estimate's ground-truth coverage."""
    frames = int(frames)
    return {"matched_poses": int(matched_poses), "frames": frames,
            "fraction": (int(matched_poses) / frames) if frames else None}


def coverage_flag(matched_poses: int, frames: int) -> tuple[str, str] | None:
    """(flag, reason) when ``matched_poses`` of ``frames`` poses had ground truth is too few, else None."""
    if frames <= 0:
        return None
    if matched_poses <= 0:
        return NO_GROUND_TRUTH_MATCHED, (f"0 of {frames} poses have ground truth (a ground truth in another "
                                         "time base, or of another sequence?): nothing is scored")
    fraction = matched_poses / frames
    if fraction < GROUND_TRUTH_COVERAGE_MIN:
        return LOW_GROUND_TRUTH_COVERAGE, (f"only {matched_poses} of {frames} poses ({100 * fraction:.0f} %) "
                                           f"have ground truth (< {100 * GROUND_TRUTH_COVERAGE_MIN:.0f} %): "
                                           "the figures describe that part only")
    return None


def annotate_scoring(entry: dict[str, Any], ate_result: dict[str, Any] | None, frames: int,
                     ground_truth_poses: int) -> None:
    """Into one estimator's metrics ``entry``: the ATE flag of ``ate_result`` (``ate_flag`` /
    ``ate_flag_reason``, as app.core.trajectory_metrics.ate gives them; None: no ATE was computed) and the
    ground-truth coverage of its ``frames`` poses (``ground_truth_coverage``), flagged when low or none
    while the dataset has ``ground_truth_poses`` > 0 (without any ground truth nothing is flagged: the
    dataset records that it has none)."""
    from app.core.trajectory_metrics import add_flag

    matched = 0 if ate_result is None else int(ate_result["matched_poses"])
    if ate_result is not None and ate_result.get("flag"):
        entry["ate_flag"], entry["ate_flag_reason"] = ate_result["flag"], ate_result["flag_reason"]
    entry["ground_truth_coverage"] = coverage(matched, frames)
    if ground_truth_poses > 0:
        flag = coverage_flag(matched, frames)
        if flag is not None:
            add_flag(entry, *flag)

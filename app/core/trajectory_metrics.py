"""Trajectory metrics through evo: ATE (Umeyama SE(3), no scale), TUM per-second RPE, timing stats, and
the result files ``evo_ape`` writes (:func:`evo_ape_result`), so ``evo_res`` can compare runs and seeds.

evo conventions respected (see shared field notes): ``align()`` works in place, so every
alignment happens on a deep copy; timestamps are matched with an explicit ``max_diff``.

A trajectory that cannot be scored does not fail the run (the estimation is kept): :func:`ate` then returns
``rmse_m`` None with ``flag`` :data:`TRACKING_LOST` (estimated poses that are not finite) or
:data:`ALIGNMENT_FAILED` (Umeyama impossible: degenerate - e.g. every pose at one point -, or positions so
large that the alignment's covariance overflows, on which LAPACK's SVD can loop forever) and the reason in
``flag_reason``. Both are checked before evo is called.
"""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any, Literal

import numpy as np
from evo import EvoException
from evo.core import metrics as evo_metrics
from evo.core import sync
from evo.core.trajectory import PoseTrajectory3D

from app.core.errors import SlamlabError
from factors.se3 import inv_se3, rotation_angle

DEFAULT_MAX_DIFF_S = 0.02  # TUM benchmark tools' association window (evo's default is 0.01 s)
# what every run's evo result files are: the command that makes the same file from the run's TUM files
EVO_APE_ARGS: tuple[str, ...] = ("-a", "--t_max_diff", f"{DEFAULT_MAX_DIFF_S:g}")
RPE_DELTA_S = 1.0          # TUM RPE: pose pairs one second apart
RPE_DELTA_TOL_S = 0.05     # accept a pair if its spacing is within 1 s +- 50 ms
# ATE flags (metrics.json: "<metric>_flag" next to a null ATE)
TRACKING_LOST = "tracking_lost"        # estimated poses that are not finite
ALIGNMENT_FAILED = "alignment_failed"  # no SE(3)/Sim(3) alignment: degenerate, overflow, bad ground truth


def planar_to_se3(poses: np.ndarray) -> np.ndarray:
    """(N,3) ``[x, y, theta]`` -> (N,4,4) with z = 0 and a rotation about z."""
    poses = np.asarray(poses, dtype=float)
    n = len(poses)
    T = np.tile(np.eye(4), (n, 1, 1))
    c, s = np.cos(poses[:, 2]), np.sin(poses[:, 2])
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 0, 3], T[:, 1, 3] = poses[:, 0], poses[:, 1]
    return T


def as_se3(poses: np.ndarray) -> np.ndarray:
    poses = np.asarray(poses, dtype=float)
    if poses.ndim == 2 and poses.shape[1] == 3:
        return planar_to_se3(poses)
    if poses.ndim == 3 and poses.shape[1:] == (4, 4):
        return poses
    raise ValueError(f"poses must be (N,3) planar or (N,4,4) SE(3), got shape {poses.shape}")


def _traj(stamps_s: np.ndarray, T: np.ndarray) -> PoseTrajectory3D:
    return PoseTrajectory3D(poses_se3=list(as_se3(T)), timestamps=np.asarray(stamps_s, dtype=float))


def associate(stamps_est, T_est, stamps_gt, T_gt, max_diff_s: float = DEFAULT_MAX_DIFF_S):
    ref, est = _traj(stamps_gt, T_gt), _traj(stamps_est, T_est)
    try:
        ref, est = sync.associate_trajectories(ref, est, max_diff=max_diff_s)
    except sync.SyncException as exc:
        raise SlamlabError(
            f"no matching timestamps between estimate and ground truth within {max_diff_s} s "
            f"(are both in seconds?): {exc}"
        ) from None
    return ref, est


def scoring_problem(ref_xyz: np.ndarray, est_xyz: np.ndarray, align: bool = True) -> tuple[str, str] | None:
    """(flag, reason) when associated positions ``(N, 3)`` cannot be scored, else None: estimated positions
    that are not finite (:data:`TRACKING_LOST`); ground truth that is not finite, or (``align``) an alignment
    whose cross-covariance is not finite (:data:`ALIGNMENT_FAILED`; LAPACK's SVD of inf/NaN can hang)."""
    ref_xyz, est_xyz = np.asarray(ref_xyz, dtype=float), np.asarray(est_xyz, dtype=float)
    bad = int(np.sum(~np.all(np.isfinite(est_xyz), axis=1))) if est_xyz.size else 0
    if bad:
        return TRACKING_LOST, f"{bad} of {len(est_xyz)} estimated positions are not finite"
    if ref_xyz.size and not np.all(np.isfinite(ref_xyz)):
        return ALIGNMENT_FAILED, "ground-truth positions are not finite"
    if align and len(est_xyz):
        with np.errstate(over="ignore", invalid="ignore"):
            d_ref, d_est = ref_xyz - ref_xyz.mean(axis=0), est_xyz - est_xyz.mean(axis=0)
            finite = np.all(np.isfinite(d_ref.T @ d_est)) and np.isfinite(np.sum(d_est**2))
        if not finite:
            return ALIGNMENT_FAILED, (f"positions too large to align (up to {np.max(np.abs(est_xyz)):.3g} m "
                                      "estimated): the alignment overflows")
    return None


def _unscored(ref, est, align: str, flag: str, reason: str) -> dict[str, Any]:
    return {"rmse_m": None, "mean_m": None, "median_m": None, "max_m": None,
            "matched_poses": int(est.num_poses), "align": align, "flag": flag, "flag_reason": reason,
            "errors_m": np.full(est.num_poses, np.nan), "aligned_positions": est.positions_xyz,
            "ref_positions": ref.positions_xyz}


def ate(stamps_est: np.ndarray, T_est: np.ndarray, stamps_gt: np.ndarray, T_gt: np.ndarray,
        align: Literal["se3", "sim3", "none"] = "se3",
        max_diff_s: float = DEFAULT_MAX_DIFF_S) -> dict[str, Any]:
    """Absolute trajectory error of the translation part (metres). A trajectory that cannot be scored
    (:func:`scoring_problem`, or evo's Umeyama refusing a degenerate one) gives ``rmse_m`` None (and the
    other statistics), ``flag`` and ``flag_reason``; ``errors_m`` is then NaN and ``aligned_positions``
    the unaligned estimate. A scored one has ``flag`` None."""
    ref, est = associate(stamps_est, T_est, stamps_gt, T_gt, max_diff_s)
    aligning = align in ("se3", "sim3") and est.num_poses >= 3
    problem = scoring_problem(ref.positions_xyz, est.positions_xyz, aligning)
    if problem is not None:
        return _unscored(ref, est, align, *problem)
    est_aligned = copy.deepcopy(est)
    if aligning:
        try:
            est_aligned.align(ref, correct_scale=(align == "sim3"))
        except (EvoException, np.linalg.LinAlgError) as exc:  # degenerate covariance rank
            return _unscored(ref, est, align, ALIGNMENT_FAILED, " ".join(str(exc).split()))
    ape = evo_metrics.APE(evo_metrics.PoseRelation.translation_part)
    with np.errstate(over="ignore", invalid="ignore"):
        ape.process_data((ref, est_aligned))
        stats = ape.get_all_statistics()
    if not np.isfinite(stats["rmse"]):
        return _unscored(ref, est, align, ALIGNMENT_FAILED, f"the error overflows (rmse {stats['rmse']})")
    return {
        "rmse_m": float(stats["rmse"]),
        "mean_m": float(stats["mean"]),
        "median_m": float(stats["median"]),
        "max_m": float(stats["max"]),
        "matched_poses": int(est.num_poses),
        "align": align,
        "flag": None,
        "flag_reason": None,
        "errors_m": np.asarray(ape.error, dtype=float),
        "aligned_positions": est_aligned.positions_xyz,
        "ref_positions": ref.positions_xyz,
    }


def rpe_per_second(stamps_est: np.ndarray, T_est: np.ndarray, stamps_gt: np.ndarray, T_gt: np.ndarray,
                   max_diff_s: float = DEFAULT_MAX_DIFF_S, delta_s: float = RPE_DELTA_S) -> dict[str, Any]:
    """TUM RPE: for every pose, the pair ``delta_s`` later by timestamp; RMSE of the relative error.

    evo's ``delta_unit`` has no seconds, so pairs are picked here by timestamp (TUM
    ``evaluate_rpe.py --fixed_delta --delta 1 --delta_unit s``). Returns m/s and deg/s (error per pair
    divided by the pair's actual spacing).
    """
    ref, est = associate(stamps_est, T_est, stamps_gt, T_gt, max_diff_s)
    t = est.timestamps
    P, Q = est.poses_se3, ref.poses_se3
    trans, rot = [], []
    for i in range(len(t)):
        j = int(np.searchsorted(t, t[i] + delta_s))
        if j >= len(t):
            break
        if j > 0 and abs(t[j - 1] - t[i] - delta_s) < abs(t[j] - t[i] - delta_s):
            j -= 1
        dt = t[j] - t[i]
        if j <= i or abs(dt - delta_s) > RPE_DELTA_TOL_S:
            continue
        E = inv_se3(inv_se3(Q[i]) @ Q[j]) @ (inv_se3(P[i]) @ P[j])
        trans.append(np.linalg.norm(E[:3, 3]) / dt)
        rot.append(np.degrees(rotation_angle(E)) / dt)
    if not trans:
        return {"trans_rmse_m_per_s": None, "rot_rmse_deg_per_s": None, "pairs": 0}
    trans_a, rot_a = np.asarray(trans), np.asarray(rot)
    return {
        "trans_rmse_m_per_s": float(np.sqrt(np.mean(trans_a**2))),
        "rot_rmse_deg_per_s": float(np.sqrt(np.mean(rot_a**2))),
        "pairs": len(trans),
    }


def step_stats(step_s: np.ndarray) -> dict[str, float | None]:
    """Median / 95th percentile / max of per-step wall time, in milliseconds."""
    a = np.asarray(step_s, dtype=float) * 1e3
    if a.size == 0:
        return {"median": None, "p95": None, "max": None}
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def evo_ape_command(reference: str, estimate: str) -> str:
    """The ``evo_ape`` command line that computes :func:`evo_ape_result` from two TUM files."""
    return " ".join(["evo_ape", "tum", reference, estimate, *EVO_APE_ARGS])


def evo_ape_result(reference_tum: Path, estimate_tum: Path, max_diff_s: float = DEFAULT_MAX_DIFF_S,
                   names: tuple[str, str] | None = None):
    """The ``evo.core.result.Result`` that ``evo_ape tum REF EST -a --t_max_diff MAX --save_results`` saves:
    both files read as evo reads them, associated by timestamp within ``max_diff_s``, the estimate SE(3)
    Umeyama-aligned (no scale), APE of the translation part in metres; without the trajectories (evo's
    default ``save_traj_in_zip`` false: the TUM files are beside). ``names``: the reference's and estimate's
    names in the result, which evo_ape takes from its two arguments (default: the paths as given).
    Raises ``evo.EvoException`` when the files do not associate or align (< 3 matched poses, degenerate,
    not finite or overflowing: :func:`scoring_problem`)."""
    from evo.main_ape import ape
    from evo.tools import file_interface

    ref = file_interface.read_tum_trajectory_file(str(reference_tum))
    est = file_interface.read_tum_trajectory_file(str(estimate_tum))
    ref, est = sync.associate_trajectories(ref, est, max_diff=max_diff_s)
    problem = scoring_problem(ref.positions_xyz, est.positions_xyz)
    if problem is not None:  # evo's Umeyama would hang (SVD of inf) or give NaN
        raise EvoException(f"{problem[0]}: {problem[1]}")
    result = ape(ref, est, evo_metrics.PoseRelation.translation_part, align=True, correct_scale=False)
    result.info["ref_name"], result.info["est_name"] = names or (str(reference_tum), str(estimate_tum))
    result.trajectories.clear()
    return result


# Per-estimator flags: a result that ran but whose figures mean less than they seem. metrics.json holds them
# as ``estimators.<name>.flags`` (list of flag names) and ``estimators.<name>.flag_reasons`` ({flag: reason});
# the ATE flags above (``ate_flag``) are copied into the same list by the pipeline, and every flag is logged
# as a WARNING and noted in the report (app.core.pipeline.Pipeline.record_flags).
NO_MEASUREMENTS_USED = "no_measurements_used"  # an estimator meant to use measurements used none


def add_flag(entry: dict[str, Any], flag: str, reason: str) -> None:
    """Flag ``entry`` (one estimator's metrics) with ``flag`` and its reason (once per flag)."""
    flags = entry.setdefault("flags", [])
    if flag not in flags:
        flags.append(flag)
    entry.setdefault("flag_reasons", {})[flag] = reason


# an estimate whose every position is within this of the dead-reckoned one used no measurement: a measurement
# that moved a pose by more than a nanometre counts as used (a measurement noise of 1e300 left the smoothers'
# poses within 1.8e-14 m of dead reckoning; a used measurement moves them by centimetres)
DEAD_RECKONING_EQUAL_TOL_M = 1e-9


def equals_dead_reckoning(T_est: np.ndarray, T_dead_reckoning: np.ndarray,
                          tol_m: float = DEAD_RECKONING_EQUAL_TOL_M) -> bool:
    """True when the two trajectories (same frames, (N,3) planar or (N,4,4)) have every position within
    ``tol_m``: the estimate is dead reckoning, whatever it was meant to fuse."""
    a, b = as_se3(T_est)[:, :3, 3], as_se3(T_dead_reckoning)[:, :3, 3]
    if a.shape != b.shape or not len(a):
        return False
    with np.errstate(invalid="ignore", over="ignore"):
        return bool(np.all(np.abs(a - b) <= tol_m))

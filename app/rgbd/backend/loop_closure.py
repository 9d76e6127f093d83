"""Loop closure for the keyframe pose graph: manual pairs, automatic candidates, verification.

Everything works against an alignment callable (the RGB-D frontend's direct alignment, or a fake in
tests)::

    align(ref_kf, target_kf, T_init) -> result with .T_t_r (4x4, ref-camera points -> target camera),
                                        .information (6x6, [v; w], left increment of T_t_r), .success

A closure between keyframes i (reference, earlier) and j (target) becomes the pose-graph edge
``(i, j, Z_ij = inv(T_t_r), information)``: the residual ``r = log(Z^-1 T_i^-1 T_j)`` satisfies
``T_i^-1 T_j = Z exp(r^)`` i.e. ``T_t_r = exp(-r^) inv(Z)`` -- a left increment of T_t_r, so the
alignment's information applies unchanged.

Verification of a candidate (each failure is counted with its reason):
1. alignment ``success``;
2. quality -- DVO-SLAM's entropy ratio ``alpha = H(closure) / H(odometry of keyframe j)`` with the
   differential entropy ``H = 1/2 ln((2 pi e)^6 det Sigma)``; accepted if ``alpha >= entropy_ratio_min``
   (a closure nearly as certain as the keyframe's own odometry). The ratio is meaningful when both
   entropies are negative (covariances well below unit volume, the case for metric RGB-D
   alignment); otherwise ``alpha = exp(H_odo - H_closure)`` is used (same ordering, 1 = equal);
3. consistency -- the closure's disagreement with the current estimate of ``T_i^-1 T_j``,
   ``e = log(Z^-1 T_i^-1 T_j)``, is tested as ``e^T (Sigma_chain + Sigma_closure)^-1 e <=
   consistency_chi2`` where ``Sigma_chain`` is the odometry covariance compounded along i..j (the
   drift the odometry can explain): ``sum_k Ad(P_k^-1) Sigma_k Ad(P_k^-1)^T``, ``P_k = T_k^-1 T_j``.
"""
from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import Field

from app.core.config import StrictModel
from app.core.errors import ConfigError
from app.rgbd.frontend.covariance import add_covariance, entropy
from factors.between import between_residuals
from factors.se3 import adjoint, inv_se3

AlignFn = Callable[[Any, Any, np.ndarray], Any]

# chi-square 6 dof, 99.9 % quantile
CHI2_6DOF_999 = 22.458
# an odometry information with an eigenvalue below this is "no measurement" (tracking lost):
# its covariance becomes LOST_ODOMETRY_VAR on every axis (m^2, rad^2)
MIN_INFO_EIG = 1e-9
LOST_ODOMETRY_VAR = 1.0


class LoopClosureConfig(StrictModel):
    mode: Literal["none", "manual", "auto"] = Field(
        "none", description="'none': odometry-only pose graph; 'manual': close the keyframe pairs given in "
        "manual_pairs / manual_stamps_s (after the whole trajectory); 'auto': search candidates near every new "
        "keyframe and verify them (alignment success, entropy ratio, chi-square consistency).")
    manual_pairs: list[tuple[int, int]] = Field(
        default_factory=list, description="Keyframe index pairs (earlier, later) to close; negative "
        "indices count from the end (-1 = the last keyframe).")
    manual_stamps_s: list[tuple[float, float]] = Field(
        default_factory=list, description="Timestamp pairs; each matched to the nearest keyframe.")
    manual_stamps_relative: bool = Field(
        False, description="manual_stamps_s are seconds after the first keyframe's stamp (not absolute).")
    stamp_tolerance_s: float = Field(
        0.1, gt=0.0, description="A manual_stamps_s entry must be within this of its nearest keyframe's stamp, "
        "otherwise a config error [s].")
    max_distance_m: float = Field(
        0.5, gt=0.0, description="Auto mode: candidate search radius between keyframe positions in the current "
        "world-frame estimate [m].")
    max_angle_deg: float = Field(
        30.0, gt=0.0, le=180.0, description="Auto mode: maximum angle between the optical axes (camera z in the world frame) "
        "of the two keyframes [deg].")
    skip_recent: int = Field(
        10, ge=0, description="Auto mode: the most recent keyframes (odometry neighbours) before the current one "
        "are never candidates [keyframes].")
    max_candidates: int = Field(3, ge=1, description="Auto mode: candidates verified per keyframe, nearest first.")
    entropy_ratio_min: float = Field(
        0.9, ge=0.0, description="Quality test: accept a closure only if the entropy ratio H(closure) / H(odometry "
        "of the later keyframe) reaches this (DVO-SLAM's threshold; dimensionless).")
    consistency_chi2: float = Field(
        CHI2_6DOF_999, gt=0.0, description="Consistency test: maximum Mahalanobis distance squared of the closure's "
        "disagreement with the current estimate, under the compounded odometry plus closure covariance "
        "(default: chi-square 6 dof, 99.9 %).")
    odometry_cov_scale: float = Field(
        1.0, gt=0.0, description="Factor on the odometry covariance compounded in the consistency test (> 1 when "
        "the frontend's covariances are optimistic).")
    verify_manual: bool = Field(
        False, description="Also run the quality and consistency tests on manual closures (false: only "
        "alignment success is required).")


@dataclass
class LoopConstraint:
    i: int  # reference (earlier) keyframe index
    j: int  # target keyframe index
    T_i_j: np.ndarray
    information: np.ndarray  # [v; w]
    entropy_ratio: float
    chi2: float
    kind: str = "loop"


@dataclass
class LoopClosureStats:
    found: int = 0
    accepted: int = 0
    rejected: int = 0
    rejected_by: dict[str, int] = field(default_factory=dict)
    records: list[dict] = field(default_factory=list)

    def as_dict(self) -> dict:
        return {"found": self.found, "accepted": self.accepted, "rejected": self.rejected,
                "rejected_by": dict(self.rejected_by), "records": list(self.records)}


def entropy_ratio(info_closure: np.ndarray, info_odometry: np.ndarray) -> float:
    h_c, h_o = entropy(info_closure), entropy(info_odometry)
    if not np.isfinite(h_c):
        return 0.0
    if not np.isfinite(h_o):
        return float("inf")
    if h_o < 0:
        return h_c / h_o
    return float(np.exp(h_o - h_c))


def _covariance(information: np.ndarray | None, scale: float) -> np.ndarray:
    if information is None:
        return np.eye(6) * LOST_ODOMETRY_VAR
    w, V = np.linalg.eigh(np.asarray(information, dtype=float))
    if w[0] < MIN_INFO_EIG:
        return np.eye(6) * LOST_ODOMETRY_VAR
    return scale * (V / w) @ V.T


def chain_covariance(poses: np.ndarray, i: int, j: int,
                     odometry_information: Sequence[np.ndarray | None], scale: float = 1.0) -> np.ndarray:
    """Covariance (right perturbation of T_i^-1 T_j, [v; w]) compounded from the odometry edges
    (k-1, k), k = i+1..j; ``odometry_information[k]`` belongs to edge (k-1, k)."""
    S = np.zeros((6, 6))
    T_j = poses[j]
    for k in range(i + 1, j + 1):
        A = adjoint(inv_se3(inv_se3(poses[k]) @ T_j))  # Ad((T_k^-1 T_j)^-1)
        S += A @ _covariance(odometry_information[k], scale) @ A.T
    return S


def find_candidates(poses: np.ndarray, j: int, cfg: LoopClosureConfig) -> list[int]:
    """Earlier keyframes near keyframe j (position within max_distance_m, optical axes within
    max_angle_deg), excluding the skip_recent most recent ones; nearest first."""
    last = j - cfg.skip_recent - 1
    if last < 0:
        return []
    P = poses[: last + 1]
    d = np.linalg.norm(P[:, :3, 3] - poses[j][:3, 3], axis=1)
    cos_a = np.clip(P[:, :3, 2] @ poses[j][:3, 2], -1.0, 1.0)
    ok = (d <= cfg.max_distance_m) & (cos_a >= np.cos(np.deg2rad(cfg.max_angle_deg)))
    idx = np.flatnonzero(ok)
    return [int(k) for k in idx[np.argsort(d[idx])][: cfg.max_candidates]]


def verify(i: int, j: int, keyframes: Sequence[Any], poses: np.ndarray,
           odometry_information: Sequence[np.ndarray | None], align: AlignFn,
           cfg: LoopClosureConfig, tests: bool = True, model_error_cov: np.ndarray | None = None
           ) -> tuple[LoopConstraint | None, dict]:
    """Align keyframe j against i and run the quality and consistency tests. ``model_error_cov`` (6x6,
    [v; w]) is added to the closure alignment's covariance (the frontend's model-error term, already in
    the odometry informations)."""
    T_i, T_j = poses[i], poses[j]
    T_init = inv_se3(T_j) @ T_i  # T_t_r = T_j^-1 T_i
    res = align(keyframes[i], keyframes[j], T_init)
    rec: dict[str, Any] = {"i": int(i), "j": int(j)}
    if not getattr(res, "success", False):
        rec.update(accepted=False, reason="alignment")
        return None, rec
    info = np.asarray(res.information, dtype=float)
    if model_error_cov is not None:
        info = add_covariance(info, model_error_cov)
    Z = inv_se3(res.T_t_r)
    info_odo = odometry_information[j] if j < len(odometry_information) else None
    alpha = entropy_ratio(info, info_odo) if info_odo is not None else float("inf")
    e = between_residuals(T_i, T_j, Z)
    S = chain_covariance(poses, i, j, odometry_information, cfg.odometry_cov_scale) \
        + _covariance(info, 1.0)
    chi2 = float(e @ np.linalg.solve(S, e))
    rec.update(entropy_ratio=float(alpha), chi2=chi2)
    if tests and alpha < cfg.entropy_ratio_min:
        rec.update(accepted=False, reason="quality")
        return None, rec
    if tests and chi2 > cfg.consistency_chi2:
        rec.update(accepted=False, reason="consistency")
        return None, rec
    rec.update(accepted=True, reason="")
    return LoopConstraint(int(i), int(j), Z, info, float(alpha), chi2), rec


def record(stats: LoopClosureStats, rec: dict) -> None:
    """Count one verified candidate (its record from :func:`verify`) in the stats."""
    stats.found += 1
    stats.records.append(rec)
    if rec["accepted"]:
        stats.accepted += 1
    else:
        stats.rejected += 1
        stats.rejected_by[rec["reason"]] = stats.rejected_by.get(rec["reason"], 0) + 1


def manual_pairs(keyframes: Sequence[Any], cfg: LoopClosureConfig) -> list[tuple[int, int]]:
    """Keyframe index pairs from ``manual_pairs`` and ``manual_stamps_s`` (nearest stamp)."""
    n = len(keyframes)
    pairs = []
    for a0, b0 in cfg.manual_pairs:
        a, b = (a0 + n if a0 < 0 else a0), (b0 + n if b0 < 0 else b0)
        if not (0 <= a < n and 0 <= b < n) or a == b:
            raise ConfigError(f"loop_closure.manual_pairs: ({a0}, {b0}) not two distinct keyframe "
                              f"indices in 0..{n - 1}")
        pairs.append((min(a, b), max(a, b)))
    if cfg.manual_stamps_s:
        stamps = np.array([float(getattr(kf, "stamp_s")) for kf in keyframes])
        if cfg.manual_stamps_relative:
            stamps = stamps - stamps[0]
        for ta, tb in cfg.manual_stamps_s:
            ka, kb = int(np.argmin(abs(stamps - ta))), int(np.argmin(abs(stamps - tb)))
            for t, k in ((ta, ka), (tb, kb)):
                if abs(stamps[k] - t) > cfg.stamp_tolerance_s:
                    raise ConfigError(f"loop_closure.manual_stamps_s: no keyframe within "
                                      f"{cfg.stamp_tolerance_s} s of {t:.3f} s (nearest {stamps[k]:.3f} s)")
            if ka == kb:
                raise ConfigError(f"loop_closure.manual_stamps_s: ({ta}, {tb}) map to the same keyframe")
            pairs.append((min(ka, kb), max(ka, kb)))
    return pairs


def find_loop_closures(keyframes: Sequence[Any], poses: np.ndarray,
                       odometry_information: Sequence[np.ndarray | None], align: AlignFn,
                       cfg: LoopClosureConfig,
                       on_accept: Callable[[LoopConstraint], np.ndarray | None] | None = None,
                       ) -> tuple[list[LoopConstraint], LoopClosureStats]:
    """All closures of the sequence (``cfg.mode``): manual pairs, or for every keyframe j the
    automatic candidates. ``on_accept(constraint)`` may return updated poses (N,4,4), e.g. after an
    iSAM2 update, which later candidate searches and consistency tests then use."""
    poses = np.array(poses, dtype=float)
    stats = LoopClosureStats()
    out: list[LoopConstraint] = []
    if cfg.mode == "none":
        return out, stats
    if cfg.mode == "manual":
        jobs = [(j, [i]) for i, j in manual_pairs(keyframes, cfg)]
    else:
        jobs = [(j, None) for j in range(len(keyframes))]
    for j, cands in jobs:
        if cands is None:
            cands = find_candidates(poses, j, cfg)
        for i in cands:
            c, rec = verify(i, j, keyframes, poses, odometry_information, align, cfg,
                            tests=cfg.mode == "auto" or cfg.verify_manual)
            record(stats, rec)
            if c is not None:
                out.append(c)
                if on_accept is not None:
                    new = on_accept(c)
                    if new is not None:
                        poses = np.array(new, dtype=float)
    return out, stats

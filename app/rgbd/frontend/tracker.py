"""Keyframe-based direct visual odometry (exercise 4.2 (c)) and a frame-to-frame mode for comparison.

Every frame is aligned against the current keyframe (reference = keyframe, target = frame, so the
alignment gives ``T_c_kf``), initialised by a constant-velocity (or previous-pose) motion prior. A frame
becomes the new keyframe when its pose relative to the keyframe exceeds the shared
:class:`~app.rgbd.frontend.keyframe_policy.KeyframePolicyConfig` thresholds, or when the alignment
reports too little overlap. When the alignment against the keyframe fails, the previous frame (tracked
successfully) is promoted to keyframe and the frame is aligned against it; if that fails too, the
frame takes the motion-prior pose, is counted as lost and starts a new keyframe whose edge is marked
``success=False``.

Output for the pose graph (issue 4): the keyframes (frame index, stamp, ``T_w_c``) and one edge per
consecutive keyframe pair with the measured ``T_to_from`` (maps points of the earlier keyframe's camera
into the later one's: the alignment's ``T_t_r``) and its 6x6 information in [v; w] order for the left
increment (``information_gtsam`` gives GTSAM's [w; v] order for
``BetweenFactorPose3(from, to, Pose3(T_from_to), ...)``). Images are not kept: re-read a keyframe by its
``frame_index`` to align it again (loop closures).
"""
from __future__ import annotations

import time
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import Field

from app.core.config import StrictModel
from app.core.estimator import Estimator, EstimatorResult, StepCallback
from app.rgbd.frontend.keyframe_policy import KeyframePolicyConfig, needs_keyframe
from app.rgbd.frontend.alignment import (
    AlignmentResult,
    DirectAlignmentConfig,
    information_vw_to_wv,
    warm_up,
)
from app.rgbd.frontend.alignment import align as align_pyramids
from app.rgbd.frontend.pyramid import PyramidLevel, build_pyramid
from factors.se3 import inv_se3, project_se3


class TrackingConfig(StrictModel):
    """How frames are tracked (the keyframe thresholds live in KeyframePolicyConfig)."""

    mode: Literal["keyframe", "frame_to_frame"] = Field(
        "keyframe", description="'frame_to_frame': every frame is the reference of the next (comparison)."
    )
    motion_prior: Literal["constant_velocity", "previous_pose"] = Field(
        "constant_velocity", description="Initial guess of each alignment."
    )
    min_overlap_fraction: float = Field(
        0.4, ge=0.0, le=1.0,
        description="Fraction of the keyframe's depth pixels that must warp into the frame; below it the "
        "frame becomes a keyframe (tracking is still accepted if the alignment succeeded).",
    )
    min_success_overlap_fraction: float = Field(
        0.15, ge=0.0, le=1.0, description="Below this overlap an alignment counts as failed."
    )
    fallback_to_previous: bool = Field(
        True, description="On failure against the keyframe, promote the previous frame and retry."
    )


@dataclass
class Keyframe:
    id: int
    frame_index: int
    stamp_s: float
    T_w_c: np.ndarray


@dataclass
class KeyframeEdge:
    """Relative-pose constraint between consecutive keyframes ``from_kf`` -> ``to_kf`` (ids)."""

    from_kf: int
    to_kf: int
    T_to_from: np.ndarray  # maps points of the from-keyframe camera into the to-keyframe camera
    information: np.ndarray  # 6x6, [v; w], left increment of T_to_from; zeros if not success
    success: bool  # False: tracking was lost, T_to_from is the motion prior (no measurement)

    @property
    def T_from_to(self) -> np.ndarray:
        """``inv(T_to_from)`` = ``inv(T_w_from) T_w_to``: GTSAM's BetweenFactorPose3(from, to) measurement."""
        return inv_se3(self.T_to_from)

    @property
    def information_gtsam(self) -> np.ndarray:
        """Information in GTSAM's Pose3 tangent order [w; v] for ``BetweenFactorPose3(from, to, T_from_to)``."""
        return information_vw_to_wv(self.information)


@dataclass
class VOResult:
    stamps_s: np.ndarray  # (N,)
    T_w_c: np.ndarray  # (N, 4, 4) camera-to-world
    step_s: np.ndarray  # (N,) wall-clock seconds per frame (pyramid + alignment(s))
    keyframes: list[Keyframe]
    edges: list[KeyframeEdge]
    frame_kf: np.ndarray  # (N,) id of the keyframe each frame was tracked against (-1 first / lost)
    frame_success: np.ndarray  # (N,) bool
    frame_iterations: np.ndarray  # (N,) residual evaluations of the accepted alignment
    frame_overlap: np.ndarray  # (N,) overlap fraction of the accepted alignment
    tracking_failures: int = 0  # alignments against the keyframe that failed
    fallback_successes: int = 0  # of those, recovered against the previous frame
    lost_frames: int = 0  # frames that got only the motion prior

    @property
    def keyframe_indices(self) -> list[int]:
        return [k.frame_index for k in self.keyframes]


def _motion_prior(T_w_prev: np.ndarray, T_w_prev2: np.ndarray | None, kind: str) -> np.ndarray:
    if kind == "constant_velocity" and T_w_prev2 is not None:
        return project_se3(T_w_prev @ (inv_se3(T_w_prev2) @ T_w_prev))
    return T_w_prev


def _to_gray(img: np.ndarray) -> np.ndarray:
    img = np.asarray(img)
    if img.ndim == 3:
        from app.rgbd.tum import rgb_to_gray

        return rgb_to_gray(img)
    if img.dtype == np.uint8:
        return img.astype(np.float32) / np.float32(255.0)
    return img


def track(
    frames: Iterable[tuple[float, np.ndarray, np.ndarray]],
    K: np.ndarray,
    alignment: DirectAlignmentConfig | None = None,
    keyframes: KeyframePolicyConfig | None = None,
    tracking: TrackingConfig | None = None,
    T_w_c0: np.ndarray | None = None,
    on_step: StepCallback | None = None,
) -> VOResult:
    """Track a sequence of ``(stamp_s, gray, depth_m)`` frames (gray float in one fixed unit, or RGB
    uint8); returns camera poses ``T_w_c``, keyframes and keyframe edges (see the module docstring)."""
    acfg = alignment or DirectAlignmentConfig()
    policy = keyframes or KeyframePolicyConfig()
    tcfg = tracking or TrackingConfig()
    K = np.asarray(K, dtype=float)
    f2f = tcfg.mode == "frame_to_frame"

    def ok(res: AlignmentResult) -> bool:
        return res.success and res.overlap_fraction >= tcfg.min_success_overlap_fraction

    stamps, poses, steps, fkf, fsucc, fit, fov = [], [], [], [], [], [], []
    kfs: list[Keyframe] = []
    edges: list[KeyframeEdge] = []
    n_fail = n_fallback = n_lost = 0
    kf_pyr: list[PyramidLevel] | None = None
    T_w_kf = np.eye(4) if T_w_c0 is None else np.asarray(T_w_c0, dtype=float)
    prev_pyr: list[PyramidLevel] | None = None
    prev_res: AlignmentResult | None = None  # previous frame vs current keyframe
    T_w_prev = T_w_kf
    T_w_prev2: np.ndarray | None = None

    def add_keyframe(i: int, stamp: float, T_w: np.ndarray, res: AlignmentResult | None, T_to_from: np.ndarray) -> None:
        kid = len(kfs)
        if kid > 0:
            good = res is not None and ok(res)
            edges.append(KeyframeEdge(kid - 1, kid, T_to_from.copy(),
                                      res.information.copy() if good else np.zeros((6, 6)), good))
        kfs.append(Keyframe(kid, i, float(stamp), T_w.copy()))

    for i, (stamp, img, depth) in enumerate(frames):
        t0 = time.perf_counter()
        pyr = build_pyramid(_to_gray(img), depth, K, acfg.levels)
        if kf_pyr is None:
            T_w_cur, res, ref_id, success = T_w_kf, None, -1, True
            add_keyframe(i, stamp, T_w_cur, None, np.eye(4))
            kf_pyr, kf_frame, new_kf = pyr, i, False
        else:
            T_w_pred = _motion_prior(T_w_prev, T_w_prev2, tcfg.motion_prior)
            res = align_pyramids(kf_pyr, pyr, acfg, inv_se3(T_w_pred) @ T_w_kf)
            success = ok(res)
            if not success:
                n_fail += 1
                if tcfg.fallback_to_previous and prev_res is not None and kf_frame != i - 1:
                    # promote the previous frame (tracked against the keyframe) and retry against it
                    add_keyframe(i - 1, stamps[-1], T_w_prev, prev_res, prev_res.T_t_r)
                    kf_pyr, kf_frame, T_w_kf = prev_pyr, i - 1, T_w_prev
                    res = align_pyramids(kf_pyr, pyr, acfg, inv_se3(T_w_pred) @ T_w_kf)
                    success = ok(res)
                    n_fallback += int(success)
            if success:
                ref_id = len(kfs) - 1
                T_w_cur = project_se3(T_w_kf @ res.T_r_t)
                new_kf = (f2f or res.overlap_fraction < tcfg.min_overlap_fraction
                          or needs_keyframe(res.T_r_t, policy))
            else:  # lost: the motion prior, and a fresh keyframe without a measured edge
                n_lost += 1
                T_w_cur, ref_id, new_kf = T_w_pred, -1, True
            if new_kf:
                add_keyframe(i, stamp, T_w_cur, res, inv_se3(T_w_cur) @ T_w_kf)
                kf_pyr, kf_frame, T_w_kf = pyr, i, T_w_cur
            prev_res = None if new_kf else res  # the previous frame vs the current keyframe
        prev_pyr = pyr
        T_w_prev2, T_w_prev = T_w_prev if i > 0 else None, T_w_cur
        stamps.append(float(stamp))
        poses.append(T_w_cur)
        steps.append(time.perf_counter() - t0)
        fkf.append(ref_id)
        fsucc.append(success)
        fit.append(res.total_iterations if res is not None else 0)
        fov.append(res.overlap_fraction if res is not None else 1.0)
        if on_step is not None:
            on_step()
    return VOResult(
        stamps_s=np.asarray(stamps), T_w_c=np.asarray(poses).reshape(-1, 4, 4), step_s=np.asarray(steps),
        keyframes=kfs, edges=edges, frame_kf=np.asarray(fkf, dtype=int), frame_success=np.asarray(fsucc, bool),
        frame_iterations=np.asarray(fit, dtype=int), frame_overlap=np.asarray(fov),
        tracking_failures=n_fail, fallback_successes=n_fallback, lost_frames=n_lost,
    )


def _frames_and_K(sequence: Any, K: np.ndarray | None) -> tuple[Iterable, np.ndarray]:
    """(frames, K) from a tuple ``(frames, K)``, an object with ``.frames()`` and ``.K`` (TumSequence),
    or a plain iterable of frames with K given to the estimator."""
    if isinstance(sequence, tuple) and len(sequence) == 2 and np.asarray(sequence[1]).shape == (3, 3):
        return sequence[0], np.asarray(sequence[1], dtype=float)
    if hasattr(sequence, "frames") and hasattr(sequence, "K"):
        return sequence.frames(), np.asarray(sequence.K, dtype=float)
    if K is None:
        raise TypeError("sequence must be (frames, K), have .frames() and .K, or K must be given to DirectVO")
    return sequence, np.asarray(K, dtype=float)


class DirectVO(Estimator):
    """Estimator wrapper of :func:`track` (kind ``direct_vo``).

    ``cfg`` is any object with ``name``, ``alignment`` (DirectAlignmentConfig), ``keyframes``
    (KeyframePolicyConfig or None) and optionally ``tracking`` (TrackingConfig) — the RGB-D family's
    ``DirectVOEstimatorConfig``. The full :class:`VOResult` of the last run is kept in ``last_vo``.
    """

    kind = "direct_vo"

    def __init__(self, cfg: Any, K: np.ndarray | None = None) -> None:
        super().__init__(cfg.name)
        self.cfg = cfg
        self.K = K
        self.last_vo: VOResult | None = None

    def run(self, sequence: Any, on_step: StepCallback | None = None, T_w_c0: np.ndarray | None = None) -> EstimatorResult:
        frames, K = _frames_and_K(sequence, self.K)
        jit_s = warm_up()  # kernel loading is not a per-frame cost: keep it out of fps and step times
        t0 = time.perf_counter()
        tracking = getattr(self.cfg, "tracking", None)
        vo = track(frames, K, self.cfg.alignment, self.cfg.keyframes, tracking, T_w_c0, on_step)
        runtime = time.perf_counter() - t0
        self.last_vo = vo
        acfg = self.cfg.alignment
        return EstimatorResult(
            name=self.name, kind=self.kind, stamps_s=vo.stamps_s, poses=vo.T_w_c, step_s=vo.step_s,
            runtime_s=runtime, step_unit="frame",
            extra={
                "mode": (tracking or TrackingConfig()).mode,
                "finest_level": acfg.finest_level,
                "keyframes": len(vo.keyframes),
                "keyframe_indices": vo.keyframe_indices,
                "tracking_failures": vo.tracking_failures,
                "fallback_successes": vo.fallback_successes,
                "lost_frames": vo.lost_frames,
                "mean_iterations": float(np.mean(vo.frame_iterations[1:])) if len(vo.stamps_s) > 1 else 0.0,
                "jit_warmup_s": jit_s,
            },
        )

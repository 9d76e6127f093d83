"""Keyframe-based direct visual odometry (exercise 4.2 (c)) and a frame-to-frame mode for comparison.

Every frame is aligned against the current keyframe (reference = keyframe, target = frame, so the
alignment gives ``T_c_kf``), initialised by a constant-velocity (or previous-pose) motion prior. A frame
becomes the new keyframe when its pose relative to the keyframe exceeds the shared
:class:`~app.rgbd.frontend.keyframe_policy.KeyframePolicyConfig` thresholds, or when the alignment
reports too little overlap. When the alignment against the keyframe fails, the previous frame (tracked
successfully) is promoted to keyframe and the frame is aligned against it; if that fails too, the
frame takes the motion-prior pose, is counted as lost and starts a new keyframe whose edge is marked
``success=False``.

Output for the pose graph: the keyframes (frame index, stamp, ``T_w_c``) and one edge per
consecutive keyframe pair with the measured ``T_to_from`` (maps points of the earlier keyframe's camera
into the later one's: the alignment's ``T_t_r``) and its 6x6 information in [v; w] order for the left
increment (``information_gtsam`` gives GTSAM's [w; v] order for
``BetweenFactorPose3(from, to, Pose3(T_from_to), ...)``). Images are not kept: re-read a keyframe by its
``frame_index`` to align it again (loop closures).
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import Field

from app.core.config import StrictModel
from app.core.estimator import Estimator, EstimatorResult
from app.rgbd.frontend.keyframe_policy import KeyframePolicyConfig, needs_keyframe
from app.rgbd.frontend.alignment import (
    AlignmentResult,
    DirectAlignmentConfig,
    information_vw_to_wv,
)
from app.rgbd.frontend.alignment import align as align_pyramids
from app.rgbd.frontend.pyramid import PyramidLevel, build_pyramid
from app.rgbd.measurements import frames_of, intrinsics_of
from app.rgbd.frontend.covariance import entropy
from factors.between import between_residuals_and_jacobians
from factors.se3 import exp_se3, inv_se3, project_se3

WINDOW_GN_ITERATIONS = 5  # Gauss-Newton on one free pose from a few relative poses: converges in 2-3
WINDOW_GN_STEP_TOL = 1e-9  # [m, rad]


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
    window_keyframes: int = Field(
        0, ge=0, description="Windowed refinement: a new keyframe is also aligned against up to this many "
        "keyframes before its predecessor, and its pose is re-estimated from all these alignments and the "
        "odometry one (the earlier keyframes fixed; Gauss-Newton on the between residuals weighted by each "
        "alignment's information); later frames are tracked from the refined pose. 0 = off.")
    decode_at_finest_level: bool = Field(
        True, description="Frames of a sequence on disk are decoded at the finest aligned level "
        "(alignment.finest_level; 1 = 320x240 for 640x480 input) instead of full resolution: a JPEG colour "
        "image by libjpeg's reduced-size decoding (grey within ~0.3 grey levels of the 2x2 means on average), "
        "a PNG colour image and the depth decoded (and registered) at full size and halved by the pyramid's "
        "means; the finer levels, which the alignment never reads, are not built. False = decode full "
        "resolution and build the pyramid from it. Frames given in memory are always full resolution.")
    keyframe_entropy_ratio: float | None = Field(
        None, gt=0.0, le=1.0, description="DVO-SLAM's keyframe test, in addition to the keyframe thresholds: "
        "a frame becomes a keyframe when the differential entropy of its alignment against the keyframe, "
        "divided by that of the first frame tracked against the keyframe, drops below this (raw information "
        "of the alignment, so both entropies are negative and the ratio falls as the estimate gets less "
        "certain); null = off.")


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


class Tracker:
    """Frame-to-keyframe tracking state; :meth:`step` takes one ``(stamp_s, gray, depth_m)`` frame (gray
    float in one fixed unit, or RGB uint8), :meth:`result` gives poses, keyframes and keyframe edges (see
    the module docstring). ``T_w_c0`` is the first frame's pose (identity: the estimate's own frame)."""

    def __init__(self, K: np.ndarray, alignment: DirectAlignmentConfig | None = None,
                 keyframes: KeyframePolicyConfig | None = None, tracking: TrackingConfig | None = None,
                 T_w_c0: np.ndarray | None = None) -> None:
        self.acfg = alignment or DirectAlignmentConfig()
        self.policy = keyframes or KeyframePolicyConfig()
        self.tcfg = tracking or TrackingConfig()
        self.K = np.asarray(K, dtype=float)
        self.stamps: list[float] = []
        self.poses: list[np.ndarray] = []
        self.fkf: list[int] = []
        self.fsucc: list[bool] = []
        self.fit: list[int] = []
        self.fov: list[float] = []
        self.kfs: list[Keyframe] = []
        self.edges: list[KeyframeEdge] = []
        self.n_fail = self.n_fallback = self.n_lost = 0
        self.kf_pyr: list[PyramidLevel] | None = None
        self.kf_frame = -1
        self.T_w_kf = np.eye(4) if T_w_c0 is None else np.asarray(T_w_c0, dtype=float)
        self.prev_pyr: list[PyramidLevel] | None = None
        self.prev_res: AlignmentResult | None = None  # previous frame vs current keyframe
        self.T_w_prev = self.T_w_kf
        self.T_w_prev2: np.ndarray | None = None
        self.kf_entropy: float | None = None  # entropy of the first frame tracked against the keyframe
        self.window: list[tuple[np.ndarray, list[PyramidLevel]]] = []  # (T_w_kf, pyramid) of earlier keyframes
        self.window_edges = 0  # accepted extra alignments of the windowed refinement

    def _ok(self, res: AlignmentResult) -> bool:
        return res.success and res.overlap_fraction >= self.tcfg.min_success_overlap_fraction

    def _refine_in_window(self, pyr: list[PyramidLevel], T_w_new: np.ndarray, res: AlignmentResult
                          ) -> np.ndarray:
        """Pose of a new keyframe from its odometry alignment ``res`` (against the current keyframe) and
        alignments against the earlier keyframes of the window (see TrackingConfig.window_keyframes)."""
        meas = [(self.T_w_kf, inv_se3(res.T_t_r), res.information)]
        for T_w_m, pyr_m in self.window:
            r = align_pyramids(pyr_m, pyr, self.acfg, inv_se3(T_w_new) @ T_w_m)
            if self._ok(r):
                meas.append((T_w_m, inv_se3(r.T_t_r), r.information))
                self.window_edges += 1
        if len(meas) == 1:
            return T_w_new
        T = T_w_new
        for _ in range(WINDOW_GN_ITERATIONS):
            A, b = np.zeros((6, 6)), np.zeros(6)
            for T_w_m, Z, info in meas:
                r, _, J = between_residuals_and_jacobians(T_w_m, T, Z)
                A += J.T @ info @ J
                b += J.T @ info @ r
            try:
                delta = -np.linalg.solve(A, b)
            except np.linalg.LinAlgError:
                return T_w_new
            T = project_se3(exp_se3(delta) @ T)
            if np.linalg.norm(delta) < WINDOW_GN_STEP_TOL:
                break
        return T

    def _entropy_drop(self, res: AlignmentResult) -> bool:
        """keyframe_entropy_ratio test (see TrackingConfig); the first frame after a keyframe sets the
        reference entropy and never triggers."""
        lim = self.tcfg.keyframe_entropy_ratio
        if lim is None:
            return False
        h = entropy(res.information_raw)
        if self.kf_entropy is None:
            self.kf_entropy = h
            return False
        return bool(self.kf_entropy < 0 and h / self.kf_entropy < lim)

    def _add_keyframe(self, i: int, stamp: float, T_w: np.ndarray, res: AlignmentResult | None,
                      T_to_from: np.ndarray) -> None:
        kid = len(self.kfs)
        if kid > 0:
            good = res is not None and self._ok(res)
            self.edges.append(KeyframeEdge(kid - 1, kid, T_to_from.copy(),
                                           res.information.copy() if good else np.zeros((6, 6)), good))
        self.kfs.append(Keyframe(kid, i, float(stamp), T_w.copy()))

    def step(self, stamp: float, img: np.ndarray, depth: np.ndarray, level: int = 0) -> np.ndarray:
        """Track the next frame; returns its pose ``T_w_c``. ``level``: the images are that pyramid level
        of the frame (decoded at reduced size; K stays the full-resolution one), at most finest_level."""
        acfg, tcfg = self.acfg, self.tcfg
        if level > acfg.finest_level:
            raise ValueError(f"frame at pyramid level {level} is coarser than finest_level {acfg.finest_level}")
        i = len(self.stamps)
        pyr = build_pyramid(_to_gray(img), depth, self.K, acfg.levels, first_level=level)
        if self.kf_pyr is None:
            T_w_cur, res, ref_id, success = self.T_w_kf, None, -1, True
            self._add_keyframe(i, stamp, T_w_cur, None, np.eye(4))
            self.kf_pyr, self.kf_frame = pyr, i
        else:
            T_w_pred = _motion_prior(self.T_w_prev, self.T_w_prev2, tcfg.motion_prior)
            res = align_pyramids(self.kf_pyr, pyr, acfg, inv_se3(T_w_pred) @ self.T_w_kf)
            success = self._ok(res)
            if not success:
                self.n_fail += 1
                if tcfg.fallback_to_previous and self.prev_res is not None and self.kf_frame != i - 1:
                    # promote the previous frame (tracked against the keyframe) and retry against it
                    self._add_keyframe(i - 1, self.stamps[-1], self.T_w_prev, self.prev_res, self.prev_res.T_t_r)
                    self.kf_pyr, self.kf_frame, self.T_w_kf = self.prev_pyr, i - 1, self.T_w_prev
                    res = align_pyramids(self.kf_pyr, pyr, acfg, inv_se3(T_w_pred) @ self.T_w_kf)
                    success = self._ok(res)
                    self.n_fallback += int(success)
            if success:
                ref_id = len(self.kfs) - 1
                T_w_cur = project_se3(self.T_w_kf @ res.T_r_t)
                new_kf = (tcfg.mode == "frame_to_frame" or res.overlap_fraction < tcfg.min_overlap_fraction
                          or needs_keyframe(res.T_r_t, self.policy) or self._entropy_drop(res))
            else:  # lost: the motion prior, and a fresh keyframe without a measured edge
                self.n_lost += 1
                T_w_cur, ref_id, new_kf = T_w_pred, -1, True
            if new_kf:
                T_to_from = inv_se3(T_w_cur) @ self.T_w_kf
                if success and tcfg.window_keyframes > 0:
                    # the edge keeps its own measurement; the keyframe pose is the refined one
                    T_to_from = res.T_t_r
                    T_w_cur = self._refine_in_window(pyr, T_w_cur, res)
                self._add_keyframe(i, stamp, T_w_cur, res, T_to_from)
                self.window = (self.window + [(self.T_w_kf, self.kf_pyr)])[-tcfg.window_keyframes:] \
                    if tcfg.window_keyframes > 0 else []
                self.kf_pyr, self.kf_frame, self.T_w_kf = pyr, i, T_w_cur
                self.kf_entropy = None
            self.prev_res = None if new_kf else res  # the previous frame vs the current keyframe
        self.prev_pyr = pyr
        self.T_w_prev2, self.T_w_prev = self.T_w_prev if i > 0 else None, T_w_cur
        self.stamps.append(float(stamp))
        self.poses.append(T_w_cur)
        self.fkf.append(ref_id)
        self.fsucc.append(success)
        self.fit.append(res.total_iterations if res is not None else 0)
        self.fov.append(res.overlap_fraction if res is not None else 1.0)
        return T_w_cur

    def result(self) -> VOResult:
        return VOResult(
            stamps_s=np.asarray(self.stamps), T_w_c=np.asarray(self.poses).reshape(-1, 4, 4),
            keyframes=list(self.kfs), edges=list(self.edges), frame_kf=np.asarray(self.fkf, dtype=int),
            frame_success=np.asarray(self.fsucc, bool), frame_iterations=np.asarray(self.fit, dtype=int),
            frame_overlap=np.asarray(self.fov), tracking_failures=self.n_fail,
            fallback_successes=self.n_fallback, lost_frames=self.n_lost,
        )


def track(
    frames: Iterable[tuple[float, np.ndarray, np.ndarray]],
    K: np.ndarray,
    alignment: DirectAlignmentConfig | None = None,
    keyframes: KeyframePolicyConfig | None = None,
    tracking: TrackingConfig | None = None,
    T_w_c0: np.ndarray | None = None,
) -> VOResult:
    """Track a whole sequence of ``(stamp_s, gray, depth_m)`` frames with a :class:`Tracker`."""
    tracker = Tracker(K, alignment, keyframes, tracking, T_w_c0)
    for stamp, img, depth in frames:
        tracker.step(stamp, img, depth)
    return tracker.result()


class DirectVO(Estimator):
    """Estimator on :class:`Tracker` (kind ``direct_vo``): one tracking step per frame, no back end.

    ``cfg`` is any object with ``name``, ``alignment`` (DirectAlignmentConfig), ``keyframes``
    (KeyframePolicyConfig or None) and optionally ``tracking`` (TrackingConfig) -- the RGB-D family's
    ``DirectVOEstimatorConfig``. ``T_w_c0`` is the first frame's pose (default identity). Frames are
    decoded in :meth:`frames` (the pipeline's ``read_s``); a step is pyramid + alignment(s). The full
    :class:`VOResult` of the last run is kept in ``last_vo``. The numba kernels are loaded by the caller
    (:func:`app.rgbd.frontend.alignment.warm_up`) or on the first step.
    """

    kind = "direct_vo"

    def __init__(self, cfg: Any, K: np.ndarray | None = None, T_w_c0: np.ndarray | None = None) -> None:
        super().__init__(cfg.name)
        self.cfg = cfg
        self.K = K
        self.T_w_c0 = None if T_w_c0 is None else np.asarray(T_w_c0, dtype=float)
        self.tracking: TrackingConfig = getattr(cfg, "tracking", None) or TrackingConfig()
        self.tracker: Tracker | None = None
        self.last_vo: VOResult | None = None
        self.input_level = 0  # pyramid level of the frames from frames() (set there)

    def frames(self, sequence: Any) -> Iterable:
        """The frames :meth:`step` takes: at the finest aligned level (``tracking.decode_at_finest_level``)
        when the sequence can decode at a level (``read_frame_at_level``: RgbdFrames), else full size."""
        level = self.cfg.alignment.finest_level if self.tracking.decode_at_finest_level else 0
        if level > 0 and hasattr(sequence, "read_frame_at_level"):
            self.input_level = level
            return sequence.frames(level=level)
        self.input_level = 0
        return frames_of(sequence)

    def start(self, sequence: Any) -> None:
        self.tracker = Tracker(intrinsics_of(sequence, self.K), self.cfg.alignment, self.cfg.keyframes, self.tracking, self.T_w_c0)
        self.last_vo = None

    def step(self, k: int, frame: Any) -> None:
        stamp, img, depth = frame
        self.tracker.step(stamp, img, depth, self.input_level)

    def finish(self) -> EstimatorResult:
        vo = self.last_vo = self.tracker.result()
        return EstimatorResult(
            name=self.name, kind=self.kind, stamps_s=vo.stamps_s, poses=vo.T_w_c, step_unit="frame",
            extra={
                "mode": self.tracking.mode,
                "finest_level": self.cfg.alignment.finest_level,
                "keyframes": len(vo.keyframes),
                "keyframe_indices": vo.keyframe_indices,
                "tracking_failures": vo.tracking_failures,
                "fallback_successes": vo.fallback_successes,
                "lost_frames": vo.lost_frames,
                "window_edges": self.tracker.window_edges,
                "mean_iterations": float(np.mean(vo.frame_iterations[1:])) if len(vo.stamps_s) > 1 else 0.0,
            },
        )

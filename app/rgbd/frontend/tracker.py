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

Model error (``TrackingConfig.model_error``): with the windowed refinement on, each window alignment's
disagreement with the chain of odometry alignments is recorded (:class:`WindowDisagreement`); an additive
per-alignment covariance ``Q`` estimated from them (:func:`estimate_model_error`) is added to every edge's
covariance when the result is taken (docs/rgbd_covariance.md, section 4).
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field, replace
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
from app.rgbd.frontend.vignetting import VignettingConfig, correct_gray, gain_image
from app.rgbd.measurements import frames_of, intrinsics_of
from app.rgbd.frontend.covariance import add_covariance, covariance_of, entropy
from factors.between import between_residuals_and_jacobians
from factors.se3 import adjoint, exp_se3, inv_se3, log_se3, project_se3

WINDOW_GN_ITERATIONS = 5  # Gauss-Newton on one free pose from a few relative poses: converges in 2-3
WINDOW_GN_STEP_TOL = 1e-9  # [m, rad]
_V, _W = slice(0, 3), slice(3, 6)  # translation / rotation blocks of a [v; w] tangent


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
    model_error: Literal["none", "window"] = Field(
        "window", description="Model-error term added to the covariance of every keyframe edge (and, in the "
        "pose graph, of every closure alignment): 'window' = an additive per-alignment covariance "
        "diag(q_t I3, q_r I3) [m^2, rad^2] estimated from the data, by the method of moments, from the "
        "disagreement of the windowed refinement's redundant alignments (each against an earlier keyframe) "
        "with the chain of odometry alignments, relative to the covariance they claim "
        "(docs/rgbd_covariance.md, model-error term); it needs window_keyframes > 0 (without a window there "
        "is nothing to estimate it from and it is zero). 'none' = the alignment's information alone.")
    vignetting: VignettingConfig = Field(
        default_factory=VignettingConfig, description="Colour-camera vignetting correction: each grey image "
        "is divided by the radial gain V(r) at the level it is decoded at, before its pyramid is built "
        "(app.rgbd.frontend.vignetting; the coefficients estimated from the sequence, no ground truth). "
        "mode 'off' (default) = the images as decoded. The pose graph divides its loop-closure re-reads of "
        "keyframes by the same gain.")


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
class WindowDisagreement:
    """One redundant alignment of the windowed refinement (window keyframe ``from_kf`` -> new keyframe
    ``to_kf``, measurement ``Z ~ T_from_to``) against the chain of odometry alignments between them.

    ``residual = log(Z^-1 T_chain)`` (right perturbation at the new keyframe, [v; w]); ``covariance`` is
    what the alignments claim for it, ``Sigma_Z + sum_k A_k Sigma_k A_k^T``; ``adjoints`` (L, 6, 6) map
    the error of each of the L alignments involved (the window alignment first, then the chain's edges)
    into the residual's frame, so that a per-alignment model error Q adds ``sum_a A_a Q A_a^T``."""

    from_kf: int
    to_kf: int
    residual: np.ndarray
    covariance: np.ndarray
    adjoints: np.ndarray


def window_disagreement(from_kf: int, to_kf: int, Z_m_n: np.ndarray, info_m: np.ndarray,
                        chain: list[tuple[np.ndarray, np.ndarray]]) -> WindowDisagreement | None:
    """Disagreement of the alignment ``Z_m_n`` (information ``info_m``) with the chain of alignments
    ``chain = [(T_{k-1,k}, information_k), ...]`` from keyframe m to the new keyframe n (in order); None
    if an information is singular (lost edge)."""
    covs = [covariance_of(info_m)] + [covariance_of(info) for _, info in chain]
    if any(c is None for c in covs):
        return None
    T_m_n = np.eye(4)
    for T, _ in chain:
        T_m_n = T_m_n @ T
    # the error of edge k, exp(e_k) after T_{k-1,k}, moves to the chain's end as Ad(P_k^-1) e_k with
    # P_k = T_{k,n} the rest of the chain; the window alignment's error enters as -e_m
    A = [-np.eye(6)]
    P = np.eye(4)
    for T, _ in reversed(chain):
        A.append(adjoint(inv_se3(P)))
        P = T @ P
    A = np.stack([A[0]] + A[1:][::-1])
    S = sum(a @ c @ a.T for a, c in zip(A, covs))
    r = log_se3(inv_se3(Z_m_n) @ T_m_n)
    return WindowDisagreement(int(from_kf), int(to_kf), r, S, A)


def estimate_model_error(samples: list[WindowDisagreement]) -> tuple[float, float]:
    """Per-alignment model-error variances ``(q_t [m^2], q_r [rad^2])`` of an additive covariance
    ``Q = diag(q_t I3, q_r I3)``, by the method of moments on the window disagreements: with
    ``E[r r^T] = Sigma + sum_a A_a Q A_a^T`` the translation and rotation blocks' traces give

        sum |r_w|^2 - tr Sigma_ww = q_r sum tr(B_r)_ww
        sum |r_v|^2 - tr Sigma_vv = q_t sum tr(B_t)_vv + q_r sum tr(B_r)_vv,

    ``B_t = sum_a A_a diag(I3, 0) A_a^T``, ``B_r = sum_a A_a diag(0, I3) A_a^T`` (summed over samples;
    a translation error never enters the rotation block). Each is clipped at 0: a claimed covariance
    that already explains the spread adds nothing. (0, 0) without samples."""
    if not samples:
        return 0.0, 0.0
    Dt, Dr = np.diag([1.0, 1, 1, 0, 0, 0]), np.diag([0.0, 0, 0, 1, 1, 1])
    ex_v = ex_w = bt_vv = br_vv = br_ww = 0.0
    for s in samples:
        Bt = np.einsum("aij,jk,alk->il", s.adjoints, Dt, s.adjoints)
        Br = np.einsum("aij,jk,alk->il", s.adjoints, Dr, s.adjoints)
        ex_v += float(s.residual[_V] @ s.residual[_V] - np.trace(s.covariance[_V, _V]))
        ex_w += float(s.residual[_W] @ s.residual[_W] - np.trace(s.covariance[_W, _W]))
        bt_vv += float(np.trace(Bt[_V, _V]))
        br_vv += float(np.trace(Br[_V, _V]))
        br_ww += float(np.trace(Br[_W, _W]))
    q_r = max(0.0, ex_w / br_ww)
    q_t = max(0.0, (ex_v - q_r * br_vv) / bt_vv)
    return q_t, q_r


def model_error_covariance(q_t: float, q_r: float) -> np.ndarray:
    """``diag(q_t I3, q_r I3)``, [v; w]."""
    return np.diag([q_t] * 3 + [q_r] * 3)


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
    # the windowed refinement's redundant alignments against the odometry chain, and the model-error
    # covariance estimated from them (tracking.model_error; zeros = none), already in the edges' information
    window_disagreements: list[WindowDisagreement] = field(default_factory=list)
    model_error_cov: np.ndarray = field(default_factory=lambda: np.zeros((6, 6)))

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
        # (T_w_kf, pyramid, keyframe id) of earlier keyframes
        self.window: list[tuple[np.ndarray, list[PyramidLevel], int]] = []
        self.disagreements: list[WindowDisagreement] = []
        self.window_edges = 0  # accepted extra alignments of the windowed refinement
        self._gains: dict[tuple[int, int, int], np.ndarray] = {}  # vignetting gain per (h, w, level)

    def _gray(self, img: np.ndarray, level: int) -> np.ndarray:
        """The frame's grey image, divided by the vignetting gain when ``tracking.vignetting`` is on."""
        gray = _to_gray(img)
        vcfg = self.tcfg.vignetting
        if vcfg.mode == "off":
            return gray
        key = (gray.shape[0], gray.shape[1], level)
        if key not in self._gains:
            self._gains[key] = gain_image(gray.shape, self.K, level, vcfg)
        return correct_gray(gray, self._gains[key])

    def _ok(self, res: AlignmentResult) -> bool:
        return res.success and res.overlap_fraction >= self.tcfg.min_success_overlap_fraction

    def _refine_in_window(self, pyr: list[PyramidLevel], T_w_new: np.ndarray, res: AlignmentResult
                          ) -> np.ndarray:
        """Pose of a new keyframe from its odometry alignment ``res`` (against the current keyframe) and
        alignments against the earlier keyframes of the window (see TrackingConfig.window_keyframes)."""
        meas = [(self.T_w_kf, inv_se3(res.T_t_r), res.information)]
        new_id = len(self.kfs)
        for T_w_m, pyr_m, m_id in self.window:
            r = align_pyramids(pyr_m, pyr, self.acfg, inv_se3(T_w_new) @ T_w_m)
            if self._ok(r):
                meas.append((T_w_m, inv_se3(r.T_t_r), r.information))
                self.window_edges += 1
                self._record_disagreement(m_id, new_id, inv_se3(r.T_t_r), r.information, res)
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

    def _record_disagreement(self, m_id: int, new_id: int, Z_m_n: np.ndarray, info_m: np.ndarray,
                             res: AlignmentResult) -> None:
        """Window alignment m -> new against the chain of odometry alignments m -> ... -> current keyframe
        -> new (the model-error estimate's data); skipped when an edge of the chain was lost."""
        by_to = {e.to_kf: e for e in self.edges}
        chain = []
        for k in range(m_id + 1, new_id):
            e = by_to.get(k)
            if e is None or not e.success or e.from_kf != k - 1:
                return
            chain.append((e.T_from_to, e.information))
        chain.append((inv_se3(res.T_t_r), res.information))
        d = window_disagreement(m_id, new_id, Z_m_n, info_m, chain)
        if d is not None:
            self.disagreements.append(d)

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
        pyr = build_pyramid(self._gray(img, level), depth, self.K, acfg.levels, first_level=level)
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
                self.window = (self.window + [(self.T_w_kf, self.kf_pyr, len(self.kfs) - 2)])[-tcfg.window_keyframes:] \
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
        """Poses, keyframes and edges so far; with ``tracking.model_error: window`` the model-error
        covariance is estimated from all window disagreements so far and added to every edge."""
        Q = np.zeros((6, 6))
        edges = list(self.edges)
        if self.tcfg.model_error == "window":
            Q = model_error_covariance(*estimate_model_error(self.disagreements))
            edges = [replace(e, information=add_covariance(e.information, Q)) if e.success else e for e in edges]
        return VOResult(
            stamps_s=np.asarray(self.stamps), T_w_c=np.asarray(self.poses).reshape(-1, 4, 4),
            keyframes=list(self.kfs), edges=edges, frame_kf=np.asarray(self.fkf, dtype=int),
            frame_success=np.asarray(self.fsucc, bool), frame_iterations=np.asarray(self.fit, dtype=int),
            frame_overlap=np.asarray(self.fov), tracking_failures=self.n_fail,
            fallback_successes=self.n_fallback, lost_frames=self.n_lost,
            window_disagreements=list(self.disagreements), model_error_cov=Q,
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
                "window_disagreements": len(vo.window_disagreements),
                "model_error_sigma_t_m": float(np.sqrt(vo.model_error_cov[0, 0])),
                "model_error_sigma_r_deg": float(np.degrees(np.sqrt(vo.model_error_cov[3, 3]))),
                "mean_iterations": float(np.mean(vo.frame_iterations[1:])) if len(vo.stamps_s) > 1 else 0.0,
            },
        )

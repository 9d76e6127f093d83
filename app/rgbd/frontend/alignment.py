"""Direct RGB-D image alignment (exercise 3.2 / 4.2 (b)): coarse-to-fine photometric (+ depth) Gauss–Newton
or Levenberg–Marquardt over SE(3) with robust weights.

API for the VO and the pose graph::

    ref = build_pyramid(gray_r, depth_r, K)        # app.rgbd.frontend.pyramid
    tgt = build_pyramid(gray_t, depth_t, K)
    res = align(ref, tgt, DirectAlignmentConfig(), T_init=None)
    res.T_t_r        # 4x4, maps reference-camera points into the target camera
    res.xi           # log(T_t_r) = [v; w]  (T_t_r = exp_se3(xi))
    res.information  # 6x6 information of the left increment delta, [v; w] order
    res.information_gtsam  # same, reordered to GTSAM's Pose3 tangent [w; v]
    gtsam_between_factor(res, key_ref, key_target)  # ready-made BetweenFactorPose3

Uncertainty convention. The estimate is perturbed as ``T_t_r <- exp(delta^) T_t_r``, delta = [v; w]. The raw
information ``H`` is ``sum_i w_i J_i^T J_i / sigma^2`` of the final normal equations at the finest processed
level, residuals normalised by their robust scale sigma (the Fisher information of independent pixels
under the fitted noise model); the returned ``information`` is by default the block sandwich ``H S^-1 H``
(app/rgbd/frontend/covariance.py) times the model-error factor ``information_scale``
(docs/rgbd_covariance.md). Because
``exp(delta^) T_t_r = (T_r_t exp(-delta^))^-1``, the same matrix is the information of GTSAM's
right-perturbation ``T_r_t exp(xi^)`` of the relative pose ``T_r_t = inv(T_t_r)`` — which is what
``BetweenFactorPose3(key_ref, key_target, T_r_t, model)`` measures — up to the order of the tangent
coordinates: GTSAM's Pose3 tangent is [w; v], hence :func:`information_vw_to_wv`.

Pixels are not independent (interpolation, blur, unmodelled effects), so the raw information is
optimistic (~1000x in chi2 on rendered keyframe edges); the sandwich counts correlated pixels and the
factor the model error the pair's residuals do not show.
"""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numba
import numpy as np
from pydantic import Field, model_validator

from app.core.config import StrictModel
from app.rgbd.frontend.covariance import CalibratedInformation, sandwich_information
from app.rgbd.frontend.pyramid import PyramidLevel
from app.rgbd.frontend.radial_weights import RadialWeightConfig, inverse_scale, points_radius
from factors import photometric as ph
from factors.gtsam_adapters import between_factor
from factors.gtsam_adapters import reorder_vw_wv as information_vw_to_wv  # the name the frontend uses
from factors.se3 import exp_se3, inv_se3, log_se3, project_se3

_ROBUST_KIND = {"none": ph.ROBUST_NONE, "huber": ph.ROBUST_HUBER, "student_t": ph.ROBUST_STUDENT_T}
_MAD_TO_SIGMA = 1.4826  # sigma of a Gaussian = 1.4826 * median absolute deviation
# model-error factor of the information (docs/rgbd_covariance.md): 6 / the mean chi2 of 10-keyframe chains of
# the synthetic fr2/desk sequence (994 frames, 176 keyframes) under the block sandwich. It depends on the pixels
# aligned (fewer pixels: a smaller H, the same error), so it is calibrated per selection:
# every pixel (pixel_fraction 1): chi2/6 = 78 for single edges and 220 for chains of 10 edges (errors of
# consecutive edges are correlated); 1/220 makes the keyframe NEES 3.5 (manual closures) / 4.7 (automatic)
INFORMATION_SCALE_EVERY_PIXEL = 1.0 / 220.0
# the default selection (pixel_fraction 0.5 on pixel_selection_levels 2, pixel_block_px 16), same sequence, same
# procedure with the windowed refinement of the shipped config (window_keyframes 3): chi2/6 = 43.5 for chains
# of 10 edges (22.6 single edges; every pixel in the same run 182.8), section 3 "Recalibration"
INFORMATION_SCALE = 1.0 / 43.5


class DirectAlignmentConfig(StrictModel):
    """Configuration of :func:`align`. Levels: 0 = input resolution (640x480), 1 = 320x240, ..."""

    levels: int = Field(5, ge=1, le=10, description="Pyramid levels built by callers (build_pyramid).")
    finest_level: int = Field(1, ge=0, description="Finest level processed (1 = 320x240 for 640x480 input).")
    coarsest_level: int = Field(4, ge=0, description="Coarsest level processed (clamped to the pyramid).")
    max_iterations: int = Field(30, ge=1, description="Cap on residual evaluations per level.")
    step_tol: float = Field(
        1e-3, gt=0.0, description="Converged when the update norm |delta| (m and rad mixed) is below this "
        "(7-Scenes VO, 300 frames: 9.3 evaluations per frame at 1e-3 vs 16.1 at 1e-4, ATE 2.181 vs 2.178 cm)."
    )
    rel_cost_tol: float = Field(
        1e-4, ge=0.0, description="Converged when the cost decreases by less than this fraction."
    )
    solver: Literal["gauss_newton", "levenberg_marquardt"] = Field(
        "gauss_newton", description="'gauss_newton' = full Gauss-Newton steps on the SE(3) increment; "
        "'levenberg_marquardt' = damped steps (H + lambda diag H), rejected when the cost rises (slower, "
        "more iterations; can help from far initial guesses).")
    lm_lambda_init: float = Field(1e-4, gt=0.0, description="LM damping: H + lambda * diag(H).")
    lm_lambda_factor: float = Field(10.0, gt=1.0, description="LM: lambda *= this on a rejected step, /= on accept.")
    robust: Literal["none", "huber", "student_t"] = Field(
        "student_t", description="Robust weights of the photometric (and depth) residuals (IRLS): 'none' = "
        "least squares, 'huber' = Huber with threshold huber_k, 'student_t' = DVO's t-distribution weights "
        "with student_t_nu degrees of freedom and a fitted scale.")
    huber_k: float = Field(
        1.345, gt=0.0, description="Huber threshold in units of the robust residual scale (1.4826 MAD)."
    )
    student_t_nu: float = Field(5.0, gt=0.0, description="Student-t degrees of freedom (DVO: 5).")
    scale_max_iterations: int = Field(20, ge=1, description="Student-t scale fixed-point iterations.")
    scale_rel_tol: float = Field(1e-3, gt=0.0, description="Student-t scale convergence (relative variance).")
    occlusion_rel_tol: float = Field(
        ph.OCCLUSION_REL_TOL, ge=0.0, description="Occlusion gate: a warped pixel is dropped when a target "
        "pixel its bilinear look-up reads has a valid depth off the warped depth by more than this fraction "
        "(occluded, or mixing two surfaces across a depth edge); 0 = off (biased: docs/rgbd_direct_alignment.md). "
        "Applied on the finest occlusion_levels levels.",
    )
    occlusion_levels: int = Field(
        2, ge=0, description="Number of pyramid levels, counted from the finest one aligned, where the occlusion "
        "gate applies (coarser levels run without it). Far from the optimum — the coarse levels of a large "
        "motion — the warped depth is off by the pose error itself, and the gate drops the pixels that would "
        "pull the pose in (fr2/desk frames 1.2 s apart, gate on every level: pair 0->1 converged 15 cm off, "
        "pair 1->2 failed; on the 2 finest: 1.13 and 0.80 cm). Synthetic fr2/desk VO ATE: every level 1.09 cm, "
        "2 finest 1.22 cm, finest only 2.12 cm, no gate 3.13 cm (docs/rgbd_direct_alignment.md).",
    )
    reference_edge_rel_tol: float = Field(
        0.0, ge=0.0, description="Reference-side depth-edge mask: a reference pixel whose 3x3 neighbourhood "
        "holds a pixel without depth or with a depth off its own by more than this fraction (then dilated by "
        "reference_edge_dilation_px) is not aligned, on the finest reference_edge_levels levels "
        "(app.rgbd.frontend.pyramid.reference_depth_edges): with depth registered to the colour image only "
        "approximately such a pixel may carry the other surface's depth. Complements the occlusion gate, "
        "which tests the target side. 0 = off (every reference pixel with depth). 7-Scenes redkitchen "
        "(docs/rgbd_direct_alignment.md, 'reference-side depth-edge mask'): 0.03 with 2 px on 2 levels, "
        "ATE 0-149 1.635 -> 1.399, held-out 150-299 1.473 -> 1.450, 0-299 1.985 -> 1.808 cm.")
    reference_edge_dilation_px: int = Field(
        0, ge=0, description="Dilation of the reference depth-edge mask [px of each level]: the marked pixels "
        "grow by a square of this Chebyshev radius (the registration error is a few pixels wide). Only with "
        "reference_edge_rel_tol > 0.")
    reference_edge_levels: int = Field(
        2, ge=0, description="Number of pyramid levels, counted from the finest one aligned, where the "
        "reference depth-edge mask applies (coarser levels keep every pixel: there a pixel spans more of the "
        "surface and a 3 % step between neighbours marks much of a 7-Scenes frame: 48 % of frame 0's depth "
        "pixels at 80x60 and 92 % at 40x30 without dilation, 13 % at 320x240). Only with reference_edge_rel_tol > 0.")
    brightness: Literal["fixed", "affine"] = Field(
        "fixed", description="'affine': the reference intensities are mapped by a x I_r + b before the residual, "
        "(a, b) matching the mean and standard deviation of the warped target intensities over the valid pixels "
        "at the start of every level (the pose of the coarser level), for auto-exposure changes between the "
        "frames; 'fixed': a = 1, b = 0.")
    depth_term: bool = Field(False, description="Add the geometric residual Z_t(pi(T P)) - [T P]_z.")
    depth_weight: float = Field(1.0, ge=0.0, description="Weight of the depth term (after normalisation).")
    depth_sigma_m: float = Field(
        0.01, gt=0.0, description="Floor of the depth residual sigma at 1 m [m]; sigma grows with Z^2 (Kinect "
        "noise model). Each level fits the actual scale of r_d / Z^2 like the photometric one and uses "
        "max(fit, this).",
    )
    min_valid_pixels: int = Field(
        300, ge=7, description="Fewer valid warped pixels at the finest level -> failure; coarser levels "
        "need this / 4^(level - finest), at least 12."
    )
    information_model: Literal["raw", "block_sandwich"] = Field(
        "block_sandwich", description="Information matrix returned: 'raw' = H = sum w J^T J / sigma^2 of the "
        "finest level (pixels treated as independent: ~400x optimistic on the synthetic fr2/desk sequence); "
        "'block_sandwich' = H S^-1 H with S the covariance of the cost's gradient estimated from sums over "
        "image blocks of information_block_px (correlated pixels and model error counted; "
        "app/rgbd/frontend/covariance.py, docs/rgbd_covariance.md).")
    information_block_px: int = Field(
        8, ge=1, description="Side of the image blocks [px of the finest level aligned] whose score sums are "
        "treated as independent by information_model 'block_sandwich'.")
    information_scale: float = Field(
        INFORMATION_SCALE, gt=0.0, description="Multiplies the returned information matrix (after "
        "information_model): the model error the residuals of one pair do not show, calibrated against ground "
        "truth as 6 / the mean chi2 of 10-keyframe chains of the synthetic fr2/desk sequence under the block "
        "sandwich (docs/rgbd_covariance.md). It depends on the pixels aligned: the default 1/43.5 is the value "
        "for the default pixel selection (pixel_fraction 0.5 on 2 levels); with pixel_fraction 1 (every pixel) "
        "set 1/220 (INFORMATION_SCALE_EVERY_PIXEL of app/rgbd/frontend/alignment.py), else the information is "
        "~4x optimistic. 1 = the information of the pixel noise alone.")
    num_threads: int = Field(
        0, ge=0, description="numba threads of the alignment's parallel kernels (set for the calling thread "
        "during align, capped at NUMBA_NUM_THREADS); 0 = numba's default, the number of cores. With 2 the "
        "kernels of a frame are fastest on an idle 2-core machine; 1 leaves the other core to the frame "
        "decoding and degrades least when other processes compete (docs/rgbd_performance.md).")
    pixel_fraction: float = Field(
        0.5, gt=0.0, le=1.0, description="Fraction of the reference pixels with valid depth aligned on the "
        "finest pixel_selection_levels levels: in every block of pixel_block_px the pixels with the largest "
        "intensity gradient (DSO-style selection, chosen once per reference frame; the rest carry the least "
        "information, a photometric Jacobian is proportional to the gradient). 1 = every pixel; then set "
        "information_scale to 1/220 (its calibration for every pixel; the default 1/43.5 is calibrated for "
        "0.5 on 2 levels). 0.5 on 2 levels, 300 frames each: alignment CPU per frame 7-Scenes 13.8 -> 7.4 ms, "
        "TUM render 16.8 -> 7.9 ms (one thread); ATE 7-Scenes (Huber) 2.181 -> 2.119 cm, its shipped config "
        "1.969 -> 1.985 cm, TUM render 0.188 -> 0.144 cm; 0.3 on one level: 7-Scenes 2.535 cm "
        "(docs/rgbd_performance.md, 'Pixel selection').")
    pixel_selection_levels: int = Field(
        2, ge=0, description="Number of pyramid levels, counted from the finest one aligned, where "
        "pixel_fraction applies (coarser levels use every pixel with depth); 0 = no selection.")
    pixel_block_px: int = Field(
        16, ge=2, description="Side of the blocks [px of the level] in which pixel_fraction of the pixels is "
        "kept (the selection threshold is per block, so weakly textured regions keep their best pixels; "
        "7-Scenes ATE at fraction 0.5 on one level: 8 px 2.183, 16 px 2.167, 32 px 2.159 cm).")
    radial_weight: RadialWeightConfig = Field(
        default_factory=RadialWeightConfig, description="Photometric residual scale by image radius "
        "(heteroscedastic noise, app/rgbd/frontend/radial_weights.py): mode 'profile' normalises the residual "
        "of a reference pixel at normalised radius r by sigma * s(r), s(r) = 1 + c1 r^2 + c2 r^4 (+ c3 r^6), "
        "in the robust weight, the normal equations, the scale fit and the information; 'off' (default) = "
        "one scale for every pixel.")
    max_relative_residual_scale: float = Field(
        0.5, gt=0.0, description="Failure when the final photometric residual scale exceeds this fraction of "
        "the reference intensities' standard deviation (a wrong basin: measured ~1.4 there vs ~0.05-0.15 "
        "for converged real pairs).",
    )

    @model_validator(mode="after")
    def _check_levels(self) -> DirectAlignmentConfig:
        if self.finest_level > self.coarsest_level:
            raise ValueError("finest_level must be <= coarsest_level")
        if self.finest_level >= self.levels:
            raise ValueError("finest_level must be < levels")
        return self


@dataclass
class LevelStats:
    level: int
    width: int
    height: int
    iterations: int  # residual + normal-equation evaluations on this level
    num_valid: int  # pixels with a valid photometric residual at the last accepted evaluation
    cost: float  # weighted mean squared residual, see align()
    time_s: float
    skipped: str = ""  # non-empty: why this level was not used


@dataclass
class AlignmentResult:
    """Outcome of :func:`align`. On failure ``T_t_r`` is the best estimate so far, information is zero."""

    T_t_r: np.ndarray
    xi: np.ndarray
    information_raw: np.ndarray  # information_scale * H (pixels independent); zeros on failure
    success: bool
    reason: str
    iterations: dict[int, int]
    levels: list[LevelStats] = field(default_factory=list)
    robust_scale: float = float("nan")  # sigma of the photometric residuals there
    relative_residual_scale: float = float("nan")  # robust_scale / std of the reference intensities
    # valid warped pixels / pixels of the finest processed level; with pixel selection (pixel_fraction < 1)
    # the valid share of the selected pixels times the share of the level's pixels with depth, i.e. the same
    # statistic as without selection, estimated on the selected pixels (num_valid counts selected pixels only)
    valid_fraction: float = 0.0
    overlap_fraction: float = 0.0  # valid warped pixels / reference pixels with depth (same level)
    num_valid: int = 0
    num_depth_valid: int = 0
    num_aligned: int = 0  # reference pixels with depth aligned on the finest processed level (the selected ones)
    num_reference: int = 0  # every reference pixel with depth on that level (= num_aligned without selection)
    time_s: float = 0.0
    # information_model 'block_sandwich': computed on first use of `information` (only keyframe edges and
    # closures need it), then trace(H^-1 S) / 6 is in information_inflation
    information_inflation: float = float("nan")
    _calibrate: Callable[[], CalibratedInformation] | None = field(default=None, repr=False)
    _information: np.ndarray | None = field(default=None, repr=False)
    # median |photometric residual| at the finest processed level: computed on first use (a warp of every
    # 4th reference pixel, ~4 % of a tracking step that nothing in the tracking loop reads)
    _median_abs: Callable[[], float] | None = field(default=None, repr=False)
    _median_abs_value: float = field(default=float("nan"), repr=False)

    @property
    def median_abs_residual(self) -> float:
        """Median |photometric residual| at the pose of the last accepted evaluation on the finest processed
        level (every 4th reference pixel); NaN if there was none."""
        if self._median_abs is not None:
            self._median_abs_value, self._median_abs = float(self._median_abs()), None
        return self._median_abs_value

    @property
    def information(self) -> np.ndarray:
        """6x6 information of the left increment, [v; w] (``information_model``; zeros on failure)."""
        if self._information is None:
            if self._calibrate is None:
                self._information = self.information_raw
            else:
                cal = self._calibrate()
                self._information, self.information_inflation = cal.information, cal.inflation
                self._calibrate = None
        return self._information

    @property
    def T_r_t(self) -> np.ndarray:
        """Inverse of ``T_t_r``: maps target-camera points into the reference camera."""
        return inv_se3(self.T_t_r)

    @property
    def information_gtsam(self) -> np.ndarray:
        """Information in GTSAM's Pose3 tangent order [w; v] (see the module docstring)."""
        return information_vw_to_wv(self.information)

    @property
    def total_iterations(self) -> int:
        return int(sum(self.iterations.values()))

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable summary (the ``slamlab align`` output)."""
        return {
            "xi": [float(x) for x in self.xi],
            "xi_order": "[v; w]",
            "T": self.T_t_r.tolist(),
            "T_convention": "T maps reference-camera points into the target camera",
            "information": self.information.tolist(),
            "information_order": "[v; w], left increment T <- exp(delta^) T",
            "information_inflation": float(self.information_inflation),
            "iterations": {str(k): int(v) for k, v in self.iterations.items()},
            "success": bool(self.success),
            "reason": self.reason,
            "median_abs_residual": float(self.median_abs_residual),
            "robust_scale": float(self.robust_scale),
            "relative_residual_scale": float(self.relative_residual_scale),
            "valid_fraction": float(self.valid_fraction),
            "overlap_fraction": float(self.overlap_fraction),
            "num_aligned": int(self.num_aligned),
            "num_reference": int(self.num_reference),
            "time_s": float(self.time_s),
        }


def gtsam_between_factor(result: AlignmentResult, key_ref: int, key_target: int):
    """``BetweenFactorPose3(key_ref, key_target, Pose3(T_r_t), Gaussian.Information([w; v] info))``.

    With poses ``T_w_ref``, ``T_w_target`` as the variables, the factor's measured relative pose is
    ``inv(T_w_ref) T_w_target = T_r_t``. Raises ValueError for a failed alignment (no information).
    """
    if not result.success:
        raise ValueError(f"alignment failed ({result.reason}): no constraint")
    return between_factor(key_ref, key_target, result.T_r_t, result.information)


# ------------------------------------------------------------------------------------------ align


@dataclass
class _Eval:
    """One residual evaluation at pose T."""

    T: np.ndarray
    H: np.ndarray
    g: np.ndarray
    cost: float
    sigma: float
    n_photo: int
    n_depth: int


class _LevelProblem:
    """Buffers and kernels of one pyramid level (reference points warped into the target level).

    The first evaluation on a level stores residuals and fits the photometric scale sigma to convergence
    (Student-t fixed point as DVO, Huber 1.4826 MAD, 'none' RMS); sigma is then frozen for the level, so
    every level minimises one fixed robust cost (exact cost comparisons, plain IRLS convergence). The
    first evaluation warps the residuals alone (no Jacobians stored) for the fit; the normal equations of
    every evaluation come from the fused one-pass kernel (warp, weight, accumulate). The next level
    re-fits sigma at the improved pose.
    """

    def __init__(self, ref: PyramidLevel, tgt: PyramidLevel, cfg: DirectAlignmentConfig,
                 occlusion_rel_tol: float, pixel_fraction: float = 1.0, edge_rel_tol: float = 0.0) -> None:
        self.cfg = cfg
        self.occlusion_rel_tol = occlusion_rel_tol  # this level's gate (0 = off)
        # edge_rel_tol: this level's reference depth-edge mask (0 = off)
        self.pts, self.inten = ref.selected_points(pixel_fraction, cfg.pixel_block_px, edge_rel_tol,
                                                   cfg.reference_edge_dilation_px)
        self.inten_ref = self.inten  # the reference intensities before the brightness model
        self.brightness = (1.0, 0.0)  # (a, b) of the affine brightness model
        self.n_ref = self.pts.shape[0]  # reference points aligned (the selected ones)
        self.n_ref_all = ref.points[0].shape[0]  # every reference pixel with depth on this level
        # 1 / s(r) per reference point (radial_weight 'profile'), None = one scale for every pixel
        self.inv_s = inverse_scale(self.pts, ref.K, ref.shape, cfg.radial_weight) \
            if cfg.radial_weight.enabled else None
        self.tp = tgt.packed
        Kr = ref.K
        self.ref_intr = (float(Kr[0, 0]), float(Kr[1, 1]), float(Kr[0, 2]), float(Kr[1, 2]))
        self.ref_shape = ref.shape
        K = tgt.K
        self.intr = (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]))
        if cfg.depth_term:
            self.depth = tgt.depth
            self.dzx, self.dzy = tgt.depth_gradients
        else:
            self.depth = self.dzx = self.dzy = np.zeros((2, 2), dtype=np.float32)
        self.kind = _ROBUST_KIND[cfg.robust]
        self.param = cfg.huber_k if cfg.robust == "huber" else cfg.student_t_nu
        self.nchunks = max(1, 4 * numba.get_num_threads())
        self.sigma = 0.0  # photometric scale for the next evaluation (0 = not yet estimated)
        self.sigma_depth = cfg.depth_sigma_m  # depth scale at 1 m [m], fitted with sigma

    def residuals(self, T: np.ndarray, stride: int = 1) -> tuple[np.ndarray, ...]:
        """Stored residuals at T of every ``stride``-th reference point: (r, J, rd, Jd, zw, flags, n)."""
        pts, inten = (self.pts, self.inten) if stride == 1 else (
            np.ascontiguousarray(self.pts[::stride]), np.ascontiguousarray(self.inten[::stride]))
        n = pts.shape[0]
        r, rd, zw = np.empty(n), np.empty(n), np.empty(n)
        J, Jd = np.empty((n, 6)), np.empty((n, 6))
        flags = np.zeros(n, dtype=np.uint8)
        fx, fy, cx, cy = self.intr
        count = ph.warp_residuals(
            pts, inten, T, fx, fy, cx, cy, self.tp, self.depth, self.dzx, self.dzy, self.cfg.depth_term,
            r, J, rd, Jd, zw, flags, self.occlusion_rel_tol,
        )
        return r, J, rd, Jd, zw, flags, count

    def residuals_only(self, T: np.ndarray, stride: int = 1) -> tuple[np.ndarray, ...]:
        """:meth:`residuals` without the Jacobians: (r, rd, zw, flags, n)."""
        pts, inten = (self.pts, self.inten) if stride == 1 else (
            np.ascontiguousarray(self.pts[::stride]), np.ascontiguousarray(self.inten[::stride]))
        n = pts.shape[0]
        r, rd, zw = np.empty(n), np.empty(n), np.empty(n)
        flags = np.zeros(n, dtype=np.uint8)
        fx, fy, cx, cy = self.intr
        count = ph.warp_residuals_only(
            pts, inten, T, fx, fy, cx, cy, self.tp, self.depth, self.dzx, self.dzy, self.cfg.depth_term,
            r, rd, zw, flags, self.occlusion_rel_tol,
        )
        return r, rd, zw, flags, count

    def calibrated_information(self, T: np.ndarray, H: np.ndarray, sigma: float, block_px: int
                               ) -> CalibratedInformation:
        """Sandwich information at T (app.rgbd.frontend.covariance) from block sums of the scores."""
        r, J, rd, Jd, zw, flags, _ = self.residuals(T)
        fx, fy, cx, cy = self.ref_intr
        h, w = self.ref_shape
        n_bx, n_by = -(-w // block_px), -(-h // block_px)
        if self.inv_s is None:
            G, cnt = ph.block_scores(self.pts, r, J, rd, Jd, zw, flags, fx, fy, cx, cy, float(block_px), n_bx,
                                     n_by, self.kind, self.param, sigma, self.cfg.depth_weight, self.sigma_depth)
        else:
            G, cnt = ph.block_scores_scaled(self.pts, self.inv_s, r, J, rd, Jd, zw, flags, fx, fy, cx, cy,
                                            float(block_px), n_bx, n_by, self.kind, self.param, sigma,
                                            self.cfg.depth_weight, self.sigma_depth)
        return sandwich_information(H, G, cnt)

    def _fit_brightness(self, r: np.ndarray, flags: np.ndarray) -> np.ndarray:
        """Fit (a, b) of ``I_t(w) = a I_r + b`` to the valid pixels at this pose, apply it to the reference
        intensities used from now on and return the residuals under it. Moments are matched (a = ratio of
        the standard deviations, b from the means) rather than regressed: a regression slope shrinks
        towards 0 while the pose is still off (the coarse levels), the moments of the overlap do not."""
        m = (flags & ph.FLAG_PHOTO) > 0
        x = self.inten_ref[m]
        y = r[m] + x  # the warped target intensities
        vx = float(np.var(x))
        if x.size < 2 or vx <= 1e-12:
            return r
        a = float(np.sqrt(np.var(y) / vx))
        b = float(y.mean() - a * x.mean())
        self.brightness = (a, b)
        self.inten = np.ascontiguousarray(a * self.inten_ref + b)
        out = r.copy()
        out[m] = y - self.inten[m]
        return out

    def _fit_scale(self, r: np.ndarray, flags: np.ndarray, bit: int = ph.FLAG_PHOTO) -> float:
        cfg = self.cfg
        if cfg.robust == "student_t":
            return ph.student_t_scale(r, flags, bit, cfg.student_t_nu, 0.0, cfg.scale_max_iterations,
                                      cfg.scale_rel_tol)
        if cfg.robust == "huber":
            return _MAD_TO_SIGMA * ph.median_abs(r, flags, bit)
        return ph.student_t_scale(r, flags, bit, 1e30, 0.0, 1, 1.0)  # nu -> inf: the RMS

    def evaluate(self, T: np.ndarray, sigma_ref: float | None) -> tuple[_Eval, float]:
        """Scale and normal equations at T; the cost is normalised by sigma_ref (frozen per level)."""
        cfg = self.cfg
        if self.sigma <= 0.0:
            # the scales need the residuals at T; the normal equations then come from the fused pass
            r, rd, zw, flags, count = self.residuals_only(T)
            if cfg.brightness == "affine" and count > 0:
                r = self._fit_brightness(r, flags)
            if self.inv_s is not None:
                r = r * self.inv_s  # the scale of the normalised residuals r / s(radius)
            sigma = self._fit_scale(r, flags) if count > 0 else 0.0
            sigma = sigma if sigma > 0.0 else 1e-12
            sigma_d = cfg.depth_sigma_m
            if cfg.depth_term and count > 0:
                # scale of r_d / Z'^2 (the noise model's sigma at 1 m) at this pose: large while the
                # level starts far from the optimum, so the depth term is not non-convex from the start
                m = (flags & ph.FLAG_DEPTH) > 0
                rd_1m = np.zeros_like(rd)
                rd_1m[m] = rd[m] / (zw[m] * zw[m])
                sigma_d = max(sigma_d, self._fit_scale(rd_1m, flags, ph.FLAG_DEPTH))
            self.sigma_depth = sigma_d
        else:
            sigma = self.sigma
        fx, fy, cx, cy = self.intr
        if self.inv_s is None:
            H, g, sw_photo, sw_depth, n_photo, n_depth = ph.warp_accumulate(
                self.pts, self.inten, T, fx, fy, cx, cy, self.tp, self.depth, self.dzx, self.dzy,
                cfg.depth_term, self.kind, self.param, sigma, cfg.depth_weight, self.sigma_depth,
                self.nchunks, self.occlusion_rel_tol,
            )
        else:
            H, g, sw_photo, sw_depth, n_photo, n_depth = ph.warp_accumulate_scaled(
                self.pts, self.inten, self.inv_s, T, fx, fy, cx, cy, self.tp, self.depth, self.dzx, self.dzy,
                cfg.depth_term, self.kind, self.param, sigma, cfg.depth_weight, self.sigma_depth,
                self.nchunks, self.occlusion_rel_tol,
            )
        if n_photo > 0 and self.sigma <= 0.0:
            self.sigma = sigma  # both scales are frozen for the rest of the level
        s_ref = sigma if sigma_ref is None else sigma_ref
        n_tot = n_photo + n_depth
        cost = (sw_photo / (s_ref * s_ref) + sw_depth) / n_tot if n_tot > 0 else np.inf
        return _Eval(T, H, g, float(cost), float(sigma), int(n_photo), int(n_depth)), s_ref


def _edge_rel_tol(cfg: DirectAlignmentConfig, lvl: int) -> float:
    """The reference depth-edge mask's tolerance on pyramid level ``lvl`` (0 = no mask there)."""
    return cfg.reference_edge_rel_tol if lvl - cfg.finest_level < cfg.reference_edge_levels else 0.0


def align(
    ref_pyramid: list[PyramidLevel],
    target_pyramid: list[PyramidLevel],
    config: DirectAlignmentConfig | None = None,
    T_init: np.ndarray | None = None,
) -> AlignmentResult:
    """Estimate ``T_t_r`` (reference-camera points -> target camera) by direct image alignment.

    Minimises ``sum_p w_p (I_t(pi(T pi^-1(p, Z_r(p)))) - I_r(p))^2 / sigma^2`` (+ the depth term) over the
    reference pixels with valid depth, coarse (``coarsest_level``) to fine (``finest_level``), updating
    ``T <- exp(delta^) T``. Each level iterates until ``|delta| < step_tol``, the relative cost decrease
    is below ``rel_cost_tol``, the cost increases (Gauss–Newton: the step is undone and the level ends;
    LM: the step is rejected and lambda raised) or ``max_iterations`` evaluations are spent.

    The cost compared between iterations is the weighted mean squared normalised residual with the
    photometric scale frozen at its first estimate on the level (DVO's error measure).

    Never raises for bad data: invalid depth, warps leaving the image and too few valid pixels give
    ``success=False`` with a ``reason``.
    """
    cfg = config or DirectAlignmentConfig()
    ph.select_threading_layer()
    if cfg.num_threads <= 0:
        return _align(ref_pyramid, target_pyramid, cfg, T_init)
    before = numba.get_num_threads()
    numba.set_num_threads(min(cfg.num_threads, numba.config.NUMBA_NUM_THREADS))
    try:
        return _align(ref_pyramid, target_pyramid, cfg, T_init)
    finally:
        numba.set_num_threads(before)


def _align(ref_pyramid: list[PyramidLevel], target_pyramid: list[PyramidLevel], cfg: DirectAlignmentConfig,
           T_init: np.ndarray | None) -> AlignmentResult:
    t0 = time.perf_counter()
    n_levels = min(len(ref_pyramid), len(target_pyramid))
    if cfg.finest_level >= n_levels:
        raise ValueError(f"finest_level {cfg.finest_level} not in pyramids of {n_levels} levels")
    for name, pyr in (("reference", ref_pyramid), ("target", target_pyramid)):
        if pyr[cfg.finest_level] is None:
            first = next(lv.level for lv in pyr if lv is not None)
            raise ValueError(f"the {name} pyramid starts at level {first}, above finest_level {cfg.finest_level}")
    coarsest = min(cfg.coarsest_level, n_levels - 1)
    T = np.eye(4) if T_init is None else np.array(T_init, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ValueError(f"T_init must be a finite 4x4 matrix, got shape {T.shape}")
    T = project_se3(T)
    lm = cfg.solver == "levenberg_marquardt"
    iterations: dict[int, int] = {}
    stats: list[LevelStats] = []
    last: _Eval | None = None
    problem: _LevelProblem | None = None
    reason = "converged"
    success = True

    for lvl in range(coarsest, cfg.finest_level - 1, -1):
        tl = time.perf_counter()
        ref, tgt = ref_pyramid[lvl], target_pyramid[lvl]
        h, w = tgt.shape
        min_valid = max(12, cfg.min_valid_pixels // (4 ** (lvl - cfg.finest_level)))
        occl = cfg.occlusion_rel_tol if lvl - cfg.finest_level < cfg.occlusion_levels else 0.0
        frac = cfg.pixel_fraction if lvl - cfg.finest_level < cfg.pixel_selection_levels else 1.0
        problem = _LevelProblem(ref, tgt, cfg, occl, frac, _edge_rel_tol(cfg, lvl))
        iterations[lvl] = 0
        last = None
        if problem.n_ref < min_valid:
            stats.append(LevelStats(lvl, w, h, 0, 0, np.nan, time.perf_counter() - tl, "too few depth pixels"))
            continue
        lam = cfg.lm_lambda_init if lm else 0.0
        sigma_ref: float | None = None
        cur = T
        small_step = False
        skipped = ""
        while iterations[lvl] < cfg.max_iterations:
            ev, sigma_ref = problem.evaluate(cur, sigma_ref)
            iterations[lvl] += 1
            if ev.n_photo < min_valid or not np.isfinite(ev.cost):
                skipped = f"too few valid pixels ({ev.n_photo} < {min_valid})"
                break
            if last is not None and ev.cost > last.cost:
                if not lm:  # Gauss-Newton: undo the step and end the level
                    break
                lam *= cfg.lm_lambda_factor  # LM: reject, damp more, re-solve from the last accepted
            else:
                converged = last is not None and (last.cost - ev.cost) <= cfg.rel_cost_tol * last.cost
                last = ev
                if lm:
                    lam = max(lam / cfg.lm_lambda_factor, 1e-12)
                if converged:
                    break
            ok, cur, step_norm = ph.gauss_newton_update(last.H, last.g, lam, last.T)
            if not ok:
                skipped = "singular normal equations"
                break
            if step_norm < cfg.step_tol:
                small_step = True
                break
        if last is not None:
            # the pose of the last accepted evaluation; a final step below step_tol is kept as well
            T = cur if small_step else last.T
        stats.append(
            LevelStats(lvl, w, h, iterations[lvl], last.n_photo if last else 0,
                       last.cost if last else np.nan, time.perf_counter() - tl, skipped)
        )

    fin = stats[-1] if stats else None
    rel_scale = np.nan
    if last is not None and problem is not None:
        rel_scale = last.sigma / max(float(np.std(problem.inten)), 1e-12)
    if last is None or fin is None or fin.level != cfg.finest_level or fin.skipped:
        success = False
        reason = f"finest level {cfg.finest_level}: " + (fin.skipped if fin and fin.skipped else "no valid evaluation")
    elif not rel_scale <= cfg.max_relative_residual_scale:
        success = False
        reason = (f"no photometric fit: residual scale {rel_scale:.2f} x the intensity spread "
                  f"(> {cfg.max_relative_residual_scale})")
    info = cfg.information_scale * last.H if success else np.zeros((6, 6))
    T = project_se3(T)
    res = AlignmentResult(
        T_t_r=T, xi=log_se3(T), information_raw=info, success=success, reason=reason,
        iterations=iterations, levels=stats, time_s=0.0,
    )
    if success and cfg.information_model == "block_sandwich":
        fin_problem, fin_eval = problem, last

        def calibrate() -> CalibratedInformation:
            cal = fin_problem.calibrated_information(fin_eval.T, fin_eval.H, fin_eval.sigma,
                                                     cfg.information_block_px)
            cal.information = cfg.information_scale * cal.information
            return cal

        res._calibrate = calibrate
    if problem is not None and last is not None:
        # residual statistics at the pose of the last accepted evaluation on the finest processed level;
        # the median from every 4th reference pixel (a statistic, not worth a full pass)
        fin_problem_m, T_last = problem, last.T

        def median_abs() -> float:
            r, _, _, flags, _ = fin_problem_m.residuals_only(T_last, stride=4)
            return float(ph.median_abs(r, flags, ph.FLAG_PHOTO))

        res._median_abs = median_abs
        res.robust_scale = last.sigma
        res.relative_residual_scale = float(rel_scale)
        res.num_valid = last.n_photo
        res.num_depth_valid = last.n_depth
        h, w = problem.tp.shape[:2]
        res.num_aligned, res.num_reference = problem.n_ref, problem.n_ref_all
        res.overlap_fraction = last.n_photo / float(max(problem.n_ref, 1))
        res.valid_fraction = res.overlap_fraction * problem.n_ref_all / float(h * w)
    res.time_s = time.perf_counter() - t0
    return res


def photometric_residuals_by_radius(ref_pyramid: list[PyramidLevel], target_pyramid: list[PyramidLevel],
                                    T_t_r: np.ndarray, config: DirectAlignmentConfig | None = None,
                                    level: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Photometric residuals ``I_t(w(p)) - I_r(p)`` at the pose ``T_t_r`` (e.g. a converged alignment's) on
    pyramid ``level`` (default the finest aligned), with the reference pixels, occlusion gate and pixel
    selection the alignment uses there, and the normalised image radius of each reference pixel
    (app/rgbd/frontend/radial_weights.py): ``(radius, residual)`` of the valid warps. Input of
    :func:`app.rgbd.frontend.radial_weights.residual_scale_profile`."""
    cfg = config or DirectAlignmentConfig()
    lvl = cfg.finest_level if level is None else level
    occl = cfg.occlusion_rel_tol if lvl - cfg.finest_level < cfg.occlusion_levels else 0.0
    frac = cfg.pixel_fraction if lvl - cfg.finest_level < cfg.pixel_selection_levels else 1.0
    ref = ref_pyramid[lvl]
    problem = _LevelProblem(ref, target_pyramid[lvl], cfg, occl, frac, _edge_rel_tol(cfg, lvl))
    r, _, _, flags, _ = problem.residuals_only(np.asarray(T_t_r, dtype=float))
    m = (flags & ph.FLAG_PHOTO) > 0
    return points_radius(problem.pts[m], ref.K, ref.shape), r[m]


def warm_up() -> float:
    """Load (or compile, the first time) every numba kernel of the alignment on a tiny synthetic pair, so
    that timed runs do not pay for it; returns the seconds spent (~1 s from the on-disk cache)."""
    from app.rgbd.frontend.pyramid import build_pyramid

    t0 = time.perf_counter()
    v, u = np.mgrid[0:48, 0:64].astype(np.float32)
    gray = (0.5 + 0.2 * np.sin(u / 5.0) * np.cos(v / 7.0)).astype(np.float32)
    depth = np.full_like(gray, 2.0)
    K = np.array([[50.0, 0.0, 31.5], [0.0, 50.0, 23.5], [0.0, 0.0, 1.0]])
    pyr = build_pyramid(gray, depth, K, 2)
    for robust in ("student_t", "huber"):
        cfg = DirectAlignmentConfig(levels=2, finest_level=0, coarsest_level=1, max_iterations=3, robust=robust,
                                    depth_term=robust == "huber", min_valid_pixels=7,
                                    pixel_fraction=0.5 if robust == "huber" else 1.0,  # the selection kernel
                                    reference_edge_rel_tol=0.05 if robust == "huber" else 0.0)  # the edge mask
        res = align(pyr, pyr, cfg, exp_se3(np.full(6, 1e-3)))
        _ = res.information  # the block-sandwich kernels (keyframe edges)
    return time.perf_counter() - t0

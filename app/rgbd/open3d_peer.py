"""Peer estimator: Open3D's RGB-D odometry, tracked frame-to-keyframe with our keyframe policy.

Backends:
- ``legacy``: ``o3d.pipelines.odometry.compute_rgbd_odometry`` (Steinbrücker colour term or the
  Park et al. hybrid colour + depth term), ~0.5 s per 640x480 pair on this machine.
- ``tensor``: ``o3d.t.pipelines.odometry.rgbd_odometry_multi_scale`` (intensity / hybrid /
  point-to-plane), ~40 ms. Its defaults assume depth scale 1000 and a 3 m truncation; we pass metres
  (depth_scale 1) and ``depth_max_m`` explicitly, and accept a result only if its ``fitness``
  (inlier fraction) reaches ``min_fitness`` and the transform is finite.

Convention (checked in tests/test_open3d_peer.py): Open3D's result maps SOURCE-camera points into the
TARGET camera. We use source = keyframe, target = current frame, so the result is ``T_c_kf``.

Input: an object with ``K`` (3x3) and ``frames(color=True)`` yielding (stamp_s, image, depth_m) —
:class:`app.rgbd.measurements.RgbdFrames` — or a tuple ``(iterable_of_frames, K)``. With
``depth_registration`` set, the peer registers the sequence's raw depth itself (its own depth input, e.g. the
hand-set shift on 7-Scenes where the dataset's estimated registration suits our alignment but not Open3D's;
docs/rgbd_direct_alignment.md "7-Scenes"), which needs an :class:`~app.rgbd.measurements.RgbdFrames` input. Images are
uint8 RGB (H, W, 3) or float grey in [0, 1] (H, W); frames are decoded by ``frames()`` (the pipeline's
``read_s``), a step converts them to Open3D images and runs the odometry.
"""
from __future__ import annotations

from collections.abc import Iterable
from typing import Any, Literal

import cv2
import numpy as np
import open3d as o3d
from pydantic import Field

from app.core.config import StrictModel
from app.core.errors import ConfigError
from app.core.estimator import Estimator, EstimatorResult
from app.rgbd.frontend.keyframe_policy import KeyframePolicyConfig, needs_keyframe
from app.rgbd.frontend.vignetting import VignettingConfig, correct_rgb_u8, gain_image
from app.rgbd.measurements import RgbdFrames, frames_of, intrinsics_of
from app.rgbd.tum import DepthRegistrationConfig


class Open3DOdometryConfig(StrictModel):
    kind: Literal["open3d_rgbd_odometry"] = Field(
        "open3d_rgbd_odometry", description="Selects this section: the Open3D RGB-D odometry peer, tracked "
        "frame to keyframe with the shared keyframe policy.")
    name: str = Field(
        "open3d", description="The estimator's key in metrics.json and its trajectory file name "
        "(trajectories/<name>.tum); unique per experiment.")
    backend: Literal["legacy", "tensor"] = Field(
        "legacy", description="'legacy': o3d.pipelines.odometry.compute_rgbd_odometry (~0.5 s per 640x480 pair); "
        "'tensor': o3d.t.pipelines.odometry.rgbd_odometry_multi_scale (~40 ms), accepted only above "
        "min_fitness.")
    term: Literal["color", "hybrid"] = Field(
        "hybrid", description="Residual term: 'color' = photometric only (legacy: Steinbruecker colour term; "
        "tensor: Intensity), 'hybrid' = photometric + depth (legacy: Park et al. hybrid term; tensor: Hybrid).")
    depth_min_m: float = Field(0.0, ge=0.0, description="Legacy backend: depth below this is not used [m].")
    depth_max_m: float = Field(4.0, gt=0.0, description="Depth truncation [m] (tensor default would be 3 m).")
    depth_diff_max_m: float = Field(0.03, gt=0.0, description="Legacy: max depth difference of a correspondence.")
    iterations_per_level: list[int] = Field([20, 10, 5], description="Coarse levels last (Open3D order: fine→coarse).")
    min_fitness: float = Field(0.3, ge=0.0, le=1.0, description="Tensor backend: minimum inlier fraction.")
    image_scale: float = Field(1.0, gt=0.0, le=1.0, description="Resize inputs (0.5 = 320x240) for speed.")
    fallback_to_previous: bool = Field(True, description="On failure against the keyframe, try the previous frame.")
    keyframes: KeyframePolicyConfig | None = Field(None, description="null = the experiment's (or the default).")
    depth_registration: DepthRegistrationConfig | None = Field(
        None, description="The peer's own depth-to-colour registration of the sequence's raw depth images, "
        "replacing dataset.registration for this estimator only (each estimator gets the depth input it does "
        "best on; e.g. 7-Scenes: the hand-set shift of SOURCE.md, on which Open3D is better than on the "
        "estimated reprojection); null = the dataset's depth. Needs a TUM-format sequence.")
    vignetting: VignettingConfig = Field(
        default_factory=VignettingConfig, description="Colour-camera vignetting correction of the peer's "
        "input: every colour image (full resolution) is divided by the radial gain V(r), rounded and "
        "clipped to 8 bits, before Open3D converts it to intensity (app.rgbd.frontend.vignetting; the same "
        "key as tracking.vignetting of our estimators, so both can get the same corrected images); "
        "'off' (default) = the images as decoded.")


def _to_rgb_u8(img: np.ndarray) -> np.ndarray:
    if img.dtype == np.uint8:
        return np.ascontiguousarray(img if img.ndim == 3 else np.repeat(img[:, :, None], 3, axis=2))
    g = np.clip(np.rint(np.asarray(img, dtype=np.float32) * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(np.repeat(g[:, :, None], 3, axis=2) if g.ndim == 2 else g)


def reregistered(sequence: Any, registration: DepthRegistrationConfig, name: str = "open3d") -> RgbdFrames:
    """The frames of ``sequence`` (an :class:`RgbdFrames`) with its raw depth registered by
    ``registration`` instead of the dataset's registration; the ground truth stays removed."""
    if not isinstance(sequence, RgbdFrames):
        raise ConfigError(f"estimator {name}: depth_registration needs a TUM-format sequence (the raw depth "
                          f"images), got {type(sequence).__name__}")
    return sequence.with_registration(registration)


class Open3DOdometry(Estimator):
    kind = "open3d_rgbd_odometry"

    def __init__(self, cfg: Open3DOdometryConfig, T_w_c0: np.ndarray | None = None) -> None:
        super().__init__(cfg.name)
        self.cfg = cfg
        self.T_w_c0 = None if T_w_c0 is None else np.asarray(T_w_c0, dtype=float)

    # -- one pair
    def _prepare(self, rgb: np.ndarray, depth_m: np.ndarray, K: np.ndarray):
        cfg = self.cfg
        if cfg.image_scale != 1.0:
            h, w = depth_m.shape
            size = (max(1, round(w * cfg.image_scale)), max(1, round(h * cfg.image_scale)))
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            depth_m = cv2.resize(depth_m, size, interpolation=cv2.INTER_NEAREST)
        depth_m = np.ascontiguousarray(depth_m, dtype=np.float32)
        if cfg.backend == "legacy":
            img = o3d.geometry.RGBDImage.create_from_color_and_depth(
                o3d.geometry.Image(np.ascontiguousarray(rgb)), o3d.geometry.Image(depth_m), depth_scale=1.0,
                depth_trunc=cfg.depth_max_m, convert_rgb_to_intensity=True)
        else:
            img = o3d.t.geometry.RGBDImage(o3d.t.geometry.Image(o3d.core.Tensor(np.ascontiguousarray(rgb))),
                                           o3d.t.geometry.Image(o3d.core.Tensor(depth_m)))
        return img, depth_m.shape

    def _scaled_K(self, K: np.ndarray) -> np.ndarray:
        s = self.cfg.image_scale
        if s == 1.0:
            return K
        Ks = K.copy()
        Ks[0, 0], Ks[1, 1] = K[0, 0] * s, K[1, 1] * s
        Ks[0, 2], Ks[1, 2] = (K[0, 2] + 0.5) * s - 0.5, (K[1, 2] + 0.5) * s - 0.5
        return Ks

    def odometry(self, src, tgt, K: np.ndarray, shape: tuple[int, int], T_init: np.ndarray) -> tuple[bool, np.ndarray, dict]:
        """(success, T_tgt_src, info) for prepared images (see :meth:`_prepare`)."""
        cfg = self.cfg
        if cfg.backend == "legacy":
            h, w = shape
            intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
            jac = (o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm() if cfg.term == "hybrid"
                   else o3d.pipelines.odometry.RGBDOdometryJacobianFromColorTerm())
            opt = o3d.pipelines.odometry.OdometryOption(
                iteration_number_per_pyramid_level=o3d.utility.IntVector(cfg.iterations_per_level),
                depth_diff_max=cfg.depth_diff_max_m, depth_min=cfg.depth_min_m, depth_max=cfg.depth_max_m)
            ok, T, info = o3d.pipelines.odometry.compute_rgbd_odometry(src, tgt, intr, T_init, jac, opt)
            T = np.asarray(T)
            ok = bool(ok) and bool(np.all(np.isfinite(T)))
            return ok, T, {"information_trace": float(np.trace(np.asarray(info)))}
        method = (o3d.t.pipelines.odometry.Method.Hybrid if cfg.term == "hybrid"
                  else o3d.t.pipelines.odometry.Method.Intensity)
        crit = [o3d.t.pipelines.odometry.OdometryConvergenceCriteria(n) for n in cfg.iterations_per_level]
        res = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
            src, tgt, o3d.core.Tensor(K), o3d.core.Tensor(T_init), depth_scale=1.0,
            depth_max=cfg.depth_max_m, criteria_list=crit, method=method)
        T = res.transformation.numpy()
        ok = bool(np.all(np.isfinite(T))) and float(res.fitness) >= cfg.min_fitness
        return ok, T, {"fitness": float(res.fitness), "inlier_rmse": float(res.inlier_rmse)}

    def relative_pose(self, ref: tuple[np.ndarray, np.ndarray], tgt: tuple[np.ndarray, np.ndarray], K: np.ndarray,
                      T_init: np.ndarray | None = None) -> tuple[bool, np.ndarray, dict]:
        """Convenience for one pair of (image, depth_m): (success, T_tgt_ref, info)."""
        Ks = self._scaled_K(np.asarray(K, float))
        a, shape = self._prepare(_to_rgb_u8(ref[0]), ref[1], K)
        b, _ = self._prepare(_to_rgb_u8(tgt[0]), tgt[1], K)
        return self.odometry(a, b, Ks, shape, np.eye(4) if T_init is None else T_init)

    # -- a sequence: one step per frame
    def frames(self, sequence: Any) -> Iterable:
        if self.cfg.depth_registration is None:
            return frames_of(sequence, color=True)
        return reregistered(sequence, self.cfg.depth_registration, self.name).frames(color=True)

    def start(self, sequence: Any) -> None:
        self._K = intrinsics_of(sequence)
        self._Ks = self._scaled_K(self._K)
        self._policy = self.cfg.keyframes or KeyframePolicyConfig()
        self._stamps: list[float] = []
        self._poses: list[np.ndarray] = []
        self._kf_idx: list[int] = []
        self._n_fail = self._n_fallback = 0
        self._kf = self._prev = None
        self._T_w_kf = self._T_w_prev = np.eye(4) if self.T_w_c0 is None else self.T_w_c0.copy()
        self._T_kf_prev = np.eye(4)
        self._gain: np.ndarray | None = None  # vignetting gain of the frames' size

    def _corrected(self, img: np.ndarray) -> np.ndarray:
        """The frame as 8-bit RGB, divided by the vignetting gain when ``vignetting`` is on."""
        rgb = _to_rgb_u8(img)
        if self.cfg.vignetting.mode == "off":
            return rgb
        if self._gain is None or self._gain.shape != rgb.shape[:2]:
            self._gain = gain_image(rgb.shape[:2], self._K, 0, self.cfg.vignetting)
        return correct_rgb_u8(rgb, self._gain)

    def step(self, k: int, frame: Any) -> None:
        cfg = self.cfg
        stamp, img, depth_m = frame
        cur, shape = self._prepare(self._corrected(img), depth_m, self._K)
        if self._kf is None:
            T_w_cur, new_kf = self._T_w_kf, True
        else:
            ok, T_c_kf, _info = self.odometry(self._kf, cur, self._Ks, shape, np.linalg.inv(self._T_kf_prev))
            if ok:
                T_w_cur = self._T_w_kf @ np.linalg.inv(T_c_kf)
                new_kf = needs_keyframe(np.linalg.inv(T_c_kf), self._policy)
            else:
                self._n_fail += 1
                T_w_cur = self._T_w_prev
                if cfg.fallback_to_previous and self._prev is not None and self._prev is not self._kf:
                    ok2, T_c_p, _ = self.odometry(self._prev, cur, self._Ks, shape, np.eye(4))
                    if ok2:
                        self._n_fallback += 1
                        T_w_cur = self._T_w_prev @ np.linalg.inv(T_c_p)
                new_kf = True
        if new_kf:
            self._kf, self._T_w_kf = cur, T_w_cur
            self._kf_idx.append(k)
        self._T_kf_prev = np.linalg.inv(self._T_w_kf) @ T_w_cur
        self._prev, self._T_w_prev = cur, T_w_cur
        self._stamps.append(float(stamp))
        self._poses.append(T_w_cur)

    def finish(self) -> EstimatorResult:
        cfg = self.cfg
        return EstimatorResult(
            name=self.name, kind=self.kind, stamps_s=np.asarray(self._stamps),
            poses=np.asarray(self._poses).reshape(-1, 4, 4), step_unit="frame",
            extra={"backend": cfg.backend, "term": cfg.term, "keyframes": len(self._kf_idx),
                   "depth_registration": ("dataset" if cfg.depth_registration is None
                                          else cfg.depth_registration.model_dump(mode="json")),
                   "keyframe_indices": list(self._kf_idx), "tracking_failures": self._n_fail,
                   "fallback_successes": self._n_fallback},
        )

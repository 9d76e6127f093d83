"""Radial vignetting of the colour camera, estimated from the sequence itself (no ground truth), and its
correction of the grey images.

Model (as in DSO's photometric calibration, Engel, Usenko and Cremers 2016): the grey value of a surface
point seen at image radius ``r`` is its radiance times a gain

    V(r) = 1 + v1 r^2 + v2 r^4 + v3 r^6,     r = |x - c| / (half image diagonal),

``x`` the full-resolution pixel, ``c`` the centre (the principal point plus an offset, default 0), so ``r = 1`` at the
corners of an image whose centre is the principal point. The gain is applied to the 8-bit grey values as
they are (a camera response ``g(E) = E^(1/gamma)`` turns a gain on the irradiance into a gain of the same
radial form on the grey values, so the grey-space gain is what the correction must divide out).
Correction: ``I / V(r)``, at whatever pyramid level the image is (:func:`gain_image` maps the level's
pixel centres to full-resolution coordinates, ``u_0 = (u + 0.5) 2^level - 0.5``, as
:mod:`app.rgbd.frontend.pyramid` does).

Estimation (:func:`estimate_vignetting`): frame pairs ``(a, b)`` with a relative pose ``T_b_a`` (the
tracker's own estimate of a first pass, or an alignment of the pair); every sampled pixel of ``a`` with
valid depth is warped into ``b``. The same surface point then has two grey values ``I_a`` at radius
``r_a`` and ``I_b`` at ``r_b``, and

    log I_a - log I_b = log V(r_a) - log V(r_b) + e_ab,

``e_ab`` one log exposure ratio per pair (auto exposure). Robust (Huber) least squares over the pixels of
all pairs gives ``(v1, v2[, v3])`` (and, optionally, the centre). Pixels are used only where the image is
smooth (|grad I| below a bound), neither dark nor saturated, and where the depth of ``b`` at the warped
pixel agrees with the warped depth (no occlusion): a small pose error then changes ``I_b`` by little.
A pure rotation moves points between radii; the pairs must rotate for ``V`` to be observable.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from app.core.config import StrictModel

MAX_COEFFICIENTS = 3  # v1, v2, v3 of r^2, r^4, r^6
# V must stay positive on the image: checked on this many radii in [0, R_CHECK_MAX]; the corners of a
# 640x480 image with the principal point 20 px off the centre reach r ~ 1.05
R_CHECK_MAX = 1.2
R_CHECK_SAMPLES = 121
MIN_GAIN = 0.05  # a gain below this somewhere on the image is rejected as a wrong configuration
# per-pixel selection of the estimator (grey in [0, 1] at the pyramid level of the images)
GREY_MIN, GREY_MAX = 0.04, 0.96  # dark pixels have a poor log ratio, saturated ones no ratio at all
GRAD_MAX_PER_PX = 0.02  # |grad I| bound: 0.5 px of pose error changes I_b by < 0.01 (1 %)
DEPTH_REL_TOL = 0.05  # the warped depth and the target's depth agree within this fraction (no occlusion)
HUBER_LOG = 0.02  # Huber threshold of the log-ratio residual (2 % of the grey value)


class VignettingConfig(StrictModel):
    """Radial vignetting gain of the colour images (module docstring); the grey images are divided by it."""

    mode: Literal["off", "radial"] = Field(
        "off", description="'radial': every grey image is divided by V(r) = 1 + v1 r^2 + v2 r^4 + v3 r^6 "
        "(r normalised by the half image diagonal, centre = the principal point + center_offset_px) before "
        "the pyramid is built; 'off': images as decoded (identity).")
    coefficients: list[float] = Field(
        default_factory=lambda: [0.0, 0.0, 0.0], description="(v1, v2, v3) of V(r), 1 to 3 values (missing "
        "ones are 0); estimated from the sequence by app.rgbd.frontend.vignetting.estimate_vignetting.")
    center_offset_px: tuple[float, float] = Field(
        (0.0, 0.0), description="Centre of V minus the principal point of K, at full resolution [px] (u, v).")

    @field_validator("coefficients")
    @classmethod
    def _n_coefficients(cls, v: list[float]) -> list[float]:
        if not 1 <= len(v) <= MAX_COEFFICIENTS:
            raise ValueError(f"vignetting.coefficients: 1 to {MAX_COEFFICIENTS} values (v1, v2, v3), got {len(v)}")
        return v

    @model_validator(mode="after")
    def _positive_gain(self) -> VignettingConfig:
        g = radial_gain(np.linspace(0.0, R_CHECK_MAX, R_CHECK_SAMPLES), self.coefficients)
        if float(g.min()) < MIN_GAIN:
            raise ValueError(f"vignetting.coefficients {self.coefficients}: the gain V(r) falls to {g.min():.3g} "
                             f"(< {MIN_GAIN}) for r <= {R_CHECK_MAX}")
        return self


def radial_gain(r: np.ndarray, coefficients: Sequence[float]) -> np.ndarray:
    """``V(r) = 1 + v1 r^2 + v2 r^4 + v3 r^6`` (as many terms as coefficients)."""
    r2 = np.asarray(r, dtype=float) ** 2
    g = np.ones_like(r2)
    p = np.ones_like(r2)
    for v in coefficients:
        p = p * r2
        g = g + float(v) * p
    return g


def full_resolution_coordinates(shape: tuple[int, int], level: int) -> tuple[np.ndarray, np.ndarray]:
    """Full-resolution coordinates ``(u_0, v_0)`` of the pixel centres of an image of ``shape`` at pyramid
    ``level`` (``u_0 = (u + 0.5) 2^level - 0.5``)."""
    h, w = shape
    s = float(2 ** level)
    u = (np.arange(w, dtype=float) + 0.5) * s - 0.5
    v = (np.arange(h, dtype=float) + 0.5) * s - 0.5
    return np.meshgrid(u, v)


def normalised_radius(u0: np.ndarray, v0: np.ndarray, center_px: Sequence[float],
                      full_shape: tuple[int, int]) -> np.ndarray:
    """``|x - c|`` over the half diagonal of the full-resolution image ``full_shape`` (h, w)."""
    h, w = full_shape
    half_diag = 0.5 * float(np.hypot(w, h))
    return np.hypot(np.asarray(u0) - center_px[0], np.asarray(v0) - center_px[1]) / half_diag


def center_of(cfg: VignettingConfig, K: np.ndarray) -> tuple[float, float]:
    """The centre of V at full resolution: K's principal point (K = full resolution) + ``center_offset_px``."""
    return float(K[0, 2]) + float(cfg.center_offset_px[0]), float(K[1, 2]) + float(cfg.center_offset_px[1])


def gain_image(shape: tuple[int, int], K: np.ndarray, level: int, cfg: VignettingConfig) -> np.ndarray:
    """``V`` at every pixel of an image of ``shape`` at pyramid ``level`` (K = full-resolution intrinsics),
    float32; ones when ``cfg.mode`` is 'off'."""
    if cfg.mode == "off":
        return np.ones(shape, dtype=np.float32)
    u0, v0 = full_resolution_coordinates(shape, level)
    full = (shape[0] * 2 ** level, shape[1] * 2 ** level)
    r = normalised_radius(u0, v0, center_of(cfg, np.asarray(K, float)), full)
    return radial_gain(r, cfg.coefficients).astype(np.float32)


def correct_gray(gray: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """Float grey image divided by the gain image (float32)."""
    gray = np.asarray(gray, dtype=np.float32)
    if gray.shape != gain.shape:
        raise ValueError(f"vignetting: grey image {gray.shape} and gain {gain.shape} differ in size")
    return gray / gain


def correct_rgb_u8(rgb: np.ndarray, gain: np.ndarray) -> np.ndarray:
    """uint8 RGB (H, W, 3) divided by the gain image, rounded and clipped to [0, 255]."""
    rgb = np.asarray(rgb)
    if rgb.shape[:2] != gain.shape:
        raise ValueError(f"vignetting: colour image {rgb.shape[:2]} and gain {gain.shape} differ in size")
    out = np.rint(rgb.astype(np.float32) / gain[..., None])
    return np.clip(out, 0, 255).astype(np.uint8)


@dataclass
class PairSamples:
    """Grey values of the same surface points in frames a and b, and their full-resolution pixels."""

    u_a: np.ndarray
    v_a: np.ndarray
    u_b: np.ndarray
    v_b: np.ndarray
    i_a: np.ndarray
    i_b: np.ndarray


def _bilinear(img: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    x0 = np.floor(x).astype(int)
    y0 = np.floor(y).astype(int)
    ax, ay = x - x0, y - y0
    return ((1 - ay) * ((1 - ax) * img[y0, x0] + ax * img[y0, x0 + 1])
            + ay * ((1 - ax) * img[y0 + 1, x0] + ax * img[y0 + 1, x0 + 1]))


def _grad_norm(img: np.ndarray) -> np.ndarray:
    gy, gx = np.gradient(np.asarray(img, dtype=float))
    return np.hypot(gx, gy)


def pair_samples(gray_a: np.ndarray, depth_a: np.ndarray, gray_b: np.ndarray, depth_b: np.ndarray,
                 K_level: np.ndarray, T_b_a: np.ndarray, level: int = 0, stride: int = 2) -> PairSamples:
    """Pixels of ``a`` (every ``stride``-th row and column) warped into ``b`` by ``T_b_a`` (grey float in
    [0, 1], depth [m], 0 = invalid, ``K_level`` the intrinsics of the images' level), kept where the
    selection of the module docstring holds; pixel coordinates returned at full resolution."""
    gray_a = np.asarray(gray_a, dtype=float)
    gray_b = np.asarray(gray_b, dtype=float)
    h, w = gray_a.shape
    if gray_b.shape != (h, w) or np.shape(depth_a) != (h, w) or np.shape(depth_b) != (h, w):
        raise ValueError("vignetting: the grey and depth images of a pair must have one size")
    v, u = np.mgrid[0:h:stride, 0:w:stride]
    u, v = u.ravel(), v.ravel()
    z = np.asarray(depth_a, dtype=float)[v, u]
    ia = gray_a[v, u]
    ga = _grad_norm(gray_a)[v, u]
    keep = (z > 0) & (ia > GREY_MIN) & (ia < GREY_MAX) & (ga < GRAD_MAX_PER_PX)
    u, v, z, ia = u[keep], v[keep], z[keep], ia[keep]
    fx, fy, cx, cy = K_level[0, 0], K_level[1, 1], K_level[0, 2], K_level[1, 2]
    P = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z])
    Q = T_b_a[:3, :3] @ P + T_b_a[:3, 3:4]
    zb = Q[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        ub = fx * Q[0] / zb + cx
        vb = fy * Q[1] / zb + cy
    inside = (zb > 0) & (ub >= 0) & (vb >= 0) & (ub < w - 1) & (vb < h - 1)
    u, v, ia, ub, vb, zb = u[inside], v[inside], ia[inside], ub[inside], vb[inside], zb[inside]
    ib = _bilinear(gray_b, ub, vb)
    gb = _bilinear(_grad_norm(gray_b), ub, vb)
    db = np.asarray(depth_b, dtype=float)[np.rint(vb).astype(int), np.rint(ub).astype(int)]
    ok = (ib > GREY_MIN) & (ib < GREY_MAX) & (gb < GRAD_MAX_PER_PX) & (db > 0) & (np.abs(db - zb) < DEPTH_REL_TOL * zb)
    s = float(2 ** level)

    def full(x):
        return (x + 0.5) * s - 0.5

    return PairSamples(full(u[ok]), full(v[ok]), full(ub[ok]), full(vb[ok]), ia[ok], ib[ok])


@dataclass
class VignettingEstimate:
    coefficients: tuple[float, ...]  # (v1, v2[, v3])
    center_px: tuple[float, float]  # full resolution
    log_exposure_ratios: np.ndarray  # one per pair: log(exposure_a / exposure_b)
    samples: int  # pixels used, all pairs
    pairs: int
    rms_log_residual: float  # after the fit, over all samples (robust fit: outliers included)
    rms_log_residual_initial: float  # with V = 1 and the exposure ratios alone fitted (the median ratio)

    def config(self, K: np.ndarray) -> VignettingConfig:
        """The correction ready for ``tracking.vignetting`` (K: the full-resolution intrinsics the estimate
        was made with; the centre becomes an offset from its principal point)."""
        off = (self.center_px[0] - float(K[0, 2]), self.center_px[1] - float(K[1, 2]))
        return VignettingConfig(mode="radial", coefficients=list(self.coefficients), center_offset_px=off)


def estimate_vignetting(samples: Sequence[PairSamples], K: np.ndarray, full_shape: tuple[int, int],
                        n_coefficients: int = 2, fit_center: bool = False) -> VignettingEstimate:
    """Robust least squares of the log-ratio model (module docstring) over the samples of all pairs:
    ``(v1 .. v_n)``, one log exposure ratio per pair and, with ``fit_center``, the centre (starting at
    the principal point of the full-resolution ``K``); ``full_shape`` = (h, w) of the full-resolution
    image (the radius normalisation)."""
    from scipy.optimize import least_squares

    if not 1 <= n_coefficients <= MAX_COEFFICIENTS:
        raise ValueError(f"n_coefficients: 1 to {MAX_COEFFICIENTS}, got {n_coefficients}")
    samples = [s for s in samples if len(s.i_a) > 0]
    if not samples:
        raise ValueError("vignetting: no usable pixel in any pair (no overlap, depth or smooth region)")
    n_pairs = len(samples)
    pair_of = np.concatenate([np.full(len(s.i_a), k) for k, s in enumerate(samples)])
    ua, va, ub, vb = (np.concatenate([getattr(s, n) for s in samples]) for n in ("u_a", "v_a", "u_b", "v_b"))
    y = np.log(np.concatenate([s.i_a for s in samples])) - np.log(np.concatenate([s.i_b for s in samples]))
    c0 = np.array([float(K[0, 2]), float(K[1, 2])])
    e0 = np.array([np.median(y[pair_of == k]) for k in range(n_pairs)])

    def unpack(x):
        v = x[:n_coefficients]
        c = x[n_coefficients:n_coefficients + 2] if fit_center else c0
        return v, c, x[len(x) - n_pairs:]

    def residual(x):
        v, c, e = unpack(x)
        ga = radial_gain(normalised_radius(ua, va, c, full_shape), v)
        gb = radial_gain(normalised_radius(ub, vb, c, full_shape), v)
        return y - np.log(np.maximum(ga, MIN_GAIN)) + np.log(np.maximum(gb, MIN_GAIN)) - e[pair_of]

    x0 = np.concatenate([np.zeros(n_coefficients), c0 if fit_center else [], e0])
    x_scale = np.concatenate([np.full(n_coefficients, 0.1), np.full(2, 10.0) if fit_center else [],
                              np.full(n_pairs, 0.01)])
    out = least_squares(residual, x0, loss="huber", f_scale=HUBER_LOG, x_scale=x_scale, method="trf")
    v, c, e = unpack(out.x)
    r0 = y - e0[pair_of]
    return VignettingEstimate(tuple(float(a) for a in v), (float(c[0]), float(c[1])), np.asarray(e, float),
                              int(len(y)), n_pairs, float(np.sqrt(np.mean(out.fun ** 2))),
                              float(np.sqrt(np.mean(r0 ** 2))))


def max_gain_difference(a: Sequence[float], b: Sequence[float], r_max: float = 1.0, n: int = 101) -> float:
    """``max |V_a(r) - V_b(r)|`` over ``r`` in [0, r_max]: how far two gains are apart on the image."""
    r = np.linspace(0.0, r_max, n)
    return float(np.max(np.abs(radial_gain(r, a) - radial_gain(r, b))))

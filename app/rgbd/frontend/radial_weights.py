"""Pixel weights from the photometric residual's scale as a function of the image radius.

Heteroscedastic noise model of the direct alignment: the photometric residual of a reference pixel at the
normalised image radius ``r`` (distance from the principal point over the half image diagonal, 1 at the
corners) has the robust scale ``sigma s(r)`` with

    s(r) = 1 + c1 r^2 + c2 r^4 (+ c3 r^6),

``sigma`` the scale the alignment fits per level. The alignment then normalises each residual by
``sigma s(r)`` (robust weight of the normalised residual, information weight ``1 / (sigma s(r))^2``), so
pixels where the residuals are wider -- e.g. at the border, where an uncorrected lens distortion moves the
projection most -- count less. ``s`` is estimated from the alignments' own converged residuals
(:func:`residual_scale_profile`, :func:`fit_profile`), never from ground truth.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from app.core.config import StrictModel
from app.rgbd.frontend.vignetting import normalised_radius as vignetting_radius
from app.rgbd.frontend.vignetting import radial_gain

_MAD_TO_SIGMA = 1.4826  # sigma of a Gaussian = 1.4826 * median absolute deviation
_MIN_SCALE = 0.05  # s(r) must stay above this on r in [0, R_MAX] (a weight of at most 400)
R_MAX = float(np.sqrt(2.0))  # radius bound checked: points of a wider level can sit a little past the corner


class RadialWeightConfig(StrictModel):
    """``alignment.radial_weight``: the photometric residual's relative scale s(r) by image radius."""

    mode: Literal["off", "profile"] = Field(
        "off", description="'off' (default) = every pixel has the same residual scale (the alignment as "
        "without this key, bit-identical); 'profile' = a reference pixel at normalised radius r (distance "
        "from the principal point over the half image diagonal) has the residual scale sigma * s(r), "
        "s(r) = 1 + c1 r^2 + c2 r^4 (+ c3 r^6) with c = coefficients: its residual is normalised by it "
        "(robust weight and information weight 1 / s(r)^2), on every level aligned.")
    coefficients: list[float] = Field(
        default_factory=lambda: [0.0, 0.0, 0.0], description="(c1[, c2[, c3]]) of s(r) for mode 'profile' "
        "(the default zeros: s = 1, every pixel the same scale through the weighted kernels), e.g. fitted by "
        "app.rgbd.frontend.radial_weights.fit_profile to the radial profile of converged residuals "
        "(docs/rgbd_direct_alignment.md, 'residual scale by image radius'). s must stay above 0.05 on "
        "r in [0, sqrt 2].")

    @model_validator(mode="after")
    def _check(self) -> RadialWeightConfig:
        if len(self.coefficients) > 3:
            raise ValueError(f"radial_weight.coefficients: at most 3 (c1, c2, c3), got {len(self.coefficients)}")
        if self.mode == "profile":
            if not self.coefficients:
                raise ValueError("radial_weight.mode 'profile' needs coefficients (c1[, c2[, c3]])")
            s = relative_scale(np.linspace(0.0, R_MAX, 201), self.coefficients)
            if not np.all(s > _MIN_SCALE):
                raise ValueError(f"radial_weight.coefficients {self.coefficients}: s(r) = {float(s.min()):.3f} "
                                 f"<= {_MIN_SCALE} somewhere on r in [0, sqrt 2]")
        return self

    @property
    def enabled(self) -> bool:
        return self.mode == "profile"


def relative_scale(r: np.ndarray, coefficients: Sequence[float]) -> np.ndarray:
    """``s(r) = 1 + sum_k c_k r^(2k)``: the even polynomial of the vignetting gain, with other coefficients."""
    return radial_gain(r, coefficients)


def normalised_radius(u: np.ndarray, v: np.ndarray, cx: float, cy: float, shape: tuple[int, int]) -> np.ndarray:
    """Distance of pixels ``(u, v)`` from the principal point ``(cx, cy)`` over the half diagonal of an image
    of ``shape`` (h, w), all in the same level's pixels."""
    return vignetting_radius(np.asarray(u, dtype=np.float64), np.asarray(v, dtype=np.float64), (cx, cy), shape)


def points_radius(pts: np.ndarray, K: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Normalised radius of reference-camera points ``pts`` (N, 3) re-projected with ``K`` (image ``shape``)."""
    z = pts[:, 2]
    u = K[0, 0] * pts[:, 0] / z + K[0, 2]
    v = K[1, 1] * pts[:, 1] / z + K[1, 2]
    return normalised_radius(u, v, float(K[0, 2]), float(K[1, 2]), shape)


def inverse_scale(pts: np.ndarray, K: np.ndarray, shape: tuple[int, int], cfg: RadialWeightConfig) -> np.ndarray:
    """``1 / s(r)`` per reference point (contiguous float64), the factor the alignment kernels apply."""
    return np.ascontiguousarray(1.0 / relative_scale(points_radius(pts, K, shape), cfg.coefficients))


@dataclass
class RadialProfile:
    """Robust scale of residuals in radial bins: ``scale[k]`` = 1.4826 MAD of the residuals whose radius is in
    ``[edges[k], edges[k + 1])`` (NaN with fewer than ``min_count`` residuals), ``count[k]`` of them."""

    edges: np.ndarray
    centers: np.ndarray  # median radius of each bin's residuals (bin midpoint if empty)
    scale: np.ndarray
    count: np.ndarray

    def relative(self) -> np.ndarray:
        """Scales over the innermost valid bin's."""
        ok = np.isfinite(self.scale)
        return self.scale / self.scale[np.argmax(ok)] if ok.any() else self.scale


def residual_scale_profile(radius: np.ndarray, residual: np.ndarray, edges: Sequence[float] | None = None,
                           min_count: int = 50) -> RadialProfile:
    """Radial profile of the residuals' robust scale (median absolute value, the residuals have median ~0
    at a converged alignment; the same statistic as the alignment's Huber scale). Default bins: 10 of
    width 0.1 on [0, 1] (the corners at 1)."""
    radius = np.asarray(radius, dtype=np.float64).ravel()
    residual = np.asarray(residual, dtype=np.float64).ravel()
    if radius.shape != residual.shape:
        raise ValueError(f"radius {radius.shape} and residual {residual.shape} differ in shape")
    e = np.linspace(0.0, 1.0, 11) if edges is None else np.asarray(edges, dtype=np.float64)
    if e.ndim != 1 or e.size < 2 or np.any(np.diff(e) <= 0):
        raise ValueError(f"edges must be increasing, got {list(e)}")
    nb = e.size - 1
    scale, count, centers = np.full(nb, np.nan), np.zeros(nb, dtype=int), 0.5 * (e[:-1] + e[1:])
    k = np.digitize(radius, e) - 1
    last = radius == e[-1]  # the last edge belongs to the last bin
    k[last] = nb - 1
    for b in range(nb):
        m = k == b
        count[b] = int(m.sum())
        if count[b] >= min_count:
            scale[b] = _MAD_TO_SIGMA * float(np.median(np.abs(residual[m])))
            centers[b] = float(np.median(radius[m]))
    return RadialProfile(e, centers, scale, count)


def fit_profile(profile: RadialProfile, n_coefficients: int = 1) -> tuple[float, list[float]]:
    """Least-squares fit of ``scale(r) = s0 (1 + c1 r^2 + ...)`` to the valid bins, each weighted by its
    count (the scale's variance ~ 1 / count). Returns ``(s0, [c1, ...])``: the coefficients of s(r) for
    :class:`RadialWeightConfig`, s0 the scale at the centre."""
    if not 1 <= n_coefficients <= 3:
        raise ValueError(f"n_coefficients must be 1, 2 or 3, got {n_coefficients}")
    ok = np.isfinite(profile.scale)
    if ok.sum() < n_coefficients + 1:
        raise ValueError(f"{int(ok.sum())} valid bins: too few for {n_coefficients} coefficients")
    r2 = profile.centers[ok] ** 2
    A = np.stack([r2 ** k for k in range(n_coefficients + 1)], axis=1)  # [1, r^2, r^4, ...] * (s0, s0 c1, ...)
    sw = np.sqrt(profile.count[ok].astype(np.float64))
    x, *_ = np.linalg.lstsq(A * sw[:, None], profile.scale[ok] * sw, rcond=None)
    s0 = float(x[0])
    return s0, [float(c / s0) for c in x[1:]]

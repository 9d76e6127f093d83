"""Depth-to-colour registration estimated from the data (sequences whose depth and colour cameras are not
registered, e.g. Microsoft 7-Scenes).

Model (the ``reproject`` mode of :class:`app.rgbd.tum.DepthRegistrationConfig`): a depth pixel ``(u_d, v_d)``
with depth ``Z`` is back-projected with the depth intrinsics ``(f, f, c_dx, c_dy)`` (the same focal length
as the colour camera's K), moved by the translation ``t = (t_x, t_y, 0)`` into the colour camera and
projected with the colour K. Its colour pixel is then

    u_c = u_d + (c_x - c_dx) + f t_x / Z,      v_c = v_d + (c_y - c_dy) + f t_y / Z:

a constant offset plus a parallax shift that falls with depth (the ~16 px / 18 px that line up the edges
of 7-Scenes frame 0 at ~1-2 m are mostly the constant). The four parameters ``(c_dx, c_dy, t_x, t_y)``
are estimated by minimising the photometric residual scale of direct alignments of frame pairs (the
alignment's own pose is re-estimated for every candidate registration, so a registration error is not
absorbed into a fixed pose): a wrong registration paints the colour of one surface onto the depth of
another, which no pose explains. Nelder-Mead on the mean robust scale (the cost is piecewise constant on a
fine scale, because ``register_depth`` rounds to whole colour pixels, so the simplex starts pixels wide).

No ground truth is used: pairs are consecutive frames ``stride`` apart, aligned from the identity.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from app.rgbd.frontend.alignment import DirectAlignmentConfig, align
from app.rgbd.frontend.pyramid import build_pyramid
from app.rgbd.tum import DepthRegistrationConfig, register_depth


@dataclass
class RegistrationEstimate:
    registration: DepthRegistrationConfig  # ready for dataset.registration
    params: tuple[float, float, float, float]  # (c_dx, c_dy, t_x [m], t_y [m])
    cost: float  # mean photometric robust scale of the pairs at the estimate
    cost_initial: float  # ... at the initial registration
    evaluations: int


def reproject_registration(K: np.ndarray, params: Sequence[float]) -> DepthRegistrationConfig:
    """The ``reproject`` registration of the model in the module docstring."""
    c_dx, c_dy, t_x, t_y = (float(p) for p in params)
    T = np.eye(4)
    T[0, 3], T[1, 3] = t_x, t_y
    return DepthRegistrationConfig(mode="reproject", depth_fx=float(K[0, 0]), depth_fy=float(K[1, 1]),
                                   depth_cx=c_dx, depth_cy=c_dy, T_c_d=T.tolist())


def pair_cost(gray: Sequence[np.ndarray], depth_raw_m: Sequence[np.ndarray], K: np.ndarray,
              pairs: Sequence[tuple[int, int]], reg: DepthRegistrationConfig,
              alignment: DirectAlignmentConfig) -> float:
    """Mean photometric robust scale of the pairs' alignments (frame a = reference, b = target) with the
    depth registered by ``reg``; a failed alignment counts as the largest scale seen (never better)."""
    shape = gray[0].shape
    pyr: dict[int, list] = {}

    def pyramid(i: int):
        if i not in pyr:
            pyr[i] = build_pyramid(gray[i], register_depth(depth_raw_m[i], reg, K, shape), K, alignment.levels)
        return pyr[i]

    scales = []
    failed = 0
    for a, b in pairs:
        res = align(pyramid(a), pyramid(b), alignment)
        if res.success:
            scales.append(res.robust_scale)
        else:
            failed += 1
    if not scales:
        return float("inf")
    return float((np.sum(scales) + failed * np.max(scales)) / (len(scales) + failed))


def estimate_registration(gray: Sequence[np.ndarray], depth_raw_m: Sequence[np.ndarray], K: np.ndarray,
                          pairs: Sequence[tuple[int, int]], init: Sequence[float],
                          alignment: DirectAlignmentConfig | None = None, step_px: float = 3.0,
                          step_m: float = 0.01, max_evaluations: int = 80) -> RegistrationEstimate:
    """Nelder-Mead over ``(c_dx, c_dy, t_x, t_y)`` from ``init`` (see the module docstring); ``gray`` are
    float grey images, ``depth_raw_m`` the unregistered depth images [m] of the same frames."""
    from scipy.optimize import minimize

    acfg = alignment or DirectAlignmentConfig()
    K = np.asarray(K, dtype=float)
    n_eval = 0

    def f(p: np.ndarray) -> float:
        nonlocal n_eval
        n_eval += 1
        return pair_cost(gray, depth_raw_m, K, pairs, reproject_registration(K, p), acfg)

    x0 = np.asarray(init, dtype=float)
    simplex = np.vstack([x0] + [x0 + np.eye(4)[k] * (step_px if k < 2 else step_m) for k in range(4)])
    c0 = f(x0)
    out = minimize(f, x0, method="Nelder-Mead",
                   options={"initial_simplex": simplex, "maxfev": max_evaluations, "xatol": 0.25,
                            "fatol": 1e-6})
    p = tuple(float(v) for v in out.x)
    return RegistrationEstimate(reproject_registration(K, p), p, float(out.fun), c0, n_eval)

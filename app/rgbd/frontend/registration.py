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

Extended model (:data:`PARAMETERS`): besides the four above, a rotation ``r_z`` [rad] of the depth camera
about the optical axis (``T_c_d = [Rz(r_z) | t]``; rotations about x and y are, to first order, the
principal-point offsets already fitted), a depth-camera focal length ``f_d`` [px] different from the colour
one (a magnification between the images), and a depth scale factor ``s`` (metric depth = ``s`` x the file's
depth / ``dataset.depth_scale``, i.e. ``dataset.depth_scale`` = file units per metre / ``s``). Any subset
is fitted (``free``); the others stay at ``init``.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from app.rgbd.frontend.alignment import DirectAlignmentConfig, align
from app.rgbd.frontend.pyramid import build_pyramid
from app.rgbd.tum import DepthRegistrationConfig, register_depth


# the parameters of the extended model (module docstring) and the first simplex step of each
PARAMETERS = ("c_dx", "c_dy", "t_x", "t_y", "r_z", "f_d", "s")
SIMPLEX_STEP = {"c_dx": 3.0, "c_dy": 3.0, "t_x": 0.01, "t_y": 0.01, "r_z": 0.005, "f_d": 10.0, "s": 0.02}
# Nelder-Mead stops when the simplex is this small in every parameter (about a tenth of a pixel's effect
# at 1-2 m) or the cost changes less than COST_TOL
PARAM_TOL = {"c_dx": 0.25, "c_dy": 0.25, "t_x": 5e-4, "t_y": 5e-4, "r_z": 2e-4, "f_d": 0.5, "s": 1e-3}
COST_TOL = 1e-6


@dataclass
class RegistrationEstimate:
    registration: DepthRegistrationConfig  # ready for dataset.registration
    params: tuple[float, ...]  # (c_dx, c_dy, t_x [m], t_y [m]) or, extended, the PARAMETERS values
    cost: float  # mean photometric robust scale of the pairs at the estimate
    cost_initial: float  # ... at the initial registration
    evaluations: int
    depth_scale_factor: float = 1.0  # s: dataset.depth_scale = file units per metre / s


def _full(K: np.ndarray, params: Sequence[float]) -> dict[str, float]:
    """The extended parameters from 4 (c_dx, c_dy, t_x, t_y) or len(PARAMETERS) values."""
    p = [float(v) for v in params]
    if len(p) == 4:
        p += [0.0, float(K[0, 0]), 1.0]
    if len(p) != len(PARAMETERS):
        raise ValueError(f"registration parameters: expected 4 or {len(PARAMETERS)} values, got {len(p)}")
    return dict(zip(PARAMETERS, p))


def reproject_registration(K: np.ndarray, params: Sequence[float]) -> DepthRegistrationConfig:
    """The ``reproject`` registration of the model in the module docstring: ``params`` = (c_dx, c_dy, t_x,
    t_y) (depth focal = colour focal, no rotation) or the extended PARAMETERS (the depth scale ``s`` is not
    part of the registration: see :func:`depth_scale_factor`)."""
    q = _full(K, params)
    T = np.eye(4)
    c, s = np.cos(q["r_z"]), np.sin(q["r_z"])
    T[:2, :2] = [[c, -s], [s, c]]
    T[0, 3], T[1, 3] = q["t_x"], q["t_y"]
    f_d = q["f_d"] if len(params) != 4 else None
    return DepthRegistrationConfig(mode="reproject", depth_fx=float(K[0, 0]) if f_d is None else f_d,
                                   depth_fy=float(K[1, 1]) if f_d is None else f_d,
                                   depth_cx=q["c_dx"], depth_cy=q["c_dy"], T_c_d=T.tolist())


def depth_scale_factor(K: np.ndarray, params: Sequence[float]) -> float:
    """The depth scale factor ``s`` of ``params`` (1 for the 4-parameter model)."""
    return _full(K, params)["s"]


def pair_cost(gray: Sequence[np.ndarray], depth_raw_m: Sequence[np.ndarray], K: np.ndarray,
              pairs: Sequence[tuple[int, int]], reg: DepthRegistrationConfig,
              alignment: DirectAlignmentConfig, depth_scale: float = 1.0) -> float:
    """Mean photometric robust scale of the pairs' alignments (frame a = reference, b = target) with the
    depth (times ``depth_scale``) registered by ``reg``; a failed alignment counts as the largest scale seen
    (never better)."""
    shape = gray[0].shape
    pyr: dict[int, list] = {}

    def pyramid(i: int):
        if i not in pyr:
            d = depth_raw_m[i]
            if depth_scale != 1.0:
                d = np.asarray(d, np.float32) * np.float32(depth_scale)
            pyr[i] = build_pyramid(gray[i], register_depth(d, reg, K, shape), K, alignment.levels)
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
                          step_m: float = 0.01, max_evaluations: int = 80,
                          free: Sequence[str] | None = None) -> RegistrationEstimate:
    """Nelder-Mead over ``(c_dx, c_dy, t_x, t_y)`` from ``init`` (see the module docstring); ``gray`` are
    float grey images, ``depth_raw_m`` the unregistered depth images [m] of the same frames.

    ``free`` (names of :data:`PARAMETERS`): fit the extended model instead, ``init`` then holds all of
    PARAMETERS (or the 4 basic ones, extended with r_z = 0, f_d = colour focal, s = 1) and only the named
    ones move (first simplex steps SIMPLEX_STEP, stopping at PARAM_TOL)."""
    from scipy.optimize import minimize

    acfg = alignment or DirectAlignmentConfig()
    K = np.asarray(K, dtype=float)
    n_eval = 0
    if free is None:
        names, full0, extended = PARAMETERS[:4], np.asarray(init, dtype=float), False
        steps = {"c_dx": step_px, "c_dy": step_px, "t_x": step_m, "t_y": step_m}
        if len(full0) != 4:
            raise ValueError("the basic model takes 4 initial values (c_dx, c_dy, t_x, t_y)")
    else:
        unknown = [n for n in free if n not in PARAMETERS]
        if unknown or not free:
            raise ValueError(f"free: unknown or no parameters {unknown}; choose from {PARAMETERS}")
        names, full0, extended = tuple(free), np.array(list(_full(K, init).values())), True
        steps = SIMPLEX_STEP
    idx = [PARAMETERS.index(n) for n in names]

    def params_of(x: np.ndarray) -> np.ndarray:
        p = full0.copy()
        p[idx] = x
        return p

    def f(x: np.ndarray) -> float:
        nonlocal n_eval
        n_eval += 1
        p = params_of(x)
        return pair_cost(gray, depth_raw_m, K, pairs, reproject_registration(K, p), acfg,
                         depth_scale_factor(K, p) if extended else 1.0)

    x0 = full0[idx]
    m = len(idx)
    simplex = np.vstack([x0] + [x0 + np.eye(m)[k] * steps[names[k]] for k in range(m)])
    c0 = f(x0)
    if extended:  # xatol is one number: the parameters are scaled so that PARAM_TOL of each is 1
        tol = np.array([PARAM_TOL[n] for n in names])
        out = minimize(lambda z: f(z * tol), x0 / tol, method="Nelder-Mead",
                       options={"initial_simplex": simplex / tol, "maxfev": max_evaluations, "xatol": 1.0,
                                "fatol": COST_TOL})
        x = out.x * tol
    else:
        out = minimize(f, x0, method="Nelder-Mead",
                       options={"initial_simplex": simplex, "maxfev": max_evaluations, "xatol": 0.25,
                                "fatol": COST_TOL})
        x = out.x
    p = params_of(x)
    p_out = tuple(float(v) for v in (p if extended else p[:4]))
    return RegistrationEstimate(reproject_registration(K, p_out), p_out, float(out.fun), c0, n_eval,
                                depth_scale_factor(K, p) if extended else 1.0)

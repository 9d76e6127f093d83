"""Colour-camera intrinsics estimated from the data (no ground truth): the focal length ``f = fx = fy`` and
then the principal point ``(cx, cy)`` that minimise the photometric residual scale of direct alignments of
frame pairs.

Why the images constrain ``f``: a camera rotating by ``theta`` moves a pixel ``u`` px from the principal
point by ``~ f theta + u^2 theta / f``; a pose alone can explain the first-order motion with any ``f``, but
not the second-order term at the periphery (at ``u = 320`` px a 3 deg pan moves the border ~9 px more than
the centre, so a 10 % focal error leaves ~0.9 px of misregistration that no pose removes). The alignment of
every pair is redone for every candidate (from the identity), so the pose is never held at a value that
belongs to another ``K``.

The depth image is registered into the colour camera with the candidate colour ``K`` (the depth camera's
own intrinsics and the extrinsic ``T_c_d`` of ``registration`` stay as they are: the depth camera is a
separate camera); a registered sensor passes the identity registration (``DepthRegistrationConfig()``, a
zero shift). A registration estimated with another colour ``K`` can be re-estimated at the new one with
:func:`app.rgbd.frontend.registration.estimate_registration` (:func:`reestimate_registration`).

Procedure of :func:`calibrate_colour_intrinsics`: the cost on a grid of focal lengths, a parabola through
the grid minimum and its neighbours (the cost is smooth on the grid's scale, piecewise constant on a much
finer one because ``register_depth`` rounds to whole pixels), then the same for ``cx`` and ``cy`` at the
chosen ``f``.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from app.rgbd.frontend.alignment import DirectAlignmentConfig
from app.rgbd.frontend.registration import RegistrationEstimate, estimate_registration, pair_cost
from app.rgbd.tum import DepthRegistrationConfig


def colour_K(f_px: float, cx_px: float, cy_px: float) -> np.ndarray:
    """Pinhole K with ``fx = fy = f_px``."""
    return np.array([[f_px, 0.0, cx_px], [0.0, f_px, cy_px], [0.0, 0.0, 1.0]])


@dataclass
class Sweep:
    """Cost of one parameter on a grid and the parabola-refined minimum."""

    name: str  # "f", "cx" or "cy"
    values: tuple[float, ...]
    costs: tuple[float, ...]
    best: float  # refined minimum (the grid minimum if it lies on the grid's border)
    on_border: bool  # the grid minimum is the first or last value: widen the grid


@dataclass
class IntrinsicsEstimate:
    K: np.ndarray  # 3x3 colour K at the estimate
    sweeps: tuple[Sweep, ...]
    cost: float  # mean robust scale of the pairs at K
    cost_initial: float  # ... at the initial K


def intrinsics_cost(gray: Sequence[np.ndarray], depth_raw_m: Sequence[np.ndarray], K_colour: np.ndarray,
                    pairs: Sequence[tuple[int, int]], registration: DepthRegistrationConfig,
                    alignment: DirectAlignmentConfig | None = None) -> float:
    """Mean photometric robust scale of the pairs' alignments with colour intrinsics ``K_colour`` (the
    depth registered by ``registration`` into that camera; a failed alignment counts as the worst seen)."""
    return pair_cost(gray, depth_raw_m, np.asarray(K_colour, dtype=float), pairs, registration,
                     alignment or DirectAlignmentConfig())


def _parabola_min(values: Sequence[float], costs: Sequence[float]) -> tuple[float, bool]:
    """Vertex of the parabola through the grid minimum and its two neighbours (clamped to them)."""
    k = int(np.argmin(costs))
    if k == 0 or k == len(values) - 1:
        return float(values[k]), True
    x = np.asarray(values[k - 1:k + 2], dtype=float)
    y = np.asarray(costs[k - 1:k + 2], dtype=float)
    a, b, _ = np.polyfit(x, y, 2)
    if a <= 0:
        return float(values[k]), False
    return float(np.clip(-b / (2 * a), x[0], x[2])), False


def sweep(gray: Sequence[np.ndarray], depth_raw_m: Sequence[np.ndarray], K0: np.ndarray,
          pairs: Sequence[tuple[int, int]], registration: DepthRegistrationConfig, name: str,
          values: Sequence[float], alignment: DirectAlignmentConfig | None = None) -> Sweep:
    """The cost with one of ``f`` (fx = fy), ``cx``, ``cy`` of ``K0`` set to each of ``values``."""
    if name not in ("f", "cx", "cy"):
        raise ValueError(f"sweep: unknown intrinsic {name!r}; choose 'f', 'cx' or 'cy'")
    if len(values) < 3:
        raise ValueError("sweep: need at least 3 values")
    f0, cx0, cy0 = float(K0[0, 0]), float(K0[0, 2]), float(K0[1, 2])
    costs = []
    for v in values:
        K = colour_K(v if name == "f" else f0, v if name == "cx" else cx0, v if name == "cy" else cy0)
        costs.append(intrinsics_cost(gray, depth_raw_m, K, pairs, registration, alignment))
    best, border = _parabola_min(values, costs)
    return Sweep(name, tuple(float(v) for v in values), tuple(costs), best, border)


def calibrate_colour_intrinsics(gray: Sequence[np.ndarray], depth_raw_m: Sequence[np.ndarray], K0: np.ndarray,
                                pairs: Sequence[tuple[int, int]], registration: DepthRegistrationConfig,
                                focal_px: Sequence[float], principal_offsets_px: Sequence[float] | None = None,
                                alignment: DirectAlignmentConfig | None = None) -> IntrinsicsEstimate:
    """The procedure of the module docstring: ``f`` over ``focal_px``, then (if ``principal_offsets_px`` is
    given) ``cx`` and ``cy`` over ``K0``'s values plus those offsets, each at the previous estimate."""
    K0 = np.asarray(K0, dtype=float)
    c0 = intrinsics_cost(gray, depth_raw_m, K0, pairs, registration, alignment)
    s_f = sweep(gray, depth_raw_m, K0, pairs, registration, "f", focal_px, alignment)
    K = colour_K(s_f.best, K0[0, 2], K0[1, 2])
    sweeps = [s_f]
    if principal_offsets_px is not None:
        for name, idx in (("cx", (0, 2)), ("cy", (1, 2))):
            s = sweep(gray, depth_raw_m, K, pairs, registration, name,
                      [K[idx] + d for d in principal_offsets_px], alignment)
            K = K.copy()
            K[idx] = s.best
            sweeps.append(s)
    cost = intrinsics_cost(gray, depth_raw_m, K, pairs, registration, alignment)
    return IntrinsicsEstimate(K, tuple(sweeps), cost, c0)


def reestimate_registration(gray: Sequence[np.ndarray], depth_raw_m: Sequence[np.ndarray], K_colour: np.ndarray,
                            pairs: Sequence[tuple[int, int]], registration: DepthRegistrationConfig,
                            alignment: DirectAlignmentConfig | None = None,
                            max_evaluations: int = 80) -> RegistrationEstimate:
    """Re-fit the depth principal point and the translation ``(t_x, t_y)`` of a ``reproject``
    registration at colour intrinsics ``K_colour``; the depth focal length (``depth_fx``) stays, the
    rotation of ``T_c_d`` must be the identity (the estimator's model)."""
    if registration.mode != "reproject" or registration.depth_fx != registration.depth_fy:
        raise ValueError("reestimate_registration: needs a 'reproject' registration with depth_fx == depth_fy")
    T = np.asarray(registration.T_c_d if registration.T_c_d is not None else np.eye(4), dtype=float)
    if not np.allclose(T[:3, :3], np.eye(3)) or abs(T[2, 3]) > 0:
        raise ValueError("reestimate_registration: T_c_d must be a translation (t_x, t_y, 0)")
    init = (registration.depth_cx, registration.depth_cy, T[0, 3], T[1, 3], 0.0, registration.depth_fx, 1.0)
    return estimate_registration(gray, depth_raw_m, K_colour, pairs, init, alignment,
                                 max_evaluations=max_evaluations, free=("c_dx", "c_dy", "t_x", "t_y"))

"""Colour intrinsics from the data (app/rgbd/frontend/intrinsics_calibration.py): on exact renders of a
textured room taken with a known focal length, the procedure started from a wrong one (the 7-Scenes depth
default 585 px, 12.5 % too long) recovers it from the photometric residual scale of frame pairs alone."""
from __future__ import annotations

import numpy as np
import pytest
from _rgbd_synth import pose, render

from app.rgbd.frontend.alignment import DirectAlignmentConfig
from app.rgbd.frontend.intrinsics_calibration import (_parabola_min, calibrate_colour_intrinsics, colour_K,
                                                      reestimate_registration, sweep)
from app.rgbd.tum import DepthRegistrationConfig

F_TRUE_PX = 520.0  # the renders' focal length (a Kinect v1 colour camera's order of magnitude)
F_WRONG_PX = 585.0  # the start: the depth camera default of 7-Scenes
# not whole pixels: the renderer divides by ray components, which are exactly 0 on a pixel row/column
# through a whole-pixel principal point
C_TRUE_PX = (318.6, 243.3)
FOCAL_GRID_PX = (470.0, 495.0, 520.0 - 7.0, 545.0, 570.0, 595.0)  # 25 px apart; the truth is not a grid node
# the parabola through grid points 25 px apart: measured f = 521.0 px (1.0 px off); 5 px (1 %) is under
# the 7 px of the nearest grid node, so picking the grid minimum alone fails
FOCAL_TOL_PX = 5.0
# the principal point on a 12 px grid, parabola refined: measured 317.7 / 244.6 px (0.9 / 1.3 px off);
# 3 px is a quarter of the grid step
PRINCIPAL_TOL_PX = 3.0
IDENTITY = DepthRegistrationConfig()  # rendered depth is already in the colour camera
ALIGN = DirectAlignmentConfig(robust="huber")
# camera motions of the pairs: 2-3 deg pans and tilts with a few cm of translation, like 7-Scenes frames
# 8 apart (median 0.38 deg per frame)
MOTIONS = (
    ((0.01, 0.0, 0.02), (0.0, 0.05, 0.0)),
    ((0.0, 0.01, 0.0), (0.04, 0.0, 0.0)),
    ((-0.02, 0.0, 0.01), (0.0, -0.05, 0.01)),
    ((0.0, -0.01, 0.02), (-0.04, 0.03, 0.0)),
)


@pytest.fixture(scope="module")
def rendered_pairs():
    K = colour_K(F_TRUE_PX, *C_TRUE_PX)
    gray, depth, pairs = [], [], []
    for k, (t, r) in enumerate(MOTIONS):
        T0 = pose((0.1 * k - 0.15, 0.05 * k, 0.2), (0.0, 0.3 * k - 0.45, 0.0))
        for T in (T0, T0 @ pose(t, r)):
            g, d = render(T, K, noise_sigma=2.0 / 255.0, noise_seed=len(gray))
            gray.append(g)
            depth.append(d)
        pairs.append((2 * k, 2 * k + 1))
    return gray, depth, pairs


def test_parabola_vertex_and_border():
    x = (1.0, 2.0, 3.0, 4.0)
    assert _parabola_min(x, [(v - 2.3) ** 2 for v in x]) == (pytest.approx(2.3), False)
    assert _parabola_min(x, [4.0, 3.0, 2.0, 1.0]) == (4.0, True)  # minimum on the border: flagged


def test_focal_length_recovered_from_a_wrong_start(rendered_pairs):
    gray, depth, pairs = rendered_pairs
    K0 = colour_K(F_WRONG_PX, *C_TRUE_PX)
    est = calibrate_colour_intrinsics(gray, depth, K0, pairs, IDENTITY, FOCAL_GRID_PX, alignment=ALIGN)
    (s_f,) = est.sweeps
    assert not s_f.on_border
    assert abs(est.K[0, 0] - F_TRUE_PX) < FOCAL_TOL_PX, s_f
    assert est.K[0, 0] == est.K[1, 1]
    assert est.cost < est.cost_initial


def test_principal_point_sweep_prefers_the_true_one(rendered_pairs):
    gray, depth, pairs = rendered_pairs
    K = colour_K(F_TRUE_PX, C_TRUE_PX[0] + 12.0, C_TRUE_PX[1] - 12.0)  # both 12 px off
    s_x = sweep(gray, depth, K, pairs, IDENTITY, "cx", [K[0, 2] + d for d in (-24.0, -12.0, 0.0, 12.0)], ALIGN)
    s_y = sweep(gray, depth, K, pairs, IDENTITY, "cy", [K[1, 2] + d for d in (-12.0, 0.0, 12.0, 24.0)], ALIGN)
    # the grid minimum is the true value on each axis (the grid's nodes are 12 px apart), the parabola
    # lands within PRINCIPAL_TOL_PX of it
    assert s_x.values[int(np.argmin(s_x.costs))] == pytest.approx(C_TRUE_PX[0]), s_x
    assert s_y.values[int(np.argmin(s_y.costs))] == pytest.approx(C_TRUE_PX[1]), s_y
    assert abs(s_x.best - C_TRUE_PX[0]) < PRINCIPAL_TOL_PX and abs(s_y.best - C_TRUE_PX[1]) < PRINCIPAL_TOL_PX


def test_bad_inputs_name_the_problem():
    with pytest.raises(ValueError, match="unknown intrinsic"):
        sweep([], [], np.eye(3), [], IDENTITY, "fx", [1.0, 2.0, 3.0])
    with pytest.raises(ValueError, match="'reproject' registration"):
        reestimate_registration([], [], np.eye(3), [], IDENTITY)
    rot = DepthRegistrationConfig(mode="reproject", depth_fx=585.0, depth_fy=585.0, depth_cx=320.0, depth_cy=240.0,
                                  T_c_d=[[0, -1, 0, 0], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    with pytest.raises(ValueError, match="translation"):
        reestimate_registration([], [], np.eye(3), [], rot)

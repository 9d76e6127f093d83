"""Regression test of the sideways-translation bias of direct alignment at depth edges.

A known pure sideways translation in front of a scene with many vertical depth edges (bars 1 m away in
front of a wall 3 m away, high-contrast textures): without the occlusion gate, target pixels whose
bilinear look-up mixes bar and wall (and wall pixels occluded by a bar) show less parallax than the depths
predict, so the translation comes out short and a rotation about the vertical axis makes up the mean image
shift (measured on synthetic fr2/desk: +17 mdeg per keyframe edge; docs/rgbd_direct_alignment.md).
"""
import numpy as np

from app.rgbd.frontend.alignment import DirectAlignmentConfig, align
from app.rgbd.frontend.pyramid import build_pyramid
from factors.se3 import inv_se3, log_se3

K = np.array([[260.0, 0.0, 159.5], [0.0, 260.0, 119.5], [0.0, 0.0, 1.0]])
W, H = 320, 240
Z_BAR, Z_WALL = 1.0, 3.0
BAR_PERIOD_M, BAR_WIDTH_M = 0.24, 0.10  # vertical bars every 24 cm: ~13 depth edges across the view
TX_M = 0.04  # sideways camera motion: ~7 px parallax between bars and wall at level 0
# rotation-about-y error on this pair, measured: gate off -20.1 mdeg (tx +0.87 mm), gate on -0.7 mdeg
# (tx +0.04 mm). The bounds sit between: ~10x the gated error, under half the ungated one.
ROT_Y_TOL_MDEG = 8.0
TRANS_X_TOL_MM = 0.4


def _texture(x, y, phase):
    return (0.5 + 0.18 * np.sin(2 * np.pi * x / 0.25 + phase) * np.cos(2 * np.pi * y / 0.33)
            + 0.12 * np.sin(2 * np.pi * (x + 0.6 * y) / 0.11 + 2 * phase))


def _render(cam_x, noise_seed):
    """Point-sampled (ray through each pixel centre) grey image and depth of the bars + wall scene."""
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    dx, dy = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    xb = cam_x + dx * Z_BAR
    on_bar = np.mod(xb, BAR_PERIOD_M) < BAR_WIDTH_M
    z = np.where(on_bar, Z_BAR, Z_WALL)
    X, Y = cam_x + dx * z, dy * z
    gray = np.where(on_bar, 0.25 + 0.6 * _texture(X, Y, 1.0), 0.15 + 0.7 * _texture(X, Y, 4.0))
    gray = gray + np.random.default_rng(noise_seed).normal(0.0, 1.5 / 255.0, gray.shape)
    gray = np.round(np.clip(gray, 0, 1) * 255.0) / 255.0
    return gray.astype(np.float32), z.astype(np.float32)


def _error(occlusion_rel_tol):
    g_r, d_r = _render(0.0, 1)
    g_t, d_t = _render(TX_M, 2)
    cfg = DirectAlignmentConfig(levels=4, finest_level=0, coarsest_level=3, occlusion_rel_tol=occlusion_rel_tol)
    res = align(build_pyramid(g_r, d_r, K, 4), build_pyramid(g_t, d_t, K, 4), cfg)
    T_true = np.eye(4)
    T_true[0, 3] = -TX_M  # T_t_r: reference points into the target camera (moved by +TX_M in x)
    assert res.success, res.reason
    return log_se3(inv_se3(T_true) @ res.T_t_r)


def test_sideways_translation_has_no_rotation_bias():
    e = _error(DirectAlignmentConfig().occlusion_rel_tol)
    assert abs(np.rad2deg(e[4]) * 1e3) < ROT_Y_TOL_MDEG, e
    assert abs(e[0]) * 1e3 < TRANS_X_TOL_MM, e


def test_without_the_gate_the_bias_is_there():
    """Documents the mechanism (and that the scene exercises it): the gate off reproduces the bias."""
    e = _error(0.0)
    assert abs(np.rad2deg(e[4]) * 1e3) > ROT_Y_TOL_MDEG, e

"""The reference-side depth-edge mask (alignment.reference_edge_rel_tol / _dilation_px / _levels).

With depth registered to the colour image only approximately (7-Scenes: two unregistered cameras), the
reference pixels next to a depth edge carry the other surface's depth. The mechanism test renders the
bars-in-front-of-a-wall scene of tests/test_occlusion_bias.py, shifts both depth images 2 px sideways
against the colour (a registration error) and aligns a known sideways translation: without the mask the
translation comes out short and a rotation about the vertical axis makes up the image shift; with the
mask both are gone; with the depth registered exactly (the control) the unmasked alignment has no bias.
"""
import numpy as np
import pytest

from app.rgbd.frontend.alignment import DirectAlignmentConfig, _edge_rel_tol, _LevelProblem, align
from app.rgbd.frontend.pyramid import build_pyramid, reference_depth_edges
from factors.se3 import inv_se3, log_se3
# the target-side gate's scene: vertical bars every 24 cm, 1 m in front of a wall at 3 m, a 4 cm sideways move
# (~7 px parallax between bars and wall at level 0), point-sampled grey image and depth
from test_occlusion_bias import K, TX_M, _render
SHIFT_PX = 2  # the depth images' registration error against the colour images
MASK = dict(reference_edge_rel_tol=0.03, reference_edge_dilation_px=2, reference_edge_levels=2)
# Errors of this pair, measured (x translation / rotation about y): shifted depth, no mask -1.02 mm /
# +12.9 mdeg; shifted depth with the mask -0.06 mm / -1.1 mdeg; exact depth, no mask -0.10 mm / +3.4 mdeg.
# The bounds sit between the biased and the unbiased errors: 3x the largest unbiased translation error,
# 1.5x the largest unbiased rotation error, under a third / under half of the biased ones.
TRANS_X_TOL_MM = 0.3
ROT_Y_TOL_MDEG = 5.0


def _misregistered(depth, shift_px):
    """The depth image moved ``shift_px`` columns right against the colour; the uncovered columns invalid."""
    out = np.roll(depth, shift_px, axis=1)
    out[:, :shift_px] = 0.0
    return out


def _pair(shift_px):
    g_r, d_r = _render(0.0, 1)
    g_t, d_t = _render(TX_M, 2)
    if shift_px:
        d_r, d_t = _misregistered(d_r, shift_px), _misregistered(d_t, shift_px)
    return build_pyramid(g_r, d_r, K, 4), build_pyramid(g_t, d_t, K, 4)


def _error(shift_px, **mask):
    ref, tgt = _pair(shift_px)
    cfg = DirectAlignmentConfig(levels=4, finest_level=0, coarsest_level=3, **mask)
    res = align(ref, tgt, cfg)
    assert res.success, res.reason
    T_true = np.eye(4)
    T_true[0, 3] = -TX_M  # T_t_r: reference points into the target camera (moved by +TX_M in x)
    e = log_se3(inv_se3(T_true) @ res.T_t_r)
    return abs(e[0]) * 1e3, abs(np.rad2deg(e[4])) * 1e3  # x translation [mm], rotation about y [mdeg]


def test_misregistered_depth_biases_the_sideways_translation_without_the_mask():
    """Documents the mechanism (and that the scene exercises it)."""
    tx_mm, ry_mdeg = _error(SHIFT_PX)
    assert tx_mm > TRANS_X_TOL_MM and ry_mdeg > ROT_Y_TOL_MDEG, (tx_mm, ry_mdeg)


def test_the_mask_removes_the_bias_of_the_misregistered_depth():
    tx_mm, ry_mdeg = _error(SHIFT_PX, **MASK)
    assert tx_mm < TRANS_X_TOL_MM and ry_mdeg < ROT_Y_TOL_MDEG, (tx_mm, ry_mdeg)


def test_control_exact_depth_has_no_bias_without_the_mask():
    tx_mm, ry_mdeg = _error(0)
    assert tx_mm < TRANS_X_TOL_MM and ry_mdeg < ROT_Y_TOL_MDEG, (tx_mm, ry_mdeg)


def test_mask_marks_both_sides_of_a_step_then_dilates():
    depth = np.full((12, 20), 1.0, dtype=np.float32)
    depth[:, 10:] = 2.0
    edges = reference_depth_edges(depth, 0.03, 0)
    assert np.array_equal(np.flatnonzero(edges.any(axis=0)), [9, 10])
    assert edges[:, 9].all() and edges[:, 10].all()
    dilated = reference_depth_edges(depth, 0.03, 2)
    assert np.array_equal(np.flatnonzero(dilated.any(axis=0)), [7, 8, 9, 10, 11, 12])
    assert dilated[:, 7:13].all()


def test_mask_marks_the_neighbours_of_a_hole_but_not_the_hole_or_the_border():
    depth = np.full((9, 9), 2.0, dtype=np.float32)
    depth[4, 4] = 0.0  # no depth
    edges = reference_depth_edges(depth, 0.03, 0)
    expected = np.zeros((9, 9), dtype=bool)
    expected[3:6, 3:6] = True
    expected[4, 4] = False  # a pixel without depth is never a reference pixel
    assert np.array_equal(edges, expected)  # the image border (constant depth) is not an edge
    assert not reference_depth_edges(depth, 0.03, 3)[4, 4]


def test_a_slope_below_the_tolerance_is_not_an_edge():
    # depth rising 1 % per column: within 3 %, beyond 0.5 %
    depth = np.tile((1.0 * 1.01 ** np.arange(30)).astype(np.float32), (6, 1))
    assert not reference_depth_edges(depth, 0.03, 2).any()
    assert reference_depth_edges(depth, 0.005, 0).all()


def test_mask_applies_on_the_finest_reference_edge_levels_only():
    ref, tgt = _pair(SHIFT_PX)
    n_depth = [int((lv.depth > 0).sum()) for lv in ref]

    def n_ref(levels, lvl):  # reference pixels a level of align() aligns (every pixel with depth, or masked)
        cfg = DirectAlignmentConfig(levels=4, finest_level=0, coarsest_level=3, pixel_fraction=1.0,
                                    reference_edge_rel_tol=0.03, reference_edge_dilation_px=1,
                                    reference_edge_levels=levels)
        return _LevelProblem(ref[lvl], tgt[lvl], cfg, 0.0, 1.0, _edge_rel_tol(cfg, lvl)).n_ref

    assert n_ref(1, 0) < n_depth[0]  # the finest level is masked
    assert n_ref(1, 1) == n_depth[1]  # level 1 is outside reference_edge_levels = 1
    assert n_ref(2, 1) < n_depth[1]  # and inside reference_edge_levels = 2
    assert n_ref(2, 2) == n_depth[2]


@pytest.mark.parametrize("dilation,levels", [(2, 2), (3, 1)])
def test_off_leaves_the_alignment_unchanged(dilation, levels):
    """reference_edge_rel_tol 0 is off whatever the other two keys say: the same pose and information."""
    ref, tgt = _pair(SHIFT_PX)
    base = DirectAlignmentConfig(levels=4, finest_level=0, coarsest_level=3)
    off = base.model_copy(update={"reference_edge_dilation_px": dilation, "reference_edge_levels": levels})
    a, b = align(ref, tgt, base), align(ref, tgt, off)
    assert np.array_equal(a.T_t_r, b.T_t_r)
    assert np.array_equal(a.information, b.information)
    on = align(ref, tgt, base.model_copy(update=MASK))
    assert not np.array_equal(a.T_t_r, on.T_t_r)  # and the mask on does change it
    lvl = ref[0]
    assert lvl.selected_points(0.5, 16, 0.0, dilation)[0] is lvl.selected_points(0.5, 16)[0]

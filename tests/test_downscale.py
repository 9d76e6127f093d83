"""Pyramid downscale semantics on hand-made arrays (exercise 4.2 (a))."""
import numpy as np
import pytest

from app.rgbd.frontend.pyramid import build_pyramid, downscale, scale_intrinsics

K = np.array([[517.3, 0.0, 318.6], [0.0, 516.5, 255.3], [0.0, 0.0, 1.0]])


def test_intensity_is_block_mean():
    gray = np.array(
        [[0, 2, 10, 20],
         [4, 6, 30, 40],
         [1, 1, 5, 5],
         [1, 1, 5, 9]], dtype=np.float32)
    g2, _, _ = downscale(gray, np.ones_like(gray), K)
    np.testing.assert_allclose(g2, [[3.0, 25.0], [1.0, 6.0]])


def test_depth_is_mean_of_valid_depths_zero_if_none():
    depth = np.array(
        [[1.0, 3.0, 0.0, 0.0],
         [2.0, 2.0, 0.0, 0.0],
         [0.0, 4.0, 0.0, 2.0],
         [0.0, 0.0, 1.0, 0.0]], dtype=np.float32)
    _, d2, _ = downscale(np.zeros_like(depth), depth, K)
    # all valid: plain mean; none valid: 0 (not a fake small depth); one valid: that depth;
    # two valid: their mean (an invalid 0 averaged in would give 0.75)
    np.testing.assert_allclose(d2, [[2.0, 0.0], [4.0, 1.5]])


def test_odd_sizes_drop_last_row_and_column():
    g2, d2, _ = downscale(np.ones((5, 7), np.float32), np.ones((5, 7), np.float32), K)
    assert g2.shape == d2.shape == (2, 3)


def test_intrinsics_pixel_centre_convention():
    K2 = scale_intrinsics(K)
    np.testing.assert_allclose(K2[0, 0], K[0, 0] / 2)
    np.testing.assert_allclose(K2[1, 1], K[1, 1] / 2)
    np.testing.assert_allclose(K2[0, 2], (K[0, 2] + 0.5) / 2 - 0.5)
    np.testing.assert_allclose(K2[1, 2], (K[1, 2] + 0.5) / 2 - 0.5)
    # a 3-D point projects at both levels to the same place on the image plane: the centre of coarse
    # pixel u' is at fine coordinate 2u' + 0.5
    for X in ([0.3, -0.2, 1.7], [-1.0, 0.8, 3.2], [0.0, 0.0, 0.9]):
        X = np.asarray(X)
        u0 = K @ X / X[2]
        u1 = K2 @ X / X[2]
        np.testing.assert_allclose(u0[:2], 2 * u1[:2] + 0.5, atol=1e-12)


def test_intrinsics_agree_with_downscaled_image():
    # an image whose intensity is its own u (v) coordinate: after downscaling, coarse pixel u' holds the
    # fine coordinate of its centre, 2u' + 0.5; sampling the coarse image where the scaled K projects a
    # point must give back the fine projection of the same point
    h, w = 8, 12
    Ks = np.array([[10.0, 0.0, 5.3], [0.0, 9.0, 3.7], [0.0, 0.0, 1.0]])
    u_img = np.tile(np.arange(w, dtype=np.float32), (h, 1))
    v_img = np.tile(np.arange(h, dtype=np.float32)[:, None], (1, w))
    gu, _, K2 = downscale(u_img, np.ones_like(u_img), Ks)
    gv, _, _ = downscale(v_img, np.ones_like(v_img), Ks)
    np.testing.assert_allclose(gu[0], 2 * np.arange(w // 2) + 0.5)
    for X in ([0.1, 0.05, 2.0], [-0.3, 0.2, 1.5], [0.4, -0.3, 3.0]):
        X = np.asarray(X)
        fine = (Ks @ X / X[2])[:2]
        coarse = (K2 @ X / X[2])[:2]
        assert np.interp(coarse[0], np.arange(w // 2), gu[0]) == pytest.approx(fine[0], abs=1e-5)
        assert np.interp(coarse[1], np.arange(h // 2), gv[:, 0]) == pytest.approx(fine[1], abs=1e-5)


def test_build_pyramid_shapes_and_levels():
    gray = np.random.default_rng(0).random((480, 640)).astype(np.float32)
    depth = np.ones((480, 640), np.float32)
    pyr = build_pyramid(gray, depth, K, levels=5)
    assert [p.shape for p in pyr] == [(480, 640), (240, 320), (120, 160), (60, 80), (30, 40)]
    assert [p.level for p in pyr] == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(pyr[2].K, scale_intrinsics(scale_intrinsics(K)))
    np.testing.assert_allclose(pyr[1].gray.mean(), gray.mean(), rtol=1e-5)  # means are preserved
    with pytest.raises(ValueError):
        build_pyramid(gray, depth[:10], K)

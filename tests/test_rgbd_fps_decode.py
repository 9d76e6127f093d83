"""The frame reader's shortcuts give the same images as the long way (app/rgbd/tum.py):

- 7-Scenes depth registered straight from the file's uint16 image (the conversion to metres inside the
  z-buffer kernel) equals converting first and registering the float image, and a sorting z-buffer;
- ``read_gray`` (OpenCV's BGR->grey on the decoded image) equals ``rgb_to_gray(read_color(...))`` for
  3-channel, 4-channel and grey PNGs and JPEGs, with distinct channels (a swapped channel order would show);
- the pyramid's packed target built in one pass (factors/photometric.py ``pack_target_gradients``) equals
  packing the separately computed gradients.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import data_root_path, require_data

from app.core.errors import DataError
from app.experiment import load_config
from app.rgbd.tum import (DepthRegistrationConfig, load_tum_sequence, read_color, read_depth_raw, read_gray,
                          register_depth, rgb_to_gray)
from test_depth_registration import _numpy_reproject  # the independent sorting z-buffer

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "rgbd_7scenes_redkitchen.yaml"
FRAMES = (0, 97, 211, 299)  # spread over the 300 frames


@pytest.fixture(scope="module")
def redkitchen():
    require_data(data_root_path() / "7scenes_redkitchen" / "rgb.txt", "7-Scenes redkitchen (TUM layout)")
    cfg = load_config(CONFIG, [])
    seq = load_tum_sequence(cfg.dataset, data_root_path())
    return cfg.dataset, seq


def test_uint16_registration_equals_converting_first(redkitchen):
    ds, seq = redkitchen
    assert ds.registration.mode == "reproject"
    for i in FRAMES:
        raw = read_depth_raw(seq.depth_paths[i])
        assert raw.dtype == np.uint16
        metres = raw.astype(np.float32) / np.float32(ds.depth_scale)
        direct = register_depth(raw, ds.registration, seq.K, seq.shape, ds.depth_scale)
        assert direct.dtype == np.float32 and np.count_nonzero(direct) > 0.5 * direct.size
        np.testing.assert_array_equal(direct, register_depth(metres, ds.registration, seq.K, seq.shape))
        np.testing.assert_array_equal(direct, _numpy_reproject(metres, ds.registration, seq.K, seq.shape))
        np.testing.assert_array_equal(seq.read_depth(i), direct)  # what the sequence reads


def test_uint16_shift_registration_converts_first(redkitchen):
    ds, seq = redkitchen
    raw = read_depth_raw(seq.depth_paths[0])
    shift = DepthRegistrationConfig(mode="shift", shift_px=(-16, 18))
    metres = raw.astype(np.float32) / np.float32(ds.depth_scale)
    np.testing.assert_array_equal(register_depth(raw, shift, seq.K, seq.shape, ds.depth_scale),
                                  register_depth(metres, shift, seq.K, seq.shape))


def _colour_image(channels: int) -> np.ndarray:
    rng = np.random.default_rng(channels)
    h, w = 48, 64
    ramp = np.linspace(0, 255, w)[None, :].repeat(h, 0)
    img = np.stack([ramp, 255 - ramp, rng.uniform(0, 255, (h, w)), rng.uniform(0, 255, (h, w))], -1)
    img = np.round(img).astype(np.uint8)
    return img[:, :, 0] if channels == 1 else np.ascontiguousarray(img[:, :, :channels])


@pytest.mark.parametrize("channels,ext", [(3, ".png"), (4, ".png"), (1, ".png"), (3, ".jpg")])
def test_read_gray_is_rgb_to_gray_of_read_color(tmp_path, channels, ext):
    path = tmp_path / f"img{ext}"
    assert cv2.imwrite(str(path), _colour_image(channels))
    expected = rgb_to_gray(read_color(path))
    got = read_gray(path)
    assert got.dtype == np.float32 and got.shape == expected.shape
    np.testing.assert_array_equal(got, expected)
    if channels == 3:  # the channels differ, so a swapped order would give other grey values
        swapped = rgb_to_gray(np.ascontiguousarray(read_color(path)[:, :, ::-1]))
        assert np.abs(swapped - expected).max() > 0.1


def test_read_gray_refuses_16_bit_images(tmp_path):
    path = tmp_path / "deep.png"
    cv2.imwrite(str(path), np.full((8, 8, 3), 1000, np.uint16))
    with pytest.raises(DataError, match="must be 8-bit"):
        read_gray(path)


@pytest.mark.parametrize("shape", [(30, 40), (31, 41), (2, 3)])
def test_fused_gradient_packing_equals_gradients_then_packing(shape):
    """pack_target_gradients (what PyramidLevel.packed uses) = pack_target of image_gradients, borders
    included (one-sided differences), on random images of even, odd and minimal size."""
    from factors.photometric import image_gradients, pack_target, pack_target_gradients, select_threading_layer

    select_threading_layer()  # as the pyramid does before its first parallel launch (no TBB warning)
    rng = np.random.default_rng(sum(shape))
    gray = rng.random(shape, dtype=np.float32)
    depth = np.where(rng.random(shape) < 0.2, 0.0, rng.uniform(0.5, 4.0, shape)).astype(np.float32)
    fused = pack_target_gradients(gray, depth)
    np.testing.assert_array_equal(fused, pack_target(gray, *image_gradients(gray), depth))
    assert np.abs(fused[:, :, 1]).max() > 0 and np.abs(fused[:, :, 2]).max() > 0

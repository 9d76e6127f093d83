"""Depth-to-colour registration estimated from the data (app/rgbd/frontend/registration.py) on the real
7-Scenes frames: the registration of configs/rgbd_7scenes_redkitchen.yaml explains the images better than
the hand-set shift of SOURCE.md on pairs that were not used to estimate it."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import data_root_path, require_data

from app.experiment import load_config
from app.rgbd.frontend.alignment import DirectAlignmentConfig, align
from app.rgbd.frontend.pyramid import build_pyramid
from app.rgbd.frontend.registration import (depth_scale_factor, estimate_registration, pair_cost,
                                          reproject_registration)
from app.rgbd.tum import DepthRegistrationConfig, load_tum_sequence, register_depth, rgb_to_gray

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "rgbd_7scenes_redkitchen.yaml"
SOURCE_SHIFT = DepthRegistrationConfig(mode="shift", shift_px=(-16, 18))  # SOURCE.md, frame 0 by eye
# held-out pairs: the registration was estimated on pairs starting at frames 0, 60, 120, 180, 240 (5 apart)
HELD_OUT = ((30, 35), (90, 95), (150, 155), (210, 215), (270, 275))


@pytest.fixture(scope="module")
def redkitchen():
    require_data(data_root_path() / "7scenes_redkitchen" / "rgb.txt", "7-Scenes redkitchen (TUM layout)")
    cfg = load_config(CONFIG, [])
    seq = load_tum_sequence(cfg.dataset.model_copy(update={"registration": None}), data_root_path())
    idx = sorted({i for p in HELD_OUT for i in p})
    pos = {f: n for n, f in enumerate(idx)}
    gray = [rgb_to_gray(seq.read_rgb(i)) for i in idx]
    depth = [seq.read_depth(i) for i in idx]  # unregistered, metres
    return cfg, seq.K, gray, depth, [(pos[a], pos[b]) for a, b in HELD_OUT]


def test_config_registration_is_the_estimated_reprojection(redkitchen):
    cfg, K, *_ = redkitchen
    reg = cfg.dataset.registration
    assert reg.mode == "reproject" and reg.depth_fx == K[0, 0] and reg.depth_fy == K[1, 1]
    T = np.asarray(reg.T_c_d)
    np.testing.assert_array_equal(T[:3, :3], np.eye(3))  # the model: a translation between the cameras
    # the constant part of the shift at the estimate stays near SOURCE.md's 16 px left (c_dx = cx + 16)
    assert abs(reg.depth_cx - (K[0, 2] + 16)) < 5


def test_estimated_registration_lowers_the_photometric_cost_on_held_out_pairs(redkitchen):
    cfg, K, gray, depth, pairs = redkitchen
    acfg = DirectAlignmentConfig()
    shift = pair_cost(gray, depth, K, pairs, SOURCE_SHIFT, acfg)
    est = pair_cost(gray, depth, K, pairs, cfg.dataset.registration, acfg)
    # the hand-set shift's mean robust scale, and the estimate's, measured (load ~8): see docs
    assert est < shift
    # pair by pair: the estimate is better on most held-out pairs (a single lucky pair cannot pass this)
    better = 0
    for a, b in pairs:
        s = [align(build_pyramid(gray[a], register_depth(depth[a], reg, K, gray[a].shape), K),
                   build_pyramid(gray[b], register_depth(depth[b], reg, K, gray[b].shape), K), acfg).robust_scale
             for reg in (SOURCE_SHIFT, cfg.dataset.registration)]
        better += s[1] < s[0]
    assert better >= len(pairs) - 1


def test_reprojection_without_translation_is_the_shift(redkitchen):
    """The model's constant part alone reproduces the shift registration exactly (integer offsets)."""
    _, K, gray, depth, _ = redkitchen
    shifted = register_depth(depth[0], SOURCE_SHIFT, K, gray[0].shape)
    reproj = register_depth(depth[0], reproject_registration(K, (K[0, 2] + 16, K[1, 2] - 18, 0.0, 0.0)), K,
                            gray[0].shape)
    np.testing.assert_array_equal(reproj, shifted)


def _numpy_reproject(depth_m, reg, K, shape):
    """Reference z-buffer by sorting (the implementation register_depth had before its numba kernel)."""
    H, W = shape
    v, u = np.nonzero(depth_m > 0)
    z = depth_m[v, u].astype(np.float64)
    p = np.stack([(u - reg.depth_cx) / reg.depth_fx * z, (v - reg.depth_cy) / reg.depth_fy * z, z])
    T = np.asarray(reg.T_c_d, dtype=float)
    q = T[:3, :3] @ p + T[:3, 3:4]
    ok = q[2] > 1e-6
    uc = np.round(K[0, 0] * q[0, ok] / q[2, ok] + K[0, 2]).astype(np.int64)
    vc = np.round(K[1, 1] * q[1, ok] / q[2, ok] + K[1, 2]).astype(np.int64)
    zc = q[2, ok]
    inside = (uc >= 0) & (uc < W) & (vc >= 0) & (vc < H)
    uc, vc, zc = uc[inside], vc[inside], zc[inside]
    order = np.argsort(-zc, kind="stable")  # far first: nearer points overwrite
    out = np.zeros((H, W), dtype=np.float32)
    out[vc[order], uc[order]] = zc[order]
    return out


def test_reproject_kernel_matches_a_sorting_z_buffer(redkitchen):
    cfg, K, gray, depth, _ = redkitchen
    for d in depth[:3]:
        np.testing.assert_array_equal(register_depth(d, cfg.dataset.registration, K, gray[0].shape),
                                      _numpy_reproject(d, cfg.dataset.registration, K, gray[0].shape))


# the extended model (rotation about the optical axis, depth focal length, depth scale) -----------------
K_TEST = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])


def test_extended_model_at_its_neutral_values_is_the_basic_one():
    basic = (336.4, 229.9, 0.0076, -0.0431)
    a = reproject_registration(K_TEST, basic)
    b = reproject_registration(K_TEST, basic + (0.0, K_TEST[0, 0], 1.0))
    assert a == b
    assert depth_scale_factor(K_TEST, basic) == 1.0 and depth_scale_factor(K_TEST, basic + (0.0, 585.0, 0.98)) == 0.98


def test_extended_model_rotates_and_magnifies_about_the_principal_point():
    """A depth pixel 100 px right of the depth principal point, at 2 m, no translation: with r_z it lands
    rotated by r_z about the colour principal point, with f_d != f magnified by f / f_d."""
    depth = np.zeros((480, 640), np.float32)
    depth[240, 420] = 2.0
    r_z, f_d = 0.05, 650.0
    cases = (((320.0, 240.0, 0.0, 0.0, r_z, 585.0, 1.0), (320 + 100 * np.cos(r_z), 240 + 100 * np.sin(r_z))),
             ((320.0, 240.0, 0.0, 0.0, 0.0, f_d, 1.0), (320 + 100 * 585.0 / f_d, 240)))
    for params, (u, v) in cases:
        out = register_depth(depth, reproject_registration(K_TEST, params), K_TEST, depth.shape)
        vs, us = np.nonzero(out)
        assert len(us) == 1 and (int(us[0]), int(vs[0])) == (int(np.rint(u)), int(np.rint(v)))
        assert out[vs[0], us[0]] == pytest.approx(2.0, abs=1e-6)


def test_estimate_registration_rejects_unknown_parameters():
    with pytest.raises(ValueError, match="unknown or no parameters"):
        estimate_registration([], [], K_TEST, [], (320.0, 240.0, 0.0, 0.0), free=("c_dx", "focal"))

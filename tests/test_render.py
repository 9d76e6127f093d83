"""Synthetic renderer: output files, quantisation, exact depth on a known plane, seeded determinism."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from app.rgbd.tum import TumDatasetConfig, load_tum_sequence, read_tum_trajectory, tum_to_matrices
from app.rgbd.render import (
    RenderConfig,
    SensorConfig,
    SyntheticRenderer,
    existing_render_matches,
    orbit_trajectory,
    render_sequence,
)

W, H = 96, 72  # low resolution keeps the test fast; intrinsics are scaled consistently
DEPTH_SCALE = 5000.0
# float32 rays and hits in Embree: ~1e-6 relative error on the ray parameter, z <= 6 m -> < 1e-5 m;
# 1e-4 m leaves margin for the float32 rounding of the ray origin/direction.
RAY_PLANE_TOL_M = 1e-4
QUANT_TOL_M = 0.5 / DEPTH_SCALE + RAY_PLANE_TOL_M  # rounding to the nearest 1/5000 m, plus the above
NOISELESS = SensorConfig(depth_noise_k_per_m=0.0, edge_dropout_prob=0.0, random_dropout=0.0,
                         image_noise_sigma=0.0, exposure_drift=0.0, grazing_max_deg=90.0)


@pytest.fixture(scope="module")
def traj():
    return orbit_trajectory(duration_s=2.0, revolutions=0.1)


def test_render_writes_complete_tum_sequence(tmp_path, traj):
    cfg = RenderConfig(width=W, height=H, fps=10.0, duration_s=0.25, seed=3)
    info = render_sequence(traj, tmp_path / "seq", cfg, source="orbit")
    assert info["frames"] == 3 and info["complete"]
    seq = load_tum_sequence(TumDatasetConfig(path="seq", camera="fr2", fx=info["K"][0][0], fy=info["K"][1][1],
                                             cx=info["K"][0][2], cy=info["K"][1][2]), tmp_path)
    assert len(seq) == 3
    np.testing.assert_allclose(np.diff(seq.stamps_s), 0.1, atol=1e-6)
    raw = cv2.imread(str(seq.depth_paths[0]), cv2.IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw.shape == (H, W)
    _t, gray, depth_m = seq.read_frame(0)
    assert gray.shape == (H, W) and gray.std() > 0.02  # textured, not blank
    valid = depth_m > 0
    assert 0.5 < valid.mean() < 1.0  # holes: range limits, edges and random dropout
    # every valid depth is an integer multiple of 1/5000 m
    np.testing.assert_allclose(depth_m[valid] * DEPTH_SCALE, np.rint(depth_m[valid] * DEPTH_SCALE), atol=1e-3)
    # ground truth at the frame stamps = the trajectory interpolated there
    gt = read_tum_trajectory(tmp_path / "seq" / "groundtruth.txt")
    np.testing.assert_allclose(gt[:, 0], seq.stamps_s, atol=1e-6)
    T_ref = tum_to_matrices(traj)[20]  # the orbit is sampled at 100 Hz: stamp 0.2 s is sample 20
    np.testing.assert_allclose(tum_to_matrices(gt[2:3])[0], T_ref, atol=1e-8)
    assert existing_render_matches(tmp_path / "seq", cfg, traj)
    assert not existing_render_matches(tmp_path / "seq", cfg.model_copy(update={"seed": 4}), traj)
    assert json.loads((tmp_path / "seq" / "render.json").read_text())["config"]["seed"] == 3


def test_depth_equals_ray_plane_distance(traj):
    cfg = RenderConfig(width=W, height=H, sensor=NOISELESS)
    r = SyntheticRenderer(cfg, tum_to_matrices(traj))
    T_w_c = tum_to_matrices(traj)[50]
    fr = r.render_frame(0.0, T_w_c, 0)
    T_s_c = r.T_s_w @ T_w_c
    names = [o.name for o in r.scene.objects]
    checked = 0
    for plane in ("floor", "ceiling", "wall_x0", "wall_x1", "wall_y0", "wall_y1"):  # pure quads
        n, d = r.scene.planes_s[plane]
        vs, us = np.nonzero(fr.geometry_ids == names.index(plane))
        if len(us) == 0:
            continue
        ray_c = np.stack([(us - r.cam.cx) / r.cam.fx, (vs - r.cam.cy) / r.cam.fy, np.ones(len(us))], 1)
        ray_s = ray_c @ T_s_c[:3, :3].T
        z_analytic = (d - n @ T_s_c[:3, 3]) / (ray_s @ n)  # ray parameter with unit camera-z = depth
        np.testing.assert_allclose(fr.z_clean_m[vs, us], z_analytic, atol=RAY_PLANE_TOL_M)
        z_out = fr.depth_raw[vs, us] / DEPTH_SCALE
        ok = fr.depth_raw[vs, us] > 0
        assert ok.mean() > 0.8  # only range limits / edges may drop pixels in the noiseless model
        np.testing.assert_allclose(z_out[ok], z_analytic[ok], atol=QUANT_TOL_M)
        checked += len(us)
    assert checked > 0.3 * W * H


def test_seeded_determinism_and_noise(traj):
    T = tum_to_matrices(traj)
    a = SyntheticRenderer(RenderConfig(width=W, height=H, seed=1), T).render_frame(0.5, T[40], 7)
    b = SyntheticRenderer(RenderConfig(width=W, height=H, seed=1), T).render_frame(0.5, T[40], 7)
    c = SyntheticRenderer(RenderConfig(width=W, height=H, seed=2), T).render_frame(0.5, T[40], 7)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    np.testing.assert_array_equal(a.depth_raw, b.depth_raw)
    assert not np.array_equal(a.rgb, c.rgb)
    # depth noise sigma = k z^2: compare noisy and clean depth where both are valid
    k = RenderConfig().sensor.depth_noise_k_per_m
    ok = (a.depth_raw > 0) & np.isfinite(a.z_clean_m)
    z = a.z_clean_m[ok].astype(float)
    resid = a.depth_raw[ok] / DEPTH_SCALE - z
    ratio = np.std(resid / z**2) / k
    assert 0.8 < ratio < 1.2  # ~6900 pixels: the sample std of N(0,1) is within +-20% by far


def test_render_cli(tmp_path, traj, capsys):
    from app.cli import main
    from app.commands.render import load_render_config
    from app.rgbd.tum import write_tum_trajectory
    from app.core.errors import ConfigError

    gt = tmp_path / "gt.txt"
    write_tum_trajectory(gt, traj[:, 0], tum_to_matrices(traj))
    args = ["render", "--trajectory", str(gt), "--out", str(tmp_path / "seq"), "--duration", "0.1",
            "--width", "48", "--height", "36", "--fps", "20", "--seed", "2"]
    assert main(args) == 0
    assert len(list((tmp_path / "seq" / "rgb").iterdir())) == 3
    assert json.loads((tmp_path / "seq" / "render.json").read_text())["config"]["seed"] == 2
    assert main(args) == 2  # non-empty --out without --force
    assert "not empty" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="sensor.depth_noise"):
        load_render_config(None, {"sensor": {"depth_noise": 1.0}})
    assert load_render_config(None, {"fps": 15.0, "seed": None}).fps == 15.0


def test_motion_blur_smooths_along_the_motion(traj):
    T = tum_to_matrices(traj)
    sharp_cfg = RenderConfig(width=W, height=H, sensor=NOISELESS)
    blur_cfg = RenderConfig(width=W, height=H, sensor=NOISELESS.model_copy(
        update={"motion_blur_samples": 5, "exposure_time_s": 0.2}))
    sharp = SyntheticRenderer(sharp_cfg, T).render_frame(0.0, T[100], 0)
    sub = T[90:111:5]  # poses over the 0.2 s exposure (100 Hz trajectory)
    blur = SyntheticRenderer(blur_cfg, T).render_frame(0.0, T[100], 0, T_w_c_blur=sub)
    grad = lambda im: np.abs(np.diff(im.astype(float), axis=1)).mean()  # noqa: E731
    assert grad(blur.rgb) < 0.9 * grad(sharp.rgb)  # the orbit moves sideways: horizontal edges smear
    np.testing.assert_array_equal(blur.depth_raw, sharp.depth_raw)  # depth from the centre pose only

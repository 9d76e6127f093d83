"""Open3D RGB-D odometry peer on rendered frames with a known relative pose."""
from __future__ import annotations

import numpy as np
import pytest

from app.rgbd.tum import rgb_to_gray, tum_to_matrices
from app.rgbd.frontend.keyframe_policy import KeyframePolicyConfig, needs_keyframe
from app.rgbd.open3d_peer import Open3DOdometry, Open3DOdometryConfig
from app.rgbd.render import RenderConfig, SyntheticRenderer, orbit_trajectory
from factors.se3 import exp_se3, log_se3

W, H = 320, 240
DEPTH_SCALE = 5000.0
# 0.1 s of orbit = ~6 cm / 2 deg between the frames; with the default sensor noise every backend/term
# lands within ~1.5 mm / 0.05 deg here, so 5 mm / 0.2 deg flags a wrong convention or a broken set-up.
TRANS_TOL_M = 5e-3
ROT_TOL_DEG = 0.2


@pytest.fixture(scope="module")
def frames():
    traj = orbit_trajectory(duration_s=2.0, revolutions=0.1)
    T = tum_to_matrices(traj)
    r = SyntheticRenderer(RenderConfig(width=W, height=H, seed=5), T)
    out = []
    for i, k in enumerate([50, 55, 60, 65]):
        f = r.render_frame(0.05 * i, T[k], i)
        out.append((traj[k, 0], f.rgb, f.depth_raw.astype(np.float32) / DEPTH_SCALE, T[k]))
    return out, r.cam.K


def _err(T_est, T_true):
    E = np.linalg.inv(T_true) @ T_est
    xi = log_se3(E)
    return float(np.linalg.norm(xi[:3])), float(np.degrees(np.linalg.norm(xi[3:])))


@pytest.mark.parametrize("backend,term", [("legacy", "color"), ("legacy", "hybrid"), ("tensor", "hybrid")])
def test_pair_recovers_known_pose(frames, backend, term):
    fr, K = frames
    (_, rgb_a, d_a, T_w_a), (_, rgb_b, d_b, T_w_b) = fr[0], fr[2]
    est = Open3DOdometry(Open3DOdometryConfig(backend=backend, term=term))
    ok, T_b_a, _info = est.relative_pose((rgb_a, d_a), (rgb_b, d_b), K)
    assert ok
    T_true = np.linalg.inv(T_w_b) @ T_w_a
    assert np.linalg.norm(T_true[:3, 3]) > 10 * TRANS_TOL_M  # the motion is far above the tolerance
    dt, dr = _err(T_b_a, T_true)
    assert dt < TRANS_TOL_M and dr < ROT_TOL_DEG


def test_sequence_keyframes_and_poses(frames):
    fr, K = frames
    T_w_c0 = fr[0][3]
    # grey float input (odd frames) must work as well as uint8 RGB
    seq = ([(t, rgb_to_gray(rgb) if i % 2 else rgb, d) for i, (t, rgb, d, _) in enumerate(fr)], K)
    cfg = Open3DOdometryConfig(keyframes=KeyframePolicyConfig(max_translation_m=0.05, max_rotation_deg=30.0))
    res = Open3DOdometry(cfg, T_w_c0=T_w_c0).run(seq)
    assert res.poses.shape == (4, 4, 4) and res.step_s.shape == (4,) and res.stamps_s.shape == (4,)
    np.testing.assert_array_equal(res.stamps_s, [f[0] for f in fr])
    np.testing.assert_allclose(res.poses[0], T_w_c0)
    for (_t, _rgb, _d, T_true), T_est in zip(fr, res.poses):
        dt, dr = _err(T_est, T_true)
        assert dt < 2 * TRANS_TOL_M and dr < 2 * ROT_TOL_DEG  # two chained keyframe hops at most
    # frames are ~3 cm apart: with a 5 cm threshold the keyframe changes every other frame
    assert res.extra["keyframe_indices"][0] == 0 and 2 <= res.extra["keyframes"] <= 3
    assert res.extra["tracking_failures"] == 0


def test_needs_keyframe():
    pol = KeyframePolicyConfig(max_translation_m=0.1, max_rotation_deg=5.0)
    assert not needs_keyframe(exp_se3(np.array([0.05, 0, 0, 0, 0.05, 0])), pol)
    assert needs_keyframe(exp_se3(np.array([0.11, 0, 0, 0, 0, 0])), pol)
    assert needs_keyframe(exp_se3(np.array([0, 0, 0, np.radians(6.0), 0, 0])), pol)

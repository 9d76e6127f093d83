"""TUM RGB-D loader: association, parsing errors (file:line), image checks, real folders."""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.rgbd.tum import (
    CAMERAS,
    DepthRegistrationConfig,
    TumDatasetConfig,
    associate,
    interpolate_poses,
    load_tum_sequence,
    matrices_to_tum,
    read_tum_trajectory,
    register_depth,
    tum_to_matrices,
    write_tum_trajectory,
)
from app.core.errors import ConfigError, DataError
from app.core.run_folder import se3_to_tum_line, write_tum
from factors.se3 import exp_se3

REPO = Path(__file__).resolve().parents[1]
DATA_ROOT = Path(os.environ.get("SLAMLAB_DATA", REPO.parent / "shared" / "data"))
POSE_TOL = 1e-9  # float64 round trip of matrices <-> quaternions


def _write_seq(root: Path, rgb_stamps, depth_stamps, size=(8, 6), depth_dtype=np.uint16, gt: str | None = None):
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    w, h = size
    with open(root / "rgb.txt", "w") as f:
        f.write("# color images\n# timestamp filename\n")
        for t in rgb_stamps:
            f.write(f"{t:.6f} rgb/{t:.6f}.png\n")
            cv2.imwrite(str(root / "rgb" / f"{t:.6f}.png"), np.full((h, w, 3), 128, np.uint8))
    with open(root / "depth.txt", "w") as f:
        f.write("# depth maps\n")
        for t in depth_stamps:
            f.write(f"{t:.6f} depth/{t:.6f}.png\n")
            cv2.imwrite(str(root / "depth" / f"{t:.6f}.png"), np.full((h, w), 5000 if depth_dtype == np.uint16 else 50, depth_dtype))
    if gt is not None:
        (root / "groundtruth.txt").write_text(gt)
    return root


def test_associate_known_answer():
    # rgb 0.00 pairs with depth 0.005 (0.005 < 0.01); rgb 0.03 is closest to depth 0.04 (0.01) but
    # rgb 0.045 is closer to it (0.005) and wins; rgb 0.03 then takes depth 0.015 (0.015); rgb 0.2 has none.
    rgb = [0.0, 0.03, 0.045, 0.2]
    depth = [0.005, 0.015, 0.04, 0.5]
    assert associate(rgb, depth, 0.02) == [(0, 0), (1, 1), (2, 2)]
    # with a tighter window rgb 0.03 loses (0.015 > 0.012) and rgb 0.0 keeps depth 0.005
    assert associate(rgb, depth, 0.012) == [(0, 0), (2, 2)]
    # unique: two rgb stamps around one depth stamp -> only the nearer one
    assert associate([1.0, 1.01], [1.006], 0.02) == [(1, 0)]


def test_associate_matches_brute_force():
    rng = np.random.default_rng(3)
    a = np.sort(rng.uniform(0, 10, 300))
    b = np.sort(rng.uniform(0, 10, 280))
    cand = sorted((abs(x - y), i, k) for i, x in enumerate(a) for k, y in enumerate(b) if abs(x - y) < 0.02)
    ua, ub, ref = set(), set(), []
    for _d, i, k in cand:
        if i not in ua and k not in ub:
            ua.add(i), ub.add(k), ref.append((i, k))
    assert associate(a, b, 0.02) == sorted(ref)


def test_load_selection_and_gt(tmp_path):
    gt = "# gt\n" + "".join(f"{t:.4f} {t} 0 0 0 0 0 1\n" for t in np.arange(0.0, 1.0, 0.01))
    root = _write_seq(tmp_path / "seq", np.arange(10) * 0.1, np.arange(10) * 0.1 + 0.004, gt=gt)
    seq = load_tum_sequence(TumDatasetConfig(path="seq", camera="fr3", start=2, stride=3, max_frames=2), tmp_path)
    assert len(seq) == 2
    np.testing.assert_allclose(seq.stamps_s, [0.2, 0.5])
    np.testing.assert_allclose(seq.depth_stamps_s, [0.204, 0.504])
    t, gray, depth_m = seq.read_frame(1)
    assert t == pytest.approx(0.5) and gray.dtype == np.float32 and depth_m.dtype == np.float32
    assert gray.shape == depth_m.shape == (6, 8)
    np.testing.assert_allclose(gray, 128 / 255, atol=1e-6)
    np.testing.assert_allclose(depth_m, 1.0)
    T = seq.T_w_c_at(0.255)  # interpolated between 0.25 and 0.26 -> x = 0.255
    assert T[0, 3] == pytest.approx(0.255, abs=1e-9)
    assert seq.T_w_c_at(5.0) is None
    np.testing.assert_allclose(seq.K, CAMERAS["fr3"].K)
    assert root.exists()


def test_accelerometer_and_undistort(tmp_path):
    root = _write_seq(tmp_path / "seq", [0.0], [0.0], size=(64, 48))
    (root / "accelerometer.txt").write_text("# accel\n0.0 0.1 -9.8 0.2\n0.01 0.1 -9.8\n")
    with pytest.raises(DataError, match=r"accelerometer\.txt:3: expected 4 fields"):
        load_tum_sequence(TumDatasetConfig(path="seq", camera="fr1"), tmp_path)
    (root / "accelerometer.txt").write_text("0.0 0.1 -9.8 0.2\n")
    img = (np.indices((48, 64)).sum(0) % 7 * 30).astype(np.uint8)
    cv2.imwrite(str(root / "rgb" / "0.000000.png"), np.dstack([img] * 3))
    raw = load_tum_sequence(TumDatasetConfig(path="seq", camera="custom", fx=50, fy=50, cx=32, cy=24,
                                             distortion=(0.3, 0, 0, 0, 0)), tmp_path)
    und = load_tum_sequence(TumDatasetConfig(path="seq", camera="custom", fx=50, fy=50, cx=32, cy=24,
                                             distortion=(0.3, 0, 0, 0, 0), undistort=True), tmp_path)
    assert raw.accelerometer.shape == (1, 4)
    g_raw, g_und = raw.read_frame(0)[1], und.read_frame(0)[1]
    assert g_und.shape == g_raw.shape
    assert np.allclose(g_und[24, 32], g_raw[24, 32])  # the principal point does not move
    assert not np.allclose(g_und, g_raw)  # barrel distortion removed elsewhere


def test_reprojected_depth_is_not_undistorted_twice(tmp_path):
    """'reproject' projects depth with the pinhole colour K, i.e. into the undistorted colour image: with
    undistort on, the registered depth must be the same as without (the colour alone is remapped); a remap
    of it would move this off-centre pixel (x 0.48, y 0.32 normalised, k1 0.3: ~2.5 px) or drop it."""
    root = _write_seq(tmp_path / "seq", [0.0], [0.0], size=(64, 48))
    depth = np.zeros((48, 64), np.uint16)
    depth[40, 56] = 5000
    cv2.imwrite(str(root / "depth" / "0.000000.png"), depth)
    reg = DepthRegistrationConfig(mode="reproject", depth_fx=50, depth_fy=50, depth_cx=32, depth_cy=24)
    cam = dict(camera="custom", fx=50, fy=50, cx=32, cy=24, distortion=(0.3, 0, 0, 0, 0), registration=reg)
    plain = load_tum_sequence(TumDatasetConfig(path="seq", **cam), tmp_path).read_depth(0)
    und_seq = load_tum_sequence(TumDatasetConfig(path="seq", undistort=True, **cam), tmp_path)
    und = und_seq.read_depth(0)
    assert plain[40, 56] == pytest.approx(1.0) and np.count_nonzero(plain) == 1
    np.testing.assert_array_equal(und, plain)
    half = und_seq.read_frame_at_level(0, 1)[2]  # the tracker's level-1 input: the same pixel, halved
    assert half[20, 28] == pytest.approx(1.0) and np.count_nonzero(half) == 1


GOOD_RGB = "0.0 rgb/0.000000.png\n"


@pytest.mark.parametrize("rgb,gt,message", [
    ("# c\n0.0 rgb/0.000000.png\n0.1 rgb/a.png extra\n", None, r"rgb\.txt:3: expected 'timestamp filename'"),
    ("abc rgb/0.000000.png\n", None, r"rgb\.txt:1: timestamp: 'abc' is not a number"),
    (GOOD_RGB, "# gt\n0.0 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 1\n", r"groundtruth\.txt:3: expected 8 fields"),
    (GOOD_RGB, "0.0 0 0 0 0 0 0 0\n", r"groundtruth\.txt:1: quaternion norm 0 is not 1"),
])
def test_malformed_lines_name_file_and_line(tmp_path, rgb, gt, message):
    root = _write_seq(tmp_path / "seq", [0.0, 0.1], [0.0, 0.1])
    (root / "rgb.txt").write_text(rgb)
    if gt is not None:
        (root / "groundtruth.txt").write_text(gt)
    with pytest.raises(DataError, match=message):
        load_tum_sequence(TumDatasetConfig(path="seq", camera="fr1"), tmp_path)


def test_missing_image_no_association_wrong_dtype(tmp_path):
    root = _write_seq(tmp_path / "a", [0.0, 0.1], [0.0, 0.1])
    (root / "depth" / "0.100000.png").unlink()
    with pytest.raises(DataError, match=r"0\.100000\.png: image file listed"):
        load_tum_sequence(TumDatasetConfig(path="a", camera="fr1"), tmp_path)

    _write_seq(tmp_path / "b", [0.0, 0.1], [0.5, 0.6])
    with pytest.raises(DataError, match=r"depth\.txt: no depth image within 0\.02 s"):
        load_tum_sequence(TumDatasetConfig(path="b", camera="fr1"), tmp_path)

    _write_seq(tmp_path / "c", [0.0], [0.0], depth_dtype=np.uint8)
    seq = load_tum_sequence(TumDatasetConfig(path="c", camera="fr1"), tmp_path)
    with pytest.raises(DataError, match=r"0\.000000\.png: depth must be single-channel uint16"):
        seq.read_frame(0)

    root = _write_seq(tmp_path / "d", [0.0], [0.0])
    cv2.imwrite(str(root / "depth" / "0.000000.png"), np.zeros((5, 8), np.uint16))
    seq = load_tum_sequence(TumDatasetConfig(path="d", camera="fr1"), tmp_path)
    with pytest.raises(DataError, match=r"depth size 8x5 differs"):
        seq.read_frame(0)


def test_config_errors(tmp_path):
    with pytest.raises(ValueError, match="custom"):
        TumDatasetConfig(path="x", camera="custom", fx=500.0)
    with pytest.raises(ValueError, match="extra"):
        TumDatasetConfig(path="x", camera="fr1", depthscale=1000)
    with pytest.raises(ConfigError, match="cannot infer"):
        TumDatasetConfig(path="some_folder").resolve_camera()
    assert TumDatasetConfig(path="rgbd_dataset_freiburg2_desk").resolve_camera() == CAMERAS["fr2"]
    assert TumDatasetConfig(path="rgbd_dataset_freiburg1_xyz", fx=600.0).resolve_camera().fx == 600.0


def test_pose_conversions_and_interpolation():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(5, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    rows = np.column_stack([np.arange(5.0), rng.normal(size=(5, 3)), q])
    T = tum_to_matrices(rows)
    T2 = tum_to_matrices(matrices_to_tum(rows[:, 0], T))
    np.testing.assert_allclose(T2, T, atol=POSE_TOL)
    Ti, ok = interpolate_poses(rows, np.array([0.0, 2.0, 4.0, 4.5]))
    np.testing.assert_array_equal(ok, [True, True, True, False])
    np.testing.assert_allclose(Ti[:3], T[[0, 2, 4]], atol=POSE_TOL)


def test_tum_writer_keeps_every_double(tmp_path):
    rng = np.random.default_rng(1)
    T = exp_se3(rng.normal(size=(6, 6)) * [1e3, 1e3, 1e3, 1.0, 1.0, 1.0])
    T[0, :3, 3] = [1e-7, -3e-12, 2.5e8]  # tiny and large coordinates
    stamps = 1305031102.175304 + np.arange(6) / 30.0
    p = tmp_path / "traj.txt"
    write_tum_trajectory(p, stamps, T, header="ground truth\nsecond line")
    lines = p.read_text().splitlines()
    assert lines[:3] == ["# ground truth", "# second line", "# timestamp tx ty tz qx qy qz qw"]
    assert lines[3:] == [se3_to_tum_line(t, T_k) for t, T_k in zip(stamps, T)]
    rows = np.loadtxt(p)
    np.testing.assert_array_equal(rows, matrices_to_tum(stamps, T))  # exact: nothing rounded away
    np.testing.assert_array_equal(rows[:, 0], stamps)
    np.testing.assert_array_equal(rows[:, 1:4], T[:, :3, 3])
    np.testing.assert_allclose(rows[:, 4:], Rotation.from_matrix(T[:, :3, :3]).as_quat(canonical=True),
                               atol=1e-15, rtol=0)
    assert (rows[:, 7] >= 0).all()
    np.testing.assert_allclose(tum_to_matrices(rows), T, atol=1e-12 * np.abs(T).max(), rtol=0)
    # the run folder's trajectories and the dataset writer are the same writer
    q = tmp_path / "core.txt"
    write_tum(q, stamps, T, header="ground truth\nsecond line")
    assert q.read_text() == p.read_text()


def test_register_depth_shift_and_reproject():
    d = np.zeros((6, 8), np.float32)
    d[2, 5] = 1.5
    out = register_depth(d, DepthRegistrationConfig(shift_px=(-2, 3)), np.eye(3), (6, 8))
    assert out[5, 3] == pytest.approx(1.5) and np.count_nonzero(out) == 1
    K = np.array([[10.0, 0, 4], [0, 10.0, 3], [0, 0, 1]])
    reg = DepthRegistrationConfig(mode="reproject", depth_fx=10, depth_fy=10, depth_cx=4, depth_cy=3,
                                  T_c_d=[[1, 0, 0, 0.15], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    out = register_depth(d, reg, K, (6, 8))
    # x = (5 - 4) / 10 * 1.5 = 0.15 -> +0.15 = 0.3 -> u = 10 * 0.3 / 1.5 + 4 = 6
    assert out[2, 6] == pytest.approx(1.5) and np.count_nonzero(out) == 1


def _need(path: Path) -> Path:
    if not path.is_dir():
        pytest.skip(f"{path} not available (set SLAMLAB_DATA)")
    return path


def test_real_fr1_xyz_pair():
    _need(DATA_ROOT / "tum_rgbd" / "rgbd_dataset_freiburg1_xyz")
    seq = load_tum_sequence(TumDatasetConfig(path="tum_rgbd/rgbd_dataset_freiburg1_xyz"), DATA_ROOT)
    assert len(seq) == 2 and seq.camera == CAMERAS["fr1"]
    np.testing.assert_allclose(seq.stamps_s, [1305031102.175304, 1305031102.275326])
    np.testing.assert_allclose(seq.depth_stamps_s, [1305031102.160407, 1305031102.262886])
    _t, gray, depth_m = seq.read_frame(0)
    assert gray.shape == depth_m.shape == (480, 640)
    assert 0.0 <= gray.min() and gray.max() <= 1.0 and gray.std() > 0.05
    valid = depth_m[depth_m > 0]
    assert valid.size > 0.5 * depth_m.size and 0.3 < np.median(valid) < 4.0
    # the exercise's ground-truth relative pose (SOURCE.md): t ~ (-0.0033, 0.0065, 0.0360)
    T_ref, T_tgt = seq.T_w_c_at(seq.stamps_s[1]), seq.T_w_c_at(seq.stamps_s[0])
    t_rel = (np.linalg.inv(T_tgt) @ T_ref)[:3, 3]
    np.testing.assert_allclose(t_rel, [-0.0033, 0.0065, 0.0360], atol=2e-3)


def test_real_7scenes_folder():
    _need(DATA_ROOT / "7scenes_redkitchen")
    cfg = TumDatasetConfig(path="7scenes_redkitchen", camera="custom", fx=585, fy=585, cx=320, cy=240,
                           depth_scale=1000, registration=DepthRegistrationConfig(shift_px=(-16, 18)),
                           max_frames=5)
    seq = load_tum_sequence(cfg, DATA_ROOT)
    assert len(seq) == 5 and seq.info["associated_frames"] == 300
    _t, gray, depth_m = seq.read_frame(0)
    assert gray.shape == depth_m.shape == (480, 640)
    valid = depth_m[depth_m > 0]
    assert 0.3 < np.median(valid) < 4.0  # millimetres read as metres would be ~1000x off
    assert not depth_m[:18].any() and not depth_m[:, -16:].any()  # vacated by the shift
    T, ok = seq.gt_T_w_c()
    assert ok.all() and np.allclose(T[:, 3], [0, 0, 0, 1])


def test_real_fr2_desk_groundtruth_with_repeated_stamps():
    path = _need(DATA_ROOT / "tum_rgbd" / "rgbd_dataset_freiburg2_desk")
    gt = read_tum_trajectory(path / "groundtruth.txt")
    assert np.all(np.diff(gt[:, 0]) > 0) and 20900 < len(gt) <= 20957

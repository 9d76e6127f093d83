"""Damaged, renamed and mis-typed data files are one-line DataErrors naming the file (and line); values a
data file must not hold (non-finite, strings, impossible intrinsics) never reach an estimator.

Loaders: the ECE 276A ``.npz`` (app.vislam.data.ece276a), KITTI poses, TUM text files (app.rgbd.tum) and
the vi_sim trajectory reader (app.vislam.data.simulator)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from app.core.errors import DataError
from app.rgbd.tum import read_file_list, read_tum_trajectory
from app.vislam.data.ece276a import load_ece276a, load_kitti_poses
from app.core.trajectory_files import read_pose_file
from app.vislam.data.simulator import CAM_T_IMU_STORED_ECE276A

FRAMES, FEATURES = 6, 4
K_GOOD = np.array([[700.0, 0.0, 600.0], [0.0, 700.0, 180.0], [0.0, 0.0, 1.0]])


def _arrays() -> dict[str, np.ndarray]:
    """A small valid ECE 276A file's arrays: every landmark seen in every frame, driving a left curve."""
    rng = np.random.default_rng(0)
    feats = np.empty((4, FEATURES, FRAMES))
    feats[0] = rng.uniform(100, 1100, (FEATURES, FRAMES))
    feats[1] = rng.uniform(50, 300, (FEATURES, FRAMES))
    feats[2] = feats[0] - 20.0
    feats[3] = feats[1]
    return {"time_stamps": (1e9 + 0.1 * np.arange(FRAMES))[None], "linear_velocity": np.ones((3, FRAMES)),
            "rotational_velocity": np.array([[0.0], [0.0], [0.5]]) * np.ones((3, FRAMES)),
            "features": feats, "K": K_GOOD.copy(), "b": np.array(0.54), "cam_T_imu": CAM_T_IMU_STORED_ECE276A.copy()}


def _npz(tmp_path: Path, name: str = "good.npz", compressed: bool = False, **changes) -> Path:
    arrays = _arrays()
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v
    p = tmp_path / name
    with p.open("wb") as fh:
        (np.savez_compressed if compressed else np.savez)(fh, **arrays)
    return p


def _one_line_error(path: Path, fn=load_ece276a) -> str:
    with pytest.raises(DataError) as exc:
        fn(path)
    msg = str(exc.value)
    assert msg.startswith(str(path)) and "\n" not in msg
    return msg


def test_the_valid_small_file_loads_every_observation(tmp_path):
    seq = load_ece276a(_npz(tmp_path))
    assert seq.info["observations"] == FEATURES * FRAMES


def _damaged(tmp_path: Path, how: str) -> Path:
    good = _npz(tmp_path, compressed=how.endswith("compressed"))
    raw = good.read_bytes()
    p = tmp_path / f"{how}.npz"
    if how.startswith("truncated"):
        p.write_bytes(raw[: len(raw) // 2])
    elif how.startswith("bit-flipped"):
        b = bytearray(raw)
        b[len(b) // 2] ^= 0x10  # inside the features array's bytes: the zip CRC (or deflate stream) breaks
        p.write_bytes(bytes(b))
    elif how == "empty":
        p.write_bytes(b"")
    elif how == "renamed text":
        p.write_text("# time x y z\n0 1 2 3\n")
    elif how == "renamed npy":
        np.save(tmp_path / "a.npy", np.zeros(3))
        (tmp_path / "a.npy").rename(p)
    elif how == "folder":
        p.mkdir()
    return p


@pytest.mark.parametrize("how", ["truncated", "truncated compressed", "bit-flipped", "bit-flipped compressed",
                                 "empty", "renamed text", "renamed npy", "folder"])
def test_a_damaged_or_renamed_npz_is_a_data_error_naming_the_file(tmp_path, how):
    msg = _one_line_error(_damaged(tmp_path, how))
    assert any(w in msg for w in ("npz", "folder", "empty"))


@pytest.mark.parametrize("key", ["K", "features", "time_stamps", "linear_velocity", "cam_T_imu", "b"])
def test_strings_where_numbers_belong_name_the_key(tmp_path, key):
    shape = np.shape(_arrays()[key])
    p = _npz(tmp_path, **{key: np.full(shape, "x")})
    msg = _one_line_error(p)
    assert f"'{key}'" in msg and "not real numbers" in msg


def test_a_missing_key_is_named(tmp_path):
    assert "missing key 'K'" in _one_line_error(_npz(tmp_path, K=None))


@pytest.mark.parametrize("K, fragment", [
    (np.full((3, 3), np.nan), "non-finite"),
    (np.zeros((3, 3)), "not a camera matrix"),
    (np.array([[-700.0, 0, 600], [0, 700, 180], [0, 0, 1]]), "not a camera matrix"),
    (np.array([[700.0, 0, 600], [0, 700, 180], [0, 0, 0]]), "not a camera matrix"),
])
def test_impossible_intrinsics_are_a_data_error(tmp_path, K, fragment):
    msg = _one_line_error(_npz(tmp_path, K=K))
    assert "'K'" in msg and fragment in msg


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_features_are_no_observations(tmp_path, bad):
    feats = _arrays()["features"]
    feats[1, 0, 2] = bad  # one coordinate of landmark 0 in frame 2
    seq = load_ece276a(_npz(tmp_path, features=feats))
    assert seq.info["observations"] == FEATURES * FRAMES - 1
    assert 0 not in seq.obs_ids[2] and all(np.all(np.isfinite(z)) for z in seq.obs_z)
    everything = load_ece276a(_npz(tmp_path, "all.npz", features=np.full(feats.shape, bad)))
    assert everything.info["observations"] == 0


def test_non_finite_velocities_and_extrinsic_are_a_data_error(tmp_path):
    v = np.ones((3, FRAMES))
    v[0, 3] = np.nan
    assert "'linear_velocity'" in _one_line_error(_npz(tmp_path, linear_velocity=v))
    E = CAM_T_IMU_STORED_ECE276A.copy()
    E[0, 3] = np.inf
    assert "'cam_T_imu'" in _one_line_error(_npz(tmp_path, "e.npz", cam_T_imu=E))


# ------------------------------------------------------------------------------ text pose files

KITTI_LINE = "1 0 0 0.5 0 1 0 0 0 0 1 0\n"
TUM_LINE = "{t} 0.5 0 0 0 0 0 1\n"


def _kitti(tmp_path, body: bytes) -> Path:
    p = tmp_path / "poses.txt"
    p.write_bytes(body)
    return p


def _tum(tmp_path, body: bytes) -> Path:
    p = tmp_path / "groundtruth.txt"
    p.write_bytes(body)
    return p


def _two_kitti(d: Path, tok: str) -> Path:
    return _kitti(d, (KITTI_LINE + KITTI_LINE.replace("0.5", tok, 1)).encode())


def _two_tum(d: Path, tok: str) -> Path:
    return _tum(d, (TUM_LINE.format(t="1.0") + TUM_LINE.format(t=tok)).encode())


TEXT_READERS = {  # name: (writer of two good lines, one number of the 2nd replaced by the token, reader)
    "kitti poses": (_two_kitti, load_kitti_poses),
    "tum groundtruth": (_two_tum, read_tum_trajectory),
    "vi_sim trajectory (tum)": (_two_tum, read_pose_file),
    "vi_sim trajectory (kitti)": (_two_kitti, read_pose_file),
    "rgb.txt": (lambda d, tok: _tum(d, f"1.0 rgb/a.png\n{tok} rgb/b.png\n".encode()), read_file_list),
}


@pytest.mark.parametrize("reader", list(TEXT_READERS))
@pytest.mark.parametrize("token", ["1_0", "nan", "inf", "-Infinity", "1e400", "0x10", "\u0661"])
def test_text_pose_files_parse_numbers_strictly(tmp_path, reader, token):
    write, read = TEXT_READERS[reader]
    read(write(tmp_path, "2.0"))  # the same file with a plain number loads
    p = write(tmp_path, token)
    msg = _one_line_error(p, read)
    assert msg.startswith(f"{p}:2:") and repr(token) in msg
    assert "\n" not in msg


@pytest.mark.parametrize("reader", list(TEXT_READERS))
def test_text_pose_files_with_a_non_utf8_byte_name_the_line(tmp_path, reader):
    write, read = TEXT_READERS[reader]
    p = write(tmp_path, "2.0")
    p.write_bytes(p.read_bytes().replace(b"\n", b" \xe9\n").replace(b" \xe9\n", b"\n", 1))  # line 2 only
    msg = _one_line_error(p, read)
    assert msg.startswith(f"{p}:2:") and "UTF-8" in msg


@pytest.mark.parametrize("reader", [load_kitti_poses, read_tum_trajectory, read_pose_file])
def test_a_folder_given_as_a_pose_file_is_a_data_error(tmp_path, reader):
    (tmp_path / "poses").mkdir()
    assert "folder" in _one_line_error(tmp_path / "poses", reader)


def test_vi_sim_trajectory_file_keeps_one_format(tmp_path):
    p = _kitti(tmp_path, (KITTI_LINE + TUM_LINE.format(t="2.0")).encode())
    assert "one format per file" in _one_line_error(p, read_pose_file)


# ------------------------------------------------------------------ from the command line: one line, exit 2

def test_a_damaged_npz_from_the_command_line_is_one_line_exit_2(tmp_path):
    root = tmp_path / "data"
    root.mkdir()
    _damaged(root, "truncated")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps({"family": "vislam", "experiment": "damaged", "seed": 0,
                               "dataset": {"kind": "ece276a", "path": "truncated.npz"},
                               "estimators": ["dead_reckoning"]}))
    proc = subprocess.run([sys.executable, "-m", "app.cli", "run", str(cfg), "--data-root", str(root),
                           "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "truncated.npz" in lines[0] and "Traceback" not in proc.stderr


# ---------------------------------------------------------------- native decoder messages on stderr

def _corrupt_png(path: Path) -> Path:
    """A PNG whose compressed pixel data is damaged: libpng prints 'libpng error: ...' to descriptor 2."""
    import cv2

    ok, png = cv2.imencode(".png", np.tile(np.arange(64, dtype=np.uint8), (64, 1)))
    b = bytearray(png.tobytes())
    idat = b.find(b"IDAT") + 4
    b[idat + 10: idat + 40] = bytes(30)
    path.write_bytes(bytes(b))
    return path


def test_native_decoder_messages_are_captured_not_printed(tmp_path):
    """In a child process (descriptor 2 is what is checked): cv2.imread of a corrupt PNG prints libpng's
    message; inside captured_native_stderr the message is handed back and stderr stays empty."""
    png = _corrupt_png(tmp_path / "bad.png")
    plain = f"import cv2; assert cv2.imread({str(png)!r}) is None"
    captured = ("import cv2, sys\nfrom app.core.native_stderr import captured_native_stderr\n"
                f"with captured_native_stderr() as native:\n    img = cv2.imread({str(png)!r})\n"
                "assert img is None\nprint(native.text)\nprint('python stderr still works', file=sys.stderr)\n")
    loud = subprocess.run([sys.executable, "-c", plain], capture_output=True, text=True, timeout=60)
    quiet = subprocess.run([sys.executable, "-c", captured], capture_output=True, text=True, timeout=60)
    assert loud.returncode == 0 and "libpng" in loud.stderr  # the message exists without the capture
    assert quiet.returncode == 0, quiet.stderr
    assert "libpng" in quiet.stdout and quiet.stderr.strip() == "python stderr still works"


def test_a_corrupt_image_gives_exactly_one_stderr_line(tmp_path):
    import cv2

    seq = tmp_path / "data" / "seq"
    (seq / "rgb").mkdir(parents=True)
    (seq / "depth").mkdir()
    for i in range(2):
        _corrupt_png(seq / "rgb" / f"{i}.png")
        cv2.imwrite(str(seq / "depth" / f"{i}.png"), np.full((64, 64), 5000, np.uint16))
    (seq / "rgb.txt").write_text("0.0 rgb/0.png\n0.1 rgb/1.png\n")
    (seq / "depth.txt").write_text("0.0 depth/0.png\n0.1 depth/1.png\n")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps({"family": "rgbd", "experiment": "corrupt", "dataset": {
        "kind": "tum_rgbd", "path": "seq", "camera": "custom", "fx": 50, "fy": 50, "cx": 32, "cy": 32},
        "estimators": [{"kind": "open3d_rgbd_odometry", "name": "open3d"}]}))
    proc = subprocess.run([sys.executable, "-m", "app.cli", "run", str(cfg), "--data-root", str(tmp_path / "data"),
                           "--out", str(tmp_path / "run")], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "0.png" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


@pytest.mark.parametrize("reader", ["read_color", "read_depth_raw"])
def test_an_image_header_claiming_a_huge_size_is_a_data_error(tmp_path, reader):
    import struct
    import zlib

    import cv2

    from app.rgbd import tum

    ok, png = cv2.imencode(".png", np.zeros((8, 8), np.uint8))
    b = bytearray(png.tobytes())
    b[16:24] = struct.pack(">II", 100_000, 100_000)  # IHDR width, height
    b[29:33] = struct.pack(">I", zlib.crc32(bytes(b[12:29])) & 0xFFFFFFFF)  # a valid chunk CRC
    p = tmp_path / "huge.png"
    p.write_bytes(bytes(b))
    _one_line_error(p, getattr(tum, reader))


def test_what_other_threads_write_during_a_decode_is_replayed_not_lost(tmp_path):
    """In a child process: a line written to descriptor 2 while an image is decoded (as a log line from
    another thread would be) reaches stderr after the decode; the corrupt image's libpng line does not, it
    is in the DataError."""
    png = _corrupt_png(tmp_path / "bad.png")
    code = ("import os\nfrom app.core.native_stderr import captured_native_stderr\n"
            "from app.core.errors import DataError\nfrom app.rgbd import tum\nimport cv2\n"
            "with captured_native_stderr() as native:\n    os.write(2, b'log line from elsewhere\\n')\n"
            f"    img = cv2.imread({str(png)!r})\n"
            "native.replay(drop_decoder_lines=True)\n"
            f"try:\n    tum.read_color(__import__('pathlib').Path({str(png)!r}))\n"
            "except DataError as e:\n    print(e)\n")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr.strip() == "log line from elsewhere"
    assert "libpng" in proc.stdout and "bad.png" in proc.stdout

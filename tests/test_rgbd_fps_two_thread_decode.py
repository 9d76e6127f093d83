"""A frame's colour and depth files decoded at once on two threads inside one capture of descriptor 2
(app/rgbd/tum.py ``_imread_two``, used by ``read_frame_at_level``): the same images as decoding them one
after the other, one capture (not one per file: captures take turns on a lock), the colour decoded on one
long-lived second thread, and a corrupt file still a one-line DataError naming it with nothing on the console."""
from __future__ import annotations

import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.core.errors import DataError
from app.rgbd import tum
from app.rgbd.frontend.pyramid import downscale
from app.rgbd.tum import TumDatasetConfig, load_tum_sequence

H, W = 48, 64


def _corrupt_png(path: Path) -> Path:
    """A PNG whose image data is zeroed (libpng complains on descriptor 2 while decoding it)."""
    ok, png = cv2.imencode(".png", np.tile(np.arange(W, dtype=np.uint8), (H, 1)))
    b = bytearray(png.tobytes())
    idat = b.find(b"IDAT") + 4
    b[idat + 10: idat + 40] = bytes(30)
    path.write_bytes(bytes(b))
    return path


def _sequence(root: Path, suffix: str, n: int = 2):
    """A TUM-layout folder of n frames with distinct colour channels and depth holes."""
    seq = root / "seq"
    (seq / "rgb").mkdir(parents=True)
    (seq / "depth").mkdir()
    rng = np.random.default_rng(5)
    for i in range(n):
        bgr = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
        assert cv2.imwrite(str(seq / "rgb" / f"{i}{suffix}"), bgr)
        depth = rng.integers(2000, 20000, (H, W)).astype(np.uint16)
        depth[rng.random((H, W)) < 0.2] = 0
        assert cv2.imwrite(str(seq / "depth" / f"{i}.png"), depth)
    (seq / "rgb.txt").write_text("".join(f"{0.1 * i:.1f} rgb/{i}{suffix}\n" for i in range(n)))
    (seq / "depth.txt").write_text("".join(f"{0.1 * i:.1f} depth/{i}.png\n" for i in range(n)))
    cfg = TumDatasetConfig(path="seq", camera="custom", fx=50.0, fy=50.0, cx=31.5, cy=23.5, depth_scale=5000)
    return load_tum_sequence(cfg, root)


@pytest.mark.parametrize("suffix, level", [(".png", 1), (".png", 2), (".jpg", 1), (".jpg", 4)])
def test_two_thread_decode_gives_the_sequential_images(tmp_path, suffix, level):
    seq = _sequence(tmp_path, suffix)
    for i in range(len(seq)):
        stamp, gray, depth = seq.read_frame_at_level(i, level)
        # the long way, one file after the other
        d = seq.read_depth(i)
        if suffix == ".jpg" and level in (1, 2, 3):
            g = tum.read_gray_reduced_jpeg(seq.rgb_paths[i], level, seq.shape)
            for _ in range(level):
                _, d, _ = downscale(d, d, np.eye(3), parallel=False)
        else:
            g = tum.read_gray(seq.rgb_paths[i])
            for _ in range(level):
                g, d, _ = downscale(g, d, np.eye(3), parallel=False)
        assert stamp == pytest.approx(0.1 * i)
        np.testing.assert_array_equal(gray, g)
        np.testing.assert_array_equal(depth, d)
        assert gray.shape == depth.shape == (H >> level, W >> level)


def test_both_files_are_decoded_in_one_capture_on_two_threads(tmp_path, monkeypatch):
    seq = _sequence(tmp_path, ".png", 2)
    threads: dict[str, list[int]] = {}
    captures = []
    real_decode, real_capture = tum._decode, tum.captured_native_stderr

    def recording_decode(path, flags):
        threads.setdefault(Path(path).parent.name, []).append(threading.get_ident())
        return real_decode(path, flags)

    def counting_capture():
        captures.append(1)
        return real_capture()

    monkeypatch.setattr(tum, "_decode", recording_decode)
    monkeypatch.setattr(tum, "captured_native_stderr", counting_capture)
    seq.read_frame_at_level(0, 1)
    seq.read_frame_at_level(1, 1)
    assert len(captures) == 2  # one per frame, not one per file
    assert set(threads) == {"rgb", "depth"}
    assert threads["depth"] == [threading.get_ident()] * 2  # the depth on the calling thread
    # the colour on another thread, the same one for every frame (no thread set-up per frame)
    assert len(set(threads["rgb"])) == 1 and threads["rgb"][0] != threading.get_ident()


@pytest.mark.parametrize("bad", ["rgb", "depth", "both"])
def test_a_corrupt_file_is_one_data_error_naming_it(tmp_path, capfd, bad):
    seq = _sequence(tmp_path, ".png", 1)
    if bad in ("rgb", "both"):
        _corrupt_png(seq.rgb_paths[0])
    if bad in ("depth", "both"):
        _corrupt_png(seq.depth_paths[0])
    capfd.readouterr()
    with pytest.raises(DataError) as err:
        seq.read_frame_at_level(0, 1)
    named = seq.rgb_paths[0] if bad == "rgb" else seq.depth_paths[0]  # the depth is checked first
    assert str(named) in str(err.value)
    assert "libpng" in str(err.value)  # the decoder's reason is in the error
    assert "libpng" not in capfd.readouterr().err  # ... and not on the console


def test_a_missing_colour_file_is_a_data_error_naming_it(tmp_path):
    seq = _sequence(tmp_path, ".png", 1)
    seq.rgb_paths[0].unlink()
    with pytest.raises(DataError, match="image file not found") as err:
        seq.read_frame_at_level(0, 1)
    assert str(seq.rgb_paths[0]) in str(err.value)

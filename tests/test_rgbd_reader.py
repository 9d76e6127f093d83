"""Prefetching frame reader: order, a bad frame mid-sequence, early stop (app/rgbd/reader.py)."""
from __future__ import annotations

import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.core.errors import DataError
from app.rgbd.measurements import PREFETCH_DEPTH, split_ground_truth
from app.rgbd.reader import prefetch
from app.rgbd.tum import TumDatasetConfig, load_tum_sequence

N_FRAMES = 6
BAD_FRAME = 3  # its depth PNG is truncated: frames 0-2 must arrive, then the error naming that file
SIZE = (16, 12)  # (W, H)


def _write_tum_folder(root: Path, bad: int | None = None) -> Path:
    """A TUM-layout folder whose frame k has grey level 10 k and depth k + 1 m (unique per frame)."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    w, h = SIZE
    rgb_lines, depth_lines = ["# rgb"], ["# depth"]
    for k in range(N_FRAMES):
        t = 0.1 * k
        cv2.imwrite(str(root / "rgb" / f"{k}.png"), np.full((h, w, 3), 10 * k, np.uint8))
        dpath = root / "depth" / f"{k}.png"
        cv2.imwrite(str(dpath), np.full((h, w), 5000 * (k + 1), np.uint16))
        if k == bad:
            dpath.write_bytes(dpath.read_bytes()[:20])  # truncated: PNG header only
        rgb_lines.append(f"{t:.6f} rgb/{k}.png")
        depth_lines.append(f"{t + 0.001:.6f} depth/{k}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    return root


def _frames(tmp_path: Path, bad: int | None = None):
    _write_tum_folder(tmp_path / "seq", bad)
    seq = load_tum_sequence(TumDatasetConfig(path="seq", camera="fr1"), tmp_path)
    return split_ground_truth(seq)[0]


def _prefetch_threads() -> list[threading.Thread]:
    return [t for t in threading.enumerate() if t.name == "frame-prefetch"]


def test_prefetch_delivers_every_item_in_order_with_a_slow_consumer():
    decoded = []

    def source():
        for k in range(20):
            decoded.append(k)
            yield k

    out = []
    for k in prefetch(source(), depth=2):
        # the producer runs ahead, but never more than depth (+ the one being handed over)
        assert len(decoded) - len(out) <= 2 + 1
        time.sleep(0.002)
        out.append(k)
    assert out == list(range(20))
    assert not _prefetch_threads()


def test_frames_arrive_in_order_with_their_own_images(tmp_path):
    frames = _frames(tmp_path)
    got = list(frames.frames())
    assert [t for t, _, _ in got] == pytest.approx([0.1 * k for k in range(N_FRAMES)])
    for k, (_, grey, depth) in enumerate(got):
        np.testing.assert_allclose(grey, 10 * k / 255, atol=1e-6)
        np.testing.assert_allclose(depth, k + 1.0)  # depth scale 5000 per metre (fr1)
    assert not _prefetch_threads()


def test_bad_frame_stops_cleanly_after_every_earlier_frame(tmp_path):
    frames = _frames(tmp_path, bad=BAD_FRAME)
    got = []
    with pytest.raises(DataError) as err:
        for frame in frames.frames():
            got.append(frame)
    assert len(got) == BAD_FRAME  # nothing before the bad frame is lost
    for k, (_, _, depth) in enumerate(got):
        np.testing.assert_allclose(depth, k + 1.0)
    assert f"{BAD_FRAME}.png" in str(err.value) and "depth" in str(err.value)
    assert not _prefetch_threads()  # the decoding thread has ended


def test_level_frames_arrive_in_order_and_stop_cleanly_on_a_bad_frame(tmp_path):
    frames = _frames(tmp_path, bad=BAD_FRAME)
    got = []
    with pytest.raises(DataError) as err:
        for frame in frames.frames(level=1):
            got.append(frame)
    assert len(got) == BAD_FRAME
    w, h = SIZE
    for k, (t, grey, depth) in enumerate(got):
        assert t == pytest.approx(0.1 * k) and grey.shape == depth.shape == (h // 2, w // 2)
        np.testing.assert_allclose(grey, 10 * k / 255, atol=1e-6)  # 2x2 means of a constant image
        np.testing.assert_allclose(depth, k + 1.0)
    assert f"{BAD_FRAME}.png" in str(err.value)
    assert not _prefetch_threads()


def test_early_stop_joins_the_thread(tmp_path):
    frames = _frames(tmp_path)
    it = frames.frames()
    next(it)
    assert len(_prefetch_threads()) == 1
    it.close()  # what a consumer that breaks out of its loop (or raises) does
    assert not _prefetch_threads()
    assert PREFETCH_DEPTH >= 1


def test_wait_policy_is_passive_unless_the_user_chose_one(monkeypatch):
    from factors.threads import OMP_WAIT_POLICY, configure_thread_environment

    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    configure_thread_environment()
    import os

    assert os.environ["OMP_WAIT_POLICY"] == OMP_WAIT_POLICY == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    configure_thread_environment()
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"  # an explicit choice wins


def test_entry_point_sets_the_policy_before_numba_is_loaded():
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "OMP_WAIT_POLICY"}
    code = ("import sys, os, app.cli; "
            "print(os.environ.get('OMP_WAIT_POLICY'), 'numba' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    # set at import of the entry point, while numba (and so libgomp) is not loaded yet
    assert out.stdout.split() == ["PASSIVE", "False"]

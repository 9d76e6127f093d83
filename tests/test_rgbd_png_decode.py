"""The PNG decoder of app/rgbd/tum.py (``_png_decode``: chunks read in Python, libdeflate inflate, nogil
numba unfiltering) gives exactly the array ``cv2.imread(path, IMREAD_UNCHANGED)`` gives -- every filter type,
8-bit grey / BGR / BGRA and 16-bit grey, the benchmark's real files -- and leaves every other PNG (another
kind, an unknown chunk, a bad CRC, a truncated file) to OpenCV, so a bad file is still a DataError naming it.
Also: frame buffers freed on a reader thread are reused, not faulted in again (app/rgbd/reader.py)."""
from __future__ import annotations

import os
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.core.errors import DataError
from app.rgbd import reader, tum
from conftest import data_root_path, require_data

H, W = 37, 53  # odd sizes: no row or pixel count that a stride or a block size could hide

FILTERS = {
    "none": cv2.IMWRITE_PNG_FILTER_NONE,
    "sub": cv2.IMWRITE_PNG_FILTER_SUB,
    "up": cv2.IMWRITE_PNG_FILTER_UP,
    "avg": cv2.IMWRITE_PNG_FILTER_AVG,
    "paeth": cv2.IMWRITE_PNG_FILTER_PAETH,
    "all": cv2.IMWRITE_PNG_ALL_FILTERS,  # libpng chooses per row: mixed filter types in one file
}
REAL_FOLDERS = [
    "tum_rgbd/rgbd_dataset_freiburg1_xyz/rgb", "tum_rgbd/rgbd_dataset_freiburg1_xyz/depth",
    "tum_rgbd/rgbd_dataset_freiburg2_desk/rgb", "tum_rgbd/rgbd_dataset_freiburg2_desk/depth",
    "7scenes_redkitchen/depth",
]


def _image(kind: str, seed: int = 0) -> np.ndarray:
    """Smooth structure plus noise (every filter type has something to predict), with zeros and maxima."""
    rng = np.random.default_rng(seed)
    ramp = np.add.outer(np.arange(H), 3 * np.arange(W))
    if kind == "depth":
        img = (ramp * 300 + rng.integers(0, 2000, (H, W))).astype(np.uint16)
        img[rng.random((H, W)) < 0.1] = 0
        img[0, :5] = 65535
        return img
    channels = {"grey": 1, "bgr": 3, "bgra": 4}[kind]
    img = (ramp[:, :, None] * np.arange(1, channels + 1) + rng.integers(0, 40, (H, W, channels))) % 256
    img = img.astype(np.uint8)
    img[0, 0] = 255
    return img[:, :, 0] if channels == 1 else img


def _write(path: Path, img: np.ndarray, png_filter: int = cv2.IMWRITE_PNG_ALL_FILTERS) -> Path:
    assert cv2.imwrite(str(path), img, [cv2.IMWRITE_PNG_FILTER, png_filter])
    return path


def _chunk(kind: bytes, body: bytes) -> bytes:
    return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))


def _with_chunk_after_header(path: Path, chunk: bytes) -> Path:
    data = path.read_bytes()
    end_of_ihdr = 8 + 8 + 13 + 4
    path.write_bytes(data[:end_of_ihdr] + chunk + data[end_of_ihdr:])
    return path


@pytest.mark.parametrize("filter_name", sorted(FILTERS))
@pytest.mark.parametrize("kind", ["grey", "bgr", "bgra", "depth"])
def test_every_filter_and_kind_decodes_to_opencvs_array(tmp_path, kind, filter_name):
    img = _image(kind)
    path = _write(tmp_path / "x.png", img, FILTERS[filter_name])
    fast = tum._png_decode(path)
    assert fast is not None  # decoded here, not left to OpenCV
    ref = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert fast.dtype == ref.dtype and fast.shape == ref.shape
    np.testing.assert_array_equal(fast, ref)
    np.testing.assert_array_equal(fast, img)  # and the image written (PNG is lossless)


def test_neutral_chunks_are_skipped(tmp_path):
    img = _image("bgr")
    path = _with_chunk_after_header(_write(tmp_path / "x.png", img), _chunk(b"tEXt", b"Comment\x00rendered"))
    np.testing.assert_array_equal(tum._png_decode(path), img)


def _split_idat_around_text(data: bytes) -> bytes:
    """The same PNG with its image data split into two IDAT chunks and a tEXt chunk between them."""
    pos = data.find(b"IDAT") - 4
    n = int.from_bytes(data[pos: pos + 4], "big")
    body = data[pos + 8: pos + 8 + n]
    half = n // 2
    return (data[:pos] + _chunk(b"IDAT", body[:half]) + _chunk(b"tEXt", b"a\x00b") + _chunk(b"IDAT", body[half:])
            + data[pos + 12 + n:])


def _bad_filter_type(data: bytes) -> bytes:
    """The same PNG with the first row's filter type 5 (none such), recompressed with valid CRC and adler-32."""
    pos = data.find(b"IDAT") - 4
    n = int.from_bytes(data[pos: pos + 4], "big")
    raw = bytearray(zlib.decompress(data[pos + 8: pos + 8 + n]))
    raw[0] = 5
    return data[:pos] + _chunk(b"IDAT", zlib.compress(bytes(raw))) + data[pos + 12 + n:]


@pytest.mark.parametrize("make", ["gamma_chunk", "palette", "rgb16", "bad_crc", "truncated", "jpeg_named_png",
                                  "idat_not_consecutive", "unknown_filter_type"])
def test_other_files_are_left_to_opencv(tmp_path, make):
    path = tmp_path / "x.png"
    if make == "gamma_chunk":  # could change decoded values: OpenCV decides
        _with_chunk_after_header(_write(path, _image("bgr")), _chunk(b"gAMA", struct.pack(">I", 45455)))
    elif make == "palette":
        from PIL import Image
        Image.fromarray(_image("grey")).convert("P").save(path)
    elif make == "rgb16":
        _write(path, np.stack([_image("depth")] * 3, axis=2))
    elif make == "bad_crc":
        data = bytearray(_write(path, _image("bgr")).read_bytes())
        data[8 + 8 + 13] ^= 0xFF  # the IHDR's CRC
        path.write_bytes(bytes(data))
    elif make == "truncated":
        path.write_bytes(_write(path, _image("depth")).read_bytes()[:-200])
    elif make == "idat_not_consecutive":
        path.write_bytes(_split_idat_around_text(_write(path, _image("bgr")).read_bytes()))
    elif make == "unknown_filter_type":
        path.write_bytes(_bad_filter_type(_write(path, _image("depth")).read_bytes()))
    else:
        ok, jpg = cv2.imencode(".jpg", _image("bgr"))
        path.write_bytes(jpg.tobytes())
    assert tum._png_decode(path) is None
    # _decode is then OpenCV's imread, whatever that gives (an image or None)
    img, refusal = tum._decode(path, cv2.IMREAD_UNCHANGED)
    ref = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert refusal is None
    assert (img is None and ref is None) or np.array_equal(img, ref)


def test_truncated_depth_is_a_data_error_naming_the_file(tmp_path):
    path = tmp_path / "d.png"
    path.write_bytes(_write(path, _image("depth")).read_bytes()[:300])
    with pytest.raises(DataError) as err:
        tum.read_depth_raw(path)
    assert str(path) in str(err.value)


def test_wrong_bit_depth_is_a_data_error_naming_the_file(tmp_path):
    grey8 = _write(tmp_path / "d.png", _image("grey"))
    with pytest.raises(DataError, match="depth must be single-channel uint16") as err:
        tum.read_depth_raw(grey8)
    assert str(grey8) in str(err.value)
    depth = _write(tmp_path / "c.png", _image("depth"))
    with pytest.raises(DataError, match="must be 8-bit") as err:
        tum.read_gray(depth)
    assert str(depth) in str(err.value)


def test_not_a_png_is_a_data_error_naming_the_file(tmp_path):
    path = tmp_path / "d.png"
    path.write_bytes(b"not an image at all")
    with pytest.raises(DataError) as err:
        tum.read_depth_raw(path)
    assert str(path) in str(err.value)


@pytest.mark.parametrize("folder", REAL_FOLDERS)
def test_real_benchmark_files_decode_to_opencvs_array(folder):
    files = sorted(require_data(data_root_path() / folder, "benchmark PNG folder").glob("*.png"))
    assert files, folder
    for path in files[:: max(1, len(files) // 10)]:
        fast = tum._png_decode(path)
        assert fast is not None, path
        np.testing.assert_array_equal(fast, cv2.imread(str(path), cv2.IMREAD_UNCHANGED))


# the reader's per-frame allocations, by size and thread: the colour file's bytes, inflated data and decoded
# image on a helper thread (the image freed on the reader's thread), the depth's on the reader's thread, both
# to float32 and halved, the halves handed to the main thread; every page written as a decoder writes it. Prints
# the median minor page faults per frame of the two decoding threads after three warm-up frames. Buffers of
# these sizes, not the decoders themselves: whether glibc's own adaptive thresholds happen to keep a decoder's
# buffers depends on the order it frees them in (the decoder of app/rgbd/tum.py faulted 268 times per frame
# here as glibc has it before its chunk reading and inflate were split into two functions, 0 after; the level-1
# decode, tum._HalfSize, 0 too), while this pattern faults on every frame as glibc has it (measured 965)
_READER_PATTERN = """
import queue, resource, sys, threading
from concurrent.futures import ThreadPoolExecutor
import numpy as np
from app.rgbd import reader
keep = sys.argv[1] == "keep"
if keep and not reader.keep_freed_frame_memory():
    print("unsupported")
    sys.exit(0)
H, W = 480, 640
q, faults, helper = queue.Queue(maxsize=2), [], ThreadPoolExecutor(1)
def minflt():
    return resource.getrusage(resource.RUSAGE_THREAD).ru_minflt
def buffers(sizes):
    out = []
    for n in sizes:
        b = np.empty(n, dtype=np.uint8)
        b[::4096] = 1  # every page touched, as a decoder writes it
        out.append(b)
    return out
def colour():
    before = minflt()
    file_bytes, inflated, image = buffers([500_000, H * (1 + 3 * W), 3 * H * W])
    del file_bytes, inflated
    return image, minflt() - before
def produce():
    for _ in range(12):
        pending = helper.submit(colour)
        before = minflt()
        file_bytes, inflated, raw = buffers([400_000, H * (1 + 2 * W), 2 * H * W])
        del file_bytes, inflated
        depth = raw.view(np.uint16).astype(np.float32)
        image, helper_faults = pending.result()
        grey = image[::3].astype(np.float32)
        half = (grey[: H * W // 4].copy(), depth[: H * W // 4].copy())
        del image, raw, grey, depth
        faults.append(minflt() - before + helper_faults)
        q.put(half)
    q.put(None)
t = threading.Thread(target=produce)
t.start()
while q.get() is not None:
    pass
t.join()
print(int(np.median(faults[3:])))
"""
# a 640x480 frame's buffers are ~1000 pages; faulted in anew per frame they cost ~1000 faults here (measured
# 965), reused they cost none (measured 0): the bound leaves room for bookkeeping pages
REUSED_BUFFERS_MAX_FAULTS = 30
FRESH_BUFFERS_MIN_FAULTS = 100


def _reader_pattern_faults(keep: bool) -> str:
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    done = subprocess.run([sys.executable, "-c", _READER_PATTERN, "keep" if keep else "plain"],
                          capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_frame_buffers_freed_on_reader_threads_are_reused_not_faulted_in_again():
    if not sys.platform.startswith("linux"):
        pytest.skip("minor page faults per thread: Linux")
    kept = _reader_pattern_faults(keep=True)
    if kept == "unsupported":
        pytest.skip("no glibc mallopt here")
    fresh = int(_reader_pattern_faults(keep=False))
    print(f"minor page faults per frame: {fresh} as glibc has it, {kept} with the freed memory kept")
    assert fresh >= FRESH_BUFFERS_MIN_FAULTS  # the pattern does reproduce the re-faulting without it
    assert int(kept) <= REUSED_BUFFERS_MAX_FAULTS

"""TUM RGB-D benchmark format: sequence folders, rgb<->depth association, intrinsics, ground truth.

Folder layout (as distributed by the benchmark, also used by 7-Scenes excerpts and ``slamlab render``)::

    rgb.txt           "timestamp filename" per line, '#' comments
    depth.txt         same, depth images (uint16 PNG, metres = value / depth_scale, 0 = invalid)
    groundtruth.txt   "timestamp tx ty tz qx qy qz qw" (camera-to-world T_w_c, quaternion x-y-z-w)
    rgb/  depth/      the images (PNG or JPEG colour; 16-bit PNG depth)

Association follows the benchmark's ``associate.py``: every rgb/depth pair with
``|t_rgb - t_depth| < max_time_diff_s`` is a candidate; candidates are taken greedily by increasing time
difference, each stamp used at most once; the result is sorted by rgb time.

Intensities are float32 grey values in [0, 1] (ITU-R 601 luma of the RGB image, OpenCV's weights);
depth is float32 metres with 0 where the sensor has no measurement.
"""
from __future__ import annotations

import struct
import sys
from concurrent.futures import Executor, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import deflate
import numpy as np
from numba import njit
from pydantic import Field, model_validator
from scipy.spatial.transform import Rotation, Slerp

from app.core.config import StrictModel
from app.core.parsing import parse_float, read_text, strict_float
from app.core.errors import ConfigError, DataError
from app.core.native_stderr import NATIVE_TEXT_MAX_CHARS, captured_native_stderr
from app.core.run_folder import poses_to_tum, write_tum
from app.core.trajectory_files import data_lines, read_tum_trajectory, tum_rows_to_matrices
from app.rgbd.frontend.pyramid import downscale
from app.rgbd.reader import keep_freed_frame_memory

DEPTH_SCALE_TUM = 5000.0  # TUM file-formats page: 5000 units = 1 m
DEPTH_SCALE_7SCENES = 1000.0  # 7-Scenes: millimetres


@dataclass(frozen=True)
class TumCamera:
    """Pinhole intrinsics [px] and OpenCV distortion (k1, k2, p1, p2, k3) of a Freiburg colour camera."""

    fx: float
    fy: float
    cx: float
    cy: float
    dist: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    width: int = 640
    height: int = 480

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


# TUM RGB-D "file formats" page, "Intrinsic Camera Calibration of the Kinect" (colour cameras; fr3 images
# are already undistorted, hence zero distortion). d0..d4 in OpenCV order k1 k2 p1 p2 k3.
CAMERAS: dict[str, TumCamera] = {
    "fr1": TumCamera(517.3, 516.5, 318.6, 255.3, (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)),
    "fr2": TumCamera(520.9, 521.0, 325.1, 249.7, (0.2312, -0.7849, -0.0033, -0.0001, 0.9172)),
    "fr3": TumCamera(535.4, 539.2, 320.1, 247.6),
}


def camera_from_name(name: str) -> TumCamera:
    """'fr1'|'fr2'|'fr3' or 'fx,fy,cx,cy' (no distortion); ConfigError otherwise."""
    key = name.strip().lower().replace("freiburg", "fr")
    if key in CAMERAS:
        return CAMERAS[key]
    parts = name.split(",")
    if len(parts) == 4:
        try:
            fx, fy, cx, cy = (strict_float(p.strip()) for p in parts)
        except ValueError:
            pass
        else:
            if not (fx > 0 and fy > 0 and cx >= 0 and cy >= 0):
                raise ConfigError(f"camera {name!r}: focal lengths must be > 0 and the principal point >= 0 "
                                  "(pixels)")
            return TumCamera(fx, fy, cx, cy)
    raise ConfigError(f"camera {name!r}: expected fr1, fr2, fr3 or 'fx,fy,cx,cy'")


# ---------------------------------------------------------------------------------------------- config


class DepthRegistrationConfig(StrictModel):
    """Map an unregistered depth image into the colour camera (e.g. 7-Scenes).

    mode 'shift': translate the depth image by ``shift_px = (dx, dy)`` pixels (dx > 0 right, dy > 0 down;
    7-Scenes redkitchen frame 0: about (-16, +18)), vacated pixels become invalid.
    mode 'reproject': back-project every depth pixel with the depth intrinsics, transform it by
    ``T_c_d`` (depth-camera points into the colour camera, 4x4 row-major), project with the colour K and
    keep the nearest depth per colour pixel (z-buffer); ``shift_px`` is applied afterwards if non-zero.
    """

    mode: Literal["shift", "reproject"] = Field(
        "shift", description="'shift': translate the depth image by shift_px; 'reproject': back-project with the "
        "depth intrinsics, transform by T_c_d, project with the colour K (z-buffer), then apply shift_px.")
    shift_px: tuple[int, int] = Field((0, 0), description="(dx, dy) [px] translation of the depth image.")
    depth_fx: float | None = Field(None, gt=0.0, description="Depth-camera focal length x [px]; needed by 'reproject'.")
    depth_fy: float | None = Field(None, gt=0.0, description="Depth-camera focal length y [px]; needed by 'reproject'.")
    depth_cx: float | None = Field(None, description="Depth-camera principal point x [px]; needed by 'reproject'.")
    depth_cy: float | None = Field(None, description="Depth-camera principal point y [px]; needed by 'reproject'.")
    T_c_d: list[list[float]] | None = Field(
        None, description="4x4 depth-to-colour extrinsic (maps depth-camera points into the colour camera)."
    )

    @model_validator(mode="after")
    def _check(self) -> DepthRegistrationConfig:
        if self.mode == "reproject":
            if None in (self.depth_fx, self.depth_fy, self.depth_cx, self.depth_cy):
                raise ValueError("mode 'reproject' needs depth_fx, depth_fy, depth_cx, depth_cy")
            if self.T_c_d is not None:
                T = np.asarray(self.T_c_d, dtype=float)
                if T.shape != (4, 4):
                    raise ValueError("T_c_d must be a 4x4 matrix")
                if not np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4):
                    raise ValueError("T_c_d rotation block is not orthonormal")
        return self


class TumDatasetConfig(StrictModel):
    kind: Literal["tum_rgbd"] = Field(
        "tum_rgbd", description="Selects this dataset section: a TUM RGB-D format sequence folder on disk.")
    path: str = Field(..., description="Sequence folder, relative to the data root (or absolute).")
    camera: Literal["auto", "fr1", "fr2", "fr3", "custom"] = Field(
        "auto", description="'auto' = from 'freiburgN' in the folder name; 'custom' needs fx, fy, cx, cy."
    )
    fx: float | None = Field(None, gt=0.0, description="Override [px].")
    fy: float | None = Field(None, gt=0.0, description="Override [px].")
    cx: float | None = Field(None, description="Override [px].")
    cy: float | None = Field(None, description="Override [px].")
    distortion: tuple[float, float, float, float, float] | None = Field(
        None, description="Override k1 k2 p1 p2 k3 (OpenCV order)."
    )
    depth_scale: float = Field(DEPTH_SCALE_TUM, gt=0.0, description="Depth units per metre (7-Scenes 1000).")
    undistort: bool = Field(False, description="Undistort colour and depth with the camera's distortion.")
    max_time_diff_s: float = Field(0.02, gt=0.0, description="rgb<->depth association window [s].")
    gt_max_time_diff_s: float = Field(0.02, gt=0.0, description="Frame<->ground-truth matching window [s].")
    start: int = Field(0, ge=0, description="First associated frame used.")
    max_frames: int | None = Field(
        None, ge=1, description="Use at most this many frames (counted after start and stride); null = all.")
    stride: int = Field(1, ge=1, description="Use every N-th associated frame from start.")
    registration: DepthRegistrationConfig | None = Field(
        None, description="Map an unregistered depth image into the colour camera (e.g. 7-Scenes); null = "
        "depth already registered (TUM).")
    groundtruth: str | None = Field("groundtruth.txt", description="Relative to the sequence; null = none.")

    @model_validator(mode="after")
    def _check_custom(self) -> TumDatasetConfig:
        if self.camera == "custom" and None in (self.fx, self.fy, self.cx, self.cy):
            raise ValueError("camera 'custom' needs fx, fy, cx and cy")
        return self

    def resolve_camera(self) -> TumCamera:
        name = self.camera
        if name == "auto":
            folder = Path(self.path).name.lower()
            for i in (1, 2, 3):
                if f"freiburg{i}" in folder or f"fr{i}_" in folder:
                    name = f"fr{i}"
                    break
            else:
                if None in (self.fx, self.fy, self.cx, self.cy):
                    raise ConfigError(
                        f"dataset.camera: cannot infer fr1/fr2/fr3 from {self.path!r}; "
                        "set dataset.camera or fx, fy, cx, cy"
                    )
                name = "custom"
        base = CAMERAS.get(name, TumCamera(0.0, 0.0, 0.0, 0.0))
        return TumCamera(
            fx=self.fx if self.fx is not None else base.fx,
            fy=self.fy if self.fy is not None else base.fy,
            cx=self.cx if self.cx is not None else base.cx,
            cy=self.cy if self.cy is not None else base.cy,
            dist=tuple(self.distortion) if self.distortion is not None else base.dist,  # type: ignore[arg-type]
        )


# ---------------------------------------------------------------------------------------------- parsing


def _data_lines(path: Path) -> list[tuple[int, list[str]]]:
    """(1-based line number, fields) of the data lines: :func:`app.core.trajectory_files.data_lines`."""
    return data_lines(path)


def _parse_float(tok: str, path: Path, lineno: int, what: str) -> float:
    """Strict and finite (app.core.parsing.parse_float): ``1_0``, ``nan``, ``inf``, ``1e400`` are errors."""
    return parse_float(tok, path, lineno, what)


def read_file_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """rgb.txt / depth.txt: (stamps_s (N,), relative file names). Strictly increasing stamps required."""
    path = Path(path)
    stamps, names = [], []
    for lineno, parts in _data_lines(path):
        if len(parts) != 2:
            raise DataError(path, f"expected 'timestamp filename', got {len(parts)} fields", lineno)
        t = _parse_float(parts[0], path, lineno, "timestamp")
        if stamps and t <= stamps[-1]:
            raise DataError(path, f"timestamp {parts[0]} not after the previous one", lineno)
        stamps.append(t)
        names.append(parts[1])
    if not stamps:
        raise DataError(path, "no entries")
    return np.asarray(stamps, dtype=float), names


def read_accelerometer(path: Path) -> np.ndarray:
    """accelerometer.txt 'timestamp ax ay az' (Kinect accelerometer, m/s^2) -> (M, 4)."""
    path = Path(path)
    rows = []
    for lineno, parts in _data_lines(path):
        if len(parts) != 4:
            raise DataError(path, f"expected 4 fields 'timestamp ax ay az', got {len(parts)}", lineno)
        rows.append([_parse_float(p, path, lineno, "value") for p in parts])
    return np.asarray(rows, dtype=float).reshape(-1, 4)


def tum_to_matrices(traj: np.ndarray) -> np.ndarray:
    """(N, 8) TUM rows -> (N, 4, 4) T_w_c: :func:`app.core.trajectory_files.tum_rows_to_matrices`."""
    return tum_rows_to_matrices(traj)


def matrices_to_tum(stamps_s: np.ndarray, T_w_c: np.ndarray) -> np.ndarray:
    """(N,), (N, 4, 4) -> (N, 8) TUM rows (quaternion x-y-z-w, qw >= 0): :func:`app.core.run_folder.poses_to_tum`."""
    return poses_to_tum(stamps_s, np.asarray(T_w_c, dtype=float).reshape(-1, 4, 4))


def write_tum_trajectory(path: Path, stamps_s: np.ndarray, T_w_c: np.ndarray, header: str = "") -> None:
    """TUM trajectory at full precision: :func:`app.core.run_folder.write_tum`."""
    write_tum(path, stamps_s, np.asarray(T_w_c, dtype=float).reshape(-1, 4, 4), header)


def interpolate_poses(traj: np.ndarray, stamps_s: np.ndarray, max_gap_s: float = np.inf) -> tuple[np.ndarray, np.ndarray]:
    """Poses at ``stamps_s`` from TUM rows: linear translation, slerp rotation between bracketing samples.

    Returns (T_w_c (N, 4, 4), valid (N,) bool); invalid = outside the trajectory's time span or inside a
    gap longer than ``max_gap_s`` (those poses are left as identity).
    """
    traj = np.asarray(traj, dtype=float)
    stamps_s = np.asarray(stamps_s, dtype=float).reshape(-1)
    t = traj[:, 0]
    out = np.tile(np.eye(4), (len(stamps_s), 1, 1))
    valid = (stamps_s >= t[0]) & (stamps_s <= t[-1])
    if len(t) == 1:
        valid &= stamps_s == t[0]
        out[valid] = tum_to_matrices(traj)[0]
        return out, valid
    j = np.clip(np.searchsorted(t, stamps_s, side="right") - 1, 0, len(t) - 2)
    valid &= (t[j + 1] - t[j]) <= max_gap_s
    if not valid.any():
        return out, valid
    s = stamps_s[valid]
    jj = j[valid]
    a = ((s - t[jj]) / (t[jj + 1] - t[jj]))[:, None]
    out[valid, :3, 3] = (1.0 - a) * traj[jj, 1:4] + a * traj[jj + 1, 1:4]
    slerp = Slerp(t, Rotation.from_quat(traj[:, 4:8]))
    out[valid, :3, :3] = slerp(s).as_matrix()
    return out, valid


def associate(stamps_a: np.ndarray, stamps_b: np.ndarray, max_diff_s: float, offset_s: float = 0.0) -> list[tuple[int, int]]:
    """Benchmark ``associate.py``: greedy unique pairs by increasing |a - (b + offset)| < max_diff_s.

    Returns index pairs (i_a, i_b) sorted by i_a. Candidates come from a sorted-search window, so the cost
    is O(N log N) instead of the original all-pairs loop; the result is identical.
    """
    a = np.asarray(stamps_a, dtype=float)
    b = np.asarray(stamps_b, dtype=float) + offset_s
    order_b = np.argsort(b, kind="stable")
    bs = b[order_b]
    lo = np.searchsorted(bs, a - max_diff_s, side="left")
    hi = np.searchsorted(bs, a + max_diff_s, side="right")
    cand: list[tuple[float, int, int]] = []
    for i in range(len(a)):
        for k in range(lo[i], hi[i]):
            d = abs(a[i] - bs[k])
            if d < max_diff_s:
                cand.append((d, i, int(order_b[k])))
    cand.sort()
    used_a: set[int] = set()
    used_b: set[int] = set()
    pairs = []
    for _d, i, k in cand:
        if i in used_a or k in used_b:
            continue
        used_a.add(i)
        used_b.add(k)
        pairs.append((i, k))
    pairs.sort()
    return pairs


# ---------------------------------------------------------------------------------------------- images


# PNG files of the kinds a TUM-layout folder holds -- 8-bit grey / RGB / RGBA colour, 16-bit grey depth, not
# interlaced -- are decoded here instead of by OpenCV's libpng: the chunks are read in Python (CRCs checked),
# the image data inflated by libdeflate (the ``deflate`` package, adler-32 checked, GIL released) and the
# scanline filters undone by a nogil numba kernel that writes OpenCV's channel order (BGR / BGRA) and native
# 16-bit byte order directly. The array is the one ``cv2.imread(path, IMREAD_UNCHANGED)`` gives (PNG is
# lossless; tests/test_rgbd_png_decode.py), at 0.6-0.75x OpenCV's CPU for 16-bit depth and 0.8-0.9x for
# colour (docs/rgbd_performance.md, "Reader CPU on TUM PNG"). Anything else
# -- another kind, an unknown chunk that could change the decoded values, a CRC / inflate / size mismatch,
# a truncated file -- is left to OpenCV, which decodes it or refuses it exactly as before.
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# (bit depth, colour type) -> bytes per pixel of the kinds decoded here
_PNG_BYTES_PER_PIXEL = {(8, 0): 1, (8, 2): 3, (8, 6): 4, (16, 0): 2}
# ancillary chunks that do not change the pixel values OpenCV returns (text, time stamp, pixel size)
_PNG_NEUTRAL_CHUNKS = frozenset({b"tEXt", b"zTXt", b"iTXt", b"tIME", b"pHYs"})
# larger images are left to OpenCV (its own size limit and refusal; libdeflate's size argument is 32-bit)
_PNG_MAX_INFLATED_BYTES = 1 << 30


# how _png_unfilter orders the bytes of a pixel in its output
_PNG_COPY, _PNG_SWAP_PAIRS, _PNG_RGB_TO_BGR, _PNG_RGBA_TO_BGRA = 0, 1, 2, 3


@njit(cache=True, nogil=True)
def _png_unfilter_row(src, s, stride, bpp, f, y):
    """Undo filter type ``f`` (0..4) of the row ``src[s: s + stride]`` in place (``y`` its index; the previous
    row, above it in ``src``, is unfiltered already; zeros above row 0). One loop per filter type (the
    neighbours a, b, c of the specification are ``bpp`` bytes left, one row up, both; the Paeth choice is
    written with selects, not branches); Paeth of 2-byte pixels (16-bit depth, most rows of 7-Scenes' files)
    keeps the left and upper-left pixel in registers instead of re-reading the bytes just written (the whole
    unfiltering of a 7-Scenes depth image 1.87 -> 1.56 ms, docs/rgbd_performance.md "Reader CPU per stage")."""
    r = src[s: s + stride]
    if y == 0 and f == 4:
        f = 1  # b = c = 0: the Paeth predictor is a (Sub)
    if y == 0 and f == 2:
        f = 0  # b = 0: Up adds nothing
    if f == 1 and bpp == 2:  # running sums in registers
        s0 = np.int64(r[0])
        s1 = np.int64(r[1])
        for i in range(2, stride, 2):
            s0 = (s0 + r[i]) & 0xFF
            s1 = (s1 + r[i + 1]) & 0xFF
            r[i] = s0
            r[i + 1] = s1
        return
    if f == 1:
        for i in range(bpp, stride):
            r[i] = (r[i] + r[i - bpp]) & 0xFF
        return
    if f == 0:
        return
    if y == 0:
        p = np.zeros(stride, dtype=np.uint8)
    else:
        p = src[s - stride - 1: s - 1]
    if f == 2:
        for i in range(stride):
            r[i] = (r[i] + p[i]) & 0xFF
    elif f == 3:
        for i in range(bpp):
            r[i] = (r[i] + (p[i] >> 1)) & 0xFF
        for i in range(bpp, stride):
            r[i] = (r[i] + ((np.int32(r[i - bpp]) + np.int32(p[i])) >> 1)) & 0xFF
    elif bpp == 2:
        a0 = np.int32(0)  # a and c of the two bytes of a pixel; 0 left of the first pixel
        a1 = np.int32(0)
        c0 = np.int32(0)
        c1 = np.int32(0)
        for i in range(0, stride, 2):
            b0 = np.int32(p[i])
            b1 = np.int32(p[i + 1])
            pa = abs(b0 - c0)
            pb = abs(a0 - c0)
            pc = abs(a0 + b0 - 2 * c0)
            x0 = (np.int32(r[i]) + (a0 if (pa <= pb) & (pa <= pc) else (b0 if pb <= pc else c0))) & 0xFF
            pa = abs(b1 - c1)
            pb = abs(a1 - c1)
            pc = abs(a1 + b1 - 2 * c1)
            x1 = (np.int32(r[i + 1]) + (a1 if (pa <= pb) & (pa <= pc) else (b1 if pb <= pc else c1))) & 0xFF
            r[i] = x0
            r[i + 1] = x1
            a0, a1, c0, c1 = x0, x1, b0, b1
    else:
        for i in range(bpp):  # a = c = 0: the predictor is b
            r[i] = (r[i] + p[i]) & 0xFF
        for i in range(bpp, stride):
            a = np.int32(r[i - bpp])
            b = np.int32(p[i])
            c = np.int32(p[i - bpp])
            pa = abs(b - c)
            pb = abs(a - c)
            pc = abs(a + b - 2 * c)
            bc = b if pb <= pc else c
            r[i] = (np.int32(r[i]) + (a if (pa <= pb) & (pa <= pc) else bc)) & 0xFF


@njit(cache=True, nogil=True)
def _png_unfilter(src, height, stride, bpp, layout, dst):
    """Undo the PNG scanline filters of ``src`` (the inflated image data: ``height`` rows of one filter-type
    byte and ``stride`` bytes of ``bpp``-byte pixels; overwritten) and copy the rows to ``dst`` ((height,
    stride) uint8) in the byte order ``layout`` (_PNG_COPY, _PNG_SWAP_PAIRS: big-endian 16-bit -> little,
    _PNG_RGB_TO_BGR, _PNG_RGBA_TO_BGRA). Each row is unfiltered in place in file order
    (:func:`_png_unfilter_row`; None / Sub rows of RGB and 16-bit grey fused with the copy), then copied.
    Returns the first row with an unknown filter type, or -1."""
    for y in range(height):
        s = y * (stride + 1) + 1
        f = src[s - 1]
        r = src[s: s + stride]
        if f > 4:
            return y
        o = dst[y]
        if f <= 1 and layout == 2:  # None / Sub of RGB, fused with the copy to BGR (running sums in registers)
            s0 = 0
            s1 = 0
            s2 = 0
            for i in range(0, stride, 3):
                if f == 1:
                    s0 = (s0 + r[i]) & 0xFF
                    s1 = (s1 + r[i + 1]) & 0xFF
                    s2 = (s2 + r[i + 2]) & 0xFF
                else:
                    s0, s1, s2 = r[i], r[i + 1], r[i + 2]
                r[i], r[i + 1], r[i + 2] = s0, s1, s2
                o[i], o[i + 1], o[i + 2] = s2, s1, s0
            continue
        if f <= 1 and layout == 1:  # None / Sub of 16-bit grey, fused with the byte swap
            s0 = 0
            s1 = 0
            for i in range(0, stride, 2):
                if f == 1:
                    s0 = (s0 + r[i]) & 0xFF
                    s1 = (s1 + r[i + 1]) & 0xFF
                else:
                    s0, s1 = r[i], r[i + 1]
                r[i], r[i + 1] = s0, s1
                o[i], o[i + 1] = s1, s0
            continue
        _png_unfilter_row(src, s, stride, bpp, f, y)
        if layout == 0:
            o[:] = r
        elif layout == 1:
            for i in range(0, stride, 2):
                o[i] = r[i + 1]
                o[i + 1] = r[i]
        elif layout == 2:
            for i in range(0, stride, 3):
                o[i] = r[i + 2]
                o[i + 1] = r[i + 1]
                o[i + 2] = r[i]
        else:
            for i in range(0, stride, 4):
                o[i] = r[i + 2]
                o[i + 1] = r[i + 1]
                o[i + 2] = r[i]
                o[i + 3] = r[i + 3]
    return -1


# OpenCV's BGR->grey of 8-bit pixels (cv2.cvtColor COLOR_BGR2GRAY / COLOR_BGRA2GRAY, which ignores alpha):
# fixed point with 15 fractional bits, rounded, (9798 R + 19235 G + 3735 B + 2^14) >> 15; the same value as
# OpenCV on all 2^24 colours (tests/test_rgbd_reader_half_decode.py checks that against the installed cv2)
_GRAY_R15, _GRAY_G15, _GRAY_B15, _GRAY_ROUND15, _GRAY_SHIFT = 9798, 19235, 3735, 1 << 14, 15


@njit(cache=True, nogil=True)
def _png_unfilter_gray_half(src, height, width, bpp, half):
    """Pyramid level 1 of the grey image of an 8-bit grey / RGB / RGBA PNG straight from its inflated data
    ``src`` (overwritten), without the full-size image: each row is unfiltered in place
    (:func:`_png_unfilter_row`; None / Sub rows of RGB fused with the grey, running sums in registers), turned
    into OpenCV's uint8 grey (the formula above), and every second row is combined with the one before into
    ``half`` ((height // 2, width // 2) float32): per 2x2 block ``0.25 * (((g00 + g01) + g10) + g11)`` of the
    float32 values ``float32(grey) * float32(1 / 255)``. The same operations in the same order as
    ``cvtColor`` -> ``astype(float32) * float32(1 / 255)`` -> ``pyramid.downscale`` (whose ``0.25 *`` in
    float64 of a float32 sum is exact), so the same float32 values. Returns the first row with an unknown
    filter type, or -1."""
    stride = width * bpp
    lut = np.empty(256, dtype=np.float32)
    for k in range(256):
        lut[k] = np.float32(k) * np.float32(1.0 / 255.0)
    rows = np.empty((2, width), dtype=np.uint8)  # the grey of the even and the odd row
    h2, w2 = half.shape
    quarter = np.float32(0.25)
    for y in range(height):
        s = y * (stride + 1) + 1
        f = src[s - 1]
        if f > 4:
            return y
        r = src[s: s + stride]
        g = rows[y & 1]
        if f <= 1 and bpp == 3:
            s0 = 0
            s1 = 0
            s2 = 0
            for x in range(width):
                i = 3 * x
                if f == 1:
                    s0 = (s0 + r[i]) & 0xFF
                    s1 = (s1 + r[i + 1]) & 0xFF
                    s2 = (s2 + r[i + 2]) & 0xFF
                else:
                    s0, s1, s2 = r[i], r[i + 1], r[i + 2]
                r[i], r[i + 1], r[i + 2] = s0, s1, s2
                g[x] = (_GRAY_R15 * s0 + _GRAY_G15 * s1 + _GRAY_B15 * s2 + _GRAY_ROUND15) >> _GRAY_SHIFT
        else:
            _png_unfilter_row(src, s, stride, bpp, f, y)
            if bpp == 1:
                g[:] = r
            else:
                for x in range(width):
                    i = bpp * x
                    g[x] = (_GRAY_R15 * np.int32(r[i]) + _GRAY_G15 * np.int32(r[i + 1])
                            + _GRAY_B15 * np.int32(r[i + 2]) + _GRAY_ROUND15) >> _GRAY_SHIFT
        if y & 1 and (y >> 1) < h2:
            e = rows[0]
            o = rows[1]
            out = half[y >> 1]
            for x in range(w2):
                out[x] = quarter * (((lut[e[2 * x]] + lut[e[2 * x + 1]]) + lut[o[2 * x]]) + lut[o[2 * x + 1]])
    return -1


@njit(cache=True, nogil=True)
def _png_unfilter_depth_half(src, height, width, units_per_m, half):
    """Pyramid level 1 of the depth [m] of a 16-bit grey PNG straight from its inflated data ``src``
    (overwritten), without the full-size images: each row unfiltered in place, its big-endian values turned
    into ``float32(value) / float32(units_per_m)`` (what ``raw.astype(float32) / float32(units_per_m)``
    gives), and every second row combined with the one before into ``half``
    ((height // 2, width // 2) float32) as ``pyramid.downscale`` does: the float64 mean of the valid
    (> 0) depths of each 2x2 block, taken in the same order, 0 where none is valid. Returns the first row with
    an unknown filter type, or -1."""
    stride = 2 * width
    scale = np.float32(units_per_m)
    rows = np.empty((2, width), dtype=np.float32)  # the metres of the even and the odd row
    h2, w2 = half.shape
    for y in range(height):
        s = y * (stride + 1) + 1
        f = src[s - 1]
        if f > 4:
            return y
        r = src[s: s + stride]
        m = rows[y & 1]
        _png_unfilter_row(src, s, stride, 2, f, y)
        # apart from the serial unfiltering, so that it vectorises (the divisions): 0.71 -> 0.48 ms per TUM depth
        for x in range(width):
            m[x] = np.float32((np.int32(r[2 * x]) << 8) | np.int32(r[2 * x + 1])) / scale
        if y & 1 and (y >> 1) < h2:
            _halve_depth_rows(rows[0], rows[1], half[y >> 1])
    return -1


@njit(cache=True, nogil=True)
def _halve_depth_rows(even, odd, out):
    """``out[x]``: the mean of the valid (> 0) depths of ``even[2x], even[2x + 1], odd[2x], odd[2x + 1]``
    exactly as ``pyramid.downscale`` takes it (float64 sum in that order, divided by the count; 0 where none
    is valid)."""
    for x in range(out.shape[0]):
        acc = 0.0
        n = 0
        d = even[2 * x]
        if d > 0.0:
            acc += d
            n += 1
        d = even[2 * x + 1]
        if d > 0.0:
            acc += d
            n += 1
        d = odd[2 * x]
        if d > 0.0:
            acc += d
            n += 1
        d = odd[2 * x + 1]
        if d > 0.0:
            acc += d
            n += 1
        out[x] = acc / n if n > 0 else 0.0


@njit(cache=True, nogil=True)
def _halve_depth(depth):
    """The depth half of ``pyramid.downscale(gray, depth)`` alone (the same values; serial): the reader halves
    a depth image without a grey one beside it (7-Scenes' reduced JPEG grey is at its level already)."""
    h = depth.shape[0] // 2
    w = depth.shape[1] // 2
    out = np.empty((h, w), dtype=np.float32)
    for y in range(h):
        _halve_depth_rows(depth[2 * y], depth[2 * y + 1], out[y])
    return out


def _png_image_data(path: Path) -> tuple[int, int, int, int, bytes] | None:
    """(width, height, bit depth, bytes per pixel, the zlib stream of the IDAT chunks joined) of a PNG of the
    kinds above, or None (another kind, an unknown chunk, a CRC mismatch, truncated)."""
    try:
        data = Path(path).read_bytes()
    except OSError:
        return None
    if not data.startswith(_PNG_SIGNATURE):
        return None
    view = memoryview(data)
    pos, header, idat, previous = len(_PNG_SIGNATURE), None, [], b""
    while True:
        if pos + 12 > len(data):
            return None  # truncated (no IEND)
        n = int.from_bytes(view[pos: pos + 4], "big")
        kind = bytes(view[pos + 4: pos + 8])
        end = pos + 12 + n
        if end > len(data) or deflate.crc32(view[pos + 4: end - 4]) != int.from_bytes(view[end - 4: end], "big"):
            return None
        if header is None:
            if kind != b"IHDR" or n != 13:
                return None
            header = struct.unpack(">IIBBBBB", view[pos + 8: pos + 21])
        elif kind == b"IDAT":
            if idat and previous != b"IDAT":
                return None  # the image data must be consecutive chunks
            idat.append(view[pos + 8: end - 4])
        elif kind == b"IEND":
            break
        elif kind not in _PNG_NEUTRAL_CHUNKS:
            return None
        pos, previous = end, kind
    width, height, bit_depth, colour_type, compression, filter_method, interlace = header
    bpp = _PNG_BYTES_PER_PIXEL.get((bit_depth, colour_type))
    if bpp is None or compression or filter_method or interlace or not idat or width == 0 or height == 0:
        return None
    if height * (1 + width * bpp) > _PNG_MAX_INFLATED_BYTES:
        return None
    return width, height, bit_depth, bpp, b"".join(idat)


def _png_inflate(path: Path) -> tuple[int, int, int, int, np.ndarray] | None:
    """(width, height, bit depth, bytes per pixel, inflated image data as a uint8 array the unfiltering
    overwrites) of a PNG of the kinds above (:func:`_png_image_data`), or None (also for an inflate or size
    mismatch)."""
    found = _png_image_data(path)
    if found is None:
        return None
    width, height, bit_depth, bpp, zdata = found
    size = height * (1 + width * bpp)
    try:
        raw = deflate.zlib_decompress(zdata, size)
    except deflate.DeflateError:
        return None
    if len(raw) != size:
        return None
    return width, height, bit_depth, bpp, np.frombuffer(raw, dtype=np.uint8)


def _png_decode(path: Path) -> np.ndarray | None:
    """``cv2.imread(path, IMREAD_UNCHANGED)`` of a PNG of the kinds above, or None (OpenCV decodes it)."""
    inflated = _png_inflate(path)
    if inflated is None:
        return None
    width, height, bit_depth, bpp, src = inflated
    if bit_depth == 16:
        out = np.empty((height, width), dtype=np.uint16)
        layout = _PNG_SWAP_PAIRS if sys.byteorder == "little" else _PNG_COPY
    else:
        out = np.empty((height, width, bpp) if bpp > 1 else (height, width), dtype=np.uint8)
        layout = {1: _PNG_COPY, 3: _PNG_RGB_TO_BGR, 4: _PNG_RGBA_TO_BGRA}[bpp]
    if _png_unfilter(src, height, width * bpp, bpp, layout, out.reshape(height, -1).view(np.uint8)) >= 0:
        return None
    return out


@dataclass(frozen=True)
class _HalfSize:
    """A ``flags`` of :func:`_decode`: a PNG at pyramid level 1 straight from the file -- the grey image
    (``units_per_m`` None) or the depth in metres (``units_per_m`` file units per metre) -- as a
    :class:`_LevelImage`; any other file, or a PNG this decoder does not read, is decoded unchanged as with
    ``cv2.IMREAD_UNCHANGED``."""

    units_per_m: float | None = None


@dataclass(frozen=True, eq=False)
class _Reprojected:
    """A ``flags`` of :func:`_decode`: a 16-bit PNG depth image registered into the colour camera by a
    'reproject' registration straight from the file (:func:`_png_unfilter_reproject`, then ``shift_px``) -- the
    image ``register_depth(raw, registration, K_color, out_shape, units_per_m)`` gives -- as a
    :class:`_LevelImage` of level 0; any other file decoded unchanged as with ``cv2.IMREAD_UNCHANGED``."""

    units_per_m: float
    registration: DepthRegistrationConfig
    K_color: np.ndarray
    out_shape: tuple[int, int]


@dataclass(frozen=True)
class _LevelImage:
    """A decoded float32 image (grey or depth [m]) at pyramid level ``level`` of a file of size ``file_shape``."""

    image: np.ndarray
    level: int
    file_shape: tuple[int, int]


def _png_decode_half(path: Path, request: _HalfSize) -> _LevelImage | None:
    """:class:`_HalfSize` of a PNG of the kinds above, or None: the file is then to be decoded unchanged (not a
    PNG read here, an 8-bit file asked for depth or a 16-bit one for grey -- the unchanged decode gives the
    reader's usual error --, or smaller than 2x2)."""
    inflated = _png_inflate(path)
    if inflated is None:
        return None
    width, height, bit_depth, bpp, src = inflated
    if height < 2 or width < 2 or (bit_depth == 16) != (request.units_per_m is not None):
        return None
    half = np.empty((height // 2, width // 2), dtype=np.float32)
    if request.units_per_m is None:
        bad_row = _png_unfilter_gray_half(src, height, width, bpp, half)
    else:
        bad_row = _png_unfilter_depth_half(src, height, width, float(request.units_per_m), half)
    return None if bad_row >= 0 else _LevelImage(half, 1, (height, width))


def _png_decode_reprojected(path: Path, request: _Reprojected) -> _LevelImage | None:
    """:class:`_Reprojected` of a 16-bit PNG of the kinds above, or None (the file is then decoded unchanged)."""
    inflated = _png_inflate(path)
    if inflated is None:
        return None
    width, height, bit_depth, _bpp, src = inflated
    if bit_depth != 16:
        return None
    reg, K = request.registration, request.K_color
    T = np.asarray(reg.T_c_d, dtype=float) if reg.T_c_d is not None else np.eye(4)
    out = np.zeros(request.out_shape, dtype=np.float32)
    if _png_unfilter_reproject(src, height, width, float(request.units_per_m), float(reg.depth_fx),
                               float(reg.depth_fy), float(reg.depth_cx), float(reg.depth_cy),
                               np.ascontiguousarray(T), float(K[0, 0]), float(K[1, 1]), float(K[0, 2]),
                               float(K[1, 2]), out) >= 0:
        return None
    return _LevelImage(_shift_depth(out, reg.shift_px, request.out_shape), 0, (height, width))


def _decode(path: Path, flags: int | _HalfSize | _Reprojected
            ) -> tuple[np.ndarray | _LevelImage | None, str | None]:
    """cv2.imread without a capture of descriptor 2: (image or None, OpenCV's refusal or None); a PNG read
    unchanged goes through :func:`_png_decode` first (the same array). ``flags`` a :class:`_HalfSize` or
    :class:`_Reprojected`: a PNG through :func:`_png_decode_half` / :func:`_png_decode_reprojected` first (a
    :class:`_LevelImage`), else the file read unchanged."""
    if isinstance(flags, (_HalfSize, _Reprojected)):
        if Path(path).suffix.lower() == ".png":
            done = (_png_decode_half(path, flags) if isinstance(flags, _HalfSize)
                    else _png_decode_reprojected(path, flags))
            if done is not None:
                return done, None
        flags = cv2.IMREAD_UNCHANGED
    if flags == cv2.IMREAD_UNCHANGED and Path(path).suffix.lower() == ".png":
        img = _png_decode(path)
        if img is not None:
            return img, None
    try:
        return cv2.imread(str(path), flags), None
    except cv2.error as exc:
        return None, " ".join(str(exc).split())[:NATIVE_TEXT_MAX_CHARS]


def _checked(path: Path, what: str, decoded: tuple[np.ndarray | None, str | None], native_text: str) -> np.ndarray:
    img, refusal = decoded
    if refusal is not None:
        raise DataError(path, f"cannot decode {what}: OpenCV refused it ({refusal})")
    if img is None:
        raise DataError(path, f"cannot decode {what} ({native_text or 'not a PNG/JPEG?'})")
    return img


def _imread(path: Path, what: str, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """cv2.imread of an existing file; what the decoders print on a corrupt file goes into the one-line
    DataError instead of the console (app.core.native_stderr), and OpenCV's own refusals (a header claiming
    an impossible size) are DataErrors too."""
    with captured_native_stderr() as native:
        decoded = _decode(path, flags)
    native.replay(drop_decoder_lines=decoded[0] is None)
    return _checked(path, what, decoded, native.text)


def _imread_two(first: tuple[Path, str, int], second: tuple[Path, str, int], helper: Executor
                ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_imread` of two existing files (path, what, flags) at once: ``second`` decoded on the
    ``helper`` thread while the calling thread decodes ``first`` (``imread`` releases the GIL), both inside
    ONE capture of descriptor 2 -- two captures would take turns on its lock (app.core.native_stderr) and
    serialise the decodes. The helper is one long-lived thread (a 1-worker executor of the sequence), not
    a thread started per frame (per TUM PNG pair, load 1.9: 8.1-10.2 ms vs 9.4-9.6 ms, no clear
    difference; it saves the start-up and keeps the decoding on one thread). The decoders' lines of both land in the one capture: a failed decode's error carries them all (at most
    both files' complaints). Errors are raised for ``first`` before ``second``."""
    with captured_native_stderr() as native:
        pending = helper.submit(_decode, second[0], second[2])
        try:
            a = _decode(first[0], first[2])
        finally:
            b = pending.result()
    native.replay(drop_decoder_lines=a[0] is None or b[0] is None)
    return _checked(first[0], first[1], a, native.text), _checked(second[0], second[1], b, native.text)


def _check_8bit(path: Path, img: np.ndarray) -> np.ndarray:
    if img.dtype != np.uint8:
        raise DataError(path, f"colour image must be 8-bit, got {img.dtype}")
    return img


def _read_8bit(path: Path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """The decoded 8-bit image file as OpenCV gives it (BGR / BGRA / grey, or what ``flags`` ask for);
    DataError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "image file not found")
    return _check_8bit(path, _imread(path, "image", flags))


def read_color(path: Path) -> np.ndarray:
    """8-bit colour image as (H, W, 3) uint8 RGB (grey images are replicated)."""
    img = _read_8bit(path)
    if img.ndim == 2:
        return np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 4:
        img = img[:, :, :3]
    if img.shape[2] != 3:
        raise DataError(path, f"colour image must have 1, 3 or 4 channels, got {img.shape[2]}")
    return np.ascontiguousarray(img[:, :, ::-1])


def read_gray(path: Path) -> np.ndarray:
    """float32 grey in [0, 1] of an 8-bit image file: ``rgb_to_gray(read_color(path))`` without the
    BGR->RGB copy in between (OpenCV's BGR->grey on the decoded image; the same weights and rounding, so
    the same values; a grey file is taken as it is, which its replication to RGB and back also gives)."""
    return _gray_of(path, _read_8bit(path))


def _gray_of(path: Path, img: np.ndarray) -> np.ndarray:
    """:func:`read_gray` of the decoded 8-bit image of ``path``."""
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY if img.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    elif img.ndim != 2:
        raise DataError(path, f"colour image must have 1, 3 or 4 channels, got {img.shape[2]}")
    return img.astype(np.float32) * np.float32(1.0 / 255.0)


# libjpeg decodes a JPEG directly at 1/2, 1/4 or 1/8 size (scaled inverse DCT): pyramid levels 1..3
_REDUCED_COLOR = {1: cv2.IMREAD_REDUCED_COLOR_2, 2: cv2.IMREAD_REDUCED_COLOR_4, 3: cv2.IMREAD_REDUCED_COLOR_8}
_JPEG_SUFFIXES = (".jpg", ".jpeg", ".jpe")


def is_jpeg(path: Path) -> bool:
    return Path(path).suffix.lower() in _JPEG_SUFFIXES


def read_gray_reduced_jpeg(path: Path, level: int, full_shape: tuple[int, int]) -> np.ndarray:
    """float32 grey in [0, 1] of a JPEG of size ``full_shape`` (H, W) decoded at ``1 / 2**level`` of it
    (level 1..3) by libjpeg's scaled decoding, cropped to the pyramid's size of that level (``H >> level``
    by ``W >> level``; libjpeg rounds up). Close to, not equal to, the 2x2 means of the full-size grey
    image (tests/test_rgbd_speed_decode.py)."""
    return _reduced_gray_of(path, _read_8bit(path, _REDUCED_COLOR[level]), level, full_shape)


def _reduced_gray_of(path: Path, bgr: np.ndarray, level: int, full_shape: tuple[int, int]) -> np.ndarray:
    """:func:`read_gray_reduced_jpeg` of the decoded reduced-size image of ``path``."""
    s = 1 << level
    H, W = full_shape
    if bgr.ndim != 3 or bgr.shape[:2] != (-(-H // s), -(-W // s)):
        raise DataError(path, f"colour JPEG decoded at 1/{s} size gave {bgr.dtype} {bgr.shape}, expected 8-bit "
                        f"{-(-W // s)}x{-(-H // s)} (the sequence's {W}x{H} / {s})")
    gray = cv2.cvtColor(np.ascontiguousarray(bgr[: H >> level, : W >> level]), cv2.COLOR_BGR2GRAY)
    return gray.astype(np.float32) * np.float32(1.0 / 255.0)


def rgb_to_gray(rgb: np.ndarray) -> np.ndarray:
    """uint8 RGB (H, W, 3) -> float32 grey in [0, 1] (OpenCV luma: 0.299 R + 0.587 G + 0.114 B)."""
    return cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) * np.float32(1.0 / 255.0)


def read_depth_raw(path: Path) -> np.ndarray:
    """16-bit depth PNG as (H, W) uint16; anything else is a DataError."""
    path = Path(path)
    if not path.is_file():
        raise DataError(path, "depth file not found")
    return _check_depth(path, _imread(path, "depth image"))


def _check_depth(path: Path, img: np.ndarray) -> np.ndarray:
    if img.dtype != np.uint16 or img.ndim != 2:
        raise DataError(path, f"depth must be single-channel uint16, got {img.dtype} with shape {img.shape}")
    return img


# the z-buffer kernels index the output image with int32 (vectorised conversions); OpenCV decodes at most 2**30
# pixels per image, so no colour image the reader meets comes near it
_ZBUFFER_MAX_PIXELS = (1 << 31) - 1


@njit(cache=True, nogil=True, error_model="numpy")
def _zbuffer_row(z_m, yn, xn, T, fx, fy, cx, cy, H, W, index, z_row, flat):
    """One depth row of :func:`_reproject_zbuffer`: ``z_m`` (float32 metres, 0 = invalid) at normalised
    coordinates (``xn[u]``, ``yn``) moved by T into the colour camera, projected to the nearest pixel and kept
    in ``flat`` (the (H, W) output, raveled) where it is nearer than what is there. Two passes: the first
    projects every pixel without a branch (an invalid depth, a point behind the camera or outside the image
    gets the index -1; the division by a zero depth gives inf / nan, hence numba's numpy error model, and nan
    fails every comparison), so LLVM vectorises it (AVX divisions and roundings); the second scatters."""
    t00, t01, t02, t03 = T[0, 0], T[0, 1], T[0, 2], T[0, 3]
    t10, t11, t12, t13 = T[1, 0], T[1, 1], T[1, 2], T[1, 3]
    t20, t21, t22, t23 = T[2, 0], T[2, 1], T[2, 2], T[2, 3]
    W_f = np.float64(W)
    H_f = np.float64(H)
    W_i = np.int32(W)
    for u in range(z_m.shape[0]):
        z = np.float64(z_m[u])
        X = xn[u] * z
        Y = yn * z
        qx = t00 * X + t01 * Y + t02 * z + t03
        qy = t10 * X + t11 * Y + t12 * z + t13
        qz = t20 * X + t21 * Y + t22 * z + t23
        uc = np.rint(fx * qx / qz + cx)
        vc = np.rint(fy * qy / qz + cy)
        ok = (z > 0.0) & (qz > 1e-6) & (uc >= 0.0) & (uc < W_f) & (vc >= 0.0) & (vc < H_f)
        uc = uc if ok else 0.0  # whole numbers in range before the conversion to int
        vc = vc if ok else -1.0
        # int32: AVX2 converts doubles to int32 in vectors, to int64 one by one (1.72 -> 1.37 ms per 7-Scenes
        # frame); the image has fewer than 2**31 pixels (_ZBUFFER_MAX_PIXELS)
        index[u] = np.int32(vc) * W_i + np.int32(uc)
        z_row[u] = np.float32(qz)
    for u in range(z_m.shape[0]):
        k = index[u]
        if k >= 0:
            zf = z_row[u]
            o = flat[k]
            if o == 0.0 or zf < o:
                flat[k] = zf


@njit(cache=True, nogil=True)
def _reproject_zbuffer(depth, units_per_m, fxd, fyd, cxd, cyd, T, fx, fy, cx, cy, H, W):
    """Depth pixels back-projected with the depth intrinsics, moved by T, projected with the colour
    intrinsics to the nearest colour pixel (round half to even, as np.round); the nearest depth wins
    (z-buffer). ``depth`` is either the file's uint16 image (metres = value / ``units_per_m``, computed in
    float32 as ``raw.astype(float32) / float32(units_per_m)``) or float32 metres with ``units_per_m`` 1.

    Row by row (:func:`_zbuffer_row`): the row's metres, then its projection without branches, then the
    scatter into the output, which is its own z-buffer (a pixel holds float32(Z) and float32 rounding is
    monotone, so keeping the smaller float32 gives the same image as comparing the float64 depths). The same
    arithmetic per pixel as the one-pass kernel before it, whose branches kept it scalar: 3.7 -> 1.4 ms per
    640x480 7-Scenes frame, the same images (docs/rgbd_performance.md, "Reader CPU per stage")."""
    if H * W > _ZBUFFER_MAX_PIXELS:
        raise ValueError("registered depth image too large: 2**31 pixels or more")
    out = np.zeros((H, W), dtype=np.float32)
    hd, wd = depth.shape
    xn = np.empty(wd)
    for u in range(wd):
        xn[u] = (u - cxd) / fxd
    scale = np.float32(units_per_m)
    z_m = np.empty(wd, dtype=np.float32)
    index = np.empty(wd, dtype=np.int32)  # flat output index of each pixel of the row, -1 = none
    z_row = np.empty(wd, dtype=np.float32)
    flat = out.reshape(-1)
    for v in range(hd):
        row = depth[v]
        for u in range(wd):
            z_m[u] = np.float32(row[u]) / scale
        _zbuffer_row(z_m, (v - cyd) / fyd, xn, T, fx, fy, cx, cy, H, W, index, z_row, flat)
    return out


@njit(cache=True, nogil=True)
def _png_unfilter_reproject(src, height, width, units_per_m, fxd, fyd, cxd, cyd, T, fx, fy, cx, cy, out):
    """:func:`_reproject_zbuffer` of a 16-bit grey PNG straight from its inflated data ``src`` (overwritten),
    without the uint16 image: each row unfiltered in place (:func:`_png_unfilter_row`), its big-endian values
    turned into ``float32(value) / float32(units_per_m)``, then projected and kept in ``out`` ((H, W) float32,
    zeros on entry). The same images as decoding the file and registering it (saves the uint16 image and the
    byte swap, ~0.35 ms per 7-Scenes frame). Returns the first row with an unknown filter type, or -1."""
    stride = 2 * width
    H, W = out.shape
    if H * W > _ZBUFFER_MAX_PIXELS:
        raise ValueError("registered depth image too large: 2**31 pixels or more")
    xn = np.empty(width)
    for u in range(width):
        xn[u] = (u - cxd) / fxd
    scale = np.float32(units_per_m)
    z_m = np.empty(width, dtype=np.float32)
    index = np.empty(width, dtype=np.int32)
    z_row = np.empty(width, dtype=np.float32)
    flat = out.reshape(-1)
    for y in range(height):
        s = y * (stride + 1) + 1
        f = src[s - 1]
        if f > 4:
            return y
        _png_unfilter_row(src, s, stride, 2, f, y)
        r = src[s: s + stride]
        for u in range(width):
            z_m[u] = np.float32((np.int32(r[2 * u]) << 8) | np.int32(r[2 * u + 1])) / scale
        _zbuffer_row(z_m, (y - cyd) / fyd, xn, T, fx, fy, cx, cy, H, W, index, z_row, flat)
    return -1


def register_depth(
    depth_m: np.ndarray, reg: DepthRegistrationConfig, K_color: np.ndarray, out_shape: tuple[int, int],
    units_per_m: float = 1.0,
) -> np.ndarray:
    """Depth image in the colour camera (see DepthRegistrationConfig), float32 metres, 0 = invalid.

    ``depth_m`` is float metres (``units_per_m`` 1) or the file's uint16 image with ``units_per_m`` file
    units per metre: the result is that of ``raw.astype(float32) / float32(units_per_m)`` registered;
    ``reproject`` converts inside its kernel (no full-size float copy first)."""
    H, W = out_shape
    depth_m = np.ascontiguousarray(depth_m)
    if depth_m.dtype != np.uint16:
        depth_m = np.ascontiguousarray(depth_m, dtype=np.float32)
    if reg.mode != "reproject" and (units_per_m != 1.0 or depth_m.dtype == np.uint16):
        depth_m = depth_m.astype(np.float32) / np.float32(units_per_m)
    if reg.mode == "reproject":
        T = np.asarray(reg.T_c_d, dtype=float) if reg.T_c_d is not None else np.eye(4)
        depth_m = _reproject_zbuffer(depth_m, float(units_per_m), float(reg.depth_fx),
                                     float(reg.depth_fy), float(reg.depth_cx), float(reg.depth_cy),
                                     np.ascontiguousarray(T), float(K_color[0, 0]), float(K_color[1, 1]),
                                     float(K_color[0, 2]), float(K_color[1, 2]), int(H), int(W))
    return _shift_depth(depth_m, reg.shift_px, out_shape)


def _shift_depth(depth_m: np.ndarray, shift_px: tuple[int, int], out_shape: tuple[int, int]) -> np.ndarray:
    """``depth_m`` translated by ``shift_px`` (dx, dy) into an ``out_shape`` image, vacated pixels 0; no shift:
    ``depth_m`` itself."""
    dx, dy = shift_px
    if not (dx or dy):
        return depth_m
    out = np.zeros(out_shape, dtype=np.float32)
    h, w = depth_m.shape
    ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
    xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
    out[yd, xd] = depth_m[ys, xs]
    return out


# ---------------------------------------------------------------------------------------------- sequence


@dataclass
class TumSequence:
    """An associated TUM RGB-D sequence with lazy image access.

    stamps_s are the rgb stamps (the frame time); ``groundtruth`` holds the raw (M, 8) TUM rows or None.
    """

    name: str
    root: Path
    stamps_s: np.ndarray
    depth_stamps_s: np.ndarray
    rgb_paths: list[Path]
    depth_paths: list[Path]
    camera: TumCamera
    depth_scale: float
    undistort: bool = False
    registration: DepthRegistrationConfig | None = None
    groundtruth: np.ndarray | None = None
    gt_max_time_diff_s: float = 0.02
    accelerometer: np.ndarray | None = None  # (M, 4) "timestamp ax ay az" [s, m/s^2] if the file exists
    info: dict[str, Any] = field(default_factory=dict)
    _shape: tuple[int, int] | None = field(default=None, repr=False)
    _maps: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    _decoder: ThreadPoolExecutor | None = field(default=None, repr=False)  # the colour-decoding thread

    def __len__(self) -> int:
        return len(self.stamps_s)

    @property
    def K(self) -> np.ndarray:
        return self.camera.K

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the images (from the first frame)."""
        if self._shape is None:
            self._shape = read_color(self.rgb_paths[0]).shape[:2]
        return self._shape

    def _undistort_maps(self) -> tuple[np.ndarray, np.ndarray]:
        if self._maps is None:
            H, W = self.shape
            self._maps = cv2.initUndistortRectifyMap(
                self.K, np.asarray(self.camera.dist), None, self.K, (W, H), cv2.CV_32FC1
            )
        return self._maps

    def read_rgb(self, i: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB of frame i (undistorted if configured)."""
        rgb = read_color(self.rgb_paths[i])
        if rgb.shape[:2] != self.shape:
            raise DataError(self.rgb_paths[i], f"image size {rgb.shape[1]}x{rgb.shape[0]} differs from "
                            f"the sequence's {self.shape[1]}x{self.shape[0]}")
        if self.undistort and any(self.camera.dist):
            m1, m2 = self._undistort_maps()
            rgb = cv2.remap(rgb, m1, m2, cv2.INTER_LINEAR)
        return rgb

    def read_depth(self, i: int) -> np.ndarray:
        """(H, W) float32 depth [m] of frame i in the colour camera, 0 = invalid (undistorted with the colour
        image when configured: a 'shift' registration is remapped, a 'reproject' one is pinhole already)."""
        return self._depth_of(i, read_depth_raw(self.depth_paths[i]))

    def _depth_of(self, i: int, raw: np.ndarray) -> np.ndarray:
        """:meth:`read_depth` of frame i's decoded uint16 depth image."""
        if self.registration is None and raw.shape != self.shape:
            raise DataError(self.depth_paths[i], f"depth size {raw.shape[1]}x{raw.shape[0]} differs from "
                            f"the colour size {self.shape[1]}x{self.shape[0]}")
        if self.registration is not None:  # uint16 in: the conversion to metres happens in the kernel
            depth_m = register_depth(raw, self.registration, self.K, self.shape, self.depth_scale)
        else:
            depth_m = raw.astype(np.float32) / np.float32(self.depth_scale)
        # 'reproject' projects with the pinhole colour K: its depth is already in the undistorted colour image,
        # and remapping it again would move every depth pixel by the distortion a second time
        reprojected = self.registration is not None and self.registration.mode == "reproject"
        if self.undistort and any(self.camera.dist) and not reprojected:
            m1, m2 = self._undistort_maps()
            depth_m = cv2.remap(depth_m, m1, m2, cv2.INTER_NEAREST)
        return depth_m

    def read_frame(self, i: int) -> tuple[float, np.ndarray, np.ndarray]:
        """(stamp_s, grey float32 [0, 1] (H, W), depth_m float32 (H, W))."""
        return float(self.stamps_s[i]), rgb_to_gray(self.read_rgb(i)), self.read_depth(i)

    def read_frame_at_level(self, i: int, level: int) -> tuple[float, np.ndarray, np.ndarray]:
        """(stamp_s, grey, depth_m) of frame i at pyramid level ``level`` (0 = :meth:`read_frame`).

        Depth: the pyramid's mean of valid depths of the depth image :meth:`read_depth` gives, halved
        ``level`` times (the same image the pyramid would build). Grey: a JPEG without undistortion is decoded
        at reduced size (:func:`read_gray_reduced_jpeg`, levels 1..3, a few ms less per frame); otherwise the
        pyramid's 2x2 means of the full grey image. Without undistortion the two files are decoded at once, the
        colour on a helper thread (:func:`_imread_two`), and a PNG colour image -- and a PNG depth image that
        needs no registration -- goes to level 1 straight from the file's rows (:func:`_png_decode_half`: the
        same float32 values as decoding it full size and halving, without the full-size arrays); a PNG depth
        image with a 'reproject' registration is registered straight from its rows
        (:func:`_png_decode_reprojected`, the same image without the uint16 one). The rest runs on the calling
        thread only (the serial kernels), for the prefetch thread."""
        if level == 0:
            return self.read_frame(i)
        if level < 0:
            raise ValueError(f"pyramid level {level} < 0")
        distorted = self.undistort and any(self.camera.dist)
        reduced = is_jpeg(self.rgb_paths[i]) and level in _REDUCED_COLOR and not distorted
        gray_level = depth_level = 0  # the pyramid level each image is at
        if distorted:
            depth, gray = self.read_depth(i), rgb_to_gray(self.read_rgb(i))
        else:
            # colour and depth decoded at once, on two threads (_imread_two)
            dpath, cpath = self.depth_paths[i], self.rgb_paths[i]
            for p, what in ((dpath, "depth file"), (cpath, "image file")):
                if not p.is_file():
                    raise DataError(p, f"{what} not found")
            if self._decoder is None:
                keep_freed_frame_memory()  # the helper's arena keeps its freed frame buffers (app/rgbd/reader.py)
                self._decoder = ThreadPoolExecutor(max_workers=1, thread_name_prefix="decode-colour")
            reg = self.registration
            if reg is None:
                dflags: int | _HalfSize | _Reprojected = _HalfSize(self.depth_scale)
            elif reg.mode == "reproject":
                dflags = _Reprojected(self.depth_scale, reg, self.K, self.shape)
            else:
                dflags = cv2.IMREAD_UNCHANGED
            cflags = _REDUCED_COLOR[level] if reduced else _HalfSize()
            raw, img = _imread_two((dpath, "depth image", dflags), (cpath, "image", cflags), self._decoder)
            if isinstance(raw, _LevelImage):
                if reg is None and raw.file_shape != self.shape:
                    raise DataError(dpath, f"depth size {raw.file_shape[1]}x{raw.file_shape[0]} differs from "
                                    f"the colour size {self.shape[1]}x{self.shape[0]}")
                depth, depth_level = raw.image, raw.level
            else:
                depth = self._depth_of(i, _check_depth(dpath, raw))
            if isinstance(img, _LevelImage):
                if img.file_shape != self.shape:
                    raise DataError(cpath, f"image size {img.file_shape[1]}x{img.file_shape[0]} differs from "
                                    f"the sequence's {self.shape[1]}x{self.shape[0]}")
                gray, gray_level = img.image, img.level
            else:
                img = _check_8bit(cpath, img)
                # straight to grey (the same values as read_gray / read_gray_reduced_jpeg)
                if reduced:
                    gray, gray_level = _reduced_gray_of(cpath, img, level, self.shape), level
                else:
                    gray = _gray_of(cpath, img)
        if gray_level == 0 and gray.shape != self.shape:
            raise DataError(self.rgb_paths[i], f"image size {gray.shape[1]}x{gray.shape[0]} differs from "
                            f"the sequence's {self.shape[1]}x{self.shape[0]}")
        K = np.eye(3)  # not used: callers scale the intrinsics themselves (pyramid.level_intrinsics)
        while gray_level < level or depth_level < level:
            # the pyramid's kernel halves both images when they are at one level; else the finer one alone
            if gray_level == depth_level:
                gray, depth, _ = downscale(gray, depth, K, parallel=False)
                gray_level, depth_level = gray_level + 1, depth_level + 1
            elif gray_level < depth_level:
                gray, _, _ = downscale(gray, gray, K, parallel=False)
                gray_level += 1
            else:
                depth = (_halve_depth(np.ascontiguousarray(depth, dtype=np.float32)) if min(depth.shape) >= 2
                         else downscale(depth, depth, K, parallel=False)[1])  # too small: downscale's error
                depth_level += 1
        return float(self.stamps_s[i]), gray, depth

    def frames(self, color: bool = False, level: int = 0):
        """Iterate (stamp_s, grey or RGB uint8, depth_m) lazily; ``level > 0``: grey and depth at that
        pyramid level (:meth:`read_frame_at_level`, grey only)."""
        if color and level:
            raise ValueError("colour frames are full resolution only (level 0)")
        for i in range(len(self)):
            if color:
                yield float(self.stamps_s[i]), self.read_rgb(i), self.read_depth(i)
            elif level:
                yield self.read_frame_at_level(i, level)
            else:
                yield self.read_frame(i)

    def T_w_c_at(self, stamp_s: float, max_diff_s: float | None = None) -> np.ndarray | None:
        """Ground-truth T_w_c at a stamp: interpolated between bracketing samples when both lie within
        ``max_diff_s`` of it (slerp), else the nearest sample within ``max_diff_s``, else None."""
        T, ok = self.gt_poses_at(np.array([stamp_s]), max_diff_s)
        return T[0] if ok[0] else None

    def gt_poses_at(self, stamps_s: np.ndarray, max_diff_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Vectorised T_w_c_at: ((N, 4, 4), valid (N,))."""
        tol = self.gt_max_time_diff_s if max_diff_s is None else max_diff_s
        stamps_s = np.asarray(stamps_s, dtype=float).reshape(-1)
        if self.groundtruth is None:
            return np.tile(np.eye(4), (len(stamps_s), 1, 1)), np.zeros(len(stamps_s), bool)
        gt = self.groundtruth
        t = gt[:, 0]
        T_int, ok_int = interpolate_poses(gt, stamps_s, max_gap_s=2.0 * tol)
        j = np.clip(np.searchsorted(t, stamps_s), 0, len(t) - 1)
        jm = np.maximum(j - 1, 0)
        near = np.where(np.abs(t[jm] - stamps_s) <= np.abs(t[j] - stamps_s), jm, j)
        ok_near = np.abs(t[near] - stamps_s) <= tol
        T = np.where(ok_int[:, None, None], T_int, tum_to_matrices(gt[near]))
        return T, ok_int | ok_near

    def gt_T_w_c(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground truth at every frame stamp: ((N, 4, 4), valid (N,))."""
        return self.gt_poses_at(self.stamps_s)


def load_tum_sequence(cfg: TumDatasetConfig, data_root: Path) -> TumSequence:
    """Parse, associate and select frames; checks that every selected image file exists."""
    root = Path(cfg.path)
    if not root.is_absolute():
        root = Path(data_root) / root
    if not root.is_dir():
        raise DataError(root, "sequence folder not found (dataset.path is relative to the data root)")
    camera = cfg.resolve_camera()
    rgb_t, rgb_names = read_file_list(root / "rgb.txt")
    dep_t, dep_names = read_file_list(root / "depth.txt")
    pairs = associate(rgb_t, dep_t, cfg.max_time_diff_s)
    if not pairs:
        raise DataError(root / "depth.txt", f"no depth image within {cfg.max_time_diff_s} s of any rgb.txt stamp")
    n_assoc = len(pairs)
    sel = pairs[cfg.start :: cfg.stride]
    if cfg.max_frames is not None:
        sel = sel[: cfg.max_frames]
    if not sel:
        raise ConfigError(f"dataset.start={cfg.start} is beyond the {n_assoc} associated frames of {root}")
    rgb_paths = [root / rgb_names[i] for i, _ in sel]
    depth_paths = [root / dep_names[k] for _, k in sel]
    for p in rgb_paths + depth_paths:
        if not p.is_file():
            raise DataError(p, "image file listed in rgb.txt/depth.txt not found")
    gt = None
    if cfg.groundtruth is not None and (root / cfg.groundtruth).is_dir():
        raise DataError(root / cfg.groundtruth, "is a folder, not a ground-truth file (dataset.groundtruth)")
    if cfg.groundtruth is not None and (root / cfg.groundtruth).is_file():
        gt = read_tum_trajectory(root / cfg.groundtruth)
    accel = read_accelerometer(root / "accelerometer.txt") if (root / "accelerometer.txt").is_file() else None
    seq = TumSequence(
        name=root.name,
        root=root,
        stamps_s=np.array([rgb_t[i] for i, _ in sel]),
        depth_stamps_s=np.array([dep_t[k] for _, k in sel]),
        rgb_paths=rgb_paths,
        depth_paths=depth_paths,
        camera=camera,
        depth_scale=cfg.depth_scale,
        undistort=cfg.undistort,
        registration=cfg.registration,
        groundtruth=gt,
        gt_max_time_diff_s=cfg.gt_max_time_diff_s,
        accelerometer=accel,
    )
    H, W = seq.shape
    seq.info = {
        "kind": "tum_rgbd",
        "path": str(root),
        "frames": len(seq),
        "associated_frames": n_assoc,
        "rgb_entries": len(rgb_t),
        "depth_entries": len(dep_t),
        "width": W,
        "height": H,
        "K": camera.K.tolist(),
        "distortion": list(camera.dist),
        "undistort": cfg.undistort,
        "depth_scale": cfg.depth_scale,
        "registration": cfg.registration.model_dump() if cfg.registration else None,
        "groundtruth_poses": 0 if gt is None else len(gt),
        "accelerometer_samples": 0 if accel is None else len(accel),
        "duration_s": float(seq.stamps_s[-1] - seq.stamps_s[0]),
    }
    return seq

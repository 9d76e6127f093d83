"""EuRoC MAV monocular visual-inertial data: the eqvio ``.csv`` format (shipped in the gtsam wheel as
``eqvio_processed_30s.csv``: the first 30 s of V1_01_easy) and EuRoC's ground-truth ``.csv``.

Frames (names say which): ``w`` world (EuRoC/Vicon frame for the ground truth, z up; the estimators' world
comes from :mod:`app.vislam.vio_init`), ``i`` IMU/body, ``c`` camera cam0 (x right, y down, z forward).
``T_a_b`` maps b-frame points into frame a.

The measurement file (one header row, then rows tagged by ``row_type``):

- ``meta`` rows: ``key``, ``value``. Needed: ``camera_fx/fy/cx/cy`` [px] and the camera-IMU extrinsic
  ``T_ci_tx/ty/tz`` [m] + ``T_ci_qw/qx/qy/qz``. Its values equal EuRoC's cam0 ``T_BS`` = body_T_cam0, so it
  maps camera points into the IMU frame: it is ``T_i_c`` here (the ground-truth SOURCE.md checked it:
  triangulation from ground-truth poses with it gives a 1.3 px median reprojection error, 150 px with the
  inverse).
- ``imu`` rows: ``t_abs`` [s], gyro ``gx gy gz`` [rad/s], specific force ``ax ay az`` [m/s^2], body frame.
  The bias columns are zero in the shipped file and not read.
- ``vision_feature`` rows: ``t_abs`` [s], ``frame_idx``, ``landmark_id`` (track id), ``u_norm v_norm``:
  undistorted normalised coordinates ((u - cx) / fx, (v - cy) / fy). The loader returns PIXELS
  (``u_norm * fx + cx``): GTSAM's smart-factor triangulation tolerances are in measurement units
  (docs/vislam.md, "EuRoC V1_01").

Every parse error is a :class:`~app.core.errors.DataError` naming ``file:line`` (and the column).
"""
from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from app.core.errors import DataError
from app.core.parsing import parse_float, parse_int, read_text
from app.vislam.data.sequence import IMU_STAMP_TOL_S, ImuSamples, ViGroundTruth, imu_window, raw_imu_span
from factors.se3 import quaternion_to_rotation

IMAGE_SIZE_PX = (752, 480)  # EuRoC cam0 (width, height)
INTRINSIC_KEYS = ("camera_fx", "camera_fy", "camera_cx", "camera_cy")
EXTRINSIC_KEYS = ("T_ci_tx", "T_ci_ty", "T_ci_tz", "T_ci_qw", "T_ci_qx", "T_ci_qy", "T_ci_qz")
REQUIRED_COLUMNS = ("row_type", "t_abs", "frame_idx", "landmark_id", "gx", "gy", "gz", "ax", "ay", "az",
                    "u_norm", "v_norm", "key", "value")
ROW_TYPES = ("meta", "imu", "vision_feature")
# a unit quaternion in a text file with ~17 digits; anything further off is a typo, not rounding
QUATERNION_NORM_TOL = 1e-6
# samples of one frame that differ by more than this in t_abs are not one frame [s]
FRAME_STAMP_TOL_S = 1e-6
GT_COLUMNS = 17  # time_ns, p xyz, q wxyz, v xyz, gyro bias xyz, accel bias xyz


@dataclass(frozen=True)
class MonoFrame:
    """The measurements of camera frame ``k``: tracked features in pixels and the IMU samples since the
    previous frame (:func:`app.vislam.data.sequence.imu_window`: one sample at the previous frame's stamp,
    the raw ones between, one at this stamp; interpolated where a stamp falls between samples);
    ``imu`` is None at k = 0."""

    k: int
    stamp_s: float
    track_ids: np.ndarray  # (n,) int64, ascending
    uv_px: np.ndarray      # (n, 2) undistorted pixels
    imu: ImuSamples | None


@dataclass
class MonoViSequence:
    """A monocular visual-inertial sequence of T frames: all an estimator gets.

    stamps_s: (T,) absolute seconds (EuRoC time); track_ids[k] (n_k,) int64 ascending; uv_px[k] (n_k, 2)
    undistorted pixels; K 3x3 pinhole; T_i_c camera -> IMU; raw_imu all IMU samples; info: file facts.
    """

    name: str
    stamps_s: np.ndarray
    track_ids: list[np.ndarray]
    uv_px: list[np.ndarray]
    K: np.ndarray
    T_i_c: np.ndarray
    raw_imu: ImuSamples
    image_size_px: tuple[int, int] = IMAGE_SIZE_PX
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return len(self.stamps_s)

    @property
    def fx_fy_cx_cy(self) -> tuple[float, float, float, float]:
        return float(self.K[0, 0]), float(self.K[1, 1]), float(self.K[0, 2]), float(self.K[1, 2])

    def imu_between(self, t0_s: float, t1_s: float) -> ImuSamples:
        """The samples of ``[t0_s, t1_s]``: :func:`app.vislam.data.sequence.imu_window` (one at each stamp,
        interpolated when it falls between raw samples)."""
        return imu_window(self.raw_imu, t0_s, t1_s)

    def __iter__(self) -> Iterator[MonoFrame]:
        for k in range(self.num_frames):
            imu = self.imu_between(self.stamps_s[k - 1], self.stamps_s[k]) if k > 0 else None
            yield MonoFrame(k, float(self.stamps_s[k]), self.track_ids[k], self.uv_px[k], imu)

    def truncated(self, n: int) -> MonoViSequence:
        """The first ``n`` frames (raw IMU samples kept from the one at or before the first frame through the
        one at or after the last)."""
        return self._frames(slice(0, n))

    def window(self, t0_s: float, t1_s: float) -> MonoViSequence:
        """The frames with ``t0_s <= stamp <= t1_s`` (absolute seconds) and the raw IMU samples from the one
        at or before the first frame's stamp through the one at or after the last frame's."""
        sel = np.nonzero((self.stamps_s >= t0_s - FRAME_STAMP_TOL_S) & (self.stamps_s <= t1_s + FRAME_STAMP_TOL_S))[0]
        if len(sel) == 0:
            raise DataError(self.name, f"no frame between {t0_s} s and {t1_s} s")
        return self._frames(slice(int(sel[0]), int(sel[-1]) + 1))

    def _frames(self, s: slice) -> MonoViSequence:
        stamps = self.stamps_s[s]
        imu = raw_imu_span(self.raw_imu, stamps[0], stamps[-1]) if len(stamps) else self.raw_imu
        return dataclasses.replace(self, stamps_s=stamps, track_ids=self.track_ids[s], uv_px=self.uv_px[s],
                                   raw_imu=imu, info={**self.info, "frames": int(len(stamps))})


def pose_from_quaternion_wxyz(t: np.ndarray, q_wxyz: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = quaternion_to_rotation(np.array([q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]], dtype=float))
    T[:3, 3] = t
    return T


def load_eqvio(path: str | Path) -> MonoViSequence:
    """Read an eqvio-format visual-inertial ``.csv`` (module docstring); DataError with ``file:line``."""
    path = Path(path)
    lines = read_text(path, "eqvio csv file").splitlines()
    if not lines:
        raise DataError(path, "empty file", 1)
    header = [h.strip() for h in lines[0].split(",")]
    col = {name: i for i, name in enumerate(header)}
    missing = [c for c in REQUIRED_COLUMNS if c not in col]
    if missing:
        raise DataError(path, f"header lacks column {missing[0]!r} (has: {', '.join(header)})", 1)
    ncol = len(header)
    meta: dict[str, tuple[str, int]] = {}
    imu_t, imu_a, imu_g = [], [], []
    frames: dict[int, dict[str, Any]] = {}
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        f = line.split(",")
        if len(f) != ncol:
            raise DataError(path, f"{len(f)} fields, the header has {ncol}", lineno)
        kind = f[col["row_type"]]

        def num(name: str) -> float:
            return parse_float(f[col[name]], path, lineno, f"column {name}")

        if kind == "meta":
            key = f[col["key"]]
            if key in meta:
                raise DataError(path, f"meta key {key!r} repeated (first at line {meta[key][1]})", lineno)
            meta[key] = (f[col["value"]], lineno)
        elif kind == "imu":
            imu_t.append(num("t_abs"))
            imu_g.append((num("gx"), num("gy"), num("gz")))
            imu_a.append((num("ax"), num("ay"), num("az")))
        elif kind == "vision_feature":
            t = num("t_abs")
            k = parse_int(f[col["frame_idx"]], path, lineno, "column frame_idx", minimum=0)
            tid = parse_int(f[col["landmark_id"]], path, lineno, "column landmark_id", minimum=0)
            fr = frames.setdefault(k, {"t": t, "ids": [], "uv": [], "line": lineno})
            if abs(fr["t"] - t) > FRAME_STAMP_TOL_S:
                raise DataError(path, f"frame {k} has t_abs {t} here and {fr['t']} at line {fr['line']}", lineno)
            fr["ids"].append(tid)
            fr["uv"].append((num("u_norm"), num("v_norm")))
        else:
            raise DataError(path, f"row_type {kind!r} is not one of {', '.join(ROW_TYPES)}", lineno)

    def meta_float(key: str) -> float:
        if key not in meta:
            raise DataError(path, f"meta key {key!r} missing (needed: {', '.join(INTRINSIC_KEYS + EXTRINSIC_KEYS)})")
        value, lineno = meta[key]
        return parse_float(value, path, lineno, f"meta {key}")

    fx, fy, cx, cy = (meta_float(k) for k in INTRINSIC_KEYS)
    if not (fx > 0 and fy > 0):
        raise DataError(path, f"meta camera_fx / camera_fy must be > 0, got {fx}, {fy}", meta["camera_fx"][1])
    t_ci = np.array([meta_float(k) for k in EXTRINSIC_KEYS[:3]])
    q = np.array([meta_float(k) for k in EXTRINSIC_KEYS[3:]])
    if abs(np.linalg.norm(q) - 1.0) > QUATERNION_NORM_TOL:
        raise DataError(path, f"meta T_ci_q* is not a unit quaternion (norm {np.linalg.norm(q):.9f})",
                        meta["T_ci_qw"][1])
    if not imu_t:
        raise DataError(path, "no imu rows")
    if not frames:
        raise DataError(path, "no vision_feature rows")
    imu_stamps = np.array(imu_t)
    bad = np.nonzero(np.diff(imu_stamps) <= 0)[0]
    if len(bad):
        raise DataError(path, f"imu t_abs not strictly increasing at sample {int(bad[0]) + 1}")
    order = sorted(frames)
    if order != list(range(len(order))):
        gap = next(i for i, k in enumerate(order) if k != i)
        raise DataError(path, f"frame_idx not contiguous: frame {gap} missing", frames[order[gap]]["line"])
    stamps = np.array([frames[k]["t"] for k in order])
    if np.any(np.diff(stamps) <= 0):
        k = int(np.nonzero(np.diff(stamps) <= 0)[0][0]) + 1
        raise DataError(path, f"frame {k} is not later than frame {k - 1}", frames[k]["line"])
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    ids_out, uv_out = [], []
    for k in order:
        ids = np.asarray(frames[k]["ids"], dtype=np.int64)
        uv = np.asarray(frames[k]["uv"], dtype=float)
        o = np.argsort(ids, kind="stable")
        ids, uv = ids[o], uv[o]
        if len(ids) > 1 and np.any(np.diff(ids) == 0):
            dup = int(ids[np.nonzero(np.diff(ids) == 0)[0][0]])
            raise DataError(path, f"frame {k} has landmark_id {dup} twice", frames[k]["line"])
        ids_out.append(ids)
        uv_out.append(np.column_stack([uv[:, 0] * fx + cx, uv[:, 1] * fy + cy]))
    if stamps[0] < imu_stamps[0] - IMU_STAMP_TOL_S or stamps[-1] > imu_stamps[-1] + IMU_STAMP_TOL_S:
        raise DataError(path, f"frames span {stamps[0]}..{stamps[-1]} s, outside the IMU's "
                        f"{imu_stamps[0]}..{imu_stamps[-1]} s")
    raw = ImuSamples(imu_stamps, np.array(imu_a), np.array(imu_g))
    counts = np.array([len(i) for i in ids_out])
    info = {"kind": "euroc_eqvio", "file": str(path), "frames": len(order), "imu_samples": len(imu_stamps),
            "tracks": int(len(np.unique(np.concatenate(ids_out)))), "observations": int(counts.sum()),
            "features_per_frame_median": float(np.median(counts)),
            "measurement_space": meta.get("measurement_space", ("", 0))[0],
            "extrinsic": "meta T_ci_* taken as T_i_c (camera -> IMU; = EuRoC cam0 T_BS)",
            "t0_s": float(stamps[0])}
    return MonoViSequence(name=path.stem, stamps_s=stamps, track_ids=ids_out, uv_px=uv_out, K=K,
                          T_i_c=pose_from_quaternion_wxyz(t_ci, q), raw_imu=raw, info=info)


def load_euroc_ground_truth(path: str | Path) -> ViGroundTruth:
    """EuRoC ``state_groundtruth_estimate0`` csv (``#time(ns),px,py,pz,qw,qx,qy,qz,vx,vy,vz,bwx,bwy,bwz,
    bax,bay,baz``): T_w_i, world velocity and the biases, all at ``stamps_s`` (ns / 1e9)."""
    path = Path(path)
    text = read_text(path, "ground-truth csv file")
    t, rows = [], []
    for lineno, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        f = [x.strip() for x in s.split(",")]
        if len(f) != GT_COLUMNS:
            raise DataError(path, f"{len(f)} fields, expected {GT_COLUMNS} (time_ns, p, q wxyz, v, bw, ba)", lineno)
        t.append(parse_int(f[0], path, lineno, "time(ns)", minimum=0))
        rows.append([parse_float(x, path, lineno, f"column {i + 1}") for i, x in enumerate(f[1:])])
    if not rows:
        raise DataError(path, "no ground-truth rows")
    ns = np.array(t, dtype=np.int64)
    if np.any(np.diff(ns) <= 0):
        raise DataError(path, f"time not strictly increasing after row {int(np.nonzero(np.diff(ns) <= 0)[0][0]) + 1}")
    a = np.array(rows)
    q = a[:, 3:7]
    norms = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):  # the file has 6 significant digits
        raise DataError(path, f"quaternion of row {int(np.argmax(np.abs(norms - 1.0))) + 1} is not unit "
                        f"(norm {norms[np.argmax(np.abs(norms - 1.0))]:.4f})")
    T = np.tile(np.eye(4), (len(a), 1, 1))
    T[:, :3, :3] = quaternion_to_rotation(np.column_stack([q[:, 1], q[:, 2], q[:, 3], q[:, 0]]))
    T[:, :3, 3] = a[:, 0:3]
    stamps = (ns // 1_000_000_000).astype(float) + (ns % 1_000_000_000).astype(float) * 1e-9
    return ViGroundTruth(stamps_s=stamps, T_w_i=T, v_w_mps=a[:, 7:10], gyro_bias_radps=a[:, 10:13],
                         accel_bias_mps2=a[:, 13:16],
                         info={"file": str(path), "rows": len(a), "biases_at": "stamps_s (ground-truth rows)",
                               "t_first_s": float(stamps[0]), "t_last_s": float(stamps[-1])})

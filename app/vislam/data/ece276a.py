"""The ECE 276A ``.npz`` loader and KITTI odometry poses.

Frames (names say which): ``w`` world = IMU frame of the first frame for real data (gravity-aligned
z-up world for the simulator), ``i`` IMU/body (x forward, y left, z up on KITTI), ``c`` left camera
(x right, y down, z forward). ``T_a_b`` maps b-frame points into frame a.

Extrinsic direction. Course years name the 4x4 extrinsic ``cam_T_imu`` (2019/2020: maps IMU points into
the camera, i.e. ``T_c_i``) or ``imu_T_cam`` (later years: ``T_i_c``). The loader normalises to ``T_c_i``
and CHECKS the direction from the geometry: the camera's optical axis z must be (nearly) the IMU's
forward axis x, i.e. ``T_c_i[2, 0] ~ +1``; for the inverse matrix the same entry is ~0 and ``[0, 2] ~ 1``.
A file whose key contradicts its matrix raises :class:`DataError` unless ``extrinsic="as_stored"`` /
``"inverted"`` overrides the detection (``metrics.json`` records which rule was used).
All four real files (2019/0020, 2019/0027, 2019/0042, 2020/0027) carry ``cam_T_imu`` = ``T_c_i``
(checked: ``R[2, 0] = 0.99996``), and ``rotational_velocity``.

Extrinsic translation. The rotation's direction is checked from the geometry, the translation's frame is a
separate rule (``dataset.extrinsic_translation``): ``"as_stored"`` keeps the stored column as the translation of
the normalised matrix; ``"camera_position_in_imu"`` reads the stored column ``t`` as the camera's position in IMU
axes and builds ``T_c_i = [R_c_i | -R_c_i t]``. The four real files store t = (1.144, -0.313, 0.727) m
(2019/0042: (1.102, -0.319, 0.746)) next to a rotation taking IMU x (forward) to camera z: as ``T_c_i``'s
translation that puts the camera 0.73 m behind, 1.14 m left of and 0.31 m below the IMU; as the camera's position
in IMU axes it is 1.14 m forward, 0.31 m right and 0.73 m up, the KITTI rig's layout (calib_imu_to_velo +
calib_velo_to_cam: the camera ~1.08 m forward, ~0.32 m right, ~0.72 m up of the IMU). Without ground truth, each
track's next pixels in turns are predicted 2.7x better with the second reading on 2019/0027 and 2019/0020
(docs/vislam_real_drives.md, sections 15.6 and 16).
"""
from __future__ import annotations

import zipfile
import zlib
from pathlib import Path
from typing import Literal

import numpy as np

from app.core.errors import DataError
from app.core.trajectory_files import read_kitti_poses
from app.vislam.data.sequence import ViGroundTruth, VISequence
from factors.se3 import inv_se3
from factors.stereo import StereoCalib

NOT_SEEN = -1.0
# |R[2,0]| of T_c_i for a forward-looking camera on an x-forward IMU; the real files give 0.99996.
_AXIS_ALIGNED_MIN = 0.9

ANGULAR_KEYS = ("rotational_velocity", "angular_velocity")
EXTRINSIC_KEYS = {"cam_T_imu": "T_c_i", "imu_T_cam": "T_i_c"}

ExtrinsicRule = Literal["auto", "as_stored", "inverted"]
TranslationRule = Literal["as_stored", "camera_position_in_imu"]


# what np.load raises on a damaged (truncated, bit-flipped, empty) or renamed file
_NPZ_ERRORS = (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error, NotImplementedError)


def features_to_observations(features: np.ndarray) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """(4, M, T) with -1 = not seen -> per-frame (ids, z) lists. A landmark counts as seen only if all
    four coordinates differ from -1 and are finite (a NaN / inf pixel is no observation)."""
    with np.errstate(invalid="ignore"):
        seen = np.all((features != NOT_SEEN) & np.isfinite(features), axis=0)  # (M, T)
    ids_out, z_out = [], []
    for t in range(features.shape[2]):
        ids = np.nonzero(seen[:, t])[0]
        ids_out.append(ids)
        z_out.append(np.ascontiguousarray(features[:, ids, t].T))
    return ids_out, z_out


def _numbers(path: Path, key: str, a: np.ndarray) -> np.ndarray:
    """The array of ``key`` as float64; DataError when it holds no numbers (strings, booleans, complex)."""
    a = np.asarray(a)
    if a.dtype.kind not in "iuf":
        raise DataError(path, f"key '{key}' holds {a.dtype} values, not real numbers")
    return a.astype(float)


def check_intrinsics(path: Path, key: str, K: np.ndarray) -> None:
    """``K`` a pinhole camera matrix: finite, focal lengths > 0, principal point >= 0, last row (0, 0, 1)
    and no skew row entry; else DataError (NaN or 0 intrinsics silently gave every visual estimator 0
    landmarks)."""
    if not np.all(np.isfinite(K)):
        raise DataError(path, f"key '{key}' (intrinsics) contains non-finite values")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (fx > 0 and fy > 0 and cx >= 0 and cy >= 0) or K[1, 0] != 0 or not np.array_equal(K[2], [0, 0, 1]):
        raise DataError(path, f"key '{key}' is not a camera matrix (need fx, fy > 0, cx, cy >= 0, last row "
                              f"0 0 1; got fx={fx:g} fy={fy:g} cx={cx:g} cy={cy:g}, last row {K[2].tolist()})")


def _as_rows(path: Path, key: str, a: np.ndarray, rows: int, T: int | None) -> np.ndarray:
    """Accept (rows, T), (T, rows) or, for rows == 1, (T,); return (T, rows)."""
    a = _numbers(path, key, a)
    if rows == 1 and a.ndim == 1:
        return a.reshape(-1, 1)
    if a.ndim == 2 and a.shape[0] == rows and (T is None or a.shape[1] == T):
        return a.T
    if a.ndim == 2 and a.shape[1] == rows and (T is None or a.shape[0] == T):
        return a
    want = f"({rows}, {T if T is not None else 'T'})"
    raise DataError(path, f"key '{key}' has shape {a.shape}, expected {want} or its transpose")


def detect_extrinsic(path: Path, key: str, E: np.ndarray, rule: ExtrinsicRule = "auto") -> tuple[np.ndarray, str]:
    """Normalise the stored extrinsic to ``T_c_i``; returns it and a description of what was done."""
    E = _numbers(path, key, E)
    if E.shape != (4, 4):
        raise DataError(path, f"key '{key}' has shape {E.shape}, expected (4, 4)")
    if not np.all(np.isfinite(E)):
        raise DataError(path, f"key '{key}' contains non-finite values")
    if not np.allclose(E[3], [0, 0, 0, 1]) or not np.allclose(E[:3, :3] @ E[:3, :3].T, np.eye(3), atol=1e-4):
        raise DataError(path, f"key '{key}' is not a rigid transform (bottom row or rotation invalid)")
    named = EXTRINSIC_KEYS[key]
    stored_is_T_c_i = named == "T_c_i"
    if rule == "as_stored":
        as_T_c_i = stored_is_T_c_i
        how = f"'{key}' taken as {named} by configuration"
    elif rule == "inverted":
        as_T_c_i = not stored_is_T_c_i
        how = f"'{key}' inverted by configuration (stored matrix taken as the opposite of {named})"
    else:
        looks_T_c_i = abs(E[2, 0]) > _AXIS_ALIGNED_MIN
        looks_T_i_c = abs(E[0, 2]) > _AXIS_ALIGNED_MIN
        if looks_T_c_i == looks_T_i_c:
            # cannot tell from geometry (e.g. a non-KITTI rig): trust the key name
            as_T_c_i = stored_is_T_c_i
            how = f"'{key}' taken as {named} (key name; geometry inconclusive)"
        elif looks_T_c_i != stored_is_T_c_i:
            raise DataError(
                path,
                f"key '{key}' says {named} but the matrix maps the camera optical axis the other way "
                f"(R[2,0]={E[2, 0]:.3f}, R[0,2]={E[0, 2]:.3f}); set dataset.extrinsic to 'as_stored' or "
                "'inverted' to override",
            )
        else:
            as_T_c_i = stored_is_T_c_i
            how = f"'{key}' is {named} (key name and geometry agree: camera z = IMU x)"
    T_c_i = E if as_T_c_i else inv_se3(E)
    return T_c_i, how


def apply_extrinsic_translation(T_c_i: np.ndarray, stored_t: np.ndarray,
                                rule: TranslationRule = "as_stored") -> tuple[np.ndarray, str]:
    """The extrinsic ``T_c_i`` with its translation read per ``rule`` from the stored matrix's column
    ``stored_t``: ``"as_stored"`` returns ``T_c_i`` unchanged; ``"camera_position_in_imu"`` takes ``stored_t`` as
    the camera's position in IMU axes, ``T_c_i = [R_c_i | -R_c_i stored_t]``. Returns the matrix and a
    description naming the reading and the camera's resulting position in the IMU frame."""
    if rule == "as_stored":
        out = np.array(T_c_i, dtype=float)
        how = "translation as stored"
    elif rule == "camera_position_in_imu":
        out = np.array(T_c_i, dtype=float)
        out[:3, 3] = -out[:3, :3] @ np.asarray(stored_t, dtype=float)
        how = "translation read as the camera's position in IMU axes (T_c_i = [R | -R t])"
    else:
        raise ValueError(f"unknown extrinsic translation rule {rule!r}")
    p_i_c = -out[:3, :3].T @ out[:3, 3]
    return out, f"{how}; camera at ({p_i_c[0]:.3f}, {p_i_c[1]:.3f}, {p_i_c[2]:.3f}) m in the IMU frame"


def load_ece276a(path: str | Path, extrinsic: ExtrinsicRule = "auto",
                 extrinsic_translation: TranslationRule = "camera_position_in_imu") -> VISequence:
    """The ECE 276A drive at ``path``. The defaults are the config's (``dataset.extrinsic`` 'auto',
    ``dataset.extrinsic_translation`` 'camera_position_in_imu': the reading every known file needs, so that a
    caller of the library gets the same rig as a config that sets neither key)."""
    path = Path(path)
    if path.is_dir():
        raise DataError(path, "is a folder, not an .npz file")
    if not path.is_file():
        raise DataError(path, "file not found")
    if path.stat().st_size == 0:
        raise DataError(path, "is empty, not an .npz file")
    try:
        npz = np.load(path, allow_pickle=False)
        if not isinstance(npz, np.lib.npyio.NpzFile):  # a renamed .npy (an array) or pickle
            raise DataError(path, "is not an .npz archive (a single array: a renamed .npy file?)")
        with npz:
            data = {k: npz[k] for k in npz.files}
    except _NPZ_ERRORS as exc:
        why = " ".join(str(exc).split())[:160] or type(exc).__name__
        raise DataError(path, f"not a readable .npz file (damaged, truncated or of another format: {why})") from None

    def need(*keys: str) -> str:
        for k in keys:
            if k in data:
                return k
        raise DataError(path, f"missing key {' or '.join(repr(k) for k in keys)} (has: {sorted(data)})")

    k_t = need("time_stamps", "t")
    stamps = _as_rows(path, k_t, data[k_t], 1, None)[:, 0]
    T = len(stamps)
    if T < 2:
        raise DataError(path, f"key '{k_t}' holds {T} stamps; need at least 2")
    if np.any(np.diff(stamps) <= 0):
        raise DataError(path, f"key '{k_t}' is not strictly increasing")
    k_v = need("linear_velocity")
    k_w = need(*ANGULAR_KEYS)
    v = _as_rows(path, k_v, data[k_v], 3, T)
    w = _as_rows(path, k_w, data[k_w], 3, T)
    k_f = need("features")
    F = _numbers(path, k_f, data[k_f])
    if F.ndim != 3 or F.shape[0] != 4 or F.shape[2] != T:
        raise DataError(path, f"key '{k_f}' has shape {F.shape}, expected (4, M, {T}) (T from '{k_t}')")
    k_K = need("K")
    K = _numbers(path, k_K, data[k_K])
    if K.shape != (3, 3):
        raise DataError(path, f"key 'K' has shape {K.shape}, expected (3, 3)")
    check_intrinsics(path, k_K, K)
    k_b = need("b", "baseline")
    b = _numbers(path, k_b, data[k_b])
    if b.size != 1 or not (np.isfinite(b.ravel()[0]) and float(b.ravel()[0]) > 0):
        raise DataError(path, f"key '{k_b}' must be one positive number (metres), got {b.ravel()[:3]}")
    k_e = need(*EXTRINSIC_KEYS)
    T_c_i, how = detect_extrinsic(path, k_e, data[k_e], extrinsic)
    T_c_i, how_t = apply_extrinsic_translation(T_c_i, _numbers(path, k_e, data[k_e])[:3, 3], extrinsic_translation)
    how = f"{how}; {how_t}"
    for name, arr in ((k_v, v), (k_w, w), (k_t, stamps)):
        if not np.all(np.isfinite(arr)):
            raise DataError(path, f"key '{name}' contains non-finite values")
    ids, z = features_to_observations(F)
    with np.errstate(invalid="ignore"):
        non_finite = int(np.sum(np.any(~np.isfinite(F), axis=0)))
    calib = StereoCalib.from_K(K, float(b.ravel()[0]))
    return VISequence(
        name=path.stem,
        stamps_s=stamps - stamps[0],
        linear_velocity_mps=v,
        angular_velocity_radps=w,
        obs_ids=ids,
        obs_z=z,
        num_landmarks=F.shape[1],
        calib=calib,
        T_c_i=T_c_i,
        T_w_i0=np.eye(4),
        info={
            "initial_pose": "identity (world = IMU frame of frame 0)",
            "kind": "ece276a",
            "file": str(path),
            "frames": T,
            "landmarks": int(F.shape[1]),
            "observations": int(sum(len(i) for i in ids)),
            "non_finite_features_ignored": non_finite,
            "keys": {"angular": k_w, "extrinsic": k_e},
            "extrinsic": how,
            "start_unix_s": float(stamps[0]),
        },
    )


def load_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI odometry poses, (N, 4, 4): :func:`app.core.trajectory_files.read_kitti_poses`."""
    return read_kitti_poses(path)


def cam0_to_imu_poses(T_c0_ck: np.ndarray, T_c_i: np.ndarray) -> np.ndarray:
    """KITTI cam0 poses (camera k in camera-0 frame) -> IMU poses in the IMU-0 world frame:
    ``T_w_ik = T_i_c T_c0_ck T_c_i`` with world = IMU frame of frame 0 (the estimators' gauge)."""
    T_i_c = inv_se3(T_c_i)
    return T_i_c[None] @ np.asarray(T_c0_ck) @ T_c_i[None]


def load_kitti_ground_truth(seq: VISequence, poses_path: str | Path) -> ViGroundTruth:
    """KITTI poses as the IMU ground truth of ``seq`` (frame k of the poses file = frame k of the sequence),
    in the sequence's world (IMU frame of frame 0)."""
    T_c0 = load_kitti_poses(poses_path)
    n = min(len(T_c0), seq.num_frames)
    return ViGroundTruth(stamps_s=seq.stamps_s[:n].copy(), T_w_i=cam0_to_imu_poses(T_c0[:n], seq.T_c_i),
                         info={"file": str(poses_path), "frames": int(n), "frames_in_file": int(len(T_c0))})

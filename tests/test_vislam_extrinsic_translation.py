"""``dataset.extrinsic_translation``: the stored extrinsic's translation read as T_c_i's translation ('as_stored') or
as the camera's position in IMU axes ('camera_position_in_imu', T_c_i = [R | -R t]). A generated rig with a known
camera position; on the real ECE 276A files the corrected reading puts the camera where the KITTI rig has it
(forward of, right of and above the IMU), and the next pixels in turns fit it better without ground truth
(docs/vislam_real_drives.md, sections 15.6 and 16)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from app.core.errors import ConfigError, DataError
from app.experiment import load_config
from app.vislam.data.ece276a import apply_extrinsic_translation, load_ece276a
from app.vislam.pipeline import load_ece276a_sequence, twist_from_interval_end
from factors.se3 import exp_se3, inv_se3
from factors.stereo import predict_next_observation
from conftest import data_root_path, require_data

REPO = Path(__file__).resolve().parents[1]
# a KITTI-like rotation T_c_i: IMU x (forward) -> camera z, IMU y (left) -> camera -x, IMU z (up) -> camera -y
R_C_I = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
# the generated rig's camera, in IMU axes [m]: 1.1 forward, 0.3 right, 0.7 up (the KITTI layout)
P_I_C = np.array([1.1, -0.3, 0.7])
# round-off of building and inverting a 4x4 rigid transform
EXACT = 1e-12
# the KITTI rig (calib_imu_to_velo + calib_velo_to_cam, 2011_09_30 / 2011_10_03): the left camera ~1.08 m forward,
# ~0.32 m right, ~0.72 m above the IMU; bounds well inside those figures and far from the as-stored reading's
# (-0.73, +1.14, -0.31) m
CAMERA_FORWARD_MIN_M = 0.9
CAMERA_UP_MIN_M = 0.5
# next-pixel prediction in turns (|w_z| > TURN_RADPS), corrected over stored median ratio: measured 0.365 on
# 2019/0027 (0.463 vs 1.269 px, twist at the interval's end); at most this ratio (a clear 2x)
TURN_RADPS = 0.1
PIXEL_RATIO_MAX = 0.5


def _write(path: Path, stored: np.ndarray, key: str = "cam_T_imu") -> Path:
    rng = np.random.default_rng(0)
    T, M = 5, 3
    np.savez(path, time_stamps=(1e9 + 0.1 * np.arange(T))[None], linear_velocity=rng.normal(size=(3, T)),
             rotational_velocity=rng.normal(size=(3, T)), features=rng.uniform(10, 500, (4, M, T)),
             K=np.array([[700, 0, 600], [0, 700, 180], [0, 0, 1.0]]), b=np.array(0.5), **{key: stored})
    return path


def _camera_in_imu(T_c_i: np.ndarray) -> np.ndarray:
    """The camera's origin in IMU axes: the translation of T_i_c."""
    return inv_se3(T_c_i)[:3, 3]


def _stored_as_position() -> np.ndarray:
    """The ECE 276A layout: the rotation of T_c_i next to the camera's position in IMU axes."""
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R_C_I, P_I_C
    return E


def test_camera_position_reading_recovers_the_stored_column(tmp_path):
    seq = load_ece276a(_write(tmp_path / "a.npz", _stored_as_position()), "auto", "camera_position_in_imu")
    assert np.abs(_camera_in_imu(seq.T_c_i) - P_I_C).max() < EXACT
    assert np.abs(seq.T_c_i[:3, :3] - R_C_I).max() < EXACT
    assert "camera's position in IMU axes" in seq.info["extrinsic"]
    # the same file as stored: the column is T_c_i's translation, the camera lands elsewhere (behind the IMU)
    stored = load_ece276a(tmp_path / "a.npz", "auto", "as_stored")
    assert np.abs(stored.T_c_i[:3, 3] - P_I_C).max() < EXACT
    assert _camera_in_imu(stored.T_c_i)[0] < 0 < _camera_in_imu(seq.T_c_i)[0]
    assert "translation as stored" in stored.info["extrinsic"]


def test_a_true_T_c_i_file_read_as_stored_gives_the_same_rig(tmp_path):
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R_C_I, -R_C_I @ P_I_C
    seq = load_ece276a(_write(tmp_path / "b.npz", E), "auto", "as_stored")
    assert np.abs(_camera_in_imu(seq.T_c_i) - P_I_C).max() < EXACT
    corrected = load_ece276a(_write(tmp_path / "c.npz", _stored_as_position()), "auto", "camera_position_in_imu")
    assert np.abs(seq.T_c_i - corrected.T_c_i).max() < EXACT


def test_an_imu_T_cam_file_already_stores_the_camera_position(tmp_path):
    """For a stored T_i_c the column IS the camera's position in IMU axes: both readings agree."""
    E = inv_se3(np.block([[R_C_I, (-R_C_I @ P_I_C)[:, None]], [np.zeros((1, 3)), np.ones((1, 1))]]))
    p = _write(tmp_path / "d.npz", E, key="imu_T_cam")
    a = load_ece276a(p, "auto", "as_stored").T_c_i
    b = load_ece276a(p, "auto", "camera_position_in_imu").T_c_i
    assert np.abs(a - b).max() < EXACT and np.abs(_camera_in_imu(a) - P_I_C).max() < EXACT


def test_bad_extrinsic_is_still_a_data_error(tmp_path):
    E = _stored_as_position()
    E[0, 3] = np.nan
    with pytest.raises(DataError, match="non-finite"):
        load_ece276a(_write(tmp_path / "e.npz", E), "auto", "camera_position_in_imu")


def test_unknown_rule():
    with pytest.raises(ValueError, match="unknown extrinsic translation rule"):
        apply_extrinsic_translation(np.eye(4), np.zeros(3), "backwards")


def test_the_key_is_validated_and_reaches_the_loader(tmp_path):
    cfg_path = REPO / "configs" / "vislam_ece276a_2019_0027.yaml"
    with pytest.raises(ConfigError, match="extrinsic_translation"):
        load_config(cfg_path, ["dataset.extrinsic_translation=camera_origin"])
    _write(tmp_path / "f.npz", _stored_as_position())
    for rule, want in (("as_stored", -R_C_I.T @ P_I_C), ("camera_position_in_imu", P_I_C)):
        cfg = load_config(cfg_path, [f"dataset.extrinsic_translation={rule}", "dataset.path=f.npz"])
        seq = load_ece276a_sequence(cfg.dataset, tmp_path)
        assert np.abs(_camera_in_imu(seq.T_c_i) - want).max() < EXACT, rule


def _real_files():
    root = data_root_path()
    files = sorted((root / "ece276a").glob("*/*.npz"))
    if not files:
        require_data(root / "ece276a" / "2019" / "0027.npz", "ECE 276A files")
    return files


def test_real_files_corrected_reading_matches_the_kitti_rig():
    files = _real_files()
    assert len(files) == 4
    for f in files:
        p = _camera_in_imu(load_ece276a(f, "auto", "camera_position_in_imu").T_c_i)
        assert p[0] > CAMERA_FORWARD_MIN_M and p[2] > CAMERA_UP_MIN_M and p[1] < 0, (f, p)  # IMU y = left
        q = _camera_in_imu(load_ece276a(f, "auto", "as_stored").T_c_i)
        assert not (q[0] > CAMERA_FORWARD_MIN_M or q[2] > CAMERA_UP_MIN_M or q[1] < 0), (f, q)


def _turn_median_px(seq) -> float:
    """GT-free: each track's frame-k stereo observation moved by the frame's twist (the track gate's prediction),
    |uL - predicted| over frames with |w_z| > TURN_RADPS (repeated frames and disparity < 1 px skipped)."""
    errs = []
    for k in range(seq.num_frames - 1):
        _, a, b = np.intersect1d(seq.obs_ids[k], seq.obs_ids[k + 1], return_indices=True)
        z0, z1 = seq.obs_z[k][a], seq.obs_z[k + 1][b]
        u = np.r_[seq.linear_velocity_mps[k], seq.angular_velocity_radps[k]]
        if not len(a) or np.array_equal(z0, z1) or abs(u[5]) <= TURN_RADPS:
            continue
        ok = z0[:, 0] - z0[:, 2] >= 1.0
        zh = predict_next_observation(seq.calib, seq.T_c_i, exp_se3((seq.stamps_s[k + 1] - seq.stamps_s[k]) * u),
                                      z0[ok])[0]
        errs.append(np.abs(z1[ok, 0] - zh[:, 0]))
    e = np.concatenate(errs)
    return float(np.median(e[np.isfinite(e)]))


def test_next_pixels_in_turns_fit_the_corrected_reading_better():
    path = require_data(data_root_path() / "ece276a" / "2019" / "0027.npz", "ECE 276A 2019/0027 file")
    stored = twist_from_interval_end(load_ece276a(path, "auto", "as_stored"))
    corrected = dataclasses.replace(stored, T_c_i=load_ece276a(path, "auto", "camera_position_in_imu").T_c_i)
    a, b = _turn_median_px(stored), _turn_median_px(corrected)
    assert b < PIXEL_RATIO_MAX * a, (a, b)

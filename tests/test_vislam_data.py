"""ECE 276A loader variants on small generated files, KITTI poses loader, real files if present."""
import numpy as np
import pytest
from pydantic import ValidationError

from app.vislam.data.ece276a import cam0_to_imu_poses, load_ece276a, load_kitti_ground_truth, load_kitti_poses
from app.vislam.data.simulator import CAM_T_IMU_STORED_ECE276A
from app.core.errors import DataError
from factors.se3 import exp_se3, inv_se3

def _write(path, T=6, M=3, angular="rotational_velocity", extrinsic="cam_T_imu", transpose=False, **over):
    rng = np.random.default_rng(0)
    F = rng.uniform(10, 500, (4, M, T))
    F[:, 1, 2] = -1
    d = {"time_stamps": (1e9 + 0.1 * np.arange(T))[None], "linear_velocity": rng.normal(size=(3, T)),
         angular: rng.normal(size=(3, T)), "features": F, "K": np.array([[700, 0, 600], [0, 700, 180], [0, 0, 1.0]]),
         "b": np.array(0.5)}
    d[extrinsic] = CAM_T_IMU_STORED_ECE276A if extrinsic == "cam_T_imu" else inv_se3(CAM_T_IMU_STORED_ECE276A)
    if transpose:
        d["linear_velocity"] = d["linear_velocity"].T
        d[angular] = d[angular].T
        d["time_stamps"] = d["time_stamps"].ravel()
    d.update(over)
    np.savez(path, **d)
    return path


@pytest.mark.parametrize("angular", ["rotational_velocity", "angular_velocity"])
@pytest.mark.parametrize("extrinsic", ["cam_T_imu", "imu_T_cam"])
@pytest.mark.parametrize("transpose", [False, True])
def test_variants_normalise_to_T_c_i(tmp_path, angular, extrinsic, transpose):
    # the stored matrix read as T_c_i itself ('as_stored'; the default reading moves the translation, see
    # tests/test_vislam_extrinsic_translation.py): the variants differ only in names, layout and direction
    seq = load_ece276a(_write(tmp_path / "a.npz", angular=angular, extrinsic=extrinsic, transpose=transpose),
                       "auto", "as_stored")
    assert np.allclose(seq.T_c_i, CAM_T_IMU_STORED_ECE276A)
    assert seq.linear_velocity_mps.shape == (6, 3) and seq.angular_velocity_radps.shape == (6, 3)
    assert seq.stamps_s[0] == 0.0
    assert list(seq.obs_ids[2]) == [0, 2]  # -1 = not seen
    assert seq.info["keys"]["angular"] == angular


def test_key_contradicting_geometry_is_refused_unless_overridden(tmp_path):
    p = _write(tmp_path / "b.npz", cam_T_imu=inv_se3(CAM_T_IMU_STORED_ECE276A))
    with pytest.raises(DataError, match="b.npz.*cam_T_imu"):
        load_ece276a(p)
    assert np.allclose(load_ece276a(p, extrinsic="inverted").T_c_i, CAM_T_IMU_STORED_ECE276A)


@pytest.mark.parametrize("over,key", [({"features": np.zeros((4, 3, 5))}, "features"),
                                      ({"linear_velocity": np.zeros((3, 4))}, "linear_velocity"),
                                      ({"K": np.eye(4)}, "K")])
def test_inconsistent_shapes(tmp_path, over, key):
    with pytest.raises(DataError, match=f"c.npz: key '{key}'"):
        load_ece276a(_write(tmp_path / "c.npz", **over))


def test_missing_key(tmp_path):
    p = tmp_path / "d.npz"
    np.savez(p, time_stamps=np.arange(3.0))
    with pytest.raises(DataError, match="d.npz: missing key 'linear_velocity'"):
        load_ece276a(p)


def test_kitti_poses_and_frame_conversion(tmp_path):
    T_c = np.array([exp_se3([0, 0, k, 0, 0.01 * k, 0]) for k in range(4)])
    p = tmp_path / "p.txt"
    p.write_text("\n".join(" ".join(f"{v:.9f}" for v in T[:3].ravel()) for T in T_c) + "\n")
    loaded = load_kitti_poses(p)
    assert np.allclose(loaded, T_c, atol=1e-8)
    T_w_i = cam0_to_imu_poses(loaded, CAM_T_IMU_STORED_ECE276A)
    assert np.allclose(T_w_i[0], np.eye(4), atol=1e-8)
    # camera forward (z) motion is IMU forward (x) motion
    assert (inv_se3(T_w_i[0]) @ T_w_i[1])[0, 3] > 0.9
    bad = tmp_path / "bad.txt"
    bad.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 2 3\n")
    with pytest.raises(DataError, match="bad.txt:2"):
        load_kitti_poses(bad)


def test_real_files_and_extrinsic_direction(shared_data):
    """With the file's direction, dead reckoning stays near KITTI GT; with the inverse it is far off."""
    DATA = shared_data
    REAL = DATA / "ece276a" / "2019" / "0027.npz"
    files = sorted((DATA / "ece276a").glob("*/*.npz"))
    assert len(files) == 4  # 2019/0020, 2019/0027, 2019/0042, 2020/0027
    for f in files:
        s = load_ece276a(f)
        assert s.info["keys"]["extrinsic"] == "cam_T_imu" and s.T_c_i[2, 0] > 0.99
    seq = load_ece276a(REAL)
    gt = load_kitti_ground_truth(seq, DATA / "kitti_odometry" / "poses" / "07.txt")
    T = np.eye(4)
    pos = [T[:3, 3]]
    for t in range(len(gt.T_w_i) - 1):
        tau = seq.stamps_s[t + 1] - seq.stamps_s[t]
        T = T @ exp_se3(tau * np.r_[seq.linear_velocity_mps[t], seq.angular_velocity_radps[t]])
        pos.append(T[:3, 3])
    pos = np.array(pos)
    right = np.linalg.norm(pos - gt.T_w_i[:, :3, 3], axis=1).max()
    wrong_gt = cam0_to_imu_poses(load_kitti_poses(DATA / "kitti_odometry" / "poses" / "07.txt")[:len(pos)],
                                 inv_se3(seq.T_c_i))
    wrong = np.linalg.norm(pos - wrong_gt[:, :3, 3], axis=1).max()
    DR_OK_M = 20.0  # measured 8.3 m max over the 700 m drive with the 2019 velocities
    assert right < DR_OK_M < wrong


# closed-form log/exp round trip of the interval twists over 60 frames (measured ~1e-6 m)
TWIST_ROUNDTRIP_M = 1e-5
# the instantaneous twist misses the within-interval change of velocity and yaw rate: over 6 s at
# 8 m/s it is centimetres off, far above the round-off
INSTANTANEOUS_MIN_ERROR_M = 1e-3


def _integrate_twists(seq):
    """Constant-twist integration of the measured body velocities from the initial pose."""
    T = [seq.T_w_i0]
    for k in range(seq.num_frames - 1):
        tau = seq.stamps_s[k + 1] - seq.stamps_s[k]
        T.append(T[-1] @ exp_se3(tau * np.r_[seq.linear_velocity_mps[k], seq.angular_velocity_radps[k]]))
    return np.array(T)


def test_simulator_velocity_sampling():
    from app.vislam.config import ViSimDatasetConfig
    from app.vislam.data.simulator import simulate

    base = dict(duration_s=6.0, num_landmarks=50, velocity_noise_mps=0.0, velocity_noise_radps=0.0,
                initial_pose="ground_truth")
    interval, gt = simulate(ViSimDatasetConfig(**base), 2)
    err = np.abs(_integrate_twists(interval)[:, :3, 3] - gt.T_w_i[:, :3, 3]).max()
    assert err < TWIST_ROUNDTRIP_M
    inst, gt = simulate(ViSimDatasetConfig(**base, velocity_sampling="instantaneous"), 2)
    err = np.abs(_integrate_twists(inst)[:, :3, 3] - gt.T_w_i[:, :3, 3]).max()
    assert err > INSTANTANEOUS_MIN_ERROR_M
    with pytest.raises(ValidationError):
        ViSimDatasetConfig(**base, velocity_sampling="bogus")


def test_simulator_tracks_are_contiguous_and_never_restart():
    """Each simulated landmark is observed in ONE contiguous run of frames, at most track_length_frames long
    (an earlier version restarted tracks lost within the first track_length_frames frames)."""
    from app.vislam.config import ViSimDatasetConfig
    from app.vislam.data.simulator import simulate

    p = ViSimDatasetConfig(duration_s=8.0, num_landmarks=600)
    seq, _ = simulate(p, 4)
    frames: dict[int, list[int]] = {}
    for k, ids in enumerate(seq.obs_ids):
        for i in ids.tolist():
            frames.setdefault(i, []).append(k)
    assert len(frames) > 100
    early = 0
    for i, ks in frames.items():
        assert ks == list(range(ks[0], ks[0] + len(ks))), (i, ks)  # no gap: never restarted
        assert len(ks) <= p.track_length_frames, (i, len(ks))
        early += ks[0] < p.track_length_frames and len(ks) < p.track_length_frames
    assert early > 0  # the case that used to restart (lost within the first frames) does occur here

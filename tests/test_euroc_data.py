"""EuRoC eqvio loader, EuRoC ground truth, static-start initialisation and frame conventions."""
from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from app.core.errors import DataError
from app.vislam.data.euroc import load_eqvio, load_euroc_ground_truth
from app.vislam.vio_init import static_start_init
from app.vislam.vio_pipeline import match_ground_truth
from app.vislam.data.sequence import integrate_interval as integrate
from app.vislam.vio_smoothers import new_pim, preintegration_params
from conftest import data_root_path, require_data

GT_REL = "euroc_mav/V1_01_easy/groundtruth_20hz.csv"
# 1 s of IMU integration from the ground-truth state (ground-truth biases, while moving): position within this
# of the ground truth [m]: measured 0.028 m at 8 s and 0.029 m at 15 s (0.043 m at 25 s), rotation 0.16 and 0.22 deg;
# the ground truth's own velocity error (~cm/s) integrates to cm, so the bound is twice the measured value
IMU_1S_POSITION_TOL_M = 0.06
IMU_1S_ROTATION_TOL_DEG = 0.5
# static start vs ground truth: tilt error from the horizontal accel bias |b_a|/g ~ 0.008 rad (measured 0.57 deg)
STATIC_TILT_TOL_DEG = 1.0
# gyro bias from the still seconds vs the ground-truth gyro bias (SOURCE.md: (-0.0020, 0.0209, 0.0781) vs
# (-0.0022, 0.0215, 0.0770))
STATIC_GYRO_BIAS_TOL_RADPS = 2e-3


@pytest.fixture(scope="module")
def eqvio_path() -> Path:
    return Path(gtsam.findExampleDataFile("eqvio_processed_30s.csv"))


@pytest.fixture(scope="module")
def seq(eqvio_path):
    return load_eqvio(eqvio_path)


@pytest.fixture(scope="module")
def gt():
    return load_euroc_ground_truth(require_data(data_root_path() / GT_REL, "EuRoC V1_01 ground truth"))


def _rows(path: Path) -> list[str]:
    return path.read_text().splitlines()


def test_loader_values_from_the_file(seq, eqvio_path):
    # the first vision row of the file and its meta intrinsics, parsed here by hand (csv split)
    rows = [r.split(",") for r in _rows(eqvio_path)]
    head = rows[0]
    meta = {r[head.index("key")]: float(r[head.index("value")]) for r in rows if r[0] == "meta" and
            r[head.index("key")].startswith("camera_")}
    first = next(r for r in rows if r[0] == "vision_feature")
    u = float(first[head.index("u_norm")]) * meta["camera_fx"] + meta["camera_cx"]
    v = float(first[head.index("v_norm")]) * meta["camera_fy"] + meta["camera_cy"]
    assert seq.num_frames == 601 and len(seq.raw_imu.stamps_s) == 6001
    assert seq.track_ids[0][0] == int(first[head.index("landmark_id")])
    np.testing.assert_allclose(seq.uv_px[0][0], [u, v], rtol=0, atol=1e-9)
    assert all(np.all(np.diff(ids) > 0) for ids in seq.track_ids)
    # T_ci = EuRoC body_T_cam0 (SOURCE.md): ~90 deg about z, translation (-0.0216, -0.0647, 0.0098) m
    np.testing.assert_allclose(seq.T_i_c[:3, 3], [-0.0216401454975, -0.064676986768, 0.00981073058949], atol=1e-12)
    assert seq.T_i_c[1, 0] > 0.99 and seq.T_i_c[0, 1] < -0.99


def test_frames_carry_the_imu_of_their_interval(seq):
    frames = list(seq.truncated(4))
    assert frames[0].imu is None
    f = frames[2]
    assert f.imu.stamps_s[0] <= seq.stamps_s[1] + 1e-6 and f.imu.stamps_s[-1] >= seq.stamps_s[2] - 1e-6
    assert len(f.imu.stamps_s) == 11  # 200 Hz over 50 ms, both ends


def _write(tmp_path: Path, lines: list[str]) -> Path:
    p = tmp_path / "bad.csv"
    p.write_text("\n".join(lines) + "\n")
    return p


def test_missing_meta_key_is_one_line_error(eqvio_path, tmp_path):
    lines = [r for r in _rows(eqvio_path)[:400] if ",camera_fy," not in r]
    with pytest.raises(DataError, match="meta key 'camera_fy' missing"):
        load_eqvio(_write(tmp_path, lines))


def test_bad_number_names_file_line_and_column(eqvio_path, tmp_path):
    lines = _rows(eqvio_path)[:400]
    i = next(i for i, r in enumerate(lines) if r.startswith("imu,"))
    f = lines[i].split(",")
    f[6] = "1..5"  # gx
    lines[i] = ",".join(f)
    with pytest.raises(DataError, match=rf"bad.csv:{i + 1}: column gx: '1..5' is not a number"):
        load_eqvio(_write(tmp_path, lines))


def test_unknown_row_type_and_duplicate_track(eqvio_path, tmp_path):
    lines = _rows(eqvio_path)[:400]
    with pytest.raises(DataError, match=r"bad.csv:2: row_type 'metaa'"):
        load_eqvio(_write(tmp_path, [lines[0], "metaa" + lines[1][4:]] + lines[2:]))
    j = next(i for i, r in enumerate(lines) if r.startswith("vision_feature,"))
    with pytest.raises(DataError, match="landmark_id 1 twice"):
        load_eqvio(_write(tmp_path, lines[:j + 1] + [lines[j]] + lines[j + 1:]))


def test_ground_truth_loader_and_matching(gt, seq):
    assert len(gt.stamps_s) == 2895
    j = match_ground_truth(seq.stamps_s, gt)
    assert np.all(j >= 0)  # every frame has a 20 Hz row
    assert np.max(np.abs(gt.stamps_s[j] - seq.stamps_s)) < 1e-6
    np.testing.assert_allclose(gt.gyro_bias_radps[0], [-0.00224703, 0.0215352, 0.0770299])
    R = gt.T_w_i[0, :3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-5)


def test_bad_ground_truth_row(tmp_path):
    p = tmp_path / "gt.csv"
    p.write_text("#time(ns),px\n1403715273262142976,0.8,2.1,0.9,1,0,0,0,0,0,0,0,0,0,0,0,0\n1403715273312143104,x\n")
    with pytest.raises(DataError, match=r"gt.csv:3: 2 fields"):
        load_euroc_ground_truth(p)


def test_static_start_matches_ground_truth_tilt_and_gyro_bias(seq, gt):
    init = static_start_init(seq, 4.0, 9.81)
    up_est = init.T_w_i0[:3, :3].T @ [0.0, 0.0, 1.0]
    up_gt = gt.T_w_i[0, :3, :3].T @ [0.0, 0.0, 1.0]
    assert np.degrees(np.arccos(np.clip(up_est @ up_gt, -1, 1))) < STATIC_TILT_TOL_DEG
    np.testing.assert_allclose(init.gyro_bias_radps, gt.gyro_bias_radps[0], atol=STATIC_GYRO_BIAS_TOL_RADPS)
    np.testing.assert_allclose(init.T_w_i0[:3, 3], 0.0)
    # yaw 0: the body x axis projected on the horizontal plane is world x
    x_w = init.T_w_i0[:3, 0]
    assert abs(np.arctan2(x_w[1], x_w[0])) < 1e-9


def test_static_start_needs_samples(seq):
    with pytest.raises(DataError, match="static-start window"):
        static_start_init(seq, 0.01, 9.81)


@pytest.mark.parametrize("t0_s", [8.0, 15.0])
def test_imu_integration_from_ground_truth_stays_near_ground_truth(seq, gt, t0_s):
    """Frame conventions: IMU frame of the samples = ground truth's body frame, world z up, gravity 9.81, specific
    force sign. Integrating 1 s of real IMU from the ground-truth state (pose, velocity, biases) lands near the
    ground truth 1 s later."""
    from app.vislam.config import VislamNoiseConfig

    k0 = int(round(t0_s * 20))
    j = match_ground_truth(seq.stamps_s, gt)
    pim = new_pim(preintegration_params(VislamNoiseConfig(), 9.81, combined=False),
                  gtsam.imuBias.ConstantBias(gt.accel_bias_mps2[j[k0]], gt.gyro_bias_radps[j[k0]]))
    frames = list(seq.window(seq.stamps_s[k0], seq.stamps_s[k0 + 20]))
    for f in frames[1:]:
        integrate(pim, f.imu, f.stamp_s)
    nav0 = gtsam.NavState(gtsam.Pose3(gt.T_w_i[j[k0]]), gt.v_w_mps[j[k0]])
    T1 = pim.predict(nav0, pim.biasHat()).pose().matrix()
    T_gt = gt.T_w_i[j[k0 + 20]]
    assert np.linalg.norm(T1[:3, 3] - T_gt[:3, 3]) < IMU_1S_POSITION_TOL_M
    dR = T1[:3, :3].T @ T_gt[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < IMU_1S_ROTATION_TOL_DEG
    # control: the same integration with the gravity sign flipped is metres off
    nav_wrong = gtsam.NavState(gtsam.Pose3(gt.T_w_i[j[k0]]), gt.v_w_mps[j[k0]])
    pim_wrong = new_pim(preintegration_params(VislamNoiseConfig(), -9.81, combined=False), pim.biasHat())
    for f in frames[1:]:
        integrate(pim_wrong, f.imu, f.stamp_s)
    assert np.linalg.norm(pim_wrong.predict(nav_wrong, pim.biasHat()).position() - T_gt[:3, 3]) > 1.0

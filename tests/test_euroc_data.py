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
from app.vislam.config import VislamNoiseConfig
from app.vislam.data.sequence import ImuSamples, imu_window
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


def test_imu_window_interpolates_at_stamps_between_samples():
    """Samples at 0, 5, 10 ms; the window of a frame from 2 to 8 ms is (2, 5, 8) ms with the readings
    interpolated at 2 and 8 ms; stamps on samples take them unchanged."""
    st = np.array([0.0, 0.005, 0.010])
    gyro = np.array([[0.0, 0, 0], [1.0, 0, 0], [3.0, 0, 0]])
    acc = np.array([[0.0, 0, 9], [0.0, 1, 9], [0.0, 3, 9]])
    imu = ImuSamples(st, acc, gyro)
    w = imu_window(imu, 0.002, 0.008)
    np.testing.assert_allclose(w.stamps_s, [0.002, 0.005, 0.008], rtol=0, atol=1e-15)
    np.testing.assert_allclose(w.gyro_radps[:, 0], [0.4, 1.0, 2.2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(w.accel_mps2[:, 1], [0.4, 1.0, 2.2], rtol=0, atol=1e-12)
    on = imu_window(imu, 0.0, 0.005)
    np.testing.assert_array_equal(on.stamps_s, st[:2])
    np.testing.assert_array_equal(on.gyro_radps, gyro[:2])


# camera stamps moved off the IMU sample times (EuRoC's coincide): between two samples
STAMP_SHIFT_S = 0.0023
SHIFT_FRAMES = 60  # 3 s
DT_TOL_S = 1e-9  # sum of the frames' preintegrated times vs the span: rounding of 60 sums
# one preintegration over the whole span vs frame by frame (composed): the same piecewise-linear readings,
# split at different points (a held reading is rotated by the attitude at the start of its interval),
# measured 2.5e-4 m/s of the 48 m/s free-fall velocity over 3 s; losing 2.3 ms per frame costs ~1 m/s
SPLIT_VEL_TOL_MPS = 1e-3
SPLIT_ROT_TOL_RAD = 1e-6


def test_shifted_stamps_integrate_the_whole_span(seq):
    """With every camera stamp 2.3 ms after an IMU sample, each frame's window starts at the previous stamp
    (interpolated sample), so the frames' preintegrated times add up to the span and their composition equals
    one preintegration of the whole span. The former window (first sample at/after the previous stamp) lost
    2.3 ms per frame: 0.14 s over 3 s."""
    import dataclasses

    short = seq.truncated(SHIFT_FRAMES)
    shifted = dataclasses.replace(short, stamps_s=short.stamps_s + STAMP_SHIFT_S, raw_imu=seq.raw_imu)
    prm = preintegration_params(VislamNoiseConfig(), 9.81, combined=False)
    bias = gtsam.imuBias.ConstantBias()
    nav = gtsam.NavState()
    total = 0.0
    for f in shifted:
        if f.imu is None:
            continue
        assert abs(f.imu.stamps_s[0] - shifted.stamps_s[f.k - 1]) < DT_TOL_S
        assert abs(f.imu.stamps_s[-1] - f.stamp_s) < DT_TOL_S
        pim = new_pim(prm, bias)
        integrate(pim, f.imu, f.stamp_s)
        total += pim.deltaTij()
        nav = pim.predict(nav, bias)
    span = shifted.stamps_s[-1] - shifted.stamps_s[0]
    assert abs(total - span) < DT_TOL_S
    whole = new_pim(prm, bias)
    integrate(whole, imu_window(seq.raw_imu, shifted.stamps_s[0], shifted.stamps_s[-1]), shifted.stamps_s[-1])
    one = whole.predict(gtsam.NavState(), bias)
    assert abs(whole.deltaTij() - span) < DT_TOL_S
    assert np.linalg.norm(one.velocity() - nav.velocity()) < SPLIT_VEL_TOL_MPS
    assert np.linalg.norm(gtsam.Rot3.Logmap(one.attitude().between(nav.attitude()))) < SPLIT_ROT_TOL_RAD


def test_unshifted_windows_are_raw_samples(seq):
    """EuRoC's camera stamps are IMU sample times: every window is the raw samples from the previous stamp's
    through this stamp's, unchanged (so the results on the file are those before the interpolation)."""
    st = seq.raw_imu.stamps_s
    for f in seq.truncated(40):
        if f.imu is None:
            continue
        i0, i1 = np.searchsorted(st, [seq.stamps_s[f.k - 1], f.stamp_s])
        np.testing.assert_array_equal(f.imu.stamps_s, st[i0:i1 + 1])
        np.testing.assert_array_equal(f.imu.accel_mps2, seq.raw_imu.accel_mps2[i0:i1 + 1])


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

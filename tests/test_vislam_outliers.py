"""The per-frame track gate (app/vislam/outliers.py): its prediction Jacobians, known injected outliers rejected on a
synthetic frame pair, and the control: repeated-pixel frames (the ECE 276A files' artefact) bias the smoothers and
the filter without the gate and not with it."""
import dataclasses

import numpy as np
import pytest

from app.vislam.config import ViSimDatasetConfig, VislamEkfConfig, VislamGtsamConfig, VislamNoiseConfig, VislamTracksConfig
from app.vislam.data.simulator import simulate
from app.vislam.ekf import ViSlamEkf
from app.vislam.outliers import TrackGate, consecutive_frame_d2, motion_covariance
from app.vislam.pipeline import ground_truth_in_estimate_world
from app.vislam.smoothers import ViIsam2
from app.core.trajectory_metrics import ate
from factors.se3 import exp_se3
from factors.stereo import StereoCalib, predict_next_observation, project

KITTI = StereoCalib(707.0912, 707.0912, 601.8873, 183.1104, 0.5372)
# camera z forward = IMU x, camera x right = IMU -y, camera y down = IMU -z (the ECE 276A files' extrinsic)
T_C_I = np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08], [1.0, 0.0, 0.0, -0.27], [0.0, 0.0, 0.0, 1.0]])
# central differences of a smooth map at pixel / metre scale: truncation ~h^2 * third derivative
JAC_STEP = 1e-6
JAC_RTOL = 1e-5
JAC_ATOL = 1e-6  # px per unit (pixel Jacobians are O(1..1e3))


IMAGE_PX = (1241, 376)  # KITTI image width, height


def _scene(rng, n=200):
    """Points 4..60 m ahead of the camera of frame k-1 (camera frame) inside the image of both frames, their
    stereo pixels in frame k-1, and a motion."""
    E = exp_se3(np.r_[0.8, 0.02, -0.01, 0.004, -0.003, 0.02])  # 0.8 m forward, a small turn
    T_c1_c0 = T_C_I @ np.linalg.inv(E) @ np.linalg.inv(T_C_I)
    p_c = np.c_[rng.uniform(-15, 15, 5 * n), rng.uniform(-2, 3, 5 * n), rng.uniform(4, 60, 5 * n)]
    z0, _ = project(KITTI.K_s, np.eye(4), p_c)
    z1, _ = project(KITTI.K_s, T_c1_c0, p_c)
    inside = np.ones(len(p_c), bool)
    for z in (z0, z1):
        inside &= (z[:, 0] >= 0) & (z[:, 0] < IMAGE_PX[0]) & (z[:, 2] >= 0) & (z[:, 1] >= 0) & (z[:, 1] < IMAGE_PX[1])
    keep = np.nonzero(inside)[0][:n]
    return p_c[keep], z0[keep], E


def test_prediction_jacobians_match_central_differences():
    rng = np.random.default_rng(0)
    _, z0, E = _scene(rng, 20)
    z0 = z0 + rng.normal(0, 0.5, z0.shape)  # a perturbed state: not the exact projection
    z0[:, 3] = z0[:, 1]
    E = E @ exp_se3(rng.normal(0, 0.02, 6))
    z1, J_z0, J_d = predict_next_observation(KITTI, T_C_I, E, z0)
    num_z0 = np.zeros_like(J_z0)
    for a in range(4):
        dz = np.zeros(4)
        dz[a] = JAC_STEP
        zp = predict_next_observation(KITTI, T_C_I, E, z0 + dz)[0]
        zm = predict_next_observation(KITTI, T_C_I, E, z0 - dz)[0]
        num_z0[:, :, a] = (zp - zm) / (2 * JAC_STEP)
    num_d = np.zeros_like(J_d)
    for a in range(6):
        d = np.zeros(6)
        d[a] = JAC_STEP
        zp = predict_next_observation(KITTI, T_C_I, E @ exp_se3(d), z0)[0]
        zm = predict_next_observation(KITTI, T_C_I, E @ exp_se3(-d), z0)[0]
        num_d[:, :, a] = (zp - zm) / (2 * JAC_STEP)
    np.testing.assert_allclose(J_z0, num_z0, rtol=JAC_RTOL, atol=JAC_ATOL * 1e3)
    np.testing.assert_allclose(J_d, num_d, rtol=JAC_RTOL, atol=JAC_ATOL * 1e3)
    # control: a wrong sign of the motion perturbation would fail
    assert not np.allclose(-J_d, num_d, rtol=JAC_RTOL, atol=JAC_ATOL * 1e3)


def test_prediction_without_noise_reproduces_the_next_frame():
    rng = np.random.default_rng(1)
    p_c, z0, E = _scene(rng)
    T_c1_c0 = T_C_I @ np.linalg.inv(E) @ np.linalg.inv(T_C_I)
    z1_true, _ = project(KITTI.K_s, T_c1_c0, p_c)
    z1, _, _ = predict_next_observation(KITTI, T_C_I, E, z0)
    ok = np.isfinite(z1_true[:, 0])
    # exact model: only round-off (pixel coordinates ~1e3, depth from a disparity ~6..95 px)
    np.testing.assert_allclose(z1[ok], z1_true[ok], atol=1e-8)


# synthetic frame pair: 1 px pixel noise on both frames, the motion measured with the velocity sigmas below;
# outliers: the previous frame's pixels repeated (a re-seeded track) and random matches on the same row
SIGMA_PX = 1.0
NOISE = VislamNoiseConfig(sigma_px=SIGMA_PX, motion_sigma_v_mps=0.5, motion_sigma_w_radps=0.05)
TAU_S = 0.1
# chi2(4, 0.999): 0.1 % of inliers rejected in expectation; 200 inliers x 20 trials -> ~4; allow 0.5 %
MAX_INLIER_REJECTION = 0.005
REPEAT_MIN_FLOW_PX = 40.0
# measured: 3 of 400 missed (repeated pixels of 40-60 px flow whose error lies along the motion-noise direction)
MAX_OUTLIER_MISSED = 0.02


def test_gate_rejects_injected_outliers_and_keeps_inliers():
    rng = np.random.default_rng(2)
    rejected_in, n_in, missed, n_bad = 0, 0, 0, 0
    for trial in range(20):
        p_c, z0, E_true = _scene(rng)
        T_c1_c0 = T_C_I @ np.linalg.inv(E_true) @ np.linalg.inv(T_C_I)
        z1, _ = project(KITTI.K_s, T_c1_c0, p_c)
        ok = np.isfinite(z1[:, 0]) & (z1[:, 0] - z1[:, 2] > 0)
        z0, z1 = z0[ok], z1[ok]
        z0n = z0 + rng.normal(0, SIGMA_PX, z0.shape)
        z1n = z1 + rng.normal(0, SIGMA_PX, z1.shape)
        # the measured motion: true motion with the configured per-step noise
        W = motion_covariance(TAU_S, NOISE)
        E_meas = E_true @ exp_se3(rng.multivariate_normal(np.zeros(6), W))
        # outliers where the error is detectable: a repeated pixel on a point whose image moved > 40 px (a far
        # point barely moves, and with 5 cm + 5 mrad of motion noise per step a 30 px flow at 12 m scores only
        # d2 ~ 8-28), a wrong match 30-80 px along the row
        flow = np.linalg.norm(z1[:, :3] - z0[:, :3], axis=1)
        moving = np.nonzero(flow > REPEAT_MIN_FLOW_PX)[0]
        nr = min(10, len(moving))
        bad = np.r_[rng.choice(moving, nr, replace=False),
                    rng.choice(np.nonzero(flow <= REPEAT_MIN_FLOW_PX)[0], 10, replace=False)]
        z1n[bad[:nr]] = z0n[bad[:nr]]                          # repeated previous pixels
        z1n[bad[nr:], 0] += rng.choice([-1, 1], 10) * rng.uniform(30, 80, 10)  # wrong match along the row
        z1n[bad[nr:], 2] = z1n[bad[nr:], 0] - rng.uniform(2, 40, 10)
        n_bad += len(bad)
        d2 = consecutive_frame_d2(KITTI, T_C_I, E_meas, W, SIGMA_PX, z0n, z1n)
        gate = d2 >= 18.4668  # chi2.ppf(0.999, 4)
        inl = np.ones(len(z1n), bool)
        inl[bad] = False
        rejected_in += int(gate[inl].sum())
        n_in += int(inl.sum())
        missed += int((~gate[bad]).sum())
    assert n_bad >= 300 and missed / n_bad < MAX_OUTLIER_MISSED
    assert rejected_in / n_in < MAX_INLIER_REJECTION


# inliers whose two row errors are ONE number (vR = vL + 0.3 px noise, as on the ECE 276A files): the mean
# chi-square over this many of them is within a few percent of its degrees of freedom
ROW_TRIALS = 20
CHI2_MEAN_REL_TOL = 0.15


def test_gate_dimension_follows_the_stereo_rows():
    """'left' gates the 3 numbers (uL, vL, uR): chi2(3) threshold and, on inliers whose vL and vR share one
    error, a mean d2 of 3; 'both' the 4 numbers with chi2(4)."""
    from scipy.stats import chi2
    rng = np.random.default_rng(7)
    d2_left = []
    for _ in range(ROW_TRIALS):
        p_c, z0, E_true = _scene(rng)
        T_c1_c0 = T_C_I @ np.linalg.inv(E_true) @ np.linalg.inv(T_C_I)
        z1, _ = project(KITTI.K_s, T_c1_c0, p_c)
        ok = np.isfinite(z1[:, 0]) & (z1[:, 0] - z1[:, 2] > 0)
        z0, z1 = z0[ok], z1[ok]
        z0n, z1n = (z + rng.normal(0, SIGMA_PX, z.shape) for z in (z0, z1))
        z0n[:, 3], z1n[:, 3] = (zn[:, 1] + rng.normal(0, 0.3, len(zn)) for zn in (z0n, z1n))
        W = motion_covariance(TAU_S, NOISE)
        E_meas = E_true @ exp_se3(rng.multivariate_normal(np.zeros(6), W))
        d2_left.append(consecutive_frame_d2(KITTI, T_C_I, E_meas, W, SIGMA_PX, z0n, z1n, "left"))
    d2_left = np.concatenate(d2_left)
    assert abs(d2_left.mean() / 3.0 - 1.0) < CHI2_MEAN_REL_TOL, d2_left.mean()
    seq, _ = simulate(ViSimDatasetConfig(duration_s=1.0, num_landmarks=50, outlier_prob=0.0), 1)
    cfg = VislamTracksConfig(frame_gate=True)
    for row, dof in (("left", 3), ("mean", 3), ("both", 4)):
        noise = VislamNoiseConfig(sigma_px=SIGMA_PX, stereo_row=row)
        assert TrackGate(seq, noise, cfg).threshold == pytest.approx(chi2.ppf(cfg.frame_gate_probability, dof))


def test_track_gate_splits_a_rejected_track_and_folds_its_landmarks():
    seq, _ = simulate(ViSimDatasetConfig(duration_s=2.0, num_landmarks=200, outlier_prob=0.0), 1)
    frames = list(seq)
    gate = TrackGate(seq, VislamNoiseConfig(sigma_px=1.0, motion_sigma_v_mps=0.3, motion_sigma_w_radps=0.01),
                     VislamTracksConfig(frame_gate=True))
    j = None
    for f in frames:
        ids, z = f.obs_ids, f.obs_z.copy()
        if f.k == 5:
            j = int(ids[0])
            z[0, [0, 2]] += 40.0  # one wrong match on the row
        out, zo = gate.frame(f.k, f.stamp_s, f.twist, ids, z)
        if f.k == 5:
            assert out[0] >= seq.num_landmarks and gate.original_id(int(out[0])) == j
            split_id = int(out[0])
        if f.k == 6 and j in ids.tolist():
            # the next true observation disagrees with the outlier that started the new track: split again
            assert out[ids.tolist().index(j)] not in (j, split_id)
    assert gate.stats["frame_gate_rejected"] >= 2
    assert gate.next_id <= gate.capacity
    lms, _ = gate.fold_landmarks({j: np.zeros(3), split_id: np.ones(3)}, {})
    assert list(lms) == [j]


def _with_repeated_frames(seq, every: int):
    """Every ``every``-th frame repeats the previous frame's pixels of the tracks seen in both (the ECE 276A
    artefact: 91 of 1100 frames of 2020/0027): the car moved, the features did not."""
    z_out = list(seq.obs_z)
    for k in range(every, seq.num_frames, every):
        prev = dict(zip(seq.obs_ids[k - 1].tolist(), seq.obs_z[k - 1]))
        z = seq.obs_z[k].copy()
        for i, j in enumerate(seq.obs_ids[k].tolist()):
            if j in prev:
                z[i] = prev[j]
        z_out[k] = z
    return dataclasses.replace(seq, obs_z=z_out)


# measured (seed 1, 8 s, a frame repeated every 8th; ATE m): iSAM2 clean 0.110, repeated frames without the gate
# 0.351, with it 0.151; the gate on the clean sequence changes nothing (0.110). The EKF: clean 0.048, repeated
# 0.058 without the gate (its own innovation gate already drops most repeated pixels), 0.112 WITH it: here the
# track after a repeat is still the same scene point, so splitting only loses information (on the real files it
# is another point: docs/vislam_real_drives.md) -- pinned below.
REPEAT_EVERY = 8
BIAS_RATIO = 2.0         # the repeated frames must at least double iSAM2's ATE without the gate (2.3x)
GATED_VS_CLEAN = 1.6     # with the gate, within 1.6x of the clean sequence's ATE (1.37x)
CLEAN_REL_CHANGE = 0.05  # the gate on a clean sequence rejects only its chi2 tail (1 of ~3000): ATE within 5 %


def _repeat_case():
    seq, gt = simulate(ViSimDatasetConfig(duration_s=8.0, num_landmarks=400, max_features_per_frame=60,
                                          velocity_noise_mps=0.3, velocity_noise_radps=0.01, outlier_prob=0.0), 1)
    noise = VislamNoiseConfig(sigma_px=1.0, motion_sigma_v_mps=0.3, motion_sigma_w_radps=0.01)
    T_gt = ground_truth_in_estimate_world(seq, gt)[0]

    def run(which, s, gate_on):
        tracks = VislamTracksConfig(frame_gate=gate_on)
        if which == "isam2":
            est = ViIsam2("isam2", noise, VislamGtsamConfig(), None, False, tracks)
        else:
            est = ViSlamEkf("ekf", noise, VislamEkfConfig(), None, tracks)
        r = est.run(s)
        return ate(r.stamps_s, r.poses, gt.stamps_s, T_gt)["rmse_m"], r

    return seq, _with_repeated_frames(seq, REPEAT_EVERY), run


@pytest.mark.slow
def test_gate_removes_the_bias_of_repeated_frames():
    seq, rep, run = _repeat_case()
    clean, _ = run("isam2", seq, False)
    clean_gated, r_clean = run("isam2", seq, True)
    off, _ = run("isam2", rep, False)
    on, r_on = run("isam2", rep, True)
    assert r_clean.extra["frame_gate_rejected"] < MAX_INLIER_REJECTION * r_clean.extra["frame_gate_checked"]
    assert abs(clean_gated - clean) < CLEAN_REL_CHANGE * clean
    assert r_on.extra["frame_gate_rejected"] > 0
    assert off > BIAS_RATIO * on
    assert on < GATED_VS_CLEAN * clean


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="measured: EKF ATE 0.112 m with the gate vs 0.058 m without it on simulated "
                   "repeated frames (the track continues on the same point there; splitting loses information)")
def test_gate_does_not_hurt_the_ekf_on_simulated_repeats():
    _, rep, run = _repeat_case()
    off, _ = run("ekf", rep, False)
    on, _ = run("ekf", rep, True)
    assert on <= off


# ---- real data: 2020/0027 (KITTI 07), the first frames, the shipped config --------------------------------
REAL_CONFIG = "vislam_ece276a_0027.yaml"
REAL_FRAMES = 300  # 31 s; ~35 s for the four runs on this machine (load 5)
# measured on these 300 frames with the shipped config (extrinsic translation = the camera's position in IMU axes,
# twist sample end; docs/vislam_real_drives.md section 16): DR 1.269, EKF 1.268, iSAM2 1.387 m; iSAM2 without the
# gate 2.646 m (1.91x). Translation as stored, twist start: DR 2.116, EKF 1.542, iSAM2 1.184, ungated 2.344 m
UNGATED_RATIO = 1.5


def _real_slice_ate(shared_data, name, over=()):
    from pathlib import Path

    from app.experiment import load_config
    from app.vislam.pipeline import load_vislam_dataset, make_estimator
    from conftest import require_data

    root = Path(__file__).resolve().parents[1]
    require_data(shared_data / "ece276a/2020/0027.npz", "ECE 276A 2020/0027")
    require_data(shared_data / "kitti_odometry/poses/07.txt", "KITTI odometry poses 07")
    cfg = load_config(root / "configs" / REAL_CONFIG, [f"dataset.max_frames={REAL_FRAMES}", *over])
    data = load_vislam_dataset(cfg, shared_data)
    T_gt = ground_truth_in_estimate_world(data.sequence, data.ground_truth)[0]
    r = make_estimator(name, cfg).run(data.sequence)
    n = len(T_gt)
    return ate(r.stamps_s[:n], r.poses[:n], data.ground_truth.stamps_s, T_gt)["rmse_m"]


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="measured on the first 300 frames with the shipped config (camera-position "
                   "extrinsic reading, twist end; docs/vislam_real_drives.md section 16): iSAM2 1.387 m above the EKF's "
                   "1.268 (DR 1.269); with the translation as stored and twist start 1.184 <= 1.542 <= 2.116")
def test_real_slice_smoother_beats_filter(shared_data):
    dr, ekf, isam2 = (_real_slice_ate(shared_data, n) for n in ("dead_reckoning", "ekf_vislam", "isam2"))
    assert isam2 <= ekf <= dr, (isam2, ekf, dr)


@pytest.mark.slow
def test_real_slice_the_gate_is_what_makes_the_smoother(shared_data):
    isam2 = _real_slice_ate(shared_data, "isam2")
    isam2_ungated = _real_slice_ate(shared_data, "isam2", ["tracks.frame_gate=false"])
    assert isam2_ungated > UNGATED_RATIO * isam2, (isam2_ungated, isam2)

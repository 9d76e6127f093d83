"""The non-holonomic constraint (noise.nonholonomic_sigma_mps, factors/vehicle_motion.py): the per-axis fusion against
the information form, null = the measured sequence and the old motion noise bit for bit, a simulated drive where
the constraint removes lateral / vertical velocity noise from dead reckoning and a control where the vehicle really
slides sideways (the constraint's bias), and the key reaching the filter, the graphs and their track gate alike."""
import dataclasses

import numpy as np
import pytest

from app.core.errors import ConfigError
from app.core.estimator import run_estimator
from app.experiment import validate_raw
from app.vislam.config import ViSimDatasetConfig, VislamEkfConfig, VislamGtsamConfig, VislamNoiseConfig, VislamTracksConfig
from app.vislam.data.simulator import simulate
from app.vislam.ekf import DeadReckoning, ViSlamEkf, VisualMapping
from app.vislam.outliers import motion_covariance, motion_step_sigmas, nonholonomic_sequence
from app.vislam.pipeline import ground_truth_in_estimate_world
from app.vislam.smoothers import ViBatch, ViFixedLag, ViIsam2, _between_noise
from factors.vehicle_motion import nonholonomic_velocity

# velocity noise of the measured input [m/s] (the 2020 ECE 276A file's, docs/vislam_real_drives.md section 17.2)
SIGMA_V_MPS = 0.5
# NHC sigmas [m/s]: lateral, vertical (the order of the 2019 ECE 276A files' body y / z velocity RMS, 0.07 / 0.13)
NHC_SIGMA_MPS = (0.05, 0.1)
# float round-off of two algebraically equal expressions of O(1) numbers
FUSION_RTOL = 1e-12
# the drive of the dead-reckoning control: noise-free velocities (the truth), noise added here, seeded. (The
# generated drive itself has true body velocity RMS ~0.001 m/s lateral but ~0.21 m/s vertical, its pitch does not
# follow the climb: the controls set their own lateral / vertical velocities.)
SIM = ViSimDatasetConfig(duration_s=30.0, num_landmarks=50, velocity_noise_mps=0.0, velocity_noise_radps=0.0)
NOISE_SEEDS = range(8)
# a real side slip of the control [m/s], many NHC sigmas: the constraint pulls it to ~0 and drifts sideways
SLIP_MPS = 1.0
# noise-free interval twists integrated vs the simulator's poses [m]: float round-off over 300 steps
EXACT_TWIST_M = 1e-6
# the NHC must cut the dead-reckoning position RMSE at least by this factor on the car drive (lateral and
# vertical random walk removed, the forward one left: measured 1.30 -> 0.73 m, 1.8x; the sliding control 1.30 -> 13.8 m)
MIN_IMPROVEMENT = 1.5


def test_fusion_is_the_information_form():
    rng = np.random.default_rng(3)
    v = rng.normal(0.0, 2.0, (50, 3))
    for s_m, s_n in ((0.5, (0.066, 0.126)), (0.1, (1.0, 0.02)), (2.0, (2.0, 2.0))):
        fused, sigma = nonholonomic_velocity(v, s_m, s_n)
        # information form: the pseudo-measurement 0 with information 1/s_n^2 added to the measurement's 1/s_m^2
        info = np.array([1 / s_m**2, 1 / s_m**2 + 1 / s_n[0] ** 2, 1 / s_m**2 + 1 / s_n[1] ** 2])
        expected_v = (v / s_m**2 + 0.0) / info
        np.testing.assert_allclose(fused, expected_v, rtol=FUSION_RTOL, atol=1e-15)
        np.testing.assert_allclose(sigma, 1 / np.sqrt(info), rtol=FUSION_RTOL)
        # the forward axis keeps its measurement and sigma exactly
        np.testing.assert_array_equal(fused[:, 0], v[:, 0])
        assert sigma[0] == s_m


def test_bad_sigmas_are_rejected():
    with pytest.raises(ValueError):
        nonholonomic_velocity(np.zeros((2, 3)), 0.5, (0.1, -0.1))
    with pytest.raises(ValueError):
        VislamNoiseConfig(nonholonomic_sigma_mps=[0.1])
    with pytest.raises(ValueError):
        VislamNoiseConfig(nonholonomic_sigma_mps=[0.1, 0.0])
    # one number: the same sigma on both axes
    assert VislamNoiseConfig(nonholonomic_sigma_mps=0.2).nonholonomic_sigma_mps == (0.2, 0.2)


def test_null_is_the_measured_sequence_and_the_old_motion_noise_bit_for_bit():
    seq, _ = simulate(SIM, 0)
    n = VislamNoiseConfig(motion_sigma_v_mps=SIGMA_V_MPS, motion_sigma_w_radps=0.05)
    assert nonholonomic_sequence(seq, n) is seq
    tau = 0.1037
    # the formula of the isotropic velocity noise, written out
    old = np.diag(np.r_[np.full(3, (tau * SIGMA_V_MPS) ** 2), np.full(3, (tau * 0.05) ** 2)])
    assert np.array_equal(motion_covariance(tau, n), old)
    old_between = np.r_[np.full(3, tau * 0.05), np.full(3, tau * SIGMA_V_MPS)]
    assert np.array_equal(_between_noise(tau, n).sigmas(), old_between)
    for est in (DeadReckoning("dr", n), ViSlamEkf("ekf", n, VislamEkfConfig()), ViIsam2("isam2", n, VislamGtsamConfig())):
        frames = list(est.frames(seq))
        assert all(np.array_equal(f.linear_velocity_mps, v) for f, v in zip(frames, seq.linear_velocity_mps))


def test_filter_gate_and_graph_share_the_per_axis_motion_noise():
    n = VislamNoiseConfig(motion_sigma_v_mps=SIGMA_V_MPS, motion_sigma_w_radps=0.05, nonholonomic_sigma_mps=NHC_SIGMA_MPS)
    tau = 0.1
    s = motion_step_sigmas(tau, n)
    _, sigma_v = nonholonomic_velocity(np.zeros(3), SIGMA_V_MPS, NHC_SIGMA_MPS)
    np.testing.assert_array_equal(s, np.r_[tau * sigma_v, np.full(3, tau * 0.05)])
    assert s[1] < s[0] and s[2] < s[0]
    np.testing.assert_array_equal(np.diag(motion_covariance(tau, n)), s**2)          # EKF W and the track gate
    np.testing.assert_array_equal(_between_noise(tau, n).sigmas(), np.r_[s[3:], s[:3]])  # graphs, [w; v]


def test_every_velocity_input_estimator_runs_on_the_same_fused_velocity():
    seq, _ = simulate(SIM, 0)
    n = VislamNoiseConfig(motion_sigma_v_mps=SIGMA_V_MPS, nonholonomic_sigma_mps=NHC_SIGMA_MPS)
    expected, _ = nonholonomic_velocity(seq.linear_velocity_mps, SIGMA_V_MPS, NHC_SIGMA_MPS)
    assert not np.array_equal(expected, seq.linear_velocity_mps)
    g, e = VislamGtsamConfig(), VislamEkfConfig()
    for est in (DeadReckoning("dr", n), VisualMapping("vm", n, e), ViSlamEkf("ekf", n, e), ViIsam2("isam2", n, g),
                ViBatch("batch", n, g), ViFixedLag("fixed_lag", n, g)):
        v = np.array([f.linear_velocity_mps for f in est.frames(seq)])
        np.testing.assert_array_equal(v, expected, err_msg=est.name)
        assert all(np.array_equal(f.twist[:3], ve) for f, ve in zip(est.frames(seq), expected))  # the gate's input


def _short_sim_runs(nhc):
    p = ViSimDatasetConfig(duration_s=6.0, num_landmarks=400, velocity_noise_mps=SIGMA_V_MPS)
    seq, _ = simulate(p, 2)
    n = VislamNoiseConfig(sigma_px=1.5, motion_sigma_v_mps=SIGMA_V_MPS, nonholonomic_sigma_mps=nhc)
    tr = VislamTracksConfig(frame_gate=True)
    return [run_estimator(est, seq) for est in (ViSlamEkf("ekf", n, VislamEkfConfig(), None, tr),
                                                 ViIsam2("isam2", n, VislamGtsamConfig(), None, False, tr))]


def test_the_key_reaches_the_filter_and_the_graph():
    off, on = _short_sim_runs(None), _short_sim_runs(NHC_SIGMA_MPS)
    for a, b in zip(off, on):
        assert not np.allclose(a.poses, b.poses), a.name


def test_preintegration_graphs_reject_the_key():
    n = VislamNoiseConfig(nonholonomic_sigma_mps=NHC_SIGMA_MPS)
    with pytest.raises(ConfigError, match="nonholonomic_sigma_mps"):
        ViIsam2("isam2_preint", n, VislamGtsamConfig(), None, True)
    raw = {"family": "vislam", "experiment": "x", "dataset": {"kind": "vi_sim", "initial_pose": "ground_truth"},
           "noise": {"nonholonomic_sigma_mps": list(NHC_SIGMA_MPS)}, "estimators": ["dead_reckoning", "isam2_preint"]}
    with pytest.raises(ConfigError, match="nonholonomic_sigma_mps"):
        validate_raw(raw, "test")
    raw["estimators"] = ["dead_reckoning", "isam2"]
    assert validate_raw(raw, "test").noise.nonholonomic_sigma_mps == NHC_SIGMA_MPS


def _dead_reckoning_rmse(seq, truth_T, nhc) -> float:
    n = VislamNoiseConfig(motion_sigma_v_mps=SIGMA_V_MPS, nonholonomic_sigma_mps=nhc)
    r = run_estimator(DeadReckoning("dr", n), seq)
    return float(np.sqrt(np.mean(np.sum((r.poses[:, :3, 3] - truth_T[:, :3, 3]) ** 2, axis=1))))


def _pooled_rmse(seq, truth_T, nhc) -> float:
    """Dead-reckoning position RMSE [m] pooled over NOISE_SEEDS draws of the velocity noise on ``seq``'s velocities
    (one draw is dominated by the forward random walk the constraint leaves: 1.1-6.2x on single seeds)."""
    v = seq.linear_velocity_mps
    mse = [_dead_reckoning_rmse(dataclasses.replace(seq, linear_velocity_mps=v + np.random.default_rng(s).normal(
        0.0, SIGMA_V_MPS, v.shape)), truth_T, nhc) ** 2 for s in NOISE_SEEDS]
    return float(np.sqrt(np.mean(mse)))


def _drive(v_true):
    """The simulated drive moved by the body velocities ``v_true`` (its angular velocities kept) and its truth:
    the noise-free twists integrated (exact for the simulator's interval twists, checked below)."""
    seq, _ = simulate(SIM, 0)
    moved = dataclasses.replace(seq, linear_velocity_mps=v_true(seq.linear_velocity_mps))
    return moved, run_estimator(DeadReckoning("truth", VislamNoiseConfig()), moved).poses


def test_the_noise_free_twists_integrate_to_the_ground_truth():
    seq, gt = simulate(SIM, 0)
    truth, _ = ground_truth_in_estimate_world(seq, gt)
    assert _dead_reckoning_rmse(seq, truth, None) < EXACT_TWIST_M


def test_nhc_reduces_dead_reckoning_error_on_a_car_drive():
    # a car: the simulator's forward speed, no lateral and no vertical body velocity
    car, truth = _drive(lambda v: v * np.r_[1.0, 0.0, 0.0])
    off, on = _pooled_rmse(car, truth, None), _pooled_rmse(car, truth, NHC_SIGMA_MPS)
    assert on * MIN_IMPROVEMENT < off, (off, on)


def test_nhc_biases_dead_reckoning_when_the_vehicle_slides_sideways():
    sliding, truth = _drive(lambda v: v * np.r_[1.0, 0.0, 0.0] + np.r_[0.0, SLIP_MPS, 0.0])
    off, on = _pooled_rmse(sliding, truth, None), _pooled_rmse(sliding, truth, NHC_SIGMA_MPS)
    # the constraint removes ~99 % of the 1 m/s slip: metres sideways over 30 s, far above the noise's random walk
    assert on > MIN_IMPROVEMENT * off, (off, on)

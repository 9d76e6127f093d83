"""The velocity-input graphs' gyro bias (``noise.gyro_bias_prior_sigma_radps``, the EKF's model): the executed
motion factor's analytic Jacobians against central differences, the graphs without the key are the old ones, and
on a simulated drive with a constant gyro offset filter and graphs recover it and beat their runs without the bias.

The simulator draws the measured twist as the true one plus white Gaussian noise per sample
(app/vislam/data/simulator.py: ``velocity_noise_mps`` / ``velocity_noise_radps``); it has no offset knob for the
twist (its bias knobs are the raw IMU's), so the offset is added to the sequence's angular velocities here."""
import dataclasses

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import G, X

from app.core.trajectory_metrics import ate
from app.vislam.config import ViSimDatasetConfig, VislamEkfConfig, VislamGtsamConfig, VislamNoiseConfig
from app.vislam.data.simulator import simulate
from app.vislam.ekf import ViSlamEkf
from app.vislam.pipeline import ground_truth_in_estimate_world
from app.vislam.smoothers import ViBatch, ViFixedLag, ViIsam2, _Builder
from factors.se3 import exp_se3

# central-difference step (tangent units) and tolerance on the Jacobians relative to the largest entry
# (truncation O(eps^2) of entries O(1); measured agreement ~1e-10)
FD_EPS = 1e-6
J_REL_TOL = 1e-6
# the perturbation of the state at which the Jacobians are checked: poses off the measured motion by this
# (tangent units) and a non-zero bias [rad/s], so that every term of the Jacobians matters
STATE_PERTURBATION = 0.05
BIAS_AT = np.array([0.02, -0.03, 0.01])
# the offset added to the simulated gyro [rad/s, body axes]: of the order of the ECE 276A 2020 file's (~0.005,
# docs/vislam_real_drives.md section 1(b)); the same as tests/test_vislam_ekf_bias.py
GYRO_OFFSET_RADPS = np.array([0.004, -0.005, 0.005])
PRIOR_SIGMA_RADPS = 0.01
WALK_RADPS_PER_SQRT_S = 1e-4
OFFSET_SEED = 1
# recovered offset (and, without an offset, zero): within this many of the estimator's own marginal sigmas per
# axis (measured 0.2-1.7 sigma for the EKF and the three graphs, seed 1, 20 s)
BIAS_SIGMAS = 3.0
# filter and graphs estimate the same bias: within this many sigmas of each other per axis (measured <= 0.3)
AGREE_SIGMAS = 1.0
# a bias pinned at zero by a prior of this sigma [rad/s] must reproduce the graph without the key ...
PINNED_SIGMA_RADPS = 1e-9
# ... to this ATE difference [m] (measured 1e-14 m: round-off; the pinned bias moves the poses by O(tau sigma))
PINNED_ATE_TOL_M = 1e-9
# the fixed-lag smoother relinearises every update here: with the default schedule (relinearize_threshold 0.1,
# fixed_lag_relinearize_skip) the extra variable changes which variables are relinearised before they are
# marginalised and the ATE by 1.3e-5 m (measured; 5e-15 m with relinearisation at every update)
ALWAYS_RELINEARIZE = {"relinearize_threshold": 1e-9, "relinearize_skip": 1, "fixed_lag_relinearize_skip": 1}

GRAPHS = {"isam2": ViIsam2, "batch": ViBatch, "fixed_lag": ViFixedLag}


def _noise(**kw):
    """The noise the estimators are told (the simulation's velocity noise is 0.3 m/s / 0.01 rad/s)."""
    return VislamNoiseConfig(sigma_px=1.5, motion_sigma_v_mps=0.3, motion_sigma_w_radps=0.01, **kw)


def _short():
    return simulate(ViSimDatasetConfig(duration_s=3.0, num_landmarks=400, max_features_per_frame=40,
                                       outlier_prob=0.0, velocity_noise_mps=0.3, velocity_noise_radps=0.01), 2)


def _executed_motion_graph(seq, n: VislamNoiseConfig, frames: int = 4):
    """The motion factors and initial values the graphs' builder adds for the first frames (ViIsam2 / ViBatch /
    ViFixedLag all call _Builder.initial / motion)."""
    b = _Builder(seq, n, VislamGtsamConfig(), preint=False)
    graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    fr = list(seq)
    b.initial(fr[0], graph, values)
    T = seq.T_w_i0
    for k in range(1, frames):
        T = b.motion(k, fr[k], T, graph, values)
    return graph, values


def _perturbed(values: gtsam.Values, rng) -> gtsam.Values:
    out = gtsam.Values()
    for key in gtsam.KeyVector(values.keys()):
        if gtsam.Symbol(key).chr() == ord("x"):
            out.insert(key, values.atPose3(key).retract(rng.normal(0, STATE_PERTURBATION, 6)))
        else:
            out.insert(key, BIAS_AT.copy())
    return out


@pytest.mark.parametrize("walk", [0.0, WALK_RADPS_PER_SQRT_S])
def test_executed_biased_motion_factor_jacobians_match_central_differences(walk):
    seq, _ = _short()
    graph, values = _executed_motion_graph(seq, _noise(gyro_bias_prior_sigma_radps=PRIOR_SIGMA_RADPS,
                                                        gyro_bias_walk_radps_per_sqrt_s=walk))
    motion = [graph.at(i) for i in range(graph.size()) if isinstance(graph.at(i), gtsam.CustomFactor)]
    assert len(motion) == 3
    # the bias variable of each interval: G(0) for a constant bias, G(k-1) with a random walk
    assert [list(f.keys())[2] for f in motion] == ([G(0)] * 3 if walk == 0.0 else [G(0), G(1), G(2)])
    vals = _perturbed(values, np.random.default_rng(3))
    for f in motion:
        keys = list(f.keys())
        A = f.linearize(vals).jacobian()[0]           # whitened [H_i H_j H_b]
        sqrt_info = f.noiseModel().R()
        H = np.linalg.solve(sqrt_info, A)
        cols = []
        for key in keys:
            dim = 6 if gtsam.Symbol(key).chr() == ord("x") else 3
            for a in range(dim):
                e = np.zeros(dim)
                e[a] = FD_EPS
                plus, minus = gtsam.Values(vals), gtsam.Values(vals)
                if dim == 6:
                    plus.update(key, vals.atPose3(key).retract(e))
                    minus.update(key, vals.atPose3(key).retract(-e))
                else:
                    plus.update(key, vals.atVector(key) + e)
                    minus.update(key, vals.atVector(key) - e)
                cols.append((f.unwhitenedError(plus) - f.unwhitenedError(minus)) / (2 * FD_EPS))
        H_num = np.stack(cols, axis=1)
        rel = np.abs(H - H_num).max() / np.abs(H_num).max()
        assert rel < J_REL_TOL, rel
        assert np.abs(H_num[:, 12:]).max() > 1e-3  # the bias block is not vacuous (entries ~ tau = 0.1 s)


def test_biased_factor_at_zero_bias_is_the_between_factor():
    """At b = 0 the biased motion error and its pose Jacobians are BetweenFactorPose3's of exp(tau u), same noise."""
    seq, _ = _short()
    g_plain, v_plain = _executed_motion_graph(seq, _noise())
    g_bias, v_bias = _executed_motion_graph(seq, _noise(gyro_bias_prior_sigma_radps=PRIOR_SIGMA_RADPS))
    plain = [g_plain.at(i) for i in range(g_plain.size()) if isinstance(g_plain.at(i), gtsam.BetweenFactorPose3)]
    biased = [g_bias.at(i) for i in range(g_bias.size()) if isinstance(g_bias.at(i), gtsam.CustomFactor)]
    assert len(plain) == len(biased) == 3
    vals = _perturbed(v_bias, np.random.default_rng(4))
    vals.update(G(0), np.zeros(3))
    for fp, fb in zip(plain, biased):
        np.testing.assert_allclose(fb.unwhitenedError(vals), fp.unwhitenedError(vals), atol=1e-12)
        np.testing.assert_allclose(fb.linearize(vals).jacobian()[0][:, :12], fp.linearize(vals).jacobian()[0],
                                   atol=1e-9)
        assert np.abs(fb.unwhitenedError(_perturbed(v_bias, np.random.default_rng(4)))
                      - fp.unwhitenedError(vals)).max() > 1e-4  # the bias changes the error (control)


def test_without_the_key_the_graphs_have_the_old_factors():
    seq, _ = _short()
    graph, values = _executed_motion_graph(seq, _noise())
    kinds = {type(graph.at(i)).__name__ for i in range(graph.size())}
    assert kinds == {"PriorFactorPose3", "BetweenFactorPose3"}, kinds
    assert all(gtsam.Symbol(k).chr() == ord("x") for k in gtsam.KeyVector(values.keys()))


@pytest.mark.parametrize("name", sorted(GRAPHS))
def test_a_pinned_zero_bias_reproduces_the_graph_without_the_key(name):
    """The same run with the bias pinned at zero: the biased model reduces to today's graph (ATE to round-off)."""
    seq, gt = _short()
    T_gt = ground_truth_in_estimate_world(seq, gt)[0]
    g = VislamGtsamConfig(**ALWAYS_RELINEARIZE) if name == "fixed_lag" else VislamGtsamConfig()
    runs = [GRAPHS[name]("g", n, g).run(seq) for n in
            (_noise(), _noise(gyro_bias_prior_sigma_radps=PINNED_SIGMA_RADPS))]
    a = [ate(r.stamps_s, r.poses, gt.stamps_s, T_gt)["rmse_m"] for r in runs]
    assert "gyro_bias_radps" not in runs[0].extra and "gyro_bias_radps" in runs[1].extra
    assert abs(a[0] - a[1]) < PINNED_ATE_TOL_M, a


@pytest.fixture(scope="module")
def offset_runs():
    """ATE and bias of the EKF and the three graphs with and without the bias model, on the drive with and
    without the gyro offset (one 20 s simulation)."""
    seq, gt = simulate(ViSimDatasetConfig(duration_s=20.0, num_landmarks=600, max_features_per_frame=60,
                                          velocity_noise_mps=0.3, velocity_noise_radps=0.01), OFFSET_SEED)
    T_gt = ground_truth_in_estimate_world(seq, gt)[0]
    data = {"offset": dataclasses.replace(seq, angular_velocity_radps=seq.angular_velocity_radps + GYRO_OFFSET_RADPS),
            "clean": seq}
    out = {}
    for which, s in data.items():
        for bias in (False, True):
            n = _noise(gyro_bias_prior_sigma_radps=PRIOR_SIGMA_RADPS) if bias else _noise()
            ests = {"ekf": ViSlamEkf("ekf", n, VislamEkfConfig()),
                    **{k: cls(k, n, VislamGtsamConfig()) for k, cls in GRAPHS.items()}}
            for k, e in ests.items():
                r = e.run(s)
                out[which, bias, k] = (ate(r.stamps_s, r.poses, gt.stamps_s, T_gt)["rmse_m"], r.extra)
    return out


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ekf", *sorted(GRAPHS)])
def test_filter_and_graphs_recover_a_gyro_offset_and_beat_their_runs_without_the_bias(offset_runs, name):
    ate_b, ex = offset_runs["offset", True, name]
    ate_plain = offset_runs["offset", False, name][0]
    b, sigma = np.array(ex["gyro_bias_radps"]), np.array(ex["gyro_bias_sigma_radps"])
    assert np.all(np.abs(b - GYRO_OFFSET_RADPS) < BIAS_SIGMAS * sigma), (b, sigma)
    assert np.all(np.abs(b) > BIAS_SIGMAS * sigma), (b, sigma)  # not zero within its sigma
    assert ate_b < ate_plain, (ate_b, ate_plain)
    b_ekf = np.array(offset_runs["offset", True, "ekf"][1]["gyro_bias_radps"])
    assert np.all(np.abs(b - b_ekf) < AGREE_SIGMAS * sigma), (b, b_ekf, sigma)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["ekf", *sorted(GRAPHS)])
def test_control_without_an_offset_the_bias_is_zero_within_its_sigma(offset_runs, name):
    _, ex = offset_runs["clean", True, name]
    b, sigma = np.array(ex["gyro_bias_radps"]), np.array(ex["gyro_bias_sigma_radps"])
    assert np.all(np.abs(b) < BIAS_SIGMAS * sigma), (b, sigma)
    # the offset run's bias is the clean run's plus the offset: the estimate follows the data
    b_off = np.array(offset_runs["offset", True, name][1]["gyro_bias_radps"])
    assert np.all(np.abs(b_off - b - GYRO_OFFSET_RADPS) < BIAS_SIGMAS * sigma), (b_off - b, sigma)


@pytest.mark.slow
def test_fixed_lag_random_walk_bias_marginalises_with_its_frames():
    """walk > 0: one bias key per frame, marginalised with its pose (the smoother's window and the mirrored rule
    agree), and the offset is still recovered."""
    seq, gt = simulate(ViSimDatasetConfig(duration_s=12.0, num_landmarks=600, max_features_per_frame=60,
                                          velocity_noise_mps=0.3, velocity_noise_radps=0.01), OFFSET_SEED)
    s = dataclasses.replace(seq, angular_velocity_radps=seq.angular_velocity_radps + GYRO_OFFSET_RADPS)
    g = VislamGtsamConfig(fixed_lag_s=2.0)
    r = ViFixedLag("fl", _noise(gyro_bias_prior_sigma_radps=PRIOR_SIGMA_RADPS,
                                gyro_bias_walk_radps_per_sqrt_s=WALK_RADPS_PER_SQRT_S), g).run(s)
    assert r.extra["window_key_mismatch"] == 0
    assert r.extra["frames_in_window_final"] < seq.num_frames // 2  # frames (and their bias keys) left the window
    b, sigma = np.array(r.extra["gyro_bias_radps"]), np.array(r.extra["gyro_bias_sigma_radps"])
    assert np.all(np.abs(b - GYRO_OFFSET_RADPS) < BIAS_SIGMAS * sigma), (b, sigma)

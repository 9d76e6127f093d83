"""GTSAM smoothers on the simulator: exact without noise, no depth-selection bias, IMU integration order,
and the issue's ordering (smoother < EKF < dead reckoning) on the short simulated config."""
import dataclasses
from pathlib import Path

import gtsam
import numpy as np
import pytest

from app.experiment import load_config
from app.vislam.config import ViSimDatasetConfig, VislamEkfConfig, VislamGtsamConfig, VislamNoiseConfig
from app.vislam.data.simulator import simulate
from app.vislam.smoothers import ViBatch, _Builder
from app.core.trajectory_metrics import ate
from app.vislam.pipeline import ground_truth_in_estimate_world, load_vislam_dataset, make_estimator

ROOT = Path(__file__).resolve().parents[1]

# noise-free data, exact interval twists: LM from the (exact) dead reckoning must stay on ground truth;
# measured 3e-8 m over 8 s (round-off of the closed-form exp/log and of the projection)
EXACT_POS_M = 1e-6


def _noise(**kw):
    """The noise the smoothers of these tests are told (the simulations' velocity noise is 0.3 / 0.01)."""
    return VislamNoiseConfig(sigma_px=1.0, motion_sigma_v_mps=0.3, motion_sigma_w_radps=0.01, **kw)


def _truth(seq, gt):
    """Ground-truth poses in the estimators' world (the gauge of the sequence's initial pose)."""
    return ground_truth_in_estimate_world(seq, gt)[0]


def _ate(seq, gt, r):
    return ate(r.stamps_s, r.poses, gt.stamps_s, _truth(seq, gt))["rmse_m"]


def _sim3_scale(P, G):
    """Umeyama scale s with s * est ~ GT (s > 1: the estimate is too short)."""
    A, Bm = P[:, :3, 3], G[:, :3, 3]
    A0, B0 = A - A.mean(0), Bm - Bm.mean(0)
    U, S, Vt = np.linalg.svd(B0.T @ A0 / len(A))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    return float((S * np.diag(D)).sum() / A0.var(0).sum())


def test_batch_noise_free_is_exact():
    seq, gt = simulate(ViSimDatasetConfig(duration_s=6.0, num_landmarks=300, sigma_px=1e-9, outlier_prob=0.0,
                               velocity_noise_mps=0.0, velocity_noise_radps=0.0), 1)
    r = ViBatch("batch", _noise(), VislamGtsamConfig()).run(seq)
    assert r.extra["stereo_factors"] > 3000 and r.extra["final_error"] < 1e-6
    assert np.abs(r.poses[:, :3, 3] - _truth(seq, gt)[:, :3, 3]).max() < EXACT_POS_M


# Exact velocities (the graph is told 0.3 m/s), 1 px pixel noise, no outliers: every pose error comes
# from vision. Cutting OBSERVATIONS at a measured depth of 80 m keeps the too-large disparities of far
# landmarks and drops the too-small ones: landmarks too near, trajectory too short. Single realisations
# scatter (seed 1 once had ATE 0.117 m without the cut and 0.058 m with it), so medians over BIAS_SEEDS.
# Measured over 12 s, seeds 1..6: ATE without the cut 0.034-0.117 m (median 0.062), with it 0.058-0.208
# (0.149); scale error without -0.36..+0.21 % (median +0.08 %), with it +0.13..+0.73 % (median +0.56 %).
BIAS_SEEDS = (1, 2, 3)
SELECTION_BIAS_ATE_RATIO = 2.0   # the cut must at least double the median ATE (seeds 1-3: 2.6x)
SELECTION_BIAS_MIN_SCALE = 3e-3  # ... and make the trajectory this much too short (median; seeds 1-3 5.9e-3)


@pytest.mark.slow
def test_no_depth_selection_bias():
    ate_u, ate_c, sc_u, sc_c = [], [], [], []
    for seed in BIAS_SEEDS:
        seq, gt = simulate(ViSimDatasetConfig(duration_s=12.0, num_landmarks=800, outlier_prob=0.0,
                                   velocity_noise_mps=0.0, velocity_noise_radps=0.0), seed)
        unbiased = ViBatch("b", _noise(), VislamGtsamConfig()).run(seq)
        cut = ViBatch("b_cut", _noise(), VislamGtsamConfig(observation_max_depth_m=80.0)).run(seq)
        ate_u.append(_ate(seq, gt, unbiased))
        ate_c.append(_ate(seq, gt, cut))
        sc_u.append(_sim3_scale(unbiased.poses, _truth(seq, gt)) - 1)
        sc_c.append(_sim3_scale(cut.poses, _truth(seq, gt)) - 1)
    assert np.median(ate_u) * SELECTION_BIAS_ATE_RATIO < np.median(ate_c), (ate_u, ate_c)
    assert np.median(sc_c) > SELECTION_BIAS_MIN_SCALE, sc_c
    assert abs(np.median(sc_u)) < SELECTION_BIAS_MIN_SCALE, sc_u


# Noise-free 200 Hz IMU, 10 s of preintegration chained from the exact start: holding each instantaneous
# sample over its interval (Euler) drifts 0.058 m, the mean of the bracketing samples 0.023 m (the rest is
# GTSAM's per-step rotation, first order too); a wrong gravity sign or frame gives hundreds of metres.
TRAPEZOID_GAIN = 2.0
EULER_MAX_DRIFT_M = 0.1


def _preint_drift(rule: str) -> float:
    seq, gt = simulate(ViSimDatasetConfig(duration_s=10.0, num_landmarks=10, initial_pose="ground_truth",
                                   accel_noise_density=1e-9, gyro_noise_density=1e-9, accel_bias_init_mps2=0.0,
                                   gyro_bias_init_radps=0.0, accel_bias_rw_density=0.0, gyro_bias_rw_density=0.0,
                                   outlier_prob=0.0), 1)
    # the integration alone from the exact start: frame 0's velocity "measurement" is the true velocity
    # (the measured interval twist differs from the instantaneous velocity by ~a tau / 2)
    seq.linear_velocity_mps[0] = gt.T_w_i[0, :3, :3].T @ gt.v_w_mps[0]
    b = _Builder(seq, VislamNoiseConfig(), VislamGtsamConfig(imu_integration=rule), True)
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    frames = list(seq)
    b.initial(frames[0], g, v)
    for k in range(1, seq.num_frames):
        T = b.motion(k, frames[k], None, g, v)
    return float(np.linalg.norm(T[:3, 3] - _truth(seq, gt)[-1][:3, 3]))


def test_imu_trapezoid_integration():
    euler, trap = _preint_drift("euler"), _preint_drift("trapezoid")
    assert euler < EULER_MAX_DRIFT_M
    assert trap * TRAPEZOID_GAIN < euler


# configs/vislam_sim_short.yaml (8 s) over MONTE_CARLO_SEEDS seeds: one seed is one noise realisation, and
# the per-seed ATEs scatter widely (iSAM2-preint 0.020-0.056 m over seeds 3..7; on the earlier simulator
# realisations one seed had iSAM2 above the EKF), so the ordering is checked on MEDIANS.
MONTE_CARLO_SEEDS = 5
ESTIMATORS_SHORT = ("dead_reckoning", "ekf_vislam", "isam2", "batch", "isam2_preint", "batch_preint",
                    "fixed_lag", "fixed_lag_preint")


@pytest.fixture(scope="module")
def short_sim_medians() -> dict[str, float]:
    cfg0 = load_config(ROOT / "configs" / "vislam_sim_short.yaml")
    runs: dict[str, list[float]] = {n: [] for n in ESTIMATORS_SHORT}
    for seed in range(cfg0.seed, cfg0.seed + MONTE_CARLO_SEEDS):
        cfg = load_config(ROOT / "configs" / "vislam_sim_short.yaml", [f"seed={seed}"])
        data = load_vislam_dataset(cfg, ROOT)
        seq, gt = data.sequence, data.ground_truth
        for n in ESTIMATORS_SHORT:
            runs[n].append(_ate(seq, gt, make_estimator(n, cfg).run(seq)))
    return {n: float(np.median(v)) for n, v in runs.items()}


# Medians measured (seeds 3..7, noise.stereo_row both): DR 0.115, EKF 0.060, iSAM2 0.043, batch 0.044,
# iSAM2-preint 0.023, batch-preint 0.023, fixed-lag 0.044, fixed-lag-preint 0.031 m (with stereo_row left:
# iSAM2 0.046, batch 0.047, iSAM2-preint 0.035, batch-preint 0.034, fixed-lag 0.047, fixed-lag-preint 0.033).
# The EKF must remove this fraction of the DR error (median; measured 48 %) ...
EKF_GAIN_OVER_DR = 0.3
# ... and every smoother must be below the EKF by this factor (medians; measured 0.71-0.74 velocity graphs,
# 0.38-0.51 preintegration)
SMOOTHER_BELOW_EKF = 0.9


@pytest.mark.slow
def test_ordering_on_short_simulation(short_sim_medians):
    e = short_sim_medians
    assert e["ekf_vislam"] < (1 - EKF_GAIN_OVER_DR) * e["dead_reckoning"], e
    for n in ("isam2", "batch", "isam2_preint", "batch_preint"):
        assert e[n] < SMOOTHER_BELOW_EKF * e["ekf_vislam"], (n, e)


class _FailingOnce:
    """An ISAM2 stand-in whose ``fail_at``-th update raises as GTSAM's IndeterminantLinearSystemException
    does in Python (RuntimeError); everything else is forwarded to a real ISAM2."""

    def __init__(self, real: gtsam.ISAM2, counter: dict, fail_at: int) -> None:
        self._real, self._counter, self._fail_at = real, counter, fail_at

    def update(self, *args):
        self._counter["updates"] += 1
        if self._counter["updates"] == self._fail_at:
            raise RuntimeError("Indeterminant linear system detected while working near variable l42")
        return self._real.update(*args)

    def __getattr__(self, name):
        return getattr(self._real, name)


def test_isam2_recovers_from_an_indeterminant_system_and_reports_it(monkeypatch):
    """A solver exception mid-run (GTSAM's IndeterminantLinearSystemException) must not abort the run:
    the smoother is rebuilt with weak landmark priors, the event counted in extra, the result still sane."""
    from app.vislam import smoothers as vi_gtsam

    seq, gt = simulate(ViSimDatasetConfig(duration_s=4.0, num_landmarks=300), 3)
    clean = vi_gtsam.ViIsam2("isam2", _noise(), VislamGtsamConfig()).run(seq)
    counter = {"updates": 0}
    real_new = vi_gtsam.ViIsam2._new_isam
    monkeypatch.setattr(vi_gtsam.ViIsam2, "_new_isam",
                        lambda self: _FailingOnce(real_new(self), counter, fail_at=len(seq.stamps_s) // 2))
    hit = vi_gtsam.ViIsam2("isam2", _noise(), VislamGtsamConfig()).run(seq)
    assert clean.extra["indeterminant_recoveries"] == 0
    assert hit.extra["indeterminant_recoveries"] == 1
    assert np.isfinite(hit.poses).all() and len(hit.poses) == len(clean.poses)
    # the rebuilt smoother saw the same factors (plus weak priors): the final trajectory agrees closely
    assert _ate(seq, gt, hit) < RECOVERY_ATE_FACTOR * _ate(seq, gt, clean) + RECOVERY_ATE_SLACK_M


RECOVERY_ATE_FACTOR = 1.5    # weak landmark priors barely change the optimum (measured 0.0388 vs 0.0379 m)
RECOVERY_ATE_SLACK_M = 0.02  # absolute slack on a ~cm-level ATE over 4 s


# ---- fixed-lag smoother (ViFixedLag: gtsam.IncrementalFixedLagSmoother on the same graphs) ----

# noise-free data as test_batch_noise_free_is_exact, 1 s window (marginalisation of poses and landmarks
# happens): the smoother must stay on ground truth; measured 5.7e-9 m over 6 s (223 landmarks marginalised)
FIXED_LAG_EXACT_POS_M = 1e-6


def test_fixed_lag_noise_free_is_exact():
    from app.vislam.smoothers import ViFixedLag

    seq, gt = simulate(ViSimDatasetConfig(duration_s=6.0, num_landmarks=300, sigma_px=1e-9, outlier_prob=0.0,
                               velocity_noise_mps=0.0, velocity_noise_radps=0.0), 1)
    r = ViFixedLag("fl", _noise(), VislamGtsamConfig(fixed_lag_s=1.0)).run(seq)
    assert r.extra["stereo_factors"] > 3000 and r.extra["marginalised_landmarks"] > 100
    assert r.extra["frames_in_window_final"] < 15 and r.extra["window_key_mismatch"] == 0
    assert np.abs(r.poses[:, :3, 3] - _truth(seq, gt)[:, :3, 3]).max() < FIXED_LAG_EXACT_POS_M


# A lag longer than the sequence marginalises nothing: IncrementalFixedLagSmoother then passes no ordering
# constraints and makes the same iSAM2 updates as ViIsam2 (same params -- ViFixedLag uses
# fixed_lag_relinearize_skip, so iSAM2 gets that skip --, same factors in the same order), so the results
# agree to round-off; measured max position difference 0.0 m (both graphs, 4 s noisy sim).
LONG_LAG_AGREE_M = 1e-9


def test_fixed_lag_with_long_lag_equals_isam2():
    from app.vislam.smoothers import ViFixedLag, ViIsam2

    seq, gt = simulate(ViSimDatasetConfig(duration_s=4.0, num_landmarks=300, initial_pose="ground_truth"), 3)
    for preint in (False, True):
        fl = ViFixedLag("fl", _noise(), VislamGtsamConfig(fixed_lag_s=100.0), None, preint).run(seq)
        fl_skip = VislamGtsamConfig().fixed_lag_relinearize_skip
        i2 = ViIsam2("i", _noise(), VislamGtsamConfig(relinearize_skip=fl_skip), None, preint).run(seq)
        assert fl.extra["marginalised_landmarks"] == 0 and fl.extra["frames_in_window_final"] == seq.num_frames
        assert np.abs(fl.poses[:, :3, 3] - i2.poses[:, :3, 3]).max() < LONG_LAG_AGREE_M, preint


# Fixed-lag (3 s window) on the same seeds: it must remove this fraction of the DR error (medians; measured
# 59 % velocity, 72 % preint) ...
FIXED_LAG_GAIN_OVER_DR = 0.4
# ... and stay within this factor of iSAM2 on the same graph: the window loses the information of
# marginalised landmarks re-observed later and the old poses are frozen at their estimate when they left,
# so it may be somewhat worse, never far worse (medians: measured 1.02 velocity, 0.93 preint).
FIXED_LAG_WITHIN_ISAM2 = 1.5


@pytest.mark.slow
def test_fixed_lag_on_short_simulation(short_sim_medians):
    e = short_sim_medians
    for fl, i2 in (("fixed_lag", "isam2"), ("fixed_lag_preint", "isam2_preint")):
        assert e[fl] < (1 - FIXED_LAG_GAIN_OVER_DR) * e["dead_reckoning"], (fl, e)
        assert e[fl] < FIXED_LAG_WITHIN_ISAM2 * e[i2], (fl, e)


# 0.5 s window, tracks up to 40 frames (4 s): landmarks outlive the window many times over, and every
# even-id landmark is hidden for frames 20-27 (0.8 s > lag): those still in the window are marginalised and
# then re-observed. A tracked landmark must stay (stamp refreshed on every observation): measured 307
# skipped observations of marginalised landmarks for 3291 stereo factors; stamping landmarks only at
# admission instead skips 2476 and keeps 1342 factors. ATE measured 0.022 m (DR ~0.1 m).
MARGINALISED_OBS_MIN = 100            # the hidden landmarks alone give ~300 (measured 307)
MARGINALISED_OBS_MAX_FRACTION = 0.15  # of the stereo factors (measured 0.093 with refresh, 1.8 without)
SHORT_LAG_MAX_ATE_M = 0.06            # ~2.5x the measured 0.022 m, half the DR error


def _hide_even_ids(seq, k0: int, k1: int):
    ids, zs = [], []
    for k, (i, z) in enumerate(zip(seq.obs_ids, seq.obs_z)):
        keep = (i % 2 == 1) if k0 <= k < k1 else np.ones(len(i), bool)
        ids.append(i[keep])
        zs.append(z[keep])
    return dataclasses.replace(seq, obs_ids=ids, obs_z=zs)


def test_fixed_lag_short_window_skips_marginalised_landmarks():
    from app.vislam.smoothers import ViFixedLag

    seq, gt = simulate(ViSimDatasetConfig(duration_s=5.0, num_landmarks=300, track_length_frames=40), 2)
    seq = _hide_even_ids(seq, 20, 28)
    r = ViFixedLag("fl", _noise(), VislamGtsamConfig(fixed_lag_s=0.5)).run(seq)
    x = r.extra
    assert x["obs_of_marginalised_landmarks"] > MARGINALISED_OBS_MIN and x["marginalised_landmarks"] > 0, x
    assert x["obs_of_marginalised_landmarks"] < MARGINALISED_OBS_MAX_FRACTION * x["stereo_factors"], x
    assert x["indeterminant_recoveries"] == 0 and x["window_key_mismatch"] == 0
    assert np.isfinite(r.poses).all() and len(r.poses) == seq.num_frames
    assert _ate(seq, gt, r) < SHORT_LAG_MAX_ATE_M
    assert len(r.landmarks) == x["landmarks_in_graph"] > x["marginalised_landmarks"]


def test_fixed_lag_recovers_from_an_indeterminant_system(monkeypatch):
    """As ViIsam2: a solver exception mid-run rebuilds the smoother from its window (+ weak landmark priors);
    same tolerances as the iSAM2 test (measured ATE 0.0217 m vs 0.0210 m without the failure)."""
    from app.vislam import smoothers as vi_gtsam

    seq, gt = simulate(ViSimDatasetConfig(duration_s=4.0, num_landmarks=300), 3)
    g = VislamGtsamConfig(fixed_lag_s=1.0)
    clean = vi_gtsam.ViFixedLag("fl", _noise(), g).run(seq)
    counter = {"updates": 0}
    real_new = vi_gtsam.ViFixedLag._new_smoother
    monkeypatch.setattr(vi_gtsam.ViFixedLag, "_new_smoother",
                        lambda self: _FailingOnce(real_new(self), counter, fail_at=len(seq.stamps_s) // 2))
    hit = vi_gtsam.ViFixedLag("fl", _noise(), g).run(seq)
    assert clean.extra["indeterminant_recoveries"] == 0 and hit.extra["indeterminant_recoveries"] == 1
    assert hit.extra["window_key_mismatch"] == 0
    assert np.isfinite(hit.poses).all() and len(hit.poses) == len(clean.poses)
    assert _ate(seq, gt, hit) < RECOVERY_ATE_FACTOR * _ate(seq, gt, clean) + RECOVERY_ATE_SLACK_M


# ---- 30 s simulator (configs/vislam_sim_preint.yaml, seed 1): batch LM flips, fixed-lag relinearisation ----
# Batch from dead reckoning: GTSAM's default lambdaInitial 1e-5 makes LM's first step ~Gauss-Newton; it threw
# far landmarks behind the camera, where GenericStereoFactor3D returns a constant error with a zero Jacobian
# (they never come back): velocity graph final error 138667 (LM from the iSAM2 solution: 39667), 12 stereo
# factors behind the camera, ATE 0.244 vs iSAM2 0.146 m; preint graph 14 factors behind, ATE 0.515 vs 0.130 m.
# With the retry (batch_retry_lambda = 1: LM re-run from the same start with lambdaInitial 1, lower error kept):
# error 39667, none behind, ATE 0.148 / 0.123 m (ratio to iSAM2 1.01 / 0.95; before 1.67 / 3.97).
# batch_init = "isam2" (option): 0.150 m velocity graph (1.03).
# Fixed-lag: with relinearize_skip 10 a key could leave the 3 s window still linearised at its guess and the
# marginal factor anchored the window there: velocity ATE 0.438 m (2.99x iSAM2), preint 0.210 (1.62x); with
# fixed_lag_relinearize_skip = 1: 0.147 / 0.126 m (1.00x / 0.97x).
LONG_SIM_SEED = 1
BATCH_WITHIN_ISAM2 = 1.2      # batch ATE / iSAM2 ATE on the same graph (measured 0.97 / 0.99; before 1.67 / 3.97)
LONG_FIXED_LAG_WITHIN_ISAM2 = 1.3  # fixed-lag ATE / iSAM2 ATE (measured 1.24 / 1.01 with stereo_row both, 1.00 / 0.97
# with left; before 2.99 / 1.62)


@pytest.fixture(scope="module")
def long_sim():
    cfg = load_config(ROOT / "configs" / "vislam_sim_preint.yaml", [f"seed={LONG_SIM_SEED}", "gtsam.compute_marginals=false"])
    data = load_vislam_dataset(cfg, ROOT)
    return data.sequence, data.ground_truth, cfg


@pytest.fixture(scope="module")
def long_sim_isam2(long_sim):
    from app.vislam.smoothers import ViIsam2

    seq, gt, cfg = long_sim
    return {pre: _ate(seq, gt, ViIsam2("i", cfg.noise, cfg.gtsam, cfg.max_features_per_frame, pre).run(seq))
            for pre in (False, True)}


@pytest.mark.slow
@pytest.mark.parametrize("preint,init", [(False, "dead_reckoning"), (True, "dead_reckoning"), (False, "isam2")])
def test_batch_lm_reaches_the_isam2_minimum_on_the_long_simulation(long_sim, long_sim_isam2, preint, init):
    seq, gt, cfg = long_sim
    g = cfg.gtsam.model_copy(update={"batch_init": init})
    r = ViBatch("b", cfg.noise, g, cfg.max_features_per_frame, preint).run(seq)
    assert r.extra["cheirality_violations_final"] == 0, r.extra
    assert _ate(seq, gt, r) < BATCH_WITHIN_ISAM2 * long_sim_isam2[preint], (_ate(seq, gt, r), long_sim_isam2)
    if init == "dead_reckoning":  # this seed's first LM run flips landmarks: the retry must have been kept
        assert r.extra["lm_behind_factors_first"] > 0 and r.extra["lm_retry"] == "kept_retry", r.extra


@pytest.mark.slow
@pytest.mark.parametrize("preint", [False, True])
def test_fixed_lag_relinearises_before_marginalising_on_the_long_simulation(long_sim, long_sim_isam2, preint):
    from app.vislam.smoothers import ViFixedLag

    seq, gt, cfg = long_sim
    r = ViFixedLag("fl", cfg.noise, cfg.gtsam, cfg.max_features_per_frame, preint).run(seq)
    assert _ate(seq, gt, r) < LONG_FIXED_LAG_WITHIN_ISAM2 * long_sim_isam2[preint], (_ate(seq, gt, r), long_sim_isam2)


def test_graph_gating_and_the_ekf_use_the_one_stereo_projection(monkeypatch):
    """The smoothers' reprojection gate and the EKF's observation model both call factors.stereo.project."""
    import factors.stereo as stereo
    from app.vislam import smoothers
    from app.vislam.ekf import ViSlamEkf

    assert smoothers.project is stereo.project
    calls = []
    real = stereo.project

    def spy(*args):
        calls.append(args)
        return real(*args)

    monkeypatch.setattr(stereo, "project", spy)      # stereo_observation (the EKF's model) looks it up here
    monkeypatch.setattr(smoothers, "project", spy)   # the graphs' gate
    seq, gt = simulate(ViSimDatasetConfig(duration_s=2.0, num_landmarks=300), 3)
    smoothers.ViIsam2("isam2", _noise(), VislamGtsamConfig()).run(seq)
    gate_calls = len(calls)
    ViSlamEkf("ekf", _noise(), VislamEkfConfig()).run(seq)
    # the gate projects a frame's observations of landmarks in the graph in one call: more points than frames
    gate_points = sum(len(np.atleast_2d(args[2])) for args in calls[:gate_calls])
    assert gate_points > seq.num_frames and len(calls) - gate_calls >= seq.num_frames - 1


def test_each_estimator_is_timed_per_frame_and_the_batch_per_lm_iteration():
    """run_estimator times one step per frame for every estimator; the batch solve happens in finish and
    its iterations are timed one by one (as many times as LM iterated, together inside finish)."""
    from app.core.estimator import run_estimator
    from app.vislam.smoothers import ViFixedLag, ViIsam2

    seq, _ = simulate(ViSimDatasetConfig(duration_s=3.0, num_landmarks=300), 3)
    for est in (ViIsam2("isam2", _noise(), VislamGtsamConfig()), ViFixedLag("fl", _noise(), VislamGtsamConfig()),
                ViBatch("batch", _noise(), VislamGtsamConfig())):
        r = run_estimator(est, seq)
        assert len(r.step_s) == seq.num_frames and r.step_unit == "frame", est.name
    x = r.extra
    assert x["lm_iterations"] >= 2 and len(x["iteration_ms"]) == x["lm_iterations"], x
    assert sum(x["iteration_ms"]) <= 1e3 * r.finish_s


def _one_landmark_in_view(seq):
    """Frame 0's pose and a world point 20 m in front of its left camera, with its exact stereo pixels."""
    from factors.stereo import project
    T_w_i = seq.T_w_i0
    T_w_c = T_w_i @ seq.T_i_c
    m_w = T_w_c[:3, :3] @ np.array([1.0, 0.5, 20.0]) + T_w_c[:3, 3]
    z, _ = project(seq.calib.K_s, seq.T_c_i @ np.linalg.inv(T_w_i), m_w[None])
    return T_w_i, m_w, z[0]


@pytest.mark.parametrize("row", ["mean", "both", "left"])
def test_stereo_factor_row_gives_the_ekf_landmark_information(row):
    """The GTSAM stereo factor's landmark information (whitened Jacobian of the linearised factor) equals the
    EKF's 4-number model's with noise.stereo_row 'mean' or 'both' and its 3-number (uL, vL, uR) one with
    'left' (smaller: vR unused)."""
    from factors.stereo import stereo_observation
    from app.vislam.smoothers import _StereoBook
    from gtsam.symbol_shorthand import L, X
    from factors.gtsam_adapters import pose3
    seq, _ = simulate(ViSimDatasetConfig(duration_s=1.0, num_landmarks=50), 0)
    n = VislamNoiseConfig(sigma_px=2.0, stereo_row=row)
    book = _StereoBook(seq, n, VislamGtsamConfig(robust_kernel="none"))
    T_w_i, m_w, z = _one_landmark_in_view(seq)
    values = gtsam.Values()
    values.insert(X(0), pose3(T_w_i))
    values.insert(L(7), gtsam.Point3(*m_w))
    A, _ = book.factor(0, 7, z).linearize(values).jacobian()
    info_graph = A[:, 6:].T @ A[:, 6:]                      # keys (X, L): the landmark block
    _, _, H_m, _ = stereo_observation(seq.calib.K_s, seq.T_c_i, T_w_i, m_w[None], "report")
    info_ekf = H_m[0].T @ H_m[0] / n.sigma_px**2
    info_left = H_m[0, :3].T @ H_m[0, :3] / n.sigma_px**2       # rows uL, vL, uR
    if row in ("mean", "both"):
        np.testing.assert_allclose(info_graph, info_ekf, rtol=1e-7, atol=1e-9 * np.abs(info_ekf).max())
    else:
        np.testing.assert_allclose(info_graph, info_left, rtol=1e-7, atol=1e-9 * np.abs(info_left).max())
        assert np.trace(info_graph) < np.trace(info_ekf) * (1 - 1e-3)


@pytest.mark.parametrize("reference", ["initial", "estimate"])
def test_factor_gate_reference(reference):
    """An observation of a landmark whose initial triangulation is 10 m off: gated against the initial value,
    a factor when gated against the solver's (here: exact) current estimate."""
    from app.vislam.smoothers import _StereoBook
    seq, _ = simulate(ViSimDatasetConfig(duration_s=1.0, num_landmarks=50), 0)
    book = _StereoBook(seq, _noise(), VislamGtsamConfig(factor_gate_reference=reference))
    T_w_i, m_w, z = _one_landmark_in_view(seq)
    book.in_graph.add(7)
    book.landmark_init[7] = m_w + np.array([0.0, 10.0, 0.0])
    graph = gtsam.NonlinearFactorGraph()
    book.frame(0, np.array([7]), z[None], lambda k: T_w_i, graph, gtsam.Values(), lambda j: m_w)
    assert graph.size() == (1 if reference == "estimate" else 0)
    assert book.stats["gated_observations"] == (0 if reference == "estimate" else 1)


# gtsam.isam2_final_relinearizations on a 4 s noisy simulation with relinearize_threshold 1.0 (the incremental
# estimate stops short): measured graph error 3953.83 incremental, 3920.9566 after 3 final updates, 3920.9563 LM's
# optimum of the same graph started there (relative gaps 8.4e-3 and 9e-8)
FINAL_AT_OPTIMUM_REL = 1e-6   # converged: within this fraction of LM's optimum (10x the measured 9e-8)
INCREMENTAL_GAP_REL = 1e-3    # the incremental estimate is this far above it, or the test shows nothing


def _lm_optimum_error(graph, values) -> float:
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-10)
    p.setAbsoluteErrorTol(0.0)
    p.setMaxIterations(200)
    return graph.error(gtsam.LevenbergMarquardtOptimizer(graph, values, p).optimize())


def test_isam2_final_relinearizations_reach_the_optimum_of_its_graph():
    from app.vislam.smoothers import ViIsam2

    seq, _ = simulate(ViSimDatasetConfig(duration_s=4.0, num_landmarks=300, initial_pose="ground_truth"), 3)
    errors, optima = {}, {}
    for n in (0, 20):
        est = ViIsam2("i", _noise(), VislamGtsamConfig(relinearize_threshold=1.0, isam2_final_relinearizations=n))
        r = est.run(seq)
        assert (r.extra["final_relinearizations"] == 0) if n == 0 else (1 <= r.extra["final_relinearizations"] <= n)
        errors[n] = est.full_graph.error(est.final_values)
        optima[n] = _lm_optimum_error(est.full_graph, est.final_values)
    assert errors[0] - optima[0] > INCREMENTAL_GAP_REL * optima[0], (errors, optima)
    assert errors[20] - optima[20] < FINAL_AT_OPTIMUM_REL * optima[20], (errors, optima)


def test_the_batch_iSAM2_pass_ignores_final_relinearizations():
    """The batch's iSAM2 pass gives LM its start and its gate reference; LM converges from it, so the key is
    not applied there (the batch result is the same with and without it)."""
    seq, _ = simulate(ViSimDatasetConfig(duration_s=2.0, num_landmarks=200, initial_pose="ground_truth"), 3)
    runs = [ViBatch("b", _noise(), VislamGtsamConfig(batch_init="isam2", relinearize_threshold=1.0,
                                                      isam2_final_relinearizations=n)).run(seq) for n in (0, 20)]
    assert np.array_equal(runs[0].poses, runs[1].poses)

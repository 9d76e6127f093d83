"""EKF prediction vs closed-form constant-twist integration; short simulated run: EKF and graphs beat DR."""
import dataclasses

import numpy as np
import pytest

from app.vislam.config import ViSimDatasetConfig, VislamEkfConfig, VislamGtsamConfig, VislamNoiseConfig
from app.vislam.data.simulator import simulate
from app.vislam.ekf import DeadReckoning, ViSlamEkf
from app.vislam.smoothers import ViBatch, ViIsam2
from app.core.consistency import nees_band
from app.core.trajectory_metrics import ate
from app.vislam.pipeline import POSE_DOF, ground_truth_in_estimate_world, pose_nees
from factors.se3 import adjoint, curly_hat, exp_se3, inv_se3
from factors.stereo import stereo_observation
from scipy.linalg import expm


def test_prediction_matches_constant_twist():
    seq, _ = simulate(ViSimDatasetConfig(duration_s=2.0, num_landmarks=10), 0)
    u = np.array([5.0, 0.2, -0.1, 0.01, -0.02, 0.3])
    n = seq.num_frames
    seq = dataclasses.replace(seq, linear_velocity_mps=np.tile(u[:3], (n, 1)), angular_velocity_radps=np.tile(u[3:], (n, 1)))
    p = VislamNoiseConfig()
    r = DeadReckoning("dr", p).run(seq)
    t = seq.stamps_s[-1]
    assert np.allclose(r.poses[-1], seq.T_w_i0 @ exp_se3(t * u), atol=1e-9)
    # covariance: closed form of Sigma' = A Sigma A^T + W with A = expm(-tau curly_hat(u))
    tau = seq.stamps_s[1] - seq.stamps_s[0]
    A = expm(-tau * curly_hat(u))
    assert np.allclose(A, adjoint(exp_se3(-tau * u)), atol=1e-12)
    P = r.pose_covs[0].copy()
    W = np.diag(np.r_[np.full(3, (tau * p.motion_sigma_v_mps) ** 2), np.full(3, (tau * p.motion_sigma_w_radps) ** 2)])
    for _ in range(n - 1):
        P = A @ P @ A.T + W
    assert np.allclose(r.pose_covs[-1], P, rtol=1e-6)


IMPROVEMENT = 1.4  # visual constraints must remove 30% of the drift (measured 2.86x iSAM2, 1.95x batch)
# the preintegration graph uses the body velocities only for its initial velocity; its raw IMU (accel bias 0.05 m/s^2,
# random walk) is a weaker motion source than those velocities, so it is held to less (measured 2.55x)
PREINT_IMPROVEMENT = 1.2


def _short_run():
    seq, gt = simulate(ViSimDatasetConfig(duration_s=12.0, num_landmarks=600, max_features_per_frame=60,
                                   velocity_noise_mps=0.3, velocity_noise_radps=0.01, initial_pose="ground_truth"), 3)
    return seq, gt, _noise(1.0)


def _noise(sigma_px, sigma_v_mps=0.3, sigma_w_radps=0.01, **kw):
    return VislamNoiseConfig(sigma_px=sigma_px, motion_sigma_v_mps=sigma_v_mps, motion_sigma_w_radps=sigma_w_radps, **kw)


def _truth(seq, gt):
    """Ground-truth poses and landmarks in the estimators' world (the gauge of the sequence's initial pose)."""
    return ground_truth_in_estimate_world(seq, gt)


def _ate(seq, gt, r):
    return ate(r.stamps_s, r.poses, gt.stamps_s, _truth(seq, gt)[0])["rmse_m"]


def test_graphs_beat_dead_reckoning():
    seq, gt, noise = _short_run()
    g = VislamGtsamConfig()
    dr = _ate(seq, gt, DeadReckoning("dr", noise).run(seq))
    for est, gain in ((ViIsam2("isam2", noise, g), IMPROVEMENT), (ViBatch("batch", noise, g), IMPROVEMENT),
                      (ViIsam2("isam2_preint", noise, g, None, True), PREINT_IMPROVEMENT)):
        e = _ate(seq, gt, est.run(seq))
        assert e * gain < dr, (est.name, e, dr)


# The EKF initialises each landmark from ONE stereo frame with the linearised triangulation covariance;
# at 20-60 m (disparity 6-19 px) that Gaussian is skewed and the linearisation error is not in the
# model. Inflating the filter's pixel sigma by this factor over the true 1 px absorbs it for Cartesian
# landmarks (measured NEES 6.56 at 1.5x over the 4 seeds below; docs/vislam.md).
PIXEL_NOISE_INFLATION = 1.5
# The EKF must remove at least this fraction of dead reckoning's mean ATE over the seeds (measured 27 %:
# Cartesian 0.153 vs DR 0.210 m).
EKF_MIN_GAIN = 0.15
NEES_SEEDS = (0, 1, 2, 3)


def _seeded_runs(sigma_px, **ekf_kw):
    out = []
    for seed in NEES_SEEDS:
        seq, gt = simulate(ViSimDatasetConfig(duration_s=12.0, num_landmarks=600, max_features_per_frame=60,
                                              velocity_noise_mps=0.3, velocity_noise_radps=0.01), seed)
        noise = _noise(sigma_px)
        out.append((seq, gt, DeadReckoning("dr", noise).run(seq),
                    ViSlamEkf("ekf", noise, VislamEkfConfig(**ekf_kw)).run(seq)))
    return out


# "exact" = round-off of the closed-form log/exp of the interval twists (~1e-6 m over 6 s, measured 3.6e-6);
# a real error (wrong sign/frame) gives centimetres after one frame.
EXACT_POS_M = 1e-5
EXACT_ROT = 1e-7
EXACT_LANDMARK_M = 1e-4  # landmarks up to 60 m away: depth error ~ (Z^2 / f b) * pose round-off


@pytest.mark.parametrize("pose_error,iterations", [("invariant", 1), ("report", 1), ("invariant", 3)])
def test_ekf_noise_free_tracks_ground_truth_exactly(pose_error, iterations):
    """No pixel/velocity noise, no outliers: poses and landmarks must match ground truth."""
    seq, gt = simulate(ViSimDatasetConfig(duration_s=6.0, num_landmarks=400, max_features_per_frame=40,
                                   sigma_px=1e-9, outlier_prob=0.0, velocity_noise_mps=0.0, velocity_noise_radps=0.0), 1)
    gt_T, gt_L = _truth(seq, gt)
    r = ViSlamEkf("ekf", _noise(1e-3, 1e-3, 1e-4),
                  VislamEkfConfig(pose_error=pose_error, iterations=iterations)).run(seq)
    assert r.extra["updates_used"] > 1000 and r.extra["gated_observations"] == 0
    pos_err = np.linalg.norm(r.poses[:, :3, 3] - gt_T[:, :3, 3], axis=1)
    rot_err = np.linalg.norm(r.poses[:, :3, :3] - gt_T[:, :3, :3], axis=(1, 2))
    assert pos_err.max() < EXACT_POS_M and rot_err.max() < EXACT_ROT
    lm = np.array([r.landmarks[j] - gt_L[j] for j in r.landmarks])
    assert np.abs(lm).max() < EXACT_LANDMARK_M


# The NEES is averaged over the seeds and over the steps of each run. The steps are correlated: the integrated
# autocorrelation time of the per-step NEES is 24-37 steps of 120 (measured on the runs below), i.e. 3.3-5.1
# independent samples per run; the band is the chi-square band of that many samples (the lower value, so
# the band is the wider one): [4.25, 8.07] for 4 seeds. The per-step band of the 4-seed average
# ([3.10, 9.84]) would accept the inverse-depth filter's 9.42.
EFFECTIVE_SAMPLES_PER_RUN = 3


def _time_averaged_nees(runs) -> tuple[float, float, float]:
    nees = np.mean([pose_nees(r.poses[1:], _truth(s, g)[0][1:], r.pose_covs[1:]) for s, g, _, r in runs], axis=0)
    lo, hi = nees_band(POSE_DOF, len(runs) * EFFECTIVE_SAMPLES_PER_RUN)
    return float(nees.mean()), lo, hi


def test_ekf_consistent_and_beats_dead_reckoning():
    """Cartesian landmarks at 1.5x pixel sigma: the seed- and time-averaged NEES inside the band of its
    effective sample count (measured 6.56 in [4.20, 8.11]); mean ATE clearly below dead reckoning."""
    runs = _seeded_runs(PIXEL_NOISE_INFLATION * 1.0, landmark_param="cartesian")
    nees, lo, hi = _time_averaged_nees(runs)
    assert lo < nees < hi, (nees, lo, hi)
    dr = np.mean([_ate(s, g, d) for s, g, d, _ in runs])
    ekf = np.mean([_ate(s, g, r) for s, g, _, r in runs])
    assert ekf < (1 - EKF_MIN_GAIN) * dr, (ekf, dr)


@pytest.mark.xfail(strict=True, reason="measured NEES 9.84 with the default noise.stereo_row 'left' (9.42 with "
                   "'both', the simulator's independent-row noise model; 4 seeds, 12 s, 1.5x pixel sigma) above the "
                   "band [4.20, 8.11]: the default inverse-depth VI EKF is overconfident (docs/vislam.md, open item)")
def test_default_inverse_depth_ekf_is_consistent():
    """The default filter (inverse-depth landmarks, invariant error) on the same runs: lower ATE than the
    Cartesian one (0.114 vs 0.152 m with 'left', 0.111 vs 0.153 with 'both'; DR 0.210) but not consistent yet."""
    runs = _seeded_runs(PIXEL_NOISE_INFLATION * 1.0)
    nees, lo, hi = _time_averaged_nees(runs)
    assert lo < nees < hi, (nees, lo, hi)


# Scale bias with EXACT velocities (filter told sigma_v 0.3 m/s, so vision dominates), no outliers, 12 s.
# The Cartesian single-frame triangulation is skewed/biased at 20-60 m (depth ~ 1/disparity): the
# trajectory comes out short by SCALE_BIAS_CARTESIAN_MIN or more (measured +0.60 %); the inverse-depth
# landmark (linear in the pixels, exact Gaussian prior) must stay within SCALE_BIAS_MAX of 1 (measured
# +0.16 %: the rest is the EKF's update linearisation, it shrinks with sigma_px^2) and remove most of the
# Cartesian bias (SCALE_BIAS_RATIO). 30 s runs, 4 seeds: Cartesian +0.64..0.72 %, inverse depth +0.07..0.16 %.
SCALE_BIAS_CARTESIAN_MIN = 0.004
SCALE_BIAS_MAX = 0.0025
SCALE_BIAS_RATIO = 0.4
BIAS_SEEDS = (1, 2, 3)  # seeds 1-3 measured: Cartesian median +0.58 %, inverse depth +0.12 %


def _sim3_scale(P, G):
    """Umeyama scale s with s * est ~ GT (s > 1: the estimate is too short)."""
    A, B = P[:, :3, 3], G[:, :3, 3]
    A0, B0 = A - A.mean(0), B - B.mean(0)
    U, S, Vt = np.linalg.svd(B0.T @ A0 / len(A))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    return float((S * np.diag(D)).sum() / A0.var(0).sum())


@pytest.mark.slow
def test_inverse_depth_removes_scale_bias():
    """Medians over seeds: single realisations scatter (seeds 1..6, 12 s: Cartesian +0.20..+0.65 %, median
    +0.53 %; inverse depth -0.38..+0.36 %, median +0.13 %)."""
    s = {"cartesian": [], "inverse_depth": []}
    for seed in BIAS_SEEDS:
        seq, gt = simulate(ViSimDatasetConfig(duration_s=12.0, num_landmarks=800, outlier_prob=0.0,
                                   velocity_noise_mps=0.0, velocity_noise_radps=0.0), seed)
        for lp in s:
            # the simulator draws independent noise on all four numbers: "both" is its exact model
            ekf = ViSlamEkf("ekf", _noise(1.0, stereo_row="both"),
                            VislamEkfConfig(landmark_param=lp, max_depth_m=1e3))
            s[lp].append(_sim3_scale(ekf.run(seq).poses,
                                     _truth(seq, gt)[0]) - 1)
    med = {lp: float(np.median(v)) for lp, v in s.items()}
    assert med["cartesian"] > SCALE_BIAS_CARTESIAN_MIN, s
    assert abs(med["inverse_depth"]) < SCALE_BIAS_MAX, s
    assert abs(med["inverse_depth"]) < SCALE_BIAS_RATIO * med["cartesian"], s

# ---- the EXECUTED observation Jacobian of the VI EKF vs central differences at a perturbed state ----
# Central differences through the filter's own retraction (its error coordinates); step in m, rad and
# inverse-depth units. Tolerance relative to the largest entry of each block (pixel Jacobians are
# O(1e1..1e4)); the truncation error is O(eps^2) (measured agreement < 1e-7 relative).
FD_EPS = 1e-6
H_REL_TOL = 1e-5
# the state is moved this far from the filter's own estimate before linearising (not the truth, so a
# wrong H would not be hidden by a zero residual): pose [m]*3 + [rad]*3, Cartesian landmarks [m],
# inverse-depth landmarks relative to rho and absolute in (alpha, beta)
PERTURB_POSE = np.r_[np.full(3, 0.3), np.full(3, 0.02)]
PERTURB_LANDMARK_M = 0.5
PERTURB_RHO_REL = 0.1
PERTURB_ALPHA_BETA = 0.01
WARMUP_FRAMES = 10
# the update reproduced from the spied H: round-off of the same algebra in a different order
UPDATE_REPRO_TOL = 1e-9
# the information form inverts the prior covariance (condition number up to ~1e8 here): its round-off
# is larger than the Kalman form's
INFO_FORM_TOL = 1e-6


STEREO_ROW_MODELS = ("left", "mean", "both")


def _measured(z, row):
    """The measurement of ``noise.stereo_row`` from (uL, vL, uR, vR) (..., 4), written out here (independent of
    factors.stereo): (uL, vL, uR), (uL, (vL + vR) / 2, uR) or all four."""
    z = np.asarray(z)
    if row == "left":
        return z[..., :3]
    if row == "mean":
        return np.stack([z[..., 0], 0.5 * (z[..., 1] + z[..., 3]), z[..., 2]], axis=-1)
    return z


def _row_variances_px2(sigma_px, row):
    """Noise variances [px^2] of ``_measured``'s numbers for independent sigma_px on each of the 4 pixels."""
    return sigma_px**2 * {"left": np.ones(3), "mean": np.array([1.0, 0.5, 1.0]), "both": np.ones(4)}[row]


def _pixels(calib, T_c_i, T_w_i, m, row="both"):
    """The measured numbers (``_measured``) of one world point, written out here (independent of factors.stereo)."""
    p_c = (T_c_i @ inv_se3(T_w_i) @ np.r_[m, 1.0])[:3]
    u = calib.fx_px * p_c[0] / p_c[2] + calib.cx_px
    v = calib.fy_px * p_c[1] / p_c[2] + calib.cy_px
    return _measured(np.array([u, v, u - calib.fx_px * calib.baseline_m / p_c[2], v]), row)


def _filter_before_update(pose_error, landmark_param, row="both"):
    """A VI EKF after WARMUP_FRAMES noisy frames, its state perturbed, predicted to the next frame; returns
    (filter, slots of the active landmarks observed in that frame, their measurements)."""
    seq, _ = simulate(ViSimDatasetConfig(duration_s=3.0, num_landmarks=400, max_features_per_frame=40,
                               outlier_prob=0.0, velocity_noise_mps=0.3, velocity_noise_radps=0.01), 2)
    ekf = ViSlamEkf("ekf", _noise(1.0, stereo_row=row), VislamEkfConfig(pose_error=pose_error, landmark_param=landmark_param,
                                                        gate_probability=1.0, posterior_check=False))
    frames = list(seq)
    ekf.start(seq)
    for k in range(WARMUP_FRAMES):
        ekf.step(k, frames[k])
    rng = np.random.default_rng(5)
    ekf.T_w_i = exp_se3(rng.normal(0.0, PERTURB_POSE)) @ ekf.T_w_i
    n = len(ekf.act_ids)
    if landmark_param == "inverse_depth":
        ekf.act_y = ekf.act_y + np.c_[rng.normal(0, PERTURB_ALPHA_BETA, (n, 2)),
                                      ekf.act_y[:, 2] * rng.normal(0, PERTURB_RHO_REL, n)]
    else:
        ekf.act_y = ekf.act_y + rng.normal(0, PERTURB_LANDMARK_M, (n, 3))
    ekf.act_mean = ekf.points(ekf.act_y, ekf.act_Ra, ekf.act_ta)
    f = frames[WARMUP_FRAMES]
    ekf.predict(f.stamp_s - frames[WARMUP_FRAMES - 1].stamp_s, frames[WARMUP_FRAMES - 1].twist)
    slot_of = {int(j): s for s, j in enumerate(ekf.act_ids)}
    slots = np.array([slot_of.get(int(j), -1) for j in f.obs_ids])
    obs = slots >= 0
    assert obs.sum() >= 10  # enough observations to make the comparison meaningful
    return ekf, slots[obs], f.obs_z[obs], seq


def _numeric_H(ekf, seq, T_prior, lm_prior, slot):
    """d z / d (pose error, landmark-state error of ``slot``) by central differences of the filter's own
    retraction followed by the written-out projection."""
    D = 6 + 3 * len(lm_prior[0])
    idx = np.r_[np.arange(6), 6 + 3 * slot + np.arange(3)]

    def h(d):
        dx = np.zeros(D)
        dx[idx] = d
        T, (y, Ra, ta) = ekf.retract(T_prior, lm_prior, dx)
        m = ekf.points(y[slot:slot + 1], Ra[slot:slot + 1], ta[slot:slot + 1])[0]
        return _pixels(seq.calib, seq.T_c_i, T, m, ekf.noise.stereo_row)

    cols = []
    for i in range(9):
        d = np.zeros(9)
        d[i] = FD_EPS
        cols.append((h(d) - h(-d)) / (2 * FD_EPS))
    J = np.stack(cols, axis=1)
    return J[:, :6], J[:, 6:]


def _rel_error(H, H_num):
    return float(np.abs(H - H_num).max() / np.abs(H_num).max())


def _executed_update(monkeypatch, pose_error, landmark_param, row="both"):
    """Run the filter's update with spies on ``observe`` (what the update linearises with) and on the
    factors.stereo function it must call; returns everything the checks need."""
    import app.vislam.ekf as ekf_module

    ekf, sl, zu, seq = _filter_before_update(pose_error, landmark_param, row)
    model_calls, observe_calls = [], []
    real_model, real_observe = ekf_module.stereo_observation, ekf.observe

    def model_spy(*args):
        out = real_model(*args)
        model_calls.append((args, out))
        return out

    def observe_spy(*args):
        out = real_observe(*args)
        observe_calls.append(out)
        return out

    monkeypatch.setattr(ekf_module, "stereo_observation", model_spy)
    monkeypatch.setattr(ekf, "observe", observe_spy)
    prior = dict(T=ekf.T_w_i.copy(), lm=(ekf.act_y.copy(), ekf.act_Ra.copy(), ekf.act_ta.copy()), P=ekf.P.copy())
    ekf.update(sl, zu)
    return ekf, sl, seq, prior, model_calls, observe_calls


@pytest.mark.parametrize("row", STEREO_ROW_MODELS)
@pytest.mark.parametrize("landmark_param", ["inverse_depth", "cartesian"])
@pytest.mark.parametrize("pose_error", ["invariant", "report"])
def test_executed_observation_jacobian_matches_central_differences(monkeypatch, pose_error, landmark_param, row):
    ekf, sl, seq, prior, model_calls, observe_calls = _executed_update(monkeypatch, pose_error, landmark_param, row)
    # the update linearised once (iterations 1) through factors.stereo.stereo_observation, with this error form
    assert len(observe_calls) == 1 and len(model_calls) == 1
    assert model_calls[0][0][4] == pose_error
    Hp, Hl, r, front = observe_calls[0]
    assert front.all()
    m_rows = len(_row_variances_px2(1.0, row))
    assert Hp.shape[1] == Hl.shape[1] == r.shape[1] == m_rows
    # the pose block is the factor function's 4-row one, mapped to the measured rows
    assert np.allclose(Hp, _measured(model_calls[0][1][1].transpose(0, 2, 1), row).transpose(0, 2, 1),
                       rtol=0.0, atol=UPDATE_REPRO_TOL)
    assert np.abs(r).max() > 1.0  # perturbed state: residuals of pixels, not zero
    for j, s in enumerate(sl):
        Hp_num, Hl_num = _numeric_H(ekf, seq, prior["T"], prior["lm"], s)
        assert _rel_error(Hp[j], Hp_num) < H_REL_TOL, (j, _rel_error(Hp[j], Hp_num))
        assert _rel_error(Hl[j], Hl_num) < H_REL_TOL, (j, _rel_error(Hl[j], Hl_num))
    # ... and the update's result is the Kalman update with exactly these H and r (gating and the
    # posterior check are off): the executed H is the one tested above
    P0, k = prior["P"], len(sl)
    H = np.zeros((m_rows * k, P0.shape[0]))
    for j, s in enumerate(sl):
        H[m_rows * j:m_rows * (j + 1), :6] = Hp[j]
        H[m_rows * j:m_rows * (j + 1), 6 + 3 * s:9 + 3 * s] = Hl[j]
    R = np.diag(np.tile(_row_variances_px2(ekf.noise.sigma_px, row), k))
    S = H @ P0 @ H.T + R
    K = P0 @ H.T @ np.linalg.inv(S)
    T1, lm1 = ekf.retract(prior["T"], prior["lm"], K @ r.reshape(-1))
    P1 = P0 - K @ S @ K.T
    assert np.abs(ekf.T_w_i - T1).max() < UPDATE_REPRO_TOL
    assert np.abs(ekf.act_mean - ekf.points(*lm1)).max() < UPDATE_REPRO_TOL * 1e3  # metres at up to 60 m
    assert np.abs(ekf.P - P1).max() < UPDATE_REPRO_TOL * np.abs(P0).max()
    # ... and the information form of the same linear-Gaussian update (an independent solution)
    info = np.linalg.inv(P0) + H.T @ np.linalg.solve(R, H)
    P_info = np.linalg.inv(info)
    dx_info = P_info @ H.T @ np.linalg.solve(R, r.reshape(-1))
    T2, _ = ekf.retract(prior["T"], prior["lm"], dx_info)
    assert np.abs(ekf.T_w_i - T2).max() < INFO_FORM_TOL
    assert np.abs(ekf.P - P_info).max() < INFO_FORM_TOL * np.abs(P0).max()


@pytest.mark.parametrize("landmark_param", ["inverse_depth", "cartesian"])
def test_mean_row_update_carries_the_four_number_information(monkeypatch, landmark_param):
    """'mean' (3 numbers, sigma / sqrt(2) on the row) and 'both' (4 independent numbers) give the same
    linear-Gaussian update (the model predicts vL = vR); 'left' (vR's information dropped) a different one."""
    out = {}
    for row in STEREO_ROW_MODELS:
        ekf = _executed_update(monkeypatch, "invariant", landmark_param, row)[0]
        out[row] = (ekf.T_w_i, ekf.P)
    assert np.abs(out["mean"][0] - out["both"][0]).max() < INFO_FORM_TOL
    assert np.abs(out["mean"][1] - out["both"][1]).max() < INFO_FORM_TOL * np.abs(out["both"][1]).max()
    assert np.abs(out["left"][1] - out["both"][1]).max() > 100 * INFO_FORM_TOL * np.abs(out["both"][1]).max()


@pytest.mark.parametrize("landmark_param", ["inverse_depth", "cartesian"])
@pytest.mark.parametrize("pose_error", ["invariant", "report"])
def test_jacobian_check_catches_a_wrong_jacobian(monkeypatch, pose_error, landmark_param):
    """Control: the plausible mistakes (the other error form's pose block; the landmark block without the
    chain through the landmark parametrisation, or with the wrong sign) fail the same comparison."""
    ekf, sl, seq, prior, model_calls, observe_calls = _executed_update(monkeypatch, pose_error, landmark_param)
    Hp, Hl, _, _ = observe_calls[0]
    (K_s, T_c_i, T_w_i, m, _), _ = model_calls[0]
    other = "report" if pose_error == "invariant" else "invariant"
    _, Hp_other, Hw, _ = stereo_observation(K_s, T_c_i, T_w_i, m, other)
    wrong_l = Hw if landmark_param == "inverse_depth" else -Hl
    j, s = 0, sl[0]
    Hp_num, Hl_num = _numeric_H(ekf, seq, prior["T"], prior["lm"], s)
    assert _rel_error(Hp_other[j], Hp_num) > 100 * H_REL_TOL
    assert _rel_error(wrong_l[j], Hl_num) > 100 * H_REL_TOL

"""Stereo track errors as AR(1) in the graphs (gtsam.track_error_model 'ar1', factors/stereo_ar1.py): the stereo
residual against GTSAM's GenericStereoFactor3D, the prewhitened factor's Jacobians against central differences,
the factor bookkeeping of the graphs, and a simulated drive with AR(1) pixel errors. Ground truth enters only the
evaluation (the position error), never an estimator."""
import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import L, X

from app.core.estimator import run_estimator
from app.vislam.config import ViSimDatasetConfig, VislamGtsamConfig, VislamNoiseConfig
from app.vislam.data.simulator import simulate
from app.vislam.pipeline import ground_truth_in_estimate_world
from app.vislam.smoothers import ViBatch, ViIsam2, stereo_noise_model
from factors.stereo_ar1 import calib_tuple, prewhitened_stereo_factor, prewhitened_stereo_residual, stereo_residual

K = gtsam.Cal3_S2Stereo(718.9, 718.9, 0.0, 607.2, 185.2, 0.537)  # KITTI-like rectified pair
T_I_C = gtsam.Pose3(gtsam.Rot3.Ypr(-1.571, 0.01, -1.571), np.array([1.1, -0.3, 0.8])).matrix()  # camera z forward
RHO = 0.9
# the residual is the same arithmetic as GTSAM's in another order: agreement to rounding of ~1e3 px values
RESIDUAL_ABS_TOL_PX = 1e-9
# analytic vs GTSAM's analytic Jacobian of the single-frame residual (entries up to ~1e3 px per rad / m)
JACOBIAN_VS_GTSAM_ABS_TOL = 1e-8
# central differences with step 1e-6: truncation ~h^2 * third derivative (~1e3) and rounding ~1e-10 / h on
# residuals of ~1e2 px: 1e-5 px per unit holds both, relative to entries up to ~1e3
NUMERIC_STEP = 1e-6
NUMERIC_ABS_TOL = 1e-5
# a state the tests linearise at: a pose pair one frame apart and points 5-60 m in front of the second camera
N_POINTS = 12


def _state(rng):
    T1 = gtsam.Pose3(gtsam.Rot3.Ypr(*rng.normal(0, 0.2, 3)), rng.normal(0, 3.0, 3))
    T2 = T1.compose(gtsam.Pose3(gtsam.Rot3.Ypr(*rng.normal(0, 0.03, 3)), np.array([1.0, 0.05, 0.02])
                                + rng.normal(0, 0.05, 3)))
    cam2 = T2.compose(gtsam.Pose3(T_I_C))
    pts = [cam2.transformFrom(np.array([rng.uniform(-8, 8), rng.uniform(-3, 3), rng.uniform(5, 60)]))
           for _ in range(N_POINTS)]
    return T1, T2, pts


def _measured(T, m, rng):
    cam = gtsam.StereoCamera(T.compose(gtsam.Pose3(T_I_C)), K)
    s = cam.project(m)
    return np.array([s.uL(), s.uR(), s.v()]) + rng.normal(0, 1.0, 3)


def _gtsam_factor(z3, key_pose, key_landmark):
    return gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(*z3), gtsam.noiseModel.Unit.Create(3), key_pose,
                                       key_landmark, K, gtsam.Pose3(T_I_C))


def test_stereo_residual_is_gtsams_generic_stereo_factor():
    rng = np.random.default_rng(1)
    T1, T2, pts = _state(rng)
    Kt, T_c_i = calib_tuple(K), np.linalg.inv(T_I_C)
    for m in pts:
        z3 = _measured(T2, m, rng)
        f = _gtsam_factor(z3, X(1), L(0))
        v = gtsam.Values()
        v.insert(X(1), T2)
        v.insert(L(0), m)
        r, H_pose, H_m, front = stereo_residual(Kt, T_c_i, T2, m, z3)
        assert front
        np.testing.assert_allclose(r, f.unwhitenedError(v), atol=RESIDUAL_ABS_TOL_PX, rtol=0)
        A, _ = f.linearize(v).jacobian()  # unit noise: the Jacobian itself, GTSAM's [pose, point] columns
        np.testing.assert_allclose(np.hstack([H_pose, H_m]), A, atol=JACOBIAN_VS_GTSAM_ABS_TOL, rtol=0)


def _values(T1, T2, m):
    v = gtsam.Values()
    v.insert(X(0), T1)
    v.insert(X(1), T2)
    v.insert(L(0), m)
    return v


def test_prewhitened_factor_is_r_k_minus_rho_r_prev_from_gtsams_factors():
    rng = np.random.default_rng(2)
    T1, T2, pts = _state(rng)
    for m in pts:
        z_prev, z = _measured(T1, m, rng), _measured(T2, m, rng)
        v = _values(T1, T2, m)
        expected = _gtsam_factor(z, X(1), L(0)).unwhitenedError(v) - RHO * _gtsam_factor(z_prev, X(0), L(0)).unwhitenedError(v)
        f = prewhitened_stereo_factor(gtsam.noiseModel.Unit.Create(3), X(0), X(1), L(0), z_prev, z, RHO, K, T_I_C)
        np.testing.assert_allclose(f.unwhitenedError(v), expected, atol=RESIDUAL_ABS_TOL_PX, rtol=0)


def test_prewhitened_jacobians_match_central_differences_at_a_perturbed_state():
    rng = np.random.default_rng(3)
    T1, T2, pts = _state(rng)
    # perturbed away from the measurements' state, so the residual is not ~0
    T1 = T1.retract(rng.normal(0, 0.02, 6))
    T2 = T2.retract(rng.normal(0, 0.02, 6))
    for m in pts[:6]:
        z_prev, z = _measured(T1, m, rng), _measured(T2, m, rng)
        m = m + rng.normal(0, 0.3, 3)
        f = prewhitened_stereo_factor(gtsam.noiseModel.Unit.Create(3), X(0), X(1), L(0), z_prev, z, RHO, K, T_I_C)
        v = _values(T1, T2, m)
        A, _ = f.linearize(v).jacobian()
        num = np.zeros((3, 15))
        col = 0
        for key, dim in ((X(0), 6), (X(1), 6), (L(0), 3)):
            for i in range(dim):
                d = np.zeros(dim)
                d[i] = NUMERIC_STEP
                vp, vm = gtsam.Values(v), gtsam.Values(v)
                if dim == 6:  # GTSAM's Pose3 retraction: the right increment the factor's Jacobians are for
                    vp.update(key, v.atPose3(key).retract(d))
                    vm.update(key, v.atPose3(key).retract(-d))
                else:
                    vp.update(key, v.atPoint3(key) + d)
                    vm.update(key, v.atPoint3(key) - d)
                num[:, col] = (f.unwhitenedError(vp) - f.unwhitenedError(vm)) / (2 * NUMERIC_STEP)
                col += 1
        assert np.abs(num).max() > 1.0  # a real check: the Jacobian is not ~0
        np.testing.assert_allclose(A, num, atol=NUMERIC_ABS_TOL, rtol=0)


def test_a_point_behind_either_camera_gives_gtsams_constant_error_and_no_jacobian():
    rng = np.random.default_rng(4)
    T1, T2, pts = _state(rng)
    cam1 = T1.compose(gtsam.Pose3(T_I_C))
    behind = cam1.transformFrom(np.array([0.5, 0.2, -10.0]))
    z = np.array([600.0, 580.0, 190.0])
    v = _values(T1, T2, behind)
    expected = _gtsam_factor(z, X(0), L(0)).unwhitenedError(v)  # GTSAM without cheirality exceptions
    e, H_prev, H_pose, H_m, front = prewhitened_stereo_residual(calib_tuple(K), np.linalg.inv(T_I_C), T1, T2, behind,
                                                                z, z, RHO)
    assert not front
    np.testing.assert_allclose(e, expected, atol=RESIDUAL_ABS_TOL_PX, rtol=0)
    assert not (H_prev.any() or H_pose.any() or H_m.any())


# --- the graphs -------------------------------------------------------------------------------------------------

SIM_SIGMA_PX = 1.0


def _sim(rho: float, seed: int, duration_s: float):
    p = ViSimDatasetConfig(duration_s=duration_s, num_landmarks=400, max_features_per_frame=60, sigma_px=SIM_SIGMA_PX,
                           outlier_prob=0.0, pixel_noise_autocorrelation=rho, velocity_noise_mps=0.3,
                           velocity_noise_radps=0.01, initial_pose="ground_truth")
    return simulate(p, seed)


# the estimators are told the simulator's marginal pixel sigma and velocity noise (the same for both models)
NOISE = VislamNoiseConfig(sigma_px=SIM_SIGMA_PX, stereo_row="both", motion_sigma_v_mps=0.3, motion_sigma_w_radps=0.01)


def _graph_factors(est):
    g = est.graph if hasattr(est, "graph") else est.full_graph
    return [g.at(i) for i in range(g.size())]


@pytest.fixture(scope="module")
def short_sim():
    return _sim(RHO, 2, 3.0)


def test_default_is_white_and_rho_is_not_read_by_white_factors(short_sim):
    seq, _ = short_sim
    runs = []
    for g in (VislamGtsamConfig(), VislamGtsamConfig(track_autocorrelation=0.2)):
        est = ViIsam2("isam2", NOISE, g)
        runs.append((run_estimator(est, seq), _graph_factors(est)))
    assert VislamGtsamConfig().track_error_model == "white"
    (r0, f0), (r1, f1) = runs
    assert not any(isinstance(f, gtsam.CustomFactor) for f in f0)
    stereo = [f for f in f0 if isinstance(f, gtsam.GenericStereoFactor3D)]
    assert len(stereo) == r0.extra["stereo_factors"] > 0 and "prewhitened_stereo_factors" not in r0.extra
    np.testing.assert_array_equal(r0.poses, r1.poses)  # bit for bit


def test_ar1_bookkeeping_first_factor_of_a_track_is_marginal_later_ones_prewhitened(short_sim):
    seq, _ = short_sim
    g = VislamGtsamConfig(track_error_model="ar1", track_autocorrelation=RHO)
    est = ViIsam2("isam2", NOISE, g)
    res = run_estimator(est, seq)
    marginal, prew = {}, []
    for f in _graph_factors(est):
        if isinstance(f, gtsam.GenericStereoFactor3D):
            kx, kl = f.keys()
            marginal.setdefault(kl, []).append(gtsam.Symbol(kx).index())
        elif isinstance(f, gtsam.CustomFactor) and gtsam.Symbol(f.keys()[2]).chr() == ord("l"):
            kp, kx, kl = f.keys()
            assert gtsam.Symbol(kx).index() == gtsam.Symbol(kp).index() + 1  # consecutive frames
            prew.append((kl, gtsam.Symbol(kx).index()))
    assert len(prew) == res.extra["prewhitened_stereo_factors"] > 0
    assert sum(map(len, marginal.values())) + len(prew) == res.extra["stereo_factors"]
    frames = {}
    for kl, ks in marginal.items():
        frames.setdefault(kl, []).extend((k, "m") for k in ks)
    for kl, k in prew:
        frames.setdefault(kl, []).append((k, "p"))
    for kl, obs in frames.items():
        obs.sort()
        assert obs[0][1] == "m"  # a track starts with the marginal factor
        for (k0, _), (k1, kind) in zip(obs, obs[1:]):
            assert (kind == "p") == (k1 == k0 + 1)  # prewhitened exactly when the previous factor is frame k-1
    # the noise: marginal sigmas on the first factor, times sqrt(1 - rho^2) on the prewhitened ones
    s_white = stereo_noise_model(NOISE, VislamGtsamConfig()).noise().sigmas()
    s_ar1 = est.book.noise_ar1.noise().sigmas()
    np.testing.assert_allclose(s_ar1, s_white * np.sqrt(1 - RHO**2), rtol=1e-12)


# rho 0: the prewhitened factor IS the single-frame residual with the marginal sigma; the two graphs hold the same
# function (the batch's error at the same values agrees to rounding)
GRAPH_ERROR_REL_TOL = 1e-12
# and the same optimum: LM over a Python loop vs GTSAM's own, to its relative tolerance 1e-5
POSE_AGREE_M = 1e-4


def test_with_rho_zero_the_ar1_graph_is_the_white_graph(short_sim):
    seq, _ = short_sim
    w = ViBatch("batch", NOISE, VislamGtsamConfig())
    a = ViBatch("batch", NOISE, VislamGtsamConfig(track_error_model="ar1", track_autocorrelation=0.0))
    rw, ra = run_estimator(w, seq), run_estimator(a, seq)
    assert ra.extra["prewhitened_stereo_factors"] > 0
    for values in (w.values, a.values):
        ew, ea = w.graph.error(values), a.graph.error(values)
        assert abs(ew - ea) <= GRAPH_ERROR_REL_TOL * ew
    np.testing.assert_allclose(ra.poses[:, :3, 3], rw.poses[:, :3, 3], atol=POSE_AGREE_M, rtol=0)


CONTROL_SEEDS = (1, 2, 3, 4, 5)
CONTROL_DURATION_S = 8.0


def _position_rmse(res, seq, gt) -> float:
    T, _ = ground_truth_in_estimate_world(seq, gt)
    return float(np.sqrt(np.mean(np.sum((res.poses[:, :3, 3] - T[:, :3, 3]) ** 2, axis=1))))


@pytest.mark.slow
def test_ar1_graph_beats_the_white_graph_on_ar1_pixel_errors():
    """Batch on an 8 s simulated drive with AR(1) pixel errors (rho 0.9, marginal 1 px; both graphs told 1 px):
    the prewhitened graph's median position error over the seeds is below the white graph's (measured: white
    0.351 / 0.197 / 0.120 / 0.143 / 0.134 m, ar1 0.328 / 0.102 / 0.089 / 0.094 / 0.193 m, medians 0.143 / 0.102)."""
    white, ar1 = [], []
    for seed in CONTROL_SEEDS:
        seq, gt = _sim(RHO, seed, CONTROL_DURATION_S)
        white.append(_position_rmse(run_estimator(ViBatch("batch", NOISE, VislamGtsamConfig()), seq), seq, gt))
        g = VislamGtsamConfig(track_error_model="ar1", track_autocorrelation=RHO)
        ar1.append(_position_rmse(run_estimator(ViBatch("batch", NOISE, g), seq), seq, gt))
    assert np.median(ar1) < np.median(white), (white, ar1)

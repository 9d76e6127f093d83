"""GTSAM planar smoothers: noise models, odometry conversion, agreement with the EKF, iSAM2 vs batch."""
from __future__ import annotations

import gtsam
import numpy as np
import pytest
from gtsam.symbol_shorthand import X

from app.planar.config import (
    EkfEstimatorConfig,
    GtsamBatchEstimatorConfig,
    GtsamIsam2EstimatorConfig,
    PlanarNoiseConfig,
)
from app.planar.sequence import PlanarGroundTruth, PlanarSequence, PlanarStep
from app.planar.ekf import PlanarEKF
from app.planar.smoothers import PlanarGtsamBatch, PlanarGtsamISAM2
from factors import noise
from factors.planar import g, h, odometry_to_relative_pose, pose_cov_body_to_world, rot2, wrap_angle

# Noise-free data: both estimators must reproduce ground truth up to solver rounding / LM tolerances.
NOISE_FREE_ATOL = 1e-6
# Noise-free, so every linearisation point is the truth and the EKF's final marginals are the exact
# linear-Gaussian posterior — the smoother's marginals must match up to rounding (relative).
COV_RTOL = 1e-6
# iSAM2 (relinearisation threshold 1e-3 here) vs fully converged LM on the same noisy graph [m, rad].
ISAM2_VS_BATCH_ATOL = 1e-3
# Model variances are set from config floats: only rounding separates them.
VAR_RTOL = 1e-12

ANISO = PlanarNoiseConfig(motion_var=(0.09, 0.02, 0.004), meas_var=(0.05, 0.002), prior_var=(0.04, 0.01, 0.003))


_MODELS = {"ekf": EkfEstimatorConfig, "gtsam_batch": GtsamBatchEstimatorConfig,
           "gtsam_isam2": GtsamIsam2EstimatorConfig}


def _cfg(kind: str, **kw):
    return _MODELS[kind](name=kind, kind=kind, **kw)


def test_noise_model_variances_and_bearing_range_order():
    cfg = PlanarNoiseConfig(motion_var=(0.3, 0.3, 0.02), meas_var=(0.5, 0.001), prior_var=(1e-4, 1e-4, 1e-6))
    br = noise.gtsam_bearing_range_noise(cfg)
    np.testing.assert_allclose(br.sigmas() ** 2, [0.001, 0.5], rtol=VAR_RTOL)  # (bearing, range)
    odo = noise.gtsam_odometry_noise(cfg, 1.234)  # isotropic: heading does not matter
    np.testing.assert_allclose(odo.sigmas() ** 2, [0.3, 0.3, 0.02], rtol=VAR_RTOL)
    np.testing.assert_allclose(noise.gtsam_prior_noise(cfg).sigmas() ** 2, [1e-4, 1e-4, 1e-6], rtol=VAR_RTOL)
    np.testing.assert_allclose(np.diag(noise.motion_cov(cfg)), cfg.motion_var, rtol=VAR_RTOL)
    np.testing.assert_allclose(np.diag(noise.meas_cov(cfg)), cfg.meas_var, rtol=VAR_RTOL)
    np.testing.assert_allclose(np.diag(noise.prior_cov(cfg)), cfg.prior_var, rtol=VAR_RTOL)


def test_anisotropic_odometry_noise_is_rotated_into_the_end_pose_frame():
    theta = 0.9
    model = noise.gtsam_odometry_noise(ANISO, theta)
    cov = model.covariance()
    r = rot2(theta)
    np.testing.assert_allclose(cov[:2, :2], r.T @ np.diag(ANISO.motion_var[:2]) @ r, rtol=VAR_RTOL)
    np.testing.assert_allclose(cov[2, 2], ANISO.motion_var[2], rtol=VAR_RTOL)
    # at theta = pi/2 body x is world y: the variances swap
    np.testing.assert_allclose(np.diag(noise.gtsam_odometry_noise(ANISO, np.pi / 2).covariance()), [0.02, 0.09, 0.004], rtol=1e-9)


def test_between_factor_error_is_the_rotated_world_perturbation():
    """First-order claim behind gtsam_odometry_noise: a world perturbation (dp, dth) of X_j shows up
    in the BetweenFactor's unwhitened error as (R(theta_j)^T dp, dth)."""
    xi = np.array([1.0, 2.0, 0.4])
    u = np.array([0.3, 1.5, 0.5])
    xj = g(xi, u)
    rel = gtsam.Pose2(*odometry_to_relative_pose(u))
    f = gtsam.BetweenFactorPose2(X(0), X(1), rel, gtsam.noiseModel.Unit.Create(3))
    d = np.array([1e-5, -2e-5, 3e-5])
    vals = gtsam.Values()
    vals.insert(X(0), gtsam.Pose2(*xi))
    vals.insert(X(1), gtsam.Pose2(*(xj + d)))
    err = f.unwhitenedError(vals)
    np.testing.assert_allclose(err, np.r_[rot2(xj[2]).T @ d[:2], d[2]], atol=1e-9)  # O(|d|^2)


def test_odometry_conversion_matches_motion_model():
    rng = np.random.default_rng(4)
    for _ in range(20):
        xi = np.r_[rng.uniform(-5, 5, 2), rng.uniform(-np.pi, np.pi)]
        u = np.r_[rng.uniform(-np.pi, np.pi), rng.uniform(0, 3), rng.uniform(-np.pi, np.pi)]
        p = gtsam.Pose2(*xi).compose(gtsam.Pose2(*odometry_to_relative_pose(u)))
        expect = g(xi, u)
        np.testing.assert_allclose([p.x(), p.y()], expect[:2], atol=1e-12)
        assert wrap_angle(p.theta() - expect[2]) == pytest.approx(0.0, abs=1e-12)


def _sequence(num_steps: int, noisy: bool, seed: int) -> tuple[PlanarSequence, PlanarGroundTruth]:
    """A hand-built loop among 6 landmarks; every landmark visible every step (known association)."""
    rng = np.random.default_rng(seed)
    lms = np.array([[3.0, 4.0], [-2.0, 5.0], [6.0, -1.0], [0.5, -3.0], [-4.0, -2.0], [2.0, 1.5]])
    pose = np.array([0.0, 0.0, 0.3])
    gt, steps = [pose], []
    for k in range(num_steps):
        u = np.array([0.25, 0.6, 0.05])
        pose = g(pose, u)
        gt.append(pose)
        ids = np.arange(6) if k % 3 else np.arange(6)[k % 2 :: 2]  # some steps see fewer
        z = h(pose, lms[ids])
        u_meas = u.copy()
        if noisy:
            z = z + rng.normal(0, [0.05, 0.01], z.shape)
            z[:, 1] = wrap_angle(z[:, 1])
            u_meas = u + rng.normal(0, [0.01, 0.02, 0.01])
        steps.append(PlanarStep(u_meas, ids, z))
    return (PlanarSequence("hand", steps, np.arange(num_steps + 1.0), gt[0].copy()),
            PlanarGroundTruth(np.array(gt), {i: lms[i] for i in range(6)}))


def test_ekf_and_batch_agree_on_noise_free_run():
    seq, truth = _sequence(20, noisy=False, seed=0)
    ekf = PlanarEKF("ekf", _cfg("ekf"), ANISO).run(seq)
    batch = PlanarGtsamBatch("batch", _cfg("gtsam_batch", marginals="all"), ANISO).run(seq)
    for res in (ekf, batch):
        np.testing.assert_allclose(res.poses, truth.poses, atol=NOISE_FREE_ATOL)
        for lid, lm in truth.landmarks.items():
            np.testing.assert_allclose(res.landmarks[lid], lm, atol=NOISE_FREE_ATOL)
    np.testing.assert_allclose(ekf.poses[-1], batch.poses[-1], atol=NOISE_FREE_ATOL)
    # linear-Gaussian at the truth: filter's final marginals == smoother's final marginals. This
    # checks the odometry-noise rotation (anisotropic ANISO), the (bearing, range) order and the
    # body-to-world rotation of Pose2 marginals together.
    np.testing.assert_allclose(batch.pose_covs[-1], ekf.pose_covs[-1], rtol=COV_RTOL, atol=1e-12)
    for lid in truth.landmarks:
        np.testing.assert_allclose(batch.landmark_covs[lid], ekf.landmark_covs[lid], rtol=COV_RTOL, atol=1e-12)
    # step_s: one entry per step call; the LM iterations are timed apart, one entry each
    assert batch.step_unit == "step" and batch.step_s.shape == (seq.num_steps,)
    assert len(batch.extra["iteration_ms"]) == batch.extra["iterations"] >= 1
    assert batch.extra["final_error"] <= batch.extra["initial_error"]


def test_isam2_final_matches_batch_on_noisy_run():
    seq, truth = _sequence(40, noisy=True, seed=1)
    cfg = PlanarNoiseConfig(motion_var=(4e-4, 4e-4, 2e-4), meas_var=(0.0025, 1e-4))
    batch = PlanarGtsamBatch("b", _cfg("gtsam_batch", relative_error_tol=1e-10), cfg).run(seq)
    ticks = []
    isam = PlanarGtsamISAM2("i", _cfg("gtsam_isam2", relinearize_threshold=1e-3), cfg).run(seq, lambda: ticks.append(1))
    assert len(ticks) == seq.num_steps and isam.step_s.shape == (seq.num_steps,)
    d = isam.poses - batch.poses
    d[:, 2] = wrap_angle(d[:, 2])
    np.testing.assert_allclose(d, 0.0, atol=ISAM2_VS_BATCH_ATOL)
    for lid in batch.landmarks:
        np.testing.assert_allclose(isam.landmarks[lid], batch.landmarks[lid], atol=ISAM2_VS_BATCH_ATOL)
    online = np.array(isam.extra["online_poses"])
    assert online.shape == (seq.num_steps + 1, 3)
    np.testing.assert_allclose(online[-1], isam.poses[-1], atol=ISAM2_VS_BATCH_ATOL)  # last = smoothed
    np.testing.assert_allclose(online[0], seq.initial_pose)
    # the noisy run actually moved the estimate away from dead reckoning (the test is not vacuous)
    assert np.abs(batch.poses - truth.poses)[:, :2].max() < 0.3
    assert batch.extra["final_error"] < batch.extra["initial_error"]


def test_pose_marginal_is_rotated_to_world():
    """A lone prior with anisotropic world covariance at heading theta: the reported world-frame
    marginal must be that covariance; GTSAM's own (body-frame) marginal must be its rotation."""
    theta = 2.2
    cfg = PlanarNoiseConfig(prior_var=(0.5, 0.02, 0.01))
    seq = PlanarSequence("prior-only", [], np.zeros(1), np.array([1.0, -1.0, theta]))
    res = PlanarGtsamBatch("b", _cfg("gtsam_batch", marginals="all"), cfg).run(seq)
    np.testing.assert_allclose(res.pose_covs[0], np.diag(cfg.prior_var), rtol=1e-9, atol=1e-15)

    graph = gtsam.NonlinearFactorGraph()
    graph.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(1.0, -1.0, theta), noise.gtsam_prior_noise(cfg, theta)))
    vals = gtsam.Values()
    vals.insert(X(0), gtsam.Pose2(1.0, -1.0, theta))
    body = gtsam.Marginals(graph, vals).marginalCovariance(X(0))
    assert abs(body[0, 0] - 0.5) > 0.1  # body frame differs from world (the rotation matters)
    np.testing.assert_allclose(pose_cov_body_to_world(body, theta), np.diag(cfg.prior_var), rtol=1e-9, atol=1e-15)


@pytest.mark.parametrize("mode", ["final", "none"])
def test_marginal_modes(mode):
    seq, _ = _sequence(8, noisy=False, seed=0)
    res = PlanarGtsamISAM2("i", _cfg("gtsam_isam2", marginals=mode), ANISO).run(seq)
    if mode == "none":
        assert res.pose_covs is None and res.landmark_covs == {}
    else:
        assert np.all(np.isnan(res.pose_covs[:-1])) and np.all(np.isfinite(res.pose_covs[-1]))
        assert sorted(res.landmark_covs) == seq.landmark_ids


def test_landmark_seen_once_is_determined_in_isam2():
    """One range-bearing observation fixes a 2-D point: no IndeterminantLinearSystem."""
    seq, _ = _sequence(5, noisy=False, seed=0)
    extra = PlanarStep(np.array([0.0, 0.5, 0.0]), np.array([99]), np.array([[2.0, 0.3]]))
    seq = PlanarSequence("once", seq.steps + [extra], np.arange(7.0), seq.initial_pose)
    res = PlanarGtsamISAM2("i", _cfg("gtsam_isam2"), ANISO).run(seq)
    assert 99 in res.landmarks and np.all(np.isfinite(res.landmark_covs[99]))


def test_batch_init_from_isam2_reaches_same_optimum():
    seq, _ = _sequence(30, noisy=True, seed=2)
    cfg = PlanarNoiseConfig(motion_var=(4e-4, 4e-4, 2e-4), meas_var=(0.0025, 1e-4))
    common = {"relative_error_tol": 1e-10, "marginals": "none"}
    a = PlanarGtsamBatch("a", _cfg("gtsam_batch", **common), cfg).run(seq)
    b = PlanarGtsamBatch("b", _cfg("gtsam_batch", init="isam2", **common), cfg).run(seq)
    stiff = _cfg("gtsam_batch", init="isam2", init_relinearize_threshold=10.0, **common)  # never relinearises
    c = PlanarGtsamBatch("c", stiff, cfg).run(seq)
    assert b.extra["init_from"] == "isam2"
    np.testing.assert_allclose(b.poses, a.poses, atol=ISAM2_VS_BATCH_ATOL)
    # LM starts at the iSAM2 estimate: already at the optimum (dead reckoning starts 7x above it)
    assert b.extra["initial_error"] < 1.001 * a.extra["final_error"] < 0.2 * a.extra["initial_error"]
    # the init pass's own relinearisation threshold reaches it
    assert c.extra["initial_error"] != b.extra["initial_error"]


def test_bad_step_input_names_the_step():
    seq, _ = _sequence(3, noisy=False, seed=0)
    bad = PlanarStep(np.array([0.0, np.nan, 0.0]), np.array([0]), np.array([[1.0, 0.0]]))
    seq = PlanarSequence("bad", seq.steps + [bad], np.arange(5.0), seq.initial_pose)
    with pytest.raises(ValueError, match="bad step 3: odometry contains NaN"):
        PlanarGtsamBatch("b", _cfg("gtsam_batch"), ANISO).run(seq)
    with pytest.raises(ValueError, match="kind 'gtsam_isam2'"):
        PlanarGtsamISAM2("i", _cfg("gtsam_batch"), ANISO)

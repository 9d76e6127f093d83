"""Pose-graph SLAM in the RGB-D pipeline on the tiny synthetic config: every estimator gets metrics and
tracks for itself, the solvers optimise the same odometry graph and reach the same optimum, the manual
closure is reported, the TSDF map is exported into the report; the calibrated information of the alignment
is consistent where it shows (keyframe NEES, closure consistency statistic)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.rgbd.backend.loop_closure import CHI2_6DOF_999, LoopClosureConfig, manual_pairs
from app.core.errors import ConfigError
from app.runner import run_experiment

REPO = Path(__file__).resolve().parents[1]
SHORT_PG = REPO / "configs" / "rgbd_synthetic_pose_graph_short.yaml"
PG_NAMES = ("pg_gn_none", "pg_gn_manual", "pg_lm_manual", "pg_isam2_manual", "pg_gn_auto")
N_FRAMES = 21  # 2 s at 10 Hz
# Our GN and GTSAM LM stop by the same relative-decrease rule (1e-5); on this 6-keyframe graph both
# reach the optimum to ~1e-13 (measured), 1e-6 still separates a different optimum or a wrong
# information convention (which shifts the error by O(1))
GN_LM_REL_TOL = 1e-6
# iSAM2 relinearises only above its threshold (0.1): measured gap 2.2e-7 here
ISAM2_REL_TOL = 1e-4
# 2 s orbit at 160x120: the VO is at ~1.6 mm; a pose graph over its keyframes must not make it worse
# than 1 cm (a wrongly composed closure edge moves the end by its 0.6 m baseline)
ATE_TOL_M = 0.01
# closures of this orbit are true (rendered frames of one scene): optimising them in may move the ATE by
# a fraction of a millimetre either way (measured -0.03 mm), not by the 0.5 mm allowed here
CLOSURE_ATE_SLACK_M = 5e-4
# graph error at the optimum / at the VO poses with one closure: measured 0.51 with the calibrated information
# (the closure's disagreement is spread over the chain); 1 = the closure did nothing
CLOSURE_ERROR_RATIO_MAX = 0.75
# a GN solve of an odometry-only graph (a tree: zero residual at the VO poses) leaves them in place
NO_CLOSURE_POSE_TOL = 1e-9
RPE_TOL_M_PER_S = 0.01  # measured ~2 mm/s; the orbit moves ~0.27 m/s
# a consistent 6-dof keyframe NEES averages 6; the target band of docs/rgbd_covariance.md is [3, 12] (the raw
# information gave 749 here, 2358 / 2884 on the synthetic fr2/desk sequence)
NEES_BAND = (3.0, 12.0)
# on the tiny orbit of this config: not overconfident (<= 12) and not 100x pessimistic either (measured 3.26;
# 1.69 with every pixel at information_scale 1/220)
NEES_SHORT_BAND = (1.0, 12.0)
# the recomputation below and the pipeline's agree to rounding
NEES_RECOMPUTE_REL_TOL = 1e-6


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    from app.rgbd.frontend.tracker import Tracker

    calls = []
    real_step = Tracker.step

    def counting_step(self, *a, **kw):
        calls.append(id(self))
        return real_step(self, *a, **kw)

    tmp = tmp_path_factory.mktemp("pg")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(Tracker, "step", counting_step)
        res = run_experiment(SHORT_PG, [], tmp / "data", tmp / "run")
    m = json.loads((res.path / "metrics.json").read_text())
    return res.path, m, calls


def test_every_estimator_has_metrics(short_run):
    _, m, _ = short_run
    est = m["estimators"]
    assert set(est) == {"direct_vo", *PG_NAMES}
    for name in PG_NAMES:
        e = est[name]
        assert e["ate_rmse_m"] < ATE_TOL_M, name
        assert e["rpe_trans_rmse_m_per_s"] < RPE_TOL_M_PER_S, name
        assert e["keyframes"] == est["direct_vo"]["keyframes"] == 6
        # the estimator's time: its own tracking steps, reading frames, and the back end in finish
        assert e["frames"] == N_FRAMES and e["step_unit"] == "frame"
        assert e["tracking_s"] + e["reading_s"] + e["finish_s"] <= e["runtime_s"]
        assert e["fps"] == pytest.approx(N_FRAMES / e["runtime_s"])
        lc = e["loop_closures"]
        assert lc["found"] == lc["accepted"] + lc["rejected"] == len(e["loop_records"])
        assert e["graph_final_error"] <= e["graph_initial_error"] + 1e-9
    assert est["pg_gn_none"]["loop_closures"]["found"] == 0
    assert est["direct_vo"]["finish_s"] < est["pg_gn_auto"]["finish_s"]  # closures are searched in finish


def test_each_pose_graph_tracks_for_itself_on_one_odometry_graph(short_run):
    path, m, calls = short_run
    # direct_vo and every pose-graph estimator ran their own tracking step on every frame
    assert len(calls) == (1 + len(PG_NAMES)) * N_FRAMES and len(set(calls)) == 1 + len(PG_NAMES)
    keys = {m["estimators"][n]["odometry_graph_key"] for n in PG_NAMES}
    assert len(keys) == 1  # the same frontend settings give the same odometry graph (deterministic VO)
    vo = np.loadtxt(path / "trajectories" / "direct_vo.tum", ndmin=2)
    none = np.loadtxt(path / "trajectories" / "pg_gn_none.tum", ndmin=2)
    np.testing.assert_allclose(none, vo, rtol=0, atol=NO_CLOSURE_POSE_TOL)


def test_manual_closure_reported_and_solvers_agree(short_run):
    _, m, _ = short_run
    est = m["estimators"]
    n_kf = est["pg_gn_manual"]["keyframes"]
    for name in ("pg_gn_manual", "pg_lm_manual", "pg_isam2_manual"):
        lc = est[name]["loop_closures"]
        assert (lc["found"], lc["accepted"]) == (1, 1), name
        rec = est[name]["loop_records"]
        assert [(r["i"], r["j"], r["accepted"]) for r in rec] == [(0, n_kf - 1, True)]
        # the closure is in the graph: the optimum has a non-zero error, well below the VO poses' one
        # (one cycle: the optimum spreads the disagreement over the chain; measured ratio 0.51)
        assert 0 < est[name]["graph_final_error"] < CLOSURE_ERROR_RATIO_MAX * est[name]["graph_initial_error"]
    gn, lm, isam = (est[n]["graph_final_error"] for n in ("pg_gn_manual", "pg_lm_manual", "pg_isam2_manual"))
    assert abs(gn - lm) <= GN_LM_REL_TOL * lm
    assert abs(isam - lm) <= ISAM2_REL_TOL * lm
    assert any("pg_gn_manual" in n and "pg_lm_manual" in n and "relative gap" in n for n in m["notes"])


def test_map_exported_into_report(short_run):
    import open3d as o3d

    path, m, _ = short_run
    mp = m["estimators"]["pg_gn_manual"]["map"]
    assert "map" not in m["estimators"]["pg_lm_manual"]  # only the estimator configured to export
    for k in ("mesh_ply", "cloud_ply", "top_view_png"):
        assert (path / mp[k]).is_file(), k
    mesh = o3d.io.read_triangle_mesh(str(path / mp["mesh_ply"]))
    assert len(mesh.triangles) == mp["triangles"] > 1000  # a room's worth of surface, not a few faces
    assert mp["frames_integrated"] == m["estimators"]["pg_gn_manual"]["keyframes"]
    files = [p["file"] for p in m["plots"]]
    assert mp["top_view_png"] in files and mp["mesh_ply"] in files and mp["cloud_ply"] in files
    assert mp["top_view_png"] in (path / "report.md").read_text()


class _KF:
    def __init__(self, stamp):
        self.stamp_s = stamp


def test_manual_pairs_negative_index_and_relative_stamps():
    kfs = [_KF(100.0 + t) for t in (0.0, 0.5, 1.2, 2.0, 3.1)]
    cfg = LoopClosureConfig(mode="manual", manual_pairs=[(0, -1), (-2, 1)])
    assert manual_pairs(kfs, cfg) == [(0, 4), (1, 3)]
    cfg = LoopClosureConfig(mode="manual", manual_stamps_s=[(0.1, 3.0)], manual_stamps_relative=True,
                            stamp_tolerance_s=0.2)
    assert manual_pairs(kfs, cfg) == [(0, 4)]
    with pytest.raises(ConfigError):  # absolute stamps: 0.1 s is nowhere near a keyframe
        manual_pairs(kfs, cfg.model_copy(update={"manual_stamps_relative": False}))
    with pytest.raises(ConfigError):
        manual_pairs(kfs, LoopClosureConfig(mode="manual", manual_pairs=[(0, -5)]))


def test_frontend_key_separates_settings():
    from app.rgbd.config import DirectVOEstimatorConfig
    from app.rgbd.frontend.keyframe_policy import KeyframePolicyConfig
    from app.rgbd.slam_estimator import PoseGraphGNConfig, frontend_key

    kf = KeyframePolicyConfig()
    pg = PoseGraphGNConfig(keyframes=kf)
    vo = DirectVOEstimatorConfig(keyframes=kf)
    assert frontend_key(pg) == frontend_key(vo)  # same frontend settings
    assert frontend_key(pg) != frontend_key(pg.model_copy(update={"keyframes": KeyframePolicyConfig(
        max_translation_m=kf.max_translation_m * 2)}))
    assert frontend_key(pg) != frontend_key(pg, np.eye(4))  # a different start pose is another run


def test_pgo_solver_and_nested_robust_keys_are_rejected():
    """The solver is the estimator's kind and the robust kernel is pgo.robust_*: neither is accepted twice."""
    from app.experiment import load_config

    with pytest.raises(ConfigError, match="kind"):
        load_config(SHORT_PG, ["estimators.1.pgo.solver=gtsam-lm"])
    with pytest.raises(ConfigError, match="pgo.robust_kernel"):
        load_config(SHORT_PG, ["estimators.1.pgo.gauss_newton.robust_kernel=huber"])
    with pytest.raises(ConfigError, match="isam2"):  # another solver's section under pose_graph_gn
        load_config(SHORT_PG, ["estimators.1.pgo.isam2.final_updates=3"])
    cfg = load_config(SHORT_PG, ["estimators.1.pgo.robust_kernel=huber"])
    from app.rgbd.pipeline import make_rgbd_estimator

    est = make_rgbd_estimator(cfg.estimators[1], cfg)
    assert est.slam_cfg.pgo.solver == "gauss-newton" and est.slam_cfg.pgo.robust_kernel == "huber"
    isam = make_rgbd_estimator(cfg.estimators[4], cfg)
    assert isam.slam_cfg.pgo.solver == "gtsam-isam2"


# GN and iSAM2 reach the same optimum here (final errors within ISAM2_REL_TOL), so GTSAM's Marginals at
# the two results agree closely; 1e-3 relative still catches a [w; v] vs [v; w] reordering or a
# right-vs-left perturbation (which change entries by O(1))
MARGINAL_REL_TOL = 1e-3


def _keyframe_nees_from_files(run: Path, name: str) -> np.ndarray:
    """Keyframe NEES recomputed from the run folder's files with GTSAM's Pose3 Logmap (the pipeline
    uses factors.se3): world-frame left error, ground truth through the gauge keyframe, gauge left out."""
    import gtsam

    from app.rgbd.tum import tum_to_matrices

    rows = np.loadtxt(run / "trajectories" / f"{name}_keyframe_covariances.txt", ndmin=2)
    kf = np.loadtxt(run / "trajectories" / f"{name}_keyframes.tum", ndmin=2)
    gt = np.loadtxt(run / "trajectories" / "ground_truth.tum", ndmin=2)
    est = tum_to_matrices(kf)
    gt_by_stamp = {round(t, 6): T for t, T in zip(gt[:, 0], tum_to_matrices(gt))}
    G = np.stack([gt_by_stamp[round(t, 6)] for t in kf[:, 0]])
    covs = rows[:, 1:].reshape(-1, 6, 6)
    out = []
    for k in range(1, len(est)):
        gt_in_est = est[0] @ np.linalg.inv(G[0]) @ G[k]
        wv = gtsam.Pose3.Logmap(gtsam.Pose3(est[k] @ np.linalg.inv(gt_in_est)))
        e = np.concatenate([wv[3:], wv[:3]])  # GTSAM [w; v] -> [v; w]
        out.append(float(e @ np.linalg.solve(covs[k], e)))
    return np.array(out)


def test_keyframe_marginals_written_and_nees_reported(short_run):
    run, m, _ = short_run
    covs = {}
    for name in ("pg_gn_manual", "pg_isam2_manual"):
        e = m["estimators"][name]
        rows = np.loadtxt(run / "trajectories" / f"{name}_keyframe_covariances.txt", ndmin=2)
        assert rows.shape == (e["keyframes"], 37)
        kf_stamps = np.loadtxt(run / "trajectories" / f"{name}_keyframes.tum", ndmin=2)[:, 0]
        np.testing.assert_array_equal(rows[:, 0], kf_stamps)
        c = rows[:, 1:].reshape(-1, 6, 6)
        np.testing.assert_allclose(c, np.swapaxes(c, 1, 2), rtol=1e-9, atol=1e-18)
        assert (np.linalg.eigvalsh(c[1:]) > 0).all()  # positive definite off the gauge
        # uncertainty grows away from the gauge along the chain, before the closure ties it back
        assert np.trace(c[1, :3, :3]) < np.trace(c[len(c) // 2, :3, :3])
        assert e["nees_dof"] == 6 and e["nees_poses"] == e["keyframes"] - 1
        nees = _keyframe_nees_from_files(run, name)
        assert e["nees_mean"] == pytest.approx(nees.mean(), rel=NEES_RECOMPUTE_REL_TOL)
        assert e["nees_median"] == pytest.approx(np.median(nees), rel=NEES_RECOMPUTE_REL_TOL)
        covs[name] = c
    scale = np.abs(covs["pg_gn_manual"]).max()
    assert np.abs(covs["pg_gn_manual"] - covs["pg_isam2_manual"]).max() <= MARGINAL_REL_TOL * scale
    # estimators without marginals have no NEES (null, not a made-up number)
    assert m["estimators"]["pg_lm_manual"]["nees_mean"] is None
    assert m["estimators"]["direct_vo"]["nees_mean"] is None


def test_keyframe_nees_is_not_overconfident(short_run):
    _, m, _ = short_run
    for name in ("pg_gn_manual", "pg_isam2_manual"):
        assert NEES_SHORT_BAND[0] <= m["estimators"][name]["nees_mean"] <= NEES_SHORT_BAND[1], name


# With every pixel (pixel_fraction 1, information_scale 1/220) this orbit's NEES was 1.69 (~3.5x conservative,
# pinned as xfail): shorter chains are less correlated than the 10-edge chains the factor is calibrated on. With
# the default pixel selection and its own calibration (1/43.5; chi2/6 of 5-edge chains 35.9 vs 43.5 at 10 edges,
# a flatter curve than every pixel's 142.5 vs 182.8) it is measured 3.26 (pg_gn_manual and pg_isam2_manual)
def test_keyframe_nees_in_target_band_on_the_short_orbit(short_run):
    _, m, _ = short_run
    for name in ("pg_gn_manual", "pg_isam2_manual"):
        assert NEES_BAND[0] <= m["estimators"][name]["nees_mean"] <= NEES_BAND[1], name


def test_auto_closure_accepts_true_closures_with_the_frontend_covariance(short_run):
    """With the calibrated information (odometry_cov_scale 1) the consistency test lets every true closure of
    this orbit through (with the raw information: chi2 88-588 against the 22.46 gate, 0 of 6 accepted);
    measured chi2 0.16-1.24. The entropy-ratio quality test still rejects the three weakest (0.85-0.90)."""
    _, m, _ = short_run
    est = m["estimators"]
    e = est["pg_gn_auto"]
    lc = e["loop_closures"]
    assert lc["found"] >= 3 and lc["accepted"] >= 3
    assert "consistency" not in lc["rejected_by"]
    chi2 = np.array([r["chi2"] for r in e["loop_records"]])
    assert chi2.max() < CHI2_6DOF_999
    assert e["ate_rmse_m"] <= est["direct_vo"]["ate_rmse_m"] + CLOSURE_ATE_SLACK_M


def test_se3_left_nees_is_chi2_with_6_dof_for_sampled_errors():
    from app.core.consistency import se3_left_nees
    from factors.se3 import exp_se3

    rng = np.random.default_rng(7)
    n = 4000
    a = rng.normal(size=(6, 6)) * np.array([0.01] * 3 + [0.002] * 3)
    cov = a @ a.T + 1e-8 * np.eye(6)
    gt = np.stack([exp_se3(rng.normal(size=6)) for _ in range(n)])
    err = rng.multivariate_normal(np.zeros(6), cov, size=n)
    est = np.stack([exp_se3(e) @ g for e, g in zip(err, gt)])  # left perturbation of the truth
    nees = se3_left_nees(est, gt, np.repeat(cov[None], n, axis=0))
    assert abs(nees.mean() - 6.0) < NEES_MEAN_TOL
    # and a covariance 4x too small (overconfident) shows as ~4x the NEES
    assert se3_left_nees(est, gt, np.repeat(cov[None] / 4, n, axis=0)).mean() > 3.5 * 6.0
    with pytest.raises(ValueError, match="do not match"):
        se3_left_nees(est[:3], gt[:3], np.repeat(cov[None], 2, axis=0))


NEES_MEAN_TOL = 0.3  # sd of the mean of 4000 chi2(6) samples is sqrt(12/4000) = 0.055: ~5 sigma


def test_odometry_measurement_takes_the_refined_keyframe_poses_or_the_alignment():
    """The windowed refinement moves a keyframe away from its own alignment: 'keyframe_poses' makes the
    edge the VO's refined relative pose (an odometry-only graph then keeps the refined keyframes),
    'alignment' the keyframe's alignment; the information is the alignment's either way, and a lost
    edge keeps its motion-prior pose and the weak lost-edge information in both modes."""
    from app.rgbd.backend.keyframe_slam import odometry_from_vo
    from app.rgbd.frontend.tracker import Keyframe, KeyframeEdge, VOResult
    from factors.se3 import exp_se3, inv_se3

    T1 = exp_se3(np.array([0.1, 0.0, 0.0, 0.0, 0.02, 0.0]))
    T2 = T1 @ exp_se3(np.array([0.1, 0.01, 0.0, 0.0, 0.0, 0.03]))
    kfs = [Keyframe(0, 0, 0.0, np.eye(4)), Keyframe(1, 5, 0.5, T1), Keyframe(2, 9, 0.9, T2)]
    # the alignment of keyframe 1 against 0 differs from the refined poses by 1 cm / 0.6 deg
    T_to_from_1 = exp_se3(np.array([0.01, 0.0, 0.0, 0.0, 0.0, 0.01])) @ inv_se3(T1)
    info = np.diag([4e4, 4e4, 4e4, 1e5, 1e5, 1e5])
    prior_2 = exp_se3(np.array([0.0, 0.02, 0.0, 0.0, 0.0, 0.0])) @ inv_se3(T2) @ T1  # lost: motion prior
    edges = [KeyframeEdge(0, 1, T_to_from_1, info, True), KeyframeEdge(1, 2, prior_2, np.zeros((6, 6)), False)]
    vo = VOResult(np.zeros(10), np.tile(np.eye(4), (10, 1, 1)), kfs, edges, np.zeros(10, int),
                  np.ones(10, bool), np.zeros(10, int), np.ones(10))
    _, refined, _ = odometry_from_vo(vo, 1.0, "keyframe_poses")
    _, aligned, _ = odometry_from_vo(vo, 1.0, "alignment")
    np.testing.assert_allclose(refined[0].T_i_j, T1, atol=1e-12)
    np.testing.assert_allclose(aligned[0].T_i_j, inv_se3(T_to_from_1), atol=1e-12)
    assert np.abs(refined[0].T_i_j - aligned[0].T_i_j).max() > 5e-3
    np.testing.assert_array_equal(refined[0].information, info)
    np.testing.assert_array_equal(aligned[0].information, info)
    for cons in (refined, aligned):  # the lost edge: its motion prior and the lost-edge information
        np.testing.assert_allclose(cons[1].T_i_j, inv_se3(prior_2), atol=1e-12)
        np.testing.assert_array_equal(cons[1].information, np.eye(6))

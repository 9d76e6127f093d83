"""Pose-graph SLAM in the RGB-D pipeline (issue 4) on the tiny synthetic config: every estimator gets
metrics, one VO run is shared, GN and GTSAM reach the same optimum, the manual closure is reported and
the TSDF map is exported into the report."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.rgbd.backend.loop_closure import LoopClosureConfig, manual_pairs
from app.core.errors import ConfigError
from app.runner import run_experiment

REPO = Path(__file__).resolve().parents[1]
SHORT_PG = REPO / "configs" / "rgbd_synthetic_pose_graph_short.yaml"
PG_NAMES = ("pg_gn_none", "pg_gn_manual", "pg_lm_manual", "pg_isam2_manual", "pg_gn_auto")
# Our GN and GTSAM LM stop by the same relative-decrease rule (1e-5); on this 6-keyframe graph both
# reach the optimum to ~1e-15 (measured), 1e-6 still separates a different optimum or a wrong
# information convention (which shifts the error by O(1))
GN_LM_REL_TOL = 1e-6
# iSAM2 relinearises only above its threshold (0.1): measured gap 1.7e-7 here
ISAM2_REL_TOL = 1e-4
# 2 s orbit at 160x120: the VO is at ~2 mm; a pose graph over its keyframes must not make it worse
# than 1 cm (a wrongly composed closure edge moves the end by its 0.6 m baseline)
ATE_TOL_M = 0.01


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    import app.rgbd.frontend.tracker as vo_mod

    calls = []
    real_track = vo_mod.track

    def counting_track(*a, **kw):
        calls.append(1)
        return real_track(*a, **kw)

    tmp = tmp_path_factory.mktemp("pg")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(vo_mod, "track", counting_track)
        res = run_experiment(SHORT_PG, [], tmp / "data", tmp / "run")
    m = json.loads((res.path / "metrics.json").read_text())
    return res.path, m, len(calls)


def test_every_estimator_has_metrics(short_run):
    _, m, _ = short_run
    est = m["estimators"]
    assert set(est) == {"direct_vo", *PG_NAMES}
    for name in PG_NAMES:
        e = est[name]
        assert np.isfinite(e["ate_rmse_m"]) and e["ate_rmse_m"] < ATE_TOL_M, name
        assert e["rpe_trans_rmse_m_per_s"] is not None and e["rpe_rot_rmse_deg_per_s"] is not None
        assert e["keyframes"] == est["direct_vo"]["keyframes"] >= 3
        assert e["vo_runtime_s"] > 0 and e["backend_runtime_s"] > 0
        assert e["runtime_s"] == pytest.approx(e["vo_runtime_s"] + e["backend_runtime_s"])
        lc = e["loop_closures"]
        assert lc["found"] == lc["accepted"] + lc["rejected"]
        assert np.isfinite(e["graph_final_error"]) and e["graph_final_error"] <= e["graph_initial_error"] + 1e-9
    assert est["pg_gn_none"]["loop_closures"]["found"] == 0
    assert est["pg_gn_auto"]["loop_closures"]["found"] > 0  # candidates were searched and verified


def test_one_vo_run_shared(short_run):
    _, m, n_track = short_run
    assert n_track == 1  # direct_vo ran it; the five pose-graph estimators re-used it
    for name in PG_NAMES:
        assert m["estimators"][name]["vo_shared_from"] == "direct_vo"
    assert len({m["estimators"][n]["vo_runtime_s"] for n in PG_NAMES}) == 1


def test_manual_closure_reported_and_solvers_agree(short_run):
    _, m, _ = short_run
    est = m["estimators"]
    n_kf = est["pg_gn_manual"]["keyframes"]
    for name in ("pg_gn_manual", "pg_lm_manual", "pg_isam2_manual"):
        lc = est[name]["loop_closures"]
        assert (lc["found"], lc["accepted"]) == (1, 1), name
        rec = est[name]["loop_records"]
        assert [(r["i"], r["j"], r["accepted"]) for r in rec] == [(0, n_kf - 1, True)]
        # the closure is in the graph: the optimum has a non-zero error, far below the VO poses' one
        assert 0 < est[name]["graph_final_error"] < est[name]["graph_initial_error"]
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
    assert len(mesh.triangles) > 0 and len(mesh.triangles) == mp["triangles"]
    assert mp["frames_integrated"] == m["estimators"]["pg_gn_manual"]["keyframes"]
    files = [p["file"] for p in m["plots"]]
    assert mp["top_view_png"] in files and mp["mesh_ply"] in files and mp["cloud_ply"] in files
    assert "pg_gn_manual_top" in (path / "report.md").read_text() or mp["top_view_png"] in (path / "report.md").read_text()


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
    from app.rgbd.slam_estimator import PoseGraphEstimatorConfig, frontend_key

    kf = KeyframePolicyConfig()
    pg = PoseGraphEstimatorConfig(keyframes=kf)
    vo = DirectVOEstimatorConfig(keyframes=kf)
    assert frontend_key(pg) == frontend_key(vo)  # same frontend: shared
    assert frontend_key(pg) != frontend_key(pg.model_copy(update={"keyframes": KeyframePolicyConfig(
        max_translation_m=kf.max_translation_m * 2)}))
    assert frontend_key(pg) != frontend_key(pg, np.eye(4))  # a different start pose is another run


# GN and iSAM2 reach the same optimum here (final errors within ISAM2_REL_TOL), so GTSAM's Marginals at
# the two results agree closely; 1e-3 relative still catches a [w; v] vs [v; w] reordering or a
# right-vs-left perturbation (which change entries by O(1))
MARGINAL_REL_TOL = 1e-3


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
        assert (np.linalg.eigvalsh(c[1:]) > 0).all()  # the gauge keyframe is (nearly) fixed
        # uncertainty grows away from the gauge along the chain, before the closure ties it back
        assert np.trace(c[1, :3, :3]) < np.trace(c[len(c) // 2, :3, :3])
        assert e["nees_dof"] == 6 and e["nees_poses"] == e["keyframes"] - 1
        assert np.isfinite(e["nees_mean"]) and e["nees_mean"] > 0
        covs[name] = c
    scale = np.abs(covs["pg_gn_manual"]).max()
    assert np.abs(covs["pg_gn_manual"] - covs["pg_isam2_manual"]).max() <= MARGINAL_REL_TOL * scale
    # estimators without marginals have no NEES (null, not a made-up number)
    assert m["estimators"]["pg_lm_manual"]["nees_mean"] is None
    assert m["estimators"]["direct_vo"]["nees_mean"] is None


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

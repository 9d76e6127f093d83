"""RGB-D family end to end on the tiny synthetic config (render -> estimators -> metrics/plots/report)."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from app.experiment import load_config
from app.runner import run_experiment

REPO = Path(__file__).resolve().parents[1]
SHORT = REPO / "configs" / "rgbd_synthetic_short.yaml"
# 1.5 s orbit at 10 Hz, 160x120 with Kinect-like noise: Open3D tracks to ~2 mm ATE; 1 cm still
# catches a broken convention (which gives the 0.4 m path length as error) or a wrong depth scale.
ATE_TOL_M = 0.01
PEER_ONLY = ["estimators=[{kind: open3d_rgbd_odometry, name: open3d, backend: tensor}]"]


def test_all_rgbd_configs_validate():
    for p in sorted((REPO / "configs").glob("rgbd_*.yaml")):
        cfg = load_config(p)
        assert cfg.family == "rgbd" and cfg.estimators


def test_short_synthetic_run_with_peer(tmp_path):
    res = run_experiment(SHORT, PEER_ONLY, tmp_path / "data", tmp_path / "run")
    m = json.loads((res.path / "metrics.json").read_text())
    e = m["estimators"]["open3d"]
    assert m["dataset"]["frames"] == 16 and m["dataset"]["ground_truth_frames"] == 16
    assert e["ate_rmse_m"] < ATE_TOL_M
    assert e["rpe_trans_rmse_m_per_s"] is not None and e["rpe_pairs"] > 0
    assert len(e["final_pose"]) == 7 and e["keyframes"] >= 1
    assert (res.path / "plots" / "trajectory_top.png").is_file()
    assert (res.path / "trajectories" / "open3d.tum").is_file()
    assert (res.path / "trajectories" / "ground_truth.tum").is_file()
    assert (res.path / "report.html").is_file()
    # a second run with cache_dir re-uses the render (same hash -> same folder, rendered once)
    cache = tmp_path / "cache"
    over = PEER_ONLY + [f"dataset.cache_dir={cache}"]
    run_experiment(SHORT, over, tmp_path / "data", tmp_path / "run2")
    stamp = next(cache.glob("render_*/render.json")).stat().st_mtime_ns
    run_experiment(SHORT, over, tmp_path / "data", tmp_path / "run3")
    assert next(cache.glob("render_*/render.json")).stat().st_mtime_ns == stamp
    assert len(list(cache.iterdir())) == 1


def test_short_synthetic_run_both_estimators(tmp_path):
    res = run_experiment(SHORT, [], tmp_path / "data", tmp_path / "run")
    m = json.loads((res.path / "metrics.json").read_text())
    assert set(m["estimators"]) == {"direct_vo", "open3d"}
    for name in ("direct_vo", "open3d"):  # the keyframe lists, as TUM trajectories
        kf = np.loadtxt(res.path / "trajectories" / f"{name}_keyframes.tum", ndmin=2)
        assert len(kf) == m["estimators"][name]["keyframes"] and kf.shape[1] == 8
    for e in m["estimators"].values():
        assert np.isfinite(e["ate_rmse_m"]) and e["ate_rmse_m"] < ATE_TOL_M


def test_invalid_poses_are_dropped_and_reported():
    import logging

    from app.core.estimator import EstimatorResult
    from app.rgbd.pipeline import _drop_invalid

    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[2, :3, :3] *= 1e3  # finite but not a rotation (a diverged Gauss-Newton)
    poses[3:, 0, 3] = np.nan
    r = EstimatorResult("vo", "direct_vo", np.arange(5.0), poses, np.full(5, 0.01), 0.05)
    out = _drop_invalid(r, logging.getLogger("test"))
    assert len(out.poses) == 2 and len(out.stamps_s) == 2 and len(out.step_s) == 5
    assert out.extra["invalid_poses"] == 3 and out.extra["first_invalid_frame"] == 2

"""RGB-D family end to end on the tiny synthetic config (render -> estimators -> metrics/plots/report),
and the estimators' inputs: frames + intrinsics only, ground truth to evaluation only."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from app.core.errors import ConfigError
from app.experiment import load_config
from app.runner import run_experiment

REPO = Path(__file__).resolve().parents[1]
SHORT = REPO / "configs" / "rgbd_synthetic_short.yaml"
# 1.5 s orbit at 10 Hz, 160x120 with Kinect-like noise: Open3D tracks to ~2 mm ATE; 1 cm still
# catches a broken convention (which gives the 0.4 m path length as error) or a wrong depth scale.
ATE_TOL_M = 0.01
# the orbit moves ~0.27 m/s: a per-second relative error of 1 cm/s is a few times what both estimators
# reach (measured ~2-3 mm/s) and far below a broken chain (the motion itself)
RPE_TOL_M_PER_S = 0.01
PEER_ONLY = ["estimators=[{kind: open3d_rgbd_odometry, name: open3d, backend: tensor}]"]
RPE_DELTA_S = 1.0  # the TUM per-second RPE
STAMP_TOL_S = 0.02  # the evaluation's association window
OPEN3D_REPEAT_TOL = 1e-9  # run-to-run spread of Open3D's legacy odometry on the same frames: ~3e-14 measured


def test_all_rgbd_configs_validate():
    names = []
    for p in sorted((REPO / "configs").glob("rgbd_*.yaml")):
        cfg = load_config(p)
        assert cfg.family == "rgbd" and cfg.experiment == p.stem
        assert not cfg.initialise_from_ground_truth  # off unless a config asks for it
        names.append(p.stem)
    assert len(names) == 5


def test_seed_is_not_an_rgbd_key():
    """The renderer's seed is dataset.render.seed; a top-level seed used to be accepted and ignored."""
    with pytest.raises(ConfigError, match="dataset.render.seed"):
        load_config(SHORT, ["seed=3"])


def test_short_synthetic_run_with_peer(tmp_path):
    res = run_experiment(SHORT, PEER_ONLY, tmp_path / "data", tmp_path / "run")
    m = json.loads((res.path / "metrics.json").read_text())
    e = m["estimators"]["open3d"]
    assert m["dataset"]["frames"] == 16 and m["dataset"]["ground_truth_frames"] == 16
    assert m["initialised_from_ground_truth"] is False
    assert e["ate_rmse_m"] < ATE_TOL_M and e["rpe_trans_rmse_m_per_s"] < RPE_TOL_M_PER_S
    # pairs 1 s apart among 16 frames at 10 Hz: frames 0..5 with 10..15
    stamps = np.loadtxt(res.path / "trajectories" / "open3d.tum", ndmin=2)[:, 0]
    expected_pairs = int(np.sum(stamps[-1] - stamps >= RPE_DELTA_S - STAMP_TOL_S))
    assert e["rpe_pairs"] == expected_pairs == 6
    assert len(e["final_pose"]) == 7
    kf = np.loadtxt(res.path / "trajectories" / "open3d_keyframes.tum", ndmin=2)
    assert len(kf) == e["keyframes"] and kf[0, 0] == stamps[0]
    # timing: one step and one read per frame, and the parts add up to no more than the whole
    assert e["frames"] == 16 and e["step_unit"] == "frame"
    assert e["tracking_s"] + e["finish_s"] <= e["runtime_s"]
    assert e["fps"] == pytest.approx(16 / e["runtime_s"])
    for f in ("trajectory_top.png", "trajectory_xyz.png"):
        assert (res.path / "plots" / f).is_file()
    gt = np.loadtxt(res.path / "trajectories" / "ground_truth.tum", ndmin=2)
    assert len(gt) == 16
    # without initialise_from_ground_truth the estimate starts at the identity, not at the truth
    np.testing.assert_allclose(np.loadtxt(res.path / "trajectories" / "open3d.tum", ndmin=2)[0, 1:],
                               [0, 0, 0, 0, 0, 0, 1], atol=1e-12)
    assert np.linalg.norm(gt[0, 1:4]) > 0.5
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
        assert e["ate_rmse_m"] < ATE_TOL_M and e["rpe_trans_rmse_m_per_s"] < RPE_TOL_M_PER_S


def test_initialise_from_ground_truth_is_named_and_reported(tmp_path):
    res = run_experiment(SHORT, PEER_ONLY + ["initialise_from_ground_truth=true"], tmp_path / "data",
                         tmp_path / "run")
    m = json.loads((res.path / "metrics.json").read_text())
    assert m["initialised_from_ground_truth"] is True
    assert any(n.startswith("initialise_from_ground_truth") for n in m["notes"])
    assert "initialise_from_ground_truth" in (res.path / "report.md").read_text()
    gt = np.loadtxt(res.path / "trajectories" / "ground_truth.tum", ndmin=2)
    est = np.loadtxt(res.path / "trajectories" / "open3d.tum", ndmin=2)
    np.testing.assert_allclose(est[0, 1:], gt[0, 1:], atol=1e-9)


# ---------------------------------------------------------------------------------------------- ground truth


def _load(tmp_path, overrides=()):
    from app.core.run_folder import RunFolder
    from app.rgbd.pipeline import RgbdPipeline

    cfg = load_config(SHORT, list(overrides))
    run = RunFolder(tmp_path / "run")
    pipe = RgbdPipeline(cfg, tmp_path / "data", run)
    return pipe, pipe.load()


def test_estimators_receive_no_ground_truth(tmp_path):
    """Poisoned (NaN) ground truth gives the same estimates for every estimator kind (bit-identical for
    ours; Open3D's legacy odometry reduces in parallel, so two runs on the same frames differ by ~3e-14,
    measured, and its tensor backend by ~1 mm: legacy with OPEN3D_REPEAT_TOL)."""
    from dataclasses import replace

    from app.rgbd.measurements import RgbdFrames

    over = ["estimators=[{kind: direct_vo, name: vo, alignment: {finest_level: 0, coarsest_level: 2}}, "
            "{kind: open3d_rgbd_odometry, name: o3d, backend: legacy}, "
            "{kind: pose_graph_gn, name: pg, alignment: {finest_level: 0, coarsest_level: 2}, "
            "loop_closure: {mode: manual, manual_pairs: [[0, -1]]}}]"]
    pipe, data = _load(tmp_path, over)
    # what the estimators get carries no ground truth at all
    assert isinstance(data.frames, RgbdFrames) and data.frames._seq.groundtruth is None
    assert len(data.ground_truth) == 16
    poisoned = replace(data, ground_truth=replace(data.ground_truth,
                                                  T_w_c=np.full_like(data.ground_truth.T_w_c, np.nan)))
    clean = pipe.estimate(data)
    dirty = pipe.estimate(poisoned)
    assert [r.name for r in clean] == ["vo", "o3d", "pg"]
    for a, b in zip(clean, dirty):
        if a.kind == "open3d_rgbd_odometry":
            np.testing.assert_allclose(a.poses, b.poses, rtol=0, atol=OPEN3D_REPEAT_TOL)
        else:
            np.testing.assert_array_equal(a.poses, b.poses)
        assert np.isfinite(a.poses).all() and a.extra["invalid_poses"] == 0
    # the test can fail: with initialise_from_ground_truth the NaN start pose reaches the estimator
    pipe.cfg = pipe.cfg.model_copy(update={"initialise_from_ground_truth": True,
                                           "estimators": pipe.cfg.estimators[:1]})
    pipe.failures.clear()
    assert pipe.estimate(poisoned) == []  # the estimator refuses the NaN start pose and is recorded as failed
    [failure] = pipe.failures
    assert "T_init must be a finite" in failure.error


def test_invalid_poses_are_dropped_and_reported():
    from app.core.estimator import EstimatorResult
    from app.rgbd.pipeline import _drop_invalid

    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[2, :3, :3] *= 1e3  # finite but not a rotation (a diverged Gauss-Newton)
    poses[3:, 0, 3] = np.nan
    r = EstimatorResult("vo", "direct_vo", np.arange(5.0), poses, np.full(5, 0.01), 0.05)
    out = _drop_invalid(r, logging.getLogger("test"))
    assert len(out.poses) == 2 and len(out.stamps_s) == 2 and len(out.step_s) == 5
    assert out.extra["invalid_poses"] == 3 and out.extra["first_invalid_frame"] == 2

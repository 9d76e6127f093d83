"""The vislam pipeline: estimators get the measurements only (a poisoned ground truth changes nothing they
compute), the gauge option, the end-to-end run against docs/results.md."""
from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

from app.core.errors import DataError
from app.core.run_folder import RunFolder
from app.experiment import load_config
from app.vislam.pipeline import ViData, VislamPipeline, load_vislam_dataset, make_estimator

ROOT = Path(__file__).resolve().parents[1]
SHORT = ROOT / "configs" / "vislam_sim_short.yaml"
SHORT_S = "dataset.duration_s=3.0"  # every estimator of the short config, fast


def _poisoned(gt):
    """The same ground truth with every number NaN."""
    return dataclasses.replace(gt, **{f.name: np.full_like(getattr(gt, f.name), np.nan)
                                      for f in dataclasses.fields(gt) if isinstance(getattr(gt, f.name), np.ndarray)})


def test_a_poisoned_ground_truth_changes_no_estimate(tmp_path):
    cfg = load_config(SHORT, [SHORT_S])
    data = load_vislam_dataset(cfg, ROOT)
    bad = ViData(data.sequence, _poisoned(data.ground_truth))
    assert np.isnan(bad.ground_truth.T_w_i).all() and np.isnan(bad.ground_truth.landmarks_w).all()
    pipe = VislamPipeline(cfg, ROOT, RunFolder(tmp_path))
    clean, poisoned = pipe.estimate(data), pipe.estimate(bad)
    assert [r.name for r in clean] == list(cfg.estimators)
    for a, b in zip(clean, poisoned):
        assert np.array_equal(a.poses, b.poses), a.name
        assert (a.pose_covs is None) == (b.pose_covs is None)
        assert a.pose_covs is None or np.array_equal(a.pose_covs, b.pose_covs), a.name
        assert a.landmarks.keys() == b.landmarks.keys(), a.name
        assert all(np.array_equal(a.landmarks[j], b.landmarks[j]) for j in a.landmarks), a.name
    # the poison is real: evaluation, which does read the ground truth, cannot match the NaN stamps
    m = pipe.evaluate(data, clean)["estimators"]["dead_reckoning"]
    assert np.isfinite(m["nees_mean"])
    with pytest.raises(DataError, match="ground truth"):
        pipe.evaluate(bad, poisoned)


def test_the_simulators_true_noise_does_not_reach_the_estimators():
    """Changing the simulator's true IMU and pixel noise changes the data, not the noise the estimators use."""
    cfg = load_config(SHORT, [SHORT_S])
    true_changed = load_config(SHORT, [SHORT_S, "dataset.accel_noise_density=0.05", "dataset.gyro_noise_density=0.01",
                                       "dataset.sigma_px=2.0", "dataset.velocity_noise_mps=0.6"])
    for name in cfg.estimators:
        assert make_estimator(name, cfg).noise_used() == make_estimator(name, true_changed).noise_used(), name


# gauge invariance: the velocity-input estimators give the same (SE(3)-aligned) ATE whether they start from
# the true first pose or from the identity (world = IMU frame 0); only round-off differs (measured < 1e-13 m).
# iSAM2's relinearisation check compares each variable's delta component-wise (infinity norm), which for a
# world-frame Point3 depends on the world's orientation: with the default threshold 0.1 / every 10th update
# iSAM2 relinearises different landmarks in the two gauges (measured ATE 0.0212 vs 0.0215 m on this run),
# so it is checked with relinearisation at every update and a threshold that relinearises everything.
GAUGE_ATE_TOL_M = 1e-9
GAUGE_NEES_REL_TOL = 1e-6


def test_identity_initial_pose_gives_the_same_errors_as_the_true_one(tmp_path):
    over = [SHORT_S, "estimators=[dead_reckoning, ekf_vislam, isam2, batch, fixed_lag]", "gtsam.compute_marginals=true",
            "gtsam.relinearize_skip=1", "gtsam.relinearize_threshold=1e-6", "gtsam.fixed_lag_relinearize_skip=1"]
    out = {}
    for init in ("identity", "ground_truth"):
        cfg = load_config(SHORT, over + [f"dataset.initial_pose={init}"])
        pipe = VislamPipeline(cfg, ROOT, RunFolder(tmp_path / init))
        data = pipe.load()
        out[init] = pipe.evaluate(data, pipe.estimate(data))["estimators"]
    assert not np.allclose(out["identity"]["isam2"]["final_pose"], out["ground_truth"]["isam2"]["final_pose"])
    for name, m in out["identity"].items():
        g = out["ground_truth"][name]
        assert abs(m["ate_rmse_m"] - g["ate_rmse_m"]) < GAUGE_ATE_TOL_M, name
        if g["nees_mean"] is not None:  # fixed_lag has no marginals
            assert abs(m["nees_mean"] - g["nees_mean"]) < GAUGE_NEES_REL_TOL * g["nees_mean"], name


def _documented_example() -> dict:
    """The JSON example of docs/results.md's visual-inertial section."""
    text = (ROOT / "docs" / "results.md").read_text()
    sec = text[text.index("## metrics.json, visual-inertial"):]
    start = sec.index("```json") + len("```json")
    return json.loads(sec[start:sec.index("```", start)])


def _check_like(doc, got, path: str) -> None:
    """``got`` has what ``doc`` documents: the same keys (a documented estimator entry may hold more:
    estimator-specific counters), numbers where numbers are documented, lists of the documented length."""
    if isinstance(doc, dict):
        assert isinstance(got, dict), path
        missing = set(doc) - set(got)
        assert not missing, (path, missing)
        for k in doc:
            _check_like(doc[k], got[k], f"{path}.{k}")
    elif isinstance(doc, list):
        assert isinstance(got, list), path
        if doc and all(isinstance(x, (int, float)) for x in doc):
            assert len(got) == len(doc) and all(isinstance(x, (int, float)) for x in got), (path, got)
        elif doc and isinstance(doc[0], dict):
            assert len(got) == len(doc), path
            for i, (d, g) in enumerate(zip(doc, got)):
                _check_like(d, g, f"{path}.{i}")
    elif isinstance(doc, bool) or isinstance(doc, str):
        assert type(got) is type(doc), (path, got)
    elif isinstance(doc, (int, float)):
        assert isinstance(got, (int, float)) and not isinstance(got, bool), (path, got)


QUATERNION_NORM_TOL = 1e-12


def test_slamlab_run_writes_what_docs_results_md_documents(tmp_path):
    """End to end: ``slamlab run`` on the short simulator config; metrics.json as docs/results.md's
    visual-inertial section documents it, trajectories and plots written, final_pose = the TUM file's last line."""
    from app.cli import main

    out = tmp_path / "run"
    assert main(["run", str(SHORT), "--out", str(out), "--data-root", str(ROOT), "--set", SHORT_S]) == 0
    m = json.loads((out / "metrics.json").read_text())
    doc = _documented_example()
    assert set(doc) <= set(m)  # the generic keys every family has are documented above this section
    assert m["family"] == "vislam" and m["experiment"] == "vislam_sim_short"
    cfg = load_config(SHORT, [SHORT_S])
    assert list(m["estimators"]) == list(cfg.estimators)
    _check_like({k: v for k, v in doc.items() if k not in ("estimators", "plots")}, m, "metrics")
    # the plots: docs/results.md's example lists every plot the run writes, in the order written
    assert [p["file"] for p in m["plots"]] == [p["file"] for p in doc["plots"]]
    for name, entry in doc["estimators"].items():
        _check_like(entry, m["estimators"][name], name)
    for name, e in m["estimators"].items():
        assert e["step_unit"] == "frame" and set(e["step_ms"]) == {"median", "p95", "max"}, name
        assert ("iteration_ms" in e) == name.startswith("batch"), name
        last = (out / "trajectories" / f"{name}.tum").read_text().strip().splitlines()[-1].split()
        assert [float(v) for v in last[1:]] == e["final_pose"], name
        q = np.array(e["final_pose"][3:])
        assert abs(np.linalg.norm(q) - 1) < QUATERNION_NORM_TOL and q[3] >= 0, name
        assert isinstance(e["ate_rmse_m"], float), name
        assert isinstance(e["landmark_rmse_m"], float) == (name != "dead_reckoning"), name  # DR maps nothing
        assert (e["nees_mean"] is None) == name.startswith("fixed_lag"), name  # sim_short: compute_marginals
    assert m["estimators"]["ekf_vislam"]["noise"] == {k: getattr(cfg.noise, k) for k in m["estimators"]["ekf_vislam"]["noise"]}
    assert (out / "trajectories" / "ground_truth.tum").is_file()
    for p in m["plots"]:
        assert (out / p["file"]).is_file(), p
    report = (out / "report.md").read_text()
    assert "ekf_vislam noise: sigma_px 1," in report and "initial pose: ground_truth" in report

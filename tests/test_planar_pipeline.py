"""Planar pipeline end to end: noise-free agreement, Monte Carlo consistency fields, the real Freiburg run."""
import json

import numpy as np
import pytest

from app.runner import run_experiment

NOISE_FREE_TOL_M = 1e-5        # exact data: every estimator recovers ground truth up to solver tolerance
# Freiburg with the exercise's large noise (sigma 0.32 m range): the course solution's map lies within
# ~0.3 m RMS of world.dat; 0.6 m flags a broken estimator without being flaky.
FREIBURG_LANDMARK_RMSE_MAX_M = 0.6
AGREE_MAP_M = 0.2              # EKF vs smoother maps on Freiburg (same data, same noise)


def _run(tmp_path, config, sets, data_root):
    return run_experiment(config, sets, data_root, tmp_path / "run").metrics


def test_noise_free_sim_all_estimators_exact(tmp_path, repo_root):
    m = _run(tmp_path, repo_root / "configs" / "planar_sim.yaml",
             ["dataset.noise_free=true", "dataset.num_steps=40", "monte_carlo.runs=1", "output.video=false"],
             tmp_path)
    for name, e in m["estimators"].items():
        assert e["ate_rmse_m"] < NOISE_FREE_TOL_M, name
        assert e["landmark_rmse_m"] < NOISE_FREE_TOL_M, name


def test_monte_carlo_reports_nees_band_and_per_run(tmp_path, repo_root):
    runs = 3
    m = _run(tmp_path, repo_root / "configs" / "planar_sim.yaml",
             [f"monte_carlo.runs={runs}", "dataset.num_steps=30", "output.video=false"], tmp_path)
    assert m["dataset"]["seeds"] == [0, 1, 2]
    for name, e in m["estimators"].items():
        assert len(e["per_run"]) == runs
        lo, hi = e["nees_band_95"]
        assert 0 < lo < 3 < hi
        assert 0.0 <= e["nees_fraction_in_band"] <= 1.0
        assert e["graph_error"] > 0
    # the batch smoother minimises the objective: nobody explains the data better
    best = m["estimators"]["gtsam_batch"]["graph_error"]
    assert all(e["graph_error"] >= best * (1 - 1e-6) for e in m["estimators"].values())
    assert (tmp_path / "run" / "trajectories" / "ekf_seed2.tum").is_file()


def test_freiburg_real_data(tmp_path, repo_root, shared_data):
    m = _run(tmp_path, repo_root / "configs" / "planar_freiburg.yaml", ["output.video=false"], shared_data)
    assert m["dataset"]["dropped_measurements"] == 1
    for name, e in m["estimators"].items():
        assert e["landmark_rmse_m"] < FREIBURG_LANDMARK_RMSE_MAX_M, name
        assert len(e["final_landmarks"]) == 9
    assert m["estimators"]["ekf"]["landmark_rms_diff_to_reference_m"] < AGREE_MAP_M
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["estimators"]["ekf"]["final_pose"] == pytest.approx(m["estimators"]["ekf"]["final_pose"])
    assert np.isfinite(saved["estimators"]["gtsam_isam2"]["final_pose"]).all()

"""Planar pipeline end to end: noise-free agreement, no estimator sees the truth, Monte Carlo NEES that
separates a consistent from an over-confident model, and the real Freiburg run against its published figures."""
import json
import math

import numpy as np
import pytest
from scipy.stats import chi2

import app.planar.pipeline as planar_pipeline
from app.core.run_folder import RunFolder
from app.experiment import load_config
from app.planar.pipeline import PlanarPipeline
from app.planar.sequence import PlanarGroundTruth
from app.runner import run_experiment

NOISE_FREE_TOL_M = 1e-5        # exact data: every estimator recovers ground truth up to solver tolerance
# Freiburg final poses and landmark RMSE as published in docs/experiments.md (4 / 3 decimals): a change
# of the model, the noise conversion or the loader moves them by far more than the rounding.
FREIBURG_FINAL_POSE = {"ekf": (5.0498, 4.6763, 1.5211), "gtsam_batch": (5.0668, 4.6527, 1.5165),
                       "gtsam_isam2": (5.0674, 4.6540, 1.5168)}
FREIBURG_LANDMARK_RMSE_M = {"ekf": 0.310, "gtsam_batch": 0.340, "gtsam_isam2": 0.340}
POSE_ROUNDING = 0.5e-4
RMSE_ROUNDING_M = 0.5e-3
AGREE_MAP_M = 0.05             # EKF vs smoother maps on Freiburg: 0.036 m published
# The estimators are told variances this many times smaller than the simulator draws with (over-confident).
OVERCONFIDENT_FACTOR = 10.0
MC_RUNS, MC_STEPS = 3, 30


def _run(tmp_path, config, sets, data_root):
    return run_experiment(config, sets, data_root, tmp_path / "run").metrics


def test_noise_free_sim_all_estimators_exact(tmp_path, repo_root):
    m = _run(tmp_path, repo_root / "configs" / "planar_sim.yaml",
             ["dataset.noise_free=true", "dataset.num_steps=40", "monte_carlo.runs=1", "output.video=false"],
             tmp_path)
    for name, e in m["estimators"].items():
        assert e["ate_rmse_m"] < NOISE_FREE_TOL_M, name
        assert e["landmark_rmse_m"] < NOISE_FREE_TOL_M, name


def _pipeline(tmp_path, repo_root, sets):
    cfg = load_config(repo_root / "configs" / "planar_sim.yaml", sets)
    return PlanarPipeline(cfg, tmp_path, RunFolder(tmp_path / "run"))


def _poisoned(truth: PlanarGroundTruth) -> PlanarGroundTruth:
    return PlanarGroundTruth(poses=np.full_like(truth.poses, np.nan),
                             landmarks={i: np.full(2, np.nan) for i in truth.landmarks}, info=truth.info)


def test_poisoned_ground_truth_gives_identical_estimates(tmp_path, repo_root, monkeypatch):
    """The loader's ground truth replaced by NaN at the source: every estimator's output is bit-identical.
    Control: evaluation (which must read the truth) of the same results with NaN true landmarks turns the
    landmark RMSE NaN."""
    sets = ["monte_carlo.runs=2", "dataset.num_steps=25", "output.video=false"]
    clean_pipe = _pipeline(tmp_path / "clean", repo_root, sets)
    clean_data = clean_pipe.load()
    clean = clean_pipe.estimate(clean_data)

    real_loader = planar_pipeline.load_planar_dataset

    def poisoning_loader(*args, **kwargs):
        seq, truth = real_loader(*args, **kwargs)
        return seq, _poisoned(truth)

    monkeypatch.setattr(planar_pipeline, "load_planar_dataset", poisoning_loader)
    pipe = _pipeline(tmp_path / "poisoned", repo_root, sets)
    data = pipe.load()
    assert all(np.isnan(t.poses).all() for t in data.truths)  # the poison is in place
    poisoned = pipe.estimate(data)
    assert [r.name for r in poisoned] == [r.name for r in clean] and len(clean) == 6
    for a, b in zip(clean, poisoned):
        np.testing.assert_array_equal(a.poses, b.poses)
        np.testing.assert_array_equal(a.pose_covs, b.pose_covs)
        assert sorted(a.landmarks) == sorted(b.landmarks)
        for i in a.landmarks:
            np.testing.assert_array_equal(a.landmarks[i], b.landmarks[i])
            np.testing.assert_array_equal(a.landmark_covs[i], b.landmark_covs[i])
    m_clean = clean_pipe.evaluate(clean_data, clean)
    for t in clean_data.truths:
        t.landmarks = {i: np.full(2, np.nan) for i in t.landmarks}
    m_nan = clean_pipe.evaluate(clean_data, clean)
    assert np.isfinite(m_clean["estimators"]["ekf"]["landmark_rmse_m"])
    assert math.isnan(m_nan["estimators"]["ekf"]["landmark_rmse_m"])
    assert m_nan["estimators"]["ekf"]["ate_rmse_m"] == m_clean["estimators"]["ekf"]["ate_rmse_m"]


def _mc_metrics(tmp_path, repo_root, estimator_scale: float):
    """Monte Carlo on the simulator; the estimators get the simulator's variances times ``estimator_scale``."""
    pipe = _pipeline(tmp_path, repo_root, [f"monte_carlo.runs={MC_RUNS}", f"dataset.num_steps={MC_STEPS}",
                                            "output.video=false"])
    data = pipe.load()  # simulated with the config's noise
    if estimator_scale != 1.0:
        told = {k: tuple(v * estimator_scale for v in getattr(pipe.cfg.noise, k)) for k in ("motion_var", "meas_var")}
        pipe.cfg = pipe.cfg.model_copy(update={"noise": pipe.cfg.noise.model_copy(update=told)})
    return pipe.evaluate(data, pipe.estimate(data))


def test_monte_carlo_nees_separates_consistent_from_overconfident(tmp_path, repo_root):
    consistent = _mc_metrics(tmp_path / "ok", repo_root, 1.0)
    over = _mc_metrics(tmp_path / "over", repo_root, 1.0 / OVERCONFIDENT_FACTOR)
    lo, hi = (float(v) for v in chi2.ppf([0.025, 0.975], 3 * MC_RUNS) / MC_RUNS)
    assert consistent["dataset"]["seeds"] == list(range(MC_RUNS))
    for name, e in consistent["estimators"].items():
        assert e["nees_band_95"] == pytest.approx([lo, hi], rel=1e-12), name
        assert [r["seed_run"] for r in e["per_run"]] == list(range(MC_RUNS))
        ates = [r["ate_rmse_m"] for r in e["per_run"]]
        assert len(set(ates)) == MC_RUNS  # different seeds, different data
        assert e["ate_rmse_m"] == pytest.approx(np.mean(ates), rel=1e-12)
        assert e["ate_rmse_m_std"] == pytest.approx(np.std(ates, ddof=1), rel=1e-12)
        # the model the simulator draws from: the step-averaged NEES lies in the per-step band ...
        assert lo <= e["nees_mean"] <= hi, (name, e["nees_mean"])
        # ... and told 10x smaller variances, every estimator's NEES leaves it and most steps fall outside
        o = over["estimators"][name]
        assert o["nees_mean"] > hi and o["nees_mean"] > 3 * e["nees_mean"], (name, o["nees_mean"])
        assert o["nees_fraction_in_band"] < 0.5 < e["nees_fraction_in_band"], name
    # metrics say what the estimators were given and, apart, what the simulator drew with
    told = over["estimators"]["ekf"]["noise"]["meas_var"]
    assert told == pytest.approx([v / OVERCONFIDENT_FACTOR for v in over["dataset"]["true_meas_var"]], rel=1e-12)
    assert consistent["estimators"]["ekf"]["noise"]["meas_var"] == consistent["dataset"]["true_meas_var"]
    # the batch smoother minimises the objective: nobody explains the data better
    best = consistent["estimators"]["gtsam_batch"]["graph_error"]
    assert all(e["graph_error"] >= best * (1 - 1e-6) for e in consistent["estimators"].values())
    assert consistent["estimators"]["ekf"]["graph_error"] > 1.01 * best


def test_monte_carlo_trajectories_per_seed_start_at_the_gauge(tmp_path, repo_root):
    _run(tmp_path, repo_root / "configs" / "planar_sim.yaml",
         ["monte_carlo.runs=3", "dataset.num_steps=10", "output.video=false"], tmp_path)
    rows = np.loadtxt(tmp_path / "run" / "trajectories" / "ekf_seed2.tum")
    assert rows.shape == (11, 8)
    # the loop starts at the true pose (0.3 W, 0, pi/2): the gauge every estimator is anchored to
    np.testing.assert_allclose(rows[0, 1:4], [0.3 * 20.0, 0.0, 0.0], atol=1e-9)


def test_freiburg_real_data(tmp_path, repo_root, shared_data):
    m = _run(tmp_path, repo_root / "configs" / "planar_freiburg.yaml", ["output.video=false"], shared_data)
    assert m["dataset"]["dropped_measurements"] == 1
    for name, e in m["estimators"].items():
        np.testing.assert_allclose(e["final_pose"], FREIBURG_FINAL_POSE[name], atol=POSE_ROUNDING, err_msg=name)
        assert e["landmark_rmse_m"] == pytest.approx(FREIBURG_LANDMARK_RMSE_M[name], abs=RMSE_ROUNDING_M), name
        assert sorted(e["final_landmarks"]) == [str(i) for i in range(1, 10)]
        assert e["step_unit"] == "step" and "step_ms" in e
    assert m["estimators"]["ekf"]["landmark_rms_diff_to_reference_m"] < AGREE_MAP_M
    batch = m["estimators"]["gtsam_batch"]
    assert batch["iterations"] == 6  # published: 6 LM iterations; their times are their own key
    assert set(batch["iteration_ms"]) == {"median", "p95", "max"} and "iteration_ms" not in m["estimators"]["ekf"]
    saved = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert saved["estimators"]["gtsam_isam2"]["final_pose"] == pytest.approx(FREIBURG_FINAL_POSE["gtsam_isam2"],
                                                                             abs=POSE_ROUNDING)

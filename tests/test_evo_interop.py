"""evo interop: the evo_ape command on a run folder's TUM files gives metrics.json's ATE, every run writes the
result files evo_ape saves (evo_res compares them), and every Monte Carlo run is paired with its own ground
truth. Runs: the planar simulator, 2 Monte Carlo runs of 30 steps."""
from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from evo.tools.file_interface import load_res_file

from app.core.estimator import EstimatorResult
from app.core.pipeline import Pipeline
from app.core.run_folder import RunFolder
from app.planar.pipeline import PlanarPipeline
from app.runner import run_experiment

SIM_SETS = ["monte_carlo.runs=2", "dataset.num_steps=30", "output.video=false"]
ESTIMATORS = ("ekf", "gtsam_batch", "gtsam_isam2")
EVO_BIN = Path(sys.executable).parent  # evo_ape / evo_res of the environment the tests run in
# the settings slamlab's ATE uses: SE(3) Umeyama alignment (ate_rmse_aligned_m), stamps matched within 20 ms
EVO_APE_SETTINGS = ["-a", "--t_max_diff", "0.02"]
# the same doubles (TUM files at full precision) through the same evo code: only summation order may differ
EVO_MATCH_TOL_M = 1e-9


def _evo(tool: str, args: list[str], cwd: Path, home: Path) -> subprocess.CompletedProcess:
    # evo writes its settings file into $HOME on first use: give it the test's folder
    env = {**os.environ, "HOME": str(home), "MPLBACKEND": "Agg"}
    done = subprocess.run([str(EVO_BIN / tool), *args, "--no_warnings"], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    return done


def evo_ape_rmse(run: Path, reference: str, estimate: str, tmp: Path) -> float:
    """rmse of ``evo_ape tum REF EST -a --t_max_diff 0.02`` run in the run folder (REF, EST relative to it),
    read from the result file it saves as ``tmp/<EST stem>.zip``."""
    saved = tmp / f"{Path(estimate).stem}.zip"
    _evo("evo_ape", ["tum", reference, estimate, *EVO_APE_SETTINGS, "--save_results", str(saved)], run, tmp)
    return float(load_res_file(saved).stats["rmse"])


def per_seed_ground_truth(self, data, result):
    """Each Monte Carlo run's own ground truth, as the planar pipeline's ``ground_truth_for`` should return it."""
    k = result.extra["run_index"]
    truth = data.truths[k]
    if truth.poses is None:
        return None
    stem = "ground_truth" if k == 0 else f"ground_truth_seed{data.seeds[k]}"
    return stem, data.sequences[k].stamps_s, truth.poses


@pytest.fixture(scope="module")
def sim_run(tmp_path_factory, repo_root) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("evo") / "run"
    res = run_experiment(repo_root / "configs" / "planar_sim.yaml", SIM_SETS, out.parent, out)
    return res.path, json.loads((res.path / "metrics.json").read_text())


def test_evo_ape_on_the_run_folder_gives_the_metrics_ate(sim_run, tmp_path):
    run, m = sim_run
    evo = m["evo_ape"]
    assert evo["command"] == "evo_ape tum <reference> <estimate> " + " ".join(EVO_APE_SETTINGS)
    for name in ESTIMATORS:
        listed = evo["results"][name]
        assert listed["reference"] == "trajectories/ground_truth.tum"
        want = m["estimators"][name]["per_run"][0]["ate_rmse_aligned_m"]
        got = evo_ape_rmse(run, listed["reference"], listed["estimate"], tmp_path)
        assert got == pytest.approx(want, abs=EVO_MATCH_TOL_M), name
        # the run's own result file is the one evo_ape saves
        ours, theirs = load_res_file(run / listed["result"]), load_res_file(tmp_path / f"{name}.zip")
        assert ours.info == theirs.info
        assert ours.stats == pytest.approx(theirs.stats, abs=EVO_MATCH_TOL_M)
        assert ours.np_arrays["error_array"] == pytest.approx(theirs.np_arrays["error_array"], abs=EVO_MATCH_TOL_M)


def test_evo_res_compares_the_run_result_files(sim_run, tmp_path):
    run, m = sim_run
    files = [str(run / e["result"]) for e in m["evo_ape"]["results"].values()]
    out = _evo("evo_res", files, tmp_path, tmp_path).stdout
    for e in m["evo_ape"]["results"].values():  # one row per estimator, named by its trajectory file
        assert f"\n{Path(e['estimate']).name} " in out, out
    assert f"{m['estimators']['ekf']['per_run'][0]['ate_rmse_aligned_m']:.6f}" in out


def test_each_seed_paired_with_its_own_ground_truth_when_the_family_supplies_it(tmp_path, repo_root,
                                                                                  monkeypatch):
    """With ground_truth_for returning each run's ground truth, seed 1 has its own ground-truth file and evo_ape on
    it gives metrics.json's figure for that run."""
    monkeypatch.setattr(PlanarPipeline, "ground_truth_for", per_seed_ground_truth)
    res = run_experiment(repo_root / "configs" / "planar_sim.yaml", SIM_SETS, tmp_path, tmp_path / "run")
    m = json.loads((res.path / "metrics.json").read_text())
    listed = m["evo_ape"]["results"]
    assert sorted(listed) == sorted([*ESTIMATORS, *(f"{n}_seed1" for n in ESTIMATORS)])
    assert listed["ekf_seed1"]["reference"] == "trajectories/ground_truth_seed1.tum"
    assert listed["gtsam_isam2_seed1"]["reference"] == "trajectories/ground_truth_seed1.tum"  # written once
    for k, name in ((0, "ekf"), (1, "ekf_seed1")):
        want = m["estimators"]["ekf"]["per_run"][k]["ate_rmse_aligned_m"]
        got = evo_ape_rmse(res.path, listed[name]["reference"], listed[name]["estimate"], tmp_path)
        assert got == pytest.approx(want, abs=EVO_MATCH_TOL_M), name
    # the two runs' truths differ: pairing seed 1 with seed 0's ground truth would give another figure
    wrong = evo_ape_rmse(res.path, "trajectories/ground_truth.tum", listed["ekf_seed1"]["estimate"], tmp_path)
    assert abs(wrong - m["estimators"]["ekf"]["per_run"][1]["ate_rmse_aligned_m"]) > 10 * EVO_MATCH_TOL_M


def test_planar_monte_carlo_seed_has_its_own_ground_truth(sim_run, tmp_path):
    run, m = sim_run
    listed = m["evo_ape"]["results"]["ekf_seed1"]
    assert listed["reference"] == "trajectories/ground_truth_seed1.tum"
    got = evo_ape_rmse(run, listed["reference"], listed["estimate"], tmp_path)
    assert got == pytest.approx(m["estimators"]["ekf"]["per_run"][1]["ate_rmse_aligned_m"], abs=EVO_MATCH_TOL_M)


class _Bare(Pipeline):
    """Only the base's output steps: trajectories, their ground truths and evo results."""

    def load(self):
        return None

    def estimate(self, data):
        return []

    def evaluate(self, data, results):
        return {}

    def plot(self, data, results, metrics):
        return None

    def ground_truth(self, data):
        return STAMPS_S, _line_poses(0.0)


STAMPS_S = np.arange(10, dtype=float)


def _line_poses(offset_y_m: float) -> np.ndarray:
    T = np.tile(np.eye(4), (len(STAMPS_S), 1, 1))
    T[:, 0, 3], T[:, 1, 3] = STAMPS_S, offset_y_m + 0.01 * np.sin(STAMPS_S)
    return T


def test_default_pairing_and_unevaluable_trajectories(tmp_path):
    """Default ground_truth_for: results of the first run (no run_index, or 0) are paired with ground_truth(data),
    another run's are not; a trajectory evo cannot align (a NaN pose) gets a warning instead of a result file."""
    nan = _line_poses(1.0)
    nan[4, 0, 3] = np.nan
    results = [EstimatorResult("plain", "x", STAMPS_S, _line_poses(1.0)),
               EstimatorResult("first_run", "x", STAMPS_S, _line_poses(2.0), extra={"run_index": 0}),
               EstimatorResult("second_run", "x", STAMPS_S, _line_poses(3.0), extra={"run_index": 1}),
               EstimatorResult("broken", "x", STAMPS_S, nan)]
    run = RunFolder(tmp_path)
    pipe = _Bare(None, tmp_path, run)
    pipe.write_trajectories(None, results)
    listed = pipe.write_evo_results()["results"]
    run.close()
    assert sorted(listed) == ["first_run", "plain"]
    assert {e["reference"] for e in listed.values()} == {"trajectories/ground_truth.tum"}
    assert sorted(p.name for p in (tmp_path / "trajectories").iterdir()) == [
        "broken.tum", "first_run.tum", "ground_truth.tum", "plain.tum", "second_run.tum"]
    # the SE(3) alignment removes the constant offset: what is left is the 0.01 m wiggle's difference (none)
    assert listed["plain"]["rmse_m"] == pytest.approx(0.0, abs=EVO_MATCH_TOL_M)
    [warning] = run.warnings
    # checked before evo is called (LAPACK's SVD of a NaN can loop): named as the ATE flags it
    assert warning.startswith("broken: no evo result file (EvoException: tracking_lost: 1 of 10")

"""Run lifecycle: what is checked before a run folder exists, and that a failed run never blocks its retry."""
from __future__ import annotations

import importlib.metadata
import json
import os
import re
import subprocess
import sys
import time
import warnings
from pathlib import Path

import pytest
import yaml

from app.core.errors import ConfigError, DataError, RunFolderError
from app.core.pipeline import require_paths
from app.core.report import load_metrics
from app.core.run_folder import (INCOMPLETE_MARKER, RunFolder, check_finished, place_run, plan_run_folder,
                                 run_status, unfinished_beside)
from app.planar.pipeline import PlanarPipeline
from app import runner
from app.runner import run_experiment, summary_lines

# a small simulator run: every estimator, 2 Monte Carlo runs, no video
SMALL_SIM = ["monte_carlo.runs=2", "dataset.num_steps=20", "output.video=false"]


@pytest.fixture()
def sim_config(repo_root) -> Path:
    return repo_root / "configs" / "planar_sim.yaml"


def _entries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_config_error_creates_no_folder(tmp_path, sim_config):
    with pytest.raises(ConfigError, match="dataset.num_stepz"):
        run_experiment(sim_config, ["dataset.num_stepz=3"], tmp_path, tmp_path / "run")
    assert _entries(tmp_path) == []


def test_input_check_runs_before_the_folder_exists(tmp_path, sim_config, monkeypatch):
    """A family's check_inputs that fails (a missing data file) leaves nothing behind, and is called with the
    validated config and the data root."""
    seen = []

    def missing(cls, cfg, data_root):
        seen.append((cfg.dataset.num_steps, Path(data_root)))
        assert not (tmp_path / "run").exists()
        raise DataError(Path(data_root) / "missing.dat", "file not found")

    monkeypatch.setattr(PlanarPipeline, "check_inputs", classmethod(missing))
    with pytest.raises(DataError, match="missing.dat"):
        run_experiment(sim_config, ["dataset.num_steps=7"], tmp_path / "data", tmp_path / "run")
    assert seen == [(7, tmp_path / "data")]
    assert _entries(tmp_path) == []


def test_require_paths_names_the_missing_path(tmp_path):
    (tmp_path / "present.dat").write_text("x")
    (tmp_path / "folder").mkdir()
    require_paths(tmp_path, {"dataset.a": "present.dat", "dataset.b": "folder", "dataset.c": None})
    with pytest.raises(DataError) as info:
        require_paths(tmp_path, {"dataset.a": "present.dat", "dataset.world_file": "sub/world.dat"})
    assert info.value.path == tmp_path / "sub" / "world.dat"
    assert str(info.value) == f"{tmp_path / 'sub' / 'world.dat'}: not found"


# --- a run writes into a staging folder and is renamed into place when complete ---------------------------

class Boom(RuntimeError):
    pass


def _broken_plot(self, data, results, metrics):
    raise Boom("plotting broke")


def test_failed_run_is_kept_marked_and_the_retry_with_the_same_out_succeeds(tmp_path, sim_config, monkeypatch):
    """A run that raises after estimating (while plotting) leaves --out free, and its folder, FAILED-marked
    with the error and traceback and without metrics.json, beside it; the same command then succeeds."""
    out = tmp_path / "run"
    with monkeypatch.context() as m:
        m.setattr(PlanarPipeline, "plot", _broken_plot)
        with pytest.raises(Boom) as info:
            run_experiment(sim_config, SMALL_SIM, tmp_path, out)
    assert not out.exists()
    [kept] = unfinished_beside(out)
    assert kept.name.startswith("run.failed-")
    assert any(str(kept) in note for note in info.value.__notes__)
    assert _entries(kept) == ["FAILED", "config.yaml", "log.txt", "plots", "trajectories"]
    failed = (kept / "FAILED").read_text()
    assert failed.splitlines()[0] == "Boom: plotting broke" and "Traceback" in failed
    assert run_status(kept) == "failed"
    with pytest.raises(RunFolderError, match="a failed run, not a result .*Boom: plotting broke"):
        check_finished(kept)

    result = run_experiment(sim_config, SMALL_SIM, tmp_path, out)
    assert result.path == out and run_status(out) == "finished"
    assert not (out / INCOMPLETE_MARKER).exists() and not (out / "FAILED").exists()
    check_finished(out)
    assert unfinished_beside(out) == [kept]  # the failed run is still there for inspection


def test_force_moves_the_earlier_run_aside_only_when_the_new_one_is_complete(tmp_path, sim_config, monkeypatch):
    out = tmp_path / "run"
    first = run_experiment(sim_config, SMALL_SIM, tmp_path, out)
    before = (first.path / "metrics.json").read_text()
    with pytest.raises(RunFolderError, match="not empty"):
        run_experiment(sim_config, SMALL_SIM, tmp_path, out)
    with monkeypatch.context() as m:
        m.setattr(PlanarPipeline, "plot", _broken_plot)
        with pytest.raises(Boom):
            run_experiment(sim_config, SMALL_SIM, tmp_path, out, force=True)
    assert (out / "metrics.json").read_text() == before  # a failed --force run replaces nothing
    run_experiment(sim_config, SMALL_SIM + ["seed=5"], tmp_path, out, force=True)
    assert json.loads((out / "metrics.json").read_text())["dataset"]["seeds"] == [5, 6]
    [aside] = [p for p in tmp_path.iterdir() if p.name.startswith("run.replaced-")]
    assert (aside / "metrics.json").read_text() == before


def test_default_folder_and_latest_link_only_for_complete_runs(tmp_path, sim_config, monkeypatch):
    """Without --out: results/<time>_<experiment>, and results/latest moves to a run only when it is complete."""
    monkeypatch.chdir(tmp_path)
    done = run_experiment(sim_config, SMALL_SIM, tmp_path, None).path
    latest = tmp_path / "results" / "latest"
    assert done.parent.resolve() == (tmp_path / "results").resolve() and done.name.endswith("_planar_sim")
    assert latest.resolve() == done.resolve()
    with monkeypatch.context() as m:
        m.setattr(PlanarPipeline, "plot", _broken_plot)
        with pytest.raises(Boom):
            run_experiment(sim_config, SMALL_SIM, tmp_path, None)
    failed = [p for p in (tmp_path / "results").iterdir() if ".failed-" in p.name]
    assert len(failed) == 1 and run_status(failed[0]) == "failed"
    assert latest.resolve() == done.resolve()


def test_run_folder_is_complete_only_once_metrics_json_is_written(tmp_path):
    """metrics.json is the last file of a run and the INCOMPLETE marker goes as it is written."""
    placement = plan_run_folder(tmp_path / "run", "x", started="slamlab run c.yaml")
    assert run_status(placement.staging) == "incomplete"
    assert "slamlab run c.yaml" in (placement.staging / INCOMPLETE_MARKER).read_text()
    with pytest.raises(RunFolderError, match="not complete"):
        place_run(placement)
    run = RunFolder(placement.staging)
    run.write_metrics({"experiment": "x", "estimators": {}})
    run.close()
    assert run_status(placement.staging) == "finished"
    assert place_run(placement) == tmp_path / "run" and not placement.staging.exists()


KILL_WAIT_S = 120.0  # the run must reach its estimators; generous when both cores are busy
POLL_S = 0.05
# long enough that the run is still estimating when it is killed (50 runs x 3 estimators x 150 steps)
LONG_SIM = ["monte_carlo.runs=50", "output.video=false"]


def test_sigkilled_run_is_recognisable_and_not_a_result(tmp_path, repo_root, sim_config):
    out = tmp_path / "run"
    env = {**os.environ, "MPLBACKEND": "Agg"}
    cmd = [str(repo_root / ".venv" / "bin" / "slamlab"), "run", str(sim_config), "--out", str(out)]
    for s in LONG_SIM:
        cmd += ["--set", s]
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + KILL_WAIT_S
        staging = []
        while time.monotonic() < deadline and proc.poll() is None:
            staging = unfinished_beside(out)
            if staging and "dataset planar_sim" in _read(staging[0] / "log.txt"):
                break
            time.sleep(POLL_S)
        assert proc.poll() is None, proc.stderr.read().decode()
        assert staging, "the run never started estimating"
    finally:
        proc.kill()
        proc.wait()
    [killed] = unfinished_beside(out)
    assert not out.exists()
    assert killed.name.startswith("run.incomplete-") and killed.name.endswith(f"-{proc.pid}")
    assert run_status(killed) == "incomplete" and not (killed / "metrics.json").exists()
    assert f"pid {proc.pid}" in (killed / INCOMPLETE_MARKER).read_text()
    with pytest.raises(RunFolderError, match="an incomplete run"):
        check_finished(killed)
    # reports refuse it with one line
    with pytest.raises(DataError, match="finished slamlab run folder"):
        load_metrics(killed)
    done = run_experiment(sim_config, SMALL_SIM, tmp_path, tmp_path / "done").path
    code, err = _cli(["report", str(done), str(killed), "--out", str(tmp_path / "cmp")])
    assert code == 2 and len(err.strip().splitlines()) == 1 and str(killed) in err
    assert not (tmp_path / "cmp").exists()


def _read(path: Path) -> str:
    return path.read_text() if path.is_file() else ""


def _cli(argv: list[str]) -> tuple[int, str]:
    import contextlib
    import io

    from app.cli import main

    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        code = main(argv)
    return code, err.getvalue()


def test_sweep_logs_and_removes_a_failed_runs_folder(tmp_path, sim_config):
    """In a sweep, a failed run's kept folder (``runs/.tmp-<id>-<pid>.failed-*``) is not a result: its log.txt
    goes into ``logs/<id>.log`` and the folder is removed; the index says failed. The sensor file exists (so the
    input check passes) but is malformed, so the run fails mid-way, after its folder was made."""
    from app.sweep.runner import run_sweep

    cfg = yaml.safe_load(sim_config.read_text())
    cfg["dataset"]["num_steps"] = 20
    (tmp_path / "base.yaml").write_text(yaml.safe_dump(cfg))
    spec = {"base": "base.yaml", "set": {"monte_carlo.runs": 1, "output.video": False},
            "matrix": {"datasets": [{"name": "missing", "dataset": {
                "kind": "freiburg", "sensor_file": "malformed.dat", "world_file": None}}],
                "estimators": ["ekf"]}, "retries": 0}
    (tmp_path / "s.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "malformed.dat").write_text("ODOMETRY 0.1 not-a-number 0.0\n")
    result = run_sweep(tmp_path / "s.yaml", tmp_path / "out", workers=1, data_root=tmp_path / "data")
    [row] = result.index
    assert row["status"] == "failed" and "malformed.dat" in row["error"]
    assert _entries(tmp_path / "out" / "runs") == []
    log = (tmp_path / "out" / "logs" / f"{row['id']}.log").read_text()
    assert f"-- run folder log.txt (.tmp-{row['id']}-" in log and ".failed-" in log and "run failed" in log


# --- provenance and the end-of-run summary -------------------------------------------------------------------

def test_metrics_record_provenance(tmp_path, sim_config, repo_root):
    import numpy
    import scipy

    command = ["slamlab", "run", str(sim_config), "--set", "dataset.num_steps=20"]
    res = run_experiment(sim_config, SMALL_SIM, tmp_path, tmp_path / "run", command_line=command)
    prov = json.loads((res.path / "metrics.json").read_text())["provenance"]
    assert prov["command_line"] == f"slamlab run {sim_config} --set dataset.num_steps=20"
    assert prov["packages"]["numpy"] == numpy.__version__ and prov["packages"]["scipy"] == scipy.__version__
    assert set(prov["packages"]) == {"numpy", "scipy", "gtsam", "evo", "open3d", "numba"}
    assert all(isinstance(v, str) for v in prov["packages"].values())  # every one is installed here
    assert prov["python"] == ".".join(map(str, sys.version_info[:3]))
    assert prov["slamlab_version"] == importlib.metadata.version("slamlab")
    assert prov["cpu_count"] == os.cpu_count()
    if (repo_root / ".git").exists():
        assert re.fullmatch(r"[0-9a-f]{40}", prov["git_commit"]) and isinstance(prov["git_dirty"], bool)


def test_provenance_outside_a_checkout_or_without_git(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "SOURCE_DIR", tmp_path)  # not a git checkout
    assert runner.provenance(["x"])["git_commit"] is None
    monkeypatch.setenv("PATH", str(tmp_path))  # no git executable at all
    prov = runner.provenance(["x"])
    assert prov["git_commit"] is None and prov["git_dirty"] is None


def test_run_warnings_reach_metrics_and_the_summary(tmp_path, sim_config, monkeypatch):
    """A warning of the run log and a Python warning raised during the run are in RunResult.warnings,
    metrics.json and the console summary, not only in log.txt."""
    evaluate = PlanarPipeline.evaluate

    def warning_evaluate(self, data, results):
        self.log.warning("landmark 7 seen once: no map estimate")
        warnings.warn("ill-conditioned marginals", RuntimeWarning, stacklevel=1)
        return evaluate(self, data, results)

    monkeypatch.setattr(PlanarPipeline, "evaluate", warning_evaluate)
    res = run_experiment(sim_config, SMALL_SIM, tmp_path, tmp_path / "run")
    assert res.warnings[0] == "landmark 7 seen once: no map estimate"
    assert res.warnings[1].endswith("RuntimeWarning: ill-conditioned marginals") and len(res.warnings) == 2
    assert json.loads((res.path / "metrics.json").read_text())["warnings"] == res.warnings
    lines = res.summary_lines
    assert lines[-4:] == ["warnings (2, also in log.txt):", f"  {res.warnings[0]}", f"  {res.warnings[1]}",
                          f"report: {res.path / 'report.html'}"]
    assert "ill-conditioned marginals" in (res.path / "log.txt").read_text()


def test_summary_table_columns_and_values():
    metrics = {"dataset": {"monte_carlo_runs": 1}, "estimators": {
        "ekf": {"ate_rmse_m": 0.123456, "nees_mean": 3.2, "step_ms": {"median": 0.52}},
        "gtsam_isam2": {"ate_rmse_m": None, "nees_mean": float("nan"), "step_ms": {"median": 1.5}}}}
    lines = summary_lines(metrics, [])
    assert lines[0].split() == ["estimator", "ATE", "[m]", "NEES", "ms/frame"]  # no RPE: no estimator has one
    assert lines[1].split() == ["ekf", "0.1235", "3.2", "0.52"]
    assert lines[2].split() == ["gtsam_isam2", "–", "–", "1.5"]
    assert len(lines) == 3
    assert len({len(line) for line in lines}) == 1  # aligned columns
    many = summary_lines({"dataset": {"monte_carlo_runs": 4}, "estimators": {}}, [f"w{i}" for i in range(25)])
    assert many[1] == "(means over 4 Monte Carlo runs)" and many[-1] == "  ... and 5 more"


def test_record_path_is_relative_inside_the_run_folder(tmp_path):
    """A path into the staging folder would go stale when the run is renamed into place."""
    placement = plan_run_folder(tmp_path / "run", "x")
    run = RunFolder(placement.staging)
    assert run.record_path(placement.staging / "cache" / "render_1") == "cache/render_1"
    assert run.record_path(tmp_path / "data" / "seq") == str(tmp_path / "data" / "seq")
    assert run.record_path(tmp_path / "run.incomplete-other") == str(tmp_path / "run.incomplete-other")
    run.close()

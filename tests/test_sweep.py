"""Sweeps: expansion and ids, up-front validation, isolation of failures, timeouts, worker death,
Ctrl-C and resume, the Dask executor. Runs are tiny planar simulator runs (~1 s each)."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from app.core.errors import ConfigError
from app.sweep.runner import SweepInterrupted, read_index, run_sweep
from app.sweep.spec import expand

REPO = Path(__file__).resolve().parent.parent
BASE = REPO / "configs" / "planar_sim.yaml"
# a run is ~1 s on an idle core; the waits allow for both cores being busy with other tests
RUN_WAIT_S = 120.0
POLL_S = 0.01
HANG_TIMEOUT_S = 10.0  # the endless run is killed after this; a tiny run takes < 2 s (~5 s with both cores busy)
ENDLESS_STEPS = 50_000
TINY_STEPS = 20
TINY = {"monte_carlo.runs": 1, "output.video": False}
TWO_ESTIMATORS = [[{"name": "ekf", "kind": "ekf"}, {"name": "gtsam_batch", "kind": "gtsam_batch"}]]


def tiny_base(folder: Path) -> Path:
    """The planar simulator config, shortened to TINY_STEPS steps."""
    cfg = yaml.safe_load(BASE.read_text())
    cfg["dataset"]["num_steps"] = TINY_STEPS
    path = folder / "tiny_base.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return path


def write_sweep(path: Path, **fields: object) -> Path:
    doc = {"base": tiny_base(path.parent).name, "set": dict(TINY), "matrix": {"estimators": TWO_ESTIMATORS},
           "timeout_s": RUN_WAIT_S, "retries": 0}
    doc.update(fields)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def freiburg(name: str, sensor_file: str) -> dict[str, object]:
    return {"name": name, "dataset": {"kind": "freiburg", "sensor_file": sensor_file, "world_file": None}}


def sim(name: str = "sim") -> dict[str, object]:
    return {"name": name, "dataset": {"kind": "planar_sim", "num_steps": TINY_STEPS}}


def rows_by_id(out: Path) -> dict[str, dict]:
    return {r["id"]: r for r in read_index(out)["runs"]}


def wait_until(predicate, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(POLL_S)
    return bool(predicate())


def assert_consistent(out: Path) -> None:
    """Every ok row has a complete folder; no other row has one; nothing temporary is left."""
    for rid, row in rows_by_id(out).items():
        done = (out / "runs" / rid / "metrics.json").is_file()
        assert done == (row["status"] == "ok"), (rid, row["status"])
    assert not list((out / "runs").glob(".tmp-*"))


def test_expansion_counts_labels_and_stable_ids(tmp_path: Path) -> None:
    path = write_sweep(tmp_path / "s.yaml", matrix={
        "datasets": [sim("a"), {"name": "b", "set": {"dataset.num_landmarks": 10}}],
        "estimators": ["ekf", TWO_ESTIMATORS[0]],
        "grid": {"noise.meas_var": [[0.01, 0.0004], [0.04, 0.0016]], "dataset.sensor_range_m": [6.0, 8.0]},
        "seeds": {"start": 3, "count": 2},
    })
    first, second = expand(path), expand(path)
    assert len(first.runs) == 2 * 2 * 2 * 2 * 2
    assert [r.id for r in first.runs] == [r.id for r in second.runs]
    assert len({r.id for r in first.runs}) == len(first.runs)
    run = first.runs[0]
    assert run.id.startswith("a_ekf_sensor_range_m=6_meas_var=0.01_0.0004_s3-")
    assert run.seed == 3 and run.dataset == "a" and run.estimators == "ekf"
    cfg = yaml.safe_load(run.config_yaml)
    assert cfg["seed"] == 3 and cfg["noise"]["meas_var"] == [0.01, 0.0004]
    assert [e["kind"] for e in cfg["estimators"]] == ["ekf"]
    assert cfg["dataset"]["num_steps"] == TINY_STEPS
    b_cfg = yaml.safe_load(next(r for r in first.runs if r.dataset == "b").config_yaml)
    assert b_cfg["dataset"]["num_landmarks"] == 10
    # the id depends only on the cell's overrides: another seed list leaves shared cells' ids alone
    doc = yaml.safe_load(path.read_text())
    doc["matrix"]["seeds"] = [3]
    path.write_text(yaml.safe_dump(doc))
    assert {r.id for r in expand(path).runs} <= {r.id for r in first.runs}


def test_inline_base_mapping(tmp_path: Path) -> None:
    path = write_sweep(tmp_path / "s.yaml", base={"family": "planar", "dataset": {"kind": "planar_sim"}},
                       matrix={"seeds": [0, 1]})
    runs = expand(path).runs
    assert [r.seed for r in runs] == [0, 1]


@pytest.mark.parametrize("fields, key", [
    ({"matrix": {"grid": {"noise.meas_vr": [[0.1, 0.1]]}}}, "noise.meas_vr"),
    ({"matrix": {"datasets": [{"name": "x", "dataset": {"kind": "planar_sim", "num_stepz": 3}}]}},
     "dataset.num_stepz"),
    ({"matrix": {"grd": {}}}, "matrix.grd"),
    ({"retries": -1}, "retries"),
])
def test_bad_key_fails_before_anything_runs(tmp_path: Path, fields: dict, key: str) -> None:
    path = write_sweep(tmp_path / "s.yaml", **fields)
    out = tmp_path / "out"
    with pytest.raises(ConfigError) as err:
        run_sweep(path, out)
    assert f"'{key}'" in str(err.value) and "\n" not in str(err.value)
    assert not out.exists()


def test_bad_key_cli_one_line_exit_2(tmp_path: Path) -> None:
    path = write_sweep(tmp_path / "s.yaml", matrix={"grid": {"noise.meas_vr": [[0.1, 0.1]]}})
    proc = subprocess.run([sys.executable, "-m", "app.cli", "sweep", str(path), "--out", str(tmp_path / "o")],
                          capture_output=True, text=True, timeout=RUN_WAIT_S)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "noise.meas_vr" in lines[0] and "unknown key" in lines[0]


def test_failures_are_isolated_recorded_and_retried_on_resume(tmp_path: Path) -> None:
    data = tmp_path / "data"
    data.mkdir()
    corrupt = data / "corrupt.dat"
    corrupt.write_text("ODOMETRY 0.1 0.2 0.0\nSENSOR 1 2.0 0.1\nODOMETRY 0.1 oops 0.0\n")
    # two estimator sets, not two seeds, give each dataset two runs: a seed is refused for recorded data
    path = write_sweep(tmp_path / "s.yaml", matrix={
        "datasets": [sim(), freiburg("corrupt", "corrupt.dat"), freiburg("missing", "nowhere.dat")],
        "estimators": [TWO_ESTIMATORS[0], "ekf"]})
    out = tmp_path / "out"
    result = run_sweep(path, out, workers=2, data_root=data)
    rows = rows_by_id(out)
    by_ds = {ds: [r for r in rows.values() if r["dataset"] == ds] for ds in ("sim", "corrupt", "missing")}
    assert [r["status"] for r in by_ds["sim"]] == ["ok", "ok"]
    for r in by_ds["corrupt"]:
        assert r["status"] == "failed"
        assert "corrupt.dat:3" in r["error"] and "'oops' is not a number" in r["error"]
        log = (out / "logs" / f"{r['id']}.log").read_text()
        assert "Traceback" in log and "oops" in log
    for r in by_ds["missing"]:
        assert r["status"] == "failed" and "nowhere.dat" in r["error"] and "not found" in r["error"]
    assert result.count("ok") == 2 and result.count("failed") == 4
    csv_text = (out / "index.csv").read_text()
    assert csv_text.count(",failed,") == 4 and "corrupt.dat:3" in csv_text
    assert_consistent(out)

    # resume: finished runs are skipped (their folders untouched), failed ones retried
    stamps = {r["id"]: (out / "runs" / r["id"] / "metrics.json").stat().st_mtime_ns for r in by_ds["sim"]}
    corrupt.write_text("ODOMETRY 0.1 0.2 0.0\nSENSOR 1 2.0 0.1\nODOMETRY 0.1 0.2 0.0\nSENSOR 1 2.1 0.1\n")
    run_sweep(path, out, workers=2, data_root=data)
    rows = rows_by_id(out)
    for rid, stamp in stamps.items():
        assert (out / "runs" / rid / "metrics.json").stat().st_mtime_ns == stamp
        assert rows[rid]["attempts"] == 1
    for r in rows.values():
        if r["dataset"] == "corrupt":
            assert r["status"] == "ok" and r["attempts"] == 2 and "oops" in r["attempt_errors"][0]
        if r["dataset"] == "missing":
            assert r["status"] == "failed" and r["attempts"] == 2
    assert_consistent(out)


def test_run_past_its_timeout_is_killed_and_marked_timeout(tmp_path: Path) -> None:
    # ENDLESS_STEPS simulator steps take minutes (the EKF alone is ~1 ms per step): far past the timeout
    path = write_sweep(tmp_path / "s.yaml", timeout_s=HANG_TIMEOUT_S, matrix={
        "datasets": [{"name": "endless", "set": {"dataset.num_steps": ENDLESS_STEPS}}, sim()],
        "estimators": TWO_ESTIMATORS})
    out = tmp_path / "out"
    t0 = time.monotonic()
    result = run_sweep(path, out, workers=2)
    rows = {r["dataset"]: r for r in result.index}
    assert rows["endless"]["status"] == "timeout"
    assert f"timed out after {HANG_TIMEOUT_S:g} s" in rows["endless"]["error"]
    assert rows["sim"]["status"] == "ok"
    assert time.monotonic() - t0 < RUN_WAIT_S
    assert "timeout" in (out / "index.csv").read_text()
    assert_consistent(out)


def test_killing_a_run_process_mid_sweep_does_not_stop_the_sweep(tmp_path: Path) -> None:
    path = write_sweep(tmp_path / "s.yaml", retries=1, matrix={
        "datasets": [sim("short"), {"name": "long", "set": {"dataset.num_steps": 120}}],
        "estimators": TWO_ESTIMATORS, "seeds": [0, 1]})
    victim = next(r.id for r in expand(path).runs if r.dataset == "long")
    out = tmp_path / "out"
    done: dict[str, object] = {}
    worker = threading.Thread(target=lambda: done.update(result=run_sweep(path, out, workers=2)))
    worker.start()
    try:
        assert wait_until(lambda: any(p.is_dir() for p in (out / "runs").glob(f".tmp-{victim}-*")), RUN_WAIT_S)
        tmp = next(p for p in (out / "runs").glob(f".tmp-{victim}-*") if p.is_dir())
        os.kill(int(tmp.name.rsplit("-", 1)[1]), signal.SIGKILL)
    finally:
        worker.join(RUN_WAIT_S * 4)
    assert not worker.is_alive()
    rows = rows_by_id(out)
    assert all(r["status"] == "ok" for r in rows.values()), rows
    assert rows[victim]["attempts"] == 2
    assert "killed by SIGKILL" in rows[victim]["attempt_errors"][0]
    assert_consistent(out)


def test_ctrl_c_leaves_consistent_index_and_resume_loses_nothing(tmp_path: Path) -> None:
    path = write_sweep(tmp_path / "s.yaml", matrix={"estimators": TWO_ESTIMATORS, "seeds": list(range(8))})
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "sweep", str(path), "--out", str(out),
                             "--workers", "2", "--no-report"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            # Ctrl-C at its default disposition, as from a shell, whatever this process ignores
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        def some_done() -> bool:
            return (out / "index.json").is_file() and any(
                r["status"] == "ok" for r in read_index(out)["runs"])
        assert wait_until(some_done, RUN_WAIT_S)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=RUN_WAIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert "resume" in err
    rows = rows_by_id(out)
    assert {r["status"] for r in rows.values()} <= {"ok", "pending"}
    finished = {rid for rid, r in rows.items() if r["status"] == "ok"}
    assert 1 <= len(finished) < len(rows)
    assert_consistent(out)
    stamps = {rid: (out / "runs" / rid / "metrics.json").stat().st_mtime_ns for rid in finished}

    result = run_sweep(path, out, workers=2)
    assert result.count("ok") == len(rows)
    for rid, stamp in stamps.items():
        assert (out / "runs" / rid / "metrics.json").stat().st_mtime_ns == stamp
    assert_consistent(out)


def test_interrupt_in_process_keeps_finished_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """KeyboardInterrupt while waiting: running runs are stopped and become pending, finished stay ok."""
    from app.sweep import executor as executor_mod

    path = write_sweep(tmp_path / "s.yaml", matrix={"estimators": TWO_ESTIMATORS, "seeds": [0, 1, 2]})
    out = tmp_path / "out"
    calls = {"n": 0}
    real_wait = executor_mod.LocalExecutor.wait_any

    def wait_then_interrupt(self, futures):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 2:  # after the first run has been recorded
            raise KeyboardInterrupt
        return real_wait(self, futures)

    monkeypatch.setattr(executor_mod.LocalExecutor, "wait_any", wait_then_interrupt)
    with pytest.raises(SweepInterrupted):
        run_sweep(path, out, workers=1)
    rows = rows_by_id(out)
    first, second, third = (r.id for r in expand(path).runs)  # one slot: they run in this order
    assert rows[first]["status"] == "ok" and rows[first]["attempts"] == 1
    assert rows[second]["status"] in ("ok", "pending")  # running when interrupted: kept if it finished meanwhile
    assert rows[third]["status"] == "pending" and rows[third]["attempts"] == 0  # never started
    assert_consistent(out)


def test_dask_local_cluster_runs_a_four_run_sweep(tmp_path: Path) -> None:
    path = write_sweep(tmp_path / "s.yaml", matrix={
        "estimators": TWO_ESTIMATORS, "grid": {"noise.meas_var": [[0.01, 0.0004], [0.04, 0.0016]]},
        "seeds": [0, 1]})
    out = tmp_path / "out"
    result = run_sweep(path, out, executor="dask", workers=2)
    assert result.count("ok") == 4, result.index
    assert_consistent(out)
    metrics = json.loads((out / result.index[0]["path"] / "metrics.json").read_text())
    assert set(metrics["estimators"]) == {"ekf", "gtsam_batch"}


@pytest.mark.parametrize("numba_first", [True, False])
def test_run_process_limits_numba_threads(numba_first):
    """A sweep's run process uses at most compute_threads numba threads (cores split between worker slots),
    whether or not the fork server had already imported numba."""
    code = ("import numba; " if numba_first else "") + (
        "from app.sweep.child import limit_compute_threads; limit_compute_threads(1); "
        "import numba; print(numba.get_num_threads())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "NUMBA_NUM_THREADS": "2"} if numba_first else
                         {k: v for k, v in os.environ.items() if k != "NUMBA_NUM_THREADS"})
    assert out.stdout.strip() == "1", out


@pytest.mark.parametrize("filter_kind, smoother_kinds", [
    ("ekf", ["gtsam_batch", "gtsam_isam2"]),                  # planar
    ("ekf_vislam", ["isam2", "batch_preint", "fixed_lag"]),   # visual-inertial
])
def test_filter_minus_smoother_pairs_every_family(filter_kind: str, smoother_kinds: list[str]) -> None:
    """The filter - smoother differences pair by the estimators' types, so the visual-inertial kinds (which no
    hand-written kind list matched) are paired as the planar ones; odometry (dead reckoning) is in neither."""
    import numpy as np
    import pandas as pd

    from app.sweep.report import differences

    rng = np.random.default_rng(7)
    rows = []
    for seed in range(4):
        for name, kind in [("f", filter_kind), ("odo", "dead_reckoning"), *((k, k) for k in smoother_kinds)]:
            rows.append({"dataset": "d", "seed": seed, "estimator": name, "kind": kind,
                         "ate_rmse_m": float(rng.uniform(0.1, 1.0))})
    df = pd.DataFrame(rows)
    got = differences(df, [], "ate_rmse_m")
    assert sorted(zip(got["filter"], got["smoother"])) == sorted(("f", k) for k in smoother_kinds)
    for _, row in got.iterrows():  # each against a direct paired computation
        f = df[df["estimator"] == "f"].set_index("seed")["ate_rmse_m"]
        s = df[df["estimator"] == row["smoother"]].set_index("seed")["ate_rmse_m"]
        assert row["n"] == 4
        assert row["mean_diff"] == pytest.approx(float((f - s).mean()), rel=1e-12)


@pytest.mark.parametrize("metric, values, scale", [
    ("runtime_s", [0.01, 3.0, 40.0], "log"),     # a filter's and a batch smoother's runtimes: decades apart
    ("nees_mean", [2.5, 300.0], "log"),
    ("ate_rmse_m", [0.1, 0.2], "linear"),        # errors stay linear
    ("runtime_s", [0.0, 3.0], "linear"),         # a zero cannot be shown on a log axis
])
def test_runtime_and_nees_plots_use_a_log_axis(metric: str, values: list[float], scale: str) -> None:
    from matplotlib.figure import Figure

    from app.sweep.report import _log_axis_if

    ax = Figure().add_subplot()
    ax.set_ylabel("runtime [s]")
    _log_axis_if(ax, metric, values)
    assert ax.get_yscale() == scale
    assert ax.get_ylabel() == ("runtime [s], log scale" if scale == "log" else "runtime [s]")

"""Hostile inputs through the command line, the cases tests/test_hostile_inputs.py does not cover: each bad
input is one line on stderr naming the file / line / key with its exit code, before any work where it
can be checked before; each has a control showing the good input still works."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli import main
from app.core.errors import ConfigError, DataError, EXIT_ESTIMATOR_FAILED, EXIT_INTERNAL_ERROR, EXIT_USER_ERROR
from app.experiment import load_config

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
PLANAR_SIM = CONFIG_DIR / "planar_sim.yaml"
# a planar run of a few seconds: one seed, 15 steps, no video
FAST_PLANAR = ["--set", "monte_carlo.runs=1", "--set", "dataset.num_steps=15", "--set", "output.video=false"]


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("slamlab: error: ") and "\n" not in err and "Traceback" not in err, err
    return err


# ------------------------------------------------------------------------------------------------ YAML

def test_a_key_repeated_in_one_yaml_mapping_names_the_file_and_both_lines(tmp_path, capsys):
    """PyYAML keeps the last of two equal keys silently: 'seed: 0' ... 'seed: 5' would run seed 5."""
    text = "family: planar\nseed: 0\ndataset:\n  kind: planar_sim\n  num_steps: 20\n"
    good = tmp_path / "good.yaml"
    good.write_text(text)
    assert main(["dump-config", str(good)]) == 0  # control
    assert "num_steps: 20" in capsys.readouterr().out
    for extra, key, first, line in (("seed: 5\n", "seed", 2, 6), ("  num_steps: 30\n", "num_steps", 5, 6)):
        bad = tmp_path / f"repeated_{key}.yaml"
        bad.write_text(text + extra)
        assert main(["dump-config", str(bad)]) == EXIT_USER_ERROR
        err = _one_line_error(capsys)
        assert f"{bad}:{line}:" in err and f"key '{key}' appears twice" in err and f"first at line {first}" in err
    flow = tmp_path / "flow.yaml"
    flow.write_text("family: planar\nestimators:\n  - {name: ekf, kind: ekf, name: e2}\n")
    assert main(["dump-config", str(flow)]) == EXIT_USER_ERROR
    assert f"{flow}:3:" in _one_line_error(capsys)


def test_anchors_and_aliases_are_no_repeated_keys():
    """The shipped fr2/desk config reuses sections by anchor (&manual) and alias (*manual)."""
    cfg = load_config(CONFIG_DIR / "rgbd_fr2_desk.yaml")
    closures = [e.loop_closure.mode for e in cfg.estimators if getattr(e, "loop_closure", None) is not None]
    assert closures.count("manual") >= 2


@pytest.mark.parametrize("text", ["", "# every line commented out\n#family: planar\n", "\n\n"])
def test_an_empty_experiment_file_is_refused_naming_the_file(tmp_path, capsys, text):
    """An empty or all-comment file (a truncated copy) used to run the default planar experiment."""
    cfg = tmp_path / "empty.yaml"
    cfg.write_text(text)
    assert main(["run", str(cfg), "--out", str(tmp_path / "o")]) == EXIT_USER_ERROR
    err = _one_line_error(capsys)
    assert f"{cfg}: holds no keys" in err and "family" in err
    assert not (tmp_path / "o").exists()
    minimal = tmp_path / "minimal.yaml"  # control: a file naming its family alone is a full default config
    minimal.write_text("family: planar\n")
    assert main(["dump-config", str(minimal)]) == 0
    assert "experiment: planar_sim" in capsys.readouterr().out


def test_unknown_family_names_the_file_and_a_missing_family_says_how_the_file_was_read(tmp_path, capsys):
    bad = tmp_path / "lidar.yaml"
    bad.write_text("family: lidar\n")
    assert main(["dump-config", str(bad)]) == EXIT_USER_ERROR
    err = _one_line_error(capsys)
    assert f"{bad}: key 'family': unknown family 'lidar'" in err
    # an RGB-D file without its family line: its keys are read as planar keys, and the message says so
    text = (CONFIG_DIR / "rgbd_synthetic_short.yaml").read_text()
    assert "family: rgbd\n" in text
    nofamily = tmp_path / "nofamily.yaml"
    nofamily.write_text(text.replace("family: rgbd\n", ""))
    assert main(["dump-config", str(nofamily)]) == EXIT_USER_ERROR
    err = _one_line_error(capsys)
    assert "key 'keyframes': unknown key" in err and "has no 'family' key, so it is read as a planar config" in err
    withfamily = tmp_path / "withfamily.yaml"  # control
    withfamily.write_text(text)
    assert main(["dump-config", str(withfamily)]) == 0
    assert "family: rgbd" in capsys.readouterr().out


# --------------------------------------------------------------------------------------- config values

@pytest.mark.parametrize("config, key", [
    ("planar_sim.yaml", "seed"),
    ("vislam_sim_short.yaml", "seed"),
    ("rgbd_synthetic_short.yaml", "dataset.render.seed"),
])
def test_a_negative_seed_names_its_key_in_every_family(config, key):
    """numpy's SeedSequence refuses negative seeds: before, a traceback in the middle of the run."""
    with pytest.raises(ConfigError, match=rf"key '{key}': seed -1 is negative"):
        load_config(CONFIG_DIR / config, [f"{key}=-1"])
    cfg = load_config(CONFIG_DIR / config, [f"{key}=3"])  # control
    node = cfg
    for part in key.split("."):
        node = getattr(node, part)
    assert node == 3


def test_render_seed_option_negative_is_one_line_before_rendering(tmp_path, capsys):
    traj = tmp_path / "traj.txt"
    traj.write_text("0 0 0 0 0 0 0 1\n1 0.1 0 0 0 0 0 1\n")
    out = tmp_path / "seq"
    assert main(["render", "--trajectory", str(traj), "--out", str(out), "--seed", "-1"]) == EXIT_USER_ERROR
    assert "key 'seed': seed -1 is negative" in _one_line_error(capsys)
    assert not out.exists()


@pytest.mark.parametrize("key, value", [
    ("dataset.num_steps", 10**20),        # numpy: "Maximum allowed dimension exceeded" mid-run before
    ("dataset.num_landmarks", 10**6),     # a 2e6 x 2e6 EKF covariance
    ("monte_carlo.runs", 10**7),
])
def test_planar_simulator_sizes_beyond_memory_name_the_key(key, value):
    from app.planar.config import MAX_MONTE_CARLO_RUNS, MAX_SIM_LANDMARKS, MAX_SIM_STEPS

    bound = {"dataset.num_steps": MAX_SIM_STEPS, "dataset.num_landmarks": MAX_SIM_LANDMARKS,
             "monte_carlo.runs": MAX_MONTE_CARLO_RUNS}[key]
    assert value > bound
    with pytest.raises(ConfigError, match=rf"key '{key}': Input should be less than or equal to {bound}"):
        load_config(PLANAR_SIM, [f"{key}={value}"])
    load_config(PLANAR_SIM, [f"{key}={bound}"])  # control: the bound itself is accepted


def test_model_level_errors_name_their_key_not_an_empty_one(tmp_path, capsys):
    dup = tmp_path / "dup.yaml"
    dup.write_text("family: planar\nestimators:\n  - {name: ekf, kind: ekf}\n  - {name: ekf, kind: gtsam_batch}\n")
    assert main(["run", str(dup), "--out", str(tmp_path / "o")]) == EXIT_USER_ERROR
    err = _one_line_error(capsys)
    assert "key 'estimators': estimator names must be unique, repeated: ['ekf']" in err
    assert "key ''" not in err and "Value error" not in err
    none = tmp_path / "none.yaml"
    none.write_text("family: planar\nestimators: []\n")
    assert main(["dump-config", str(none)]) == EXIT_USER_ERROR
    assert "key 'estimators': at least one estimator is required" in _one_line_error(capsys)
    # an error of a whole model without a key: its message alone (the RGB-D family refuses a top-level seed)
    assert main(["dump-config", str(PLANAR_SIM), "--set", "family=rgbd"]) == EXIT_USER_ERROR
    err = _one_line_error(capsys)
    assert "'seed' is not an RGB-D key" in err and "key ''" not in err and "Value error" not in err
    dup.write_text("family: planar\nestimators:\n  - {name: ekf, kind: ekf}\n  - {name: batch, kind: gtsam_batch}\n")
    assert main(["dump-config", str(dup)]) == 0  # control


@pytest.mark.parametrize("assignment, fragment", [
    ("dataset.num_steps=[1,", "--set value '[1,' is not valid YAML: expected the node content"),
    ("dataset.num_steps={a: 1", "--set value '{a: 1' is not valid YAML"),
    ("dataset..num_steps=5", "--set key 'dataset..num_steps': empty part between dots"),
    ("dataset.=5", "--set key 'dataset.': empty part between dots"),
    (".seed=5", "--set key '.seed': empty part between dots"),
])
def test_malformed_set_is_one_line(capsys, assignment, fragment):
    assert main(["dump-config", str(PLANAR_SIM), "--set", assignment]) == EXIT_USER_ERROR
    assert fragment in _one_line_error(capsys)
    assert main(["dump-config", str(PLANAR_SIM), "--set", "dataset.num_steps=5"]) == 0  # control
    assert "num_steps: 5" in capsys.readouterr().out


# ----------------------------------------------------------------------------------------------- report

def _finished_run(tmp_path: Path) -> Path:
    from app.runner import run_experiment

    overrides = [*FAST_PLANAR[1::2], "estimators=[{name: ekf, kind: ekf}]"]
    return run_experiment(PLANAR_SIM, overrides, tmp_path, tmp_path / "run").path


@pytest.mark.parametrize("doc, fragment", [
    ([1, 2], "expected a JSON object (a slamlab metrics.json), got a list"),
    ({}, "key 'estimators' missing"),
    ({"estimators": 5}, "key 'estimators': expected an object, got a number"),
    ({"estimators": {"ekf": [0.1]}}, "key 'estimators.ekf': expected an object, got a list"),
    ({"estimators": {}, "dataset": "x"}, "key 'dataset': expected an object or null, got a string"),
    ({"estimators": {}, "plots": [{"caption": "no file"}]}, "key 'plots.0': expected an object with a 'file'"),
])
def test_report_on_a_metrics_json_of_the_wrong_shape_names_the_file_and_key(tmp_path, capsys, doc, fragment):
    """Before: AttributeError tracebacks ('list' object has no attribute 'get'); {} gave an empty report."""
    run = tmp_path / "damaged"
    run.mkdir()
    (run / "metrics.json").write_text(json.dumps(doc))
    assert main(["report", str(run), "--out", str(tmp_path / "cmp")]) == EXIT_USER_ERROR
    err = _one_line_error(capsys)
    assert f"{run / 'metrics.json'}: " in err and fragment in err
    assert not (tmp_path / "cmp").exists()


def test_report_control_on_a_finished_run(tmp_path, capsys):
    run = _finished_run(tmp_path)
    assert main(["report", str(run), "--out", str(tmp_path / "cmp")]) == 0
    assert (tmp_path / "cmp" / "report.html").is_file()


def test_sweep_index_of_the_wrong_shape_names_the_file_and_key(tmp_path, capsys):
    from app.sweep.report import check_index_shape
    from app.sweep.runner import _row
    from app.sweep.spec import expand

    sweep = tmp_path / "sweep"
    sweep.mkdir()
    index = sweep / "index.json"
    for doc, fragment in (([], "expected a JSON object, got list"),
                          ({"runs": {}}, "key 'runs': missing or not a list"),
                          ({"runs": [{"id": 1}]}, "key 'runs.0.id': 1 has the wrong type"),
                          ({"runs": [], "grid_keys": [1]}, "key 'grid_keys': expected a list of strings")):
        index.write_text(json.dumps(doc))
        assert main(["report", str(sweep), "--out", str(tmp_path / "rep")]) == EXIT_USER_ERROR
        err = _one_line_error(capsys)
        assert f"{index}: " in err and fragment in err
        assert not (tmp_path / "rep").exists()
    # control: the rows the sweep runner writes pass the check, and one without its status is named
    rows = [_row(run, None) for run in expand(CONFIG_DIR / "sweep_planar_noise.yaml").runs[:3]]
    good = json.loads(json.dumps({"grid_keys": ["noise.meas_var"], "runs": rows}))
    assert check_index_shape(index, good) is good
    del good["runs"][2]["status"]
    with pytest.raises(DataError, match=r"key 'runs\.2\.status' missing"):
        check_index_shape(index, good)


# ------------------------------------------------------------------------------- outputs of commands

def test_data_fetch_to_a_dest_that_is_a_file_is_refused_before_the_download(tmp_path, capsys, monkeypatch):
    import app.rgbd.fetch as fetch

    calls = []
    monkeypatch.setattr(fetch, "fetch_tum", lambda sequence, dest, *a, **k: calls.append(dest) or dest / sequence)
    dest = tmp_path / "afile"
    dest.write_text("x")
    assert main(["data", "fetch", "tum", "freiburg2_desk", "--dest", str(dest)]) == EXIT_USER_ERROR
    assert f"{dest}: exists and is not a folder" in _one_line_error(capsys)
    assert main(["data", "fetch", "tum", "freiburg2_desk", "--dest", str(dest / "sub")]) == EXIT_USER_ERROR
    assert f"{dest} is a file, not a folder" in _one_line_error(capsys)
    assert calls == []
    assert main(["data", "fetch", "tum", "freiburg2_desk", "--dest", str(tmp_path / "tum")]) == 0  # control
    assert calls == [tmp_path / "tum"]


def test_noise_estimate_json_that_is_a_folder_is_refused_before_the_solves(tmp_path, capsys, monkeypatch):
    import app.vislam.noise_estimation as ne

    loaded = []
    real_load = ne.load_measurements
    monkeypatch.setattr(ne, "load_measurements", lambda *a: loaded.append(a) or real_load(*a))
    cfg = str(CONFIG_DIR / "vislam_sim_short.yaml")
    assert main(["noise-estimate", cfg, "--max-solves", "1", "--json", str(tmp_path)]) == EXIT_USER_ERROR
    assert f"{tmp_path}: is a folder; --json needs a file name" in _one_line_error(capsys)
    assert loaded == []
    # control: the estimate is written, an earlier file there is moved aside instead of overwritten
    out = tmp_path / "est" / "sigma.json"
    out.parent.mkdir()
    out.write_text(json.dumps({"marker": "earlier"}))
    assert main(["noise-estimate", cfg, "--max-solves", "1", "--json", str(out)]) == 0
    written = json.loads(out.read_text())
    assert written["config"] == cfg and "marker" not in written and len(loaded) == 1
    kept = [p for p in out.parent.iterdir() if p != out]
    assert len(kept) == 1 and json.loads(kept[0].read_text()) == {"marker": "earlier"}


# ------------------------------------------------------------------------------ an estimator raising mid-run

STEP_THAT_RAISES = 8  # of the 15 steps of FAST_PLANAR: the estimator has done part of its work


def _isam2_raising(monkeypatch, exc_type):
    import app.planar.smoothers as smoothers

    real_step = smoothers.PlanarGtsamISAM2.step
    steps = []

    def step(self, k, frame):
        steps.append(k)
        if len(steps) == STEP_THAT_RAISES:
            raise exc_type(f"raised at step {k}")
        return real_step(self, k, frame)

    monkeypatch.setattr(smoothers.PlanarGtsamISAM2, "step", step)


def test_an_estimator_bug_mid_run_is_one_line_naming_the_kept_folder(tmp_path, capsys, monkeypatch):
    """A bug (TypeError) is no input failure: the run stops; the user gets one line naming the kept folder,
    which holds the resolved config and the traceback (before: a Python traceback on the console)."""
    _isam2_raising(monkeypatch, TypeError)
    out = tmp_path / "run"
    assert main(["run", str(PLANAR_SIM), *FAST_PLANAR, "--out", str(out)]) == EXIT_INTERNAL_ERROR
    err = _one_line_error(capsys)
    assert "internal error" in err and "TypeError: raised at step" in err
    [kept] = tmp_path.glob("run.failed-*")
    assert str(kept) in err and not out.exists()
    assert load_config(kept / "config.yaml").dataset.num_steps == 15  # the resolved config, with the --set
    failed = (kept / "FAILED").read_text()
    assert failed.startswith("TypeError: raised at step") and "Traceback (most recent call last)" in failed


def test_an_estimator_failing_on_its_input_mid_run_keeps_the_others_results(tmp_path, capsys, monkeypatch):
    """Control of the test above: an input failure (RuntimeError, as gtsam raises) is recorded, the run is
    complete with the other estimators' results, exit code 3."""
    _isam2_raising(monkeypatch, RuntimeError)
    out = tmp_path / "run"
    assert main(["run", str(PLANAR_SIM), *FAST_PLANAR, "--out", str(out)]) == EXIT_ESTIMATOR_FAILED
    assert "1 estimator(s) failed: gtsam_isam2" in capsys.readouterr().err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["estimators"]["gtsam_isam2"]["status"] == "failed"
    assert metrics["estimators"]["ekf"]["ate_rmse_m"] > 0
    assert (out / "trajectories" / "ekf.tum").is_file() and (out / "config.yaml").is_file()


def test_an_error_before_the_run_folder_exists_keeps_its_traceback():
    """internal_error only rewrites an exception whose run folder was kept (its traceback is there)."""
    from app.cli import internal_error
    from app.core.errors import InternalError
    from app.runner import KEPT_FOLDER_NOTE

    early = KeyError("no folder yet")
    assert internal_error(early) is early
    late = KeyError("mid-run")
    late.add_note(f"the failed run's {KEPT_FOLDER_NOTE}/tmp/x.failed-1")
    err = internal_error(late)
    assert isinstance(err, InternalError) and "KeyError: 'mid-run'" in str(err)
    assert err.__notes__ == late.__notes__


@pytest.mark.parametrize("config, estimators", [
    ("vislam_sim_short.yaml", "[ekf_vislam, isam2]"),
    ("vio_euroc_v1_01.yaml", "[imu_only, msckf]"),
])
def test_an_estimator_named_twice_in_a_vislam_list_names_the_key(config, estimators):
    """Before: both ran, the second result replaced the first in metrics.json without a word."""
    first = estimators.strip("[]").split(", ")[0]
    repeated = estimators.replace("]", f", {first}]")
    with pytest.raises(ConfigError, match=rf"key 'estimators': estimator names must be unique, repeated: "
                                          rf"\['{first}'\]"):
        load_config(CONFIG_DIR / config, [f"estimators={repeated}"])
    assert list(load_config(CONFIG_DIR / config, [f"estimators={estimators}"]).estimators) == \
        estimators.strip("[]").split(", ")  # control


def test_a_freiburg_landmark_missing_from_the_world_file_names_its_line(tmp_path, capsys):
    """Before: the run finished and the landmark RMSE silently left the unknown landmark out."""
    root = tmp_path / "root"
    (root / "fr").mkdir(parents=True)
    (root / "fr" / "world.dat").write_text("1 2 1\n2 0 4\n")
    sensor = root / "fr" / "sensor.dat"
    cfg = tmp_path / "fr.yaml"
    cfg.write_text("family: planar\ndataset: {kind: freiburg, sensor_file: fr/sensor.dat, world_file: fr/world.dat}\n"
                   "output: {video: false}\nestimators: [{name: ekf, kind: ekf}]\n")
    steps = "ODOMETRY 0.1 0.1 0.0\nSENSOR 1 1.9 0.37\nODOMETRY 0.1 0.1 0.0\nSENSOR 2 3.8 1.5\n"
    sensor.write_text(steps + "ODOMETRY 0.1 0.1 0.0\nSENSOR 99 1.0 0.3\nSENSOR 1 1.8 0.36\n")
    argv = ["run", str(cfg), "--data-root", str(root), "--out", str(tmp_path / "o")]
    assert main(argv) == EXIT_USER_ERROR
    err = _one_line_error(capsys)
    assert f"{sensor}:6: landmark 99 is not in the world file {root / 'fr' / 'world.dat'}" in err
    sensor.write_text(steps + "ODOMETRY 0.1 0.1 0.0\nSENSOR 1 1.8 0.36\n")  # control
    assert main(argv) == 0
    metrics = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert metrics["estimators"]["ekf"]["num_landmarks"] == 2


# ------------------------------------------------------------------------------------------------ RGB-D

def test_a_tum_folder_without_ground_truth_says_nothing_is_scored(tmp_path):
    """A folder without groundtruth.txt runs (a user's own recording), and the run says why ATE / RPE are null;
    the control with the ground truth scores it and has no such note."""
    from conftest import data_root_path, require_data

    src = require_data(data_root_path() / "7scenes_redkitchen" / "rgb.txt", "7-Scenes redkitchen").parent
    notes = {}
    for name, keep in (("with_gt", True), ("without_gt", False)):
        seq = tmp_path / name / "seq"
        seq.mkdir(parents=True)
        for part in ("rgb", "depth", "rgb.txt", "depth.txt") + (("groundtruth.txt",) if keep else ()):
            (seq / part).symlink_to(src / part)
        out = tmp_path / f"run_{name}"
        assert main(["run", str(CONFIG_DIR / "rgbd_7scenes_redkitchen.yaml"), "--data-root", str(seq.parent),
                     "--out", str(out), "--set", "dataset.path=seq", "--set", "dataset.max_frames=8",
                     "--set", "estimators=[{kind: direct_vo, name: direct_vo}]"]) == 0
        metrics = json.loads((out / "metrics.json").read_text())
        notes[name] = [n for n in metrics["notes"] if n.startswith("no ground truth")]
        assert (metrics["estimators"]["direct_vo"]["ate_rmse_m"] is None) == (not keep)
    assert notes["with_gt"] == [] and len(notes["without_gt"]) == 1
    assert "ATE, RPE and NEES are not computed" in notes["without_gt"][0]

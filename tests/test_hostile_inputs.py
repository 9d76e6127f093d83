"""Hostile inputs, one test per class: every bad value is a one-line error naming the key or file:line,
nothing is silently wrong, nothing is written where it must not be, no finished run is lost."""
from __future__ import annotations

import copy
import json
import re
import typing
from pathlib import Path
from typing import Any

import pytest

from _every_key import leaves
from app.core.errors import ConfigError, DataError
from app.experiment import FAMILY_CONFIGS, load_config, validate_raw

CONFIG_DIR = Path(__file__).resolve().parents[1] / "configs"
EXPERIMENT_CONFIGS = sorted(p for p in CONFIG_DIR.glob("*.yaml") if not p.name.startswith("sweep_"))


# ------------------------------------------------------------------ class 1: non-finite / wrong-typed config

def _resolved_configs():
    """A resolved config per shipped experiment file and per family default: together every section kind
    the shipped experiments use."""
    cfgs = [(p.name, load_config(p)) for p in EXPERIMENT_CONFIGS]
    cfgs += [(f"default {f}", load_config(None, family=f)) for f in FAMILY_CONFIGS]
    return cfgs


def _strip(ann: Any) -> Any:
    while typing.get_origin(ann) is typing.Annotated:
        ann = typing.get_args(ann)[0]
    return ann


def _scalar_kinds(ann: Any) -> set[type]:
    """The scalar types (bool, int, float) a leaf annotation admits, through Optional / unions / tuples."""
    ann = _strip(ann)
    if ann in (bool, int, float):
        return {ann}
    if typing.get_origin(ann) is typing.Literal:
        return {type(a) for a in typing.get_args(ann) if type(a) in (bool, int, float)} | {typing.Literal}
    found: set[type] = set()
    for a in typing.get_args(ann):
        if a is not Ellipsis:
            found |= _scalar_kinds(a)
    return found


def _leaf(raw: dict, key: str) -> tuple[Any, str | int]:
    node: Any = raw
    parts = key.split(".")
    for p in parts[:-1]:
        node = node[int(p)] if isinstance(node, list) else node[p]
    last = parts[-1]
    return node, int(last) if isinstance(node, list) else last


def _hostile_cases():
    """(config label, dotted key, value path, hostile value) for every numeric and boolean leaf of every
    resolved config: inf / NaN in a float, a boolean in a number, a number in a boolean."""
    for label, cfg in _resolved_configs():
        base = cfg.model_dump(mode="json")
        for key, ann in leaves(cfg):
            kinds = _scalar_kinds(ann)
            if typing.Literal in kinds:
                continue
            node, last = _leaf(base, key)
            value = node[last]
            # a tuple / list of numbers: the hostile value goes into its first item
            target = f"{key}.0" if isinstance(value, list) and value and not isinstance(value[0], (dict, list)) \
                else key
            if float in kinds:
                yield label, target, float("inf")
                yield label, target, float("nan")
            if (int in kinds or float in kinds) and bool not in kinds:
                yield label, target, True
            if bool in kinds and not (int in kinds or float in kinds):
                yield label, target, 1


def _with(raw: dict, key: str, value: Any) -> dict:
    raw = copy.deepcopy(raw)
    node, last = _leaf(raw, key)
    node[last] = value
    return raw


def test_every_numeric_and_boolean_key_of_every_family_rejects_hostile_values():
    """For EVERY numeric leaf of every shipped config and family default: inf and NaN (floats), true
    (numbers), 1 (booleans) are rejected at config time with the key named. Before: lax pydantic accepted
    true as 1 / 1.0, 1 as true, and inf / NaN in every float field."""
    cases = list(_hostile_cases())
    assert len(cases) > 300  # the walk reached the nested sections of all three families
    accepted, unnamed = [], []
    by_label = dict(_resolved_configs())
    for label, key, value in cases:
        raw = _with(by_label[label].model_dump(mode="json"), key, value)
        try:
            validate_raw(raw, label)
        except ConfigError as exc:
            if f"'{key}'" not in str(exc) and f"'{key.rsplit('.', 1)[0]}'" not in str(exc):
                unnamed.append((label, key, value, str(exc)))
            continue
        accepted.append((label, key, value))
    assert accepted == []
    assert unnamed == []


@pytest.mark.parametrize("override, key, fragment", [
    ("noise.meas_var=[.inf, 0.1]", "noise.meas_var.0", "finite"),
    ("noise.motion_var=[0.1, .nan, 0.01]", "noise.motion_var.1", "finite"),
    ("noise.prior_var=[1e-6, 0, 1e-8]", "noise.prior_var.1", "greater than 0"),
    ("noise.meas_var=[0.1, 0.0]", "noise.meas_var.1", "greater than 0"),
    ("noise.meas_var=[true, 0.1]", "noise.meas_var.0", "boolean"),
    ("dataset.num_steps=true", "dataset.num_steps", "boolean"),
    ("seed=false", "seed", "boolean"),
    ("output.video=1", "output.video", "boolean"),
    ("output.video=yes please", "output.video", "boolean"),
    ("estimators.1.relative_error_tol=0", "estimators.1.relative_error_tol", "greater than 0"),
])
def test_planar_noise_and_numbers_rejected_with_the_key(override, key, fragment):
    with pytest.raises(ConfigError) as exc:
        load_config(None, [override])
    msg = str(exc.value)
    assert f"'{key}'" in msg and fragment in msg and "\n" not in msg


@pytest.mark.parametrize("meas_var", ["[1e300, 1e300]", "[1e6, 1e6]"])
def test_a_measurement_variance_that_leaves_no_weight_is_refused_naming_the_key(tmp_path, meas_var):
    """meas_var 1e300 ran with exit 0 and three identical dead-reckoning results; now the simulator (which
    then produces no observation) and a real dataset both refuse it."""
    from app.runner import run_experiment

    with pytest.raises(ConfigError) as exc:
        run_experiment(None, [f"noise.meas_var={meas_var}", "dataset.num_steps=20", "output.video=false"],
                       tmp_path / "out")
    assert "'noise.meas_var'" in str(exc.value) and "dead reckoning" in str(exc.value)


def test_measurement_weight_check_on_a_real_dataset(shared_data):
    """Freiburg's longest range is 5.2 m: a range sigma of 1e150 m with a bearing sigma over pi is no
    measurement; with an informative bearing (variance 0.1) the same range variance is accepted."""
    from conftest import require_data

    from app.planar.config import FreiburgDatasetConfig, PlanarNoiseConfig
    from app.planar.data import BEARING_SIGMA_MAX_RAD, load_planar_dataset

    require_data(shared_data / "freiburg_ekf" / "sensor_data.dat", "Freiburg EKF-SLAM data")
    ds = FreiburgDatasetConfig(max_steps=40)
    load_planar_dataset(ds, shared_data, PlanarNoiseConfig(meas_var=(1e300, 0.1)), 0)
    load_planar_dataset(ds, shared_data, PlanarNoiseConfig(meas_var=(0.1, 1e300)), 0)
    with pytest.raises(ConfigError, match="'noise.meas_var'.*no measurement carries weight"):
        load_planar_dataset(ds, shared_data, PlanarNoiseConfig(meas_var=(1e300, 1.01 * BEARING_SIGMA_MAX_RAD**2)), 0)


@pytest.mark.parametrize("field, value", [("robust_threshold", -1.0), ("robust_threshold", 0.0),
                                          ("robust_threshold", float("inf"))])
def test_pose_graph_robust_threshold_must_be_positive(field, value):
    from pydantic import ValidationError

    from app.rgbd.backend.gauss_newton import GaussNewtonConfig
    from app.rgbd.backend.gtsam_solver import GtsamLMConfig, Isam2Config
    from app.rgbd.backend.optimise import PGOConfig

    for model in (PGOConfig, GaussNewtonConfig, GtsamLMConfig, Isam2Config):
        with pytest.raises(ValidationError, match=field):
            model(**{field: value})


def test_pgo_cli_rejects_a_negative_robust_threshold_naming_the_option(tmp_path, capsys):
    from app.cli import main

    out = tmp_path / "pgo"
    rc = main(["pgo", "gtsam:pose3example.txt", "--robust", "huber", "--robust-threshold", "-1", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "--robust-threshold" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


# ----------------------------------------------------------------- class 2: strict numbers, UTF-8 text

# tokens float() / int() accept but a data file should not hold (or that overflow)
HOSTILE_FLOATS = ["1_0", "nan", "inf", "-Infinity", "0x10", "1e400", "\u0661", "NaN"]
HOSTILE_INTS = ["1_0", "0x1", "\u0661", "+-1"]


def _freiburg_sensor(tmp_path, range_tok="1.5", id_tok="1"):
    p = tmp_path / "sensor_data.dat"
    p.write_text(f"ODOMETRY 0.1 0.1 0.0\nSENSOR {id_tok} {range_tok} 0.3\n", encoding="utf-8")
    return p


def _freiburg_world(tmp_path, x_tok="2.0", id_tok="1"):
    p = tmp_path / "world.dat"
    p.write_text(f"0 1.0 1.0\n{id_tok} {x_tok} 1.0\n", encoding="utf-8")
    return p


def _victoria(tmp_path, dx_tok="1.0", id_tok="1"):
    p = tmp_path / "vp.txt"
    p.write_text("ODOMETRY 0 1 1.0 0.0 0.5 0.1 0 0 0.1 0 0.1\n"
                 f"ODOMETRY 1 2 {dx_tok} 0.0 0.5 0.1 0 0 0.1 0 0.1\n"
                 f"LANDMARK {id_tok} 7 3.0 4.0 0.4 0 0.4\n", encoding="utf-8")
    return p


INFO_I = "1 0 0 0 0 0 1 0 0 0 0 1 0 0 0 1 0 0 1 0 1"


def _g2o(tmp_path, x_tok="1", id_tok="1"):
    p = tmp_path / "graph.g2o"
    p.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\n"
                 f"VERTEX_SE3:QUAT {id_tok} {x_tok} 0 0 0 0 0 1\n"
                 f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {INFO_I}\n", encoding="utf-8")
    return p


def _load_freiburg(p):
    from app.planar.data import load_freiburg

    return load_freiburg(p)


def _load_world(p):
    from app.planar.data import load_freiburg_world

    return load_freiburg_world(p)


def _load_victoria(p):
    from app.planar.data import load_victoria_park

    return load_victoria_park(p)


def _load_graph(p):
    from app.rgbd.backend.graph import read_graph

    return read_graph(p)


LOADERS = {  # name: (file writer (tmp_path, float token, int token), reader, line of the tokens)
    "freiburg sensor": (lambda d, f="1.5", i="1": _freiburg_sensor(d, f, i), _load_freiburg, 2),
    "freiburg world": (lambda d, f="2.0", i="1": _freiburg_world(d, f, i), _load_world, 2),
    "victoria park": (lambda d, f="1.0", i="1": _victoria(d, f, i), _load_victoria, 2),
    "g2o": (lambda d, f="1", i="1": _g2o(d, f, i), _load_graph, 2),
}


@pytest.mark.parametrize("loader", list(LOADERS))
@pytest.mark.parametrize("token", HOSTILE_FLOATS)
def test_text_loaders_reject_numbers_float_accepts(tmp_path, loader, token):
    write, read, line = LOADERS[loader]
    good = write(tmp_path)
    read(good)  # the unchanged file loads
    p = write(tmp_path, f=token)
    with pytest.raises(DataError) as exc:
        read(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}:{line}:") and repr(token) in msg and "\n" not in msg


@pytest.mark.parametrize("loader", ["freiburg sensor", "freiburg world", "g2o"])
@pytest.mark.parametrize("token", HOSTILE_INTS)
def test_text_loaders_reject_integers_int_accepts(tmp_path, loader, token):
    write, read, line = LOADERS[loader]
    p = write(tmp_path, i=token)
    with pytest.raises(DataError) as exc:
        read(p)
    assert str(exc.value).startswith(f"{p}:{line}:") and repr(token) in str(exc.value)


def test_victoria_park_rejects_integers_int_accepts(tmp_path):
    for token in HOSTILE_INTS:
        p = _victoria(tmp_path, id_tok=token)
        with pytest.raises(DataError) as exc:
            _load_victoria(p)
        assert str(exc.value).startswith(f"{p}:3:") and repr(token) in str(exc.value)


@pytest.mark.parametrize("loader", list(LOADERS))
def test_text_loaders_name_file_and_line_of_a_non_utf8_byte(tmp_path, loader):
    write, read, _ = LOADERS[loader]
    p = write(tmp_path)
    lines = p.read_bytes().split(b"\n")
    lines[1] = lines[1] + b" \xff\xfe"
    p.write_bytes(b"\n".join(lines))
    with pytest.raises(DataError) as exc:
        read(p)
    msg = str(exc.value)
    assert msg.startswith(f"{p}:2:") and "UTF-8" in msg and "\n" not in msg


def test_config_yaml_with_a_non_utf8_byte_is_one_line_naming_file_and_line(tmp_path, capsys):
    from app.cli import main

    p = tmp_path / "c.yaml"
    p.write_bytes(b"seed: 0\nexperiment: caf\xe9\n")
    with pytest.raises(ConfigError) as exc:
        load_config(p)
    assert str(exc.value).startswith(f"{p}:2:") and "UTF-8" in str(exc.value)
    assert main(["run", str(p), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and f"{p}:2:" in err
    assert not (tmp_path / "run").exists()


def test_graph_information_that_overflows_is_a_data_error(tmp_path):
    """Finite entries whose eigenvalues overflow (1.7e308 on the diagonal and one off-diagonal pair): the
    positive-definiteness check compared with inf and let the edge through."""
    p = tmp_path / "graph.g2o"
    info = INFO_I.replace("1", "1.7e308").split()
    info[1] = "1.7e308"  # entry (0, 1)
    p.write_text("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n"
                 "EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 " + " ".join(info) + "\n")
    with pytest.raises(DataError, match=f"{p}:3: .*overflows"):
        _load_graph(p)


def test_strict_parser_grammar():
    from app.core.parsing import strict_float, strict_int

    assert [strict_float(t) for t in ("1", "-2.5", ".5", "1.", "+3e-2", "1E5")] == [1.0, -2.5, 0.5, 1.0, 0.03, 1e5]
    assert strict_int("-12") == -12
    for t in HOSTILE_FLOATS + [" 1", "1 ", "", "1e", "e1", "--1"]:
        with pytest.raises(ValueError):
            strict_float(t)
    assert strict_float("nan", finite=False) != strict_float("nan", finite=False)  # NaN where the format has it
    assert strict_float("-inf", finite=False) == float("-inf")
    for t in HOSTILE_INTS + ["1.0", "1e3", ""]:
        with pytest.raises(ValueError):
            strict_int(t)


def _json_ok(path: Path) -> dict:
    return json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"bare {c} in {path}"))


# ------------------------------------------------------------------------- class 3: path-escaping names

@pytest.mark.parametrize("override, key", [
    ("experiment=../../x", "experiment"),
    ("experiment=/tmp/absolute_experiment", "experiment"),
    ("experiment=..", "experiment"),
    ("estimators.0.name=a/b", "estimators.0.name"),
    ("estimators.0.name=../../../escaped", "estimators.0.name"),
    ("estimators.1.name=/tmp/absolute_estimator", "estimators.1.name"),
    ('estimators.0.name="two\\nlines"', "estimators.0.name"),
])
def test_names_that_become_paths_are_rejected_before_anything_is_written(tmp_path, monkeypatch, override, key):
    from app.runner import run_experiment

    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError) as exc:
        run_experiment(None, [override, "dataset.num_steps=3", "output.video=false"], tmp_path)
    assert f"'{key}'" in str(exc.value)
    assert list(tmp_path.iterdir()) == []  # no results/ folder, nothing beside


@pytest.mark.parametrize("config, override, key", [
    ("rgbd_synthetic_short.yaml", "experiment=../../x", "experiment"),
    ("rgbd_synthetic_short.yaml", "experiment=..", "experiment"),
    ("rgbd_synthetic_short.yaml", "estimators.0.name=../../escaped", "estimators.0.name"),
    ("rgbd_synthetic_short.yaml", "estimators.1.name=/tmp/absolute_estimator", "estimators.1.name"),
    ("vislam_sim_short.yaml", "experiment=../../x", "experiment"),
    ("vislam_sim_short.yaml", "experiment=/tmp/absolute_experiment", "experiment"),
])
def test_names_that_become_paths_in_the_visual_families_are_rejected(tmp_path, monkeypatch, capsys, config,
                                                                   override, key):
    """The RGB-D and visual-inertial experiment names (and the RGB-D estimator names, free-form there) are
    path names as in the planar family: one line naming the key, nothing written."""
    from app.cli import main

    monkeypatch.chdir(tmp_path)
    assert main(["run", str(CONFIG_DIR / config), "--set", override]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"key '{key}'" in err[0]
    assert list(tmp_path.iterdir()) == []


def test_run_folder_paths_stay_inside_their_folder_whatever_the_name(tmp_path):
    """The class guard under the config check: names that reach the run folder code unchecked (another
    family's config, a library caller) are made one path component."""
    import numpy as np

    from app.core.run_folder import RunFolder, plan_run_folder, prepare_output_dir, safe_component

    results = tmp_path / "results"
    for name in ("../../x", "/abs/olute", "..", "a\\b", ""):
        assert "/" not in safe_component(name) and safe_component(name) not in (".", "..", "")
        placement = plan_run_folder(None, name, results_dir=results)
        assert placement.final.resolve().parent == results.resolve()
        assert prepare_output_dir(None, name, results_dir=results).resolve().parent == results.resolve()
    run = RunFolder(tmp_path / "run")
    written = run.write_trajectory_tum("../../escaped", np.zeros(1), np.eye(4)[None])
    assert written.resolve().parent == (tmp_path / "run" / "trajectories").resolve()
    run.close()
    assert not (tmp_path / "escaped.tum").exists()


def test_sweep_ids_from_hostile_labels_stay_inside_runs(tmp_path):
    from app.sweep.spec import expand

    base = {"experiment": "sweep_names", "dataset": {"kind": "planar_sim", "num_steps": 3},
            "estimators": [{"name": "ekf", "kind": "ekf"}], "output": {"video": False}}
    sweep = tmp_path / "s.yaml"
    sweep.write_text(json.dumps({"base": base, "matrix": {
        "datasets": [{"name": "../../up", "set": {"dataset.num_steps": 3}},
                     {"name": "/abs", "set": {"dataset.num_steps": 4}}],
        "estimators": [{"name": "..", "estimators": [{"name": "ekf", "kind": "ekf"}]}]}}))
    runs = expand(sweep).runs
    assert len(runs) == 2
    runs_dir = tmp_path / "out" / "runs"
    for r in runs:
        assert "/" not in r.id and r.id not in (".", "..")
        assert (runs_dir / r.id).resolve().parent == runs_dir.resolve()


# ------------------------------------------------------------- class 4: diverged results, strict JSON

def _strict_json(path: Path) -> Any:
    """JSON as a strict reader takes it: a bare NaN / Infinity fails the test."""
    def refuse(constant: str) -> None:
        raise AssertionError(f"bare {constant} in {path}")

    return json.loads(path.read_text(), parse_constant=refuse)


def test_metrics_writer_writes_null_for_non_finite_values(tmp_path):
    import numpy as np

    from app.core.run_folder import RunFolder, json_text, write_json

    run = RunFolder(tmp_path / "run")
    run.write_metrics({"a": float("inf"), "b": np.float32("nan"), "c": [1.0, -np.inf], "d": {"e": np.nan}})
    run.close()
    doc = _strict_json(tmp_path / "run" / "metrics.json")
    assert (doc["a"], doc["b"], doc["c"], doc["d"]) == (None, None, [1.0, None], {"e": None})
    write_json(tmp_path / "x.json", {"error": float("inf")})
    assert _strict_json(tmp_path / "x.json") == {"error": None}
    assert json_text([np.inf]).strip() == "[\n  null\n]"


@pytest.mark.parametrize("solver", ["gauss-newton", "gtsam-lm", "gtsam-isam2"])
def test_pose_graph_with_a_negative_robust_threshold_is_a_failure_not_a_result(solver):
    """A negative Huber k (the config refuses it; here built without validation) gave our Gauss-Newton a
    negative 'error' of -368 reported as converged, and gtsam a traceback."""
    from app.core.errors import EstimatorFailed
    from app.rgbd.backend.graph import read_graph, resolve_graph_path
    from app.rgbd.backend.optimise import PGOConfig, optimise_pose_graph

    graph = read_graph(resolve_graph_path("gtsam:pose3example.txt"))
    fields = {k: getattr(PGOConfig(), k) for k in PGOConfig.model_fields}
    cfg = PGOConfig.model_construct(**{**fields, "solver": solver, "robust_kernel": "huber",
                                       "robust_threshold": -1.0, "robust_on": "all"})
    with pytest.raises(EstimatorFailed, match=solver):
        optimise_pose_graph(graph, cfg)


HUGE_GRAPH = ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1e300 0 0 0 0 0 1\nVERTEX_SE3:QUAT 2 2 0 0 0 0 0 1\n"
              f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {INFO_I}\nEDGE_SE3:QUAT 1 2 1 0 0 0 0 0 1 {INFO_I}\n")
SINGULAR_GRAPH = ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1\n"
                  "EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 " + INFO_I.replace("1", "1e300") + "\n"
                  "VERTEX_SE3:QUAT 2 2 0 0 0 0 0 1\nEDGE_SE3:QUAT 1 2 1 0 0 0 0 0 1 "
                  + INFO_I.replace("1", "1e300") + f"\nEDGE_SE3:QUAT 0 2 5 0 0 0 0 0 1 {INFO_I}\n")


@pytest.mark.parametrize("solver", ["gauss-newton", "gtsam-lm", "gtsam-isam2"])
def test_pgo_on_an_overflowing_graph_exits_3_with_one_line_and_writes_nothing(tmp_path, capsys, solver):
    from app.cli import main

    graph = tmp_path / "huge.g2o"
    graph.write_text(HUGE_GRAPH)
    out = tmp_path / "pgo"
    assert main(["pgo", str(graph), "--solver", solver, "--out", str(out)]) == 3
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "diverged" in err and solver in err
    assert not out.exists()


def test_pgo_solver_that_throws_on_a_singular_graph_exits_3(tmp_path, capsys):
    """gtsam's iSAM2 throws IndeterminantLinearSystem on information 1e300 next to 1: a traceback before."""
    from app.cli import main

    graph = tmp_path / "singular.g2o"
    graph.write_text(SINGULAR_GRAPH)
    out = tmp_path / "pgo"
    assert main(["pgo", str(graph), "--solver", "gtsam-isam2", "--out", str(out)]) == 3
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "Indeterminate" in err and "Traceback" not in err
    assert not out.exists()


def test_divergence_of_an_estimator_result():
    import numpy as np

    from app.core.estimator import EstimatorResult
    from app.core.pipeline import divergence

    def result(poses, **extra):
        return EstimatorResult("e", "k", np.arange(len(poses), dtype=float), np.asarray(poses, float), extra=extra)

    assert divergence(result([[0, 0, 0], [1, 0, 0]], final_error=2.0)) is None
    assert "not finite" in divergence(result([[0, 0, 0], [np.nan, 0, 0]]))
    assert divergence(result([[0, 0, 0], [np.nan, 0, 0]]), finite_poses=False) is None
    assert "inf" in divergence(result([[0, 0, 0]], final_error=float("inf")))
    assert "negative" in divergence(result([[0, 0, 0]], final_error=-3.0))


# --------------------------------------------------- class 5: numerically singular estimators

SHORT = ["dataset.num_steps=20", "monte_carlo.runs=1", "output.video=false"]


def test_singular_smoothers_fail_alone_the_ekf_result_is_kept_and_the_exit_code_is_3(tmp_path, capsys):
    """Motion variances of 1e-18 make gtsam's batch and iSAM2 solves throw (indeterminant system); the EKF
    copes. Before: the run raised, every estimator's work was lost."""
    from app.cli import main

    out = tmp_path / "run"
    argv = ["run", str(CONFIG_DIR / "planar_sim.yaml"), "--out", str(out), "--set", "noise.motion_var=[1e-18,1e-18,1e-18]"]
    for s in SHORT:
        argv += ["--set", s]
    assert main(argv) == 3
    captured = capsys.readouterr()
    assert "gtsam_batch" in captured.err and "failed" in captured.err
    doc = _strict_json(out / "metrics.json")
    assert doc["failed_estimators"] == ["gtsam_batch", "gtsam_isam2"]
    for name in doc["failed_estimators"]:
        entry = doc["estimators"][name]
        assert entry["status"] == "failed" and "Indeterminate" in entry["error"]
    assert isinstance(doc["estimators"]["ekf"]["ate_rmse_m"], float)
    assert (out / "trajectories" / "ekf.tum").is_file() and not (out / "trajectories" / "gtsam_batch.tum").exists()
    assert any("gtsam_batch (gtsam_batch) FAILED" in n for n in doc["notes"])
    assert "gtsam_batch (gtsam_batch) FAILED" in (out / "report.html").read_text()
    assert "FAILED (2 of 3 estimators" in captured.out


def test_every_estimator_singular_fails_the_run_with_exit_code_3(tmp_path, capsys):
    from app.cli import main

    out = tmp_path / "run"
    argv = ["run", str(CONFIG_DIR / "planar_sim.yaml"), "--out", str(out), "--set", "noise.meas_var=[1e-18,1e-18]"]
    for s in SHORT:
        argv += ["--set", s]
    assert main(argv) == 3
    err = capsys.readouterr().err
    assert "every estimator failed" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    [kept] = [p for p in tmp_path.iterdir() if p.name.startswith("run.failed-")]
    assert "every estimator failed" in (kept / "FAILED").read_text()


def test_an_estimator_bug_is_not_recorded_as_a_numerical_failure(tmp_path):
    """guarded() catches what a solver raises on its input, not a programming error (TypeError)."""
    from app.core.pipeline import Pipeline
    from app.core.run_folder import RunFolder

    class Bare(Pipeline):
        def load(self): ...
        def estimate(self, data): ...
        def evaluate(self, data, results): ...
        def plot(self, data, results, metrics): ...

    run = RunFolder(tmp_path / "run")
    p = Bare(None, tmp_path, run)

    def singular():
        raise RuntimeError("Indeterminant linear system\ndetected near x3")

    def bug():
        raise TypeError("unsupported operand")

    assert p.guarded("a", "kind_a", singular) is None
    assert p.failures[0].error == "RuntimeError: Indeterminant linear system detected near x3"
    with pytest.raises(TypeError):
        p.guarded("b", "kind_b", bug)
    metrics = {"estimators": {}}
    p.record_failures(metrics)
    assert metrics["estimators"]["a"] == {"kind": "kind_a", "status": "failed",
                                          "error": "RuntimeError: Indeterminant linear system detected near x3"}
    run.close()


# -------------------------------------------------------------- class 6: degenerate evaluation

def _stamps_poses(n, positions):
    import numpy as np

    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, 3] = positions
    return np.arange(n, dtype=float), T


def test_ate_of_a_lost_or_degenerate_trajectory_is_null_with_a_flag():
    """evo's Umeyama raised on a trajectory stuck at one point (tracking lost on black frames) and hung in
    LAPACK on positions of 1e300: the estimation was lost with the traceback, or never finished."""
    import numpy as np

    from app.core.trajectory_metrics import ALIGNMENT_FAILED, TRACKING_LOST, ate

    n = 10
    angle = np.linspace(0.0, np.pi, n)
    stamps, gt = _stamps_poses(n, np.c_[np.cos(angle), np.sin(angle), np.zeros(n)])  # a half circle of 1 m
    _, stuck = _stamps_poses(n, np.zeros((n, 3)))
    a = ate(stamps, stuck, stamps, gt)
    assert a["rmse_m"] is None and a["flag"] == ALIGNMENT_FAILED and "Degenerate" in a["flag_reason"]
    assert ate(stamps, stuck, stamps, gt, align="none")["rmse_m"] == pytest.approx(1.0)  # every error 1 m
    _, lost = _stamps_poses(n, np.r_[np.zeros((3, 3)), np.full((n - 3, 3), np.nan)])
    a = ate(stamps, lost, stamps, gt)
    assert a["rmse_m"] is None and a["flag"] == TRACKING_LOST and "7 of 10" in a["flag_reason"]
    _, huge = _stamps_poses(n, np.c_[np.arange(n) * 1e300, np.zeros(n), np.zeros(n)])
    a = ate(stamps, huge, stamps, gt)
    assert a["rmse_m"] is None and a["flag"] == ALIGNMENT_FAILED and "overflows" in a["flag_reason"]
    good = ate(stamps, gt, stamps, gt)
    assert good["flag"] is None and good["rmse_m"] == pytest.approx(0.0, abs=1e-12)


def test_evo_result_of_an_overflowing_trajectory_raises_instead_of_hanging(tmp_path):
    import numpy as np
    from evo import EvoException

    from app.core.run_folder import write_tum
    from app.core.trajectory_metrics import evo_ape_result

    n = 10
    stamps, gt = _stamps_poses(n, np.c_[np.arange(n), np.zeros(n), np.zeros(n)])
    _, huge = _stamps_poses(n, np.c_[np.arange(n) * 1e300, np.zeros(n), np.zeros(n)])
    write_tum(tmp_path / "gt.tum", stamps, gt)
    write_tum(tmp_path / "est.tum", stamps, huge)
    with pytest.raises(EvoException, match="alignment_failed"):
        evo_ape_result(tmp_path / "gt.tum", tmp_path / "est.tum")


def test_a_run_whose_trajectories_cannot_be_aligned_keeps_its_results_and_flags_the_ate(tmp_path):
    from app.runner import run_experiment

    result = run_experiment(None, SHORT + ["dataset.world_size_m=1e300"], tmp_path, tmp_path / "run")
    doc = _strict_json(result.path / "metrics.json")
    for name in ("ekf", "gtsam_batch", "gtsam_isam2"):
        entry = doc["estimators"][name]
        assert entry["ate_rmse_aligned_m"] is None and entry["ate_flag"] == "alignment_failed"
        assert (result.path / "trajectories" / f"{name}.tum").is_file()
    assert any("ATE null" in w for w in doc["warnings"])


def test_an_rgbd_run_on_all_black_frames_keeps_its_results_and_flags_the_ate(tmp_path):
    """All-black frames: the odometry never moves, evo's Umeyama alignment is degenerate. The RGB-D
    evaluation copies the ATE flag as the planar one does: trajectories written, ATE null, flag and reason."""
    import cv2
    import numpy as np

    from app.cli import main

    seq = tmp_path / "data" / "black"
    (seq / "rgb").mkdir(parents=True)
    (seq / "depth").mkdir()
    lines: dict[str, list[str]] = {"rgb": [], "depth": [], "groundtruth": []}
    for i in range(6):
        cv2.imwrite(str(seq / "rgb" / f"{i}.png"), np.zeros((48, 64, 3), np.uint8))
        cv2.imwrite(str(seq / "depth" / f"{i}.png"), np.zeros((48, 64), np.uint16))
        lines["rgb"].append(f"{0.1 * i:.6f} rgb/{i}.png")
        lines["depth"].append(f"{0.1 * i:.6f} depth/{i}.png")
        lines["groundtruth"].append(f"{0.1 * i:.6f} {0.1 * i} {0.01 * i * i} 0 0 0 0 1")  # a curve
    for name, rows in lines.items():
        (seq / f"{name}.txt").write_text("\n".join(rows) + "\n")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps({"family": "rgbd", "experiment": "black", "dataset": {
        "kind": "tum_rgbd", "path": "black", "camera": "custom", "fx": 50, "fy": 50, "cx": 32, "cy": 24},
        "estimators": [{"kind": "open3d_rgbd_odometry", "name": "open3d"}]}))
    out = tmp_path / "run"
    assert main(["run", str(cfg), "--data-root", str(tmp_path / "data"), "--out", str(out)]) == 0
    doc = _strict_json(out / "metrics.json")
    e = doc["estimators"]["open3d"]
    assert e["ate_rmse_m"] is None and e["ate_flag"] == "alignment_failed" and e["ate_flag_reason"]
    assert e["flags"] == ["alignment_failed"] and doc["flagged_estimators"] == {"open3d": ["alignment_failed"]}
    assert (out / "trajectories" / "open3d.tum").is_file()


# ------------------------------------------------------------ class 7: impossible or unwritable --out

def _unwritable_folder(tmp_path) -> Path:
    """A folder no file can be created in: a read-only one, or (as root, to whom permissions do not apply)
    /sys, which is read-only for everyone."""
    import os
    import tempfile

    ro = tmp_path / "read_only"
    ro.mkdir()
    os.chmod(ro, 0o555)
    for candidate in (ro, Path("/sys")):
        try:
            fd, probe = tempfile.mkstemp(dir=candidate)
        except OSError:
            return candidate
        os.close(fd)
        os.unlink(probe)
    from conftest import unavailable

    unavailable("no unwritable folder on this machine (root without a read-only /sys)")


def _bad_outs(tmp_path) -> dict[str, str]:
    (tmp_path / "a_file").write_text("x")
    return {"dot": ".", "under a file": str(tmp_path / "a_file" / "out"),
            "unwritable": str(_unwritable_folder(tmp_path) / "out")}


def _run_argv(out):
    return ["run", str(CONFIG_DIR / "planar_sim.yaml"), "--out", out, "--set", "dataset.num_steps=3"]


def _pgo_argv(out):
    return ["pgo", "gtsam:pose3example.txt", "--out", out]


def _sweep_argv(out, sweep):
    return ["sweep", str(sweep), "--out", out, "--no-report"]


@pytest.mark.parametrize("command", ["run", "pgo", "report", "sweep"])
def test_impossible_out_is_one_line_before_any_work(tmp_path, monkeypatch, capsys, command):
    import app.rgbd.backend.graph as graph_module
    import app.runner as runner_module
    from app.cli import main

    work = tmp_path / "cwd"
    work.mkdir()
    monkeypatch.chdir(work)
    sweep = tmp_path / "s.yaml"
    sweep.write_text(json.dumps({"base": {"dataset": {"kind": "planar_sim", "num_steps": 3}}}))
    done = tmp_path / "done"  # a finished run for report
    (done).mkdir()
    (done / "metrics.json").write_text("{}")

    def no_work(*a, **k):
        raise AssertionError("work started before --out was checked")

    monkeypatch.setattr(graph_module, "read_graph", no_work)
    monkeypatch.setattr(runner_module, "provenance", no_work)  # the run folder's first step
    for label, out in _bad_outs(tmp_path).items():
        argv = {"run": _run_argv, "pgo": _pgo_argv, "report": lambda o: ["report", str(done), "--out", o],
                "sweep": lambda o: _sweep_argv(o, sweep)}[command](out)
        before = sorted(p.name for p in tmp_path.rglob("*") if "read_only" not in str(p))
        code = main(argv)
        err = capsys.readouterr().err
        assert code == 2, (label, err)
        assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, (label, err)
        assert sorted(p.name for p in tmp_path.rglob("*") if "read_only" not in str(p)) == before, label


def test_sweep_with_zero_workers_is_refused_before_anything_is_written(tmp_path, capsys):
    from app.cli import main

    sweep = tmp_path / "s.yaml"
    sweep.write_text(json.dumps({"base": {"dataset": {"kind": "planar_sim", "num_steps": 3}}}))
    out = tmp_path / "sweep_out"
    assert main(["sweep", str(sweep), "--out", str(out), "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("command", ["run", "pgo", "report"])
def test_force_never_moves_the_current_folder_aside(tmp_path, monkeypatch, capsys, command):
    """--out . --force: the working folder itself would have been moved aside (or written into)."""
    from app.cli import main

    monkeypatch.chdir(tmp_path)
    (tmp_path / "keep.txt").write_text("mine")
    done = tmp_path / "done"
    done.mkdir()
    (done / "metrics.json").write_text("{}")
    argv = {"run": _run_argv, "pgo": _pgo_argv, "report": lambda o: ["report", str(done), "--out", o]}[command]
    assert main(argv(".") + ["--force"]) == 2
    assert "current folder" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["done", "keep.txt"]
    assert [p.name for p in tmp_path.parent.iterdir() if p.name.startswith(tmp_path.name + ".")] == []


# ------------------------------------------------------------------ class 8: sweep resume, matrix size

def _tiny_sweep(folder: Path) -> Path:
    base = {"experiment": "resume", "dataset": {"kind": "planar_sim", "num_steps": 5},
            "estimators": [{"name": "ekf", "kind": "ekf"}], "output": {"video": False}}
    sweep = folder / "s.yaml"
    sweep.write_text(json.dumps({"base": base, "matrix": {"seeds": [0, 1]}, "retries": 0}))
    return sweep


@pytest.mark.parametrize("damage", ["missing", "empty", "truncated", "not an object"])
def test_sweep_resume_reruns_a_finished_run_whose_metrics_json_is_broken(tmp_path, damage):
    """Before: a missing metrics.json made the run pending, and its rename then failed on 'Directory not
    empty' at every attempt; an empty or truncated one counted as finished."""
    from app.sweep.runner import read_index, run_sweep

    sweep = _tiny_sweep(tmp_path)
    out = tmp_path / "out"
    first = run_sweep(sweep, out, workers=1, show_progress=False)
    assert first.count("ok") == 2
    broken_id = first.index[0]["id"]
    metrics = out / "runs" / broken_id / "metrics.json"
    text = metrics.read_text()
    if damage == "missing":
        metrics.unlink()
    else:
        metrics.write_text({"empty": "", "truncated": text[: len(text) // 2], "not an object": "[1, 2]"}[damage])
    messages: list[str] = []
    second = run_sweep(sweep, out, workers=1, show_progress=False, log=messages.append)
    assert second.count("ok") == 2
    assert _strict_json(metrics)["experiment"] == "resume"
    [stale] = [p for p in (out / "runs").iterdir() if p.name.startswith(f"{broken_id}.stale-")]
    assert (stale / "config.yaml").is_file()  # moved aside, not deleted
    assert any(broken_id in m and "moved aside" in m for m in messages)
    rows = {r["id"]: r for r in read_index(out)["runs"]}
    assert rows[broken_id]["attempts"] == 2 and rows[first.index[1]["id"]]["attempts"] == 1


def test_sweep_matrix_size_is_bounded_before_it_is_expanded(tmp_path):
    from app.sweep.spec import MAX_SWEEP_RUNS, expand

    sweep = tmp_path / "s.yaml"
    sweep.write_text(json.dumps({"base": {"dataset": {"kind": "planar_sim"}},
                                 "matrix": {"grid": {"noise.meas_var": [[0.1, 0.1]] * 200},
                                            "seeds": {"start": 0, "count": 10**9}}}))
    with pytest.raises(ConfigError, match=f"more than the {MAX_SWEEP_RUNS}") as exc:
        expand(sweep)
    assert "200000000000 runs" in str(exc.value) and "\n" not in str(exc.value)


def test_report_refuses_a_run_whose_metrics_json_is_broken(tmp_path):
    from app.core.errors import RunFolderError
    from app.core.run_folder import check_finished

    run = tmp_path / "run"
    run.mkdir()
    (run / "metrics.json").write_text('{"estimators": {')
    with pytest.raises(RunFolderError, match="not valid JSON"):
        check_finished(run)


# ---------------------------------------------------------------------------- class 9: SIGINT

INTERRUPT_WAIT_S = 120.0  # the run must reach its estimators; generous when both cores are busy
# the log line of an estimator of the second Monte Carlo run ("ekf_seed1: 0.070 s"): every estimator has run
# once, so every module the run imports lazily is loaded and the Ctrl-C lands in the estimation itself, with
# 48 of the 50 runs still to go (measured at load 1.3: 22 s of estimation and 11 s of evaluation after it)
SECOND_MC_RUN_LINE = re.compile(r"^\S+ \S+ INFO \w+_seed1: ", re.MULTILINE)


def test_sigint_says_interrupted_on_stderr_and_in_the_log_and_leaves_no_result(tmp_path):
    import os
    import signal
    import subprocess
    import time

    from app.core.errors import RunFolderError
    from app.core.run_folder import FAILED_MARKER, check_finished, unfinished_beside

    out = tmp_path / "run"
    import sys

    # the interpreter running the tests (a checkout need not hold its own .venv)
    cmd = [sys.executable, "-m", "app.cli", "run", str(CONFIG_DIR / "planar_sim.yaml"), "--out", str(out),
           "--set", "monte_carlo.runs=50", "--set", "output.video=false"]
    # the child starts with Ctrl-C at its default disposition, as from a shell: a SIGINT ignored in this test
    # process (inherited across exec) would make the child's Python ignore it too and the run finish with 0
    proc = subprocess.Popen(cmd, cwd=tmp_path, env={**os.environ, "MPLBACKEND": "Agg"},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + INTERRUPT_WAIT_S
        while time.monotonic() < deadline and proc.poll() is None:
            staging = unfinished_beside(out)
            log = staging[0] / "log.txt" if staging else None
            if log is not None and log.is_file() and SECOND_MC_RUN_LINE.search(log.read_text()):
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stderr.read().decode()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=INTERRUPT_WAIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    err = err.decode()
    assert proc.returncode == 130
    assert "slamlab: interrupted" in err and "Traceback" not in err
    assert not out.exists()
    [kept] = unfinished_beside(out)
    assert kept.name.startswith("run.failed-") and str(kept) in err
    assert "interrupted" in (kept / "log.txt").read_text()
    assert "interrupted" in (kept / FAILED_MARKER).read_text()
    assert not (kept / "metrics.json").exists()
    with pytest.raises(RunFolderError, match="a failed run"):
        check_finished(kept)


# A Ctrl-C at a chosen point of `python -m app.cli`, made deterministic: a module run with -m (as the CLI is)
# replaces one function of the app with one that raises KeyboardInterrupt, then starts the CLI's entry point.
# INTERRUPT_IN_EXEC: raised inside source run by exec(), as a real Ctrl-C is inside a dataclass's generated
# __init__ or scipy's module cloning while the estimators' modules load; CPython 3.11 then sets its
# "unhandled KeyboardInterrupt" flag although the CLI catches the exception.
INTERRUPT_IN_EXEC = 'exec("raise KeyboardInterrupt")'
INTERRUPTING_CHILD = """\
import app.runner
from app import cli


def interrupted(*args, **kwargs):
    {raise_it}


{target} = interrupted
cli.entry()
"""


def _interrupted_cli(tmp_path, target: str, raise_it: str):
    """Run the CLI (``run planar_sim``) under ``python -m`` with ``target`` raising via ``raise_it``; Ctrl-C
    at its default disposition, as from a shell. Returns (return code, stderr)."""
    import os
    import signal
    import subprocess
    import sys

    (tmp_path / "interrupting_cli.py").write_text(INTERRUPTING_CHILD.format(target=target, raise_it=raise_it))
    cmd = [sys.executable, "-m", "interrupting_cli", "run", str(CONFIG_DIR / "planar_sim.yaml"),
           "--out", str(tmp_path / "run")]
    proc = subprocess.run(cmd, cwd=tmp_path, env={**os.environ, "MPLBACKEND": "Agg"}, capture_output=True,
                          text=True, timeout=INTERRUPT_WAIT_S,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    return proc.returncode, proc.stderr


def test_ctrl_c_inside_exec_run_source_exits_130_not_by_sigint(tmp_path):
    """Without the CLI's own exit, CPython kills the process with SIGINT at its end (return code -2)."""
    code, err = _interrupted_cli(tmp_path, "app.runner.run_experiment", INTERRUPT_IN_EXEC)
    assert code == 130, err
    assert "slamlab: interrupted" in err and "Traceback" not in err


def test_ctrl_c_while_the_command_group_is_built_is_interrupted_not_a_traceback(tmp_path):
    code, err = _interrupted_cli(tmp_path, "cli.make_app", "raise KeyboardInterrupt")
    assert code == 130, err
    assert "slamlab: interrupted" in err and "Traceback" not in err


def test_every_reachable_config_model_inherits_the_strict_number_rules():
    """The class fix lives in StrictModel: a config section built on BaseModel would accept inf, NaN and
    booleans again."""
    from app.core.config import StrictModel
    from test_config import _reachable_config_models  # tests/ is on the import path, as for _rgbd_synth

    models = _reachable_config_models()
    assert len(models) > 30
    assert [m.__qualname__ for m in models if not issubclass(m, StrictModel)] == []
    assert all(m.model_config.get("allow_inf_nan") is False for m in models)


@pytest.mark.parametrize("command", ["run", "pgo"])
def test_default_results_folder_that_cannot_be_created_is_one_line(tmp_path, monkeypatch, capsys, command):
    """Without --out the run goes to ./results/: in a folder that cannot be written that was a
    PermissionError traceback."""
    from app.cli import main

    monkeypatch.chdir(_unwritable_folder(tmp_path))
    argv = {"run": ["run", str(CONFIG_DIR / "planar_sim.yaml"), "--set", "dataset.num_steps=3"],
            "pgo": ["pgo", "gtsam:pose3example.txt"]}[command]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "not writable" in err and len(err.strip().splitlines()) == 1

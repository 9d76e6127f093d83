"""Hostile inputs, one test per class: every bad value is a one-line error naming the key or file:line,
nothing is silently wrong, nothing is written where it must not be, no finished run is lost."""
from __future__ import annotations

import copy
import json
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

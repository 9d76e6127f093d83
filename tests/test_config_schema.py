"""The schema walk of app/config_schema.py and what is built on it: `slamlab list` generated from the
schemas, "did you mean" for unknown keys, the default config of every family, the JSON Schema, and
the CLI choices derived from the library's constants."""
from __future__ import annotations

import json
from typing import Annotated, Literal

import pytest
import yaml
from pydantic import Field

from app.cli import main
from app.config_schema import (choice_enum, field_choices, minimal_raw, model_at, section_kinds,
                               suggest_key, union_tags)
from app.core.config import StrictModel
from app.core.errors import ConfigError
from app.experiment import FAMILY_CONFIGS, catalogue, experiment_model, load_config
from conftest import REPO_ROOT, unavailable


# ------------------------------------------------------------------- a toy schema, independent of the families

class ToyInner(StrictModel):
    num_steps: int = Field(3, description="d")


class ToySimDataset(StrictModel):
    kind: Literal["toy_sim"] = Field("toy_sim", description="d")
    inner: ToyInner = Field(default_factory=ToyInner, description="d")


class ToyFileDataset(StrictModel):
    kind: Literal["toy_file"] = Field("toy_file", description="d")
    path: str = Field(description="d (required: this kind cannot be a default)")


class ToyFilter(StrictModel):
    kind: Literal["toy_filter"] = Field("toy_filter", description="d")
    name: str = Field("f", description="d")
    gate_probability: float = Field(0.99, description="d")


class ToySmoother(StrictModel):
    kind: Literal["toy_smoother_a", "toy_smoother_b"] = Field("toy_smoother_a", description="d")
    name: str = Field("s", description="d")
    window_s: float = Field(3.0, description="d")


ToyDataset = Annotated[ToyFileDataset | ToySimDataset, Field(discriminator="kind")]
ToyEstimator = Annotated[ToyFilter | ToySmoother, Field(discriminator="kind")]


class ToyExperiment(StrictModel):
    family: Literal["toy"] = Field("toy", description="d")
    experiment: str = Field(description="d")
    dataset: ToyDataset = Field(description="d")
    estimators: list[ToyEstimator] = Field(default_factory=list, description="d")
    names: list[Literal["a", "b"]] = Field(default_factory=list, description="d")


def test_section_kinds_reads_tagged_unions_lists_and_literals():
    assert section_kinds(ToyExperiment, "dataset") == ["toy_file", "toy_sim"]
    assert section_kinds(ToyExperiment, "estimators") == ["toy_filter", "toy_smoother_a", "toy_smoother_b"]
    assert section_kinds(ToyExperiment, "names") == ["a", "b"]
    assert section_kinds(ToyExperiment, "no_such_section") == []


def test_union_tags_are_every_discriminator_value():
    assert union_tags(ToyExperiment) == {"toy_file", "toy_sim", "toy_filter", "toy_smoother_a", "toy_smoother_b"}


def test_model_at_follows_error_locations_through_tags_and_list_items():
    assert model_at(ToyExperiment, ()) is ToyExperiment
    assert model_at(ToyExperiment, ("dataset", "toy_sim")) is ToySimDataset
    assert model_at(ToyExperiment, ("dataset", "toy_sim", "inner")) is ToyInner
    assert model_at(ToyExperiment, ("estimators", 1, "toy_smoother_b")) is ToySmoother
    assert model_at(ToyExperiment, ("dataset", "no_such_kind")) is None
    assert model_at(ToyExperiment, ("experiment",)) is None  # a string, not a model


@pytest.mark.parametrize("raw,loc,expected", [
    ({"dataset": {"kind": "toy_sim", "inner": {"num_stepz": 1}}}, ("dataset", "toy_sim", "inner", "num_stepz"),
     "num_steps"),
    ({"dataset": {"kind": "toy_sim"}, "estimators": [{"kind": "toy_smoother_a", "windw_s": 1}]},
     ("estimators", 0, "toy_smoother_a", "windw_s"), "window_s"),
    ({"dataset": {"kind": "toy_sim"}, "datset": {}}, ("datset",), "dataset"),
])
def test_unknown_key_location_from_pydantic_gets_the_nearest_key(raw, loc, expected):
    """The locations are pydantic's own (tags included), so the walk matches what validation reports."""
    from pydantic import ValidationError

    with pytest.raises(ValidationError) as exc:
        ToyExperiment.model_validate({"experiment": "x", **raw})
    locs = [e["loc"] for e in exc.value.errors() if e["type"] == "extra_forbidden"]
    assert locs == [loc]
    assert suggest_key(ToyExperiment, loc) == expected


def test_no_suggestion_for_an_unrelated_key():
    assert suggest_key(ToyExperiment, ("dataset", "toy_sim", "inner", "zzzzzz")) is None


def test_minimal_raw_fills_required_keys_with_a_kind_that_needs_no_file():
    raw = minimal_raw(ToyExperiment, {"family": "toy"})
    assert raw == {"family": "toy", "experiment": "toy", "dataset": {"kind": "toy_sim"}}
    ToyExperiment.model_validate(raw)


def test_choice_enum_and_field_choices():
    assert field_choices(ToySmoother, "kind") == ("toy_smoother_a", "toy_smoother_b")
    with pytest.raises(TypeError):
        field_choices(ToySmoother, "window_s")
    E = choice_enum("E", ["gauss-newton", "gtsam-lm"])
    assert [e.value for e in E] == ["gauss-newton", "gtsam-lm"] and E("gtsam-lm") == "gtsam-lm"


# ------------------------------------------------------------------- slamlab list

def _kinds_from_json_schema(schema: dict, section: str) -> set[str]:
    """The kinds of a section read from the family's JSON Schema (an independent route: pydantic's own
    rendering of the same models), for comparison with the walk of the annotations."""
    defs = schema.get("$defs", {})

    def resolve(node):
        return defs[node["$ref"].split("/")[-1]] if "$ref" in node else node

    def kinds(node) -> set[str]:
        node = resolve(node)
        out: set[str] = set()
        for key in ("oneOf", "anyOf"):
            for sub in node.get(key, []):
                out |= kinds(sub)
        if node.get("type") == "array":
            out |= kinds(node["items"])
        if "const" in node:
            out.add(node["const"])
        out |= set(node.get("enum", []))
        kind = node.get("properties", {}).get("kind")
        if kind is not None:
            out |= kinds(kind)
        return out

    return kinds(schema["properties"][section])


@pytest.mark.parametrize("family", list(FAMILY_CONFIGS))
def test_list_shows_every_kind_the_schema_accepts(family, capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    block = out.split(f"family {family}:\n")[1].split("family ")[0]
    listed = {line.split(":", 1)[0].strip(): [k.strip() for k in line.split(":", 1)[1].split(",") if k.strip()]
              for line in block.strip().splitlines()}
    schema = experiment_model(family).model_json_schema()
    for section, key in (("dataset", "datasets"), ("estimators", "estimators")):
        expected = _kinds_from_json_schema(schema, section)
        assert expected, (family, section)  # the schema route found kinds at all
        assert set(listed[key]) == expected, (family, section)
        assert listed[key] == catalogue(family)[key]


def test_list_follows_a_schema_it_has_never_seen(monkeypatch, capsys):
    """Nothing is hand-kept: a new family (or a new kind in a family) appears without touching the CLI."""
    import app.experiment

    real = app.experiment.experiment_model
    monkeypatch.setitem(FAMILY_CONFIGS, "toy", "tests.test_config_schema:ToyExperiment")
    monkeypatch.setattr(app.experiment, "experiment_model", lambda f: ToyExperiment if f == "toy" else real(f))
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert ("family toy:\n  datasets:   toy_file, toy_sim\n"
            "  estimators: toy_filter, toy_smoother_a, toy_smoother_b\n") in out


# ------------------------------------------------------------------- did you mean

@pytest.mark.parametrize("family,assignment,key,suggestion", [
    ("planar", "dataset.num_stepz=3", "dataset.num_stepz", "num_steps"),
    ("planar", "monte_carl.runs=2", "monte_carl", "monte_carlo"),
    ("rgbd", "dataset.render.camra=fr1", "dataset.render.camra", "camera"),
    ("rgbd", "estimators.0.alignmnt.levels=3", "estimators.0.alignmnt", "alignment"),
    ("vislam", "gtsam.huberk=1", "gtsam.huberk", "huber_k"),
])
def test_unknown_key_suggests_the_nearest_valid_key(family, assignment, key, suggestion):
    """At the top level, in a tagged section (dataset), in a nested model and in a list of tagged items."""
    with pytest.raises(ConfigError) as exc:
        load_config(None, [assignment], family=family)
    msg = str(exc.value)
    assert f"key '{key}': unknown key (did you mean '{suggestion}'?)" in msg and "\n" not in msg


def test_unknown_key_in_a_yaml_file_through_the_cli(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("family: planar\ndataset: {kind: planar_sim, num_stepz: 3}\n")
    assert main(["dump-config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err == f"slamlab: error: {bad}: key 'dataset.num_stepz': unknown key (did you mean 'num_steps'?)\n"


def test_render_config_unknown_key_suggests(tmp_path):
    from app.commands.render import load_render_config

    with pytest.raises(ConfigError, match=r"key 'sensor.depth_noise_k_per_mm': unknown key \(did you mean "
                                          r"'depth_noise_k_per_m'\?\)"):
        load_render_config(None, {"sensor": {"depth_noise_k_per_mm": 1.0}})


# ------------------------------------------------------------------- dump-config and schema

@pytest.mark.parametrize("family", list(FAMILY_CONFIGS))
def test_dump_config_of_every_family_round_trips(family, tmp_path, capsys):
    assert main(["dump-config", "--family", family]) == 0
    text = capsys.readouterr().out
    assert yaml.safe_load(text)["family"] == family
    p = tmp_path / "dumped.yaml"
    p.write_text(text)
    assert load_config(p).model_dump() == load_config(None, family=family).model_dump()


def test_dump_config_vislam_accepts_overrides(capsys):
    assert main(["dump-config", "--family", "vislam", "--set", "dataset.duration_s=5"]) == 0
    assert yaml.safe_load(capsys.readouterr().out)["dataset"]["duration_s"] == 5.0


def test_dump_config_rejects_file_and_family_together(tmp_path, capsys):
    p = tmp_path / "c.yaml"
    p.write_text("family: planar\n")
    assert main(["dump-config", str(p), "--family", "rgbd"]) == 2
    assert "not both" in capsys.readouterr().err


def _validator(schema):
    try:
        import jsonschema
    except ImportError:
        unavailable("jsonschema is not installed (needed to check the written schema)")
    return jsonschema.Draft202012Validator(schema)


def test_schema_validates_every_shipped_config_and_rejects_a_typo(tmp_path, capsys):
    out = tmp_path / "slamlab.schema.json"
    assert main(["schema", "--out", str(out)]) == 0
    validator = _validator(json.loads(out.read_text()))
    configs = [p for p in sorted((REPO_ROOT / "configs").glob("*.yaml")) if not p.name.startswith("sweep_")]
    assert len(configs) >= 3 * len(FAMILY_CONFIGS)
    for p in configs:
        errors = list(validator.iter_errors(yaml.safe_load(p.read_text())))
        assert errors == [], (p.name, [e.message for e in errors][:3])
    typo = yaml.safe_load((REPO_ROOT / "configs" / "planar_sim.yaml").read_text())
    typo.setdefault("dataset", {"kind": "planar_sim"})["num_stepz"] = 3
    assert not validator.is_valid(typo)


@pytest.mark.parametrize("family", list(FAMILY_CONFIGS))
def test_schema_of_one_family(family, capsys):
    assert main(["schema", "--family", family]) == 0
    schema = json.loads(capsys.readouterr().out)
    validator = _validator(schema)
    assert validator.is_valid(load_config(None, family=family).model_dump(mode="json"))
    other = next(f for f in FAMILY_CONFIGS if f != family)
    assert not validator.is_valid({"family": other})


def test_schema_out_refuses_an_existing_file_and_force_moves_it_aside(tmp_path, capsys):
    out = tmp_path / "s.json"
    out.write_text("precious")
    assert main(["schema", "--out", str(out)]) == 2
    assert out.read_text() == "precious" and len(capsys.readouterr().err.splitlines()) == 1
    assert main(["schema", "--out", str(out), "--force"]) == 0
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("s.replaced-")]
    assert len(aside) == 1 and aside[0].read_text() == "precious" and aside[0].suffix == ".json"
    assert json.loads(out.read_text())["$schema"].startswith("https://json-schema.org/")


# ------------------------------------------------------------------- choices in --help

def _help(argv, capsys) -> str:
    assert main(argv + ["--help"]) == 0
    return capsys.readouterr().out


def test_choices_come_from_the_library_and_show_in_help(capsys, monkeypatch):
    monkeypatch.setenv("COLUMNS", "400")  # rich and click wrap / truncate the option table at the width
    from app.rgbd.backend.optimise import SOLVERS, PGOConfig
    from app.rgbd.frontend.alignment import DirectAlignmentConfig
    from app.rgbd.tum import CAMERAS
    from app.sweep.executor import DaskExecutor, LocalExecutor

    cases = [
        (["pgo"], "|".join(SOLVERS)),
        (["pgo"], "|".join(field_choices(PGOConfig, "robust_kernel"))),
        (["pgo"], "|".join(field_choices(PGOConfig, "robust_on"))),
        (["align"], "|".join(field_choices(DirectAlignmentConfig, "robust"))),
        (["render"], "|".join(CAMERAS)),
        (["sweep"], f"{LocalExecutor.name}|{DaskExecutor.name}"),
        (["dump-config"], "|".join(FAMILY_CONFIGS)),
    ]
    for argv, choices in cases:
        text = " ".join(_help(argv, capsys).split()).replace(" | ", "|")
        assert choices in text, (argv, choices)


@pytest.mark.parametrize("argv", [
    ["pgo", "gtsam:pose3example.txt", "--solver", "gauss_newton"],
    ["pgo", "gtsam:pose3example.txt", "--robust", "tukey"],
    ["sweep", "s.yaml", "--out", "o", "--executor", "ray"],
    ["render", "--trajectory", "t.txt", "--out", "o", "--camera", "fr4"],
    ["align", "--ref-rgb", "a", "--ref-depth", "b", "--target-rgb", "c", "--target-depth", "d", "--robust", "l2"],
])
def test_a_value_outside_the_choices_is_a_one_line_usage_error(argv, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "Invalid value" in err and argv[-1] in err

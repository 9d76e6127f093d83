"""Config loading: strict keys at every level, overrides, one-line errors naming the key or file."""
import pytest

from app.experiment import config_to_yaml, load_config
from app.core.errors import ConfigError


def test_defaults_resolve_and_round_trip(tmp_path):
    cfg = load_config(None)
    p = tmp_path / "c.yaml"
    p.write_text(config_to_yaml(cfg))
    assert load_config(p) == cfg


@pytest.mark.parametrize(
    "text, key",
    [
        ("bogus: 1\n", "bogus"),
        ("dataset: {kind: planar_sim, num_stepz: 3}\n", "dataset.num_stepz"),
        ("noise: {motion_var: [0.1, 0.1, 0.01], extra: 1}\n", "noise.extra"),
        ("estimators: [{name: a, kind: ekf, typo: 1}]\n", "estimators.0.typo"),
        ("output: {video: true, fpss: 3}\n", "output.fpss"),
        ("monte_carlo: {runs: 0}\n", "monte_carlo.runs"),
        ("seed: abc\n", "seed"),
    ],
)
def test_bad_keys_and_values_name_the_key(tmp_path, text, key):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(p)
    msg = str(e.value)
    assert f"'{key}'" in msg and str(p) in msg and "\n" not in msg


def test_negative_variance_rejected(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("noise: {meas_var: [-0.1, 0.1]}\n")
    with pytest.raises(ConfigError, match="noise.meas_var.0"):
        load_config(p)


def test_missing_file_and_invalid_yaml(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "nope.yaml")
    p = tmp_path / "broken.yaml"
    p.write_text("a: [1, 2\nb: 3\n")
    with pytest.raises(ConfigError, match=r"broken.yaml:\d+"):
        load_config(p)


def test_overrides_apply_and_are_validated(tmp_path):
    cfg = load_config(None, ["dataset.num_steps=7", "estimators.1.max_iterations=9", "noise.meas_var=[0.2, 0.3]"])
    assert cfg.dataset.num_steps == 7
    assert cfg.estimators[1].max_iterations == 9
    assert cfg.noise.meas_var == (0.2, 0.3)
    # estimators are a union tagged by kind: switching a batch estimator to iSAM2 leaves its batch-only keys,
    # which are named instead of being ignored
    with pytest.raises(ConfigError, match="'estimators.1.max_iterations': unknown key"):
        load_config(None, ["estimators.1.kind=gtsam_isam2"])
    cfg = load_config(None, ["dataset.kind=freiburg"])
    assert cfg.dataset.kind == "freiburg"
    with pytest.raises(ConfigError, match="'dataset.nope'"):
        load_config(None, ["dataset.nope=1"])
    with pytest.raises(ConfigError, match="index 9 out of range"):
        load_config(None, ["estimators.9.kind=ekf"])
    with pytest.raises(ConfigError, match="KEY=VALUE"):
        load_config(None, ["novalue"])


def test_unknown_family(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("family: quantum\n")
    with pytest.raises(ConfigError, match="unknown family 'quantum'"):
        load_config(p)


def test_duplicate_estimator_names_rejected(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("estimators: [{name: a, kind: ekf}, {name: a, kind: gtsam_batch}]\n")
    with pytest.raises(ConfigError, match="unique"):
        load_config(p)


def test_every_shipped_config_validates(repo_root):
    from app.sweep.spec import expand

    paths = sorted((repo_root / "configs").glob("*.yaml"))
    assert paths
    for p in paths:
        if p.name.startswith("sweep_"):
            assert expand(p).runs  # a sweep validates every one of its cells up front
        else:
            load_config(p)


def _reachable_config_models():
    """Every pydantic model reachable from the three experiment schemas and the sweep file schema (the walk of
    app.docgen: nested models in field annotations, through unions, lists and Optional)."""
    from app.experiment import FAMILY_CONFIGS, experiment_model
    from app.config_schema import models_in
    from app.sweep.spec import SweepSpec

    seen = []

    def walk(model):
        if model in seen:
            return
        seen.append(model)
        for field in model.model_fields.values():
            for sub in models_in(field.annotation):
                walk(sub)

    for family in FAMILY_CONFIGS:
        walk(experiment_model(family))
    walk(SweepSpec)
    return seen


def test_every_reachable_config_model_forbids_unknown_keys():
    """extra="forbid" at every level (kiss-icp silently accepts nested typos): every model reachable from
    each family's experiment schema and the sweep file schema."""
    from app.experiment import FAMILY_CONFIGS

    models = _reachable_config_models()
    assert len(models) > 3 * len(FAMILY_CONFIGS)  # the walk really descended into nested sections
    lax = [f"{m.__module__}.{m.__qualname__}" for m in models if m.model_config.get("extra") != "forbid"]
    assert lax == []


def test_every_reachable_config_field_has_a_description():
    """docs/config.md explains every key: each field of each reachable model has a non-empty description."""
    models = _reachable_config_models()
    assert len(models) > 30  # the walk reached the nested sections (RGB-D backend, renderer, sweep matrix)
    missing = [f"{m.__module__}.{m.__qualname__}.{name}" for m in models
               for name, field in m.model_fields.items() if not (field.description or "").strip()]
    assert missing == []


def test_docs_config_md_is_current():
    """docs/config.md is exactly what the generator prints: regenerate with
    `python -m app.docgen > docs/config.md` after changing a schema."""
    from pathlib import Path

    from app.docgen import generate

    text = generate()
    assert "Annotated[" not in text and "FieldInfo(" not in text  # readable types
    assert "## Sweep file" in text
    doc = Path(__file__).resolve().parents[1] / "docs" / "config.md"
    assert doc.read_text() == text, "docs/config.md is stale: run `python -m app.docgen > docs/config.md`"

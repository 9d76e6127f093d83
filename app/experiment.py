"""The family registry: experiment config models and pipelines per family (the layer above the families).

Experiment configuration: YAML files validated by strict pydantic models.

The YAML's top-level ``family:`` key picks the experiment model from :data:`FAMILY_CONFIGS`
(default ``planar``). ``--set key.sub=value`` overrides are applied to the raw mapping before
validation, so an override is checked exactly like a key in the file.
"""
from __future__ import annotations

import copy
import importlib
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from app.core.config import apply_override, config_to_yaml, read_yaml  # noqa: F401 (re-exported)
from app.core.config import format_validation_error as core_format_validation_error
from app.core.errors import ConfigError
from app.config_schema import minimal_raw, section_kinds, suggest_key, union_tags

# family -> "module:Class" of its experiment model (imported lazily: a family's heavy
# dependencies load only when that family is used).
FAMILY_CONFIGS: dict[str, str] = {
    "planar": "app.planar.config:PlanarExperimentConfig",
    "rgbd": "app.rgbd.config:RgbdExperimentConfig",
    "vislam": "app.vislam.config:VislamExperimentConfig",
}
DEFAULT_FAMILY = "planar"


def _import(spec: str) -> Any:
    module, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module), attr)


def experiment_model(family: str) -> type[BaseModel]:
    if family not in FAMILY_CONFIGS:
        raise ConfigError(f"key 'family': unknown family {family!r}; known: {sorted(FAMILY_CONFIGS)}")
    return _import(FAMILY_CONFIGS[family])


def _validated_model(title: str) -> type[BaseModel] | None:
    """The model a ValidationError was raised for, by its title (the class name): it is imported, since it
    just validated. None when no or several loaded models have that name."""
    found, todo = [], list(BaseModel.__subclasses__())
    while todo:
        cls = todo.pop()
        todo += cls.__subclasses__()
        if cls.__name__ == title and cls not in found:
            found.append(cls)
    return found[0] if len(found) == 1 else None


class _ErrorsWithSuggestions:
    """``exc.errors()`` with the nearest valid key appended to each unknown key's message, for the core
    one-line formatter (which renders ``msg`` as is for every error type but ``extra_forbidden``)."""

    def __init__(self, exc: ValidationError, model: type[BaseModel] | None) -> None:
        self._errors = []
        for err in exc.errors():
            if err["type"] == "extra_forbidden":
                near = suggest_key(model, err["loc"])
                hint = f" (did you mean '{near}'?)" if near is not None else ""
                err = {**err, "type": "unknown_key", "msg": f"unknown key{hint}"}
            self._errors.append(err)

    def errors(self) -> list[dict[str, Any]]:
        return self._errors


def format_validation_error(exc: ValidationError, source: str, model: type[BaseModel] | None = None) -> str:
    """The one-line message of a config validation error: dotted keys (tags of tagged unions dropped, found
    by walking ``model``) and, for an unknown key, the nearest valid key at its level ("did you mean")."""
    model = model if model is not None else _validated_model(exc.title)
    tags = union_tags(model) if model is not None else frozenset()
    return core_format_validation_error(_ErrorsWithSuggestions(exc, model), source, tags)  # type: ignore[arg-type]


def validate_raw(raw: dict[str, Any], source: str) -> BaseModel:
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: top level must be a mapping, got {type(raw).__name__}")
    family = raw.get("family", DEFAULT_FAMILY)
    if not isinstance(family, str):
        raise ConfigError(f"{source}: key 'family': must be a string")
    if family not in FAMILY_CONFIGS:
        raise ConfigError(f"{source}: key 'family': unknown family {family!r}; known: {sorted(FAMILY_CONFIGS)}")
    model = experiment_model(family)
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        message = format_validation_error(exc, source, model)
        if "family" not in raw:  # the keys of another family's file read as planar keys: say why
            message += (f" (the file has no 'family' key, so it is read as a {DEFAULT_FAMILY} config; known "
                        f"families: {sorted(FAMILY_CONFIGS)})")
        raise ConfigError(message) from None


def load_config(path: Path | None, overrides: list[str] | None = None, family: str | None = None) -> BaseModel:
    """Read ``path`` (or start from the family's defaults), apply ``overrides`` and validate."""
    if path is None:
        raw: dict[str, Any] = default_raw(family or DEFAULT_FAMILY)
    else:
        # an empty (or all-comment) file would silently run the default planar experiment
        raw = read_yaml(path, empty=(f"an experiment file names at least its family, e.g. 'family: "
                                     f"{DEFAULT_FAMILY}' (slamlab dump-config --family F prints every key)"))
        if not isinstance(raw, dict):
            raise ConfigError(f"{path}: top level must be a mapping")
        if family is not None:
            raw.setdefault("family", family)
    source = str(path) if path is not None else "config"
    if overrides:
        defaults = validate_raw(copy.deepcopy(raw), source).model_dump(mode="json")
        for assignment in overrides:
            apply_override(raw, assignment, defaults)
        source += " (with --set overrides)"
    return validate_raw(raw, source)


PIPELINES: dict[str, str] = {
    "planar": "app.planar.pipeline:PlanarPipeline",
    "rgbd": "app.rgbd.pipeline:RgbdPipeline",
    "vislam": "app.vislam.pipeline:VislamPipeline",
}

def default_raw(family: str) -> dict[str, Any]:
    """The raw config of a family's default experiment: ``{family: F}`` plus a value for each key the schema
    requires without a default (a required name becomes F, a required tagged section the first kind that
    validates from its tag alone, i.e. needs no data file), so ``dump-config --family F`` and ``--set`` work
    without a YAML file for every family."""
    return minimal_raw(experiment_model(family), {"family": family})


def catalogue(family: str) -> dict[str, list[str]]:
    """What ``slamlab list`` prints for a family, read from its schema: the ``kind`` tags of the dataset
    section and of the estimators (model tags of a tagged union, or the names of a Literal list)."""
    model = experiment_model(family)
    return {"datasets": section_kinds(model, "dataset"), "estimators": section_kinds(model, "estimators")}


def experiment_json_schema(family: str | None = None) -> dict[str, Any]:
    """JSON Schema of an experiment YAML file (for editors): one family's model, or (``family`` None) any
    family's (``anyOf``, not a tagged ``oneOf``: ``family`` may be left out, its default picks the model)."""
    from typing import Union

    from pydantic import TypeAdapter

    if family is not None:
        schema = experiment_model(family).model_json_schema()
    else:
        models = tuple(experiment_model(f) for f in FAMILY_CONFIGS)
        schema = TypeAdapter(Union[models]).json_schema()  # type: ignore[valid-type]
        schema["title"] = "slamlab experiment (any family)"
    schema["$schema"] = "https://json-schema.org/draft/2020-12/schema"
    return schema


def keys_naming_path(cfg: BaseModel, data_root: Path, path: Path) -> list[str]:
    """Dotted keys of ``cfg`` whose string value, taken relative to ``data_root``, is ``path`` (or a folder
    above it): the keys a missing-file message can point at."""
    target = Path(path).absolute()
    found: list[str] = []

    def walk(node: Any, key: str) -> None:
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{key}.{k}" if key else str(k))
        elif isinstance(node, list):
            for i, v in enumerate(node):
                walk(v, f"{key}.{i}")
        elif isinstance(node, str) and node:
            candidate = (Path(data_root) / node).absolute()
            if candidate == target or candidate in target.parents:
                found.append(key)

    walk(cfg.model_dump(mode="json"), "")
    return found


def pipeline_class(family: str) -> Any:
    if family not in PIPELINES:
        raise ConfigError(f"key 'family': no pipeline for family {family!r}; known: {sorted(PIPELINES)}")
    module, _, attr = PIPELINES[family].partition(":")
    return getattr(importlib.import_module(module), attr)

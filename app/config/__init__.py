"""Experiment configuration: YAML files validated by strict pydantic models.

The YAML's top-level ``family:`` key picks the experiment model from :data:`FAMILY_CONFIGS`
(default ``planar``). ``--set key.sub=value`` overrides are applied to the raw mapping before
validation, so an override is checked exactly like a key in the file.
"""
from __future__ import annotations

import copy
import importlib
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from app.errors import ConfigError

# family -> "module:Class" of its experiment model (imported lazily: a family's heavy
# dependencies load only when that family is used).
FAMILY_CONFIGS: dict[str, str] = {
    "planar": "app.config.planar:PlanarExperimentConfig",
    "rgbd": "app.config.rgbd:RgbdExperimentConfig",
    "vislam": "app.config.vislam:VislamExperimentConfig",
}
DEFAULT_FAMILY = "planar"


def _import(spec: str) -> Any:
    module, _, attr = spec.partition(":")
    return getattr(importlib.import_module(module), attr)


def experiment_model(family: str) -> type[BaseModel]:
    if family not in FAMILY_CONFIGS:
        raise ConfigError(f"key 'family': unknown family {family!r}; known: {sorted(FAMILY_CONFIGS)}")
    return _import(FAMILY_CONFIGS[family])


def _parse_value(text: str) -> Any:
    """An override value is a YAML scalar/flow value: ``3``, ``0.1``, ``true``, ``[1, 2]``, ``null``."""
    try:
        return yaml.safe_load(text) if text != "" else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set value {text!r} is not valid YAML: {exc}") from exc


def apply_override(raw: dict[str, Any], assignment: str, defaults: dict[str, Any] | None = None) -> None:
    """Apply ``a.b.c=value`` (list items by index: ``estimators.0.kind=ekf``) to a raw mapping.

    ``defaults`` is the resolved default of the same experiment: a section absent from the file
    is seeded from it (a list whole; a mapping only with its ``kind`` tag), so
    ``--set estimators.0.kind=ekf`` or ``--set dataset.num_steps=5`` work on a short file.
    """
    key, sep, value_text = assignment.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set expects KEY=VALUE, got {assignment!r}")
    parts = key.split(".")
    node: Any = raw
    default: Any = defaults
    for depth, part in enumerate(parts[:-1]):
        here = ".".join(parts[: depth + 1])
        if isinstance(node, list):
            node = _list_item(node, part, here)
            default = None
        elif isinstance(node, dict):
            sub_default = default.get(part) if isinstance(default, dict) else None
            if part not in node or node[part] is None:
                node[part] = _seed_from_default(sub_default)
            node = node[part]
            default = sub_default
        else:
            raise ConfigError(f"key '{here}': cannot set a sub-key of a {type(node).__name__}")
    last = parts[-1]
    value = _parse_value(value_text)
    if isinstance(node, list):
        idx = _index(node, last, key)
        node[idx] = value
    elif isinstance(node, dict):
        node[last] = value
    else:
        raise ConfigError(f"key '{key}': cannot set a sub-key of a {type(node).__name__}")


def _seed_from_default(default: Any) -> Any:
    if isinstance(default, list):
        return copy.deepcopy(default)
    if isinstance(default, dict) and "kind" in default:
        return {"kind": default["kind"]}
    return {}


def _index(node: list[Any], part: str, key: str) -> int:
    try:
        idx = int(part)
    except ValueError:
        raise ConfigError(f"key '{key}': {part!r} is not a list index") from None
    if not -len(node) <= idx < len(node):
        raise ConfigError(f"key '{key}': index {idx} out of range (list has {len(node)} items)")
    return idx


def _list_item(node: list[Any], part: str, key: str) -> Any:
    return node[_index(node, part, key)]


def format_validation_error(exc: ValidationError, source: str) -> str:
    """One line per problem, each naming the dotted key."""
    problems = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"] if not _is_union_tag(p))
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        problems.append(f"key '{loc}': {msg}")
    return f"{source}: " + "; ".join(problems)


def _is_union_tag(part: Any) -> bool:
    # pydantic inserts the discriminator value (e.g. 'freiburg') into locations of tagged unions
    return isinstance(part, str) and part in _DISCRIMINATOR_TAGS


_DISCRIMINATOR_TAGS = frozenset(
    {"freiburg", "victoria_park", "planar_sim", "tum_rgbd", "synthetic", "ece276a", "vi_sim"}
)


def validate_raw(raw: dict[str, Any], source: str) -> BaseModel:
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: top level must be a mapping, got {type(raw).__name__}")
    family = raw.get("family", DEFAULT_FAMILY)
    if not isinstance(family, str):
        raise ConfigError(f"{source}: key 'family': must be a string")
    model = experiment_model(family)
    try:
        return model.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, source)) from None


def read_yaml(path: Path) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        raw = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"{where}: invalid YAML: {problem}") from None
    return {} if raw is None else raw


def load_config(path: Path | None, overrides: list[str] | None = None, family: str | None = None) -> BaseModel:
    """Read ``path`` (or start from defaults), apply ``overrides`` and validate."""
    raw: dict[str, Any] = read_yaml(path) if path is not None else {}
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


def config_to_yaml(cfg: BaseModel) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)

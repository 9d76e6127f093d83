"""Config base: strict pydantic models (every level forbids unknown keys, kiss-icp silently accepts
typos), YAML reading with line numbers, ``--set`` overrides and one-line validation messages."""
from __future__ import annotations

import copy
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ConfigDict, ValidationError

from app.core.errors import ConfigError


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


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


def format_validation_error(exc: ValidationError, source: str, union_tags: frozenset[str] = frozenset()) -> str:
    """One line per problem, each naming the dotted key (``union_tags``: discriminator values pydantic
    inserts into the locations of tagged unions, dropped from the dotted key)."""
    problems = []
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"] if not (isinstance(p, str) and p in union_tags))
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        problems.append(f"key '{loc}': {msg}")
    return f"{source}: " + "; ".join(problems)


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


def config_to_yaml(cfg: BaseModel) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)

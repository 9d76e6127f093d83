"""Shared walk for the every-key tests: each reachable leaf key of a resolved config and a different
valid value for it, so a family test can assert that changing the key changes what its estimators
(or its dataset) receive. A key for which no different valid value is found is reported, not skipped."""
from __future__ import annotations

import copy
import typing
from collections.abc import Callable, Iterator
from typing import Any

from pydantic import BaseModel, ValidationError

from app.core.errors import ConfigError
from app.experiment import validate_raw


def leaves(cfg: BaseModel, prefix: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted key, annotation) of every leaf of a resolved config; list items by index."""
    for name, field in type(cfg).model_fields.items():
        v = getattr(cfg, name)
        path = f"{prefix}{name}"
        if isinstance(v, BaseModel):
            yield from leaves(v, path + ".")
        elif isinstance(v, list) and v and all(isinstance(x, BaseModel) for x in v):
            for i, x in enumerate(v):
                yield from leaves(x, f"{path}.{i}.")
        else:
            yield path, field.annotation


def _literal_args(ann: Any) -> list[Any]:
    out: list[Any] = []
    if typing.get_origin(ann) is typing.Literal:
        return list(typing.get_args(ann))
    for a in typing.get_args(ann):
        out.extend(_literal_args(a))
    return out


def candidates(value: Any, ann: Any) -> list[Any]:
    """Values to try instead of ``value`` (the first that validates and differs is used)."""
    lits = [a for a in _literal_args(ann) if a != value]
    if lits:
        return lits
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, int):
        return [value + 1, value * 2, value - 1, 1, 0]
    if isinstance(value, float):
        return [value * 1.5 if value else 0.5, value * 0.5, value + 1.0, 0.1]
    if isinstance(value, (list, tuple)) and value and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                         for x in value):
        return [[x * 1.5 if x else 0.5 for x in value], [x + 1 for x in value]]
    if value is None:
        return [1.0, 1, True]
    return []


def _set(d: dict[str, Any], key: str, value: Any) -> None:
    parts = key.split(".")
    node: Any = d
    for p in parts[:-1]:
        node = node[int(p)] if isinstance(node, list) else node[p]
    last = parts[-1]
    if isinstance(node, list):
        node[int(last)] = value
    else:
        node[last] = value


def changed_configs(cfg: BaseModel, validate: Callable[[dict[str, Any]], BaseModel]
                    ) -> Iterator[tuple[str, BaseModel | None]]:
    """(key, config with only that key changed), or (key, None) when no different valid value exists."""
    base = cfg.model_dump(mode="json")
    for key, ann in leaves(cfg):
        parts = key.split(".")
        node: Any = base
        for p in parts:
            node = node[int(p)] if isinstance(node, list) else node[p]
        found = None
        for cand in candidates(node, ann):
            raw = copy.deepcopy(base)
            _set(raw, key, cand)
            try:
                new = validate(raw)
            except (ValidationError, ValueError):
                continue
            if new.model_dump(mode="json") != base:
                found = new
                break
        yield key, found


def validate_experiment(raw: dict[str, Any]) -> BaseModel:
    """An experiment config from a raw mapping; a ConfigError becomes the ValueError that
    :func:`changed_configs` treats as "this candidate does not validate"."""
    try:
        return validate_raw(raw, "every-key test")
    except ConfigError as exc:
        raise ValueError(str(exc)) from None

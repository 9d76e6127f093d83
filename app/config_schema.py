"""Questions answered by walking the pydantic config models (never by hand-kept lists, so the answers follow
the schemas when they change): the ``kind`` tags of a section, the choices of a ``Literal`` field, the
model at a validation error's location (for "did you mean"), the discriminator tags pydantic inserts into
error locations, and the smallest raw config that validates.
"""
from __future__ import annotations

import difflib
import enum
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any

from pydantic import BaseModel, ValidationError
from pydantic.fields import FieldInfo

# difflib ratio below which a key is not offered as "did you mean" (0.6 is difflib's own default; it
# matches one or two typos in keys of 6-20 characters and rejects unrelated words)
SUGGESTION_CUTOFF = 0.6
DEFAULT_DISCRIMINATOR = "kind"


def _is_model(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, BaseModel)


def _unwrap(annotation: Any, discriminator: str | None = None) -> tuple[Any, str | None]:
    """Strip ``Annotated`` layers; return the bare type and the string discriminator found on the way."""
    while typing.get_origin(annotation) is typing.Annotated:
        for meta in annotation.__metadata__:
            if isinstance(meta, FieldInfo) and isinstance(meta.discriminator, str):
                discriminator = meta.discriminator
        annotation = typing.get_args(annotation)[0]
    return annotation, discriminator


def _union_members(annotation: Any) -> list[Any] | None:
    """The members (without None) of a union, None if ``annotation`` is no union."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        return [a for a in typing.get_args(annotation) if a is not type(None)]
    return None


def literal_values(annotation: Any) -> tuple[Any, ...]:
    """Values of a ``Literal`` (through Annotated / Optional / unions of Literals); () for anything else."""
    annotation, _ = _unwrap(annotation)
    if typing.get_origin(annotation) is typing.Literal:
        return typing.get_args(annotation)
    members = _union_members(annotation)
    if members:
        return tuple(v for m in members for v in literal_values(m))
    return ()


def field_choices(model: type[BaseModel], field: str) -> tuple[str, ...]:
    """The allowed values of a ``Literal`` field of ``model`` (e.g. the robust kernels of an alignment)."""
    values = literal_values(model.model_fields[field].annotation)
    if not values:
        raise TypeError(f"{model.__name__}.{field} is not a Literal field")
    return tuple(str(v) for v in values)


def model_tags(model: type[BaseModel], discriminator: str = DEFAULT_DISCRIMINATOR) -> tuple[str, ...]:
    """The tag values a model answers to (its ``kind: Literal[...]``)."""
    field = model.model_fields.get(discriminator)
    return tuple(str(v) for v in literal_values(field.annotation)) if field is not None else ()


def kinds(annotation: Any, discriminator: str | None = None) -> list[str]:
    """Every ``kind`` a config section accepts, in schema order: the tags of the models of a (list of a)
    tagged union or of a single model, or the values of a (list of a) ``Literal``."""
    annotation, discriminator = _unwrap(annotation, discriminator)
    key = discriminator or DEFAULT_DISCRIMINATOR
    if _is_model(annotation):
        return list(model_tags(annotation, key))
    if typing.get_origin(annotation) is typing.Literal:
        return [str(v) for v in typing.get_args(annotation)]
    members = _union_members(annotation)
    if members is not None:
        return [k for m in members for k in kinds(m, discriminator)]
    if typing.get_origin(annotation) in (list, tuple, set, frozenset, Sequence):
        return [k for a in typing.get_args(annotation) if a is not Ellipsis for k in kinds(a)]
    return []


def section_kinds(model: type[BaseModel], field: str) -> list[str]:
    """The kinds accepted by one section of an experiment model (``dataset``, ``estimators``)."""
    info = model.model_fields.get(field)
    if info is None:
        return []
    out: list[str] = []
    for k in kinds(info.annotation, info.discriminator if isinstance(info.discriminator, str) else None):
        if k not in out:
            out.append(k)
    return out


def _nested(annotation: Any) -> list[tuple[Any, str | None]]:
    """(type, discriminator) of the unions and models directly inside ``annotation``."""
    annotation, disc = _unwrap(annotation)
    members = _union_members(annotation)
    if members is not None:
        return [(annotation, disc)] + [n for m in members for n in _nested(m)]
    if _is_model(annotation):
        return [(annotation, None)]
    return [n for a in typing.get_args(annotation) if a is not Ellipsis for n in _nested(a)]


def models_in(annotation: Any) -> list[type[BaseModel]]:
    """The models nested in one field annotation (through unions, lists, dicts, Optional), in order."""
    return [t for t, _ in _nested(annotation) if _is_model(t)]


def discriminators_in(annotation: Any) -> list[str]:
    """The string discriminators of the tagged unions nested in one field annotation."""
    return [d for _, d in _nested(annotation) if d is not None]


def reachable_models(model: type[BaseModel]) -> list[type[BaseModel]]:
    """``model`` and every model nested in its fields (through unions, lists, dicts, Optional)."""
    seen: list[type[BaseModel]] = []
    todo = [model]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.append(m)
        for info in m.model_fields.values():
            todo += models_in(info.annotation)
    return seen


def union_tags(model: type[BaseModel]) -> frozenset[str]:
    """Tags of every discriminated union reachable from ``model``: pydantic puts the tag into an error's
    location (``dataset.planar_sim.num_steps``); the one-line message drops it."""
    tags: set[str] = set()
    for m in reachable_models(model):
        for info in m.model_fields.values():
            found = _nested(info.annotation)
            if isinstance(info.discriminator, str):
                found.append((_unwrap(info.annotation)[0], info.discriminator))
            for t, disc in found:
                members = _union_members(t)
                if disc is not None and members:
                    tags.update(tag for member in members if _is_model(_unwrap(member)[0])
                                for tag in model_tags(_unwrap(member)[0], disc))
    return frozenset(tags)


def model_at(annotation: Any, loc: Sequence[Any], discriminator: str | None = None) -> type[BaseModel] | None:
    """The model whose fields sit at ``loc`` (a pydantic error location, tags included), or None."""
    annotation, discriminator = _unwrap(annotation, discriminator)
    members = _union_members(annotation)
    if members is not None:
        if len(members) == 1:
            return model_at(members[0], loc)
        if loc:
            for member in members:
                bare, _ = _unwrap(member)
                name_match = isinstance(bare, type) and loc[0] == bare.__name__
                tag_match = (discriminator is not None and _is_model(bare)
                             and str(loc[0]) in model_tags(bare, discriminator))
                if name_match or tag_match:
                    return model_at(bare, loc[1:])
        models = [m for m in (_unwrap(m)[0] for m in members) if _is_model(m)]
        return model_at(models[0], loc) if len(models) == 1 else None
    if not loc:
        return annotation if _is_model(annotation) else None
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    head, rest = loc[0], loc[1:]
    if _is_model(annotation):
        info = annotation.model_fields.get(str(head))
        if info is None:
            return None
        return model_at(info.annotation, rest, info.discriminator if isinstance(info.discriminator, str) else None)
    if origin in (list, set, frozenset, Sequence) and args and isinstance(head, int):
        return model_at(args[0], rest)
    if origin is tuple and args and isinstance(head, int):
        item = args[0] if len(args) == 2 and args[1] is Ellipsis else (args[head] if head < len(args) else None)
        return model_at(item, rest) if item is not None else None
    if origin in (dict, Mapping) and len(args) == 2:
        return model_at(args[1], rest)
    return None


def suggest_key(model: type[BaseModel] | None, loc: Sequence[Any]) -> str | None:
    """For an unknown key at ``loc``: the nearest valid key at that level (difflib), or None."""
    if model is None or not loc or not isinstance(loc[-1], str):
        return None
    parent = model_at(model, loc[:-1])
    if parent is None:
        return None
    names = list(parent.model_fields)
    names += [f.alias for f in parent.model_fields.values() if f.alias]
    close = difflib.get_close_matches(loc[-1], names, n=1, cutoff=SUGGESTION_CUTOFF)
    return close[0] if close else None


def minimal_raw(model: type[BaseModel], fixed: Mapping[str, Any]) -> dict[str, Any]:
    """The smallest mapping that validates as ``model``, starting from ``fixed``: each required field
    without a value gets one (a required tagged section: the first kind that validates from its tag alone,
    e.g. a simulator; a required string: the value of ``fixed``'s first string, e.g. the family name)."""
    raw = dict(fixed)
    label = next((str(v) for v in fixed.values() if isinstance(v, str)), model.__name__)
    for name, info in model.model_fields.items():
        if name in raw or not info.is_required():
            continue
        bare, disc = _unwrap(info.annotation, info.discriminator if isinstance(info.discriminator, str) else None)
        if bare is str:
            raw[name] = label
            continue
        candidates = _union_members(bare) or [bare]
        for member in (_unwrap(m)[0] for m in candidates):
            if not _is_model(member):
                continue
            tag = model_tags(member, disc or DEFAULT_DISCRIMINATOR)
            section = {disc or DEFAULT_DISCRIMINATOR: tag[0]} if tag else {}
            try:
                member.model_validate(section)
            except ValidationError:
                continue
            raw[name] = section
            break
    return raw


def choice_enum(name: str, values: Sequence[str]) -> type[enum.Enum]:
    """A ``str`` Enum of ``values`` (member name = value): typer turns it into a choice listed in --help."""
    return enum.Enum(name, [(v, v) for v in values], type=str)  # type: ignore[return-value]

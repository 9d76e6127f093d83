"""Config base: strict pydantic models (every level forbids unknown keys, kiss-icp silently accepts
typos), YAML reading with line numbers, ``--set`` overrides and one-line validation messages.

Every :class:`StrictModel` (every config section of every family) also rejects, naming the key:

- NaN and +-inf in any float field (``allow_inf_nan=False``): an infinite measurement variance would
  silently turn every estimator into dead reckoning;
- a boolean where a number belongs (pydantic's lax mode reads ``true`` as ``1``) and anything but a
  boolean where a boolean belongs (lax mode reads ``1`` or ``"yes"`` as ``True``), also inside tuples,
  lists and mappings;
- a negative integer in a field named ``seed`` (:data:`SEED_FIELD`): every seed key seeds a numpy
  generator, which refuses negative seeds (a traceback in the middle of the run otherwise).
"""
from __future__ import annotations

import copy
import types
import typing
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import AfterValidator, BaseModel, ConfigDict, ValidationError, model_validator
from pydantic_core import PydanticCustomError

from app.core.errors import ConfigError
from app.core.parsing import utf8_error

_SEQUENCE_ORIGINS = (list, tuple, set, frozenset)


def _strip_annotated(ann: Any) -> Any:
    while typing.get_origin(ann) is Annotated:
        ann = typing.get_args(ann)[0]
    return ann


def _applies(ann: Any, value: Any) -> bool:
    """Whether a member ``ann`` of a union could be the one ``value`` is meant for."""
    ann = _strip_annotated(ann)
    if ann is type(None):
        return value is None
    if ann in (bool, int, float):
        return isinstance(value, (bool, int, float, str))
    origin = typing.get_origin(ann)
    if origin in _SEQUENCE_ORIGINS:
        return isinstance(value, (list, tuple))
    if origin is dict:
        return isinstance(value, dict)
    if origin is Literal:
        return value in typing.get_args(ann)
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return isinstance(value, dict)
    return True


def misplaced_bool(ann: Any, value: Any, where: str = "") -> str | None:
    """Where in ``value`` (``""``: the value itself, ``".1"``: its item 1, ...) a boolean stands for a
    number that ``ann`` asks for, or a non-boolean for a boolean; None when there is no such place.
    Nested models are not entered (each checks its own fields)."""
    ann = _strip_annotated(ann)
    if ann is bool:
        return None if isinstance(value, bool) else where
    if ann in (int, float):
        return where if isinstance(value, bool) else None
    origin = typing.get_origin(ann)
    if origin in (Union, types.UnionType):
        places = [misplaced_bool(a, value, where) for a in typing.get_args(ann) if _applies(a, value)]
        return places[0] if places and all(p is not None for p in places) else None
    args = typing.get_args(ann)
    if origin in _SEQUENCE_ORIGINS and isinstance(value, (list, tuple)):
        if origin is tuple and args and args[-1] is not Ellipsis:
            items = list(zip(args, value))
        else:
            items = [(args[0] if args else Any, v) for v in value]
        for i, (item_ann, v) in enumerate(items):
            found = misplaced_bool(item_ann, v, f"{where}.{i}")
            if found is not None:
                return found
    if origin is dict and isinstance(value, dict) and len(args) == 2:
        for k, v in value.items():
            found = misplaced_bool(args[1], v, f"{where}.{k}")
            if found is not None:
                return found
    return None


# characters a name that becomes part of a file or folder name may not hold: path separators, NUL and
# other control characters (a newline in a file name breaks every listing)
UNSAFE_NAME_CHARS = frozenset("/\\") | frozenset(chr(c) for c in range(32)) | {chr(127)}
NAME_MAX_CHARS = 100


def check_path_name(value: str) -> str:
    """A name that becomes part of a path (the experiment name in ``results/<time>_<name>``, an estimator's
    in ``trajectories/<name>.tum``): non-empty, no path separator or control character, not ``.`` / ``..``,
    so no run folder or file is ever written outside the results root or the run folder."""
    bad = sorted({repr(c) for c in value if c in UNSAFE_NAME_CHARS})
    if bad:
        raise ValueError(f"{value!r} becomes part of a file or folder name and may not contain "
                         f"{', '.join(bad)}")
    if value.strip() in ("", ".", ".."):
        raise ValueError(f"{value!r} is no file or folder name")
    if len(value) > NAME_MAX_CHARS:
        raise ValueError(f"longer than {NAME_MAX_CHARS} characters (it becomes part of a file name)")
    return value


# a str field whose value becomes part of a path (see check_path_name)
PathName = Annotated[str, AfterValidator(check_path_name)]


# error types of a misplaced boolean; the error's context names the key inside the model (``key``), which
# :func:`format_validation_error` appends to the error's location
MISPLACED_BOOL_ERRORS = ("bool_not_number", "not_a_bool")
# an estimator name checked by the experiment (check_estimator_names): its key is in the context too
UNSAFE_NAME_ERROR = "unsafe_name"
# any other check of a model validator about one of its keys (the key in the context, message "{why}")
KEYED_ERROR = "keyed_value_error"


# the field name of every random seed in every config section (numpy.random.default_rng / SeedSequence
# take a non-negative integer only)
SEED_FIELD = "seed"
NEGATIVE_SEED_ERROR = "negative_seed"


def _item(value: Any, where: str) -> Any:
    for part in where.split(".")[1:]:
        value = value[int(part)] if isinstance(value, (list, tuple)) else value[part]
    return value


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False, allow_inf_nan=False)

    @model_validator(mode="before")
    @classmethod
    def _booleans_are_not_numbers(cls, data: Any) -> Any:
        # a model validator, not a field validator on "*": pydantic forbids before-validators on the
        # discriminator fields (``kind``) of tagged unions
        if not isinstance(data, dict):
            return data
        for name, field in cls.model_fields.items():
            key = name if name in data else field.alias if field.alias in data else None
            if key is None:
                continue
            where = misplaced_bool(field.annotation, data[key])
            if where is None:
                continue
            item = _item(data[key], where)
            ctx = {"key": f"{key}{where}"}
            if isinstance(item, bool):
                raise PydanticCustomError(MISPLACED_BOOL_ERRORS[0], "a boolean ({item}) where a number belongs",
                                          {**ctx, "item": str(item).lower()})
            raise PydanticCustomError(MISPLACED_BOOL_ERRORS[1], "{item} where a boolean (true or false) belongs",
                                      {**ctx, "item": repr(item)})
        return data

    @model_validator(mode="before")
    @classmethod
    def _seeds_are_not_negative(cls, data: Any) -> Any:
        if not isinstance(data, dict) or SEED_FIELD not in cls.model_fields:
            return data
        value = data.get(SEED_FIELD)
        if isinstance(value, int) and not isinstance(value, bool) and value < 0:
            raise PydanticCustomError(NEGATIVE_SEED_ERROR, "seed {item} is negative (a random generator's seed is "
                                      "an integer >= 0)", {"key": SEED_FIELD, "item": value})
        return data


def _parse_value(text: str) -> Any:
    """An override value is a YAML scalar/flow value: ``3``, ``0.1``, ``true``, ``[1, 2]``, ``null``."""
    try:
        return yaml.safe_load(text) if text != "" else ""
    except yaml.YAMLError as exc:
        problem = getattr(exc, "problem", None) or " ".join(str(exc).split())
        raise ConfigError(f"--set value {text!r} is not valid YAML: {problem}") from None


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
    if "" in parts:
        raise ConfigError(f"--set key {key!r}: empty part between dots (expected e.g. dataset.num_steps)")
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


# the labels pydantic puts into an error's location for the members of a plain union (``tuple[...] | float``:
# 'tuple[constrained-float, constrained-float]', 'constrained-float', 'float', ...); a field name never has a
# bracket or a hyphen, nor is it one of the scalar type names
_UNION_MEMBER_TYPES = frozenset({"float", "int", "str", "bool", "none", "bytes", "dict", "list", "tuple", "set"})


# pydantic's error type for a key a StrictModel forbids, and the type app.experiment gives it once it has added
# the nearest valid key ("did you mean") to the message
UNKNOWN_KEY_ERRORS = ("extra_forbidden", "unknown_key")


def _is_union_member_label(part: object) -> bool:
    return isinstance(part, str) and ("[" in part or "-" in part or part in _UNION_MEMBER_TYPES)


def format_validation_error(exc: ValidationError, source: str, union_tags: frozenset[str] = frozenset()) -> str:
    """One line per problem, each naming the dotted key (``union_tags``: discriminator values pydantic
    inserts into the locations of tagged unions, dropped from the dotted key, as are the member labels of
    plain unions; a problem repeated word for word is given once)."""
    problems = []
    for err in exc.errors():
        parts = list(err["loc"])
        # the last part of an unknown key's location is the user's key itself, never a union label, whatever
        # it is called ('set', 'list', 'num-steps')
        key = [str(parts.pop())] if err["type"] in UNKNOWN_KEY_ERRORS and parts else []
        loc = ".".join([str(p) for p in parts
                        if not (isinstance(p, str) and p in union_tags) and not _is_union_member_label(p)] + key)
        # raised for the model: the key inside it is in the context
        if err["type"] in (*MISPLACED_BOOL_ERRORS, UNSAFE_NAME_ERROR, KEYED_ERROR, NEGATIVE_SEED_ERROR):
            loc = ".".join(p for p in (loc, str(err.get("ctx", {}).get("key", ""))) if p)
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        if err["type"] == "value_error":  # pydantic prefixes a validator's ValueError with "Value error, "
            msg = msg.removeprefix("Value error, ")
        # an error of a whole model (its own validator) has no key to name
        problem = f"key '{loc}': {msg}" if loc else msg
        if problem not in problems:
            problems.append(problem)
    return f"{source}: " + "; ".join(problems)


class _UniqueKeyLoader(yaml.SafeLoader):
    """yaml.SafeLoader that refuses a key repeated in one mapping (PyYAML keeps the last value silently:
    ``seed: 0`` ... ``seed: 5`` would run seed 5 with no word)."""


def _construct_unique_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> Any:
    seen: dict[Any, int] = {}
    for key_node, _ in node.value:
        if key_node.tag == "tag:yaml.org,2002:merge":  # '<<: *anchor' merges, it is no key
            continue
        key = loader.construct_object(key_node, deep=True)
        try:
            first = seen.get(key)
        except TypeError:  # an unhashable key (a list): the config validation names it
            continue
        if first is not None:
            raise yaml.constructor.ConstructorError(
                None, None, f"key {key!r} appears twice in one mapping (first at line {first})", key_node.start_mark)
        seen[key] = key_node.start_mark.line + 1
    return loader.construct_mapping(node, deep=deep)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_unique_mapping)


def load_yaml_text(text: str) -> Any:
    """YAML text as Python objects (safe tags only), refusing a key repeated in one mapping."""
    return yaml.load(text, Loader=_UniqueKeyLoader)  # noqa: S506 - a SafeLoader subclass


def read_yaml(path: Path, empty: str | None = None) -> dict[str, Any]:
    """The YAML mapping of ``path`` ({} for an empty file, or, with ``empty``, a ConfigError saying the file
    holds no document followed by ``empty``, what the file should hold); a one-line ConfigError naming
    ``file:line`` for unreadable, non-UTF-8 or invalid YAML (a key repeated in one mapping included)."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{path}: is a folder, not a config file")
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        line, what = utf8_error(data, exc)
        raise ConfigError(f"{path}:{line}: {what}") from None
    try:
        raw = load_yaml_text(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(f"{where}: invalid YAML: {problem}") from None
    if raw is None and empty is not None:
        raise ConfigError(f"{path}: holds no keys (empty or only comments); {empty}")
    return {} if raw is None else raw


def config_to_yaml(cfg: BaseModel) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)


def check_estimator_names(names: list[str]) -> None:
    """An experiment runs at least one estimator, and each name is unique and a safe file name
    (:func:`check_path_name`: names key results and become ``trajectories/<name>.tum``)."""
    for i, name in enumerate(names):
        try:
            check_path_name(name)
        except ValueError as exc:
            raise PydanticCustomError(UNSAFE_NAME_ERROR, "{why}", {"key": f"estimators.{i}.name", "why": str(exc)}
                                      ) from None
    check_unique_estimator_names(names)
    if not names:
        raise keyed_error("estimators", "at least one estimator is required")


def check_unique_estimator_names(names: list[str]) -> None:
    """Each estimator name once: a name given twice would run twice, the second result replacing the first in
    metrics.json unsaid (every family's experiment validator calls this)."""
    dup = {n for n in names if names.count(n) > 1}
    if dup:
        raise keyed_error("estimators", f"estimator names must be unique, repeated: {sorted(dup)}")


def keyed_error(key: str, why: str) -> PydanticCustomError:
    """An error a model validator raises about its key ``key`` (dotted, inside the model): the one-line
    message names it as ``key '<model's location>.<key>': <why>``."""
    return PydanticCustomError(KEYED_ERROR, "{why}", {"key": key, "why": why})

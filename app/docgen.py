"""Generate the config reference (docs/config.md) from the pydantic schemas: ``python -m app.docgen``.

:func:`generate` returns the whole document (``tests/test_config.py`` checks that docs/config.md equals it).
"""
from __future__ import annotations

import sys
import types
import typing
from typing import Any

from pydantic import BaseModel
from pydantic.fields import FieldInfo
from pydantic_core import PydanticUndefined

from app.config_schema import discriminators_in, models_in
from app.experiment import FAMILY_CONFIGS, experiment_model

INTRO = ("Generated from the schemas by `python -m app.docgen > docs/config.md`. Every level "
         "forbids unknown keys. Override any key with `--set dotted.key=value` (list items by index: "
         "`--set estimators.0.kind=ekf`); `slamlab dump-config [--family F]` prints the resolved default.")
SWEEP_INTRO = ("The file given to `slamlab sweep FILE` (docs/sweeps.md): a base experiment plus a matrix. "
               "Keys below are the sweep file's own; the experiment keys of each run are those of its family above.")


def _type_name(annotation: Any) -> str:
    """Short readable type: class names without modules, no ``Annotated``/FieldInfo metadata."""
    if annotation is type(None) or annotation is None:
        return "None"
    if annotation is Ellipsis:
        return "..."
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin is typing.Annotated:
        return _type_name(args[0])
    if origin is typing.Union or origin is types.UnionType:
        return " | ".join(_type_name(a) for a in args)
    if origin is typing.Literal:
        return f"Literal[{', '.join(repr(a) for a in args)}]"
    if origin is not None:
        name = getattr(origin, "__name__", None) or str(origin).replace("typing.", "")
        return f"{name}[{', '.join(_type_name(a) for a in args)}]" if args else name
    if isinstance(annotation, type):
        return annotation.__name__
    return str(annotation).replace("typing.", "")


def _cell(text: str) -> str:
    """Table cell content: a literal '|' would end the cell (also inside code spans, GFM)."""
    return text.replace("|", "\\|").replace("\n", " ")


def _list_item_label(item: BaseModel) -> str:
    keys = [k for k in ("name", "kind") if k in type(item).model_fields]
    if not keys:
        return type(item).__name__
    return "{" + ", ".join(f"{k}: {getattr(item, k)}" for k in keys) + "}"


def _default(field: FieldInfo, where: dict[type[BaseModel], str]) -> str:
    """Default as a table cell: a value in backticks, a nested model as a pointer to its section."""
    if field.default is not PydanticUndefined:
        value = field.default
    elif field.default_factory is not None:
        value = field.default_factory()
    else:
        return "required"
    if isinstance(value, BaseModel):
        cls = type(value)
        return f"{cls.__name__}: see section `{where[cls]}`" if cls in where else cls.__name__
    if isinstance(value, list) and value and all(isinstance(v, BaseModel) for v in value):
        items = ", ".join(_list_item_label(v) for v in value)
        return f"`[{items}]`; other keys: see section `{where.get(type(value[0]), '?')}`"
    return f"`{value!r}`"


def _layout(model: type[BaseModel], prefix: str, seen: dict[type[BaseModel], str],
            order: list[tuple[str, type[BaseModel]]]) -> None:
    """Sections in document order (depth first); each model is documented once, at its first path."""
    if model in seen:
        return
    seen[model] = prefix
    order.append((prefix, model))
    nested = [(f"{prefix}.{name}" if prefix else name, sub)
              for name, field in model.model_fields.items() for sub in models_in(field.annotation)]
    for path, sub in nested:
        _layout(sub, path, seen, order)


def model_section(model: type[BaseModel], prefix: str, where: dict[type[BaseModel], str], lines: list[str]) -> None:
    lines += [f"### `{prefix or '(top level)'}` — {model.__name__}", "",
              "| key | type | default | description |", "|---|---|---|---|"]
    for name, field in model.model_fields.items():
        path = f"{prefix}.{name}" if prefix else name
        ann = field.annotation
        desc = (field.description or "").strip()
        keys = ([field.discriminator] if isinstance(field.discriminator, str) else []) + discriminators_in(ann)
        if keys and f"`{keys[0]}`" not in desc:
            desc += f" (discriminated by `{keys[0]}`)"
        elsewhere = sorted({f"`{where[m]}`" for m in models_in(ann) if where.get(m, path) != path})
        if elsewhere:
            desc += f" Keys: see section {', '.join(elsewhere)}."
        lines.append(f"| `{name}` | {_cell('`' + _type_name(ann) + '`')} | {_cell(_default(field, where))} "
                     f"| {_cell(desc)} |")
    lines.append("")


def schema_part(root: type[BaseModel], lines: list[str]) -> None:
    where: dict[type[BaseModel], str] = {}
    order: list[tuple[str, type[BaseModel]]] = []
    _layout(root, "", where, order)
    for prefix, model in order:
        model_section(model, prefix, where, lines)


def generate() -> str:
    """The whole of docs/config.md."""
    from app.sweep.spec import SweepSpec

    lines = ["# Config reference", "", INTRO, ""]
    for family in FAMILY_CONFIGS:
        lines += [f"## Family `{family}`", ""]
        schema_part(experiment_model(family), lines)
    lines += ["## Sweep file", "", SWEEP_INTRO, ""]
    schema_part(SweepSpec, lines)
    return "\n".join(lines).rstrip("\n") + "\n"


if __name__ == "__main__":
    sys.stdout.write(generate())

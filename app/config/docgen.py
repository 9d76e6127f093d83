"""Generate the config reference (docs/config.md) from the pydantic schemas: ``python -m app.config.docgen``."""
from __future__ import annotations

import typing
from typing import Any

from pydantic import BaseModel
from pydantic_core import PydanticUndefined

from app.config import FAMILY_CONFIGS, experiment_model


def _models_in(annotation: Any) -> list[type[BaseModel]]:
    out: list[type[BaseModel]] = []
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return [annotation]
    for arg in typing.get_args(annotation):
        out.extend(_models_in(arg))
    return out


def _type_name(annotation: Any) -> str:
    text = getattr(annotation, "__name__", None) if not typing.get_args(annotation) else None
    return (text or str(annotation)).replace("typing.", "").replace("app.config.", "")


def _default(field: Any) -> str:
    if field.default is not PydanticUndefined:
        return repr(field.default)
    if field.default_factory is not None:
        value = field.default_factory()
        return f"{type(value).__name__} default" if isinstance(value, BaseModel) else repr(value)[:60]
    return "required"


def model_section(model: type[BaseModel], prefix: str, seen: set[type[BaseModel]], lines: list[str]) -> None:
    if model in seen:
        return
    seen.add(model)
    lines += [f"### `{prefix or '(top level)'}` — {model.__name__}", "",
              "| key | type | default | description |", "|---|---|---|---|"]
    nested: list[tuple[str, type[BaseModel]]] = []
    for name, field in model.model_fields.items():
        desc = (field.description or "").replace("|", "\\|").replace("\n", " ")
        ann = field.annotation
        lines.append(f"| `{name}` | `{_type_name(ann)}` | `{_default(field)}` | {desc} |")
        for sub in _models_in(ann):
            nested.append((f"{prefix}.{name}" if prefix else name, sub))
    lines.append("")
    for path, sub in nested:
        model_section(sub, path, seen, lines)


def generate() -> str:
    lines = ["# Config reference", "",
             "Generated from the schemas by `python -m app.config.docgen > docs/config.md`. Every level "
             "forbids unknown keys. Override any key with `--set dotted.key=value` (list items by index: "
             "`--set estimators.0.kind=ekf`); `slamlab dump-config [--family F]` prints the resolved default.",
             ""]
    for family in FAMILY_CONFIGS:
        lines += [f"## Family `{family}`", ""]
        model_section(experiment_model(family), "", set(), lines)
    return "\n".join(lines)


if __name__ == "__main__":
    print(generate())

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


_DISCRIMINATOR_TAGS = frozenset(
    {"freiburg", "victoria_park", "planar_sim", "tum_rgbd", "synthetic", "ece276a", "vi_sim"}
)


def format_validation_error(exc: ValidationError, source: str) -> str:
    return core_format_validation_error(exc, source, _DISCRIMINATOR_TAGS)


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


PIPELINES: dict[str, str] = {
    "planar": "app.planar.pipeline:PlanarPipeline",
    "rgbd": "app.rgbd.pipeline:RgbdPipeline",
    "vislam": "app.vislam.pipeline:VislamPipeline",
}

# What `slamlab list` prints: estimator kinds and dataset kinds per family.
CATALOGUE: dict[str, dict[str, list[str]]] = {
    "planar": {
        "datasets": ["freiburg", "victoria_park", "planar_sim"],
        "estimators": ["ekf", "gtsam_batch", "gtsam_isam2"],
    },
    "rgbd": {"datasets": ["tum_rgbd", "synthetic"], "estimators": ["direct_vo", "open3d_rgbd_odometry"]},
}


def pipeline_class(family: str) -> Any:
    if family not in PIPELINES:
        raise ConfigError(f"key 'family': no pipeline for family {family!r}; known: {sorted(PIPELINES)}")
    module, _, attr = PIPELINES[family].partition(":")
    return getattr(importlib.import_module(module), attr)

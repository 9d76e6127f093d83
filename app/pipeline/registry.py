"""Experiment families -> pipeline classes (imported lazily)."""
from __future__ import annotations

import importlib
from typing import Any

from app.errors import ConfigError

PIPELINES: dict[str, str] = {
    "planar": "app.pipeline.planar:PlanarPipeline",
    "rgbd": "app.pipeline.rgbd:RgbdPipeline",
    "vislam": "app.pipeline.vislam:VislamPipeline",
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

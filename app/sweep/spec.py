"""Sweep files: a base experiment plus a matrix (datasets x estimators x parameter grid x seeds).

A sweep YAML::

    name: planar_noise                 # default: the file's stem
    base: planar_sim.yaml              # experiment config, relative to this file (or an inline mapping)
    set: {output.video: false}         # overrides applied to every run
    matrix:
      datasets:                        # each: a dataset kind, or {name, dataset: {...}} / {name, set: {...}}
        - {name: sim30, set: {dataset.num_steps: 30}}
      estimators:                      # each: an estimator kind, a list of estimators, or {name, estimators}
        - [{name: ekf, kind: ekf}, {name: gtsam_batch, kind: gtsam_batch}]
      grid:                            # any config key -> values (cartesian product)
        noise.meas_var: [[0.01, 0.0004], [0.04, 0.0016]]
      seeds: {start: 0, count: 5}      # or a list [0, 1, 2]
    timeout_s: 300                     # per run; a run still going then is killed
    retries: 1                         # extra attempts for a failed / timed-out run

:func:`expand` turns it into :class:`RunSpec` cells, each with a stable id (readable slug + a short
hash of its overrides) and its resolved config, validated up front so that a bad key fails before
anything runs.
"""
from __future__ import annotations

import copy
import hashlib
import itertools
import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from pydantic import Field, ValidationError, field_validator

from app.experiment import apply_override, config_to_yaml, format_validation_error, load_config, read_yaml, validate_raw
from app.core.config import StrictModel
from app.core.errors import ConfigError

SLUG_MAX_CHARS = 64      # keeps run folder names readable in a terminal
# The most cells a sweep may have: each is a run folder and a process, and the cells are expanded (and
# validated) up front; a matrix beyond this is a typo (seeds: {count: 1e9}), not a plan.
MAX_SWEEP_RUNS = 10_000
HASH_CHARS = 8           # 32 bits of sha1: collisions among a sweep's cells are checked, not assumed away


class SeedRange(StrictModel):
    start: int = Field(0, description="First seed.")
    count: int = Field(ge=1, description="Number of consecutive seeds.")


class DatasetEntry(StrictModel):
    name: str = Field(min_length=1, description="Label of this dataset in run ids and reports.")
    dataset: dict[str, Any] | None = Field(None, description="Replaces the base's `dataset` section.")
    set: dict[str, Any] = Field(default_factory=dict, description="Dotted overrides, e.g. dataset.num_steps: 30.")


class EstimatorEntry(StrictModel):
    name: str = Field(min_length=1, description="Label of this estimator set in run ids and reports.")
    estimators: list[dict[str, Any]] = Field(min_length=1, description="Replaces the base's `estimators` list.")


class Matrix(StrictModel):
    datasets: list[DatasetEntry] = Field(default_factory=list, description="Empty: the base's dataset.")
    estimators: list[EstimatorEntry] = Field(default_factory=list, description="Empty: the base's estimators.")
    grid: dict[str, list[Any]] = Field(default_factory=dict, description="Config key -> values (cartesian product).")
    seeds: list[int] | SeedRange | None = Field(None, description="Seeds (sets `seed`); null: the base's seed.")

    @field_validator("datasets", mode="before")
    @classmethod
    def _dataset_shorthand(cls, v: Any) -> Any:
        if isinstance(v, list):
            return [{"name": x, "dataset": {"kind": x}} if isinstance(x, str) else x for x in v]
        return v

    @field_validator("estimators", mode="before")
    @classmethod
    def _estimator_shorthand(cls, v: Any) -> Any:
        if not isinstance(v, list):
            return v
        out = []
        for x in v:
            if isinstance(x, str):
                out.append({"name": x, "estimators": [{"name": x, "kind": x}]})
            elif isinstance(x, list):
                names = [str(e.get("name", e.get("kind", "?"))) if isinstance(e, dict) else "?" for e in x]
                out.append({"name": "+".join(names), "estimators": x})
            else:
                out.append(x)
        return out

    @field_validator("grid")
    @classmethod
    def _grid_values(cls, v: dict[str, list[Any]]) -> dict[str, list[Any]]:
        for key, values in v.items():
            if not values:
                raise ValueError(f"grid key {key!r} has no values")
        return v

    def seed_list(self) -> list[int] | None:
        if self.seeds is None:
            return None
        if isinstance(self.seeds, SeedRange):
            return list(range(self.seeds.start, self.seeds.start + self.seeds.count))
        return list(self.seeds)


class SweepSpec(StrictModel):
    name: str | None = Field(None, description="Sweep name (default: the sweep file's stem).")
    base: str | dict[str, Any] = Field(description="Experiment config path (relative to the sweep file) or mapping.")
    set: dict[str, Any] = Field(default_factory=dict, description="Overrides applied to every run.")
    matrix: Matrix = Field(
        default_factory=Matrix, description="The runs: cartesian product datasets x estimators x grid x seeds "
        "(an empty axis contributes the base's value).")
    timeout_s: float | None = Field(600.0, gt=0, description="Per-run wall-time limit [s]; null: none.")
    retries: int = Field(1, ge=0, description="Extra attempts for a run that failed or timed out.")


@dataclass(frozen=True)
class RunSpec:
    """One cell of the matrix."""

    id: str
    overrides: list[str]
    dataset: str
    estimators: str
    params: dict[str, Any]
    seed: int | None
    config_yaml: str = field(repr=False)
    family: str = "planar"

    def labels(self) -> dict[str, Any]:
        return {"dataset": self.dataset, "estimators": self.estimators, "params": self.params, "seed": self.seed}


@dataclass(frozen=True)
class Sweep:
    name: str
    path: Path
    spec: SweepSpec
    runs: list[RunSpec]


def yaml_value(value: Any) -> str:
    """A value as the YAML flow text ``--set`` parses back to the same value (floats keep a dot)."""
    text = yaml.safe_dump(value, default_flow_style=True, width=10**9).strip()
    if text.endswith("\n..."):
        text = text[: -len("\n...")].strip()
    elif text.endswith("..."):
        text = text[:-3].strip()
    return text


def _assign(key: str, value: Any) -> str:
    return f"{key}={yaml_value(value)}"


def _short(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:g}"
    if isinstance(value, (list, tuple)):
        return "_".join(_short(v) for v in value)
    return str(value)


def slugify(text: str) -> str:
    slug = re.sub(r"[^A-Za-z0-9._=+-]+", "-", text).strip("-.")
    return slug[:SLUG_MAX_CHARS].rstrip("-.") or "run"


def run_id(slug_parts: list[str], overrides: list[str]) -> str:
    # sorted: reordering keys in the sweep file must not change the ids (and so re-run everything)
    digest = hashlib.sha1(json.dumps(sorted(overrides)).encode()).hexdigest()[:HASH_CHARS]
    return f"{slugify('_'.join(p for p in slug_parts if p))}-{digest}"


def load_sweep(path: Path) -> tuple[SweepSpec, dict[str, Any] | Path]:
    path = Path(path)
    raw = read_yaml(path)
    if not isinstance(raw, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    try:
        spec = SweepSpec.model_validate(raw)
    except ValidationError as exc:
        raise ConfigError(format_validation_error(exc, str(path))) from None
    if isinstance(spec.base, str):
        base_path = (path.parent / spec.base).resolve()
        if not base_path.is_file():
            raise ConfigError(f"{path}: key 'base': config file {spec.base!r} not found (relative to the sweep file)")
        return spec, base_path
    return spec, spec.base


def _resolve(base: dict[str, Any] | Path, overrides: list[str], source: str) -> Any:
    if isinstance(base, Path):
        return load_config(base, overrides)
    # inline base: the same steps as load_config, on the mapping
    raw = copy.deepcopy(base)
    if overrides:
        defaults = validate_raw(copy.deepcopy(raw), source).model_dump(mode="json")
        for assignment in overrides:
            apply_override(raw, assignment, defaults)
    return validate_raw(raw, source)


def expand(path: Path, extra_overrides: list[str] | None = None) -> Sweep:
    """Every cell of the sweep at ``path``, validated; a bad key raises one ConfigError naming it."""
    path = Path(path)
    spec, base = load_sweep(path)
    name = spec.name or path.stem
    m = spec.matrix
    common = [_assign(k, v) for k, v in spec.set.items()] + list(extra_overrides or [])
    datasets: list[DatasetEntry | None] = list(m.datasets) or [None]
    estimators: list[EstimatorEntry | None] = list(m.estimators) or [None]
    grid_keys = list(m.grid)
    n_seeds = 1 if m.seeds is None else m.seeds.count if isinstance(m.seeds, SeedRange) else len(m.seeds) or 1
    sizes = {"datasets": len(datasets), "estimators": len(estimators),
             **{f"grid {k}": len(m.grid[k]) for k in grid_keys}, "seeds": n_seeds}
    total = math.prod(sizes.values())  # before anything is expanded
    if total > MAX_SWEEP_RUNS:
        raise ConfigError(f"{path}: key 'matrix': {total} runs (" + " x ".join(f"{v} {k}" for k, v in sizes.items())
                          + f"), more than the {MAX_SWEEP_RUNS} a sweep may have; split it into several sweeps")
    grid_cells = list(itertools.product(*(m.grid[k] for k in grid_keys))) if grid_keys else [()]
    seeds: list[int | None] = m.seed_list() or [None]  # type: ignore[assignment]

    runs: list[RunSpec] = []
    seen: dict[str, str] = {}
    for ds, est, values, seed in itertools.product(datasets, estimators, grid_cells, seeds):
        overrides = list(common)
        if ds is not None:
            if ds.dataset is not None:
                overrides.append(_assign("dataset", ds.dataset))
            overrides += [_assign(k, v) for k, v in ds.set.items()]
        if est is not None:
            overrides.append(_assign("estimators", est.estimators))
        params = dict(zip(grid_keys, values))
        overrides += [_assign(k, v) for k, v in params.items()]
        if seed is not None:
            overrides.append(_assign("seed", seed))
        slug_parts = [ds.name if ds else "", est.name if est else ""]
        slug_parts += [f"{k.rsplit('.', 1)[-1]}={_short(v)}" for k, v in sorted(params.items())]
        slug_parts.append(f"s{seed}" if seed is not None else "")
        rid = run_id(slug_parts, overrides)
        where = f"{path}: run {rid}"
        try:
            cfg = _resolve(base, overrides, f"{where} (base {base if isinstance(base, Path) else 'inline'})")
        except ConfigError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        if rid in seen:
            raise ConfigError(f"{path}: two matrix cells give the same run (overrides {overrides}); remove the duplicate")
        seen[rid] = rid
        dataset_label = ds.name if ds else str(getattr(getattr(cfg, "dataset", None), "kind", "base"))
        est_label = est.name if est else "+".join(getattr(e, "name", "?") for e in getattr(cfg, "estimators", []))
        runs.append(RunSpec(
            id=rid, overrides=overrides, dataset=dataset_label, estimators=est_label, params=params,
            seed=seed if seed is not None else getattr(cfg, "seed", None),
            config_yaml=config_to_yaml(cfg), family=str(getattr(cfg, "family", "planar")),
        ))
    return Sweep(name=name, path=path, spec=spec, runs=runs)

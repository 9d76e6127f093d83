"""Every planar config key does something: changing any reachable leaf key of the planar configs changes
what the estimators receive (their config and noise objects or the measurement sequences), or the key
is in the short allow-lists below. Keys of another estimator kind are rejected at config time, naming
the key.

The estimators' inputs are captured where the pipeline hands them over: ``run_estimator`` in
``app.planar.pipeline`` is replaced by a recorder, so ``PlanarPipeline.load`` + ``estimate`` run as in
a real run (same construction through ``make_planar_estimator``) without solving anything.
"""
from __future__ import annotations

import hashlib
import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import app.planar.pipeline as planar_pipeline
from app.core.errors import ConfigError, DataError
from app.core.estimator import EstimatorResult
from app.core.run_folder import RunFolder
from app.experiment import load_config
from app.planar.config import EkfEstimatorConfig, GtsamBatchEstimatorConfig, GtsamIsam2EstimatorConfig
from app.planar.data import resolve_data_path
from app.planar.pipeline import PlanarPipeline
from _every_key import changed_configs, validate_experiment

REPO = Path(__file__).resolve().parents[1]
PLANAR_CONFIGS = sorted(p.name for p in (REPO / "configs").glob("planar_*.yaml"))

# Keys that only affect output: their change must leave every estimator input unchanged (checked).
OUTPUT_ONLY = {
    "experiment",            # run-folder / report name
    "estimators.*.name",     # names the result in metrics.json and trajectories/<name>.tum
    "output.video",          # the video of the first EKF (its landmark snapshots are for the video only)
    "output.video_stride",
    "output.video_max_frames",
    "output.fps",
    "output.video_frames_png",  # PNG files of the video frames beside the MP4
}
# Keys that feed evaluation only: they must change the ground truth and leave estimator inputs unchanged.
TRUTH_ONLY = {"dataset.world_file"}
# The walk loads Victoria Park and the 20 simulator runs once per changed key (~45 s on 2 cores).
SLOW_WALK = pytest.mark.slow
# Tags with one value in their model (changing them switches the model): never reported as changed.
TAGS = {"family", "dataset.kind", "estimators.*.kind"}


def _generic(key: str, cfg: Any) -> str:
    """``estimators.3.init`` -> ``estimators.*.init`` (allow-lists)."""
    return re.sub(r"^estimators\.\d+\.", "estimators.*.", key)


def _by_kind(key: str, cfg: Any) -> str:
    """``estimators.3.init`` -> ``estimators[gtsam_batch].init``: a key of one kind, across configs."""
    m = re.match(r"^estimators\.(\d+)\.(.+)$", key)
    return f"estimators[{cfg.estimators[int(m.group(1))].kind}].{m.group(2)}" if m else key


def _digest_sequence(seq) -> str:
    h = hashlib.sha256(seq.name.encode())
    for a in (seq.initial_pose, seq.stamps_s):
        h.update(np.ascontiguousarray(a, dtype=float).tobytes())
    for st in seq.steps:
        for a in (st.odometry, st.landmark_ids, st.z):
            a = np.ascontiguousarray(a)
            h.update(str((a.dtype, a.shape)).encode() + a.tobytes())
    return h.hexdigest()


def _digest_truth(truth) -> str:
    h = hashlib.sha256()
    h.update(b"none" if truth.poses is None else np.ascontiguousarray(truth.poses).tobytes())
    for i, p in sorted((truth.landmarks or {}).items()):
        h.update(str(i).encode() + np.ascontiguousarray(p, dtype=float).tobytes())
    return h.hexdigest()


class _Recorder:
    """Stands in for run_estimator: records (estimator class, config without its name, noise, sequence)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str, str, str]] = []

    def __call__(self, est, sequence, on_step=None) -> EstimatorResult:
        cfg = est.cfg.model_dump(mode="json")
        cfg.pop("name")
        self.calls.append((type(est).__name__, json.dumps(cfg, sort_keys=True),
                           json.dumps(est.noise_cfg.model_dump(mode="json"), sort_keys=True),
                           _digest_sequence(sequence)))
        n = sequence.num_steps + 1
        return EstimatorResult(name=est.name, kind=est.kind, stamps_s=np.arange(n, dtype=float),
                               poses=np.zeros((n, 3)))


@pytest.fixture(scope="module")
def observe(tmp_path_factory, shared_data):
    """cfg -> (estimator inputs, ground-truth digests), or ("load error", ...) if loading raises."""
    run = RunFolder(tmp_path_factory.mktemp("every_key_run"))
    mp = pytest.MonkeyPatch()
    cache: dict[str, Any] = {}
    real_loader = planar_pipeline.load_planar_dataset

    def cached_loader(dataset_cfg, data_root, noise_cfg, seed):
        # sequences are never modified by the estimators: one load per distinct (dataset, noise, seed)
        key = json.dumps([dataset_cfg.model_dump(mode="json"), noise_cfg.model_dump(mode="json"), seed,
                          str(data_root)])
        if key not in cache:
            cache[key] = real_loader(dataset_cfg, data_root, noise_cfg, seed)
        return cache[key]

    mp.setattr(planar_pipeline, "load_planar_dataset", cached_loader)

    def _observe(cfg):
        recorder = _Recorder()
        mp.setattr(planar_pipeline, "run_estimator", recorder)
        pipe = PlanarPipeline(cfg, shared_data, run)
        try:
            data = pipe.load()
        except DataError as exc:
            return ("load error", type(exc).__name__), ()
        pipe.estimate(data)
        return tuple(recorder.calls), tuple(_digest_truth(t) for t in data.truths)

    yield _observe
    mp.undo()
    run.close()


def _string_key_alternatives(cfg, data_root: Path, tmp: Path) -> dict[str, Any]:
    """Different valid values for the string keys the generic walk cannot vary (data file paths):
    truncated copies of the files (different measurements) and, for the ground-truth file, none."""
    out: dict[str, Any] = {}
    ds = cfg.dataset
    if ds.kind == "freiburg":
        lines = resolve_data_path(ds.sensor_file, data_root).read_text().splitlines()
        last_odo = max(i for i, ln in enumerate(lines) if ln.startswith("ODOMETRY"))
        short = tmp / "sensor_data_short.dat"
        short.write_text("\n".join(lines[:last_odo]) + "\n")
        out["dataset.sensor_file"] = str(short)
        out["dataset.world_file"] = None
    if ds.kind == "victoria_park":
        lines = resolve_data_path(ds.file, data_root).read_text().splitlines()
        short = tmp / "victoria_short.txt"
        short.write_text("\n".join(lines[: len(lines) // 2]) + "\n")
        out["dataset.file"] = str(short)
    return out


def _changes(cfg, data_root: Path, tmp: Path):
    """(key, changed config or None): the generic walk, with the data-file string keys filled in."""
    extra = _string_key_alternatives(cfg, data_root, tmp)
    for key, new in changed_configs(cfg, validate_experiment):
        if new is None and key in extra:
            raw = cfg.model_dump(mode="json")
            section, field = key.split(".")
            raw[section][field] = extra[key]
            new = validate_experiment(raw)
        yield key, new


def _walk(observe, names, data_root: Path, tmp_factory):
    """Per config: (key, generic key, by-kind key, base observation, changed observation or None)."""
    out = {}
    for name in names:
        cfg = load_config(REPO / "configs" / name)
        base = observe(cfg)
        rows = []
        for key, new in _changes(cfg, data_root, tmp_factory.mktemp(name.replace(".", "_"))):
            rows.append((key, _generic(key, cfg), _by_kind(key, cfg), base, None if new is None else observe(new)))
        out[name] = rows
    return out


@pytest.fixture(scope="module")
def walked(observe, shared_data, tmp_path_factory):
    return _walk(observe, PLANAR_CONFIGS, shared_data, tmp_path_factory)


def _problems(walked) -> dict[str, list[str]]:
    vacuous, not_output_only, truth_problems = [], [], []
    for name, rows in walked.items():
        for key, generic, _, (base_inputs, base_truth), changed in rows:
            if changed is None:
                continue
            inputs, truth = changed
            if generic in TRUTH_ONLY:
                if inputs != base_inputs or truth == base_truth:
                    truth_problems.append(f"{name}: {key}")
            elif generic in OUTPUT_ONLY:
                if inputs != base_inputs:
                    not_output_only.append(f"{name}: {key}")
            elif inputs == base_inputs:
                vacuous.append(f"{name}: {key}")
    return {"keys whose change reaches no estimator": vacuous,
            "allow-listed output keys that change estimator inputs": not_output_only,
            "ground-truth keys that reach an estimator or not the truth": truth_problems}


@SLOW_WALK
def test_the_walk_covers_every_section(walked):
    """The walk is not vacuous: each config's leaves include every section's keys."""
    for name, rows in walked.items():
        sections = {r[0].split(".")[0] for r in rows}
        assert {"seed", "dataset", "noise", "estimators", "monte_carlo", "output"} <= sections, name
        assert len(rows) >= 20, (name, len(rows))


@SLOW_WALK
def test_every_key_changes_what_the_estimators_receive(walked):
    problems = _problems(walked)
    assert not any(problems.values()), problems


def test_control_a_key_the_pipeline_drops_is_caught(observe, shared_data, tmp_path_factory, monkeypatch):
    """The same walk on the Freiburg config with a pipeline that builds iSAM2 with a fixed threshold
    (the key accepted and ignored) reports exactly that key."""
    real = planar_pipeline.make_planar_estimator

    def dropping(cfg, exp, snapshot_indices=None):
        if cfg.kind == "gtsam_isam2":
            cfg = cfg.model_copy(update={"relinearize_threshold": 0.01})
        return real(cfg, exp, snapshot_indices)

    monkeypatch.setattr(planar_pipeline, "make_planar_estimator", dropping)
    problems = _problems(_walk(observe, ["planar_freiburg.yaml"], shared_data, tmp_path_factory))
    assert problems["keys whose change reaches no estimator"] == ["planar_freiburg.yaml: estimators.2.relinearize_threshold"]
    assert not problems["allow-listed output keys that change estimator inputs"]


@SLOW_WALK
def test_a_key_without_alternative_in_one_config_is_exercised_in_another(walked):
    """A key with no different valid value in one config (``seed`` of a real dataset must stay 0; an
    init-only key of a batch smoother initialised by dead reckoning) must be varied in another config,
    unless it is a tag or an output name."""
    varied = {by_kind for rows in walked.values() for _, _, by_kind, _, ch in rows if ch is not None}
    missing = [f"{name}: {key}" for name, rows in walked.items() for key, generic, by_kind, _, ch in rows
               if ch is None and generic not in TAGS | OUTPUT_ONLY and by_kind not in varied]
    assert not missing, f"keys never varied by any planar config: {missing}"


def test_seed_and_runs_of_a_real_dataset_are_rejected():
    for key in ("seed=1", "monte_carlo.runs=2"):
        with pytest.raises(ConfigError, match="applies only to dataset kind planar_sim"):
            load_config(REPO / "configs" / "planar_freiburg.yaml", [key])
    cfg = load_config(REPO / "configs" / "planar_sim.yaml", ["seed=3", "monte_carlo.runs=2"])
    assert (cfg.seed, cfg.monte_carlo.runs) == (3, 2)


KIND_MODELS = {"ekf": EkfEstimatorConfig, "gtsam_batch": GtsamBatchEstimatorConfig,
               "gtsam_isam2": GtsamIsam2EstimatorConfig}


def _foreign_keys() -> list[tuple[str, str, Any]]:
    """(kind, key of another kind that this kind lacks, a value valid for that other kind)."""
    out = []
    for kind, model in KIND_MODELS.items():
        for other, other_model in KIND_MODELS.items():
            if other == kind:
                continue
            for field, info in other_model.model_fields.items():
                if field in model.model_fields or info.is_required():
                    continue
                default = info.get_default(call_default_factory=True)
                out.append((kind, field, 0.5 if default is None else default))
    return out


@pytest.mark.parametrize("kind,key,value", _foreign_keys())
def test_key_of_another_kind_is_rejected_naming_it(kind, key, value):
    index = {"ekf": 0, "gtsam_batch": 1, "gtsam_isam2": 2}[kind]  # configs/planar_freiburg.yaml order
    with pytest.raises(ConfigError, match=rf"key 'estimators\.{index}\.({kind}\.)?{key}': unknown key"):
        load_config(REPO / "configs" / "planar_freiburg.yaml", [f"estimators.{index}.{key}={json.dumps(value)}"])


def test_init_only_key_is_rejected_without_isam2_init():
    with pytest.raises(ConfigError, match="init_relinearize_threshold applies only with init: isam2"):
        load_config(REPO / "configs" / "planar_freiburg.yaml", ["estimators.1.init_relinearize_threshold=0.1"])
    cfg = load_config(REPO / "configs" / "planar_freiburg.yaml",
                      ["estimators.1.init=isam2", "estimators.1.init_relinearize_threshold=0.1"])
    assert cfg.estimators[1].init_threshold == 0.1

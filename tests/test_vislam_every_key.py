"""Every vislam config key does something: changing any reachable leaf key of the shipped vislam configs
changes what the estimators receive, or the key is in the short allow-list of output-only keys below.

What an estimator receives is read from the estimator :func:`app.vislam.pipeline.make_estimator` builds: its
class, the values of the ``noise`` keys it uses (``noise_keys()``), the ``ekf`` section (EKF and visual
mapping) or the ``gtsam`` section (the graphs), its feature cap and graph kind. The dataset is what the
loader or the simulator returns to the estimators: the measurement sequence itself (a fingerprint of every
array), never the ground truth. A second test runs the estimators and the simulator with recording config
sections and checks that every field of every section is read.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import app.vislam.pipeline as vislam_pipeline
from app.core.errors import ConfigError
from app.experiment import load_config
from app.vislam.config import VislamEkfConfig, VislamGtsamConfig, VislamNoiseConfig, VislamTracksConfig
from _every_key import changed_configs, validate_experiment

REPO = Path(__file__).resolve().parents[1]
SIM_CONFIGS = ("vislam_sim_short.yaml", "vislam_sim_preint.yaml", "vislam_sim_noisy_velocity.yaml")
REAL_CONFIGS = ("vislam_ece276a_0027.yaml", "vislam_ece276a_2019_0027.yaml")

# Keys that only affect output: their change must leave every estimator input unchanged (checked).
OUTPUT_ONLY = {
    "experiment",            # run-folder / report name
    "dataset.ground_truth",  # the reference evaluation compares with; never an estimator input
}
# Tags with one value in their model (changing them switches the model): never reported as changed.
TAGS = {"family", "dataset.kind"}
# Keys whose single-key change cannot validate in any shipped config (they come in pairs), exercised by
# test_trajectory_file_keys below instead.
VARIED_ELSEWHERE = {"dataset.trajectory", "dataset.trajectory_file"}
# Sections of the monocular EuRoC estimators: rejected when changed in these stereo configs, walked by
# tests/test_vio_pipeline.py::test_every_euroc_key_changes_what_the_estimators_receive on configs/vio_euroc_v1_01.yaml.
MONO_SECTIONS = ("vio.", "msckf.")


def _fingerprint(*arrays) -> str:
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a, dtype=float))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def _sequence_fingerprint(seq) -> str:
    imu = seq.raw_imu
    parts = [seq.stamps_s, seq.linear_velocity_mps, seq.angular_velocity_radps, seq.T_c_i, seq.T_w_i0,
             [seq.world_z_up, seq.num_landmarks], [seq.calib.fx_px, seq.calib.fy_px, seq.calib.cx_px,
                                                   seq.calib.cy_px, seq.calib.baseline_m]]
    parts += [np.concatenate(seq.obs_ids) if seq.obs_ids else [], np.concatenate(seq.obs_z) if seq.obs_z else [],
              [len(i) for i in seq.obs_ids]]
    if imu is not None:
        parts += [imu.stamps_s, imu.accel_mps2, imu.gyro_radps]
    return _fingerprint(*parts)


def estimator_inputs(est) -> dict[str, Any]:
    """What one estimator was given (see the module docstring)."""
    out: dict[str, Any] = {"class": type(est).__name__,
                           "noise": {k: getattr(est.noise if hasattr(est, "noise") else est.n, k)
                                     for k in est.noise_keys()}}
    if hasattr(est, "cfg"):      # VisualMapping, ViSlamEkf: the ekf section
        out["ekf"] = est.cfg.model_dump(mode="json")
    if hasattr(est, "g"):        # the graphs: the gtsam section
        out["gtsam"] = est.g.model_dump(mode="json")
        out["preint"] = est.preint
    if hasattr(est, "tracks"):   # ViSlamEkf and the graphs: the tracks section (the shared track gate)
        out["tracks"] = est.tracks.model_dump(mode="json")
    if hasattr(est, "max_features_per_frame"):
        out["max_features_per_frame"] = est.max_features_per_frame
    return out


class _Observer:
    """What the estimators and the loader/simulator hand over for a config, as one canonical string; the
    sequence is loaded once per distinct (dataset, seed)."""

    def __init__(self, data_root: Path, make=None) -> None:
        self.data_root, self.make = data_root, make or vislam_pipeline.make_estimator
        self.cache: dict[str, str] = {}

    def __call__(self, cfg) -> str:
        estimators = [[name, estimator_inputs(self.make(name, cfg))] for name in cfg.estimators]
        key = json.dumps([cfg.dataset.model_dump(mode="json"), cfg.seed])
        if key not in self.cache:
            self.cache[key] = _sequence_fingerprint(vislam_pipeline.load_vislam_dataset(cfg, self.data_root).sequence)
        return json.dumps([estimators, self.cache[key]], sort_keys=True)


def _hand_alternative(key: str, raw: dict[str, Any]) -> Any:
    """A different valid value for a key the generic walk cannot vary (None: none here)."""
    if key == "estimators":
        return raw["estimators"][:-1]
    if key == "dataset.path":
        return "ece276a/2019/0027.npz" if raw["dataset"]["path"] != "ece276a/2019/0027.npz" else "ece276a/2020/0027.npz"
    if key == "dataset.max_frames":
        return 100
    return None


# Keys whose first generic alternative is inert in these configs for a stated reason, with the value tried
# instead: 'as_stored' equals 'auto' on files whose key name and geometry agree; a near clip of 3 m instead
# of 2 m changes nothing because the image bounds already keep every landmark (>= 4 m to the side) beyond
# ~4.6 m (the horizontal half-angle is 41 deg).
INSTEAD = {"dataset.extrinsic": "inverted", "dataset.min_depth_m": 10.0}


def _changes(cfg):
    """(key, changed config or None): the generic walk, with hand-picked values where it finds none and the
    INSTEAD values."""
    for key, new in changed_configs(cfg, validate_experiment):
        raw = cfg.model_dump(mode="json")
        alt = INSTEAD.get(key) if key in INSTEAD else (_hand_alternative(key, raw) if new is None else None)
        if alt is not None:
            node = raw
            parts = key.split(".")
            for p in parts[:-1]:
                node = node[p]
            node[parts[-1]] = alt
            new = validate_experiment(raw)
        yield key, new


def _walk(names, data_root: Path, make=None):
    out = {}
    observe = _Observer(data_root, make)
    for name in names:
        cfg = load_config(REPO / "configs" / name)
        base = observe(cfg)
        out[name] = [(key, base, None if new is None else observe(new)) for key, new in _changes(cfg)]
    return out


def _problems(walked) -> dict[str, list[str]]:
    vacuous, not_output_only, unvaried = [], [], []
    varied = {key for rows in walked.values() for key, _, ch in rows if ch is not None}
    for name, rows in walked.items():
        for key, base, changed in rows:
            if changed is None:
                if (key not in TAGS | OUTPUT_ONLY | VARIED_ELSEWHERE and key not in varied
                        and not key.startswith(MONO_SECTIONS)):
                    unvaried.append(f"{name}: {key}")
            elif key in OUTPUT_ONLY:
                if changed != base:
                    not_output_only.append(f"{name}: {key}")
            elif changed == base:
                vacuous.append(f"{name}: {key}")
    return {"keys whose change reaches no estimator": vacuous,
            "allow-listed output keys that change estimator inputs": not_output_only,
            "keys varied in no config": unvaried}


@pytest.fixture(scope="module")
def walked(shared_data):
    return _walk(SIM_CONFIGS + REAL_CONFIGS, shared_data)


def test_the_walk_covers_every_section(walked):
    for name, rows in walked.items():
        sections = {r[0].split(".")[0] for r in rows}
        assert {"experiment", "seed", "dataset", "noise", "ekf", "gtsam", "max_features_per_frame",
                "estimators"} <= sections, name
    keys = {r[0] for r in walked["vislam_sim_short.yaml"]}
    for k in ("gtsam.batch_lambda_initial", "gtsam.factor_gate_px", "gtsam.init_agree_rel",
              "noise.accel_noise_density", "noise.initial_velocity_sigma_mps", "ekf.iteration_step_tol",
              "dataset.landmark_lateral_m", "dataset.image_width_px", "dataset.accel_bias_init_mps2"):
        assert k in keys, k
    assert len(walked["vislam_sim_short.yaml"]) > 80  # measured 86 leaf keys


def test_every_key_changes_what_the_estimators_receive(walked):
    problems = _problems(walked)
    assert not any(problems.values()), problems


def test_control_a_key_the_pipeline_drops_is_caught(shared_data):
    """The same walk with a pipeline that builds the EKF with posterior_check fixed (the key accepted and
    ignored) reports exactly that key."""
    real = vislam_pipeline.make_estimator

    def dropping(name, cfg):
        if name in ("ekf_vislam", "visual_mapping"):
            cfg = cfg.model_copy(update={"ekf": cfg.ekf.model_copy(update={"posterior_check": True})})
        return real(name, cfg)

    problems = _problems(_walk(["vislam_sim_short.yaml"], shared_data, dropping))
    assert problems["keys whose change reaches no estimator"] == ["vislam_sim_short.yaml: ekf.posterior_check"]
    assert not problems["allow-listed output keys that change estimator inputs"]


def test_keys_that_do_not_apply_are_rejected():
    for key, msg in (("seed=1", "seed applies only to dataset kind vi_sim"),
                     ("noise.gyro_noise_density=0.1", "applies only to the \\*_preint estimators"),
                     ("gtsam.imu_integration=euler", "applies only to the \\*_preint estimators")):
        with pytest.raises(ConfigError, match=msg):
            load_config(REPO / "configs" / "vislam_ece276a_2019_0027.yaml", [key])
    with pytest.raises(ConfigError, match="applies only to trajectory 'generated'"):
        load_config(REPO / "configs" / "vislam_sim_short.yaml",
                    ["dataset.trajectory=file", "dataset.trajectory_file=x.txt", "dataset.duration_s=5"])
    with pytest.raises(ConfigError, match="trajectory_file applies only to trajectory 'file'"):
        load_config(REPO / "configs" / "vislam_sim_short.yaml", ["dataset.trajectory_file=x.txt"])


def _tum_file(path: Path, shift_m: float) -> Path:
    t = np.arange(30) * 0.1
    lines = [f"{ti:.3f} {8 * ti + shift_m:.6f} {0.2 * np.sin(ti):.6f} 0.0 0 0 0 1" for ti in t]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_trajectory_file_keys(tmp_path):
    """trajectory / trajectory_file (which only validate together): a file trajectory, and another file,
    change the measurements."""
    observe = _Observer(tmp_path)
    base_over = ["estimators=[dead_reckoning, ekf_vislam, isam2]", "dataset.initial_pose=identity"]
    gen = load_config(REPO / "configs" / "vislam_sim_short.yaml", base_over)
    a = load_config(REPO / "configs" / "vislam_sim_short.yaml", base_over + [
        "dataset.trajectory=file", f"dataset.trajectory_file={_tum_file(tmp_path / 'a.txt', 0.0)}",
        "dataset.duration_s=30.0"])
    b = load_config(REPO / "configs" / "vislam_sim_short.yaml", base_over + [
        "dataset.trajectory=file", f"dataset.trajectory_file={_tum_file(tmp_path / 'b.txt', 1.0)}",
        "dataset.duration_s=30.0"])
    assert len({observe(gen), observe(a), observe(b)}) == 3


# ---- every field of every section is read by the code that runs ----

class _Recording:
    """A config section that records which of its fields are read (model_copy keeps recording)."""

    def __init__(self, model, log: set[str], prefix: str) -> None:
        object.__setattr__(self, "_model", model)
        object.__setattr__(self, "_log", log)
        object.__setattr__(self, "_prefix", prefix)

    def __getattr__(self, name: str) -> Any:
        if name in type(self._model).model_fields:
            self._log.add(self._prefix + name)
        return getattr(self._model, name)

    def model_copy(self, update=None):
        return _Recording(self._model.model_copy(update=update), self._log, self._prefix)


# Fields no run below reads, with the reason (each is exercised elsewhere).
READ_ONLY_ELSEWHERE = {
    "noise.recovery_landmark_prior_sigma_m",  # only after a solver exception: test_vislam_smoother recovery tests
}
# (overrides of configs/vislam_sim_short.yaml) chosen to take every branch that reads a field
READ_SCENARIOS = (
    [],
    ["ekf.landmark_param=cartesian", "ekf.pose_error=report", "ekf.iterations=3", "gtsam.batch_init=isam2",
     "gtsam.observation_max_depth_m=80.0", "gtsam.max_depth_m=50.0", "gtsam.sigma_px=1.5",
     "noise.initial_velocity_sigma_mps=0.5", "gtsam.imu_integration=euler", "max_features_per_frame=30"],
    ["tracks.frame_gate=true", "tracks.on_reject=drop", "gtsam.robust_kernel=cauchy", "gtsam.robust_threshold_px=3.0",
     "gtsam.track_error_model=ar1"],
)


def test_every_section_field_is_read(tmp_path):
    from app.core.estimator import run_estimator
    from app.vislam.data.simulator import simulate

    reads: set[str] = set()
    for over in READ_SCENARIOS:
        cfg = load_config(REPO / "configs" / "vislam_sim_short.yaml", ["dataset.duration_s=3.0", *over])
        seq, _ = simulate(_Recording(cfg.dataset, reads, "dataset."), cfg.seed)
        rec = SimpleNamespace(noise=_Recording(cfg.noise, reads, "noise."), ekf=_Recording(cfg.ekf, reads, "ekf."),
                              gtsam=_Recording(cfg.gtsam, reads, "gtsam."),
                              tracks=_Recording(cfg.tracks, reads, "tracks."),
                              max_features_per_frame=cfg.max_features_per_frame)
        for name in cfg.estimators:
            est = vislam_pipeline.make_estimator(name, rec)
            run_estimator(est, seq)
            est.noise_used()
    traj = load_config(REPO / "configs" / "vislam_sim_short.yaml", [
        "dataset.trajectory=file", f"dataset.trajectory_file={_tum_file(tmp_path / 't.txt', 0.0)}",
        "dataset.duration_s=30.0", "estimators=[dead_reckoning]", "dataset.initial_pose=identity"])
    simulate(_Recording(traj.dataset, reads, "dataset."), traj.seed, tmp_path)
    fields = {f"{sec}.{k}" for sec, model in (("noise", VislamNoiseConfig), ("ekf", VislamEkfConfig),
                                               ("gtsam", VislamGtsamConfig), ("tracks", VislamTracksConfig))
              for k in model.model_fields}
    fields |= {f"dataset.{k}" for k in type(load_config(REPO / "configs" / "vislam_sim_short.yaml").dataset).model_fields}
    never = sorted(fields - reads - READ_ONLY_ELSEWHERE - {"dataset.kind"})
    assert never == [], never

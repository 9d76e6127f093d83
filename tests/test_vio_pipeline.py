"""The vislam pipeline on EuRoC (dataset kind euroc_eqvio): config combinations, one initial state for every
estimator, ground truth only in evaluation, an end-to-end run on a short slice writing metrics.json."""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from app.core.errors import ConfigError
from app.core.run_folder import RunFolder
from app.experiment import load_config
from app.runner import run_experiment
from app.vislam.pipeline import VislamPipeline
from app.vislam.vio_pipeline import yaw_aligned_ate, yaw_alignment
from conftest import data_root_path, require_data

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "configs" / "vio_euroc_v1_01.yaml"
SHORT = ["dataset.max_frames=40", "dataset.still_s=1.5", "estimators=[imu_only,msckf,vio_isam2]"]


def test_mono_estimators_need_the_euroc_dataset_and_vice_versa():
    with pytest.raises(ConfigError, match="vio_isam2.*euroc_eqvio"):
        load_config(ROOT / "configs" / "vislam_sim_short.yaml", ["estimators=[vio_isam2]"])
    with pytest.raises(ConfigError, match="'isam2' needs stereo data"):
        load_config(CONFIG, ["estimators=[isam2]"])
    with pytest.raises(ConfigError, match="vio.huber_px applies only"):
        load_config(CONFIG, ["estimators=[msckf]", "vio.huber_px=2.0"])
    with pytest.raises(ConfigError, match="noise.motion_sigma_v_mps does nothing"):
        load_config(CONFIG, ["noise.motion_sigma_v_mps=0.3"])
    with pytest.raises(ConfigError, match="smart.*vio_fixed_lag"):
        load_config(CONFIG, ["vio.vision_factor=smart"])
    with pytest.raises(ConfigError, match="tracks.frame_gate does nothing"):  # the stereo track gate
        load_config(CONFIG, ["tracks.frame_gate=true"])


def test_yaw_alignment_recovers_a_yaw_and_shift():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(50, 3))
    c, s = np.cos(0.7), np.sin(0.7)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    q = p @ R.T + [1.0, -2.0, 0.5]
    T = yaw_alignment(p, q)
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-12)
    np.testing.assert_allclose(p @ T[:3, :3].T + T[:3, 3], q, atol=1e-12)
    # a tilt is not absorbed by a yaw-only alignment (unlike SE(3))
    tilt = np.array([[1, 0, 0], [0, np.cos(0.1), -np.sin(0.1)], [0, np.sin(0.1), np.cos(0.1)]])
    Te = np.tile(np.eye(4), (50, 1, 1))
    Tr = Te.copy()
    Te[:, :3, 3], Tr[:, :3, 3] = p, p @ tilt.T
    assert yaw_aligned_ate(Te, Tr)[0] > 0.05


def test_still_window_longer_than_the_slice_is_an_error(tmp_path):
    from app.core.errors import DataError

    require_data(data_root_path() / "euroc_mav/V1_01_easy/groundtruth_20hz.csv", "EuRoC V1_01 ground truth")
    cfg = load_config(CONFIG, ["dataset.max_frames=40", "estimators=[imu_only]"])
    with pytest.raises(DataError, match="exceeds the 1.950 s of IMU"):
        VislamPipeline(cfg, data_root_path(), RunFolder(tmp_path)).load()


def _poisoned(gt):
    return dataclasses.replace(gt, **{f.name: np.full_like(getattr(gt, f.name), np.nan)
                                      for f in dataclasses.fields(gt) if isinstance(getattr(gt, f.name), np.ndarray)})


@pytest.mark.slow
def test_ground_truth_does_not_reach_the_estimators(tmp_path):
    require_data(data_root_path() / "euroc_mav/V1_01_easy/groundtruth_20hz.csv", "EuRoC V1_01 ground truth")
    cfg = load_config(CONFIG, SHORT)
    pipe = VislamPipeline(cfg, data_root_path(), RunFolder(tmp_path))
    data = pipe.load()
    bad = dataclasses.replace(data, ground_truth=_poisoned(data.ground_truth))
    for a, b in zip(pipe.estimate(data), pipe.estimate(bad)):
        assert np.array_equal(a.poses, b.poses), a.name


@pytest.mark.slow
def test_end_to_end_short_slice_writes_metrics(tmp_path):
    require_data(data_root_path() / "euroc_mav/V1_01_easy/groundtruth_20hz.csv", "EuRoC V1_01 ground truth")
    out = tmp_path / "run"
    run_experiment(CONFIG, SHORT, data_root_path(), out=out, command_line=["slamlab", "run"])
    m = json.loads((out / "metrics.json").read_text())
    est = m["estimators"]
    assert set(est) == {"imu_only", "msckf", "vio_isam2"}
    assert m["dataset"]["initial_state"] == "static_start"
    assert m["dataset"]["static_init"]["imu_samples"] == 301  # 1.5 s at 200 Hz, both ends
    for name, e in est.items():
        assert e["ate_rmse_m"] is not None and e["ate_yaw_aligned_rmse_m"] is not None, name
        assert e["step_ms"]["median"] is not None, name
    assert est["vio_isam2"]["nees_mean"] is not None and "gyro_bias_error_sigmas" in est["vio_isam2"]
    for name in ("msckf", "vio_isam2"):
        e = est[name]
        assert e["nees_gauge"] == "frame0_anchored" and e["nees_dof"] == 6 and e["nees_block_dof"] == 3, name
        # the slice is the still start: in the estimators' gauge (frame 0 anchored) the pose NEES is inside the
        # 6-dof band (measured msckf 2.30, isam2 2.14), the blocks inside the 3-dof band; a yaw fitted over a
        # trajectory that barely moves is arbitrary, so the whole-trajectory yaw-aligned NEES is far above
        # (measured 3.4e4, 3.8e4)
        lo, hi = e["nees_band_95"]
        assert lo <= e["nees_mean"] <= hi, (name, e["nees_mean"])
        for block in ("position", "attitude"):
            assert e["nees_block_band_95"][0] <= e[f"nees_{block}_mean"] <= e["nees_block_band_95"][1], (name, block)
        assert e["nees_mean_yaw_aligned"] > 100 * hi, (name, e["nees_mean_yaw_aligned"])
        assert len(e["nees_error_over_sigma_rms"]) == 6, name
    assert est["vio_isam2"]["keyframe_step_ms"]["median"] is not None and "keyframe_indices" not in est["vio_isam2"]
    assert (out / "trajectories" / "vio_isam2.tum").is_file() and (out / "plots" / "vio_trajectories.png").is_file()
    assert (out / "plots" / "vio_nees.png").is_file() and (out / "plots" / "vio_biases.png").is_file()
    assert (out / "plots" / "vio_nees_position.png").is_file() and (out / "plots" / "vio_nees_attitude.png").is_file()


# ---- every key of the EuRoC config changes what the estimators receive ----

def _mono_inputs(cfg, seq_cache: dict) -> str:
    """Each estimator's class, the noise values it uses, its config section (vio / msckf) and the initial state
    it gets, plus a fingerprint of the measurement sequence (never the ground truth)."""
    import hashlib

    from app.vislam.vio_pipeline import make_mono_estimator

    key = json.dumps([cfg.dataset.model_dump(mode="json"), cfg.gtsam.gravity_mps2])  # both shape the initial state
    if key not in seq_cache:
        pipe = VislamPipeline(cfg, data_root_path(), RunFolder(Path(seq_cache["tmp"]) / str(len(seq_cache))))
        data = pipe.load()
        s = data.sequence
        h = hashlib.sha256()
        for a in (s.stamps_s, np.concatenate(s.uv_px), np.concatenate(s.track_ids), s.raw_imu.accel_mps2, s.K, s.T_i_c):
            h.update(np.ascontiguousarray(a, dtype=float).tobytes())
        seq_cache[key] = (h.hexdigest(), data.init)
    fp, init = seq_cache[key]
    out = []
    for name in cfg.estimators:
        est = make_mono_estimator(name, cfg, init)
        section = est.cfg.model_dump(mode="json") if name != "imu_only" else None
        out.append([name, type(est).__name__, est.noise_used(), section])
    init_fp = [init.T_w_i0.tolist(), init.gyro_bias_radps.tolist(), init.accel_bias_mps2.tolist(), init.gravity_mps2]
    return json.dumps([out, fp, init_fp], sort_keys=True)


# keys that only affect output (checked: their change leaves every estimator input unchanged)
MONO_OUTPUT_ONLY = {"experiment", "dataset.ground_truth"}
# keys that do not apply to this dataset kind (rejected when changed: test_mono_estimators_need_...) or tags
MONO_NOT_APPLICABLE_PREFIXES = ("family", "dataset.kind", "seed", "ekf.", "gtsam.", "tracks.", "max_features_per_frame")
# varied by the other tests of this file and tests/test_euroc_data.py: the estimator list (a list of names the
# generic walk has no alternative for) and the measurement file (the only one of its format)
MONO_VARIED_ELSEWHERE = {"estimators", "dataset.path", "vio.vision_factor"}


@pytest.mark.slow
def test_every_euroc_key_changes_what_the_estimators_receive(tmp_path):
    from _every_key import changed_configs, validate_experiment

    from app.vislam.config import VIO_NOISE_KEYS

    require_data(data_root_path() / "euroc_mav/V1_01_easy/groundtruth_20hz.csv", "EuRoC V1_01 ground truth")
    # a short slice keeps the loads cheap; still_s and max_frames are varied like every other key
    cfg = load_config(CONFIG, ["dataset.max_frames=120", "dataset.still_s=3.0"])
    cache: dict = {"tmp": str(tmp_path)}
    base = _mono_inputs(cfg, cache)
    vacuous, unvaried = [], []
    for key, new in changed_configs(cfg, validate_experiment):
        if key.startswith(MONO_NOT_APPLICABLE_PREFIXES) and key != "gtsam.gravity_mps2" or key in MONO_VARIED_ELSEWHERE:
            continue
        if key.startswith("noise.") and key.removeprefix("noise.") not in VIO_NOISE_KEYS:
            continue  # rejected for this dataset kind (test_mono_estimators_need_...)
        if new is None:
            if key not in MONO_OUTPUT_ONLY:  # free-text keys: no generic alternative
                unvaried.append(key)
            continue
        changed = _mono_inputs(new, cache)
        if (key in MONO_OUTPUT_ONLY) != (changed == base):
            vacuous.append(key)
    # vio.vision_factor 'smart' does not validate with vio_fixed_lag in the list: varied without it
    proj = load_config(CONFIG, ["dataset.max_frames=120", "dataset.still_s=3.0", "estimators=[vio_isam2]"])
    smart = load_config(CONFIG, ["dataset.max_frames=120", "dataset.still_s=3.0", "estimators=[vio_isam2]",
                                 "vio.vision_factor=smart"])
    assert _mono_inputs(proj, cache) != _mono_inputs(smart, cache)
    assert not vacuous and not unvaried, {"no effect (or output-only key with an effect)": vacuous,
                                          "no different valid value": unvaried}

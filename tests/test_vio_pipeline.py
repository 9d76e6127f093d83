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
    assert (out / "trajectories" / "vio_isam2.tum").is_file() and (out / "plots" / "vio_trajectories.png").is_file()

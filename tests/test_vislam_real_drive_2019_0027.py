"""ECE 276A 2019/0027 (KITTI 07), the shipped config (``dataset.twist_sample: end``, ``dataset.extrinsic_translation:
camera_position_in_imu``): smoother <= filter <= dead reckoning does not hold (strict xfail), and the gyro-bias model
is still above dead reckoning (strict xfail; docs/vislam_real_drives.md sections 15, 16).
Needs the data (require_data); ~40 s on an idle 2-core machine."""
from __future__ import annotations

from pathlib import Path

import pytest

from app.core.estimator import run_estimator
from app.core.trajectory_metrics import ate
from app.experiment import load_config
from app.vislam.pipeline import ground_truth_in_estimate_world, load_vislam_dataset, make_estimator
from conftest import data_root_path, require_data

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "vislam_ece276a_2019_0027.yaml"
SMOOTHERS = ("isam2", "batch", "fixed_lag")


def _rmse(overrides=(), names=("dead_reckoning", "ekf_vislam", *SMOOTHERS)):
    root = data_root_path()
    cfg = load_config(CONFIG, list(overrides))
    require_data(root / cfg.dataset.path, "ECE 276A 2019/0027 file")
    require_data(root / cfg.dataset.ground_truth, "KITTI odometry 07 poses")
    data = load_vislam_dataset(cfg, root)
    T_gt = ground_truth_in_estimate_world(data.sequence, data.ground_truth)[0]
    out = {}
    for name in names:
        r = run_estimator(make_estimator(name, cfg), data.sequence)
        out[name] = ate(r.stamps_s, r.poses, data.ground_truth.stamps_s, T_gt)["rmse_m"]
    return out


def test_shipped_config_reads_the_twist_at_the_interval_end():
    assert load_config(CONFIG).dataset.twist_sample == "end"


def test_shipped_config_reads_the_extrinsic_translation_as_the_camera_position():
    assert load_config(CONFIG).dataset.extrinsic_translation == "camera_position_in_imu"


@pytest.mark.xfail(strict=True, reason="measured with the extrinsic translation read as the camera's position in IMU "
                   "axes (docs/vislam_real_drives.md section 16): DR 0.775, EKF 0.962, iSAM2 1.046, batch 1.045, "
                   "fixed-lag 1.012 m -- every estimator above dead reckoning and every smoother above the filter "
                   "(translation as stored: 2.030 / 1.786 / 1.702 / 1.702 / 1.733, the ordering held; the evaluation "
                   "converts the KITTI poses through the same extrinsic)")
def test_smoothers_at_or_below_the_filter_at_or_below_dead_reckoning():
    rmse = _rmse()
    assert rmse["ekf_vislam"] <= rmse["dead_reckoning"], rmse
    for name in SMOOTHERS:
        assert rmse[name] <= rmse["ekf_vislam"], rmse


@pytest.mark.xfail(strict=True, reason="measured: with noise.gyro_bias_prior_sigma_radps 0.01 the EKF gives 4.548 m "
                   "(bias z +0.00129 +- 0.00047 rad/s), dead reckoning 0.775 m (section 16); with the translation as "
                   "stored 6.973 m vs 2.030 (section 15)")
def test_the_gyro_bias_model_ekf_beats_dead_reckoning():
    rmse = _rmse(["noise.gyro_bias_prior_sigma_radps=0.01"], ("dead_reckoning", "ekf_vislam"))
    assert rmse["ekf_vislam"] <= rmse["dead_reckoning"], rmse

"""ECE 276A 2019/0020 (KITTI 06), the shipped config (``dataset.twist_sample: end``, ``dataset.extrinsic_translation:
camera_position_in_imu``): smoother <= filter <= dead reckoning (docs/vislam_real_drives.md section 16).
Needs the data (require_data); ~40 s on an idle 2-core machine."""
from __future__ import annotations

from pathlib import Path

from app.core.estimator import run_estimator
from app.core.trajectory_metrics import ate
from app.experiment import load_config
from app.vislam.pipeline import ground_truth_in_estimate_world, load_vislam_dataset, make_estimator
from conftest import data_root_path, require_data

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "vislam_ece276a_2019_0020.yaml"
SMOOTHERS = ("isam2", "batch", "fixed_lag")


def test_shipped_config_reads_the_camera_position_and_the_interval_end():
    d = load_config(CONFIG).dataset
    assert d.extrinsic_translation == "camera_position_in_imu" and d.twist_sample == "end"


def test_smoothers_at_or_below_the_filter_at_or_below_dead_reckoning():
    # measured: DR 2.869, EKF 2.741, iSAM2 2.699, batch 2.699, fixed-lag 2.709 m (translation as stored: 3.519 /
    # 3.147 / 3.069 / 3.069 / 3.132; section 15.5)
    root = data_root_path()
    cfg = load_config(CONFIG)
    require_data(root / cfg.dataset.path, "ECE 276A 2019/0020 file")
    require_data(root / cfg.dataset.ground_truth, "KITTI odometry 06 poses")
    data = load_vislam_dataset(cfg, root)
    T_gt = ground_truth_in_estimate_world(data.sequence, data.ground_truth)[0]
    rmse = {}
    for name in ("dead_reckoning", "ekf_vislam", *SMOOTHERS):
        r = run_estimator(make_estimator(name, cfg), data.sequence)
        rmse[name] = ate(r.stamps_s, r.poses, data.ground_truth.stamps_s, T_gt)["rmse_m"]
    assert rmse["ekf_vislam"] <= rmse["dead_reckoning"], rmse
    for name in SMOOTHERS:
        assert rmse[name] <= rmse["ekf_vislam"], rmse

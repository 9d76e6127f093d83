"""ECE 276A 2019/0027 (KITTI 07), the shipped config (``dataset.twist_sample: end``): smoother <= filter <= dead
reckoning, and the gyro-bias model still above dead reckoning (strict xfail; docs/vislam_real_drives.md section 15).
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


def test_smoothers_at_or_below_the_filter_at_or_below_dead_reckoning():
    # measured: DR 2.030, EKF 1.786, iSAM2 1.702, batch 1.702, fixed-lag 1.733 m (twist_sample start: 2.337 /
    # 1.942 / 1.812 / 1.819 / 1.872)
    rmse = _rmse()
    assert rmse["ekf_vislam"] <= rmse["dead_reckoning"], rmse
    for name in SMOOTHERS:
        assert rmse[name] <= rmse["ekf_vislam"], rmse


@pytest.mark.xfail(strict=True, reason="measured: with noise.gyro_bias_prior_sigma_radps 0.01 the EKF gives 6.973 m "
                   "(bias z -0.00156 +- 0.00049 rad/s), dead reckoning 2.030 m; stored alignment 11.736 m; the yaw bias "
                   "follows the extrinsic lever arm (docs/vislam_real_drives.md section 15)")
def test_the_gyro_bias_model_ekf_beats_dead_reckoning():
    rmse = _rmse(["noise.gyro_bias_prior_sigma_radps=0.01"], ("dead_reckoning", "ekf_vislam"))
    assert rmse["ekf_vislam"] <= rmse["dead_reckoning"], rmse

"""ECE 276A 2019/0042 (KITTI 01, first 500 frames, highway): the shipped config's ordering smoother <= filter <=
dead reckoning, and the graphs and the EKF without landmarks are dead reckoning (docs/vislam_real_drives.md).
Needs the data (require_data); ~15 s on an idle 2-core machine."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from app.core.estimator import run_estimator
from app.core.trajectory_metrics import ate
from app.experiment import load_config
from app.vislam.pipeline import ground_truth_in_estimate_world, load_vislam_dataset, make_estimator
from conftest import data_root_path, require_data

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "vislam_ece276a_2019_0042.yaml"
ESTIMATORS = ("dead_reckoning", "ekf_vislam", "isam2", "batch", "fixed_lag")
SMOOTHERS = ("isam2", "batch", "fixed_lag")
# without landmarks every graph is its chain of between factors = the dead-reckoned poses; measured 2.2e-12 m
# (round-off of GTSAM's Pose3 compose vs the closed-form exp)
SAME_AS_DR_M = 1e-8


@pytest.fixture(scope="module")
def drive():
    root = data_root_path()
    cfg = load_config(CONFIG)
    require_data(root / cfg.dataset.path, "ECE 276A 2019/0042 file")
    require_data(root / cfg.dataset.ground_truth, "KITTI odometry 01 poses")
    data = load_vislam_dataset(cfg, root)
    return cfg, data, ground_truth_in_estimate_world(data.sequence, data.ground_truth)[0]


def test_ordering_smoother_filter_dead_reckoning(drive):
    cfg, data, T_gt = drive
    rmse = {}
    for name in ESTIMATORS:
        r = run_estimator(make_estimator(name, cfg), data.sequence)
        rmse[name] = ate(r.stamps_s, r.poses, data.ground_truth.stamps_s, T_gt)["rmse_m"]
    # measured: DR 1.640, EKF 1.433, iSAM2 1.228, batch 1.215, fixed-lag 1.342 m
    assert rmse["ekf_vislam"] <= rmse["dead_reckoning"], rmse
    for name in SMOOTHERS:
        assert rmse[name] <= rmse["ekf_vislam"], rmse


def test_without_landmarks_every_estimator_is_dead_reckoning(drive):
    cfg, data, _ = drive
    seq = data.sequence
    empty = dataclasses.replace(seq, obs_ids=[np.zeros(0, dtype=int) for _ in seq.obs_ids],
                                obs_z=[np.zeros((0, 4)) for _ in seq.obs_z])
    dr = run_estimator(make_estimator("dead_reckoning", cfg), empty).poses
    for name in ("ekf_vislam", *SMOOTHERS):
        p = run_estimator(make_estimator(name, cfg), empty).poses
        assert np.abs(p[:, :3, 3] - dr[:, :3, 3]).max() < SAME_AS_DR_M, name
        assert np.abs(p[:, :3, :3] - dr[:, :3, :3]).max() < SAME_AS_DR_M, name

"""ECE 276A 2019/0042 (KITTI 01, first 500 frames, highway): the shipped config (one landmark depth policy for filter
and graphs, one stereo measurement): filter and smoothers below dead reckoning, the smoothers NOT below the filter (strict xfail), and the graphs and the EKF without landmarks are dead reckoning (docs/vislam_real_drives.md).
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
# an EKF landmark depth limit at least this far admits every landmark of the drive: the graphs' "none"
NO_DEPTH_LIMIT_M = 1e5


@pytest.fixture(scope="module")
def drive():
    root = data_root_path()
    cfg = load_config(CONFIG)
    require_data(root / cfg.dataset.path, "ECE 276A 2019/0042 file")
    require_data(root / cfg.dataset.ground_truth, "KITTI odometry 01 poses")
    data = load_vislam_dataset(cfg, root)
    return cfg, data, ground_truth_in_estimate_world(data.sequence, data.ground_truth)[0]


@pytest.fixture(scope="module")
def rmse(drive):
    cfg, data, T_gt = drive
    out = {}
    for name in ESTIMATORS:
        r = run_estimator(make_estimator(name, cfg), data.sequence)
        out[name] = ate(r.stamps_s, r.poses, data.ground_truth.stamps_s, T_gt)["rmse_m"]
    return out


def test_filter_and_smoothers_beat_dead_reckoning(rmse):
    # measured with the shipped extrinsic translation (the camera's position in IMU axes) and twist sample (end),
    # docs/vislam_real_drives.md section 16: DR 1.714, EKF 1.168, iSAM2 1.292, batch 1.286, fixed-lag 1.471 m
    # (translation as stored, twist start: 1.640 / 1.167 / 1.221 / 1.215 / 1.341)
    for name in ("ekf_vislam", *SMOOTHERS):
        assert rmse[name] <= rmse["dead_reckoning"], rmse


def test_the_config_gives_filter_and_graphs_one_landmark_depth_policy(drive):
    cfg = drive[0]
    assert cfg.gtsam.max_depth_m is None and cfg.gtsam.observation_max_depth_m is None
    assert cfg.ekf.max_depth_m >= NO_DEPTH_LIMIT_M


def test_filter_and_graphs_measure_the_same_stereo_rows(drive):
    """One measurement for both: the EKF's rows and the graphs' factor rows are those of noise.stereo_row
    ('left': uL, vL, uR; this file's vL - vR has std 0.39 px, the rows are one number)."""
    from app.vislam.smoothers import graph_stereo_row
    cfg = drive[0]
    ekf, isam2 = make_estimator("ekf_vislam", cfg), make_estimator("isam2", cfg)
    assert cfg.noise.stereo_row == "left"
    assert ekf.noise.stereo_row == graph_stereo_row(isam2.n) == "left"


@pytest.mark.xfail(strict=True, reason="measured with the shipped extrinsic translation (camera position in IMU "
                   "axes) and twist sample end (section 16): EKF 1.168 m, iSAM2 1.292, batch 1.286, fixed-lag 1.471. "
                   "Before (translation as stored, twist start), "
                   "with one landmark depth policy (none) and one stereo measurement "
                   "(noise.stereo_row left) for both: EKF 1.167 m, iSAM2 1.221, batch 1.215, fixed-lag 1.341 (the "
                   "EKF's former 4-number model: 1.158; with the EKF's 80 m default it gave 1.433 and the smoothers "
                   "won). The filter's lead is vertical (aligned error EKF 0.705 m vs batch 0.863; laterally the batch "
                   "is better, 0.635 vs 0.715, and its heading error too, RMS 31.2 vs 33.4 mrad); a softer graph kernel "
                   "trades it back laterally (robust_kernel none: batch 1.424, vertical 0.795, lateral 1.061); "
                   "tracks.split_after_rejections 2: 1.167 vs 1.223 / 1.211 / 1.334. The batch reaches one "
                   "optimum of its graph from three starts (iSAM2 pass, the EKF's trajectory and map, "
                   "ground-truth poses; test below); batch with per-row Huber 1.243, Huber 2.80 (sqrt "
                   "chi2_3(0.95)) 1.315, the landmark priors centred on the EKF's final map 1.197. The shared noise.sigma_px "
                   "decides it: at 2.5 px for both every smoother is below the filter (1.206 / 1.199 / 1.333 vs "
                   "1.392), at 3 px none; docs/vislam_real_drives.md, sections 5, 8, 9 and 11")
def test_smoothers_at_or_below_the_filter(rmse):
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


# LM on the shipped batch graph, to convergence (relative error decrease 1e-12), from the batch's own start (the
# iSAM2 pass) and from the EKF's trajectory and landmark map (translation as stored, twist start, before section
# 16): measured graph error 1286.19322 from both
# (the shipped 7-iteration LM 1286.19755), ATE 1.21498 m from both. Relative error / ATE agreement:
SAME_OPTIMUM_REL = 1e-6   # measured < 1e-8 between the two starts
SAME_OPTIMUM_ATE_M = 1e-3  # measured < 1e-5 m


def _lm_to_convergence(graph, values):
    import gtsam
    p = gtsam.LevenbergMarquardtParams()
    p.setMaxIterations(1000)
    p.setlambdaInitial(1e-5)
    p.setRelativeErrorTol(1e-12)
    p.setAbsoluteErrorTol(0.0)
    return gtsam.LevenbergMarquardtOptimizer(graph, values, p).optimize()


def test_the_batch_optimum_does_not_depend_on_its_start(drive):
    """Started from the EKF's poses and map (every landmark the EKF has), LM ends where it ends from the iSAM2
    pass: the smoothers' gap to the filter is the graph's cost function, not its initialisation (and a
    reparameterisation of the landmarks, e.g. inverse depth, has the same minima)."""
    import gtsam
    from gtsam.symbol_shorthand import L, X
    from factors.gtsam_adapters import pose3
    cfg, data, T_gt = drive
    est = make_estimator("batch", cfg)
    run_estimator(est, data.sequence)
    ekf = run_estimator(make_estimator("ekf_vislam", cfg), data.sequence)
    start = gtsam.Values(est.values)
    for k in range(data.sequence.num_frames):
        start.update(X(k), pose3(ekf.poses[k]))
    moved = 0
    for j in est.book.in_graph:
        if j in ekf.landmarks:
            start.update(L(j), gtsam.Point3(*ekf.landmarks[j]))
            moved += 1
    assert moved > 0.8 * len(est.book.in_graph)
    out = {}
    for name, v in (("isam2", est.values), ("ekf", start)):
        res = _lm_to_convergence(est.graph, v)
        P = np.array([res.atPose3(X(k)).matrix() for k in range(data.sequence.num_frames)])
        out[name] = (est.graph.error(res), ate(data.sequence.stamps_s, P, data.ground_truth.stamps_s, T_gt)["rmse_m"])
    (e1, a1), (e2, a2) = out["isam2"], out["ekf"]
    assert abs(e1 - e2) < SAME_OPTIMUM_REL * e1, out
    assert abs(a1 - a2) < SAME_OPTIMUM_ATE_M, out

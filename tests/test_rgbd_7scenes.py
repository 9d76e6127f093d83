"""7-Scenes redkitchen (real frames, colour and depth from two unregistered cameras): each estimator of
configs/rgbd_7scenes_redkitchen.yaml gets its own depth input — the Open3D peer runs on the estimated
registration AND on the hand-set shift of SOURCE.md, so the comparison is against the peer's better one."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import data_root_path, require_data

from app.core.errors import ConfigError
from app.experiment import load_config
from app.rgbd.measurements import split_ground_truth
from app.rgbd.open3d_peer import Open3DOdometry, Open3DOdometryConfig
from app.rgbd.tum import DepthRegistrationConfig, load_tum_sequence, register_depth

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "rgbd_7scenes_redkitchen.yaml"
SOURCE_SHIFT = DepthRegistrationConfig(mode="shift", shift_px=(-16, 18))  # SOURCE.md, frame 0 by eye
PEER_FRAMES = 3  # a short run of the peer (legacy Open3D: ~0.3-0.8 s per frame on this machine)


@pytest.fixture(scope="module")
def redkitchen():
    require_data(data_root_path() / "7scenes_redkitchen" / "rgb.txt", "7-Scenes redkitchen (TUM layout)")
    cfg = load_config(CONFIG, [])
    frames, _gt = split_ground_truth(load_tum_sequence(cfg.dataset, data_root_path()))
    raw = load_tum_sequence(cfg.dataset.model_copy(update={"registration": None, "max_frames": PEER_FRAMES}),
                            data_root_path())
    return cfg, frames, raw


def _peers(cfg):
    return [e for e in cfg.estimators if isinstance(e, Open3DOdometryConfig)]


def test_config_runs_the_peer_on_both_registrations(redkitchen):
    cfg, *_ = redkitchen
    regs = [p.depth_registration for p in _peers(cfg)]
    assert None in regs  # the dataset's (estimated) registration
    assert SOURCE_SHIFT in regs  # and SOURCE.md's shift
    # the same peer otherwise: only the depth input differs
    dumps = [p.model_dump(exclude={"name", "depth_registration"}) for p in _peers(cfg)]
    assert all(d == dumps[0] for d in dumps)


def test_peer_depth_registration_replaces_the_dataset_registration(redkitchen):
    cfg, frames, raw = redkitchen
    peer = Open3DOdometry(Open3DOdometryConfig(depth_registration=SOURCE_SHIFT))
    stamp, rgb, depth = next(iter(peer.frames(frames)))
    assert stamp == frames.stamps_s[0] and rgb.dtype == np.uint8 and rgb.ndim == 3
    expected = register_depth(raw.read_depth(0), SOURCE_SHIFT, raw.K, raw.shape)
    np.testing.assert_array_equal(depth, expected)
    # ... which is not the dataset's depth (the estimated reprojection)
    dataset_depth = frames.read_depth(0)
    assert np.mean((depth > 0) != (dataset_depth > 0)) > 0.01
    # without the key the peer reads the dataset's depth
    _, _, d0 = next(iter(Open3DOdometry(Open3DOdometryConfig()).frames(frames)))
    np.testing.assert_array_equal(d0, dataset_depth)


def test_peer_reports_its_depth_input_on_a_short_run(redkitchen):
    cfg, _frames, raw = redkitchen
    short, _ = split_ground_truth(raw)
    res = Open3DOdometry(Open3DOdometryConfig(depth_registration=SOURCE_SHIFT)).run(short)
    assert res.poses.shape == (PEER_FRAMES, 4, 4) and np.isfinite(res.poses).all()
    assert res.extra["depth_registration"]["shift_px"] == [-16, 18]
    res0 = Open3DOdometry(Open3DOdometryConfig()).run(short)
    assert res0.extra["depth_registration"] == "dataset"


def test_peer_depth_registration_needs_a_tum_sequence():
    frames = [(0.0, np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.float32))]
    peer = Open3DOdometry(Open3DOdometryConfig(name="peer_shift", depth_registration=SOURCE_SHIFT))
    with pytest.raises(ConfigError, match="peer_shift: depth_registration needs a TUM-format sequence"):
        peer.frames((frames, np.eye(3)))


# keyframe NEES target of the pose graph (6 expected; the synthetic fr2/desk sequence's band)
NEES_BAND = (3.0, 12.0)


@pytest.fixture(scope="module")
def redkitchen_pose_graph(redkitchen):
    """The config's pg_gn_auto over frames 0-299 (no true loop among them) and the ground truth."""
    from app.core.estimator import run_estimator
    from app.rgbd.frontend.alignment import warm_up
    from app.rgbd.pipeline import make_rgbd_estimator

    cfg, frames, _ = redkitchen
    _, gt = split_ground_truth(load_tum_sequence(cfg.dataset, data_root_path()))
    est_cfg = next(e for e in cfg.estimators if e.name == "pg_gn_auto")
    est = make_rgbd_estimator(est_cfg, cfg)
    warm_up()
    return run_estimator(est, frames), est, gt


@pytest.mark.slow
def test_no_false_closure_accepted_with_the_model_error_term(redkitchen_pose_graph):
    r, est, _ = redkitchen_pose_graph
    assert est.cfg.tracking.model_error == "window"
    assert r.extra["window_disagreements"] > 0  # the term was estimated from the window's alignments
    stats = r.extra["loop_closures"]
    assert stats["found"] > 0  # candidates were tested (all false: no loop in frames 0-299)
    assert stats["accepted"] == 0


# the target for real frames: our best estimator's ATE at most this fraction of the Open3D peer's better one
# (on SOURCE.md's shift), both over frames 0-299 in the same process
PEER_ATE_RATIO_TARGET = 0.7


@pytest.mark.slow
def test_pose_graph_ate_is_within_the_target_ratio_of_the_better_peer(redkitchen, redkitchen_pose_graph):
    """Measured 1.808 cm against the peer's 2.676 cm (0.676x; docs/rgbd_direct_alignment.md, the reference-side
    depth-edge mask); 1.985 cm (0.742x) without the mask."""
    from app.core.trajectory_metrics import ate

    cfg, frames, _ = redkitchen
    r, _, gt = redkitchen_pose_graph
    peer_cfg = next(p for p in _peers(cfg) if p.depth_registration is not None)
    peer = Open3DOdometry(peer_cfg).run(frames)
    ours = ate(r.stamps_s, r.poses, gt.stamps_s, gt.T_w_c)["rmse_m"]
    theirs = ate(peer.stamps_s, peer.poses, gt.stamps_s, gt.T_w_c)["rmse_m"]
    assert ours <= PEER_ATE_RATIO_TARGET * theirs, (ours, theirs)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="measured keyframe NEES 38.0 (median 28.9) with the config's reference-side "
                   "depth-edge mask and the default pixel selection, the model-error term estimated from the "
                   "window's disagreements at sigma_t 3.16 mm (115.9, median 96.3, and a term estimated 0 without "
                   "the mask): the error of these frames is mostly common to every alignment of an image pair's "
                   "chain (docs/rgbd_covariance.md section 4)")
def test_keyframe_nees_in_target_band(redkitchen_pose_graph):
    from app.rgbd.pipeline import keyframe_nees

    r, _, gt = redkitchen_pose_graph
    nees = keyframe_nees(r, gt.stamps_s, gt.T_w_c)
    assert NEES_BAND[0] <= nees["nees_mean"] <= NEES_BAND[1]

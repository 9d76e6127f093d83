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

"""7-Scenes redkitchen keyframes chosen on frames 0-149 and confirmed on the held-out 150-299
(docs/rgbd_direct_alignment.md "7-Scenes: held-out tuning"): our estimators take keyframes by rotation
only, and the Open3D peer is not silently given the setting tuned for ours."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from app.experiment import load_config
from app.rgbd.frontend.keyframe_policy import needs_keyframe
from app.rgbd.open3d_peer import Open3DOdometryConfig
from factors.se3 import exp_se3

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "rgbd_7scenes_redkitchen.yaml"
FAR_TRANSLATION_M = 1.0  # ~half of the 300 frames' whole path (2.11 m): never reached from one keyframe
MARGIN = 0.01  # 1 % either side of the rotation threshold: clear of the float rounding of the angle


def _split(cfg):
    ours = [e for e in cfg.estimators if not isinstance(e, Open3DOdometryConfig)]
    peers = [e for e in cfg.estimators if isinstance(e, Open3DOdometryConfig)]
    return ours, peers


def test_our_estimators_share_the_tuned_keyframes_and_the_peer_keeps_the_experiments():
    cfg = load_config(CONFIG, [])
    ours, peers = _split(cfg)
    assert ours and peers
    policies = [cfg.keyframes_for(e) for e in ours]
    assert all(p == policies[0] for p in policies)  # the VO and the pose graph track alike
    assert policies[0] != cfg.keyframes
    assert all(cfg.keyframes_for(p) == cfg.keyframes for p in peers)


def test_tuned_policy_makes_keyframes_by_rotation_only():
    cfg = load_config(CONFIG, [])
    policy = cfg.keyframes_for(_split(cfg)[0][0])
    assert policy.max_translation_m > FAR_TRANSLATION_M
    translate = np.eye(4)
    translate[0, 3] = FAR_TRANSLATION_M
    assert not needs_keyframe(translate, policy)
    rot = np.radians(policy.max_rotation_deg)
    assert needs_keyframe(exp_se3(np.array([0, 0, 0, 0, (1 + MARGIN) * rot, 0])), policy)
    assert not needs_keyframe(exp_se3(np.array([0, 0, 0, 0, (1 - MARGIN) * rot, 0])), policy)

"""Keyframe direct VO on a short synthetic sequence: trajectory accuracy, keyframe policy, keyframe edges
for the pose graph, frame-to-frame mode, the Estimator (start / step / finish) and lost-tracking handling."""
import time

import numpy as np
import pytest
from _rgbd_synth import K_FR1, pose, render

from app.rgbd.frontend.keyframe_policy import KeyframePolicyConfig
from app.rgbd.frontend.alignment import DirectAlignmentConfig
from app.rgbd.frontend.pyramid import scale_intrinsics
from app.rgbd.frontend.tracker import DirectVO, TrackingConfig, track
from factors.se3 import inv_se3, log_se3

N_FRAMES = 30
K = scale_intrinsics(K_FR1)  # the fr1 camera rendered at 320x240
ALIGN = DirectAlignmentConfig(levels=4, finest_level=0, coarsest_level=2)
POLICY = KeyframePolicyConfig(max_translation_m=0.05, max_rotation_deg=3.0)
# ~1.6 cm and 0.5 deg per frame (0.5 m/s at 30 Hz), 320x240 with 8-bit noise: per-frame alignment errors
# are ~0.3 mm, so 30 frames drift a few mm; 1 cm catches a broken chain (wrong composition order or
# inverse), which is off by the path length (~0.45 m).
DRIFT_TOL_M = 0.01


def _gt(i):
    s = i / 40.0
    return pose([0.4 * s - 0.2, -0.1 * np.sin(3 * s), 0.5 * s], [0.05 * np.sin(2 * s), 0.3 * s - 0.15, 0.02 * s])


@pytest.fixture(scope="module")
def sequence():
    gts = [_gt(i) for i in range(N_FRAMES)]
    frames = []
    for i, T in enumerate(gts):
        g, z = render(T, K, 320, 240, noise_sigma=0.01, noise_seed=i)
        frames.append((i / 30.0, g, z))
    return frames, np.asarray(gts)


def _pos_err(vo_poses, gts):
    return np.array([np.linalg.norm((inv_se3(G) @ E)[:3, 3]) for G, E in zip(gts, vo_poses)])


def test_keyframe_vo_tracks_and_makes_keyframes(sequence):
    frames, gts = sequence
    vo = track(frames, K, ALIGN, POLICY, TrackingConfig(), T_w_c0=gts[0])
    assert vo.T_w_c.shape == (N_FRAMES, 4, 4) and vo.frame_success.all() and vo.lost_frames == 0
    assert _pos_err(vo.T_w_c, gts).max() < DRIFT_TOL_M
    # the policy: a keyframe every ~3-4 frames for 5 cm / 3 deg at 1.6 cm and 0.5 deg per frame
    kf = vo.keyframe_indices
    assert kf[0] == 0 and 5 <= len(kf) <= 15
    for i in range(N_FRAMES):  # every frame tracked against the latest keyframe at or before it
        ref = vo.keyframes[vo.frame_kf[i]].frame_index if vo.frame_kf[i] >= 0 else i
        assert ref <= i and (i in kf or ref == max(k for k in kf if k <= i))
    # relative poses to the keyframe stay below the thresholds, except frames that became keyframes
    for i in range(1, N_FRAMES):
        if i in kf:
            continue
        T_kf_c = inv_se3(vo.keyframes[vo.frame_kf[i]].T_w_c) @ vo.T_w_c[i]
        assert np.linalg.norm(T_kf_c[:3, 3]) <= POLICY.max_translation_m
    # edges: consecutive keyframes, measured T_to_from consistent with the keyframe poses, information PD
    assert len(vo.edges) == len(kf) - 1
    for e in vo.edges:
        assert e.success and e.to_kf == e.from_kf + 1
        T_from, T_to = vo.keyframes[e.from_kf].T_w_c, vo.keyframes[e.to_kf].T_w_c
        np.testing.assert_allclose(e.T_to_from, inv_se3(T_to) @ T_from, atol=1e-9)
        np.testing.assert_allclose(e.T_from_to, inv_se3(T_from) @ T_to, atol=1e-9)
        assert np.linalg.eigvalsh(e.information).min() > 0
        # the measurement agrees with the ground truth within a few mm
        T_true = inv_se3(gts[vo.keyframes[e.to_kf].frame_index]) @ gts[vo.keyframes[e.from_kf].frame_index]
        assert np.linalg.norm(log_se3(e.T_to_from @ inv_se3(T_true))[:3]) < 3e-3
        perm = [3, 4, 5, 0, 1, 2]
        np.testing.assert_allclose(e.information_gtsam, e.information[np.ix_(perm, perm)])


def test_frame_to_frame_mode_drifts_more(sequence):
    frames, gts = sequence
    kf = track(frames, K, ALIGN, POLICY, TrackingConfig(), T_w_c0=gts[0])
    f2f = track(frames, K, ALIGN, POLICY, TrackingConfig(mode="frame_to_frame"), T_w_c0=gts[0])
    assert f2f.keyframe_indices == list(range(N_FRAMES)) and len(f2f.edges) == N_FRAMES - 1
    e_f2f = _pos_err(f2f.T_w_c, gts)
    assert e_f2f.max() < DRIFT_TOL_M
    # chaining every frame accumulates more error than chaining every ~4th (the point of keyframes)
    assert _pos_err(kf.T_w_c, gts)[-1] < e_f2f[-1]


def test_estimator_wrapper_and_lost_tracking(sequence):
    frames, gts = sequence

    class Cfg:  # duck-typed like the RGB-D family's DirectVOEstimatorConfig
        name = "direct_vo"
        alignment = ALIGN
        keyframes = POLICY
        tracking = TrackingConfig(motion_prior="previous_pose")

    steps = []
    est = DirectVO(Cfg(), T_w_c0=gts[0])
    # a blank frame in the middle (no depth): tracking is lost there and resumes after it
    broken = list(frames[:12])
    blank = (frames[12][0], np.zeros_like(frames[12][1]), np.zeros_like(frames[12][2]))
    broken += [blank] + list(frames[13:])
    r = est.run((broken, K), on_step=lambda: steps.append(1))
    assert est.kind == "direct_vo" and r.kind == "direct_vo" and r.step_unit == "frame"
    assert len(steps) == N_FRAMES and r.poses.shape == (N_FRAMES, 4, 4) and r.step_s.shape == (N_FRAMES,)
    np.testing.assert_array_equal(r.poses[0], gts[0])
    vo = est.last_vo
    # frame 12 has nothing to track (lost: motion prior, new keyframe without a measured edge); frame 13
    # has only that empty keyframe as reference (lost again, becomes the keyframe); from 14 on it tracks
    assert vo.lost_frames == 2 and not vo.frame_success[12:14].any()
    assert vo.frame_success[:12].all() and vo.frame_success[14:].all()
    assert r.extra["lost_frames"] == 2 and r.extra["keyframes"] == len(vo.keyframes)
    bad = [e for e in vo.edges if not e.success]
    assert len(bad) == 2 and all(np.all(e.information == 0) for e in bad)
    assert np.all(np.isfinite(r.poses))
    # after the gap the trajectory is offset but its shape is right: relative poses 14 -> 29
    T_est = inv_se3(r.poses[14]) @ r.poses[-1]
    T_true = inv_se3(gts[14]) @ gts[-1]
    assert np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]) < DRIFT_TOL_M


def test_failure_against_keyframe_falls_back_to_previous_frame(sequence):
    frames, gts = sequence
    # keyframes only through failures: an alignment "fails" below 93 % overlap, which the motion reaches
    # 2-4 frames after a keyframe; the previous frame is then promoted and tracking goes on from it
    tracking = TrackingConfig(min_success_overlap_fraction=0.93, min_overlap_fraction=0.0)
    policy = KeyframePolicyConfig(max_translation_m=1.0, max_rotation_deg=90.0)
    vo = track(frames, K, ALIGN, policy, tracking, T_w_c0=gts[0])
    assert vo.tracking_failures > 0 and vo.fallback_successes == vo.tracking_failures and vo.lost_frames == 0
    assert vo.frame_success.all() and len(vo.keyframes) == 1 + vo.tracking_failures
    assert all(e.success for e in vo.edges)
    assert _pos_err(vo.T_w_c, gts).max() < DRIFT_TOL_M


class _SlowDecoding:
    """A sequence whose frames take DECODE_S each to "decode" (as an image reader would)."""

    def __init__(self, frames, K):
        self._frames, self.K = frames, K

    def frames(self, color=False):
        for f in self._frames:
            time.sleep(DECODE_S)
            yield f


DECODE_S = 0.02


def test_frame_decoding_is_read_time_not_step_time(sequence):
    """DirectVO reads frames lazily through frames(): decoding lands in read_s, outside step_s, and the
    run is the same as on decoded frames."""
    frames, gts = sequence

    class Cfg:
        name = "direct_vo"
        alignment = ALIGN
        keyframes = POLICY
        tracking = TrackingConfig()

    r = DirectVO(Cfg()).run(_SlowDecoding(frames[:8], K))
    assert r.read_s.shape == (8,) and (r.read_s >= DECODE_S).all()
    assert r.runtime_s >= r.read_s.sum() + r.step_s.sum()
    ref = DirectVO(Cfg()).run((frames[:8], K))
    np.testing.assert_array_equal(r.poses, ref.poses)


def test_tracking_is_deterministic(sequence):
    """Two runs on the same frames give bit-identical poses and keyframe edges (the pose-graph estimators
    each track for themselves and are compared as optimising the same graph)."""
    frames, gts = sequence
    a = track(frames[:12], K, ALIGN, POLICY, TrackingConfig())
    b = track(frames[:12], K, ALIGN, POLICY, TrackingConfig())
    np.testing.assert_array_equal(a.T_w_c, b.T_w_c)
    assert len(a.edges) == len(b.edges) >= 2
    for ea, eb in zip(a.edges, b.edges):
        np.testing.assert_array_equal(ea.T_to_from, eb.T_to_from)
        np.testing.assert_array_equal(ea.information, eb.information)

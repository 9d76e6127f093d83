"""Colour vignetting from the data (app/rgbd/frontend/vignetting.py): on exact renders of a textured room
(no vignetting) the estimate is ~0; with a vignetting injected into the same renders it is recovered from
the pairs' own alignments (no true pose, no true gain given to the estimator); the correction is the
identity when off, undoes an injected gain in the tracker, and maps pyramid levels consistently."""
from __future__ import annotations

import numpy as np
import pytest
from _rgbd_synth import K_FR1, pose, render
from pydantic import ValidationError

from app.rgbd.frontend.alignment import DirectAlignmentConfig, align
from app.rgbd.frontend.pyramid import build_pyramid, downscale
from app.rgbd.frontend.tracker import Tracker, TrackingConfig
from app.rgbd.frontend.vignetting import (VignettingConfig, correct_gray, correct_rgb_u8, estimate_vignetting,
                                          gain_image, max_gain_difference, pair_samples, radial_gain)
from app.rgbd.open3d_peer import Open3DOdometry, Open3DOdometryConfig

# injected gain: 0.75 at the corners (r = 1), 0.93 half-way; of the order of an uncorrected webcam lens
V_TRUE = (-0.30, 0.05)
# measured on these renders: the fit differs from the injected gain by at most 0.0006 (2 coefficients) on
# r in [0, 1] and the no-vignetting fit from 1 by 0.0009; 0.005 (half a per cent of the grey value, a
# fifth of the 8-bit noise of the renders) leaves room for other texture seeds
GAIN_TOL = 0.005
# a 1-coefficient fit of the 2-coefficient truth: measured 0.011 off; the r^4 term is needed
ONE_TERM_MIN_ERROR = 0.005
ALIGN = DirectAlignmentConfig(robust="huber")
# the corrected vignetted frames and the clean frames differ by float rounding of the division only
SAME_POSE_TOL = 1e-6
# the uncorrected vignetted pair's pose differs from the clean one by 9.3e-5 (translation, m): a gain this
# smooth biases one 6 deg pair little; 3e-5 is a third of that and 30x the rounding
BIAS_MIN = 3e-5
# pans and tilts of 5-6 deg with a few cm of translation: points move between radii
MOTIONS = (
    ((0.01, 0.0, 0.02), (0.0, 0.10, 0.0)),
    ((0.0, 0.01, 0.0), (0.08, 0.0, 0.0)),
    ((-0.02, 0.0, 0.01), (0.0, -0.10, 0.02)),
    ((0.0, -0.01, 0.02), (-0.08, 0.06, 0.0)),
)
TRUE_GAIN = VignettingConfig(mode="radial", coefficients=list(V_TRUE))


def _quantise(g: np.ndarray) -> np.ndarray:
    return (np.clip(np.rint(g * 255.0), 0, 255) / 255.0).astype(np.float32)


@pytest.fixture(scope="module")
def renders():
    """Pairs of (grey, depth) renders, 8-bit noise, 640x480."""
    out = []
    for k, (t, r) in enumerate(MOTIONS):
        T0 = pose((0.1 * k - 0.15, 0.05 * k, 0.2), (0.0, 0.3 * k - 0.45, 0.0))
        out.append([render(T, K_FR1, noise_sigma=2.0 / 255.0, noise_seed=2 * k + n)
                    for n, T in enumerate((T0, T0 @ pose(t, r)))])
    return out


def _samples(renders, vignetted: bool):
    """Pair samples at level 1, each pair's pose from its own direct alignment (from the identity)."""
    gain = gain_image((480, 640), K_FR1, 0, TRUE_GAIN)
    S = []
    for pair in renders:
        ims = [(_quantise(g * gain) if vignetted else g, d) for g, d in pair]
        res = align(build_pyramid(*ims[0], K_FR1, 5), build_pyramid(*ims[1], K_FR1, 5), ALIGN)
        assert res.success
        (ga, da, K1), (gb, db, _) = (downscale(g, d, K_FR1) for g, d in ims)
        S.append(pair_samples(ga, da, gb, db, K1, res.T_t_r, level=1))
    return S


def test_render_without_vignetting_gives_no_gain(renders):
    est = estimate_vignetting(_samples(renders, False), K_FR1, (480, 640), n_coefficients=2)
    assert est.samples > 5000
    assert max_gain_difference(est.coefficients, [0.0]) < GAIN_TOL, est.coefficients


def test_injected_vignetting_is_recovered(renders):
    S = _samples(renders, True)
    est = estimate_vignetting(S, K_FR1, (480, 640), n_coefficients=2)
    assert max_gain_difference(est.coefficients, V_TRUE) < GAIN_TOL, est.coefficients
    assert est.rms_log_residual < est.rms_log_residual_initial
    cfg = est.config(K_FR1)  # ready for tracking.vignetting: centre = the principal point (not fitted)
    assert cfg.mode == "radial" and cfg.center_offset_px == (0.0, 0.0)
    assert cfg.coefficients == list(est.coefficients)
    one = estimate_vignetting(S, K_FR1, (480, 640), n_coefficients=1)
    assert max_gain_difference(one.coefficients, V_TRUE) > ONE_TERM_MIN_ERROR


def test_gain_at_a_level_is_the_mean_of_the_full_resolution_gain():
    cfg = VignettingConfig(mode="radial", coefficients=[-0.3, 0.05, 0.01], center_offset_px=(11.4, -25.3))
    g0 = gain_image((480, 640), K_FR1, 0, cfg)
    g1 = gain_image((240, 320), K_FR1, 1, cfg)
    means = g0.reshape(240, 2, 320, 2).mean(axis=(1, 3))
    # the gain is smooth: a 2x2 mean differs from the centre value by the curvature only (< 1e-5 here)
    np.testing.assert_allclose(g1, means, atol=1e-5)
    assert g0[230, 330] == pytest.approx(1.0, abs=1e-4)  # the centre: K_FR1's (318.6, 255.3) + the offset
    assert g0[0, 0] < 0.8


def test_off_is_the_identity_and_radial_divides():
    assert np.all(gain_image((48, 64), K_FR1, 0, VignettingConfig()) == 1.0)
    gray = np.random.default_rng(0).uniform(0.1, 0.9, (48, 64)).astype(np.float32)
    gain = gain_image((48, 64), K_FR1, 3, TRUE_GAIN)
    np.testing.assert_allclose(correct_gray(gray * gain, gain), gray, rtol=1e-6)
    rgb = np.full((48, 64, 3), 200, np.uint8)
    out = correct_rgb_u8(rgb, np.full((48, 64), 0.8, np.float32))
    assert np.all(out == 250)
    assert np.all(correct_rgb_u8(rgb, np.full((48, 64), 0.5, np.float32)) == 255)  # clipped


def test_config_rejects_a_gain_that_vanishes_and_too_many_terms():
    with pytest.raises(ValidationError, match="falls to"):
        VignettingConfig(mode="radial", coefficients=[-1.0])
    with pytest.raises(ValidationError, match="1 to 3 values"):
        VignettingConfig(mode="radial", coefficients=[0.0, 0.0, 0.0, 0.1])
    assert radial_gain(np.array([1.0]), [-0.3, 0.05])[0] == pytest.approx(0.75)


def test_tracker_correction_undoes_an_injected_gain(renders):
    """Vignetted frames with the correction on track like the clean frames with it off (float images,
    no quantisation, so only float rounding differs); without the correction they track differently."""
    gain = gain_image((480, 640), K_FR1, 0, TRUE_GAIN)
    frames = [renders[1][0], renders[1][1]]
    on = TrackingConfig(vignetting=TRUE_GAIN)

    def last_pose(tracking, vignetted):
        tr = Tracker(K_FR1, ALIGN, tracking=tracking)
        for k, (g, d) in enumerate(frames):
            tr.step(0.1 * k, g * gain if vignetted else g, d)
        return tr.result().T_w_c[-1]

    clean = last_pose(TrackingConfig(), False)
    np.testing.assert_allclose(last_pose(on, True), clean, atol=SAME_POSE_TOL)
    assert np.abs(last_pose(TrackingConfig(), True) - clean).max() > BIAS_MIN


def test_tracker_applies_the_gain_at_the_decoded_level():
    cfg = VignettingConfig(mode="radial", coefficients=[-0.2])
    tr = Tracker(K_FR1, tracking=TrackingConfig(vignetting=cfg))
    gray = np.full((240, 320), 0.5, np.float32)
    np.testing.assert_allclose(tr._gray(gray, 1), 0.5 / gain_image((240, 320), K_FR1, 1, cfg), rtol=1e-6)
    assert np.array_equal(Tracker(K_FR1)._gray(gray, 1), gray)  # off: the image as given


def test_open3d_peer_gets_the_corrected_colour():
    cfg = VignettingConfig(mode="radial", coefficients=[-0.3])
    peer = Open3DOdometry(Open3DOdometryConfig(vignetting=cfg))
    peer._K, peer._gain = K_FR1, None
    rgb = np.full((480, 640, 3), 150, np.uint8)
    out = peer._corrected(rgb)
    expect = np.clip(np.rint(150.0 / gain_image((480, 640), K_FR1, 0, cfg)), 0, 255)
    np.testing.assert_array_equal(out[..., 1], expect)
    off = Open3DOdometry(Open3DOdometryConfig())
    off._K, off._gain = K_FR1, None
    assert np.array_equal(off._corrected(rgb), rgb)


# 7-Scenes redkitchen (real frames): measured 1-term fit from pairs 5 frames apart of frames 0-149, poses of
# the config's own first tracking pass: v1 = -0.0144 (V = 0.986 at the corners); 0.03 bounds "little
# vignetting" with room for the first pass's pose error (gap 20 gives -0.028)
REDKITCHEN_MAX_CORNER_LOSS = 0.03
REDKITCHEN_GAP = 5
# the fit removes 0.1 % of the robust RMS of the log ratios (0.03907 -> 0.03903): under 1 %
REDKITCHEN_MAX_EXPLAINED = 0.01


def test_redkitchen_colour_camera_has_little_vignetting():
    from pathlib import Path

    from conftest import data_root_path, require_data

    from app.experiment import load_config
    from app.rgbd.frontend.pyramid import level_intrinsics
    from app.rgbd.tum import load_tum_sequence
    from factors.se3 import inv_se3

    require_data(data_root_path() / "7scenes_redkitchen" / "rgb.txt", "7-Scenes redkitchen (TUM layout)")
    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "rgbd_7scenes_redkitchen.yaml", [])
    est_cfg = cfg.estimators[0]
    assert est_cfg.tracking.vignetting.mode == "off"  # measured not to help (docs/rgbd_direct_alignment.md)
    seq = load_tum_sequence(cfg.dataset, data_root_path())
    frames = [seq.read_frame_at_level(i, 1) for i in range(150)]
    tr = Tracker(seq.K, est_cfg.alignment, est_cfg.keyframes, est_cfg.tracking)
    for stamp, g, d in frames:
        tr.step(stamp, g, d, 1)
    T = tr.result().T_w_c
    K1 = level_intrinsics(seq.K, 1)
    S = [pair_samples(frames[a][1], frames[a][2], frames[a + REDKITCHEN_GAP][1], frames[a + REDKITCHEN_GAP][2], K1,
                      inv_se3(T[a + REDKITCHEN_GAP]) @ T[a], level=1) for a in range(0, 150 - REDKITCHEN_GAP, 5)]
    est = estimate_vignetting(S, seq.K, seq.shape, n_coefficients=1)
    corner = float(radial_gain(np.array([1.0]), est.coefficients)[0])
    assert 1.0 - REDKITCHEN_MAX_CORNER_LOSS < corner <= 1.0, est.coefficients
    assert est.rms_log_residual > (1.0 - REDKITCHEN_MAX_EXPLAINED) * est.rms_log_residual_initial


class _Frames:
    """Random-access frames (grey, depth) for the pose graph's loop-closure reads."""

    def __init__(self, frames, K):
        self.frames, self.K = frames, K

    def read_frame(self, i):
        g, d = self.frames[i]
        return 0.1 * i, g, d


class _Keyframe:
    def __init__(self, frame_index: int) -> None:
        self.frame_index = frame_index


def test_loop_closure_reads_are_corrected_like_the_tracker(renders):
    """With tracking.vignetting on, the pose graph's closure alignment of vignetted keyframes equals the
    alignment of the clean keyframes with it off; without the correction the closure sees the gain."""
    from app.rgbd.slam_estimator import PoseGraphGNConfig, PoseGraphSLAM

    gain = gain_image((480, 640), K_FR1, 0, TRUE_GAIN)
    clean = list(renders[1])
    vignetted = [(g * gain, d) for g, d in clean]

    def closure(frames, vignetting):
        cfg = PoseGraphGNConfig(name="pg", alignment={"robust": "huber"}, tracking={"vignetting": vignetting},
                                loop_closure={"mode": "manual", "manual_pairs": [[0, -1]]})
        est = PoseGraphSLAM(cfg, K_FR1)
        est.start(_Frames(frames, K_FR1))
        res = est._align_fn(_Keyframe(0), _Keyframe(1), np.eye(4))
        assert res.success
        return res.T_t_r

    expected = closure(clean, VignettingConfig())
    np.testing.assert_allclose(closure(vignetted, TRUE_GAIN), expected, atol=SAME_POSE_TOL)
    assert np.abs(closure(vignetted, VignettingConfig()) - expected).max() > BIAS_MIN

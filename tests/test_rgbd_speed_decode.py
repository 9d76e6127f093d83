"""Decoding at the finest aligned level (app/rgbd/tum.py read_frame_at_level, pyramid first_level,
Tracker.step(level=...)) gives what decoding full size and downsampling gives, within named tolerances."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from _rgbd_synth import K_FR1, pose, render

from app.core.errors import DataError
from app.rgbd.frontend.alignment import DirectAlignmentConfig, align
from app.rgbd.frontend.pyramid import _downscale_kernel, _downscale_serial, build_pyramid, level_intrinsics
from app.rgbd.frontend.tracker import Tracker
from app.rgbd.measurements import split_ground_truth
from app.rgbd.tum import TumDatasetConfig, load_tum_sequence, read_gray_reduced_jpeg
from factors.se3 import inv_se3

# libjpeg's half-size decoding (scaled IDCT) vs the 2x2 means of the full-size decode, in grey levels of
# 255: measured 0.26 mean / 6.2 max on 40 7-Scenes frames, 0.26 / 1.0 on the synthetic JPEGs below; the
# bounds leave a 2.5-4x margin over the real frames
REDUCED_JPEG_MEAN_ABS_TOL = 1.0 / 255.0
REDUCED_JPEG_MAX_ABS_TOL = 16.0 / 255.0
# tracking on frames decoded at level 1 vs decoded full size: the grey images differ by the JPEG tolerance
# above; measured here: poses 0.02 mm / 0.0003 deg apart, end-point error 0.03 mm (level 1) vs 0.04 mm (full)
LEVEL_INPUT_POSE_TOL_M = 1e-3
N_FRAMES = 4
W, H = 640, 480


def _write_sequence(root: Path, ext: str) -> Path:
    """A TUM-layout folder of synthetic frames moving 1 cm / 0.3 deg per frame, colour as ``ext``."""
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    rgb_lines, depth_lines = ["# rgb"], ["# depth"]
    for k in range(N_FRAMES):
        gray, depth = render(pose([0.01 * k, 0.0, 0.0], [0.0, np.deg2rad(0.3) * k, 0.0]), K_FR1, W, H,
                             noise_sigma=0.01, noise_seed=k)
        g8 = np.round(gray * 255).astype(np.uint8)
        cv2.imwrite(str(root / "rgb" / f"{k}{ext}"), np.repeat(g8[:, :, None], 3, axis=2),
                    [cv2.IMWRITE_JPEG_QUALITY, 95] if ext == ".jpg" else [])
        cv2.imwrite(str(root / "depth" / f"{k}.png"), np.round(depth * 5000).astype(np.uint16))
        rgb_lines.append(f"{0.1 * k:.6f} rgb/{k}{ext}")
        depth_lines.append(f"{0.1 * k + 0.001:.6f} depth/{k}.png")
    (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    return root


def _load(root: Path):
    cfg = TumDatasetConfig(path=str(root), camera="custom", fx=K_FR1[0, 0], fy=K_FR1[1, 1], cx=K_FR1[0, 2],
                           cy=K_FR1[1, 2], groundtruth=None)
    return load_tum_sequence(cfg, root.parent)


@pytest.fixture(scope="module")
def jpeg_seq(tmp_path_factory):
    return _load(_write_sequence(tmp_path_factory.mktemp("jpg") / "seq", ".jpg"))


@pytest.fixture(scope="module")
def png_seq(tmp_path_factory):
    return _load(_write_sequence(tmp_path_factory.mktemp("png") / "seq", ".png"))


def test_reduced_jpeg_matches_the_pyramid_level_within_tolerance(jpeg_seq):
    for i in range(N_FRAMES):
        _, gray0, depth0 = jpeg_seq.read_frame(i)
        full = build_pyramid(gray0, depth0, jpeg_seq.K, 3)
        _, gray1, depth1 = jpeg_seq.read_frame_at_level(i, 1)
        assert gray1.shape == full[1].gray.shape == (H // 2, W // 2)
        diff = np.abs(gray1 - full[1].gray)
        assert diff.mean() < REDUCED_JPEG_MEAN_ABS_TOL and diff.max() < REDUCED_JPEG_MAX_ABS_TOL, (diff.mean(), diff.max())
        np.testing.assert_array_equal(depth1, full[1].depth)  # depth: decoded full size, halved the same way
        _, gray2, depth2 = jpeg_seq.read_frame_at_level(i, 2)
        assert np.abs(gray2 - full[2].gray).mean() < REDUCED_JPEG_MEAN_ABS_TOL
        np.testing.assert_array_equal(depth2, full[2].depth)


def test_png_colour_at_a_level_is_the_pyramid_level_exactly(png_seq):
    _, gray0, depth0 = png_seq.read_frame(1)
    full = build_pyramid(gray0, depth0, png_seq.K, 3)
    _, gray1, depth1 = png_seq.read_frame_at_level(1, 1)
    np.testing.assert_array_equal(gray1, full[1].gray)
    np.testing.assert_array_equal(depth1, full[1].depth)


def test_reduced_jpeg_of_the_wrong_size_is_a_data_error(jpeg_seq):
    with pytest.raises(DataError, match="expected 8-bit 400x300"):
        read_gray_reduced_jpeg(jpeg_seq.rgb_paths[0], 1, (600, 800))


def test_serial_and_parallel_downscale_agree():
    rng = np.random.default_rng(3)
    g = rng.random((61, 80), dtype=np.float32)
    d = np.where(rng.random((61, 80)) < 0.3, 0.0, rng.uniform(0.5, 4.0, (61, 80))).astype(np.float32)
    for a, b in zip(_downscale_kernel(g, d), _downscale_serial(g, d)):
        np.testing.assert_array_equal(a, b)


def test_pyramid_from_level_one_equals_the_full_pyramid_there():
    gray, depth = render(pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]), K_FR1, 320, 240)
    full = build_pyramid(gray, depth, K_FR1, 4)
    part = build_pyramid(full[1].gray, full[1].depth, K_FR1, 4, first_level=1)
    assert part[0] is None and len(part) == 4
    for lvl in (1, 2, 3):
        assert part[lvl].level == lvl
        np.testing.assert_array_equal(part[lvl].gray, full[lvl].gray)
        np.testing.assert_array_equal(part[lvl].depth, full[lvl].depth)
        np.testing.assert_allclose(part[lvl].K, full[lvl].K, rtol=0, atol=1e-12)
    np.testing.assert_allclose(level_intrinsics(K_FR1, 2), full[2].K, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="starts at level 1, above finest_level 0"):
        align(part, part, DirectAlignmentConfig(levels=4, finest_level=0, coarsest_level=3))


def test_tracker_on_level_one_input_equals_tracker_on_full_input(jpeg_seq):
    acfg = DirectAlignmentConfig(levels=4, finest_level=1, coarsest_level=3)
    poses = {}
    for level in (0, 1):
        tr = Tracker(jpeg_seq.K, acfg)
        for i in range(N_FRAMES):
            tr.step(*(jpeg_seq.read_frame(i) if level == 0 else jpeg_seq.read_frame_at_level(i, 1)), level=level)
        poses[level] = tr.result().T_w_c
    for T0, T1 in zip(poses[0], poses[1]):
        assert np.linalg.norm((inv_se3(T0) @ T1)[:3, 3]) < LEVEL_INPUT_POSE_TOL_M
    # and they track: 1 cm per frame along x
    assert abs(poses[1][-1][0, 3] - 0.01 * (N_FRAMES - 1)) < 5 * LEVEL_INPUT_POSE_TOL_M
    with pytest.raises(ValueError, match="coarser than finest_level"):
        Tracker(jpeg_seq.K, acfg).step(*jpeg_seq.read_frame_at_level(0, 2), level=2)


def test_prefetched_level_frames_arrive_in_order(jpeg_seq):
    frames, _ = split_ground_truth(jpeg_seq)
    got = list(frames.frames(level=1))
    assert [s for s, _, _ in got] == pytest.approx([0.1 * k for k in range(N_FRAMES)])
    for i, (_, g, d) in enumerate(got):
        _, g_ref, d_ref = jpeg_seq.read_frame_at_level(i, 1)
        np.testing.assert_array_equal(g, g_ref)
        np.testing.assert_array_equal(d, d_ref)


class _Keyframe:
    """What the closure aligner reads of a keyframe."""

    def __init__(self, frame_index: int) -> None:
        self.frame_index = frame_index


class _CountingSequence:
    """The sequence with its two random-access reads counted (level of every read)."""

    def __init__(self, seq) -> None:
        self._seq, self.levels_read = seq, []

    def __getattr__(self, name):
        return getattr(self._seq, name)

    def read_frame(self, i):
        self.levels_read.append(0)
        return self._seq.read_frame(i)

    def read_frame_at_level(self, i, level):
        self.levels_read.append(level)
        return self._seq.read_frame_at_level(i, level)


def test_closure_aligner_on_level_one_frames_equals_it_on_full_size_frames(png_seq):
    from app.rgbd.backend.keyframe_slam import make_sequence_aligner

    cfg = DirectAlignmentConfig(finest_level=1, coarsest_level=3)
    full = make_sequence_aligner(png_seq.read_frame, png_seq.K, cfg)
    at_level = make_sequence_aligner(lambda i: png_seq.read_frame_at_level(i, 1), png_seq.K, cfg, first_level=1)
    a = full(_Keyframe(0), _Keyframe(2), np.eye(4))
    b = at_level(_Keyframe(0), _Keyframe(2), np.eye(4))
    assert a.success and b.success
    # PNG: level 1 read = the pyramid's level 1 exactly (test above), so the same alignment to the last bit
    np.testing.assert_array_equal(a.T_t_r, b.T_t_r)
    assert np.linalg.norm(a.T_t_r[:3, 3]) > 0.015  # two frames apart: 2 cm, not the identity
    with pytest.raises(ValueError, match="finest_level"):
        make_sequence_aligner(png_seq.read_frame, png_seq.K, cfg, first_level=2)


@pytest.mark.parametrize("decode_at_finest_level, level", [(True, 1), (False, 0)])
def test_loop_closure_reads_keyframes_at_the_level_the_tracker_decodes(png_seq, decode_at_finest_level, level):
    from app.rgbd.slam_estimator import PoseGraphGNConfig, PoseGraphSLAM

    cfg = PoseGraphGNConfig(name="pg", alignment={"finest_level": 1, "coarsest_level": 3},
                            tracking={"decode_at_finest_level": decode_at_finest_level},
                            loop_closure={"mode": "manual", "manual_pairs": [[0, -1]]})
    est = PoseGraphSLAM(cfg, png_seq.K)
    seq = _CountingSequence(png_seq)
    est.start(seq)
    assert est._align_fn(_Keyframe(0), _Keyframe(3), np.eye(4)).success
    assert seq.levels_read == [level, level]

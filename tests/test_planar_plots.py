"""Planar plots: covariance ellipses, NEES band, frame selection, and a tiny rendered video."""
from __future__ import annotations

import math
import pathlib

import imageio.v2 as imageio
import numpy as np
import pytest

from app.planar.config import PlanarNoiseConfig, PlanarSimDatasetConfig
from app.planar.data import simulate_planar
from app.core.estimator import EstimatorResult
from app.planar.plots import (
    NSIGMA_95_2D,
    ellipse_points,
    nees_band,
    plot_nees,
    plot_planar_errors,
    plot_planar_overlay,
    render_planar_video,
    video_frame_indices,
)

# Ellipse points are computed in closed form: only floating-point rounding separates them from the
# analytic ellipse.
ELLIPSE_ATOL = 1e-12
# A 400-gon inscribed in an ellipse has area pi*a*b*sin(2pi/n)*n/(2pi) ~ pi*a*b*(1 - 4e-5).
POLYGON_AREA_RTOL = 1e-4
# Published chi-square quantiles (4 significant figures in the tables).
TABLE_RTOL = 5e-4


def test_ellipse_points_analytic_rotated_case() -> None:
    # semi-axes 2 (along 30 deg) and 1: cov = R diag(4, 1) R^T
    ang = math.radians(30.0)
    r = np.array([[math.cos(ang), -math.sin(ang)], [math.sin(ang), math.cos(ang)]])
    cov = r @ np.diag([4.0, 1.0]) @ r.T
    mean = np.array([3.0, -1.0])
    nsigma = 2.0
    pts = ellipse_points(mean, cov, nsigma, num=400)
    assert pts.shape == (400, 2)
    np.testing.assert_allclose(pts[0], pts[-1], atol=ELLIPSE_ATOL)
    d = pts - mean
    maha = np.einsum("ij,jk,ik->i", d, np.linalg.inv(cov), d)
    np.testing.assert_allclose(maha, nsigma**2, rtol=0, atol=ELLIPSE_ATOL * 100)
    # the farthest point lies along the major axis at distance nsigma * 2
    far = d[np.argmax(np.linalg.norm(d, axis=1))]
    np.testing.assert_allclose(np.linalg.norm(far), nsigma * 2.0, rtol=1e-4)
    major = np.array([math.cos(ang), math.sin(ang)])
    assert abs(far[0] * major[1] - far[1] * major[0]) / np.linalg.norm(far) < 0.02  # parallel (either sign)
    # shoelace area of the polygon vs pi a b
    x, y = pts[:-1, 0], pts[:-1, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    np.testing.assert_allclose(area, math.pi * (nsigma * 2.0) * (nsigma * 1.0), rtol=POLYGON_AREA_RTOL)


def test_ellipse_points_degenerate_and_invalid() -> None:
    # num=5 samples the angles 0, pi/2, pi, 3pi/2, 2pi: both axis ends are hit exactly
    pts = ellipse_points([0.0, 0.0], np.diag([1.0, 0.0]), 3.0, num=5)
    np.testing.assert_allclose(pts[:, 1], 0.0, atol=ELLIPSE_ATOL)
    np.testing.assert_allclose(np.sort(pts[:, 0]), [-3.0, 0.0, 0.0, 0.0, 3.0], atol=ELLIPSE_ATOL)
    with pytest.raises(ValueError, match="symmetric"):
        ellipse_points([0, 0], [[1.0, 0.5], [0.0, 1.0]], 1.0)
    with pytest.raises(ValueError, match="positive semi-definite"):
        ellipse_points([0, 0], np.diag([1.0, -1.0]), 1.0)


def test_nsigma_95_and_nees_band_against_tables() -> None:
    # chi2(2) 95 % quantile is 5.991 -> radius 2.448
    assert math.isclose(NSIGMA_95_2D, math.sqrt(5.991), rel_tol=TABLE_RTOL)
    # chi2(3): 2.5 % = 0.2158, 97.5 % = 9.348
    lo, hi = nees_band(3, 1)
    assert math.isclose(lo, 0.2158, rel_tol=TABLE_RTOL) and math.isclose(hi, 9.348, rel_tol=TABLE_RTOL)
    # 50 runs of dof 3: chi2(150) 2.5 % = 117.98, 97.5 % = 185.80 (divided by 50)
    lo, hi = nees_band(3, 50)
    assert math.isclose(lo, 117.98 / 50, rel_tol=TABLE_RTOL) and math.isclose(hi, 185.80 / 50, rel_tol=TABLE_RTOL)


def test_video_frame_indices() -> None:
    np.testing.assert_array_equal(video_frame_indices(11, 3, None), [0, 3, 6, 9, 10])
    np.testing.assert_array_equal(video_frame_indices(10, 3, None), [0, 3, 6, 9])
    capped = video_frame_indices(1000, 1, 5)
    np.testing.assert_array_equal(capped, [0, 250, 500, 749, 999])


def _tiny_result(pair) -> EstimatorResult:
    seq, truth = pair
    n = seq.num_steps + 1
    rng = np.random.default_rng(0)
    poses = truth.poses + rng.normal(0.0, 0.05, truth.poses.shape)
    covs = np.array([np.diag([0.01 + 0.002 * k, 0.02, 0.001]) for k in range(n)])
    lms = {i: p + 0.1 for i, p in truth.landmarks.items()}
    lcov = {i: np.array([[0.04, 0.01], [0.01, 0.02]]) for i in truth.landmarks}
    return EstimatorResult(name="fake", kind="ekf", stamps_s=seq.stamps_s, poses=poses,
                           step_s=np.zeros(n - 1), runtime_s=0.0, pose_covs=covs,
                           landmarks=lms, landmark_covs=lcov)


@pytest.fixture(scope="module")
def tiny_seq():
    cfg = PlanarSimDatasetConfig(num_steps=12, num_landmarks=8, world_size_m=10.0)
    return simulate_planar(cfg, PlanarNoiseConfig(), 1)


def test_render_video_frame_count(tiny_seq, tmp_path: pathlib.Path) -> None:
    res = _tiny_result(tiny_seq)
    mp4 = tmp_path / "video.mp4"
    frames = render_planar_video(*tiny_seq, res, tmp_path / "frames", mp4, stride=2, max_frames=None, fps=5)
    expected = len(video_frame_indices(13, 2, None))  # poses 0,2,...,12 -> 7
    assert expected == 7
    assert len(frames) == expected
    assert sorted(p.name for p in (tmp_path / "frames").glob("*.png")) == [p.name for p in frames]
    reader = imageio.get_reader(mp4)
    try:
        assert reader.count_frames() == expected
        first = reader.get_data(0)
    finally:
        reader.close()
    png = imageio.imread(frames[0])
    assert first.shape[:2] == png.shape[:2] == (640, 640)  # 6.4 in at 100 dpi, no resize by ffmpeg
    # the frames show the run progressing: the last frame differs from the first
    assert not np.array_equal(imageio.imread(frames[-1]), png)


def test_render_video_with_per_step_history_and_cap(tiny_seq, tmp_path: pathlib.Path) -> None:
    res = _tiny_result(tiny_seq)
    history = []
    seen: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    history.append(dict(seen))
    for step in tiny_seq[0].steps:
        for i in step.landmark_ids:
            seen[int(i)] = (res.landmarks[int(i)], res.landmark_covs[int(i)])
        history.append(dict(seen))
    mp4 = tmp_path / "v.mp4"
    frames = render_planar_video(*tiny_seq, res, tmp_path / "f", mp4, stride=1, max_frames=4, fps=5,
                                 per_step_landmarks=history)
    assert len(frames) == 4
    with pytest.raises(ValueError, match="per_step_landmarks"):
        render_planar_video(*tiny_seq, res, tmp_path / "g", tmp_path / "w.mp4", 1, None, 5,
                            per_step_landmarks=history[:-1])


def _pixels(path: pathlib.Path) -> np.ndarray:
    return np.asarray(imageio.imread(path))


def test_static_plots_draw_what_they_are_given(tiny_seq, tmp_path: pathlib.Path) -> None:
    seq, truth = tiny_seq
    res = _tiny_result(tiny_seq)
    with_truth = _pixels(plot_planar_overlay(seq, truth, [res], tmp_path / "overlay.png"))
    without = _pixels(plot_planar_overlay(seq, None, [res], tmp_path / "overlay_no_truth.png"))
    assert with_truth.shape[:2] == (840, 900)  # 7.5 x 7.0 in at 120 dpi
    assert not np.array_equal(with_truth, without)  # the ground truth is drawn
    errors = _pixels(plot_planar_errors(seq, truth, [res], tmp_path / "errors.png"))
    worse = _tiny_result(tiny_seq)
    worse.poses = worse.poses + 0.5
    assert errors.shape[:2] == (720, 960)
    assert not np.array_equal(errors, _pixels(plot_planar_errors(seq, truth, [worse], tmp_path / "worse.png")))
    assert plot_planar_errors(seq, None, [res], tmp_path / "none.png") is None
    assert not (tmp_path / "none.png").exists()  # no truth: nothing written


def test_nees_plot_averages_runs_ignoring_nan(tmp_path: pathlib.Path) -> None:
    """(runs, steps) input is averaged over runs (NaN skipped): the same figure as its average given
    directly; a different curve gives a different figure."""
    nees = np.random.default_rng(2).chisquare(3, size=(5, 12))
    nees[1, 4] = np.nan
    per_run = _pixels(plot_nees(nees, 3, 5, tmp_path / "nees.png"))
    averaged = _pixels(plot_nees(np.nanmean(nees, axis=0), 3, 5, tmp_path / "nees1.png"))
    np.testing.assert_array_equal(per_run, averaged)
    assert not np.array_equal(per_run, _pixels(plot_nees(nees.mean(axis=0) * 3, 3, 5, tmp_path / "nees3.png")))
    with pytest.raises(ValueError, match="runs"):
        plot_nees(nees, 3, 4, tmp_path / "bad.png")

"""Planar SLAM figures: trajectory/map overlay, error curves, NEES with its chi-square band, and the
per-step state-estimate video (PNG frames + MP4 through imageio-ffmpeg's bundled ffmpeg binary).

Figures are built with :class:`matplotlib.figure.Figure` on an Agg canvas: no pyplot, no global state.
Covariance ellipses are drawn at the 95 % confidence level of a 2-D Gaussian
(``sqrt(chi2.ppf(0.95, 2))`` = 2.45 sigma; a "2 sigma" ellipse would hold only 86.5 %).
"""
from __future__ import annotations

import math
import os
import pathlib
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future, ThreadPoolExecutor

import imageio.v2 as imageio
import numpy as np
from matplotlib.figure import Figure
from scipy.stats import chi2

from app.core.figures import new_figure
from app.planar.sequence import PlanarGroundTruth, PlanarSequence
from app.core.estimator import EstimatorResult
from app.core.consistency import nees_band
from factors.planar import wrap_angle

PathLike = str | os.PathLike[str]

# Mahalanobis radius of the 95 % region of a 2-D Gaussian.
NSIGMA_95_2D = float(math.sqrt(chi2.ppf(0.95, 2)))
# Vertices per ellipse polygon (visual smoothness vs. drawing cost).
_ELLIPSE_POINTS = 48
# Video frame size: 640x640 px (a multiple of ffmpeg's 16-px macro block: no resize).
_VIDEO_FIGSIZE_IN = (6.4, 6.4)
_VIDEO_DPI = 100
# PNG compression for video frames: level 1 is several times faster than the default 6.
_PNG_COMPRESS_LEVEL = 1
# PNG frames are encoded on worker threads (zlib releases the GIL) while the next frame is drawn;
# at most this many frames wait in memory.
_PNG_QUEUE = 4
_PNG_WORKERS = 2
_STATIC_DPI = 120
# Relative margin around the plotted data.
_MARGIN_FRAC = 0.05

# Per-step landmark history for the video: element k holds {landmark id: (mean (2,), cov (2, 2) or None)}
# for pose index k (the estimate after step k).
LandmarkHistory = Sequence[Mapping[int, tuple[np.ndarray, np.ndarray | None]]]


# ------------------------------------------------------- ellipses, frame selection, plot bounds
def ellipse_points(mean: np.ndarray, cov: np.ndarray, nsigma: float, num: int = _ELLIPSE_POINTS) -> np.ndarray:
    """(num, 2) points of the ellipse ``{p : (p - mean)^T cov^-1 (p - mean) = nsigma^2}``.

    The polygon is closed (first point repeated last). A singular (PSD) ``cov`` gives a degenerate
    ellipse (a segment or a point). Raises ValueError for a non-symmetric, indefinite or non-finite cov.
    """
    m = np.asarray(mean, dtype=float).reshape(2)
    c = np.asarray(cov, dtype=float)
    if c.shape != (2, 2) or not np.all(np.isfinite(c)):
        raise ValueError(f"cov must be a finite 2x2 matrix, got {c!r}")
    scale = max(1.0, float(np.max(np.abs(c))))
    if abs(c[0, 1] - c[1, 0]) > 1e-9 * scale:
        raise ValueError(f"cov must be symmetric, got {c!r}")
    vals, vecs = np.linalg.eigh(0.5 * (c + c.T))
    if vals[0] < -1e-12 * scale:
        raise ValueError(f"cov must be positive semi-definite, eigenvalues {vals}")
    axes = vecs * (nsigma * np.sqrt(np.clip(vals, 0.0, None)))  # columns: semi-axis vectors
    t = np.linspace(0.0, 2.0 * np.pi, num)
    return m + np.column_stack([np.cos(t), np.sin(t)]) @ axes.T


def _joined_ellipses(items: Sequence[tuple[np.ndarray, np.ndarray]], nsigma: float) -> np.ndarray:
    """Many ellipses as one (K, 2) polyline separated by NaN rows (one artist, fast to draw)."""
    if not items:
        return np.empty((0, 2))
    sep = np.full((1, 2), np.nan)
    parts: list[np.ndarray] = []
    for mean, cov in items:
        parts.append(ellipse_points(mean, cov, nsigma))
        parts.append(sep)
    return np.vstack(parts)


def video_frame_indices(num_poses: int, stride: int, max_frames: int | None) -> np.ndarray:
    """Pose indices rendered as video frames: every ``stride``-th pose and always the last one; if
    that exceeds ``max_frames``, ``max_frames`` indices evenly spread over the whole run (first and
    last included), so a long run is shown end to end."""
    if num_poses < 1 or stride < 1 or (max_frames is not None and max_frames < 1):
        raise ValueError(f"need num_poses, stride, max_frames >= 1; got {num_poses}, {stride}, {max_frames}")
    idx = np.arange(0, num_poses, stride)
    if idx[-1] != num_poses - 1:
        idx = np.append(idx, num_poses - 1)
    if max_frames is not None and idx.size > max_frames:
        if max_frames == 1:
            return np.array([num_poses - 1])
        idx = np.unique(np.round(np.linspace(0, num_poses - 1, max_frames)).astype(int))
    return idx


def _save(fig: Figure, path: PathLike) -> pathlib.Path:
    p = pathlib.Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p)
    return p


def _bounds(point_sets: Sequence[np.ndarray]) -> tuple[float, float, float, float]:
    pts = [np.asarray(p, dtype=float).reshape(-1, 2) for p in point_sets if np.size(p)]
    allp = np.vstack(pts) if pts else np.zeros((1, 2))
    allp = allp[np.all(np.isfinite(allp), axis=1)]
    if allp.size == 0:
        allp = np.zeros((1, 2))
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = max(_MARGIN_FRAC * float(np.max(hi - lo)), 1.0)
    return lo[0] - pad, hi[0] + pad, lo[1] - pad, hi[1] + pad


def _landmark_array(lms: Mapping[int, np.ndarray]) -> np.ndarray:
    if not lms:
        return np.empty((0, 2))
    return np.vstack([np.asarray(lms[i], dtype=float).reshape(2) for i in sorted(lms)])


# ------------------------------------------------------------------------------------ static figures
def plot_planar_overlay(
    sequence: PlanarSequence, truth: PlanarGroundTruth | None, results: Sequence[EstimatorResult],
    path: PathLike
) -> pathlib.Path:
    """Trajectories of every estimator (+ ground truth), estimated landmarks with 95 % ellipses (+ true
    landmarks), equal aspect, metres."""
    truth = truth or PlanarGroundTruth()
    fig = new_figure((7.5, 7.0), _STATIC_DPI)
    ax = fig.add_subplot(1, 1, 1)
    if truth.poses is not None:
        ax.plot(truth.poses[:, 0], truth.poses[:, 1], color="k", lw=1.4, ls="--",
                label="ground truth")
    if truth.landmarks:
        gt = _landmark_array(truth.landmarks)
        ax.plot(gt[:, 0], gt[:, 1], ls="none", marker="*", ms=11, mfc="none", mec="k",
                label="true landmarks")
    for k, res in enumerate(results):
        color = f"C{k % 10}"
        ax.plot(res.poses[:, 0], res.poses[:, 1], color=color, lw=1.1, label=f"{res.name} trajectory")
        if res.landmarks:
            lm = _landmark_array(res.landmarks)
            ax.plot(lm[:, 0], lm[:, 1], ls="none", marker="+", ms=7, color=color,
                    label=f"{res.name} landmarks")
            covs = [(res.landmarks[i], res.landmark_covs[i]) for i in sorted(res.landmarks)
                    if i in res.landmark_covs]
            ell = _joined_ellipses(covs, NSIGMA_95_2D)
            if ell.size:
                ax.plot(ell[:, 0], ell[:, 1], color=color, lw=0.6, alpha=0.7)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{sequence.name}: trajectories and maps (ellipses 95 %)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_planar_errors(
    sequence: PlanarSequence, truth: PlanarGroundTruth | None, results: Sequence[EstimatorResult],
    path: PathLike
) -> pathlib.Path | None:
    """Position error ``|p_est - p_gt|`` and heading error ``wrap(theta_est - theta_gt)`` vs step for
    every estimator, with the estimator's own 95 % heading bound where it has pose covariances.
    Returns None (and writes nothing) when there are no ground-truth poses."""
    if truth is None or truth.poses is None:
        return None
    gt = truth.poses
    fig = new_figure((8.0, 6.0), _STATIC_DPI)
    ax_p = fig.add_subplot(2, 1, 1)
    ax_h = fig.add_subplot(2, 1, 2, sharex=ax_p)
    z95 = float(math.sqrt(chi2.ppf(0.95, 1)))
    for k, res in enumerate(results):
        color = f"C{k % 10}"
        n = min(len(res.poses), len(gt))
        steps = np.arange(n)
        err = res.poses[:n] - gt[:n]
        ax_p.plot(steps, np.hypot(err[:, 0], err[:, 1]), color=color, lw=1.0, label=res.name)
        ax_h.plot(steps, np.degrees(wrap_angle(err[:, 2])), color=color, lw=1.0, label=res.name)
        if res.pose_covs is not None and len(res.pose_covs) >= n:
            sd = np.degrees(np.sqrt(np.clip(res.pose_covs[:n, 2, 2], 0.0, None)))
            ax_h.fill_between(steps, -z95 * sd, z95 * sd, color=color, alpha=0.12, lw=0)
    ax_p.set_ylabel("position error [m]")
    ax_h.set_ylabel("heading error [deg]")
    ax_h.set_xlabel("step")
    ax_p.set_title(f"{sequence.name}: errors vs ground truth (shaded: own 95 % heading bound)")
    for ax in (ax_p, ax_h):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_nees(
    nees_per_step: np.ndarray, dof: int, runs: int, path: PathLike, band: float = 0.95
) -> pathlib.Path:
    """Average NEES over Monte Carlo runs vs step with the chi-square ``band`` for ``runs`` runs.

    ``nees_per_step``: (runs, steps) (averaged here, NaN ignored) or (steps,) already averaged over
    ``runs`` runs. The band is :func:`nees_band` (``chi2.ppf(.., runs*dof) / runs``).
    """
    a = np.asarray(nees_per_step, dtype=float)
    if a.ndim == 2:
        if a.shape[0] != runs:
            raise ValueError(f"nees_per_step has {a.shape[0]} runs, expected {runs}")
        finite = np.isfinite(a)
        count = finite.sum(axis=0)
        total = np.where(finite, a, 0.0).sum(axis=0)
        mean = np.full(a.shape[1], np.nan)
        np.divide(total, count, out=mean, where=count > 0)
    elif a.ndim == 1:
        mean = a
    else:
        raise ValueError(f"nees_per_step must be (runs, steps) or (steps,), got shape {a.shape}")
    lo, hi = nees_band(dof, runs, band)
    steps = np.arange(mean.size)
    inside = float(np.mean((mean >= lo) & (mean <= hi))) if mean.size else float("nan")
    fig = new_figure((8.0, 4.5), _STATIC_DPI)
    ax = fig.add_subplot(1, 1, 1)
    ax.axhspan(lo, hi, color="C2", alpha=0.15, label=f"χ² {band:.0%} band, N={runs}: [{lo:.2f}, {hi:.2f}]")
    ax.axhline(dof, color="C2", lw=1.0, ls="--", label=f"expected = dof = {dof}")
    ax.plot(steps, mean, color="C0", lw=1.0, label=f"average NEES ({inside:.0%} of steps inside)")
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("NEES (log scale)")
    ax.set_title(f"Pose NEES averaged over {runs} run(s)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------- video
def _seen_by_step(sequence: PlanarSequence) -> list[set[int]]:
    """seen[k] = landmark ids observed in steps 0..k-1 (i.e. up to pose k)."""
    seen: list[set[int]] = [set()]
    acc: set[int] = set()
    for st in sequence.steps:
        acc = acc | {int(i) for i in st.landmark_ids}
        seen.append(acc)
    return seen


def render_planar_video(
    sequence: PlanarSequence,
    truth: PlanarGroundTruth | None,
    result: EstimatorResult,
    frames_dir: PathLike | None,
    mp4_path: PathLike,
    stride: int = 1,
    max_frames: int | None = None,
    fps: int = 15,
    per_step_landmarks: LandmarkHistory | None = None,
    on_frame: Callable[[], None] | None = None,
) -> list[pathlib.Path]:
    """An MP4 of the rendered pose indices (see :func:`video_frame_indices`) and, when ``frames_dir`` is
    given, one PNG per frame (``frames_dir`` None: the MP4 only; frames as PNGs are opt-in, they made most of
    a long run's folder).

    Each frame: the estimated pose with its 95 % position ellipse and heading, the trajectory so far,
    landmark estimates with 95 % ellipses, ground truth (trajectory so far, landmarks) when present,
    and the step's observations as rays from the estimated pose. Landmarks: from
    ``per_step_landmarks[k]`` when given; otherwise the FINAL estimates (``result.landmarks`` /
    ``landmark_covs``) of the landmarks observed so far (the frame title says so). Frames are
    ``frames_dir/frame_00000.png`` ... (stale ``frame_*.png`` there are removed first, so the folder
    matches the MP4). Returns the PNG paths (none without ``frames_dir``).
    """
    n = len(result.poses)
    if n != sequence.num_steps + 1:
        raise ValueError(f"result has {n} poses, sequence has {sequence.num_steps + 1}")
    if per_step_landmarks is not None and len(per_step_landmarks) != n:
        raise ValueError(f"per_step_landmarks has {len(per_step_landmarks)} entries, expected {n}")
    indices = video_frame_indices(n, stride, max_frames)
    frames = None if frames_dir is None else pathlib.Path(frames_dir)
    if frames is not None:
        frames.mkdir(parents=True, exist_ok=True)
        for stale in frames.glob("frame_*.png"):
            stale.unlink()
    mp4 = pathlib.Path(mp4_path)
    mp4.parent.mkdir(parents=True, exist_ok=True)
    seen = _seen_by_step(sequence)
    poses = np.asarray(result.poses, dtype=float)
    truth = truth or PlanarGroundTruth()
    gt_poses = truth.poses

    # Static extent: everything that can appear in any frame.
    extent_sets: list[np.ndarray] = [poses[:, :2]]
    if gt_poses is not None:
        extent_sets.append(gt_poses[:, :2])
    if truth.landmarks:
        extent_sets.append(_landmark_array(truth.landmarks))
    if result.landmarks:
        extent_sets.append(_landmark_array(result.landmarks))
    if per_step_landmarks is not None:
        extent_sets.extend(_landmark_array({i: v[0] for i, v in d.items()}) for d in per_step_landmarks if d)
    x0, x1, y0, y1 = _bounds(extent_sets)
    heading_len = 0.04 * max(x1 - x0, y1 - y0)

    fig = new_figure(_VIDEO_FIGSIZE_IN, _VIDEO_DPI)
    canvas = fig.canvas
    ax = fig.add_axes((0.1, 0.08, 0.86, 0.86))
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(True, alpha=0.3)
    if truth.landmarks:
        gt = _landmark_array(truth.landmarks)
        ax.plot(gt[:, 0], gt[:, 1], ls="none", marker="*", ms=10, mfc="none", mec="k", label="true landmarks")
    (gt_line,) = ax.plot([], [], color="k", lw=1.0, ls="--", label="ground truth")
    (traj_line,) = ax.plot([], [], color="C0", lw=1.2, label=f"{result.name} trajectory")
    (rays,) = ax.plot([], [], color="C3", lw=0.7, alpha=0.8, label="observations")
    (lm_pts,) = ax.plot([], [], ls="none", marker="+", ms=8, color="C1", label="landmark estimates")
    (lm_ell,) = ax.plot([], [], color="C1", lw=0.8)
    (pose_ell,) = ax.plot([], [], color="C0", lw=1.2)
    (heading,) = ax.plot([], [], color="C0", lw=2.0)
    (robot,) = ax.plot([], [], ls="none", marker="o", ms=5, color="C0")
    if gt_poses is None:
        gt_line.set_label("_nolegend_")
    ax.legend(loc="upper right", fontsize=7, framealpha=0.7)
    lm_source = "per-step" if per_step_landmarks is not None and all(
        per_step_landmarks[k] is not None for k in indices) else "final"
    ax.set_title(f"{sequence.name} — {result.name} (ellipses 95 %, landmarks: {lm_source})", fontsize=10)
    # only this short label changes per frame (text layout is the costliest part of a frame)
    label = ax.text(0.02, 0.97, "", transform=ax.transAxes, va="top", fontsize=9,
                    bbox={"facecolor": "white", "alpha": 0.7, "lw": 0})
    # Blitting: axes, ticks, grid, legend and static landmarks are rendered once into a background;
    # each frame restores it and draws only the animated artists (text layout dominates otherwise).
    dynamic = [gt_line, traj_line, rays, lm_pts, lm_ell, pose_ell, heading, robot, label]
    for artist in dynamic:
        artist.set_animated(True)
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)

    paths: list[pathlib.Path] = []
    sep = np.full((1, 2), np.nan)
    pending: deque[Future[None]] = deque()
    with ThreadPoolExecutor(max_workers=_PNG_WORKERS) as pool, imageio.get_writer(
        mp4, fps=fps, codec="libx264", macro_block_size=16, ffmpeg_log_level="error"
    ) as writer:
        for frame_no, k in enumerate(indices):
            k = int(k)
            pose = poses[k]
            traj_line.set_data(poses[: k + 1, 0], poses[: k + 1, 1])
            if gt_poses is not None:
                gt_line.set_data(gt_poses[: k + 1, 0], gt_poses[: k + 1, 1])
            robot.set_data([pose[0]], [pose[1]])
            tip = pose[:2] + heading_len * np.array([math.cos(pose[2]), math.sin(pose[2])])
            heading.set_data([pose[0], tip[0]], [pose[1], tip[1]])
            if result.pose_covs is not None:
                e = ellipse_points(pose[:2], result.pose_covs[k][:2, :2], NSIGMA_95_2D)
                pose_ell.set_data(e[:, 0], e[:, 1])
            # landmarks
            cur = per_step_landmarks[k] if per_step_landmarks is not None else None
            if cur is not None:
                means = {i: np.asarray(v[0], dtype=float) for i, v in cur.items()}
                covs = [(means[i], np.asarray(cur[i][1])) for i in sorted(cur) if cur[i][1] is not None]
            else:
                ids = [i for i in sorted(seen[k]) if i in result.landmarks]
                means = {i: result.landmarks[i] for i in ids}
                covs = [(result.landmarks[i], result.landmark_covs[i]) for i in ids if i in result.landmark_covs]
            lm = _landmark_array(means)
            lm_pts.set_data(lm[:, 0], lm[:, 1])
            ell = _joined_ellipses(covs, NSIGMA_95_2D)
            lm_ell.set_data(ell[:, 0], ell[:, 1])
            # observations of the step that ended at pose k
            if k >= 1 and len(sequence.steps[k - 1].landmark_ids):
                z = sequence.steps[k - 1].z
                a = pose[2] + z[:, 1]
                ends = pose[:2] + z[:, :1] * np.column_stack([np.cos(a), np.sin(a)])
                segs = np.concatenate([np.repeat(pose[None, :2], len(z), 0)[:, None], ends[:, None],
                                       np.repeat(sep, len(z), 0)[:, None]], axis=1).reshape(-1, 2)
                rays.set_data(segs[:, 0], segs[:, 1])
            else:
                rays.set_data([], [])
            label.set_text(f"pose {k}/{n - 1}")
            canvas.restore_region(background)
            for artist in dynamic:
                ax.draw_artist(artist)
            rgba = np.array(canvas.buffer_rgba())  # a copy: the canvas buffer is reused
            if frames is not None:
                png = frames / f"frame_{frame_no:05d}.png"
                if len(pending) >= _PNG_QUEUE:
                    pending.popleft().result()  # re-raises a failed write
                pending.append(pool.submit(_write_png, png, rgba))
                paths.append(png)
            writer.append_data(rgba)
            if on_frame is not None:
                on_frame()
        while pending:
            pending.popleft().result()
    return paths


def _write_png(path: pathlib.Path, rgba: np.ndarray) -> None:
    imageio.imwrite(path, np.ascontiguousarray(rgba[:, :, :3]), compress_level=_PNG_COMPRESS_LEVEL)

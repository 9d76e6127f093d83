"""Matplotlib figures on an Agg canvas: no pyplot, no backend switch, no global state."""
from __future__ import annotations

from typing import Any

import numpy as np

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def new_figure(figsize: tuple[float, float], dpi: int | None = None, **kwargs: Any) -> Figure:
    """A figure with its own Agg canvas (``fig.subplots(...)`` adds axes; ``fig.savefig`` writes it)."""
    fig = Figure(figsize=figsize, dpi=dpi, **kwargs)
    FigureCanvasAgg(fig)
    return fig


# at most this many estimators side by side in one row of the error-coloured trajectory figure
ERROR_MAP_COLUMNS = 3
ERROR_MAP_CMAP = "viridis"  # evo's default colour map for the error along a trajectory


def nees_figure(curves: dict[str, tuple[np.ndarray, np.ndarray]], dof: int, runs: int, xlabel: str,
                title: str, band: float = 0.95) -> Figure:
    """NEES of every estimator in ONE figure: one named curve each (``name -> (x, NEES)``, NEES averaged over
    ``runs`` Monte Carlo runs), the expected value ``dof`` and the chi-square ``band`` for ``runs`` runs
    (:func:`app.core.consistency.nees_band`), the share of points inside the band in each curve's legend entry;
    log y axis (NEES spans decades)."""
    from app.core.consistency import nees_band

    lo, hi = nees_band(dof, runs, band)
    fig = new_figure((8.0, 4.8), 120)
    ax = fig.add_subplot(1, 1, 1)
    ax.axhspan(lo, hi, color="0.5", alpha=0.15, label=f"χ² {band:.0%} band, {runs} run(s): [{lo:.2f}, {hi:.2f}]")
    ax.axhline(dof, color="0.3", lw=1.0, ls="--", label=f"expected = dof = {dof}")
    for k, (name, (x, y)) in enumerate(curves.items()):
        y = np.asarray(y, dtype=float)
        finite = np.isfinite(y) & (y > 0)
        inside = float(np.mean((y[finite] >= lo) & (y[finite] <= hi))) if finite.any() else float("nan")
        ax.plot(np.asarray(x)[finite], y[finite], color=f"C{k % 10}", lw=1.0,
                label=f"{name} (mean {np.mean(y[finite]):.3g}, {inside:.0%} inside)" if finite.any() else name)
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel("NEES (log scale)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig


def error_coloured_trajectories(items: list[tuple[str, np.ndarray, np.ndarray]], reference: np.ndarray | None,
                                xlabel: str, ylabel: str, title: str, error_label: str = "position error [m]"
                                ) -> Figure:
    """Each estimator's trajectory coloured by its error at every pose, as evo's ``--plot_mode xy`` colour map
    (``items``: ``(name, (N, 2) positions, (N,) error)``), one panel each, ONE colour scale for all (so colours
    compare across panels) with its colour bar in ``error_label`` units; the reference trajectory dashed grey."""
    from matplotlib.collections import LineCollection
    from matplotlib.colors import Normalize

    items = [(n, np.asarray(p, dtype=float), np.asarray(e, dtype=float)) for n, p, e in items]
    finite = np.concatenate([e[np.isfinite(e)] for _, _, e in items]) if items else np.zeros(0)
    norm = Normalize(vmin=0.0, vmax=float(finite.max()) if finite.size and finite.max() > 0 else 1.0)
    cols = min(ERROR_MAP_COLUMNS, max(1, len(items)))
    rows = -(-max(1, len(items)) // cols)
    fig = new_figure((4.2 * cols + 1.2, 3.9 * rows), 110)
    # a fixed layout (constrained layout tripled the time to save the figure): panels left, the colour bar right
    width_in = 4.2 * cols + 1.2
    fig.subplots_adjust(left=0.9 / width_in, right=1 - 1.35 / width_in, bottom=0.55 / (3.9 * rows),
                        top=1 - 0.55 / (3.9 * rows), wspace=0.38, hspace=0.42)
    axes = np.atleast_1d(fig.subplots(rows, cols, squeeze=False)).ravel()
    line = None
    for ax in axes[len(items):]:
        ax.set_visible(False)
    for ax, (name, pos, err) in zip(axes, items):
        if reference is not None:
            ax.plot(reference[:, 0], reference[:, 1], color="0.5", lw=0.8, ls="--", label="ground truth")
        ok = np.all(np.isfinite(pos), axis=1) & np.isfinite(err)
        segs = np.stack([pos[:-1], pos[1:]], axis=1)[ok[:-1] & ok[1:]]
        seg_err = (0.5 * (err[:-1] + err[1:]))[ok[:-1] & ok[1:]]
        line = LineCollection(segs, cmap=ERROR_MAP_CMAP, norm=norm, linewidths=1.8, label=name)
        line.set_array(seg_err)
        ax.add_collection(line)
        ax.autoscale_view()
        ax.set_aspect("equal", adjustable="datalim")
        shown = err[ok]
        ax.set_title(f"{name}: max {shown.max():.3g} m" if shown.size else name, fontsize=9)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=7)
    if line is not None:
        cax = fig.add_axes((1 - 1.0 / width_in, 0.15, 0.25 / width_in, 0.7))
        fig.colorbar(line, cax=cax, label=error_label)
    fig.suptitle(title, fontsize=10)
    return fig


def trajectory_and_altitude(items: list[tuple[str, np.ndarray, np.ndarray]],
                            reference: tuple[np.ndarray, np.ndarray] | None, title: str) -> Figure:
    """Top view (x-y, equal axes) and altitude (z over time) side by side. ``items``: ``(name, (N,) t [s],
    (N, 3) positions [m])``, NaN rows left out; ``reference``: ``(t [s], (M, 3) positions)`` drawn dashed black
    as the ground truth."""
    fig = new_figure((12.0, 4.8), 110)
    ax_xy, ax_z = fig.subplots(1, 2, gridspec_kw={"width_ratios": [1.0, 1.3]})
    if reference is not None:
        t, p = (np.asarray(a, dtype=float) for a in reference)
        ax_xy.plot(p[:, 0], p[:, 1], "k--", lw=1.2, label="ground truth")
        ax_z.plot(t, p[:, 2], "k--", lw=1.2, label="ground truth")
    for k, (name, t, p) in enumerate(items):
        t, p = np.asarray(t, dtype=float), np.asarray(p, dtype=float)
        ax_xy.plot(p[:, 0], p[:, 1], color=f"C{k % 10}", lw=1.0, label=name)
        ax_z.plot(t, p[:, 2], color=f"C{k % 10}", lw=1.0, label=name)
    ax_xy.set_xlabel("x [m]")
    ax_xy.set_ylabel("y [m]")
    ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.set_title("top view", fontsize=9)
    ax_z.set_xlabel("t [s]")
    ax_z.set_ylabel("z [m]")
    ax_z.set_title("altitude", fontsize=9)
    for ax in (ax_xy, ax_z):
        ax.grid(True, alpha=0.3)
    ax_z.legend(loc="best", fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig


def step_time_figure(series: dict[str, np.ndarray], unit: str, title: str,
                     budget_ms: float | None = None) -> Figure:
    """Wall-clock ms of every step of each estimator (``name -> (N,) seconds``) over the step index, log y
    axis, median and p95 in each legend entry; ``budget_ms`` (the sensor period: real time) dashed."""
    fig = new_figure((9.0, 4.2), 110)
    ax = fig.add_subplot(1, 1, 1)
    for k, (name, step_s) in enumerate(series.items()):
        ms = 1e3 * np.asarray(step_s, dtype=float)
        ok = np.isfinite(ms) & (ms > 0)
        if not ok.any():
            continue
        med, p95 = np.percentile(ms[ok], [50, 95])
        ax.plot(np.nonzero(ok)[0], ms[ok], color=f"C{k % 10}", lw=0.7,
                label=f"{name} (median {med:.3g}, p95 {p95:.3g} ms)")
    if budget_ms is not None:
        ax.axhline(budget_ms, color="k", ls="--", lw=1.0, label=f"real time: {budget_ms:.3g} ms per {unit}")
    ax.set_yscale("log")
    ax.set_xlabel(f"{unit} index")
    ax.set_ylabel(f"ms per {unit} (log scale)")
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="best", fontsize=7)
    fig.tight_layout()
    return fig


BIAS_DODGE = 0.012  # sideways spread of single bias values, as a fraction of the time span
BiasTrack = tuple[np.ndarray, np.ndarray, np.ndarray | None]  # (K,) t [s], (K, 3) estimate, (K, 3) sigma or None


def imu_bias_figure(reference: dict[str, tuple[np.ndarray, np.ndarray]] | None,
                    estimates: dict[str, dict[str, BiasTrack]], title: str, sigmas: float = 2.0) -> Figure:
    """IMU biases per axis over time: a 2 x 3 grid (accelerometer [m/s²], gyroscope [rad/s]; x, y, z).
    ``reference``: ``{"accel"|"gyro": ((M,) t, (M, 3) true bias)}`` (dashed black); ``estimates``: name ->
    ``{"accel"|"gyro": (t, estimate, sigma)}``. A history (K > 1) is a line with a ±``sigmas`` σ band; a single
    value (K = 1, e.g. only the final bias is recorded) a marker with ±``sigmas`` σ error bars."""
    fig = new_figure((12.0, 5.6), 110)
    axes = fig.subplots(2, 3, sharex=True)
    # single values at one time (every estimator's final bias) are spread sideways so their bars do not overlap
    times = [np.asarray(a[0], dtype=float) for a in (reference or {}).values()]
    times += [np.atleast_1d(np.asarray(tr[0], dtype=float)) for e in estimates.values() for tr in e.values()]
    times = np.concatenate(times) if times else np.zeros(1)
    dodge = BIAS_DODGE * (float(np.ptp(times)) or 1.0)
    parts = (("accel", "accel bias [m/s²]"), ("gyro", "gyro bias [rad/s]"))
    for row, (part, ylabel) in enumerate(parts):
        for i, axis in enumerate("xyz"):
            ax = axes[row, i]
            if reference is not None and part in reference:
                t, b = (np.asarray(a, dtype=float) for a in reference[part])
                ax.plot(t, b[:, i], "k--", lw=1.0, label="ground truth")
            for k, (name, tracks) in enumerate(estimates.items()):
                if part not in tracks:
                    continue
                t, b, s = tracks[part]
                t, b = np.atleast_1d(np.asarray(t, dtype=float)), np.atleast_2d(np.asarray(b, dtype=float))
                s = None if s is None else np.atleast_2d(np.asarray(s, dtype=float))
                c = f"C{k % 10}"
                if len(t) > 1:
                    ax.plot(t, b[:, i], color=c, lw=1.0, label=name)
                    if s is not None:
                        ax.fill_between(t, b[:, i] - sigmas * s[:, i], b[:, i] + sigmas * s[:, i], color=c,
                                        alpha=0.2, lw=0)
                else:
                    ax.errorbar(t + dodge * (k - (len(estimates) - 1) / 2), b[:, i],
                                yerr=None if s is None else sigmas * s[:, i], color=c, fmt="o", ms=4, capsize=3,
                                label=name)
            ax.set_title(f"{part} {axis}", fontsize=9)
            ax.grid(True, alpha=0.3)
            if i == 0:
                ax.set_ylabel(ylabel)
            if row == 1:
                ax.set_xlabel("t [s]")
    axes[0, 0].legend(loc="best", fontsize=7)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return fig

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

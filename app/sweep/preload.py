"""Imported once by the sweep's fork server: pays matplotlib's first-use costs (font loading, Agg
text layout, PNG writer) there, so that every run process forked from it starts warm.

In a fresh process the first figure costs ~1 s more than later ones; without this, a short run of
~1 s would spend half of its time on it. ``multiprocessing.set_forkserver_preload`` takes module names and
calls nothing, so importing this module is the warm-up: it runs :func:`warm_matplotlib` at import, and only
the fork server imports it (``app.sweep.executor``). Threads must not be started here (they do not survive
fork).
"""
from __future__ import annotations

import io


def warm_matplotlib() -> None:
    from matplotlib.figure import Figure

    fig = Figure(figsize=(3, 2))
    ax = fig.add_subplot()
    ax.errorbar([0, 1], [1, 2], yerr=[0.1, 0.2], label="warm-up")
    ax.fill_between([0, 1], [0, 1], [1, 2], alpha=0.2)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("warm-up")
    ax.legend()
    fig.tight_layout()
    fig.savefig(io.BytesIO(), format="png", dpi=50)


warm_matplotlib()

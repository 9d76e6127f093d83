"""Matplotlib figures on an Agg canvas: no pyplot, no backend switch, no global state."""
from __future__ import annotations

from typing import Any

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure


def new_figure(figsize: tuple[float, float], dpi: int | None = None, **kwargs: Any) -> Figure:
    """A figure with its own Agg canvas (``fig.subplots(...)`` adds axes; ``fig.savefig`` writes it)."""
    fig = Figure(figsize=figsize, dpi=dpi, **kwargs)
    FigureCanvasAgg(fig)
    return fig

"""Experiment sweeps: a base config x a matrix of datasets, estimators, parameters and seeds.

:mod:`.spec` (sweep YAML, expansion into runs with stable ids), :mod:`.executor` (local slots or
Dask; a killable process per run), :mod:`.runner` (run folders, index, resume).
"""
from __future__ import annotations

from app.core.errors import SlamlabError

SWEEP_EXTRA_INSTALL = "pip install -e '.[sweep]' (make installs it)"


def require_sweep_extra(what: str, report: bool = True, dask: bool = False) -> None:
    """Raise a one-line :class:`SlamlabError` naming what to install when the optional ``sweep`` dependencies
    ``what`` needs are missing: pandas and pyarrow for a sweep report (``report``), dask[distributed] for the Dask
    executor (``dask``). The rest of slamlab never imports them."""
    missing = []
    if report:
        try:
            import pandas  # noqa: F401
        except ImportError:
            missing.append("pandas")
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            missing.append("pyarrow")
    if dask:
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            missing.append("dask[distributed]")
    if missing:
        raise SlamlabError(f"{what} needs the optional sweep dependencies (missing: {', '.join(missing)}): "
                           f"{SWEEP_EXTRA_INSTALL}")

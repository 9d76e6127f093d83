"""Data-root resolution: ``--data-root DIR``, else ``$SLAMLAB_DATA``, else ``./data`` (README: "Data root")."""
from __future__ import annotations

import os
from pathlib import Path

DATA_ROOT_ENV = "SLAMLAB_DATA"
DEFAULT_DATA_ROOT = Path("data")


def resolve_data_root(cli_value: Path | None) -> Path:
    if cli_value is not None:
        root = cli_value
    elif os.environ.get(DATA_ROOT_ENV):
        root = Path(os.environ[DATA_ROOT_ENV])
    else:
        root = DEFAULT_DATA_ROOT
    return root.expanduser().resolve()

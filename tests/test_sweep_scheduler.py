"""`slamlab sweep --executor dask --scheduler ADDRESS` with no scheduler at ADDRESS: one clear error, no traceback."""
from __future__ import annotations

import socket

import pytest

from app.core.errors import SlamlabError
from app.sweep.executor import DaskExecutor

CONNECT_TIMEOUT_S = 1.0  # nothing listens on the port: dask gives up after this instead of the default 30 s


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_absent_scheduler_is_a_clear_error_naming_the_option():
    address = f"tcp://127.0.0.1:{_closed_port()}"
    with pytest.raises(SlamlabError, match=r"--scheduler tcp://127\.0\.0\.1:\d+: no Dask scheduler answered"):
        DaskExecutor(1, address, connect_timeout_s=CONNECT_TIMEOUT_S)

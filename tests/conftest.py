"""Shared fixtures and the rule for missing data: the data root (SLAMLAB_DATA or ../shared/data), the
repository root, and :func:`require_data` / :func:`unavailable`.

A test that needs a real data set (or an external tool such as headless Chromium) calls
``require_data(path, what)`` or ``unavailable(reason)`` instead of ``pytest.skip`` / ``skipif``: on a
developer machine without the data the test is skipped; with ``SLAMLAB_REQUIRE_DATA=1`` (set by ``.ci/run``)
it FAILS with the same message, so CI cannot pass with data or browser tests silently skipped. Test modules
import them with ``from conftest import require_data, unavailable``.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import NoReturn

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
REQUIRE_DATA_ENV = "SLAMLAB_REQUIRE_DATA"


def data_root_path() -> Path:
    """$SLAMLAB_DATA, else ../shared/data beside the repository."""
    env = os.environ.get("SLAMLAB_DATA")
    return Path(env) if env else (REPO_ROOT.parent / "shared" / "data")


def data_required() -> bool:
    """True when missing data must fail the test run (SLAMLAB_REQUIRE_DATA set to anything but "" or "0")."""
    return os.environ.get(REQUIRE_DATA_ENV, "").strip() not in ("", "0")


def unavailable(reason: str) -> NoReturn:
    """Skip the calling test because something it needs is missing, or fail it when data is required."""
    if data_required():
        pytest.fail(f"{reason} [{REQUIRE_DATA_ENV}=1: missing data or tools fail instead of skipping]",
                    pytrace=False)
    pytest.skip(reason)


def require_data(path: Path | str, what: str = "data") -> Path:
    """``path`` if it exists; otherwise :func:`unavailable` with a message naming ``what`` and the path."""
    p = Path(path)
    if not p.exists():
        unavailable(f"{what} not found at {p} (set SLAMLAB_DATA to the data root)")
    return p


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The data root folder (skips, or fails under SLAMLAB_REQUIRE_DATA, when it is not there)."""
    return require_data(data_root_path(), "data root")

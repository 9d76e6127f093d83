"""Shared fixtures: the data root (SLAMLAB_DATA or ../shared/data) and the repository root."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent


def data_root_path() -> Path:
    env = os.environ.get("SLAMLAB_DATA")
    return Path(env) if env else (REPO_ROOT.parent / "shared" / "data")


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def shared_data() -> Path:
    root = data_root_path()
    if not root.is_dir():
        pytest.skip(f"data root {root} not present (set SLAMLAB_DATA)")
    return root

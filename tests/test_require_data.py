"""SLAMLAB_REQUIRE_DATA: a test whose data (or browser) is missing skips on a developer machine and FAILS in CI.

Each case runs a small pytest in a subprocess, with the conftest of this folder loaded as a plugin
(``-p conftest``) and its environment chosen here, so the outcome does not depend on this machine's data.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

TESTS_DIR = Path(__file__).resolve().parent
PYTEST_WAIT_S = 300  # a subprocess pytest is ~2 s idle; the browser probe imports the sweep report stack

PROBE = '''
from conftest import require_data


def test_fixture(shared_data):
    assert shared_data.is_dir()


def test_direct(tmp_path):
    require_data(tmp_path / "absent.dat", "probe data set")
'''

BROWSER_PROBE = '''
import test_report_browser as b


def test_no_chromium(monkeypatch):
    monkeypatch.setattr(b.shutil, "which", lambda name: None)
    b._chromium()
'''


def _pytest(tmp_path: Path, source: str, data_root: Path, require: str | None) -> subprocess.CompletedProcess:
    (tmp_path / "test_probe.py").write_text(source)
    env = {k: v for k, v in os.environ.items() if k not in ("SLAMLAB_REQUIRE_DATA", "PYTEST_ADDOPTS")}
    env.update(SLAMLAB_DATA=str(data_root), PYTHONPATH=str(TESTS_DIR), MPLBACKEND="Agg")
    if require is not None:
        env["SLAMLAB_REQUIRE_DATA"] = require
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "conftest", "-p", "no:cacheprovider", "-q", "-rA",
                           "test_probe.py"], cwd=tmp_path, env=env, capture_output=True, text=True,
                          timeout=PYTEST_WAIT_S)


@pytest.mark.parametrize("require", [None, "0"])
def test_missing_data_skips_when_not_required(tmp_path: Path, require: str | None) -> None:
    proc = _pytest(tmp_path, PROBE, tmp_path / "no_such_root", require)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "2 skipped" in proc.stdout and "failed" not in proc.stdout and "error" not in proc.stdout
    assert "data root not found at" in proc.stdout and "probe data set not found at" in proc.stdout


def test_missing_data_fails_when_required(tmp_path: Path) -> None:
    proc = _pytest(tmp_path, PROBE, tmp_path / "no_such_root", "1")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    # the fixture's failure is an error in setup, the direct call's a failed test: neither a skip
    assert "1 failed" in proc.stdout and "1 error" in proc.stdout and "skipped" not in proc.stdout
    assert proc.stdout.count("SLAMLAB_REQUIRE_DATA=1") >= 2
    assert "data root not found at" in proc.stdout and "probe data set not found at" in proc.stdout


def test_present_data_passes_when_required(tmp_path: Path) -> None:
    root = tmp_path / "root"
    root.mkdir()
    proc = _pytest(tmp_path, PROBE.replace('tmp_path / "absent.dat"', "tmp_path"), root, "1")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "2 passed" in proc.stdout


def test_missing_chromium_fails_the_browser_test_when_required(tmp_path: Path) -> None:
    proc = _pytest(tmp_path, BROWSER_PROBE, tmp_path, "1")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "1 failed" in proc.stdout and "chromium / chromedriver not installed" in proc.stdout

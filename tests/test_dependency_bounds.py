"""Dependency bounds that do not expire and hold the environment: every upper bound is a major-version bound,
no calendar-versioned distribution has one, and every installed version is inside its bounds."""
from __future__ import annotations

import importlib.metadata
import tomllib

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

from conftest import REPO_ROOT

# a release number this large is a year (calendar versioning: dask 2026.11.0), not a major version
CALENDAR_MAJOR_MIN = 2000


def _requirements() -> list[Requirement]:
    project = tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]
    lines = list(project["dependencies"])
    for extra in project.get("optional-dependencies", {}).values():
        lines += extra
    return [Requirement(line) for line in lines]


REQUIREMENTS = _requirements()


def bound_problems(req: Requirement, installed: str) -> list[str]:
    """What is wrong with ``req`` given the ``installed`` version: an upper bound other than ``<MAJOR``, an
    upper bound on a calendar-versioned distribution, or an installed version outside the bounds."""
    problems = []
    uppers = [s for s in req.specifier if s.operator in ("<", "<=", "~=", "==", "===")]
    for spec in uppers:
        if spec.operator != "<" or len(Version(spec.version).release) != 1:
            problems.append(f"{req}: {spec} is not a major-version bound ('<MAJOR')")
    if uppers and Version(installed).major >= CALENDAR_MAJOR_MIN:
        problems.append(f"{req}: calendar versions ({installed}): an upper bound is a date that expires")
    if not req.specifier.contains(installed, prereleases=True):
        problems.append(f"installed {req.name} {installed} is outside {req}")
    return problems


@pytest.mark.parametrize("req", REQUIREMENTS, ids=lambda r: r.name)
def test_bounds_are_major_versions_and_hold_the_installed_version(req):
    try:
        installed = importlib.metadata.version(req.name)
    except importlib.metadata.PackageNotFoundError:
        pytest.fail(f"{req.name} is declared but not installed in this environment")
    assert bound_problems(req, installed) == []


@pytest.mark.parametrize("line, installed", [
    ("dask[distributed]>=2024.1,<2027", "2026.11.0"),  # a date: next year's releases excluded
    ("gtsam>=4.3,<4.4", "4.3.0"),                        # a minor release
    ("pyarrow>=14,<=30", "26.0.1"),                      # not '<'
    ("numpy>=1.26,<3", "3.0.0"),                         # the environment outside the bounds
])
def test_control_expiring_or_violated_bounds_are_caught(line, installed):
    assert len(bound_problems(Requirement(line), installed)) == 1

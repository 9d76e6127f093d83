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


# builds of one project that install the same module: an environment made before the switch to the CPU build
# (docs/dependencies.md) holds the full one of the same version
SAME_MODULE_BUILDS = {"open3d-cpu": ("open3d",)}


def installed_version(name: str) -> str:
    for dist in (name, *SAME_MODULE_BUILDS.get(name, ())):
        try:
            return importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    pytest.fail(f"{name} is declared but not installed in this environment")


@pytest.mark.parametrize("req", REQUIREMENTS, ids=lambda r: f"{r.name}{'@' + str(r.marker) if r.marker else ''}")
def test_bounds_are_major_versions_and_hold_the_installed_version(req):
    if req.marker is not None and not req.marker.evaluate():
        assert bound_problems(req, "0.0" if not req.specifier else str(min(
            Version(s.version) for s in req.specifier if s.operator == ">="))) == []  # bounds only
        return
    assert bound_problems(req, installed_version(req.name)) == []


@pytest.mark.parametrize("line, installed", [
    ("dask[distributed]>=2024.1,<2027", "2026.11.0"),  # a date: next year's releases excluded
    ("gtsam>=4.3,<4.4", "4.3.0"),                        # a minor release
    ("pyarrow>=14,<=30", "26.0.1"),                      # not '<'
    ("numpy>=1.26,<3", "3.0.0"),                         # the environment outside the bounds
])
def test_control_expiring_or_violated_bounds_are_caught(line, installed):
    assert len(bound_problems(Requirement(line), installed)) == 1


# typer releases before 0.18 with click >= 8.2 (click 8.5.1 here) ignore a missing required argument: `slamlab run`
# ran the default experiment, `slamlab report A B` (no --out) raised a TypeError traceback (measured for 0.12.5,
# 0.15.4, 0.16.0, 0.17.5; 0.18.0 .. 0.29.3 give one line, exit 2: docs/dependencies.md)
TYPER_MIN_WORKING = Version("0.18")
SWEEP_EXTRA = {"pandas", "pyarrow", "dask"}


def _project() -> dict:
    return tomllib.loads((REPO_ROOT / "pyproject.toml").read_text())["project"]


def test_typer_lower_bound_excludes_the_versions_that_ignore_required_arguments():
    typer = next(r for r in map(Requirement, _project()["dependencies"]) if r.name == "typer")
    lows = [Version(s.version) for s in typer.specifier if s.operator == ">="]
    assert lows and min(lows) >= TYPER_MIN_WORKING, str(typer)
    assert not typer.specifier.contains("0.17.5")


def test_sweep_stack_is_an_optional_extra_that_make_installs():
    project = _project()
    core = {Requirement(r).name for r in project["dependencies"]}
    extra = {Requirement(r).name for r in project["optional-dependencies"]["sweep"]}
    assert extra == SWEEP_EXTRA and not (core & SWEEP_EXTRA)
    makefile = (REPO_ROOT / "Makefile").read_text()
    assert "pip install -q -e '.[test,sweep]'" in makefile


def _without_sweep_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    """The interpreter as if pandas / pyarrow / dask were not installed (None in sys.modules: import fails)."""
    import sys

    for name in list(sys.modules):
        if name.split(".")[0] in SWEEP_EXTRA or name == "app.sweep.report":
            monkeypatch.delitem(sys.modules, name)
    for name in SWEEP_EXTRA | {"dask.distributed"}:
        monkeypatch.setitem(sys.modules, name, None)


def test_without_the_sweep_extra_sweep_commands_say_what_to_install(tmp_path, monkeypatch, capsys):
    import json

    import yaml

    from app.cli import main

    _without_sweep_extra(monkeypatch)
    sweep_dir = tmp_path / "sweep"
    sweep_dir.mkdir()
    (sweep_dir / "index.json").write_text(json.dumps({"runs": []}))
    assert main(["report", str(sweep_dir), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "pandas, pyarrow" in err and ".[sweep]" in err, err
    spec = tmp_path / "s.yaml"
    spec.write_text(yaml.safe_dump({"name": "x", "base": str(REPO_ROOT / "configs" / "planar_sim.yaml"),
                                    "matrix": {"seeds": {"start": 0, "count": 1}}}))
    assert main(["sweep", str(spec), "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and ".[sweep]" in err, err
    assert not (tmp_path / "s").exists()  # refused before any run
    # everything else works without it: a run and its report
    assert main(["run", str(REPO_ROOT / "configs" / "planar_sim.yaml"), "--out", str(tmp_path / "run"),
                 "--set", "dataset.num_steps=5", "--set", "monte_carlo.runs=1", "--set", "output.video=false"]) == 0

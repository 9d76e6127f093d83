"""Run lifecycle: what is checked before a run folder exists, and that a failed run never blocks its retry."""
from __future__ import annotations

from pathlib import Path

import pytest

from app.core.errors import ConfigError, DataError
from app.core.pipeline import require_paths
from app.planar.pipeline import PlanarPipeline
from app.runner import run_experiment

# a small simulator run: every estimator, 2 Monte Carlo runs, no video
SMALL_SIM = ["monte_carlo.runs=2", "dataset.num_steps=20", "output.video=false"]


@pytest.fixture()
def sim_config(repo_root) -> Path:
    return repo_root / "configs" / "planar_sim.yaml"


def _entries(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_config_error_creates_no_folder(tmp_path, sim_config):
    with pytest.raises(ConfigError, match="dataset.num_stepz"):
        run_experiment(sim_config, ["dataset.num_stepz=3"], tmp_path, tmp_path / "run")
    assert _entries(tmp_path) == []


def test_input_check_runs_before_the_folder_exists(tmp_path, sim_config, monkeypatch):
    """A family's check_inputs that fails (a missing data file) leaves nothing behind, and is called with the
    validated config and the data root."""
    seen = []

    def missing(cls, cfg, data_root):
        seen.append((cfg.dataset.num_steps, Path(data_root)))
        assert not (tmp_path / "run").exists()
        raise DataError(Path(data_root) / "missing.dat", "file not found")

    monkeypatch.setattr(PlanarPipeline, "check_inputs", classmethod(missing))
    with pytest.raises(DataError, match="missing.dat"):
        run_experiment(sim_config, ["dataset.num_steps=7"], tmp_path / "data", tmp_path / "run")
    assert seen == [(7, tmp_path / "data")]
    assert _entries(tmp_path) == []


def test_require_paths_names_the_missing_path(tmp_path):
    (tmp_path / "present.dat").write_text("x")
    (tmp_path / "folder").mkdir()
    require_paths(tmp_path, {"dataset.a": "present.dat", "dataset.b": "folder", "dataset.c": None})
    with pytest.raises(DataError) as info:
        require_paths(tmp_path, {"dataset.a": "present.dat", "dataset.world_file": "sub/world.dat"})
    assert info.value.path == tmp_path / "sub" / "world.dat"
    assert str(info.value) == f"{tmp_path / 'sub' / 'world.dat'}: not found"

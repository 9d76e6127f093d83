"""The planar pipeline checks the dataset files its config names before any run folder exists."""
from __future__ import annotations

import pytest

from app.core.errors import DataError
from app.experiment import load_config
from app.planar.pipeline import PlanarPipeline


def test_missing_sensor_file_is_reported_before_the_run(tmp_path):
    cfg = load_config(None, ["dataset.kind=freiburg", "dataset.sensor_file=nowhere.dat", "dataset.world_file=null"],
                      family="planar")
    with pytest.raises(DataError, match="nowhere.dat"):
        PlanarPipeline.check_inputs(cfg, tmp_path)
    (tmp_path / "nowhere.dat").write_text("")
    PlanarPipeline.check_inputs(cfg, tmp_path)  # present: no error


def test_gtsam_example_files_are_not_data_root_paths(tmp_path):
    cfg = load_config(None, ["dataset.kind=victoria_park"], family="planar")
    assert cfg.dataset.file.startswith("gtsam:")
    PlanarPipeline.check_inputs(cfg, tmp_path)  # an empty data root: the file ships with gtsam
    bad = load_config(None, ["dataset.kind=victoria_park", "dataset.file=vp.txt"], family="planar")
    with pytest.raises(DataError, match="vp.txt"):
        PlanarPipeline.check_inputs(bad, tmp_path)

"""``slamlab noise-estimate`` (app/commands/noise.py) through the CLI's entry point: the estimate printed and
written, bad input one line on stderr with exit code 2; the command is listed in app.cli.LAZY_COMMANDS."""
import json
from pathlib import Path

import pytest

from app import cli

ROOT = Path(__file__).resolve().parents[1]
SIM_CONFIG = ROOT / "configs" / "vislam_sim_short.yaml"


@pytest.fixture
def slamlab():
    assert cli.LAZY_COMMANDS["noise-estimate"] == "app.commands.noise"
    return cli.main


def test_prints_and_writes_the_estimate(slamlab, capsys, tmp_path):
    out = tmp_path / "est.json"
    assert slamlab(["noise-estimate", str(SIM_CONFIG), "--data-root", str(ROOT / "data"), "--max-solves", "1",
                    "--set", "dataset.duration_s=4.0", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "sigma_px_hat=" in text and "effective_sigma_px=" in text and "residuals white: yes" in text
    summary = json.loads(out.read_text())
    assert len(summary["solves"]) == 1 and summary["solves"][0]["solved_sigma_px"] == 1.0
    # white simulator rows: no inflation
    assert summary["effective_sigma_px"] == summary["sigma_px"] > 0.0


@pytest.mark.parametrize("args, named", [
    (["/nonexistent/x.yaml"], "/nonexistent/x.yaml"),
    ([str(SIM_CONFIG), "--set", "noise.sigma_pix=2.0"], "sigma_pix"),
    ([str(SIM_CONFIG), "--gate-probability", "1.5"], "--gate-probability"),
    ([str(SIM_CONFIG), "--max-solves", "0"], "--max-solves"),
    ([str(SIM_CONFIG), "--sigma-px-start", "-1"], "--sigma-px-start"),
    ([str(ROOT / "configs" / "planar_sim.yaml")], "vislam"),
    # the estimate models every velocity axis with motion_sigma_v_mps, not the NHC-fused per-axis sigmas
    ([str(SIM_CONFIG), "--set", "dataset.duration_s=2.0", "--set", "estimators=[isam2]", "--set",
      "noise.nonholonomic_sigma_mps=[0.1, 0.2]"],
     "noise estimation models"),
    ([str(SIM_CONFIG), "--set", "dataset.duration_s=2.0", "--set", "estimators=[isam2]", "--set",
      "gtsam.track_error_model=ar1"], "gtsam.track_error_model"),
])
def test_bad_input_is_one_line(slamlab, capsys, args, named):
    assert slamlab(["noise-estimate", *args]) == 2
    err = capsys.readouterr().err
    assert named in err and "Traceback" not in err and len(err.strip().splitlines()) == 1

"""CLI end to end on a tiny config: every run-folder file, report over two runs, refusal to overwrite."""
import json

import numpy as np
import pytest

from app.cli import main

TINY = """
family: planar
experiment: tiny
seed: 3
dataset: {kind: planar_sim, num_steps: 25, num_landmarks: 12, world_size_m: 12.0, sensor_range_m: 6.0}
noise: {motion_var: [0.01, 0.01, 0.0004], meas_var: [0.01, 0.0004]}
monte_carlo: {runs: 2}
output: {video: true, video_stride: 5}
"""
REQUIRED_ESTIMATOR_KEYS = {"kind", "runtime_s", "step_ms", "final_pose", "ate_rmse_m", "landmark_rmse_m", "nees_mean"}


@pytest.fixture()
def tiny_config(tmp_path):
    p = tmp_path / "tiny.yaml"
    p.write_text(TINY)
    return p


def test_run_writes_every_file_and_report_compares(tmp_path, tiny_config, capsys):
    out1, out2 = tmp_path / "run1", tmp_path / "run2"
    assert main(["run", str(tiny_config), "--out", str(out1)]) == 0
    assert main(["run", str(tiny_config), "--out", str(out2), "--set", "seed=4"]) == 0
    for name in ["config.yaml", "metrics.json", "report.md", "report.html", "log.txt",
                 "trajectories/ekf.tum", "trajectories/gtsam_batch.tum", "trajectories/gtsam_isam2.tum",
                 "trajectories/ground_truth.tum", "plots/overlay.png", "plots/video_ekf.mp4"]:
        assert (out1 / name).is_file(), name
    m = json.loads((out1 / "metrics.json").read_text())
    assert m["experiment"] == "tiny"
    assert set(m["estimators"]) == {"ekf", "gtsam_batch", "gtsam_isam2"}
    for entry in m["estimators"].values():
        assert REQUIRED_ESTIMATOR_KEYS <= set(entry)
        assert set(entry["step_ms"]) == {"median", "p95", "max"}
        assert len(entry["final_pose"]) == 3
        assert entry["ate_rmse_m"] > 0
    # the trajectory file holds the final pose at full precision
    last = (out1 / "trajectories" / "ekf.tum").read_text().strip().splitlines()[-1].split()
    np.testing.assert_allclose([float(last[1]), float(last[2])], m["estimators"]["ekf"]["final_pose"][:2], rtol=0, atol=1e-12)
    assert "seed: 4" in (out2 / "config.yaml").read_text()
    html = (out1 / "report.html").read_text()
    assert "data:image/png;base64," in html and "<table>" in html

    cmp_dir = tmp_path / "cmp"
    assert main(["report", str(out1), str(out2), "--out", str(cmp_dir)]) == 0
    cmp = json.loads((cmp_dir / "metrics.json").read_text())
    assert "run1 / ekf" in cmp["estimators"] and "run2 / gtsam_batch" in cmp["estimators"]
    assert (cmp_dir / "report.html").is_file()


def test_refuses_to_overwrite_and_force_moves_aside(tmp_path, tiny_config, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "precious.txt").write_text("keep me")
    assert main(["run", str(tiny_config), "--out", str(out), "--set", "output.video=false"]) == 2
    err = capsys.readouterr().err
    assert "not empty" in err and err.count("\n") == 1
    assert (out / "precious.txt").read_text() == "keep me"
    assert main(["run", str(tiny_config), "--out", str(out), "--force", "--set", "output.video=false"]) == 0
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("run.replaced-")]
    assert len(aside) == 1 and (aside[0] / "precious.txt").read_text() == "keep me"


def test_default_out_makes_new_folder_and_latest_link(tmp_path, tiny_config, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = ["run", str(tiny_config), "--set", "output.video=false", "--set", "monte_carlo.runs=1"]
    assert main(args) == 0 and main(args) == 0
    runs = sorted(p for p in (tmp_path / "results").iterdir() if not p.is_symlink())
    assert len(runs) == 2
    assert (tmp_path / "results" / "latest").resolve() == runs[-1].resolve()


def test_config_errors_exit_2_with_one_line(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("dataset: {kind: planar_sim, num_stepz: 3}\n")
    assert main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "dataset.num_stepz" in err and "\n" not in err
    assert main(["run", str(tmp_path / "missing.yaml")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["dump-config", "--set", "nope=1"]) == 2


def test_missing_dataset_file_is_one_line(tmp_path, capsys):
    cfg = tmp_path / "f.yaml"
    cfg.write_text("dataset: {kind: freiburg, sensor_file: nowhere/sensor.dat, world_file: null}\n")
    assert main(["run", str(cfg), "--data-root", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "sensor.dat" in err and "\n" not in err
    # the key, the data root in use, where it came from and how to set it
    assert f"key 'dataset.sensor_file' is relative to the data root {tmp_path.resolve()}, from --data-root" in err
    assert "--data-root DIR or SLAMLAB_DATA=DIR" in err


def test_missing_dataset_names_the_environment_variable_as_origin(tmp_path, capsys, monkeypatch):
    cfg = tmp_path / "f.yaml"
    cfg.write_text("dataset: {kind: freiburg, sensor_file: nowhere/sensor.dat, world_file: null}\n")
    monkeypatch.setenv("SLAMLAB_DATA", str(tmp_path / "root"))
    assert main(["run", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert f"data root {(tmp_path / 'root').resolve()}, from $SLAMLAB_DATA" in capsys.readouterr().err


def test_keys_naming_path_finds_the_key_of_a_file_or_of_a_folder_above_it(tmp_path):
    from app.experiment import keys_naming_path, load_config

    cfg = load_config(None, ["dataset.kind=freiburg", "dataset.sensor_file=a/sensor.dat", "dataset.world_file=a/w.dat"])
    assert keys_naming_path(cfg, tmp_path, tmp_path / "a" / "sensor.dat") == ["dataset.sensor_file"]
    assert keys_naming_path(cfg, tmp_path, tmp_path / "b.dat") == []
    rgbd = load_config(None, ["dataset.kind=tum_rgbd", "dataset.path=tum/seq"], family="rgbd")
    assert keys_naming_path(rgbd, tmp_path, tmp_path / "tum" / "seq" / "rgb.txt") == ["dataset.path"]


def test_list_and_dump_config(capsys):
    assert main(["list"]) == 0
    out = capsys.readouterr().out
    assert "planar_freiburg.yaml" in out and "gtsam_isam2" in out
    assert main(["dump-config", "--set", "dataset.num_steps=9"]) == 0
    assert "num_steps: 9" in capsys.readouterr().out


# ------------------------------------------------------------------------------- usage errors

USAGE_ERRORS = {
    "no command": ([], "Missing command"),
    "run without config": (["run"], "Missing argument"),
    "unknown command": (["rnu"], "rnu"),
    "unknown option": (["run", "--sett", "x", "C"], "--sett"),
    "option without value": (["run", "C", "--out"], "--out"),
    "report without --out": (["report", "A", "B"], "--out"),
    "group without sub-command": (["data"], "Missing command"),
}


@pytest.mark.parametrize("argv,fragment", list(USAGE_ERRORS.values()), ids=list(USAGE_ERRORS))
def test_usage_error_is_one_line_exit_2(argv, fragment, capsys):
    """Click usage errors (raised by the click typer vendors from 0.26 on, or the click package before)
    reach the user as one line, not a traceback or click's multi-line usage block."""
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.splitlines()
    assert len(lines) == 1, captured.err
    assert lines[0].startswith("slamlab: error: ") and fragment in lines[0]


def test_no_command_lists_the_commands(capsys):
    assert main([]) == 2
    err = capsys.readouterr().err
    for name in ("run", "report", "list", "dump-config", "pgo", "sweep"):
        assert f" {name}," in err or f" {name};" in err, name


def test_version_prints_the_package_version(capsys):
    from importlib.metadata import version

    assert main(["--version"]) == 0
    assert capsys.readouterr().out == f"slamlab {version('slamlab')}\n"


def test_console_script_usage_error_has_no_traceback():
    """The real process: stderr is one line and the exit code 2 (no exception escapes ``entry``)."""
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "app.cli", "run", "--sett", "x", "C"], capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stdout == "" and len(proc.stderr.splitlines()) == 1 and "Traceback" not in proc.stderr


def test_no_module_imports_the_click_package():
    """click is not a declared dependency (typer >= 0.26 vendors it): the app must not import it."""
    import ast
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    bad = []
    for path in sorted((root / "app").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            bad += [f"{path.relative_to(root)}:{node.lineno}" for n in names if n.split(".")[0] == "click"]
    assert bad == []


def test_lazy_commands_are_the_ones_their_modules_register():
    """LAZY_COMMANDS names each module's commands exactly (a renamed or added command cannot go missing)."""
    from app.cli import LAZY_COMMANDS, module_commands

    for module in set(LAZY_COMMANDS.values()):
        assert set(module_commands(module)) == {n for n, m in LAZY_COMMANDS.items() if m == module}, module


def test_version_and_usage_errors_do_not_import_the_numerical_stack():
    """--version and usage errors answer without loading gtsam, numba, OpenCV or open3d (~2 s here); an
    unknown command name loads every command module, so that the "Did you mean" sees all of them."""
    import subprocess
    import sys

    code = ("import sys; from app.cli import main; main(['--version']); main(['run']); "
            "main(['run', '--sett', 'x', 'C']); main([]); "
            "print(sorted(m for m in ('gtsam', 'numba', 'cv2', 'open3d', 'scipy') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines()[-1] == "[]"


@pytest.mark.parametrize("camera", ["0,0,0,0", "-525,525,319.5,239.5", "525,525,nan,239.5", "525,1_0,3,4"])
def test_impossible_intrinsics_are_a_one_line_error(camera, tmp_path, capsys):
    """`--camera` with impossible intrinsics (zero/negative focal length, NaN, a token float() accepts but a
    number should not be) is exit 2 with one line, before any image is read."""
    code = main(["align", "--ref-rgb", "r.png", "--ref-depth", "rd.png", "--target-rgb", "t.png",
                 "--target-depth", "td.png", "--camera", camera, "--out", str(tmp_path / "xi.json")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "Traceback" not in err and "camera" in err

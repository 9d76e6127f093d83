"""Ground truth that is not what it claims is an error, and a run whose figures mean less than they seem is
flagged: rotation blocks that are not rotations (app.core.ground_truth), ground-truth coverage (matched poses /
frames in metrics.json, a flag and a WARNING when low or none), visual estimators that used no measurement
(``no_measurements_used``), and the per-estimator ``flags`` every family writes (app.core.pipeline)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.core.errors import DataError
from app.core.ground_truth import (GROUND_TRUTH_COVERAGE_MIN, LOW_GROUND_TRUTH_COVERAGE, NO_GROUND_TRUTH_MATCHED,
                                   QUATERNION_NORM_TOL, ROTATION_DET_TOL, ROTATION_ORTHONORMAL_TOL,
                                   annotate_scoring, check_quaternion_norms, check_rotation_matrices,
                                   coverage, coverage_flag)
from app.core.trajectory_metrics import NO_MEASUREMENTS_USED, TRACKING_LOST, add_flag
from app.vislam.data.ece276a import load_kitti_poses
from test_loader_damage import FRAMES, _arrays, _npz

ROT = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_matrix()


# ----------------------------------------------------------------------------------------- rotations

def test_rotations_rounded_as_real_files_print_them_pass():
    # KITTI prints 7 significant digits (real files: max |R R^T - I| 2.3e-7); 4 digits still pass
    for digits in (7, 4):
        R = np.array([[float(f"{v:.{digits - 1}e}") for v in row] for row in ROT])
        check_rotation_matrices(R[None], "f", [1])


@pytest.mark.parametrize("what, R, fragment", [
    ("scaled", 1.0 + 3 * ROTATION_ORTHONORMAL_TOL, "not orthonormal"),
    ("sheared", "shear", "not orthonormal"),
    ("reflection", "reflect", "determinant"),
    ("not finite", "nan", "not finite"),
])
def test_a_block_that_is_not_a_rotation_is_a_data_error_at_its_line(what, R, fragment):
    blocks = np.stack([np.eye(3), ROT, ROT])
    if R == "shear":
        blocks[1][0, 1] += 10 * ROTATION_ORTHONORMAL_TOL
    elif R == "reflect":
        blocks[1] = ROT @ np.diag([1.0, 1.0, -1.0])  # orthonormal, det -1
    elif R == "nan":
        blocks[1][2, 2] = np.nan
    else:
        blocks[1] = R * ROT
    with pytest.raises(DataError) as exc:
        check_rotation_matrices(blocks, "poses.txt", [3, 7, 9])
    assert str(exc.value).startswith("poses.txt:7:") and fragment in str(exc.value)


def test_reflection_tolerance_is_on_the_determinant():
    R = ROT * (1.0 + 0.4 * ROTATION_DET_TOL / 3)  # det 1 + 0.4 tol, orthonormality off by ~0.27 tol
    check_rotation_matrices(R[None], "f")


def test_quaternion_norm_tolerance():
    q = Rotation.from_matrix(ROT).as_quat()
    check_quaternion_norms(np.stack([q, q * (1 + 0.5 * QUATERNION_NORM_TOL)]), "gt.txt", [1, 2])
    with pytest.raises(DataError, match=r"^gt\.txt:2: quaternion norm 1\.0+5 is not 1"):
        check_quaternion_norms(np.stack([q, q * (1 + 5 * QUATERNION_NORM_TOL)]), "gt.txt", [1, 2])


def test_kitti_poses_with_a_scaled_rotation_are_refused(tmp_path):
    """The class the task text measured: a scaled block gave ATE 3.7 m and NEES 1e6 without a word."""
    good = " ".join(f"{v:.9e}" for v in np.hstack([ROT, [[1.0], [2.0], [3.0]]]).ravel())
    bad = " ".join(f"{v:.9e}" for v in np.hstack([1.5 * ROT, [[1.0], [2.0], [3.0]]]).ravel())
    p = tmp_path / "07.txt"
    p.write_text(f"{good}\n{good}\n{bad}\n")
    with pytest.raises(DataError, match=rf"^{p}:3: rotation block is not orthonormal"):
        load_kitti_poses(p)
    p.write_text(f"{good}\n{good}\n")
    assert np.allclose(load_kitti_poses(p)[1, :3, :3], ROT, atol=1e-9)


def test_the_real_ground_truth_files_pass(shared_data):
    from conftest import require_data

    from app.rgbd.tum import read_tum_trajectory

    for name in ("00", "07"):
        load_kitti_poses(require_data(shared_data / "kitti_odometry" / "poses" / f"{name}.txt", "KITTI poses"))
    read_tum_trajectory(require_data(shared_data / "tum_rgbd" / "rgbd_dataset_freiburg2_desk" / "groundtruth.txt",
                                     "TUM fr2/desk ground truth"))


# ------------------------------------------------------------------------------------------ coverage

def test_coverage_flags():
    frames = 100
    enough = math.ceil(GROUND_TRUTH_COVERAGE_MIN * frames)
    assert coverage_flag(enough, frames) is None
    flag, reason = coverage_flag(enough - 1, frames)
    assert flag == LOW_GROUND_TRUTH_COVERAGE and f"{enough - 1} of {frames}" in reason
    assert coverage_flag(0, frames)[0] == NO_GROUND_TRUTH_MATCHED
    assert coverage(25, 100) == {"matched_poses": 25, "frames": 100, "fraction": 0.25}


def test_annotate_scoring_copies_the_ate_flag_and_records_coverage():
    entry: dict = {}
    a = {"matched_poses": 3, "flag": TRACKING_LOST, "flag_reason": "2 of 3 estimated positions are not finite"}
    annotate_scoring(entry, a, 10, ground_truth_poses=50)
    assert entry["ate_flag"] == TRACKING_LOST and "not finite" in entry["ate_flag_reason"]
    assert entry["ground_truth_coverage"]["fraction"] == pytest.approx(0.3)
    assert entry["flags"] == [LOW_GROUND_TRUTH_COVERAGE]
    none: dict = {}
    annotate_scoring(none, None, 10, ground_truth_poses=0)  # a dataset without ground truth: nothing flagged
    assert "flags" not in none and none["ground_truth_coverage"]["matched_poses"] == 0


def test_add_flag_keeps_one_entry_per_flag():
    entry: dict = {}
    add_flag(entry, "a", "first")
    add_flag(entry, "a", "second")
    assert entry == {"flags": ["a"], "flag_reasons": {"a": "second"}}


# ---------------------------------------------------------------- end to end: the visual-inertial family

def _kitti_file(path: Path, n: int, bend: float = 0.02) -> Path:
    # a curve (bend > 0), not a line: Umeyama's alignment needs positions of rank >= 2
    rows = [np.hstack([np.eye(3), [[0.1 * k], [bend * k * k], [0.0]]]).ravel() for k in range(n)]
    path.write_text("".join(" ".join(f"{v:.6e}" for v in r) + "\n" for r in rows))
    return path


def _vislam_run(tmp_path: Path, features: np.ndarray | None, gt_poses: int,
                bend: float = 0.02) -> tuple[int, dict, str]:
    from app.cli import main

    root = tmp_path / "data"
    root.mkdir()
    _npz(root, "seq.npz", **({} if features is None else {"features": features}))
    _kitti_file(root / "poses.txt", gt_poses, bend)
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps({"family": "vislam", "experiment": "flags", "seed": 0,
                               "dataset": {"kind": "ece276a", "path": "seq.npz", "ground_truth": "poses.txt"},
                               "estimators": ["dead_reckoning", "visual_mapping", "ekf_vislam"]}))
    out = tmp_path / "run"
    code = main(["run", str(cfg), "--data-root", str(root), "--out", str(out)])
    return code, json.loads((out / "metrics.json").read_text()), (out / "log.txt").read_text()


@pytest.mark.parametrize("bad", [-1.0, np.nan, np.inf])
def test_visual_estimators_that_used_no_measurement_are_flagged(tmp_path, bad):
    shape = _arrays()["features"].shape
    code, m, log = _vislam_run(tmp_path, np.full(shape, bad), FRAMES)
    assert code == 0
    est = m["estimators"]
    for name in ("visual_mapping", "ekf_vislam"):
        assert est[name]["flags"] == [NO_MEASUREMENTS_USED] and est[name]["landmarks"] == 0
        assert f"estimator {name} flagged {NO_MEASUREMENTS_USED}" in log and "WARNING" in log
    assert "flags" not in est["dead_reckoning"]  # it uses no measurement by design
    assert m["flagged_estimators"] == {"visual_mapping": [NO_MEASUREMENTS_USED], "ekf_vislam": [NO_MEASUREMENTS_USED]}
    assert any(NO_MEASUREMENTS_USED in n for n in m["notes"])
    report = (tmp_path / "run" / "report.md").read_text()
    assert f"ekf_vislam FLAGGED {NO_MEASUREMENTS_USED}" in report  # visible in the report, not only the JSON


def test_visual_estimators_with_measurements_and_full_ground_truth_carry_no_flag(tmp_path):
    """The control: the simulator's measurements are used (landmarks > 0) and its ground truth covers every
    frame, so nothing is flagged."""
    from app.cli import main

    out = tmp_path / "run"
    code = main(["run", str(Path(__file__).resolve().parents[1] / "configs" / "vislam_sim_short.yaml"),
                 "--out", str(out), "--set", "estimators=[dead_reckoning, visual_mapping, ekf_vislam]",
                 "--set", "dataset.duration_s=2.0"])
    m = json.loads((out / "metrics.json").read_text())
    assert code == 0 and "flagged_estimators" not in m
    for e in m["estimators"].values():
        cov = e["ground_truth_coverage"]
        assert cov["matched_poses"] == cov["frames"] > 0 and "flags" not in e
    assert m["estimators"]["ekf_vislam"]["landmarks"] > 0


def test_a_smoother_whose_measurements_had_no_weight_is_flagged(tmp_path):
    """noise.sigma_px 1e300: iSAM2 keeps its landmarks but every pose is dead reckoning's (measured within
    1.8e-14 m); it ran with exit 0 and nothing said so."""
    from app.cli import main

    out = tmp_path / "run"
    code = main(["run", str(Path(__file__).resolve().parents[1] / "configs" / "vislam_sim_short.yaml"),
                 "--out", str(out), "--set", "estimators=[dead_reckoning, isam2]", "--set", "noise.sigma_px=1e300",
                 "--set", "dataset.duration_s=2.0"])
    m = json.loads((out / "metrics.json").read_text())
    assert code == 0 and m["estimators"]["isam2"]["landmarks"] > 0
    assert m["estimators"]["isam2"]["flags"] == [NO_MEASUREMENTS_USED]
    assert "no weight" in m["estimators"]["isam2"]["flag_reasons"][NO_MEASUREMENTS_USED]
    assert "flags" not in m["estimators"]["dead_reckoning"]


def test_equals_dead_reckoning_tolerance():
    from app.core.trajectory_metrics import DEAD_RECKONING_EQUAL_TOL_M, equals_dead_reckoning

    dr = np.tile(np.eye(4), (5, 1, 1))
    dr[:, 0, 3] = np.arange(5.0)
    near, moved = dr.copy(), dr.copy()
    near[3, 1, 3] += 0.5 * DEAD_RECKONING_EQUAL_TOL_M
    moved[3, 1, 3] += 2 * DEAD_RECKONING_EQUAL_TOL_M
    assert equals_dead_reckoning(near, dr) and not equals_dead_reckoning(moved, dr)
    assert not equals_dead_reckoning(dr[:4], dr)  # other frames: no comparison
    planar = np.zeros((5, 3))
    planar[:, 0] = np.arange(5.0)
    assert equals_dead_reckoning(planar, dr)


def test_vislam_copies_the_ate_flag_of_a_trajectory_that_cannot_be_aligned(tmp_path):
    """A straight-line ground truth: evo's Umeyama alignment is degenerate; ATE null, the flag and its
    reason in metrics.json (as the planar family records them), the trajectories written."""
    code, m, _ = _vislam_run(tmp_path, None, FRAMES, bend=0.0)
    assert code == 0
    for name, e in m["estimators"].items():
        assert e["ate_rmse_m"] is None and e["ate_flag"] == "alignment_failed" and e["ate_flag_reason"]
        assert "alignment_failed" in e["flags"]
        assert (tmp_path / "run" / "trajectories" / f"{name}.tum").is_file()


def test_ground_truth_of_a_few_frames_is_flagged_with_its_coverage(tmp_path):
    code, m, log = _vislam_run(tmp_path, None, 2)
    assert code == 0
    for name, e in m["estimators"].items():
        assert e["ground_truth_coverage"]["matched_poses"] == 2 and e["ground_truth_coverage"]["frames"] == FRAMES
        assert LOW_GROUND_TRUTH_COVERAGE in e["flags"]
        assert f"estimator {name} flagged {LOW_GROUND_TRUTH_COVERAGE}" in log


# ------------------------------------------------------------------------------- end to end: RGB-D

def _tum_copy(tmp_path: Path, shared_data: Path, groundtruth: str | None) -> Path:
    """A sequence folder whose images and lists are the real fr1/xyz excerpt's (links), with its own
    ground truth: ``groundtruth`` text, or None for a folder in its place."""
    from conftest import require_data

    src = require_data(shared_data / "tum_rgbd" / "rgbd_dataset_freiburg1_xyz", "TUM fr1/xyz excerpt")
    seq = tmp_path / "data" / "seq"
    seq.mkdir(parents=True)
    for name in ("rgb", "depth", "rgb.txt", "depth.txt"):
        (seq / name).symlink_to(src / name)
    if groundtruth is None:
        (seq / "groundtruth.txt").mkdir()
    else:
        (seq / "groundtruth.txt").write_text(groundtruth)
    return seq


def _rgbd_config(tmp_path: Path) -> Path:
    cfg = tmp_path / "c.yaml"
    cfg.write_text(json.dumps({"family": "rgbd", "experiment": "gt", "dataset": {
        "kind": "tum_rgbd", "path": "seq", "camera": "fr1"},
        "estimators": [{"kind": "open3d_rgbd_odometry", "name": "open3d"}]}))
    return cfg


def test_rgbd_ground_truth_1000_s_off_is_flagged_not_silent(tmp_path, shared_data):
    from app.cli import main

    from conftest import require_data

    real = require_data(shared_data / "tum_rgbd" / "rgbd_dataset_freiburg1_xyz" / "groundtruth.txt",
                        "TUM fr1/xyz ground truth")
    rows = [ln.split() for ln in real.read_text().splitlines() if ln.strip() and not ln.startswith("#")]
    shifted = "".join(f"{float(r[0]) + 1000.0:.4f} {' '.join(r[1:])}\n" for r in rows)
    _tum_copy(tmp_path, shared_data, shifted)
    out = tmp_path / "run"
    code = main(["run", str(_rgbd_config(tmp_path)), "--data-root", str(tmp_path / "data"), "--out", str(out)])
    m = json.loads((out / "metrics.json").read_text())
    e = m["estimators"]["open3d"]
    assert code == 0 and e["flags"] == [NO_GROUND_TRUTH_MATCHED] and e["ate_rmse_m"] is None
    assert e["ground_truth_coverage"]["matched_poses"] == 0 and e["ground_truth_coverage"]["frames"] > 0
    assert "WARNING" in (out / "log.txt").read_text()


def test_rgbd_ground_truth_path_that_is_a_folder_is_one_line_exit_2(tmp_path, shared_data, capsys):
    from app.cli import main

    seq = _tum_copy(tmp_path, shared_data, None)
    code = main(["run", str(_rgbd_config(tmp_path)), "--data-root", str(tmp_path / "data"),
                 "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and f"{seq / 'groundtruth.txt'}: is a folder" in err[0]

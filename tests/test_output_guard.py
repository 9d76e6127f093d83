"""--out / --force never lose data: a folder holding a dataset is never written into (render, --force or not),
an existing output is refused without --force and moved aside with it (render, align, pyramid, pgo, report,
schema) — nothing is overwritten or deleted."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from _rgbd_synth import K_FR1, pose, render
from app.cli import main
from app.core.errors import RunFolderError
from app.core.output_guard import (check_output_file, check_output_folder, dataset_folder, move_aside,
                                   prepare_output_file)
from app.rgbd.render import orbit_trajectory
from app.rgbd.tum import write_tum_trajectory, tum_to_matrices

N_POSES = 3000  # a real fr2/desk groundtruth.txt has ~3000 poses; the bug replaced them with 7
RENDER_ARGS = ["--duration", "0.1", "--width", "48", "--height", "36", "--fps", "20", "--seed", "2"]
W, H, SCALE = 160, 120, 4.0  # align frames: fr1 intrinsics / 4
DEPTH_SCALE = 5000.0
REFUSED = "a dataset folder ("  # the refusal's wording (test and folder names contain "dataset" anyway)


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture()
def tum_sequence(tmp_path) -> Path:
    """A fake TUM sequence: index files, a long ground truth, one image of each kind (no render.json)."""
    seq = tmp_path / "rgbd_dataset_freiburg2_desk"
    (seq / "rgb").mkdir(parents=True)
    (seq / "depth").mkdir()
    traj = orbit_trajectory(duration_s=30.0, revolutions=0.5)
    idx = np.linspace(0, len(traj) - 1, N_POSES).astype(int)
    write_tum_trajectory(seq / "groundtruth.txt", traj[idx, 0], tum_to_matrices(traj[idx]))
    (seq / "rgb.txt").write_text("# color images\n1305031102.175304 rgb/1305031102.175304.png\n")
    (seq / "depth.txt").write_text("# depth maps\n1305031102.160407 depth/1305031102.160407.png\n")
    cv2.imwrite(str(seq / "rgb" / "1305031102.175304.png"), np.full((4, 4, 3), 90, np.uint8))
    cv2.imwrite(str(seq / "depth" / "1305031102.160407.png"), np.full((4, 4), 5000, np.uint16))
    return seq


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    return err


# ------------------------------------------------------------------------------- render

@pytest.mark.parametrize("force", [True, False])
def test_render_into_a_real_sequence_is_refused_and_leaves_it_intact(tum_sequence, force, capsys):
    """The reported loss: --trajectory X/groundtruth.txt --out X --force rewrote X's index files."""
    before = _tree_digest(tum_sequence)
    args = ["render", "--trajectory", str(tum_sequence / "groundtruth.txt"), "--out", str(tum_sequence)]
    assert main(args + RENDER_ARGS + (["--force"] if force else [])) == 2
    err = _one_error_line(capsys)
    assert f"{tum_sequence}: is {REFUSED}" in err
    assert _tree_digest(tum_sequence) == before
    assert len((tum_sequence / "groundtruth.txt").read_text().splitlines()) == N_POSES + 1  # + header
    assert sorted(p.name for p in tum_sequence.parent.iterdir()) == [tum_sequence.name]  # nothing moved aside


def test_render_below_a_dataset_folder_is_refused(tum_sequence, capsys):
    out = tum_sequence / "rendered"
    assert main(["render", "--trajectory", str(tum_sequence / "groundtruth.txt"), "--out", str(out),
                 "--force"] + RENDER_ARGS) == 2
    assert f"is inside {REFUSED}{tum_sequence} holds" in _one_error_line(capsys)
    assert not out.exists()


def test_no_new_output_folder_among_datasets(tum_sequence, tmp_path, capsys):
    """A mistyped sequence name must not land a render in the folder of sequences (<data root>/tum_rgbd/)."""
    out = tum_sequence.parent / "rgbd_dataset_freiburg2_dsk" / "sub"
    assert main(["render", "--trajectory", str(tum_sequence / "groundtruth.txt"), "--out", str(out)]
                + RENDER_ARGS) == 2
    err = _one_error_line(capsys)
    assert f"would be created in {tum_sequence.parent}, which holds datasets ({tum_sequence.name})" in err
    assert sorted(p.name for p in tum_sequence.parent.iterdir()) == [tum_sequence.name]


@pytest.mark.parametrize("command", ["render", "pgo", "report"])
def test_force_never_moves_a_folder_of_datasets_aside(tum_sequence, command, capsys):
    """--out <data root> --force would move every dataset aside (out itself has no marker file)."""
    import shutil

    root = tum_sequence.parent / "data"  # the data-root layout: <root>/tum_rgbd/<sequence>
    (root / "tum_rgbd").mkdir(parents=True)
    tum_sequence = Path(shutil.move(str(tum_sequence), str(root / "tum_rgbd")))
    before = sorted(p.name for p in root.iterdir())
    argv = {"render": ["render", "--trajectory", str(tum_sequence / "groundtruth.txt")] + RENDER_ARGS,
            "pgo": ["pgo", "gtsam:pose3example.txt"],
            "report": ["report", str(tum_sequence)]}[command]
    assert main(argv + ["--out", str(root), "--force"]) == 2
    assert f"{root}: holds a dataset ({tum_sequence})" in _one_error_line(capsys)
    assert sorted(p.name for p in root.iterdir()) == before
    assert not [p for p in root.parent.iterdir() if p.name.startswith(root.name + ".replaced-")]


def test_output_marker_is_the_renderers_info_file():
    from app.core.output_guard import OUTPUT_MARKERS
    from app.rgbd.render import RENDER_INFO_FILE

    assert OUTPUT_MARKERS == (RENDER_INFO_FILE,)


def test_a_render_with_a_provenance_note_is_a_dataset(tmp_path):
    """A rendered sequence published in the data root (SOURCE.md) is data, not a replaceable output."""
    seq = tmp_path / "published"
    seq.mkdir()
    for name in ("render.json", "rgb.txt", "SOURCE.md"):
        (seq / name).write_text("x")
    with pytest.raises(RunFolderError, match=r"is a dataset folder \("):
        check_output_folder(seq, force=True)
    (seq / "SOURCE.md").unlink()
    check_output_folder(seq, force=True)  # an earlier render: --force may move it aside


def test_renders_may_sit_side_by_side(tmp_path, capsys):
    """An earlier render (render.json) is not a dataset the next render must keep away from."""
    traj = orbit_trajectory(duration_s=2.0, revolutions=0.1)
    gt = tmp_path / "gt.txt"
    write_tum_trajectory(gt, traj[:, 0], tum_to_matrices(traj))
    for name in ("seq_a", "seq_b"):
        assert main(["render", "--trajectory", str(gt), "--out", str(tmp_path / "renders" / name)]
                    + RENDER_ARGS) == 0
    assert (tmp_path / "renders" / "seq_b" / "render.json").is_file()


def test_a_provenance_note_marks_a_dataset_folder(tmp_path, capsys):
    """Data-root folders carry SOURCE.md (e.g. freiburg_ekf: no TUM index files at all)."""
    folder = tmp_path / "freiburg_ekf"
    folder.mkdir()
    (folder / "SOURCE.md").write_text("# provenance\n")
    (folder / "world.dat").write_text("1 2 3\n")
    assert dataset_folder(folder / "out" / "x") == folder
    with pytest.raises(RunFolderError, match=r"a dataset folder \("):
        check_output_folder(folder, force=True)
    with pytest.raises(RunFolderError, match=r"a dataset folder \("):
        check_output_file(folder / "result.json", force=True)


def test_render_force_moves_an_earlier_render_aside(tmp_path, capsys):
    traj = orbit_trajectory(duration_s=2.0, revolutions=0.1)
    gt = tmp_path / "gt.txt"
    write_tum_trajectory(gt, traj[:, 0], tum_to_matrices(traj))
    out = tmp_path / "seq"
    assert main(["render", "--trajectory", str(gt), "--out", str(out)] + RENDER_ARGS) == 0
    first = _tree_digest(out)
    assert main(["render", "--trajectory", str(gt), "--out", str(out)] + RENDER_ARGS) == 2  # no --force
    assert _tree_digest(out) == first
    # re-render from the earlier render's own ground truth: it is read before the folder moves aside
    assert main(["render", "--trajectory", str(out / "groundtruth.txt"), "--out", str(out), "--force"]
                + RENDER_ARGS) == 0
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("seq.replaced-")]
    assert len(aside) == 1 and _tree_digest(aside[0]) == first
    info = json.loads((out / "render.json").read_text())
    assert info["complete"] and Path(info["source_trajectory"]) == aside[0].absolute() / "groundtruth.txt"


# ------------------------------------------------------------------------------- align / pyramid

@pytest.fixture()
def frame_pair(tmp_path):
    """Two synthetic RGB-D frames 2 cm apart, saved as TUM-style PNGs."""
    K = K_FR1.copy()
    K[:2] /= SCALE
    paths = []
    for i, T in enumerate((pose([0, 0, 0], [0, 0, 0]), pose([0.02, 0, 0], [0, 0.01, 0]))):
        gray, depth = render(T, K, W, H, noise_sigma=0.01, noise_seed=i)
        rgb_p, depth_p = tmp_path / f"rgb{i}.png", tmp_path / f"depth{i}.png"
        cv2.imwrite(str(rgb_p), np.repeat((255 * gray)[..., None], 3, axis=2).astype(np.uint8))
        cv2.imwrite(str(depth_p), np.round(depth * DEPTH_SCALE).astype(np.uint16))
        paths += [rgb_p, depth_p]
    camera = ",".join(f"{v:.6f}" for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    return paths, camera


def _align_args(frame_pair, out: Path) -> list[str]:
    (r0, d0, r1, d1), camera = frame_pair
    return ["align", "--ref-rgb", str(r0), "--ref-depth", str(d0), "--target-rgb", str(r1),
            "--target-depth", str(d1), "--camera", camera, "--finest-level", "0", "--out", str(out)]


def test_align_refuses_an_existing_out_and_force_moves_it_aside(tmp_path, frame_pair, capsys):
    out = tmp_path / "existing.json"
    out.write_text('{"precious": true}\n')
    assert main(_align_args(frame_pair, out)) == 2
    assert "exists" in _one_error_line(capsys)
    assert out.read_text() == '{"precious": true}\n'
    assert main(_align_args(frame_pair, out) + ["--force"]) == 0
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("existing.replaced-")]
    assert len(aside) == 1 and aside[0].read_text() == '{"precious": true}\n' and aside[0].suffix == ".json"
    assert {"xi", "T", "success"} <= set(json.loads(out.read_text()))


def test_align_refuses_before_reading_images(tmp_path, capsys):
    """The --out check comes first: missing images are not even opened when --out is refused."""
    out = tmp_path / "r.json"
    out.write_text("{}")
    assert main(["align", "--ref-rgb", "no.png", "--ref-depth", "no.png", "--target-rgb", "no.png",
                 "--target-depth", "no.png", "--out", str(out)]) == 2
    assert "exists" in _one_error_line(capsys)


def test_align_out_into_a_dataset_folder_is_refused(tum_sequence, frame_pair, capsys):
    assert main(_align_args(frame_pair, tum_sequence / "result.json") + ["--force"]) == 2
    assert f"{tum_sequence}: is {REFUSED}" in _one_error_line(capsys)
    assert not (tum_sequence / "result.json").exists()


def test_pyramid_refuses_an_existing_png(tmp_path, frame_pair, capsys):
    (r0, d0, _, _), camera = frame_pair
    out = tmp_path / "pyr.png"
    out.write_bytes(b"precious")
    args = ["pyramid", "--rgb", str(r0), "--depth", str(d0), "--camera", camera, "--levels", "3", "--out", str(out)]
    assert main(args) == 2 and out.read_bytes() == b"precious"
    capsys.readouterr()
    assert main(args + ["--force"]) == 0
    assert out.read_bytes()[:4] == b"\x89PNG"
    assert [p.read_bytes() for p in tmp_path.glob("pyr.replaced-*.png")] == [b"precious"]


# ------------------------------------------------------------------------------- pgo / report / move aside

def test_pgo_refuses_a_dataset_folder_before_optimising(tum_sequence, capsys):
    assert main(["pgo", str(tum_sequence / "missing.g2o"), "--out", str(tum_sequence), "--force"]) == 2
    err = _one_error_line(capsys)
    assert REFUSED in err and "missing.g2o" not in err  # refused before the graph file is looked at


def test_report_refuses_a_dataset_folder(tum_sequence, tmp_path, capsys):
    assert main(["report", str(tmp_path / "a"), "--out", str(tum_sequence / "cmp")]) == 2
    assert REFUSED in _one_error_line(capsys)


def test_move_aside_never_replaces_an_earlier_aside(tmp_path):
    f = tmp_path / "r.json"
    moved = []
    for text in ("one", "two", "three"):  # same second: the names get -2, -3
        f.write_text(text)
        moved.append(move_aside(f))
    assert len(set(moved)) == 3 and [p.read_text() for p in moved] == ["one", "two", "three"]
    assert all(p.suffix == ".json" for p in moved)


def test_prepare_output_file_refuses_a_folder(tmp_path):
    with pytest.raises(RunFolderError, match="is a folder"):
        prepare_output_file(tmp_path, force=True)

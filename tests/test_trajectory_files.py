"""app/core/trajectory_files.py: the one reader per pose format, checked against the writer and by hand."""
import numpy as np
import pytest

from app.core.errors import DataError
from app.core.run_folder import write_tum
from app.core.trajectory_files import read_kitti_poses, read_pose_file, read_tum_trajectory
from factors.se3 import exp_se3

# write_tum carries 17 significant digits: a round trip is exact to double rounding
ROUND_TRIP_ATOL = 1e-12


def _poses(n: int) -> np.ndarray:
    rng = np.random.default_rng(3)
    return np.array([exp_se3(rng.normal(0.0, 0.7, 6)) for _ in range(n)])


def test_tum_written_by_write_tum_reads_back_as_the_same_poses(tmp_path):
    T = _poses(5)
    stamps = np.array([0.0, 0.1, 0.25, 0.3, 1.5])
    write_tum(tmp_path / "t.txt", stamps, T)
    st, T_back = read_pose_file(tmp_path / "t.txt")
    np.testing.assert_allclose(st, stamps, atol=ROUND_TRIP_ATOL)
    np.testing.assert_allclose(T_back, T, atol=ROUND_TRIP_ATOL)


def test_kitti_lines_written_by_hand_read_as_their_matrices(tmp_path):
    T = _poses(3)
    (tmp_path / "k.txt").write_text("".join(" ".join(repr(float(v)) for v in M[:3].ravel()) + "\n" for M in T))
    st, T_back = read_pose_file(tmp_path / "k.txt")
    assert st is None
    np.testing.assert_allclose(T_back, T, atol=ROUND_TRIP_ATOL)
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "k.txt"), T, atol=ROUND_TRIP_ATOL)


def test_a_repeated_tum_stamp_keeps_its_first_pose_and_a_decreasing_one_names_its_line(tmp_path):
    p = tmp_path / "t.txt"
    p.write_text("1.0 0 0 0 0 0 0 1\n1.0 5 0 0 0 0 0 1\n2.0 1 0 0 0 0 0 1\n")
    rows = read_tum_trajectory(p)
    assert rows[:, 0].tolist() == [1.0, 2.0] and rows[0, 1] == 0.0
    p.write_text("1.0 0 0 0 0 0 0 1\n0.5 5 0 0 0 0 0 1\n")
    with pytest.raises(DataError, match=r":2: timestamp 0.5 before"):
        read_pose_file(p)

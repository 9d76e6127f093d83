"""Evaluation layer: ATE/RPE through evo with known answers, NEES band, timing statistics, TUM files."""
import numpy as np
import pytest

from app.core.consistency import nees_band, planar_pose_nees
from app.core.trajectory_metrics import ate, planar_to_se3, rpe_per_second, step_stats
from app.core.run_folder import write_tum
from factors.se3 import exp_se3

EXACT_TOL = 1e-9          # pure arithmetic on exactly representable test trajectories
ALIGN_TOL = 1e-6          # Umeyama alignment recovers an exact rigid transform to SVD precision


def _circle(n=200, dt=0.05):
    t = np.arange(n) * dt
    poses = np.stack([3 * np.cos(0.3 * t), 2 * np.sin(0.3 * t), 0.3 * t + np.pi / 2], axis=1)
    return t, planar_to_se3(poses)


def test_ate_zero_for_identical_and_offset_known():
    t, T = _circle()
    assert ate(t, T, t, T, align="none")["rmse_m"] < EXACT_TOL
    shifted = T.copy()
    shifted[:, 0, 3] += 0.3
    shifted[:, 1, 3] -= 0.4
    assert ate(t, shifted, t, T, align="none")["rmse_m"] == pytest.approx(0.5, abs=EXACT_TOL)


def test_ate_se3_alignment_removes_rigid_transform_and_does_not_modify_input():
    t, T = _circle()
    G = exp_se3(np.array([1.0, -2.0, 0.5, 0.1, -0.2, 0.7]))
    moved = np.einsum("ij,njk->nik", G, T)
    before = moved.copy()
    res = ate(t, moved, t, T, align="se3")
    assert res["rmse_m"] < ALIGN_TOL
    np.testing.assert_array_equal(moved, before)   # evo's align() works in place: we must copy
    # without alignment: the RMS of the position differences, computed directly
    direct = np.sqrt(np.mean(np.sum((moved[:, :3, 3] - T[:, :3, 3]) ** 2, axis=1)))
    assert ate(t, moved, t, T, align="none")["rmse_m"] == pytest.approx(direct, rel=EXACT_TOL)


def test_ate_association_window():
    t, T = _circle()  # stamps 0.05 s apart
    res = ate(t + 0.015, T, t, T, align="none")   # within the 0.02 s TUM window
    assert res["matched_poses"] == len(t)
    from app.core.errors import SlamlabError
    with pytest.raises(SlamlabError, match="no matching timestamps"):  # 0.021 s and 0.029 s from the nearest
        ate(t + 0.021, T, t, T)
    with pytest.raises(SlamlabError, match="no matching timestamps"):
        ate(t + 1000.0, T, t, T)


def test_rpe_per_second_known_drift():
    # estimate drifts 0.1 m per second along x relative to ground truth: RPE trans = 0.1 m/s, rot = 0
    t = np.arange(0, 10, 0.1)
    gt = np.tile(np.eye(4), (len(t), 1, 1))
    gt[:, 1, 3] = t  # moving along y
    est = gt.copy()
    est[:, 0, 3] = 0.1 * t
    res = rpe_per_second(t, est, t, gt)
    assert res["trans_rmse_m_per_s"] == pytest.approx(0.1, rel=1e-6)
    assert res["rot_rmse_deg_per_s"] == pytest.approx(0.0, abs=1e-6)
    assert res["pairs"] == len(t) - 10


def test_step_stats_ms():
    s = step_stats(np.array([0.001, 0.002, 0.003, 0.010]))
    assert s["median"] == pytest.approx(2.5) and s["max"] == pytest.approx(10.0)
    assert step_stats(np.array([]))["median"] is None


def test_nees_known_values_and_band():
    est = np.array([[1.0, 0.0, np.pi - 0.05], [0.0, 2.0, 0.0]])
    gt = np.array([[0.0, 0.0, -np.pi + 0.05], [0.0, 0.0, 0.0]])
    covs = np.stack([np.diag([1.0, 1.0, 0.01]), np.diag([1.0, 4.0, 1.0])])
    nees = planar_pose_nees(est, gt, covs)
    # heading error wraps to -0.1 rad: 1 + 0.01/0.01 = 2 ; second: 4/4 = 1
    np.testing.assert_allclose(nees, [2.0, 1.0], atol=EXACT_TOL)
    # chi-square table: 2.5 % / 97.5 % points of 3 dof 0.2158 / 9.348; of 150 dof 117.98 / 185.80 (over 50 runs)
    lo, hi = nees_band(3, 1)
    assert lo == pytest.approx(0.2158, abs=1e-3) and hi == pytest.approx(9.348, abs=1e-3)
    lo50, hi50 = nees_band(3, 50)
    assert lo50 == pytest.approx(117.98 / 50, abs=1e-3) and hi50 == pytest.approx(185.80 / 50, abs=1e-3)


def test_tum_writer_full_precision(tmp_path):
    t, T = _circle(5)
    T[:, 0, 3] += 1e-12
    p = tmp_path / "x.tum"
    write_tum(p, t + 1305031102.175304, T)
    rows = np.loadtxt(p)
    np.testing.assert_array_equal(rows[:, 1], T[:, 0, 3])
    assert abs(rows[0, 0] - 1305031102.175304) < 1e-6
    with pytest.raises(ValueError):
        write_tum(p, t[:3], T)

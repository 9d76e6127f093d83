"""EKF-SLAM: the joint correction equals the information-form solution, state growth, prediction."""
from __future__ import annotations

import numpy as np
import pytest

from app.planar.config import EkfEstimatorConfig, GtsamBatchEstimatorConfig, PlanarNoiseConfig
from app.planar.sequence import PlanarGroundTruth, PlanarSequence, PlanarStep
from app.planar.ekf import PlanarEKF
from factors.planar import g, h, h_jacobians, landmark_from_observation, landmark_from_observation_jacobians

# Covariance-form vs information-form of one linear step: both are exact, differing only by the
# rounding of a few 3+2n-dim inversions with condition numbers ~1e4.
INFO_FORM_ATOL = 1e-9
# Bit-for-bit is expected for untouched blocks and for identical arithmetic.
EXACT = 0.0

# well-conditioned noise so that P^-1 in the reference solution is accurate
NOISE = PlanarNoiseConfig(motion_var=(0.05, 0.08, 0.01), meas_var=(0.04, 0.003), prior_var=(0.02, 0.03, 0.005))
CFG = EkfEstimatorConfig(name="ekf", kind="ekf")


def _wrap(a):
    return np.arctan2(np.sin(a), np.cos(a))  # independent of factors.planar.wrap_angle


def _ekf(capacity: int = 64) -> PlanarEKF:
    return PlanarEKF("ekf", CFG.model_copy(update={"initial_capacity": capacity}), NOISE)


def _seeded_ekf(rng: np.random.Generator, lms: np.ndarray, pose: np.ndarray, controls) -> PlanarEKF:
    ekf = _ekf()
    ekf.reset(pose)
    ekf.correct(h(pose, lms) + rng.normal(0, 0.05, lms.shape), np.arange(lms.shape[0]))
    for u in controls:
        ekf.predict(u)
    return ekf


def test_correction_equals_information_form():
    rng = np.random.default_rng(11)
    # after two 1 m steps along x the robot is near (2, 0, 0); landmark 2 sits straight behind it, so
    # its predicted and measured bearings fall on opposite sides of the +-pi seam
    lms = np.array([[4.0, 1.0], [-2.0, 3.0], [-5.0, 0.02], [1.0, -4.0], [3.0, 3.0]])
    ekf = _seeded_ekf(rng, lms, np.zeros(3), [[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    x_minus, p_minus = ekf.x, ekf.P
    ids = np.array([2, 0, 3, 4])
    truth_pose = x_minus[:3] + np.array([0.05, -0.04, -0.03])
    z = h(truth_pose, lms[ids]) + rng.normal(0, 0.002, (ids.size, 2))
    z[:, 1] = _wrap(z[:, 1])

    # independent information-form solution of the same linearised step
    slots = ekf.landmark_slots
    n = x_minus.size
    big_h = np.zeros((2 * ids.size, n))
    innov = np.zeros(2 * ids.size)
    for k, lid in enumerate(ids):
        s = slots[int(lid)]
        lm = x_minus[s : s + 2]
        hp, hl = h_jacobians(x_minus[:3], lm)
        big_h[2 * k : 2 * k + 2, :3] = hp
        big_h[2 * k : 2 * k + 2, s : s + 2] = hl
        innov[2 * k : 2 * k + 2] = z[k] - h(x_minus[:3], lm)
    innov[1::2] = _wrap(innov[1::2])
    assert np.any(np.abs(z[:, 1] - np.array([h(x_minus[:3], x_minus[slots[int(i)] : slots[int(i)] + 2])[1] for i in ids])) > np.pi), (
        "test setup: one bearing innovation should need wrapping"
    )
    r_inv = np.kron(np.eye(ids.size), np.linalg.inv(np.diag(NOISE.meas_var)))
    info = np.linalg.inv(p_minus) + big_h.T @ r_inv @ big_h
    p_plus = np.linalg.inv(info)
    x_plus = x_minus + p_plus @ big_h.T @ r_inv @ innov
    x_plus[2] = _wrap(x_plus[2])

    ekf.correct(z, ids)
    np.testing.assert_allclose(ekf.x, x_plus, atol=INFO_FORM_ATOL)
    np.testing.assert_allclose(ekf.P, p_plus, atol=INFO_FORM_ATOL)
    np.testing.assert_array_equal(ekf.P, ekf.P.T)


def test_prediction_touches_only_robot_rows_and_columns():
    rng = np.random.default_rng(5)
    lms = rng.uniform(-6, 6, (6, 2))
    ekf = _seeded_ekf(rng, lms, np.array([0.1, 0.2, 0.3]), [[0.2, 1.0, -0.1]])
    x0, p0 = ekf.x, ekf.P
    u = np.array([0.4, 1.2, -0.3])
    ekf.predict(u)
    x1, p1 = ekf.x, ekf.P
    np.testing.assert_array_equal(p1[3:, 3:], p0[3:, 3:])  # landmark-landmark block untouched
    np.testing.assert_array_equal(x1[3:], x0[3:])
    gj = np.array([[1, 0, -u[1] * np.sin(x0[2] + u[0])], [0, 1, u[1] * np.cos(x0[2] + u[0])], [0, 0, 1]])
    np.testing.assert_allclose(x1[:3], g(x0[:3], u), atol=1e-15)
    np.testing.assert_allclose(p1[:3, :3], gj @ p0[:3, :3] @ gj.T + np.diag(NOISE.motion_var), atol=1e-14)
    np.testing.assert_allclose(p1[:3, 3:], gj @ p0[:3, 3:], atol=1e-14)
    np.testing.assert_array_equal(p1[3:, :3], p1[:3, 3:].T)


def test_new_landmark_initialisation_covariance():
    ekf = _ekf()
    pose = np.array([1.0, -1.0, 0.7])
    ekf.reset(pose)
    p_rr = ekf.P
    z = np.array([[3.0, 0.4], [5.0, -2.5]])
    ekf.correct(z, np.array([7, 3]))  # both unseen: initialised, no correction
    assert ekf.landmark_slots == {7: 3, 3: 5}
    np.testing.assert_allclose(ekf.pose, pose, atol=1e-15)  # the initialising measurement is not reused
    r = np.diag(NOISE.meas_var)
    for k, s in enumerate((3, 5)):
        jp, jz = landmark_from_observation_jacobians(pose, z[k])
        np.testing.assert_allclose(ekf.x[s : s + 2], landmark_from_observation(pose, z[k]), atol=1e-15)
        np.testing.assert_allclose(ekf.P[s : s + 2, s : s + 2], jp @ p_rr @ jp.T + jz @ r @ jz.T, atol=1e-14)
        np.testing.assert_allclose(ekf.P[s : s + 2, :3], jp @ p_rr, atol=1e-15)
    jp0, _ = landmark_from_observation_jacobians(pose, z[0])
    jp1, _ = landmark_from_observation_jacobians(pose, z[1])
    np.testing.assert_allclose(ekf.P[3:5, 5:7], jp0 @ p_rr @ jp1.T, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(ekf.P) > 0)


def _late_landmark_sequence() -> tuple[PlanarSequence, PlanarGroundTruth]:
    """40 landmarks on a ring, seen 3 at a time: new ids keep appearing late, with repeats."""
    rng = np.random.default_rng(2)
    ang = np.linspace(-np.pi, np.pi, 40, endpoint=False)
    lms = np.column_stack([8 * np.cos(ang), 8 * np.sin(ang)])
    pose = np.array([0.0, 0.0, 0.0])
    steps, gt = [], [pose]
    for k in range(60):
        u = np.array([0.1, 0.3, 0.0])
        pose = g(pose, u)
        gt.append(pose)
        ids = np.array([(k // 2) % 40, (k // 2 + 7) % 40, (3 * k) % 40])
        z = h(pose, lms[ids]) + rng.normal(0, 0.01, (3, 2))
        steps.append(PlanarStep(u + rng.normal(0, 0.01, 3), ids, z))
    return (PlanarSequence("ring", steps, np.arange(61.0), np.zeros(3)),
            PlanarGroundTruth(np.array(gt), dict(enumerate(lms))))


def test_state_grows_with_late_landmarks_and_capacity_growth_is_transparent():
    seq, truth = _late_landmark_sequence()
    small, big = _ekf(capacity=1), _ekf(capacity=64)
    calls = []
    r_small = small.run(seq, on_step=lambda: calls.append(1))
    r_big = big.run(seq)
    assert len(calls) == seq.num_steps
    n = len(seq.landmark_ids)
    assert small.dim == 3 + 2 * n and small.num_landmarks == n
    assert small.capacity >= n and small.capacity < 2 * n + 1  # grew geometrically from 1
    assert sorted(r_small.landmarks) == seq.landmark_ids
    # slots are assigned in order of first appearance
    first_seen = list(dict.fromkeys(int(i) for s in seq.steps for i in s.landmark_ids))
    assert [small.landmark_slots[i] for i in first_seen] == list(range(3, 3 + 2 * n, 2))
    np.testing.assert_allclose(r_small.poses, r_big.poses, atol=EXACT)
    np.testing.assert_allclose(small.P, big.P, atol=EXACT)
    np.testing.assert_array_equal(small.P, small.P.T)  # symmetric bit for bit after 60 steps
    assert np.all(np.linalg.eigvalsh(small.P) > 0)
    assert r_small.poses.shape == (61, 3) and r_small.pose_covs.shape == (61, 3, 3)
    assert r_small.step_s.shape == (60,)  # one timed step call per step (run_estimator)
    for lid, cov in r_small.landmark_covs.items():
        assert cov.shape == (2, 2) and np.all(np.linalg.eigvalsh(cov) > 0)
        assert np.linalg.norm(r_small.landmarks[lid] - truth.landmarks[lid]) < 1.0


def test_duplicate_new_id_in_one_step_initialises_once_then_corrects():
    ekf = _ekf()
    ekf.reset(np.zeros(3))
    ekf.correct(np.array([[2.0, 0.1], [2.1, 0.12]]), np.array([4, 4]))
    assert ekf.num_landmarks == 1
    ekf_single = _ekf()
    ekf_single.reset(np.zeros(3))
    ekf_single.correct(np.array([[2.0, 0.1]]), np.array([4]))
    # the second measurement was fused: the landmark is more certain than from one observation
    assert np.trace(ekf.P[3:5, 3:5]) < np.trace(ekf_single.P[3:5, 3:5])


@pytest.mark.parametrize(
    "z,ids,match",
    [
        (np.zeros((2, 3)), np.array([0, 1]), "shape \\(M, 2\\)"),
        (np.ones((2, 2)), np.array([0]), "landmark ids must have shape"),
        (np.array([[1.0, np.nan]]), np.array([0]), "NaN"),
        (np.array([[-1.0, 0.0]]), np.array([0]), "ranges must be > 0"),
        (np.ones((1, 2)), np.array([0.5]), "integers"),
    ],
)
def test_correct_rejects_bad_input(z, ids, match):
    ekf = _ekf()
    with pytest.raises(ValueError, match=match):
        ekf.correct(z, ids)


def test_wrong_config_kind_is_rejected():
    with pytest.raises(ValueError, match="kind 'ekf'"):
        PlanarEKF("x", GtsamBatchEstimatorConfig(name="x", kind="gtsam_batch"), NOISE)


def test_in_place_blas_downdate_path_gives_the_same_filter(monkeypatch):
    """The correction's in-place syrk path (used for large states) on the same run as numpy's path."""
    import app.core.linalg as linalg

    seq, _ = _late_landmark_sequence()
    ref = _ekf(capacity=1)
    r_ref = ref.run(seq)
    monkeypatch.setattr(linalg, "SMALL_DIM", 0)  # force the BLAS path (state here is 83-dimensional)
    blas = _ekf(capacity=1)
    r_blas = blas.run(seq)
    np.testing.assert_allclose(r_blas.poses, r_ref.poses, atol=EXACT)
    np.testing.assert_allclose(blas.P, ref.P, atol=EXACT)
    np.testing.assert_array_equal(blas.P, blas.P.T)

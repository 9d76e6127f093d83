"""factors.se3 (the Lie library) and factors.gtsam_adapters against independent references.

Every ``expected`` comes from another path than the function under test: GTSAM's Rot3/Pose3
(Expmap, Logmap, AdjointMap, ExpmapDerivative, LogmapDerivative, with the [v; w] <-> [w; v]
reordering), scipy (Rotation.from_rotvec / as_rotvec / as_quat / magnitude, scipy.linalg.expm of the
hat matrix, and expm of ``[[ad, I], [0, 0]]`` whose top-right block is ``sum ad^n / (n+1)! = J_l``),
or central differences. Points: seeded random twists, angles near 0 (1e-9, 1e-5, 1e-3 rad), both
sides of the series threshold, and near pi (pi - 1e-3, pi - 1e-6).
"""
import gtsam
import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from factors import se3
from factors.gtsam_adapters import (between_factor, gaussian_noise, pose3, pose_matrix, reorder_vw_wv,
                                    twist_vw_wv)

# Closed forms vs scipy/GTSAM closed forms or expm: entries of magnitude <= ~3 agree to a few ulp
# (measured <= 3.1e-15, expm of a 12x12 block matrix near pi).
LIE_TOL = 1e-14
# log near pi, relative to the angle: quaternion/atan2 form measured <= 1e-16; the arccos-of-trace form
# was 4e-5 off at pi - 1e-6 and 8e-12 at pi - 1e-3.
LOG_REL_TOL = 1e-13
# GTSAM 4.3's own Jacobians have small-angle approximations: ExpmapDerivative differs from the expm
# series by 2.5e-14 at 1e-3 rad, Rot3/Pose3 LogmapDerivative by 4.9e-8 at pi - 1e-3 (ours: J_l^-1 J_l = I
# to 2e-16 there, and J_l matches the expm series to 3e-15).
GTSAM_JACOBIAN_TOL = 1e-13
GTSAM_LOGMAP_DERIVATIVE_TOL = 1e-7
# Central differences with step 1e-6: truncation O(h^2) ~ 1e-12, rounding ~ 1e-16 / h ~ 1e-10.
NUM_STEP = 1e-6
NUM_JAC_TOL = 1e-8
# Stacked vs one-at-a-time: the same formulas, but numpy's vectorised sin/cos may differ from the
# scalar ones in the last ulp.
BATCH_TOL = 1e-15

AXIS = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
V = np.array([0.4, -0.3, 0.7])  # translation part of the test twists [m]
ANGLES_RAD = [1e-9, 1e-5, 1e-3, 1e-2, 0.3, se3.SERIES_ANGLE_RAD * (1 - 1e-9), se3.SERIES_ANGLE_RAD,
              se3.SERIES_ANGLE_RAD * (1 + 1e-9), 2.0, np.pi - 1e-3, np.pi - 1e-6]


def _random_twists(n, seed, rot_scale=1.0):
    rng = np.random.default_rng(seed)
    xi = rng.normal(size=(n, 6))
    xi[:, 3:] *= rot_scale
    return xi


def _twists():
    """Twists at every test angle, plus seeded random ones (rotation within pi)."""
    special = [np.r_[V, a * AXIS] for a in ANGLES_RAD]
    rnd = [x for x in _random_twists(8, seed=0) if np.linalg.norm(x[3:]) < np.pi - 1e-3]
    return special + rnd


TWISTS = _twists()
IDS = [f"theta={np.linalg.norm(x[3:]):.9g}" for x in TWISTS]


def _block_expm_jl(A: np.ndarray) -> np.ndarray:
    """``sum_n A^n / (n+1)!`` as the top-right block of expm([[A, I], [0, 0]])."""
    n = len(A)
    M = np.zeros((2 * n, 2 * n))
    M[:n, :n] = A
    M[:n, n:] = np.eye(n)
    return expm(M)[:n, n:]


# ------------------------------------------------------------------------------------- SO(3)


@pytest.mark.parametrize("angle", ANGLES_RAD)
def test_exp_so3_matches_scipy_gtsam_and_expm(angle):
    w = angle * AXIS
    R = se3.exp_so3(w)
    np.testing.assert_allclose(R, Rotation.from_rotvec(w).as_matrix(), atol=LIE_TOL, rtol=0)
    np.testing.assert_allclose(R, gtsam.Rot3.Expmap(w).matrix(), atol=LIE_TOL, rtol=0)
    np.testing.assert_allclose(R, expm(se3.hat3(w)), atol=LIE_TOL, rtol=0)


@pytest.mark.parametrize("angle", ANGLES_RAD)
def test_log_so3_inverts_scipy_rotation(angle):
    w = angle * AXIS
    R = Rotation.from_rotvec(w).as_matrix()
    got = se3.log_so3(R)
    assert np.linalg.norm(got - w) <= LOG_REL_TOL * angle
    np.testing.assert_allclose(got, Rotation.from_matrix(R).as_rotvec(), atol=LOG_REL_TOL * angle, rtol=0)
    np.testing.assert_allclose(got, gtsam.Rot3.Logmap(gtsam.Rot3(R)), atol=LOG_REL_TOL * angle, rtol=0)


@pytest.mark.parametrize("angle", ANGLES_RAD)
def test_rotation_angle_near_zero_and_pi(angle):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(angle * AXIS).as_matrix()
    expected = Rotation.from_matrix(T[:3, :3]).magnitude()
    assert abs(se3.rotation_angle(T[:3, :3]) - expected) <= LOG_REL_TOL * angle
    assert se3.rotation_angle(T) == se3.rotation_angle(T[:3, :3])  # a 4x4 transform: its rotation block


@pytest.mark.parametrize("angle", ANGLES_RAD)
def test_left_jacobian_so3_matches_series_gtsam_and_differences(angle):
    w = angle * AXIS
    J = se3.left_jacobian_so3(w)
    np.testing.assert_allclose(J, _block_expm_jl(se3.hat3(w)), atol=LIE_TOL, rtol=0)
    # J_l(w) = J_r(-w), GTSAM's ExpmapDerivative is the right Jacobian
    np.testing.assert_allclose(J, gtsam.Rot3.ExpmapDerivative(-w), atol=GTSAM_JACOBIAN_TOL, rtol=0)
    np.testing.assert_allclose(se3.left_jacobian_inv_so3(w) @ J, np.eye(3), atol=LIE_TOL, rtol=0)
    np.testing.assert_allclose(se3.left_jacobian_inv_so3(w), gtsam.Rot3.LogmapDerivative(-w),
                               atol=GTSAM_LOGMAP_DERIVATIVE_TOL, rtol=0)
    num = np.zeros((3, 3))
    R0_inv = Rotation.from_rotvec(w).as_matrix().T
    for a in range(3):
        d = np.zeros(3)
        d[a] = NUM_STEP
        plus = Rotation.from_matrix(Rotation.from_rotvec(w + d).as_matrix() @ R0_inv).as_rotvec()
        minus = Rotation.from_matrix(Rotation.from_rotvec(w - d).as_matrix() @ R0_inv).as_rotvec()
        num[:, a] = (plus - minus) / (2 * NUM_STEP)
    np.testing.assert_allclose(J, num, atol=NUM_JAC_TOL, rtol=0)


def test_quaternions_match_scipy_on_every_shepperd_branch():
    # rotations whose largest of (tr R, R00, R11, R22) is each one in turn, and near pi
    rotvecs = [0.3 * AXIS, [np.pi - 1e-3, 0.01, 0.0], [0.0, np.pi - 1e-6, 0.02], [0.01, 0.0, np.pi - 1e-3],
               *_random_twists(6, seed=1)[:, 3:]]
    R = Rotation.from_rotvec(rotvecs).as_matrix()
    q = se3.rotation_to_quaternion(R)
    expected = Rotation.from_matrix(R).as_quat(canonical=True)  # x, y, z, w with w >= 0
    np.testing.assert_allclose(q, expected, atol=LIE_TOL, rtol=0)
    np.testing.assert_allclose(se3.quaternion_to_rotation(expected), R, atol=LIE_TOL, rtol=0)
    for Rk, qk in zip(R, q):  # one at a time takes the scalar branch
        np.testing.assert_allclose(se3.rotation_to_quaternion(Rk), qk, atol=BATCH_TOL, rtol=0)


# ------------------------------------------------------------------------------------- SE(3)


@pytest.mark.parametrize("xi", TWISTS, ids=IDS)
def test_exp_se3_matches_gtsam_and_expm(xi):
    T = se3.exp_se3(xi)
    np.testing.assert_allclose(T, gtsam.Pose3.Expmap(twist_vw_wv(xi)).matrix(), atol=LIE_TOL, rtol=0)
    np.testing.assert_allclose(T, expm(se3.hat(xi)), atol=LIE_TOL, rtol=0)


@pytest.mark.parametrize("xi", TWISTS, ids=IDS)
def test_log_se3_inverts_expm_and_matches_gtsam(xi):
    T = expm(se3.hat(xi))
    T[3] = [0.0, 0.0, 0.0, 1.0]
    got = se3.log_se3(T)
    np.testing.assert_allclose(got, xi, atol=LIE_TOL, rtol=0)
    np.testing.assert_allclose(got, twist_vw_wv(gtsam.Pose3.Logmap(gtsam.Pose3(T))), atol=LIE_TOL, rtol=0)


@pytest.mark.parametrize("xi", TWISTS, ids=IDS)
def test_adjoint_matches_gtsam_and_conjugation(xi):
    T = se3.exp_se3(xi)
    Ad = se3.adjoint(T)
    np.testing.assert_allclose(Ad, reorder_vw_wv(gtsam.Pose3(T).AdjointMap()), atol=LIE_TOL, rtol=0)
    for u in _random_twists(3, seed=2, rot_scale=0.5):
        np.testing.assert_allclose(expm(se3.hat(Ad @ u)), T @ expm(se3.hat(u)) @ se3.inv_se3(T),
                                   atol=10 * LIE_TOL, rtol=0)


@pytest.mark.parametrize("xi", TWISTS, ids=IDS)
def test_left_jacobian_se3_matches_series_gtsam_and_differences(xi):
    J = se3.left_jacobian_se3(xi)
    np.testing.assert_allclose(J, _block_expm_jl(se3.curly_hat(xi)), atol=LIE_TOL, rtol=0)
    # J_l(xi) = J_r(-xi); GTSAM's ExpmapDerivative is J_r in [w; v]
    np.testing.assert_allclose(J, reorder_vw_wv(gtsam.Pose3.ExpmapDerivative(twist_vw_wv(-xi))),
                               atol=GTSAM_JACOBIAN_TOL, rtol=0)
    Jinv = se3.left_jacobian_inv_se3(xi)
    np.testing.assert_allclose(Jinv @ J, np.eye(6), atol=LIE_TOL, rtol=0)
    # J_l^-1(xi) = J_r^-1(-xi) = LogmapDerivative at exp(-xi)
    gt_inv = reorder_vw_wv(gtsam.Pose3.LogmapDerivative(gtsam.Pose3.Expmap(twist_vw_wv(-xi))))
    np.testing.assert_allclose(Jinv, gt_inv, atol=GTSAM_LOGMAP_DERIVATIVE_TOL, rtol=0)
    np.testing.assert_allclose(se3.right_jacobian_inv_se3(xi), se3.left_jacobian_inv_se3(-xi), atol=0, rtol=0)
    # exp(xi + d) exp(xi)^-1 = exp(J_l d + O(d^2))
    T0_inv = np.linalg.inv(expm(se3.hat(xi)))
    num = np.zeros((6, 6))
    for a in range(6):
        d = np.zeros(6)
        d[a] = NUM_STEP
        plus = se3.log_se3(expm(se3.hat(xi + d)) @ T0_inv)
        minus = se3.log_se3(expm(se3.hat(xi - d)) @ T0_inv)
        num[:, a] = (plus - minus) / (2 * NUM_STEP)
    np.testing.assert_allclose(J, num, atol=NUM_JAC_TOL, rtol=0)


def test_curly_hat_is_the_derivative_of_the_adjoint():
    xi = np.array([0.1, -0.3, 0.2, 0.5, 0.1, -0.4])
    num = (se3.adjoint(expm(se3.hat(NUM_STEP * xi))) - se3.adjoint(expm(se3.hat(-NUM_STEP * xi)))) / (2 * NUM_STEP)
    np.testing.assert_allclose(se3.curly_hat(xi), num, atol=NUM_JAC_TOL, rtol=0)
    np.testing.assert_allclose(se3.curly_hat(xi), reorder_vw_wv(gtsam.Pose3.adjointMap(twist_vw_wv(xi))),
                               atol=LIE_TOL, rtol=0)


def test_odot_and_hat_identities():
    rng = np.random.default_rng(3)
    p = np.c_[rng.normal(size=(5, 3)), rng.uniform(0.5, 2.0, size=5)]  # homogeneous [s; lam]
    xi = rng.normal(size=(5, 6))
    lhs = np.einsum("nij,nj->ni", se3.hat(xi), p)
    np.testing.assert_allclose(lhs, np.einsum("nij,nj->ni", se3.odot(p), xi), atol=LIE_TOL, rtol=0)
    np.testing.assert_allclose(se3.vee(se3.hat(xi)), xi, atol=0, rtol=0)
    np.testing.assert_allclose(np.cross(xi[:, 3:], p[:, :3]), np.einsum("nij,nj->ni", se3.hat3(xi[:, 3:]), p[:, :3]),
                               atol=LIE_TOL, rtol=0)


def test_inverse_and_projection():
    T = se3.exp_se3(_random_twists(5, seed=4))
    np.testing.assert_allclose(se3.inv_se3(T), np.linalg.inv(T), atol=LIE_TOL, rtol=0)
    bad = T.copy()
    bad[:, :3, :3] *= 1.0 + 1e-6  # a chain of products that lost orthonormality
    P = se3.project_se3(bad)
    np.testing.assert_allclose(P[:, :3, :3] @ np.swapaxes(P[:, :3, :3], 1, 2), np.broadcast_to(np.eye(3), (5, 3, 3)),
                               atol=LIE_TOL, rtol=0)
    np.testing.assert_allclose(P, T, atol=1e-5, rtol=0)  # the nearest rotation is the unscaled one


# ---------------------------------------------------------------------------- batched == loop


def _batched_cases():
    xi = np.stack(TWISTS)[:12].reshape(2, 6, 6)  # leading dims (2, 6)
    T = se3.exp_se3(xi)
    R = T[..., :3, :3]
    w = xi[..., 3:]
    p = np.concatenate([xi[..., :3], np.ones(xi.shape[:-1] + (1,))], axis=-1)
    q = se3.rotation_to_quaternion(R)
    return [
        ("hat3", w), ("vee3", se3.hat3(w)), ("exp_so3", w), ("log_so3", R), ("rotation_angle", R),
        ("left_jacobian_so3", w), ("left_jacobian_inv_so3", w), ("rotation_to_quaternion", R),
        ("quaternion_to_rotation", q), ("hat", xi), ("vee", se3.hat(xi)), ("exp_se3", xi), ("log_se3", T),
        ("inv_se3", T), ("adjoint", T), ("curly_hat", xi), ("odot", p), ("q_matrix", xi),
        ("left_jacobian_se3", xi), ("left_jacobian_inv_se3", xi), ("right_jacobian_inv_se3", xi),
        ("project_se3", T),
    ]


@pytest.mark.parametrize("name,arg", _batched_cases(), ids=[c[0] for c in _batched_cases()])
def test_batched_equals_per_element_loop(name, arg):
    fn = getattr(se3, name)
    batched = fn(arg)
    lead = (2, 6)  # every case is a (2, 6) stack of vectors or matrices
    assert batched.shape[:2] == lead
    for idx in np.ndindex(*lead):
        np.testing.assert_allclose(batched[idx], fn(arg[idx]), atol=BATCH_TOL, rtol=0, err_msg=f"{name}{idx}")


# --------------------------------------------------------------------------------- adapters


def test_tangent_reordering_and_pose3_round_trip():
    xi = _random_twists(1, seed=5)[0]
    T = se3.exp_se3(xi)
    np.testing.assert_allclose(pose_matrix(pose3(T)), T, atol=0, rtol=0)
    np.testing.assert_array_equal(twist_vw_wv(twist_vw_wv(xi)), xi)
    np.testing.assert_array_equal(twist_vw_wv(xi), np.r_[xi[3:], xi[:3]])
    M = np.arange(36.0).reshape(6, 6)
    np.testing.assert_array_equal(reorder_vw_wv(reorder_vw_wv(M)), M)
    np.testing.assert_array_equal(reorder_vw_wv(M), M[np.ix_([3, 4, 5, 0, 1, 2], [3, 4, 5, 0, 1, 2])])
    np.testing.assert_array_equal(reorder_vw_wv(np.stack([M, 2 * M]))[1], 2 * reorder_vw_wv(M))


def test_between_factor_error_is_our_residual_norm():
    rng = np.random.default_rng(6)
    T_i, T_j = se3.exp_se3(rng.normal(size=(2, 6)))
    Z = se3.inv_se3(T_i) @ T_j @ se3.exp_se3(0.1 * rng.normal(size=6))
    A = rng.normal(size=(6, 6))
    info_vw = A @ A.T + 6 * np.eye(6)
    r = se3.log_se3(se3.inv_se3(Z) @ se3.inv_se3(T_i) @ T_j)
    values = gtsam.Values()
    values.insert(0, pose3(T_i))
    values.insert(1, pose3(T_j))
    f = between_factor(0, 1, Z, info_vw)
    assert f.error(values) == pytest.approx(0.5 * r @ info_vw @ r, rel=1e-12)
    np.testing.assert_allclose(twist_vw_wv(f.unwhitenedError(values)), r, atol=LIE_TOL, rtol=0)
    R = gaussian_noise(info_vw).R()
    np.testing.assert_allclose(reorder_vw_wv(R.T @ R), info_vw, rtol=1e-12)


@pytest.mark.parametrize("name,bad", [("exp_so3", np.zeros((3, 1))), ("exp_se3", np.zeros((6, 1))),
                                      ("hat3", np.zeros(4)), ("log_se3", np.eye(3)), ("adjoint", np.zeros((3, 4)))])
def test_wrong_trailing_shape_is_an_error(name, bad):
    # a (3, 1) column would otherwise be read as three 1-vectors
    with pytest.raises(ValueError, match="expected an array of shape"):
        getattr(se3, name)(bad)

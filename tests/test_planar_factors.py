"""Analytic Jacobians of the planar models vs central differences, including bearings near +-pi."""
from __future__ import annotations

import numpy as np
import pytest

from factors.planar import (
    g,
    h,
    h_jacobians,
    landmark_from_observation,
    landmark_from_observation_jacobians,
    motion_jacobian_control,
    motion_jacobian_pose,
    odometry_to_relative_pose,
    pose_cov_body_to_world,
    pose_cov_world_to_body,
    rot2,
    wrap_angle,
)

# Central-difference step: truncation O(EPS^2) ~ 1e-12 and rounding ~ 1e-16/EPS ~ 1e-10 balance here.
EPS = 1e-6
# Jacobian agreement: a few times the central-difference error (entries are O(1..10)).
JAC_ATOL = 1e-7


def _wrap_diff(a: np.ndarray, b: np.ndarray, angle_rows: tuple[int, ...]) -> np.ndarray:
    d = np.asarray(a, float) - np.asarray(b, float)
    for r in angle_rows:
        d[r] = wrap_angle(d[r])
    return d


def numeric_jacobian(f, x0: np.ndarray, angle_rows: tuple[int, ...] = ()) -> np.ndarray:
    """Central differences of f at x0; output rows in ``angle_rows`` are differenced modulo 2 pi."""
    x0 = np.asarray(x0, float)
    cols = []
    for k in range(x0.size):
        dx = np.zeros_like(x0)
        dx[k] = EPS
        cols.append(_wrap_diff(f(x0 + dx), f(x0 - dx), angle_rows) / (2 * EPS))
    return np.column_stack(cols)


# poses whose headings / bearings sit at the +-pi seam exercise the wrapping
POSES = [
    np.array([0.3, -1.2, 0.4]),
    np.array([2.0, 1.0, np.pi - 1e-9]),
    np.array([-1.0, 0.5, -np.pi + 1e-9]),
    np.array([0.0, 0.0, 3.0]),
]
CONTROLS = [np.array([0.1, 1.5, -0.2]), np.array([np.pi - 1e-3, 0.7, 0.3]), np.array([-2.9, 2.0, -0.4])]


@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("u", CONTROLS)
def test_motion_jacobians(pose, u):
    num_pose = numeric_jacobian(lambda p: g(p, u), pose, angle_rows=(2,))
    num_ctrl = numeric_jacobian(lambda uu: g(pose, uu), u, angle_rows=(2,))
    np.testing.assert_allclose(motion_jacobian_pose(pose, u), num_pose, atol=JAC_ATOL)
    np.testing.assert_allclose(motion_jacobian_control(pose, u), num_ctrl, atol=JAC_ATOL)


def test_motion_model_values_and_wrapping():
    pose = np.array([1.0, 2.0, 3.0])
    u = np.array([0.5, 2.0, 0.4])
    out = g(pose, u)
    np.testing.assert_allclose(out[:2], [1.0 + 2.0 * np.cos(3.5), 2.0 + 2.0 * np.sin(3.5)])
    assert -np.pi <= out[2] < np.pi
    np.testing.assert_allclose(out[2], 3.9 - 2 * np.pi)


# landmarks placed so that some bearings are within 1e-4 rad of the +-pi seam
LANDMARKS_NEAR_SEAM = [
    (np.array([0.0, 0.0, 0.0]), np.array([-3.0, 1e-4])),  # bearing ~ +pi
    (np.array([0.0, 0.0, 0.0]), np.array([-3.0, -1e-4])),  # bearing ~ -pi
    (np.array([1.0, 1.0, np.pi / 2]), np.array([1.0 + 1e-4, -4.0])),  # behind, heading pi/2
    (np.array([0.3, -1.2, 0.4]), np.array([4.0, 2.5])),
    (np.array([-2.0, 3.0, -3.1]), np.array([5.0, 3.2])),
]


@pytest.mark.parametrize("pose,lm", LANDMARKS_NEAR_SEAM)
def test_observation_jacobians(pose, lm):
    h_pose, h_lm = h_jacobians(pose, lm)
    np.testing.assert_allclose(h_pose, numeric_jacobian(lambda p: h(p, lm), pose, angle_rows=(1,)), atol=JAC_ATOL)
    np.testing.assert_allclose(h_lm, numeric_jacobian(lambda l: h(pose, l), lm, angle_rows=(1,)), atol=JAC_ATOL)


def test_bearing_is_wrapped_at_the_seam():
    assert h(np.zeros(3), np.array([-3.0, 1e-4]))[1] == pytest.approx(np.pi - 1e-4 / 3, abs=1e-9)
    assert h(np.zeros(3), np.array([-3.0, -1e-4]))[1] == pytest.approx(-np.pi + 1e-4 / 3, abs=1e-9)
    b = h(np.array([0.0, 0.0, 3.0]), np.array([-1.0, -1.0]))[1]  # atan2 = -3pi/4, minus 3 rad
    assert -np.pi <= b < np.pi
    assert b == pytest.approx(wrap_angle(-3 * np.pi / 4 - 3.0))


@pytest.mark.parametrize("pose,lm", LANDMARKS_NEAR_SEAM)
def test_inverse_observation_roundtrip_and_jacobians(pose, lm):
    z = h(pose, lm)
    np.testing.assert_allclose(landmark_from_observation(pose, z), lm, atol=1e-12)
    j_pose, j_z = landmark_from_observation_jacobians(pose, z)
    np.testing.assert_allclose(j_pose, numeric_jacobian(lambda p: landmark_from_observation(p, z), pose), atol=JAC_ATOL)
    np.testing.assert_allclose(j_z, numeric_jacobian(lambda zz: landmark_from_observation(pose, zz), z), atol=JAC_ATOL)
    # the inverse observation inverts h: J_z is the inverse of H_landmark
    _, h_lm = h_jacobians(pose, lm)
    np.testing.assert_allclose(j_z @ h_lm, np.eye(2), atol=1e-9)


def test_vectorised_forms_match_single():
    rng = np.random.default_rng(3)
    pose = np.array([0.5, -0.2, 2.9])
    lms = rng.uniform(-10, 10, (7, 2))
    zs = h(pose, lms)
    hp, hl = h_jacobians(pose, lms)
    jp, jz = landmark_from_observation_jacobians(pose, zs)
    assert zs.shape == (7, 2) and hp.shape == (7, 2, 3) and hl.shape == (7, 2, 2)
    for i in range(7):
        np.testing.assert_array_equal(zs[i], h(pose, lms[i]))
        np.testing.assert_array_equal(hp[i], h_jacobians(pose, lms[i])[0])
        np.testing.assert_array_equal(hl[i], h_jacobians(pose, lms[i])[1])
        np.testing.assert_array_equal(jp[i], landmark_from_observation_jacobians(pose, zs[i])[0])
        np.testing.assert_array_equal(jz[i], landmark_from_observation_jacobians(pose, zs[i])[1])
    np.testing.assert_allclose(landmark_from_observation(pose, zs), lms, atol=1e-12)


def test_wrap_angle_half_open_interval():
    a = np.array([np.pi, -np.pi, 3 * np.pi, -3 * np.pi, 0.0, 7.0, -np.pi - 1e-17])
    w = wrap_angle(a)
    assert np.all(w >= -np.pi) and np.all(w < np.pi)
    np.testing.assert_allclose(w[:5], [-np.pi, -np.pi, -np.pi, -np.pi, 0.0])
    np.testing.assert_allclose(w[5], 7.0 - 2 * np.pi)
    assert isinstance(wrap_angle(4.0), float)


def test_odometry_to_relative_pose_composes_to_g():
    pose = np.array([1.0, -2.0, 2.5])
    u = np.array([0.7, 1.3, -0.2])
    rel = odometry_to_relative_pose(u)
    composed = np.r_[pose[:2] + rot2(pose[2]) @ rel[:2], wrap_angle(pose[2] + rel[2])]
    np.testing.assert_allclose(composed, g(pose, u), atol=1e-12)


def test_pose_cov_rotation_roundtrip():
    a = np.array([[0.3, 0.05, 0.01], [0.05, 0.1, -0.02], [0.01, -0.02, 0.04]])
    w = pose_cov_body_to_world(a, 0.8)
    np.testing.assert_allclose(pose_cov_world_to_body(w, 0.8), a, atol=1e-15)
    np.testing.assert_allclose(w[2, 2], a[2, 2])
    np.testing.assert_allclose(w[:2, :2], rot2(0.8) @ a[:2, :2] @ rot2(0.8).T)


@pytest.mark.parametrize(
    "call,match",
    [
        (lambda: g(np.zeros(2), np.zeros(3)), "pose must have shape"),
        (lambda: g(np.array([0.0, np.nan, 0.0]), np.zeros(3)), "pose contains NaN"),
        (lambda: g(np.zeros(3), np.zeros(4)), "odometry u must have shape"),
        (lambda: h(np.zeros(3), np.zeros((3, 3))), "landmark must have shape"),
        (lambda: h_jacobians(np.zeros(3), np.zeros(2)), "coincides"),
        (lambda: landmark_from_observation(np.zeros(3), np.array([-0.1, 0.0])), "range must be > 0"),
    ],
)
def test_bad_inputs_raise_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# ------------------------------------------------------------------ the graph's form of the same models
def _body_to_world_columns(theta: float) -> np.ndarray:
    """d(Pose2 tangent) -> d(world x, y, theta): a Pose2 retract moves the position by R(theta) v_xy."""
    j = np.eye(3)
    j[:2, :2] = rot2(theta)
    return j


@pytest.mark.parametrize("pose,lm", LANDMARKS_NEAR_SEAM)
def test_graph_bearing_range_factor_is_h(pose, lm):
    """The smoothers' BearingRangeFactor2D (factors.planar.gtsam_bearing_range_factor) is the EKF's h: its
    error is minus the wrapped innovation in (bearing, range) order and its Jacobians are h's, rows swapped,
    pose columns in the body tangent — at a measurement off the prediction (error not zero)."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    from factors.planar import gtsam_bearing_range_factor

    z = h(pose, lm) + np.array([0.07, -0.05])
    z[1] = wrap_angle(z[1])
    f = gtsam_bearing_range_factor(X(0), L(0), z, gtsam.noiseModel.Unit.Create(2))
    vals = gtsam.Values()
    vals.insert(X(0), gtsam.Pose2(*pose))
    vals.insert(L(0), np.asarray(lm, float))
    innov = z - h(pose, lm)
    innov[1] = wrap_angle(innov[1])
    np.testing.assert_allclose(f.unwhitenedError(vals), -innov[[1, 0]], atol=1e-12)
    a = f.linearize(vals).jacobian()[0]  # unit noise: whitened == unwhitened; columns X(0) then L(0)
    h_pose, h_lm = h_jacobians(pose, lm)
    np.testing.assert_allclose(a[:, :3], h_pose[[1, 0]] @ _body_to_world_columns(pose[2]), atol=1e-9)
    np.testing.assert_allclose(a[:, 3:], h_lm[[1, 0]], atol=1e-9)


@pytest.mark.parametrize("pose", POSES)
@pytest.mark.parametrize("u", CONTROLS)
def test_graph_odometry_factor_is_g(pose, u):
    """The smoothers' BetweenFactorPose2 (factors.planar.gtsam_odometry_factor) vanishes exactly at
    X_j = g(X_i, u), and its Jacobian in X_i, in world coordinates, is -blkdiag(R_j^T, 1) G."""
    import gtsam
    from gtsam.symbol_shorthand import X

    from factors.planar import gtsam_odometry_factor

    f = gtsam_odometry_factor(X(0), X(1), u, gtsam.noiseModel.Unit.Create(3))
    xj = g(pose, u)
    vals = gtsam.Values()
    vals.insert(X(0), gtsam.Pose2(*pose))
    vals.insert(X(1), gtsam.Pose2(*xj))
    np.testing.assert_allclose(f.unwhitenedError(vals), 0.0, atol=1e-12)
    a = f.linearize(vals).jacobian()[0]
    world_i = a[:, :3] @ np.linalg.inv(_body_to_world_columns(pose[2]))
    expect = -_body_to_world_columns(xj[2]).T @ motion_jacobian_pose(pose, u)
    np.testing.assert_allclose(world_i, expect, atol=1e-9)

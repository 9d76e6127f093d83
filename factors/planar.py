"""Planar motion and range-bearing observation models with analytic Jacobians (pure numpy).

Shared by the numpy EKF and the GTSAM graphs so both estimate with one model (exercise 4.1).

Conventions
-----------
* pose ``[x_m, y_m, theta_rad]``: robot position in the world frame and heading (world x-axis to
  robot x-axis, counter-clockwise positive), theta wrapped to [-pi, pi).
* control ``u = [r1_rad, t_m, r2_rad]`` (Freiburg order): rotate by r1, drive t metres along the new
  heading, rotate by r2.
* landmark ``[lx_m, ly_m]`` in the world frame.
* observation ``z = [range_m, bearing_rad]``; bearing measured in the robot frame from the robot x-axis,
  wrapped to [-pi, pi).
* Pose covariances are in the world-additive ``(x, y, theta)`` coordinates (the EKF's convention).

Functions named ``*_jacobian*`` return derivatives of the output with respect to the named input, rows
ordered like the output and columns like the input. The observation functions accept one landmark
(shape ``(2,)``) or M landmarks at once (shape ``(M, 2)``, outputs gain a leading M axis).
Derivations: ``docs/planar_models.md``.
"""
from __future__ import annotations

import numpy as np

TWO_PI = 2.0 * np.pi


# --------------------------------------------------------------------------------------- validation
def _finite_array(a: object, shape: tuple[int | None, ...], what: str) -> np.ndarray:
    """``a`` as a float array of ``shape`` (None = any length), finite; ValueError naming ``what``."""
    arr = np.asarray(a, dtype=float)
    if arr.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, arr.shape)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{what} must have shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{what} contains NaN or inf: {arr!r}")
    return arr


def as_pose(pose: object, what: str = "pose") -> np.ndarray:
    """Validate a planar pose ``[x_m, y_m, theta_rad]``; returns a float (3,) array."""
    return _finite_array(pose, (3,), what)


def as_control(u: object, what: str = "odometry u") -> np.ndarray:
    """Validate a control ``[r1_rad, t_m, r2_rad]``; returns a float (3,) array."""
    return _finite_array(u, (3,), what)


def _as_points(a: object, what: str) -> tuple[np.ndarray, bool]:
    """(M, 2) array and whether the input was a single (2,) vector."""
    arr = np.asarray(a, dtype=float)
    single = arr.ndim == 1
    arr2 = _finite_array(arr[None, :] if single else arr, (None, 2), what)
    return arr2, single


# ------------------------------------------------------------------------------------------ angles
def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap angle(s) in radians to [-pi, pi). Works element-wise on arrays."""
    w = np.mod(np.asarray(a, dtype=float) + np.pi, TWO_PI) - np.pi
    # mod can round (-pi - tiny) up to exactly +pi; keep the half-open interval
    w = np.where(w >= np.pi, w - TWO_PI, w)
    return float(w) if np.ndim(w) == 0 else w


def rot2(theta_rad: float) -> np.ndarray:
    """2x2 rotation matrix R(theta) mapping body-frame vectors into the world frame."""
    c, s = np.cos(theta_rad), np.sin(theta_rad)
    return np.array([[c, -s], [s, c]])


# ------------------------------------------------------------------------------------------ motion
def motion_jacobians_fast(p: np.ndarray, r1: float, t: float, r2: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`g` and :func:`motion_jacobian_pose` in one pass, no validation (the EKF's prediction).

    Returns ``(g(p, u), G)`` with ``G = d g / d pose`` (3x3): identity plus the heading column
    ``(-t sin(th + r1), t cos(th + r1), 1)``.
    """
    a = p[2] + r1
    c, s = np.cos(a), np.sin(a)
    new = np.array([p[0] + t * c, p[1] + t * s, wrap_angle(p[2] + r1 + r2)])
    jac = np.array([[1.0, 0.0, -t * s], [0.0, 1.0, t * c], [0.0, 0.0, 1.0]])
    return new, jac


def g(pose: object, u: object) -> np.ndarray:
    """Odometry motion model: pose_{t} = pose_{t-1} + (t cos(th+r1), t sin(th+r1), r1+r2), th wrapped.

    pose ``[x_m, y_m, theta_rad]`` (world), u ``[r1_rad, t_m, r2_rad]``. Returns the new pose (3,).
    """
    p = as_pose(pose)
    r1, t, r2 = as_control(u)
    return motion_jacobians_fast(p, r1, t, r2)[0]


def motion_jacobian_pose(pose: object, u: object) -> np.ndarray:
    """d g / d pose (3x3) at ``(pose, u)``: identity plus the heading column."""
    p = as_pose(pose)
    r1, t, r2 = as_control(u)
    return motion_jacobians_fast(p, r1, t, r2)[1]


def motion_jacobian_control(pose: object, u: object) -> np.ndarray:
    """d g / d u (3x3), columns ``(r1_rad, t_m, r2_rad)``."""
    p = as_pose(pose)
    r1, t, _ = as_control(u)
    a = p[2] + r1
    c, s = np.cos(a), np.sin(a)
    return np.array([[-t * s, c, 0.0], [t * c, s, 0.0], [1.0, 0.0, 1.0]])


def odometry_to_relative_pose(u: object) -> np.ndarray:
    """The control ``[r1, t, r2]`` as a relative pose ``[dx_m, dy_m, dtheta_rad]`` in the frame of the
    start pose: ``(t cos r1, t sin r1, wrap(r1 + r2))`` — so that ``pose_i (+) rel == g(pose_i, u)``."""
    r1, t, r2 = as_control(u)
    return np.array([t * np.cos(r1), t * np.sin(r1), wrap_angle(r1 + r2)])


# ------------------------------------------------------------------------------------- observation
def h_fast(p: np.ndarray, lm: np.ndarray) -> np.ndarray:
    """:func:`h` for hot loops: no validation, pose (3,) and landmarks (M, 2) only -> (M, 2)."""
    d = lm - p[:2]
    return np.column_stack([np.hypot(d[:, 0], d[:, 1]), wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - p[2])])


def h_jacobians_fast(p: np.ndarray, lm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`h_jacobians` for hot loops: no input validation, (M, 2) landmarks only."""
    d = lm - p[:2]
    q = d[:, 0] ** 2 + d[:, 1] ** 2
    if np.any(q <= 0.0):
        raise ValueError("range-bearing Jacobian undefined: a landmark coincides with the robot position")
    r = np.sqrt(q)
    m = lm.shape[0]
    h_l = np.empty((m, 2, 2))
    h_l[:, 0, 0] = d[:, 0] / r
    h_l[:, 0, 1] = d[:, 1] / r
    h_l[:, 1, 0] = -d[:, 1] / q
    h_l[:, 1, 1] = d[:, 0] / q
    h_p = np.zeros((m, 2, 3))
    h_p[:, :, :2] = -h_l
    h_p[:, 1, 2] = -1.0
    return h_p, h_l


def h(pose: object, landmark: object) -> np.ndarray:
    """Range-bearing observation of landmark(s) from ``pose``.

    Returns ``[range_m, bearing_rad]`` with bearing = wrap(atan2(ly - y, lx - x) - theta) in the robot
    frame; shape (2,) for one landmark (2,) or (M, 2) for M landmarks (M, 2).
    """
    p = as_pose(pose)
    lm, single = _as_points(landmark, "landmark")
    out = h_fast(p, lm)
    return out[0] if single else out


def h_jacobians(pose: object, landmark: object) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`h`: ``(H_pose, H_landmark)``.

    One landmark: (2, 3) and (2, 2); M landmarks: (M, 2, 3) and (M, 2, 2). Rows ``(range, bearing)``,
    H_pose columns ``(x, y, theta)``, H_landmark columns ``(lx, ly)``. Note H_pose[:, :2] = -H_landmark.
    Raises ValueError if a landmark coincides with the robot (range 0, bearing undefined).
    """
    p = as_pose(pose)
    lm, single = _as_points(landmark, "landmark")
    h_p, h_l = h_jacobians_fast(p, lm)
    return (h_p[0], h_l[0]) if single else (h_p, h_l)


# ----------------------------------------------------------------------------- inverse observation
def _check_ranges(z: np.ndarray) -> None:
    if np.any(z[:, 0] <= 0.0):
        raise ValueError(f"observation range must be > 0 m, got {z[z[:, 0] <= 0.0, 0].tolist()}")


def landmark_from_observation_fast(p: np.ndarray, z: np.ndarray) -> np.ndarray:
    """:func:`landmark_from_observation` without validation, (M, 2) observations only."""
    a = p[2] + z[:, 1]
    return np.column_stack([p[0] + z[:, 0] * np.cos(a), p[1] + z[:, 0] * np.sin(a)])


def landmark_from_observation_jacobians_fast(
    p: np.ndarray, z: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`landmark_from_observation_jacobians` without validation, (M, 2) observations only."""
    a = p[2] + z[:, 1]
    c, s = np.cos(a), np.sin(a)
    r = z[:, 0]
    m = z.shape[0]
    j_p = np.zeros((m, 2, 3))
    j_p[:, 0, 0] = 1.0
    j_p[:, 1, 1] = 1.0
    j_p[:, 0, 2] = -r * s
    j_p[:, 1, 2] = r * c
    j_z = np.empty((m, 2, 2))
    j_z[:, 0, 0] = c
    j_z[:, 0, 1] = -r * s
    j_z[:, 1, 0] = s
    j_z[:, 1, 1] = r * c
    return j_p, j_z


def landmark_from_observation(pose: object, z: object) -> np.ndarray:
    """Inverse observation: the world position ``(x + r cos(th + b), y + r sin(th + b))`` of the
    landmark seen at ``z = [range_m, bearing_rad]`` from ``pose``. (2,) -> (2,), (M, 2) -> (M, 2).
    Raises ValueError for a non-positive range."""
    p = as_pose(pose)
    zz, single = _as_points(z, "observation z")
    _check_ranges(zz)
    out = landmark_from_observation_fast(p, zz)
    return out[0] if single else out


def landmark_from_observation_jacobians(pose: object, z: object) -> tuple[np.ndarray, np.ndarray]:
    """Jacobians of :func:`landmark_from_observation`: ``(J_pose, J_z)``, (2, 3) and (2, 2) for one
    observation or (M, 2, 3) and (M, 2, 2) for M; J_z columns ``(range, bearing)``."""
    p = as_pose(pose)
    zz, single = _as_points(z, "observation z")
    _check_ranges(zz)
    j_p, j_z = landmark_from_observation_jacobians_fast(p, zz)
    return (j_p[0], j_z[0]) if single else (j_p, j_z)


# ------------------------------------------------------------------------------ the graph's form
# The GTSAM smoothers express the same two models as factors. gtsam is imported inside the functions:
# the numpy EKF imports this module and must not pay for gtsam.
def gtsam_odometry_factor(key_i: int, key_j: int, u: object, noise_model):
    """:func:`g` as a ``BetweenFactorPose2(X_i, X_j)``: the control as the relative pose
    :func:`odometry_to_relative_pose`, so the factor's error is zero exactly at ``X_j = g(X_i, u)``."""
    import gtsam

    rel = odometry_to_relative_pose(u)
    return gtsam.BetweenFactorPose2(key_i, key_j, gtsam.Pose2(float(rel[0]), float(rel[1]), float(rel[2])),
                                    noise_model)


def gtsam_bearing_range_factor(pose_key: int, landmark_key: int, z: object, noise_model):
    """:func:`h` as a ``BearingRangeFactor2D``: measurement ``(Rot2(bearing), range)`` of ``z = [range_m,
    bearing_rad]``. Its error is ``(wrap(b_hat - b), r_hat - r)``, i.e. minus the EKF innovation in
    GTSAM's (bearing, range) order, and its Jacobians are :func:`h_jacobians` with the rows swapped and
    the pose columns in the Pose2 body-frame tangent (tested in tests/test_planar_factors.py)."""
    import gtsam

    rng, brg = (float(v) for v in np.asarray(z, dtype=float).reshape(2))
    return gtsam.BearingRangeFactor2D(pose_key, landmark_key, gtsam.Rot2(brg), rng, noise_model)


# ------------------------------------------------------------------------- covariance frame change
def pose_cov_body_to_world(cov_body: object, theta_rad: float) -> np.ndarray:
    """Rotate a 3x3 pose covariance from GTSAM's Pose2 tangent (body-frame translation, theta) into
    world-additive ``(x, y, theta)``: ``J cov J^T`` with ``J = blkdiag(R(theta), 1)``."""
    c = _finite_array(cov_body, (3, 3), "pose covariance")
    j = np.eye(3)
    j[:2, :2] = rot2(theta_rad)
    return j @ c @ j.T


def pose_cov_world_to_body(cov_world: object, theta_rad: float) -> np.ndarray:
    """Inverse of :func:`pose_cov_body_to_world`: ``J^T cov J`` with ``J = blkdiag(R(theta), 1)``."""
    c = _finite_array(cov_world, (3, 3), "pose covariance")
    j = np.eye(3)
    j[:2, :2] = rot2(theta_rad)
    return j.T @ c @ j

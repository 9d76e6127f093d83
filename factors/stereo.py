"""Stereo-camera observation model of the ECE 276A visual-inertial SLAM report, vectorised over points.

Model (report eq. 17/18, with the stereo matrix's third row corrected to ``[fsu, 0, cu, -fsu*b]``)::

    z = K_s @ pi(T_c_w @ m_h),   K_s = [[fsu, 0, cu, 0],
                                        [0, fsv, cv, 0],
                                        [fsu, 0, cu, -fsu*b],
                                        [0, fsv, cv, 0]],
    pi(q) = q / q[2],            z = (uL, vL, uR, vR) in pixels,

with ``m_h = [m; 1]`` the homogeneous world point and ``T_c_w = T_c_i @ T_i_w``.

The pose is the IMU pose ``T_w_i`` (IMU -> world); :func:`stereo_observation` gives the Jacobians for the
two pose errors of the EKF (:mod:`app.vislam.ekf`), ``pose_error``:

- ``"report"``: ``delta = [v; w]`` (6,) is a LEFT perturbation of the inverse pose,
  ``T_i_w = exp(hat(delta)) @ mean(T_i_w)``, the same as a right perturbation of ``T_w_i`` with the
  opposite sign, ``T_w_i = mean(T_w_i) @ exp(-hat(delta))``; the landmark error is additive in the world,
  ``m = mean(m) + dm``. The report's pose Jacobian then holds literally,
  ``dz/ddelta = K_s dpi/dq(T_c_w m_h) T_c_i odot(T_i_w m_h)``, and so does its prediction
  ``Sigma' = exp(-tau curly_hat(u)) Sigma exp(-tau curly_hat(u))^T + W`` (the sign of delta does not
  change a covariance): covariances of a body-frame (right) perturbation of ``T_w_i``.
- ``"invariant"`` (right-invariant, world frame): ``T_w_i = exp(hat(xi)) @ mean(T_w_i)`` with
  ``xi = [rho; theta]``, and the landmark error is coupled to the pose's rotation,
  ``m = exp(theta) mean(m) + dm ~ mean(m) + theta x mean(m) + dm``. The camera point then depends on
  ``rho`` and ``dm`` only: ``dz/drho = -dz/dm``, ``dz/dtheta = 0`` (exactly, not to first order).

Either way ``dz/dm = K_s dpi/dq(q) T_c_w P^T`` (report eq. 19). A landmark parametrised by a state ``y``
with ``m = m(y)`` chains it: ``dz/dy = dz/dm dm/dy``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factors.se3 import hat3, inv_se3, odot

POSE_ERRORS = ("invariant", "report")


@dataclass(frozen=True)
class StereoCalib:
    """Rectified stereo pair: left-camera intrinsics (pixels) and baseline (metres, right camera at +x)."""

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    baseline_m: float

    @property
    def K_s(self) -> np.ndarray:
        return stereo_matrix(self.fx_px, self.fy_px, self.cx_px, self.cy_px, self.baseline_m)

    @classmethod
    def from_K(cls, K: np.ndarray, baseline_m: float) -> StereoCalib:
        K = np.asarray(K, dtype=float)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), float(baseline_m))


def stereo_matrix(fsu: float, fsv: float, cu: float, cv: float, b_m: float) -> np.ndarray:
    """4x4 stereo projection matrix ``K_s`` (pixels; ``b_m`` in metres)."""
    return np.array(
        [
            [fsu, 0.0, cu, 0.0],
            [0.0, fsv, cv, 0.0],
            [fsu, 0.0, cu, -fsu * b_m],
            [0.0, fsv, cv, 0.0],
        ]
    )


def homogeneous(p: np.ndarray) -> np.ndarray:
    """(N, 3) -> (N, 4) with a trailing 1."""
    p = np.atleast_2d(np.asarray(p, dtype=float))
    return np.hstack([p, np.ones((p.shape[0], 1))])


def pi(q: np.ndarray) -> np.ndarray:
    """Projection ``q / q_3`` (third component, index 2) of (N, 4) homogeneous camera points."""
    q = np.atleast_2d(q)
    return q / q[:, 2:3]


def dpi_dq(q: np.ndarray) -> np.ndarray:
    """(N, 4, 4) Jacobian of :func:`pi`: ``(I - pi(q) e3^T) / q_3``."""
    q = np.atleast_2d(q)
    n = q.shape[0]
    J = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
    J[:, :, 2] -= q / q[:, 2:3]
    return J / q[:, 2, None, None]


def project(K_s: np.ndarray, T_c_w: np.ndarray, m_w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted stereo pixels of world points: the one projection of slamlab's stereo model (simulator,
    EKF, the graphs' gating). Returns ``(z (N, 4), q (N, 4))``, q = homogeneous camera point; a point with
    camera depth ``q_3 <= 0`` has no image: its row of z is NaN."""
    q = homogeneous(m_w) @ np.asarray(T_c_w).T
    front = q[:, 2:3] > 0
    return pi(np.where(front, q, np.nan)) @ K_s.T, q


def stereo_observation(K_s: np.ndarray, T_c_i: np.ndarray, T_w_i: np.ndarray, m_w: np.ndarray,
                       pose_error: str = "invariant") -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Predicted pixels of world points seen from the IMU pose ``T_w_i`` and their Jacobians.

    Returns ``z (N, 4)``, ``H_pose (N, 4, 6)`` wrt the pose error of ``pose_error`` (module docstring),
    ``H_m (N, 4, 3)`` wrt the world point, and ``front (N,)`` (camera depth > 0). Rows not in front are NaN.
    """
    if pose_error not in POSE_ERRORS:
        raise ValueError(f"pose_error must be one of {POSE_ERRORS}, got {pose_error!r}")
    T_i_w = inv_se3(np.asarray(T_w_i))
    T_c_w = np.asarray(T_c_i) @ T_i_w
    z, q = project(K_s, T_c_w, m_w)
    front = q[:, 2] > 0
    qs = np.where(front[:, None], q, np.nan)
    Kd = K_s @ dpi_dq(qs)
    H_m = Kd @ T_c_w[:, :3]
    if pose_error == "invariant":
        # p_i = T_i_w exp(-xi) exp(theta) m ~ T_i_w (m - rho): no theta term
        H_pose = np.zeros((len(z), 4, 6))
        H_pose[:, :, :3] = -H_m
    else:
        p_i = homogeneous(m_w) @ T_i_w.T
        H_pose = Kd @ np.asarray(T_c_i) @ odot(p_i)  # the report's odot form
    return z, H_pose, H_m, front


STEREO_ROWS = ("left", "mean")
# the measurement models of a rectified stereo observation (config key noise.stereo_row): 3 numbers
# (uL, v, uR) with v = vL ("left") or (vL + vR) / 2 ("mean"), or the 4 numbers as independent ("both")
STEREO_ROW_MODELS = ("left", "mean", "both")


def stereo_rows(row: str) -> np.ndarray:
    """The (m, 4) linear map ``A`` from ``z = (uL, vL, uR, vR)`` to the measurement of model ``row``:
    ``"left"`` (uL, vL, uR), ``"mean"`` (uL, (vL + vR) / 2, uR), ``"both"`` the identity (4 numbers).

    With independent pixel sigma ``sigma_px`` on each of the 4 numbers the measurement's noise covariance is
    ``sigma_px^2 A A^T`` (diagonal: ``"mean"``'s v has sigma_px^2 / 2); its prediction is ``A z_hat`` and its
    Jacobians ``A H``. ``"mean"`` and ``"both"`` carry the same information (the model predicts vL = vR);
    ``"left"`` drops vR's -- the right weight when the two rows' errors are one number (the ECE 276A files:
    vL - vR has std 0.35-0.40 px, docs/vislam_real_drives.md)."""
    if row not in STEREO_ROW_MODELS:
        raise ValueError(f"stereo row model must be one of {STEREO_ROW_MODELS}, got {row!r}")
    if row == "both":
        return np.eye(4)
    if row == "left":
        return np.eye(4)[:3]
    return np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.5, 0.0, 0.5], [0.0, 0.0, 1.0, 0.0]])


def _variance_px2(sigma_px: float) -> np.float64:
    """``sigma_px^2`` as a numpy float: a sigma whose square overflows (1e300) is an infinite variance, i.e. a
    measurement without weight (the runs flag it), not Python's OverflowError."""
    with np.errstate(over="ignore"):
        return np.float64(sigma_px) ** 2


def stereo_row_variances_px2(sigma_px: float, row: str) -> np.ndarray:
    """(m,) noise variances [px^2] of the measurement ``stereo_rows(row) @ z``: ``diag(sigma_px^2 A A^T)``
    (A A^T is diagonal for every model)."""
    A = stereo_rows(row)
    return _variance_px2(sigma_px) * np.einsum("ij,ij->i", A, A)


def stereo_pixel_covariance_px2(sigma_px: float, row: str) -> np.ndarray:
    """(4, 4) covariance [px^2] of the 4-number observation ``z`` under model ``row``: ``sigma_px^2 I`` for
    ``"mean"`` / ``"both"`` (independent rows), and for ``"left"`` one row error shared by vL and vR
    (``Cov(vL, vR) = sigma_px^2``), so that a function of both rows (the inverse-depth beta of their mean)
    gets the variance of ONE row number. ``A C A^T`` is the measurement covariance of every model."""
    C = _variance_px2(sigma_px) * np.eye(4)
    if row == "left":
        C[1, 3] = C[3, 1] = _variance_px2(sigma_px)
    return C


def three_number_measurement(z: np.ndarray, sigma_px: float, row: str = "mean") -> tuple[np.ndarray, np.ndarray]:
    """The ``(uL, uR, v)`` measurement (N, 3) and its sigmas (3,) [px] of a 3-number rectified stereo factor
    (GTSAM's StereoPoint2) from 4-number observations ``z = (uL, vL, uR, vR)`` (N, 4) with independent pixel
    sigma ``sigma_px`` on each number: :func:`stereo_rows`' measurement, reordered.

    The model predicts ``vL = vR`` (rows 2 and 4 of ``K_s`` are equal), so the two row measurements carry
    exactly the information of their mean with sigma ``sigma_px / sqrt(2)``: ``row = "mean"`` gives the factor
    the information matrix of the 4-number model, its squared whitened residual differing from the
    4-number one by the constant ``(vL - vR)^2 / (2 sigma_px^2)`` only. ``"left"``: ``vL`` alone with
    ``sigma_px`` (vR's information dropped) -- the right weight when the two rows' errors are one number (the
    ECE 276A files: vL - vR has std 0.35-0.40 px, docs/vislam_real_drives.md).
    """
    if row not in STEREO_ROWS:
        raise ValueError(f"row must be one of {STEREO_ROWS}, got {row!r}")
    z = np.atleast_2d(np.asarray(z, dtype=float))
    order = [0, 2, 1]  # (uL, v, uR) -> (uL, uR, v)
    return (z @ stereo_rows(row).T)[:, order], np.sqrt(stereo_row_variances_px2(sigma_px, row))[order]


def triangulate(calib: StereoCalib, z: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) from stereo pixels (N, 4); inverse of projection for ``vL == vR``.

    Uses ``uL, vL, uR`` (``vR`` is redundant in a rectified pair). A non-positive disparity ``uL - uR``
    has no point in front of the pair: its row is NaN (an invalid match to filter, not a warning).
    """
    z = np.atleast_2d(np.asarray(z, dtype=float))
    disparity_px = z[:, 0] - z[:, 2]
    valid = disparity_px > 0
    depth_m = np.divide(calib.fx_px * calib.baseline_m, disparity_px, out=np.full(len(z), np.nan), where=valid)
    x = (z[:, 0] - calib.cx_px) * depth_m / calib.fx_px
    y = (z[:, 1] - calib.cy_px) * depth_m / calib.fy_px
    return np.stack([x, y, depth_m], axis=1)


def triangulate_jacobian(calib: StereoCalib, z: np.ndarray) -> np.ndarray:
    """(N, 3, 4) Jacobian of :func:`triangulate` wrt ``(uL, vL, uR, vR)`` (zero column for vR)."""
    z = np.atleast_2d(np.asarray(z, dtype=float))
    fx, fy, cx, cy, b = calib.fx_px, calib.fy_px, calib.cx_px, calib.cy_px, calib.baseline_m
    d = z[:, 0] - z[:, 2]
    depth = fx * b / d
    dD_duL = -fx * b / d**2
    dD_duR = fx * b / d**2
    n = z.shape[0]
    J = np.zeros((n, 3, 4))
    J[:, 2, 0] = dD_duL
    J[:, 2, 2] = dD_duR
    ux = (z[:, 0] - cx) / fx
    vy = (z[:, 1] - cy) / fy
    J[:, 0, 0] = depth / fx + ux * dD_duL
    J[:, 0, 2] = ux * dD_duR
    J[:, 1, 0] = vy * dD_duL
    J[:, 1, 1] = depth / fy
    J[:, 1, 2] = vy * dD_duR
    return J


def landmark_from_stereo(
    calib: StereoCalib, T_w_c: np.ndarray, z: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) and d m_w / d z (N, 3, 4) from stereo pixels seen by a camera at ``T_w_c``."""
    p_c = triangulate(calib, z)
    R_w_c = np.asarray(T_w_c)[:3, :3]
    m_w = p_c @ R_w_c.T + np.asarray(T_w_c)[:3, 3]
    return m_w, R_w_c @ triangulate_jacobian(calib, z)


def landmark_pose_jacobian(T_w_i: np.ndarray, p_i: np.ndarray, pose_error: str = "report") -> np.ndarray:
    """(N, 3, 6) d(landmark error) / d(pose error) of a new landmark ``m_w = T_w_i p_i`` (IMU point p_i fixed).

    ``"report"``: ``T_w_i = mean @ exp(-hat(delta))`` gives ``m_w ~ mean (p_i - odot(p_i) delta)``, i.e.
    ``-R_w_i [I, -hat3(p_i)]`` (the landmark error is ``dm``). ``"invariant"``: ``exp(xi) T p_i
    = exp(theta) m + J_l(theta) rho``, so the coupled landmark error ``dm = m - exp(theta) mean(m)`` is
    ``rho`` to first order: ``[I, 0]``.
    """
    if pose_error not in POSE_ERRORS:
        raise ValueError(f"pose_error must be one of {POSE_ERRORS}, got {pose_error!r}")
    p_i = np.atleast_2d(p_i)
    n = p_i.shape[0]
    J = np.zeros((n, 3, 6))
    if pose_error == "invariant":
        J[:, :, :3] = np.eye(3)
        return J
    R = np.asarray(T_w_i)[:3, :3]
    J[:, :, :3] = -R
    J[:, :, 3:] = R @ hat3(p_i[:, :3])
    return J


# ---------------------------------------------------------------------------------------------------
# Anchored inverse-depth landmarks (EKF ``landmark_param = "inverse_depth"``).
# A landmark is ``y = [alpha, beta, rho]`` in an anchor camera frame ``(R_a, t_a)`` (world <- anchor):
#     m_w = t_a + R_a [alpha, beta, 1] / rho,
# alpha, beta the normalised image coordinates, rho = 1 / depth. A rectified stereo observation gives
# ``y`` LINEARLY: alpha = (uL - cx)/fx, beta = ((vL + vR)/2 - cy)/fy, rho = (uL - uR)/(fx b), so Gaussian
# pixel noise gives an exactly Gaussian y -- unlike the Cartesian triangulation (depth ~ 1/disparity),
# whose linearised Gaussian is skewed and biased at 20-60 m (docs/vislam.md).


def inverse_depth_from_stereo(calib: StereoCalib, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Anchor-camera inverse-depth coordinates (N, 3) of stereo pixels (N, 4) and the CONSTANT (3, 4)
    Jacobian dy/dz (the map is linear). Non-positive disparity gives rho <= 0: filter before use."""
    z = np.atleast_2d(np.asarray(z, dtype=float))
    fx, fy, cx, cy, b = calib.fx_px, calib.fy_px, calib.cx_px, calib.cy_px, calib.baseline_m
    J = np.array([[1 / fx, 0.0, 0.0, 0.0],
                  [0.0, 0.5 / fy, 0.0, 0.5 / fy],
                  [1 / (fx * b), 0.0, -1 / (fx * b), 0.0]])
    y = z @ J.T - np.array([cx / fx, cy / fy, 0.0])
    return y, J


def inverse_depth_point(R_a: np.ndarray, t_a: np.ndarray, y: np.ndarray) -> np.ndarray:
    """World points (N, 3) of inverse-depth landmarks ``y`` (N, 3) anchored at ``(R_a (N,3,3), t_a (N,3))``."""
    y = np.atleast_2d(y)
    ray = np.c_[y[:, :2], np.ones(len(y))] / y[:, 2:3]
    return t_a + np.einsum("nij,nj->ni", R_a, ray)


def inverse_depth_jacobian(R_a: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(N, 3, 3) d m_w / d y of :func:`inverse_depth_point`."""
    y = np.atleast_2d(y)
    a, b, r = y[:, 0], y[:, 1], y[:, 2]
    B = np.zeros((len(y), 3, 3))
    B[:, 0, 0] = B[:, 1, 1] = 1.0 / r
    B[:, 0, 2] = -a / r**2
    B[:, 1, 2] = -b / r**2
    B[:, 2, 2] = -1.0 / r**2
    return R_a @ B


def inverse_depth_jacobian_inv(R_a: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(N, 3, 3) inverse of :func:`inverse_depth_jacobian` (closed form: rho B^-1 R_a^T)."""
    y = np.atleast_2d(y)
    a, b, r = y[:, 0], y[:, 1], y[:, 2]
    Bi = np.zeros((len(y), 3, 3))
    Bi[:, 0, 0] = Bi[:, 1, 1] = r
    Bi[:, 0, 2] = -a * r
    Bi[:, 1, 2] = -b * r
    Bi[:, 2, 2] = -r**2
    return Bi @ R_a.transpose(0, 2, 1)


# ---------------------------------------------------------------------------------------------------
# Consecutive-frame prediction (the per-frame outlier gate of app.vislam.outliers): a point triangulated
# from its stereo observation z0 in the camera of frame k-1, moved by the IMU motion E = T_i0_i1 of the
# interval, projected into frame k. Motion error: a right (body-frame) perturbation E exp(hat(delta)),
# delta = [v; w], the same as the EKF's process noise W and the BetweenFactorPose3 noise.


def predict_next_observation(calib: StereoCalib, T_c_i: np.ndarray, E_i0_i1: np.ndarray, z0: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Predicted stereo pixels (N, 4) in frame k of the points observed as ``z0`` (N, 4) in frame k-1, when
    the IMU moved by ``E_i0_i1`` (T_{i,k-1} -> T_{i,k}), and the Jacobians d z1 / d z0 (N, 4, 4) and
    d z1 / d delta (N, 4, 6) for ``E_i0_i1 exp(hat(delta))``. Rows whose point is not in front of either
    camera (non-positive disparity in z0, or behind the camera at k) are NaN."""
    z0 = np.atleast_2d(np.asarray(z0, dtype=float))
    T_c_i = np.asarray(T_c_i)
    T_i_c = inv_se3(T_c_i)
    p_c0 = triangulate(calib, z0)                                    # NaN rows for disparity <= 0
    J_p_z0 = triangulate_jacobian(calib, z0)                         # (N, 3, 4)
    p_i0 = p_c0 @ T_i_c[:3, :3].T + T_i_c[:3, 3]
    E_inv = inv_se3(np.asarray(E_i0_i1))
    q = p_i0 @ E_inv[:3, :3].T + E_inv[:3, 3]                        # point in IMU frame k
    p_c1 = q @ T_c_i[:3, :3].T + T_c_i[:3, 3]
    z1, qh = project(calib.K_s, np.eye(4), p_c1)
    front = qh[:, 2] > 0
    Kd = calib.K_s @ dpi_dq(np.where(front[:, None], qh, np.nan))[:, :, :3]  # (N, 4, 3) d z1 / d p_c1
    R_c1_c0 = T_c_i[:3, :3] @ E_inv[:3, :3] @ T_i_c[:3, :3]
    J_z0 = Kd @ R_c1_c0 @ J_p_z0
    # exp(-hat(delta)) q ~ q - [I, -hat3(q)] delta
    J_q_delta = -np.concatenate([np.broadcast_to(np.eye(3), (len(q), 3, 3)), -hat3(q)], axis=2)
    J_delta = Kd @ T_c_i[:3, :3] @ J_q_delta
    return z1, J_z0, J_delta

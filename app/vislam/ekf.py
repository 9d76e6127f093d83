"""SE(3) EKFs of the ECE 276A visual-inertial SLAM report: dead reckoning, visual mapping, VI-SLAM.

Configured by the ``noise`` and ``ekf`` config sections (:mod:`app.vislam.config`); the keys named below
are theirs. The observation model and its Jacobians are :func:`factors.stereo.stereo_observation`'s.

Pose state: the IMU pose ``T_w_i`` (returned as ``poses``); returned pose covariances are always those
of the body-frame error of ``T_w_i`` (= left perturbation of ``T_i_w``, see :mod:`factors.stereo`).

``pose_error = "report"`` (DeadReckoning, VisualMapping, and ViSlamEkf on request): the report's
equations as written:

- prediction ``mu_{t+1} = mu_t exp(tau hat(u))`` (mu = T_w_i), ``Sigma <- A Sigma A^T + W`` with
  ``A = exp(-tau curly_hat(u)) = Ad(exp(-tau hat(u)))``;
- observation ``z = K_s pi(T_c_i T_i_w m)``, ``H_pose = K_s dpi/dq T_c_i odot(T_i_w m)``,
  ``H_m = K_s dpi/dq T_c_i T_i_w P^T``; pose update ``T_i_w <- exp(hat(K r)_pose) T_i_w``.

``pose_error = "invariant"`` (ViSlamEkf default): the right-invariant EKF (Barrau & Bonnabel; Zhang et
al. 2017, "Convergence and consistency analysis for a 3-D invariant-EKF SLAM"). Errors:
``T_w_i = exp(hat(xi)) T_hat`` (xi = [rho; theta], world frame) and for each landmark
``m = m_hat + theta x m_hat + xi_m``. Then the motion Jacobian is the identity, the noise enters as
``G Ad(T') W Ad(T')^T G^T`` with ``G = [I_6; 0, hat3(m_j)]``, the observation Jacobians are
``H_m = K_s dpi/dq T_c_i T_i_w P^T``, ``H_rho = -H_m``, ``H_theta = 0``, and a new landmark's error is
``xi_m = rho`` (+ pixel noise). The unobservable directions (global translation and rotation) are
then independent of the estimate, so the filter gains no spurious information along them -- the
"report" form does (its Jacobians are evaluated at estimates that change between steps, the classic
EKF-SLAM inconsistency of Huang et al.). Measured on the simulator (4 seeds, 12 s, sigma_px 1):
mean NEES 13.7 (invariant) vs 40.7 (report), 6-dof expected; see docs/vislam.md.

Motion noise: W = diag((tau sigma_v)^2 [m^2], (tau sigma_w)^2 [rad^2]) per step, from the velocity
sigmas (m/s, rad/s) of the config, i.e. per-sample (discrete) velocity noise, not a density; with
``noise.nonholonomic_sigma_mps`` the body velocity and its y / z sigmas are the NHC-fused ones
(:func:`app.vislam.outliers.nonholonomic_sequence`, :func:`app.vislam.outliers.motion_step_sigmas`).
The stereo measurement is ``noise.stereo_row``'s (:func:`factors.stereo.stereo_rows`, the graphs' too):
``A z`` with ``A`` (m, 4), predicted ``A z_hat``, Jacobians ``A H``, noise ``V = sigma_px^2 A A^T`` (diagonal);
'left' (default) the 3 numbers (uL, vL, uR), 'mean' (uL, (vL + vR)/2, uR), 'both' the 4 numbers
(uL, vL, uR, vR) with V = sigma_px^2 I_4. The innovation gates are chi-square with m degrees of freedom; a new
landmark's pixel covariance is the model's 4-number one (:func:`factors.stereo.stereo_pixel_covariance_px2`).
Observations with ``|vL - vR| > max_epipolar_px`` or disparity <= 0
are dropped (not a rectified match); landmarks are initialised only with disparity >= min_disparity_px
and depth <= max_depth_m.

VI-SLAM sparsity (the approximation, stated honestly): the joint state holds the pose and only the
ACTIVE landmarks (observed within the last ``marginalize_after_frames`` frames, or whose track the per-frame
gate holds across a dropped observation, ``tracks.split_after_rejections``). A landmark that has
left view is marginalised out of the Gaussian (drop its rows/columns — exact for a Gaussian) and its
mean/marginal covariance frozen into the map. This is exact as long as a marginalised landmark is never
observed again; if it is (not the case in the ECE 276A files, whose tracks have no gaps), it is
re-initialised as a fresh landmark (its old information is discarded; counted in ``extra``).
New landmarks are added by EKF state augmentation (triangulation with the pose cross-covariance).

Optional extra states, between the pose and the landmarks (``off`` = the first landmark row):
``ekf.first_observation_clone``: rows 6:12 are the error of a clone of the previous frame's pose (same error form),
copied from the pose after each frame; a landmark passing the delayed-init check is triangulated from its previous
observation at the clone (:meth:`ViSlamEkf.landmark_state_jacobian`) and updated with the current one.
``noise.gyro_bias_prior_sigma_radps``: three rows of a body-frame gyro bias b (rad/s), the motion uses ``u - [0; b]``
(:meth:`ViSlamEkf.bias_jacobian`; invariant error only).
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.stats import chi2

from app.core.estimator import Estimator, EstimatorResult
from app.vislam.config import GYRO_BIAS_NOISE_KEYS, VislamEkfConfig, VislamNoiseConfig, VislamTracksConfig
from app.vislam.data.sequence import ViFrame, VISequence, first_features
from app.vislam.outliers import TrackGate, motion_covariance, nonholonomic_sequence, velocity_sigmas
from factors.se3 import adjoint, exp_se3, exp_so3, hat3, inv_se3, left_jacobian_se3, left_jacobian_so3
from factors.stereo import (
    POSE_ERRORS,
    homogeneous,
    inverse_depth_from_stereo,
    inverse_depth_jacobian,
    inverse_depth_jacobian_inv,
    inverse_depth_point,
    landmark_from_stereo,
    landmark_pose_jacobian,
    stereo_observation,
    stereo_pixel_covariance_px2,
    stereo_row_variances_px2,
    stereo_rows,
)


LANDMARK_PARAMS = ("inverse_depth", "cartesian")
# inverse-depth landmarks with rho below this (beyond 1e6 m or behind the anchor) are not linearised:
# the observation is skipped (counted with behind_camera)
MIN_INVERSE_DEPTH = 1e-6


def predict(T_w_i: np.ndarray, P_pose_cols: np.ndarray, u: np.ndarray, tau_s: float, W: np.ndarray):
    """One prediction. ``P_pose_cols``: the joint covariance (D, D) whose first 6 rows/cols are the pose;
    modified in place. Returns the new T_w_i."""
    E = exp_se3(tau_s * u)
    A = adjoint(inv_se3(E))  # exp(-tau curly_hat(u))
    P = P_pose_cols
    P[:6, :] = A @ P[:6, :]
    P[:, :6] = P[:, :6] @ A.T
    P[:6, :6] += W
    return T_w_i @ E


def _initial_cov(n: VislamNoiseConfig) -> np.ndarray:
    return np.diag(np.r_[np.full(3, n.prior_sigma_m**2), np.full(3, n.prior_sigma_rad**2)])


# the noise keys (config section ``noise``) each estimator uses
MOTION_NOISE_KEYS = ("motion_sigma_v_mps", "motion_sigma_w_radps", "nonholonomic_sigma_mps", "prior_sigma_m",
                     "prior_sigma_rad")
FILTER_NOISE_KEYS = ("sigma_px", "stereo_row", *MOTION_NOISE_KEYS, "landmark_sigma_floor_m")
# noise keys that select a model rather than give a value (not in noise_used)
MODEL_NOISE_KEYS = ("stereo_row",)


def _gate_threshold(probability: float, rows: int) -> float:
    """Chi-square threshold of an innovation gate over ``rows`` measurement numbers; probability 1: no gate."""
    return chi2.ppf(probability, rows) if probability < 1 else np.inf


def _epipolar_ok(z: np.ndarray, c: VislamEkfConfig) -> np.ndarray:
    """Rectified-stereo sanity of each observation: rows agree (|vL - vR| small) and disparity > 0."""
    return (np.abs(z[:, 1] - z[:, 3]) <= c.max_epipolar_px) & (z[:, 0] - z[:, 2] > 0)


def _valid_for_init(calib, z: np.ndarray, c: VislamEkfConfig) -> np.ndarray:
    disp = z[:, 0] - z[:, 2]
    ok = disp >= c.min_disparity_px
    depth = np.where(ok, calib.fx_px * calib.baseline_m / np.maximum(disp, 1e-9), np.inf)
    return ok & (depth <= c.max_depth_m)


class DeadReckoning(Estimator):
    """Integrated body velocities: the EKF's prediction only (report error form)."""

    kind = "ekf_dead_reckoning"

    def __init__(self, name: str, noise: VislamNoiseConfig) -> None:
        super().__init__(name)
        self.noise = noise

    def noise_keys(self) -> tuple[str, ...]:
        """The keys of the ``noise`` section this estimator uses."""
        return MOTION_NOISE_KEYS

    def frames(self, sequence: VISequence):
        """The frames with the NHC-fused body velocity (noise.nonholonomic_sigma_mps; as given when null)."""
        return iter(nonholonomic_sequence(sequence, self.noise))

    def noise_used(self) -> dict[str, float]:
        """The noise values (sigmas) this estimator uses, under their config key names."""
        return {k: getattr(self.noise, k) for k in self.noise_keys()}

    def start(self, seq: VISequence) -> None:
        self.T_w_i = seq.T_w_i0.copy()
        self.P = _initial_cov(self.noise)
        self._stamps: list[float] = []
        self._poses: list[np.ndarray] = []
        self._covs: list[np.ndarray] = []
        self._t_prev = 0.0
        self._u_prev = np.zeros(6)

    def step(self, k: int, frame: ViFrame) -> None:
        if k > 0:
            tau = frame.stamp_s - self._t_prev
            self.T_w_i = predict(self.T_w_i, self.P, self._u_prev, tau, motion_covariance(tau, self.noise))
        self._stamps.append(frame.stamp_s)
        self._poses.append(self.T_w_i.copy())
        self._covs.append(self.P.copy())
        self._t_prev, self._u_prev = frame.stamp_s, frame.twist

    def finish(self) -> EstimatorResult:
        return EstimatorResult(self.name, self.kind, np.array(self._stamps), np.array(self._poses),
                               pose_covs=np.array(self._covs), step_unit="frame")


class VisualMapping(Estimator):
    """Landmarks only; poses = dead reckoning (known). Observations of different landmarks are
    independent given the pose, and landmarks start uncorrelated, so each landmark's 3x3 block is
    updated on its own: this is exactly the joint 3M x 3M EKF of the report, at O(M) cost."""

    kind = "ekf_visual_mapping"

    def __init__(self, name: str, noise: VislamNoiseConfig, ekf: VislamEkfConfig) -> None:
        super().__init__(name)
        self.noise, self.cfg = noise, ekf

    def noise_keys(self) -> tuple[str, ...]:
        return FILTER_NOISE_KEYS

    def frames(self, sequence: VISequence):
        """The frames with the NHC-fused body velocity (noise.nonholonomic_sigma_mps; as given when null)."""
        return iter(nonholonomic_sequence(sequence, self.noise))

    def noise_used(self) -> dict[str, float]:
        """The noise values (sigmas) this estimator uses, under their config key names (the stereo row
        model, not a value, is in the saved config)."""
        return {k: getattr(self.noise, k) for k in self.noise_keys() if k not in MODEL_NOISE_KEYS}

    def start(self, seq: VISequence) -> None:
        self.dr = DeadReckoning("dead_reckoning", self.noise)
        self.dr.start(seq)
        self.calib, self.T_c_i, self.T_i_c = seq.calib, seq.T_c_i, seq.T_i_c
        c = self.cfg
        row = self.noise.stereo_row
        self.A = stereo_rows(row)                                       # (m, 4) the measured rows
        self.R = np.diag(stereo_row_variances_px2(self.noise.sigma_px, row))  # their noise [px^2]
        self.V = stereo_pixel_covariance_px2(self.noise.sigma_px, row)  # 4-number pixel covariance (initialisation)
        self.gate = _gate_threshold(c.gate_probability, len(self.A))
        self.mean = np.full((seq.num_landmarks, 3), np.nan)
        self.cov = np.zeros((seq.num_landmarks, 3, 3))
        self.rejected = 0

    def step(self, k: int, frame: ViFrame) -> None:
        self.dr.step(k, frame)
        mean, cov, V, A = self.mean, self.cov, self.V, self.A
        K_s = self.calib.K_s
        ids, z = frame.obs_ids, frame.obs_z
        T_w_i = self.dr.T_w_i
        known = ~np.isnan(mean[ids, 0])
        # update existing landmarks (batched 3x3 EKF)
        ku = ids[known]
        if len(ku):
            zu = z[known]
            z_hat, _, H, front = stereo_observation(K_s, self.T_c_i, T_w_i, mean[ku], "report")
            ku, zu, z_hat, H = ku[front], zu[front], z_hat[front], A @ H[front]
            r = (zu - z_hat) @ A.T
            Pm = cov[ku]
            S = H @ Pm @ H.transpose(0, 2, 1) + self.R
            Sinv = np.linalg.inv(S)
            d2 = np.einsum("ni,nij,nj->n", r, Sinv, r)
            ok = d2 < self.gate
            self.rejected += int((~ok).sum())
            ku, H, r, Pm, Sinv = ku[ok], H[ok], r[ok], Pm[ok], Sinv[ok]
            Kg = Pm @ H.transpose(0, 2, 1) @ Sinv
            mean[ku] += np.einsum("nij,nj->ni", Kg, r)
            cov[ku] = (np.eye(3) - Kg @ H) @ Pm
        # initialise new ones by triangulation
        kn, zn = ids[~known], z[~known]
        valid = _valid_for_init(self.calib, zn, self.cfg)
        kn, zn = kn[valid], zn[valid]
        if len(kn):
            m_w, G = landmark_from_stereo(self.calib, T_w_i @ self.T_i_c, zn)
            mean[kn] = m_w
            cov[kn] = G @ V @ G.transpose(0, 2, 1) + self.noise.landmark_sigma_floor_m**2 * np.eye(3)

    def finish(self) -> EstimatorResult:
        dr = self.dr.finish()
        mean, cov = self.mean, self.cov
        seen = np.nonzero(~np.isnan(mean[:, 0]))[0]
        return EstimatorResult(
            self.name, self.kind, dr.stamps_s, dr.poses, pose_covs=dr.pose_covs,
            landmarks={int(j): mean[j] for j in seen}, landmark_covs={int(j): cov[j] for j in seen},
            step_unit="frame", extra={"gated_observations": self.rejected, "landmarks_mapped": int(len(seen))},
        )


class ViSlamEkf(Estimator):
    """Joint pose + active-landmark EKF (see the module docstring for the marginalisation and the two
    error parametrisations, ``pose_error = "invariant"`` (default) or ``"report"``).

    One ``step`` = :meth:`predict` (from the previous frame's twist), :meth:`update` with the active
    landmarks observed now, marginalisation of landmarks out of view, augmentation with new ones."""

    kind = "ekf_vislam"

    def __init__(self, name: str, noise: VislamNoiseConfig, ekf: VislamEkfConfig,
                 max_features_per_frame: int | None = None, tracks: VislamTracksConfig | None = None) -> None:
        super().__init__(name)
        self.tracks = tracks if tracks is not None else VislamTracksConfig()
        if ekf.pose_error not in POSE_ERRORS:
            raise ValueError(f"pose_error must be one of {POSE_ERRORS}, got {ekf.pose_error!r}")
        if ekf.landmark_param not in LANDMARK_PARAMS:
            raise ValueError(f"landmark_param must be one of {LANDMARK_PARAMS}, got {ekf.landmark_param!r}")
        self.noise, self.cfg, self.max_features_per_frame = noise, ekf, max_features_per_frame
        self.inv = ekf.pose_error == "invariant"
        if noise.gyro_bias_prior_sigma_radps is not None and not self.inv:
            raise ValueError("noise.gyro_bias_prior_sigma_radps (a gyro bias state) needs ekf.pose_error: invariant")
        self.idp = ekf.landmark_param == "inverse_depth"

    def noise_keys(self) -> tuple[str, ...]:
        return FILTER_NOISE_KEYS + GYRO_BIAS_NOISE_KEYS

    def frames(self, sequence: VISequence):
        """The frames with the NHC-fused body velocity (noise.nonholonomic_sigma_mps; as given when null)."""
        return iter(nonholonomic_sequence(sequence, self.noise))

    def noise_used(self) -> dict[str, float | None]:
        """The noise values (sigmas) this estimator uses, under their config key names (the stereo row
        model, not a value, is in the saved config)."""
        return {k: getattr(self.noise, k) for k in self.noise_keys() if k not in MODEL_NOISE_KEYS}

    # ---------------------------------------------------------------- state
    def start(self, seq: VISequence) -> None:
        c = self.cfg
        self.calib, self.K_s = seq.calib, seq.calib.K_s
        self.T_c_i, self.T_i_c = seq.T_c_i, seq.T_i_c
        row = self.noise.stereo_row
        self.A = stereo_rows(row)                                        # (m, 4) the measured rows
        self.R_diag = stereo_row_variances_px2(self.noise.sigma_px, row)  # (m,) their noise [px^2]
        self.Cz = stereo_pixel_covariance_px2(self.noise.sigma_px, row)   # 4-number pixel covariance [px^2]
        self.gate = _gate_threshold(c.gate_probability, len(self.A))
        self.gate3 = _gate_threshold(c.gate_probability, 3)
        self.T_w_i = seq.T_w_i0.copy()
        P = _initial_cov(self.noise)  # body-frame prior; the invariant error is world-frame: Ad(T) P Ad(T)^T
        if self.inv:
            A0 = adjoint(self.T_w_i)
            P = A0 @ P @ A0.T
        # first_observation_clone: state rows 6:12 hold the error of a clone of the previous frame's pose
        # (same error form as the pose); the landmarks follow from row ``off``
        self.clone = c.first_observation_clone
        if self.clone:
            P = np.block([[P, P], [P, P]])
        # noise.gyro_bias_prior_sigma_radps: rows ib:ib+3 hold the gyro bias error (rad/s, body frame)
        self.bias = self.noise.gyro_bias_prior_sigma_radps is not None
        self.ib = P.shape[0]
        if self.bias:
            Pn = np.zeros((self.ib + 3, self.ib + 3))
            Pn[:self.ib, :self.ib] = P
            Pn[self.ib:, self.ib:] = self.noise.gyro_bias_prior_sigma_radps**2 * np.eye(3)
            P = Pn
        self.off = P.shape[0]
        self.P = P
        self.bias_walk_var = self.noise.gyro_bias_walk_radps_per_sqrt_s**2   # [(rad/s)^2 / s]
        self.T_clone = self.T_w_i.copy()
        self.b_w = np.zeros(3)                      # gyro bias estimate [rad/s] (bias state only)
        self.act_ids = np.zeros(0, dtype=int)       # landmark id of each active slot
        self.act_mean = np.zeros((0, 3))            # world point of each active landmark
        self.act_y = np.zeros((0, 3))               # its state: = act_mean (cartesian) or [alpha, beta, rho]
        self.act_Ra = np.zeros((0, 3, 3))           # inverse depth: anchor camera (world <- anchor)
        self.act_ta = np.zeros((0, 3))
        self.last_seen = np.zeros(0, dtype=int)
        self.map_mean: dict[int, np.ndarray] = {}
        self.map_cov: dict[int, np.ndarray] = {}
        # the per-frame gate shared with the graphs (app/vislam/outliers.py); split tracks get new ids
        self.track_gate = TrackGate(seq, self.noise, self.tracks) if self.tracks.frame_gate else None
        M = seq.num_landmarks if self.track_gate is None else self.track_gate.capacity
        self.ever = np.zeros(M, dtype=bool)
        self.stats = {"gated_observations": 0, "behind_camera": 0, "reinitialised": 0, "max_active": 0,
                      "updates_used": 0, "init_rejected": 0, "epipolar_rejected": 0,
                      "iekf_iterations": 0, "posterior_rejected": 0, "init_disagree": 0,
                      "clone_initialised": 0}
        self.pend_frame = np.full(M, -2)      # delayed init: frame of the pending triangulation
        self.pend_mean = np.zeros((M, 3))
        self.pend_cov = np.zeros((M, 3, 3))
        self.pend_z = np.zeros((M, 4))        # its pixels (first_observation_clone initialises from them)
        self.tau_last = 0.0
        self._t_prev = 0.0
        self._u_prev = np.zeros(6)
        self._stamps: list[float] = []
        self._poses: list[np.ndarray] = []
        self._covs: list[np.ndarray] = []

    def jac_m(self, sl: np.ndarray) -> np.ndarray:
        """(k,3,3) d m / d (landmark state error) of the slots: M (inverse depth) or I (cartesian)."""
        if self.idp:
            return inverse_depth_jacobian(self.act_Ra[sl], self.act_y[sl])
        return np.broadcast_to(np.eye(3), (len(sl), 3, 3))

    def jac_m_inv(self, sl: np.ndarray) -> np.ndarray:
        if self.idp:
            return inverse_depth_jacobian_inv(self.act_Ra[sl], self.act_y[sl])
        return np.broadcast_to(np.eye(3), (len(sl), 3, 3))

    def world_landmark_cov(self, s: int, m: np.ndarray) -> np.ndarray:
        P = self.P
        c = self.off + 3 * s
        M = self.jac_m(np.array([s]))[0]
        Pmm = M @ P[c:c + 3, c:c + 3] @ M.T
        if not self.inv:
            return Pmm
        # m_true = m + theta x m + M dy  ->  world error = [-hat3(m), M] [theta; dy]
        J = -hat3(m)
        Pth = P[3:6, 3:6]
        Ptm = P[3:6, c:c + 3] @ M.T
        return J @ Pth @ J.T + J @ Ptm + Ptm.T @ J.T + Pmm

    def observe(self, T_w_i: np.ndarray, m: np.ndarray, M: np.ndarray, zz: np.ndarray, ok: np.ndarray):
        """Jacobians (k,m,6), (k,m,3) wrt (pose error, landmark state error), residuals (k,m) of the m
        measured rows (``noise.stereo_row``) and valid mask (in front, and ``ok``) at (T_w_i, m); ``M`` =
        d m / d landmark state error. The model and its Jacobians are
        :func:`factors.stereo.stereo_observation`'s, mapped by :func:`factors.stereo.stereo_rows` (rows not
        valid: NaN, discarded by the caller)."""
        A = self.A
        z_hat, Hp, Hw, front = stereo_observation(self.K_s, self.T_c_i, T_w_i, m, self.cfg.pose_error)
        return A @ Hp, A @ (Hw @ M), (zz - z_hat) @ A.T, front & ok

    def points(self, y: np.ndarray, Ra: np.ndarray, ta: np.ndarray) -> np.ndarray:
        return inverse_depth_point(Ra, ta, y) if self.idp else y

    def retract(self, T_w_i: np.ndarray, lm: tuple, dx: np.ndarray):
        """Apply the error dx to (pose, landmarks); ``lm = (y, R_a, t_a)``."""
        y, Ra, ta = lm
        dy = dx[self.off:].reshape(-1, 3)
        if not self.inv:  # T_i_w <- exp(dx) T_i_w; additive landmark state
            return T_w_i @ inv_se3(exp_se3(dx[:6])), (y + dy, Ra, ta)
        R = exp_so3(dx[3:6])
        if self.idp:  # m <- exp(theta) m(y + dy): rotate the anchors about the world origin
            return exp_se3(dx[:6]) @ T_w_i, (y + dy, R @ Ra, ta @ R.T)
        # SE_{1+K}(3): T <- exp(xi) T, m <- exp(theta) m + J_l(theta) xi_m
        return exp_se3(dx[:6]) @ T_w_i, (y @ R.T + dy @ left_jacobian_so3(dx[3:6]).T, Ra, ta)

    def retract_pose(self, T_w_i: np.ndarray, dxi: np.ndarray) -> np.ndarray:
        """A pose alone moved by its 6-vector error (the clone's retraction; the pose's is :meth:`retract`)."""
        return exp_se3(dxi) @ T_w_i if self.inv else T_w_i @ inv_se3(exp_se3(dxi))

    def set_clone(self) -> None:
        """The clone := the current pose (its error rows/cols = the pose's), for the next frame."""
        P = self.P
        P[6:12, :] = P[:6, :]
        P[:, 6:12] = P[:, :6]
        self.T_clone = self.T_w_i.copy()

    # ---------------------------------------------------------------- one frame
    def step(self, k: int, frame: ViFrame) -> None:
        if k > 0:
            tau = frame.stamp_s - self._t_prev
            self.tau_last = tau
            self.predict(tau, self._u_prev)
        ids, z = first_features(frame, self.max_features_per_frame)
        if self.track_gate is not None:
            ids, z = self.track_gate.frame(k, frame.stamp_s, frame.twist, ids, z)
        epi = _epipolar_ok(z, self.cfg)
        self.stats["epipolar_rejected"] += int((~epi).sum())
        ids, z = ids[epi], z[epi]
        upd = self.slots(ids) >= 0
        if self.clone:
            # landmarks passing the two-frame check enter from their previous observation at the clone, then
            # join this frame's update with their current one; the others pend (triangulated after the update)
            kn, zn = self.valid_new(ids[~upd], z[~upd])
            agree = self.init_check(k, kn, zn)
            self.add_landmarks(k, kn[agree], self.pend_z[kn[agree]], from_clone=True)
            self.stats["clone_initialised"] += int(agree.sum())
        slots = self.slots(ids)
        upd = slots >= 0
        if upd.any():
            self.update(slots[upd], z[upd])
            self.last_seen[slots[upd]] = k
        self.marginalise(k)
        if self.clone:
            self.set_pending(k, kn[~agree], zn[~agree])
            self.set_clone()
        else:
            self.augment(k, ids[~upd], z[~upd])
        self.stats["max_active"] = max(self.stats["max_active"], len(self.act_ids))
        self._stamps.append(frame.stamp_s)
        self._poses.append(self.T_w_i.copy())
        if self.inv:  # report the body-frame covariance (same convention as the "report" error)
            Ab = adjoint(inv_se3(self.T_w_i))
            self._covs.append(Ab @ self.P[:6, :6] @ Ab.T)
        else:
            self._covs.append(self.P[:6, :6].copy())
        self._t_prev, self._u_prev = frame.stamp_s, frame.twist

    def slots(self, ids: np.ndarray) -> np.ndarray:
        """The active slot of each landmark id, -1 if not in the state."""
        slot_of = {int(j): s for s, j in enumerate(self.act_ids)}
        return np.array([slot_of.get(int(j), -1) for j in ids], dtype=int)

    def bias_jacobian(self, tau: float, u: np.ndarray) -> np.ndarray:
        """(6, 3) d(world-frame pose error after the step) / d(gyro bias error), at the step's corrected twist
        ``u`` (already minus the bias estimate) and the NEW pose: exp(tau (u - [0; db])) = exp(tau u)
        exp(-tau J_r(tau u) [0; db]), and a right perturbation of T' is the left one Ad(T') of it."""
        J_r = left_jacobian_se3(-tau * u)
        return -tau * adjoint(self.T_w_i) @ J_r[:, 3:6]

    def predict(self, tau: float, u: np.ndarray) -> None:
        W = motion_covariance(tau, self.noise)
        if self.bias:
            u = u - np.r_[np.zeros(3), self.b_w]
        if self.inv:
            # T' = T exp(tau (u - n)): the world-frame error is unchanged by the motion
            # (A = I); the noise enters through Ad(T').
            self.T_w_i = self.T_w_i @ exp_se3(tau * u)
            Ad = adjoint(self.T_w_i)
            Q = Ad @ W @ Ad.T  # world-frame increment eta of the pose error
            # the landmark errors xi_m = m - m_hat - theta x m_hat absorb -eta_theta x m_hat:
            # G = [I_6; 0, hat3(m_j)] (the SE_{1+K}(3) adjoint of the noise)
            G = np.zeros((self.P.shape[0], 6))
            G[:6] = np.eye(6)
            # (inverse depth: M dy absorbs it, dy rows M^-1 hat3(m_j))
            G[self.off:, 3:] = (self.jac_m_inv(np.arange(len(self.act_ids))) @ hat3(self.act_mean)).reshape(-1, 3)
            if self.bias:
                # the bias error moves the pose error by B db and, through the coupling G, the landmark errors:
                # x <- x + F db (F = G B), P <- Phi P Phi^T with Phi = I + F e_b^T
                F = G @ self.bias_jacobian(tau, u)
                ib = slice(self.ib, self.ib + 3)
                Pb = self.P[:, ib].copy()
                self.P += F @ Pb.T + Pb @ F.T + F @ self.P[ib, ib] @ F.T
                self.P[ib, ib] += tau * self.bias_walk_var * np.eye(3)
            GQ = G @ Q
            self.P += GQ @ G.T
        else:
            self.T_w_i = predict(self.T_w_i, self.P, u, tau, W)

    def update(self, sl: np.ndarray, zu: np.ndarray) -> None:
        """Joint update with the active landmarks in slots ``sl`` observed as ``zu`` (k, 4)."""
        c, stats, idp = self.cfg, self.stats, self.idp
        Rd, m = self.R_diag, len(self.R_diag)
        P = self.P
        Hp, Hl, r, front = self.observe(self.T_w_i, self.act_mean[sl], self.jac_m(sl), zu,
                                        self.act_y[sl, 2] > MIN_INVERSE_DEPTH if idp else np.ones(len(sl), bool))
        stats["behind_camera"] += int((~front).sum())
        sl, zu, Hp, Hl, r = sl[front], zu[front], Hp[front], Hl[front], r[front]
        cols = self.off + 3 * sl[:, None] + np.arange(3)     # (k,3)
        # per-observation gate with the m x m marginal innovation covariance
        Ppp = P[:6, :6]
        Ppl = P[:6][:, cols].transpose(1, 0, 2)       # (k,6,3)
        Pll = P[cols[:, :, None], cols[:, None, :]]   # (k,3,3)
        Sj = (Hp @ Ppp @ Hp.transpose(0, 2, 1) + Hp @ Ppl @ Hl.transpose(0, 2, 1)
              + Hl @ Ppl.transpose(0, 2, 1) @ Hp.transpose(0, 2, 1)
              + Hl @ Pll @ Hl.transpose(0, 2, 1)) + np.diag(Rd)
        d2 = np.einsum("ni,nij,nj->n", r, np.linalg.inv(Sj), r)
        ok = d2 < self.gate
        stats["gated_observations"] += int((~ok).sum())
        sl, zu, Hp, Hl, r, cols = sl[ok], zu[ok], Hp[ok], Hl[ok], r[ok], cols[ok]
        k = len(sl)
        if not k:
            return
        stats["updates_used"] += k
        D = P.shape[0]
        T_prior, lm_prior = self.T_w_i, (self.act_y, self.act_Ra, self.act_ta)
        dx = np.zeros(D)
        it, cleaned = 0, False
        while True:
            # iterated EKF (Gauss-Newton on the MAP of this update): relinearise at the
            # current iterate; dx_{i+1} = K_i (r_i + H_i dx_i), in the prior's error coordinates
            Hp_s = Hp.reshape(m * k, 6)
            PHt = P[:, :6] @ Hp_s.T                                   # P H^T (D, mk)
            Pc = P[:, cols.reshape(-1)].reshape(D, k, 3)
            PHt += np.einsum("dkj,kij->dki", Pc, Hl).reshape(D, m * k)
            PHt_k = PHt.reshape(D, k, m)
            S = Hp_s @ PHt[:6]
            rows = PHt_k[cols.reshape(-1)].reshape(k, 3, k, m)       # rows of landmark j
            S += np.einsum("aij,ajbl->aibl", Hl, rows).reshape(m * k, m * k)
            S = 0.5 * (S + S.T) + np.diag(np.tile(Rd, k))
            cf = cho_factor(S, lower=True, check_finite=False)
            Hdx = Hp @ dx[:6] + np.einsum("kij,kj->ki", Hl, dx[cols])
            dx_new = PHt @ cho_solve(cf, (r + Hdx).reshape(-1), check_finite=False)
            if not cleaned and c.posterior_check:
                # second gate on the POSTERIOR residuals (pixel noise only): an outlier that
                # passed the marginal gate because the pose was uncertain now stands out
                # against the pose fixed by the other observations; drop it, redo the update
                cleaned = True
                rp = r - Hp @ dx_new[:6] - np.einsum("kij,kj->ki", Hl, dx_new[cols])
                bad = np.einsum("ki,ki->k", rp, rp / Rd) > self.gate
                if bad.any() and not bad.all():
                    stats["posterior_rejected"] += int(bad.sum())
                    keep = ~bad
                    sl, zu, Hp, Hl, r, cols = sl[keep], zu[keep], Hp[keep], Hl[keep], r[keep], cols[keep]
                    k = len(sl)
                    continue
            step = float(np.max(np.abs(dx_new - dx)))
            dx = dx_new
            it += 1
            if it >= c.iterations or step < c.iteration_step_tol:
                break
            T_it, (y_it, Ra_it, ta_it) = self.retract(T_prior, lm_prior, dx)
            y_s, Ra_s, ta_s = y_it[sl], Ra_it[sl], ta_it[sl]
            M_s = (inverse_depth_jacobian(Ra_s, y_s) if idp
                   else np.broadcast_to(np.eye(3), (len(sl), 3, 3)))
            Hp2, Hl2, r2, front2 = self.observe(T_it, self.points(y_s, Ra_s, ta_s), M_s, zu,
                                                y_s[:, 2] > MIN_INVERSE_DEPTH if idp
                                                else np.ones(len(sl), bool))
            if not front2.all():
                break  # keep the last valid linearisation
            Hp, Hl, r = Hp2, Hl2, r2
            stats["iekf_iterations"] += 1
        P -= PHt @ cho_solve(cf, PHt.T, check_finite=False)
        self.P = 0.5 * (P + P.T)
        self.T_w_i, (self.act_y, self.act_Ra, self.act_ta) = self.retract(T_prior, lm_prior, dx)
        self.act_mean = self.points(self.act_y, self.act_Ra, self.act_ta)
        if self.clone:
            self.T_clone = self.retract_pose(self.T_clone, dx[6:12])
        if self.bias:
            self.b_w = self.b_w + dx[self.ib:self.ib + 3]

    def marginalise(self, k: int) -> None:
        """Landmarks not seen for ``marginalize_after_frames`` frames leave the joint state (rows/cols of
        the Gaussian dropped) and are frozen into the map. A landmark whose track the per-frame gate holds (its
        observation dropped, the track kept: ``tracks.split_after_rejections`` > 1) stays in the state."""
        stale = k - self.last_seen >= self.cfg.marginalize_after_frames
        if self.track_gate is not None and stale.any():
            held = self.track_gate.held()
            stale &= ~np.isin(self.act_ids, list(held))
        if not stale.any():
            return
        for s in np.nonzero(stale)[0]:
            j = int(self.act_ids[s])
            self.map_mean[j] = self.act_mean[s].copy()
            self.map_cov[j] = self.world_landmark_cov(s, self.act_mean[s])
        keep = ~stale
        idx = np.r_[np.arange(self.off), (self.off + 3 * np.nonzero(keep)[0][:, None] + np.arange(3)).reshape(-1)]
        self.P = self.P[np.ix_(idx, idx)]
        self.act_ids, self.act_mean, self.last_seen = self.act_ids[keep], self.act_mean[keep], self.last_seen[keep]
        self.act_y, self.act_Ra, self.act_ta = self.act_y[keep], self.act_Ra[keep], self.act_ta[keep]

    def augment(self, k: int, kn: np.ndarray, zn: np.ndarray) -> None:
        """EKF state augmentation with the new landmarks ``kn`` observed as ``zn`` (keeps the pose
        correlation); with ``delayed_init`` only those whose previous-frame triangulation agrees."""
        kn, zn = self.valid_new(kn, zn)
        if len(kn) and self.cfg.delayed_init:
            agree = self.init_check(k, kn, zn)
            self.set_pending(k, kn[~agree], zn[~agree])
            kn, zn = kn[agree], zn[agree]
        self.add_landmarks(k, kn, zn)

    def valid_new(self, kn: np.ndarray, zn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The new observations a landmark may be triangulated from (disparity and depth limits)."""
        valid = _valid_for_init(self.calib, zn, self.cfg)
        self.stats["init_rejected"] += int((~valid).sum())
        return kn[valid], zn[valid]

    def init_check(self, k: int, kn: np.ndarray, zn: np.ndarray) -> np.ndarray:
        """Delayed initialisation: True where the landmark's triangulation now agrees with the one from the
        previous frame (Mahalanobis, both triangulation covariances plus one step of motion noise); this
        rejects tracks whose first observation is an outlier."""
        c, n_cfg, idp, Cz, A = self.cfg, self.noise, self.idp, self.Cz, self.A
        K_s, T_c_i, T_i_c, T_w_i = self.K_s, self.T_c_i, self.T_i_c, self.T_w_i
        if not len(kn):
            return np.zeros(0, dtype=bool)
        m_now, G_now = landmark_from_stereo(self.calib, T_w_i @ T_i_c, zn)
        prev = self.pend_frame[kn] == k - 1
        rng_m = np.linalg.norm(m_now - T_w_i[:3, 3], axis=1)
        step_var = ((self.tau_last * n_cfg.motion_sigma_v_mps) ** 2
                    + (self.tau_last * n_cfg.motion_sigma_w_radps * rng_m) ** 2)
        # one step of motion noise on the landmark position (world frame): isotropic translation without the
        # NHC, else the per-axis body-frame velocity sigmas rotated into the world
        step_cov = step_var[:, None, None] * np.eye(3)
        if n_cfg.nonholonomic_sigma_mps is not None:
            R = T_w_i[:3, :3]
            step_cov = ((self.tau_last * n_cfg.motion_sigma_w_radps * rng_m) ** 2)[:, None, None] * np.eye(3) \
                + (R * (self.tau_last * velocity_sigmas(n_cfg)) ** 2) @ R.T
        if idp:
            # in PIXELS: the current measurement vs the projection of the previous triangulation.
            # The current z initialises the landmark; a gate on its Cartesian triangulation (skewed,
            # its covariance grows with the measured depth) would favour too-far measurements
            z_hat, _, Hz, front = stereo_observation(K_s, T_c_i, T_w_i, self.pend_mean[kn], c.pose_error)
            prev &= front
            d2 = np.full(len(kn), np.inf)
            if prev.any():
                Hz = A @ Hz[prev]
                S = Hz @ (self.pend_cov[kn[prev]] + step_cov[prev]) @ Hz.transpose(0, 2, 1)
                d = (zn[prev] - z_hat[prev]) @ A.T
                d2[prev] = np.einsum("ni,nij,nj->n", d, np.linalg.inv(S + np.diag(self.R_diag)), d)
            agree = prev & (d2 < self.gate)
        else:
            C = G_now @ Cz @ G_now.transpose(0, 2, 1) + self.pend_cov[kn] + step_cov
            d = m_now - self.pend_mean[kn]
            d2 = np.einsum("ni,nij,nj->n", d, np.linalg.inv(C), d)
            agree = prev & (d2 < self.gate3)
        self.stats["init_disagree"] += int((prev & ~agree).sum())
        return agree

    def set_pending(self, k: int, kn: np.ndarray, zn: np.ndarray) -> None:
        """Delayed initialisation: remember this frame's triangulation (at the current pose) of ``kn``."""
        if not len(kn):
            return
        m_now, G_now = landmark_from_stereo(self.calib, self.T_w_i @ self.T_i_c, zn)
        self.pend_frame[kn] = k
        self.pend_mean[kn] = m_now
        self.pend_cov[kn] = G_now @ self.Cz @ G_now.transpose(0, 2, 1)
        self.pend_z[kn] = zn

    def add_landmarks(self, k: int, kn: np.ndarray, zn: np.ndarray, from_clone: bool = False) -> None:
        """Augment the state with landmarks triangulated from ``zn`` at the current pose, or (``from_clone``)
        at the clone of the previous frame's pose, with their correlation to the pose (and clone) errors."""
        c, n_cfg, idp, Cz = self.cfg, self.noise, self.idp, self.Cz
        if not len(kn):
            return
        self.stats["reinitialised"] += int(self.ever[kn].sum())
        self.ever[kn] = True
        T_src = self.T_clone if from_clone else self.T_w_i
        T_w_c = T_src @ self.T_i_c
        n = len(kn)
        if idp:
            # anchored at the camera estimate: y is linear in z (exact Gaussian pixel part)
            y_new, Jy = inverse_depth_from_stereo(self.calib, zn)
            Ra_new = np.broadcast_to(T_w_c[:3, :3], (n, 3, 3)).copy()
            ta_new = np.broadcast_to(T_w_c[:3, 3], (n, 3)).copy()
            m_w = inverse_depth_point(Ra_new, ta_new, y_new)
            Minv = inverse_depth_jacobian_inv(Ra_new, y_new)
            Rz = np.broadcast_to(Jy @ Cz @ Jy.T, (n, 3, 3))
        else:
            m_w, Gz = landmark_from_stereo(self.calib, T_w_c, zn)
            y_new, Ra_new, ta_new = m_w, np.zeros((n, 3, 3)), np.zeros((n, 3))
            Minv = np.broadcast_to(np.eye(3), (n, 3, 3))
            Rz = Gz @ Cz @ Gz.transpose(0, 2, 1)
        Gx = self.landmark_state_jacobian(T_src, m_w, Minv, from_clone).reshape(-1, self.off)  # (3n, off)
        P = self.P
        D = P.shape[0]
        off = self.off
        cross = Gx @ P[:off, :]                                    # (3n,D)
        Pmm = Gx @ P[:off, :off] @ Gx.T
        # the floor is in metres: mapped into the landmark state coordinates by M^-1
        Rz = Rz + n_cfg.landmark_sigma_floor_m**2 * Minv @ Minv.transpose(0, 2, 1)
        for a in range(n):
            Pmm[3 * a:3 * a + 3, 3 * a:3 * a + 3] += Rz[a]
        Pn = np.empty((D + 3 * n, D + 3 * n))
        Pn[:D, :D] = P
        Pn[D:, :D] = cross
        Pn[:D, D:] = cross.T
        Pn[D:, D:] = Pmm
        self.P = Pn
        self.act_ids = np.r_[self.act_ids, kn]
        self.act_mean = np.vstack([self.act_mean, m_w])
        self.act_y = np.vstack([self.act_y, y_new])
        self.act_Ra = np.concatenate([self.act_Ra, Ra_new])
        self.act_ta = np.vstack([self.act_ta, ta_new])
        self.last_seen = np.r_[self.last_seen, np.full(n, k)]

    def landmark_state_jacobian(self, T_src: np.ndarray, m_w: np.ndarray, Minv: np.ndarray,
                                from_clone: bool) -> np.ndarray:
        """(n, 3, off) d(new landmark state error) / d(pose error [, clone error]) of landmarks ``m_w`` triangulated
        at ``T_src`` (the pose, or the clone: rows 6:12). Invariant error: ``m = exp(xi_src) T_src p`` ~ m_hat +
        theta_src x m_hat + rho_src and the landmark error is coupled to the CURRENT pose's theta
        (m = m_hat + theta x m_hat + M dy), so from the clone M dy = rho_c - hat(m) theta_c + hat(m) theta; from
        the pose it is rho (:func:`factors.stereo.landmark_pose_jacobian`). Report error: the landmark error is
        additive and depends on the source pose's error only."""
        n = len(m_w)
        p_i = (homogeneous(m_w) @ inv_se3(T_src).T)[:, :3]
        J_src = landmark_pose_jacobian(T_src, p_i, self.cfg.pose_error)   # (n,3,6)
        J = np.zeros((n, 3, self.off))
        if not from_clone:
            J[:, :, :6] = J_src
            return Minv @ J
        J[:, :, 6:12] = J_src
        if self.inv:
            J[:, :, 9:12] -= hat3(m_w)
            J[:, :, 3:6] += hat3(m_w)
        return Minv @ J

    def finish(self) -> EstimatorResult:
        for s, j in enumerate(self.act_ids):
            self.map_mean[int(j)] = self.act_mean[s].copy()
            self.map_cov[int(j)] = self.world_landmark_cov(s, self.act_mean[s])
        lms, lcovs, extra = self.map_mean, self.map_cov, dict(self.stats)
        if self.bias:  # the final gyro bias estimate and its sigma [rad/s], body axes
            extra["gyro_bias_radps"] = [float(b) for b in self.b_w]
            extra["gyro_bias_sigma_radps"] = [float(v) for v in np.sqrt(np.diag(self.P)[self.ib:self.ib + 3])]
        if self.track_gate is not None:
            lms, lcovs = self.track_gate.fold_landmarks(lms, lcovs)
            extra.update(self.track_gate.stats)
        return EstimatorResult(self.name, self.kind, np.array(self._stamps), np.array(self._poses),
                               pose_covs=np.array(self._covs), landmarks=lms,
                               landmark_covs=lcovs, step_unit="frame", extra=extra)

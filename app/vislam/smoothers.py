"""GTSAM smoothers on the same inputs as the EKF: velocity-input graph and IMU-preintegration graph.

Configured by the ``noise`` and ``gtsam`` config sections (:mod:`app.vislam.config`); the keys named below
are theirs.

Velocity-input graph (identical information to the EKF):
- ``X(k)``: Pose3 = ``T_w_i`` at frame k; prior on X(0) = the known initial pose (EKF prior sigmas).
- ``BetweenFactorPose3(X(k), X(k+1), exp(tau_k hat(u_k)))`` with noise sigmas ``tau_k * sigma`` in
  GTSAM's [rot; trans] order (the EKF's W: the motion noise enters as a body-frame perturbation of the
  pose at k+1, the same as a BetweenFactor's error ``Log(meas^-1 X_k^-1 X_{k+1})``). With
  ``noise.nonholonomic_sigma_mps`` u_k's body y / z velocity and their sigmas are the NHC-fused ones, the EKF's
  (:func:`app.vislam.outliers.nonholonomic_sequence`, :func:`app.vislam.outliers.motion_step_sigmas`).
- ``noise.gyro_bias_prior_sigma_radps`` set (the EKF's gyro bias model): a gyro bias variable ``G`` (Vector3,
  rad/s, body frame) with a zero prior of that sigma, one ``G(0)`` if ``noise.gyro_bias_walk_radps_per_sqrt_s`` is 0,
  else ``G(k)`` per frame joined by ``BetweenFactorVector(G(k-1), G(k), 0)`` of sigma ``walk * sqrt(tau_k)``; the
  between factor is then replaced by :func:`biased_motion_factor` (the same noise), error
  ``Log(exp(tau_k (u_k - [0; b]))^-1 X_k^-1 X_{k+1})`` with b = G(0) or G(k). The fixed-lag smoother keeps G(0) in
  its window (its stamp is refreshed each frame) and marginalises G(k) with X(k). Unset: exactly the factors above.
- ``GenericStereoFactor3D(StereoPoint2(uL, uR, v), Diagonal(sigma_px, sigma_px, sigma_v), X(k), L(j),
  Cal3_S2Stereo(fx, fy, 0, cx, cy, b), body_P_sensor=T_i_c)`` under a Huber kernel. GTSAM's stereo
  point has one row coordinate (rectified): ``noise.stereo_row = "mean"`` (and ``"both"``, the EKF's four
  independent numbers, whose information this is exactly) gives it the mean of vL and vR with sigma_px /
  sqrt(2) (:func:`factors.stereo.three_number_measurement`), ``"left"`` vL alone (vR unused): the EKF's
  measurement of the same key. With ``gtsam.track_error_model = "ar1"`` (graphs only; the EKF keeps white
  errors) a track's errors are AR(1) with ``gtsam.track_autocorrelation`` rho: its first factor (and the first
  after a gap) is this factor, every observation in the frame after the track's previous factor is the
  prewhitened CustomFactor ``r_k - rho r_{k-1}`` on (X(k-1), X(k), L(j)) with the sigmas times sqrt(1 - rho^2)
  under the same kernel (:func:`factors.stereo_ar1.prewhitened_stereo_factor`). The reprojection
  gate (``factor_gate_px``) compares an observation with the landmark's initial triangulation or, with
  ``factor_gate_reference = "estimate"``, with the solver's current estimate of it.
- A landmark enters the graph once it has >= ``min_observations`` usable observations (a landmark
  seen once is unconstrained along the ray for a Huber-weighted graph -> IndeterminantLinearSystem);
  its initial value is triangulated from its first observation with the current pose estimate.
  Every observation with a positive disparity becomes a factor (non-positive ones are counted in
  "cheirality_skipped"); ``gtsam.min_disparity_px`` only limits which observations are TRIANGULATED for the
  initial value. There is deliberately no cut on an observation's measured depth: selecting observations
  by their own noisy disparity keeps the too-large disparities of far landmarks and drops the too-small
  ones, so far landmarks come out too near and the whole trajectory too short (simulator, 30 s, 1 px:
  scale -0.74 %, batch ATE 0.46 m with EXACT velocities; without the cut 0.07 m; docs/vislam.md). An
  optional ``max_depth_m`` is applied per LANDMARK, to the mean of its agreeing triangulations (a landmark
  skipped as too far is retried with its next observations; ``far_landmarks_skipped`` counts attempts);
  ``observation_max_depth_m`` restores the per-observation cut (real-data configs, as an outlier filter).
- iSAM2: one update per frame (with ``isam2_final_relinearizations``, at the end updates that relinearise
  everything and solve the whole tree until the error stops falling: the optimum of its graph); batch:
  Levenberg-Marquardt on the full graph from the dead-reckoning + triangulation initial values (or,
  ``batch_init="isam2"``, from an iSAM2 pass; with the gyro bias factors, Python CustomFactors, LM's loop runs
  in Python on a Python-held Values, :func:`_lm_python_loop`: the same iterations and result, several times
  faster); if LM's result has stereo factors with the landmark behind the camera (flipped by a ~Gauss-Newton
  first step: constant error, zero Jacobian, stuck), LM is re-run with
  ``batch_retry_lambda`` and the lower-error result kept; fixed-lag (``ViFixedLag``): the same per-frame
  updates into a ``gtsam.IncrementalFixedLagSmoother`` that marginalises keys older than ``fixed_lag_s``
  (relinearisation checked every ``fixed_lag_relinearize_skip`` updates, so leaving keys are not marginalised
  at a stale linearisation point).
If GTSAM throws (IndeterminantLinearSystemException and similar arrive as RuntimeError), the run is
not aborted: weak priors (``noise.recovery_landmark_prior_sigma_m``) are added on all landmarks, the solver is
rebuilt, the event is counted in ``extra["indeterminant_recoveries"]``.

IMU-preintegration graph (simulator raw IMU): ``X(k)``, ``V(k)`` (world velocity m/s), ``B(k)``
(imuBias.ConstantBias) per camera frame; ``CombinedImuFactor`` from ``PreintegratedCombinedMeasurements``
with ``PreintegrationCombinedParams.MakeSharedU(g)`` (z-up world). ``set*Covariance`` take sigma^2 of
continuous-time densities (accel (m/s^2)^2/Hz, gyro (rad/s)^2/Hz, bias random walk): the configured
densities (``noise.*``), never the simulator's; the prior on V(0) is the first measured body velocity
rotated into the world, with that measurement's sigma. Needs a gravity-aligned world at frame 0
(``VISequence.world_z_up``). The stereo factors are those of the velocity graph.
"""
from __future__ import annotations

import heapq
import time

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, G, L, V, X

from app.core.errors import ConfigError
from app.core.estimator import Estimator, EstimatorResult
from app.vislam.config import GYRO_BIAS_NOISE_KEYS, VislamGtsamConfig, VislamNoiseConfig, VislamTracksConfig
from app.vislam.data.sequence import ViFrame, VISequence, first_features, integrate_interval
from app.vislam.outliers import TrackGate, motion_step_sigmas, nonholonomic_sequence
from factors.between import biased_motion_error_gtsam
from factors.gtsam_adapters import pose3, reorder_vw_wv
from factors.se3 import exp_se3, inv_se3
from factors.stereo import project, three_number_measurement, triangulate
from factors.stereo_ar1 import prewhitened_stereo_factor

def stereo_sigma_px(n: VislamNoiseConfig, g: VislamGtsamConfig) -> float:
    """The stereo factors' pixel sigma: gtsam.sigma_px, else noise.sigma_px."""
    return n.sigma_px if g.sigma_px is None else g.sigma_px


def graph_stereo_row(n: VislamNoiseConfig) -> str:
    """The row coordinate of the 3-number stereo factor for ``noise.stereo_row``: 'both' (four independent
    numbers) carries exactly the information of 'mean' in GTSAM's StereoPoint2."""
    return "mean" if n.stereo_row == "both" else n.stereo_row


def stereo_noise_model(n: VislamNoiseConfig, g: VislamGtsamConfig, sigma_scale: float = 1.0):
    """The stereo factors' noise: sigma (px) on (uL, uR, v), the v row's by ``noise.stereo_row``
    (:func:`factors.stereo.three_number_measurement`), under ``gtsam.robust_kernel``; GTSAM's kernels act on the
    whitened norm, so a threshold in pixels is divided by the sigma. ``sigma_scale``: every sigma times this (the
    prewhitened AR(1) factors' sqrt(1 - rho^2)), the pixel threshold divided by the scaled sigma."""
    sigma = stereo_sigma_px(n, g) * sigma_scale
    base = gtsam.noiseModel.Diagonal.Sigmas(three_number_measurement(np.zeros((1, 4)), sigma, graph_stereo_row(n))[1])
    if g.robust_kernel == "none":
        return base
    k = g.huber_k if g.robust_threshold_px is None else g.robust_threshold_px / sigma
    m = gtsam.noiseModel.mEstimator
    kernel = m.Huber.Create(k) if g.robust_kernel == "huber" else m.Cauchy.Create(k)
    return gtsam.noiseModel.Robust.Create(kernel, base)


def initial_velocity_sigma_mps(n: VislamNoiseConfig) -> float:
    """Sigma of the prior on the (measured) initial velocity: its key, else the velocity noise sigma."""
    return n.motion_sigma_v_mps if n.initial_velocity_sigma_mps is None else n.initial_velocity_sigma_mps


# the noise keys (config section ``noise``) a graph uses
GRAPH_NOISE_KEYS = ("stereo_row", "prior_sigma_m", "prior_sigma_rad", "landmark_prior_sigma_m",
                    "recovery_landmark_prior_sigma_m")
PREINT_NOISE_KEYS = ("accel_noise_density", "gyro_noise_density", "accel_bias_rw_density", "gyro_bias_rw_density",
                     "initial_velocity_sigma_mps", "bias_prior_sigma_accel_mps2", "bias_prior_sigma_gyro_radps",
                     "imu_integration_sigma")


def graph_noise_keys(n: VislamNoiseConfig, g: VislamGtsamConfig, preint: bool) -> tuple[str, ...]:
    """The keys of the ``noise`` section a graph reads (sigma_px only without gtsam.sigma_px; the velocity
    sigma of a preintegration graph only as the default of its initial-velocity prior)."""
    keys = GRAPH_NOISE_KEYS + (("sigma_px",) if g.sigma_px is None else ())
    if not preint:
        return keys + ("motion_sigma_v_mps", "motion_sigma_w_radps", "nonholonomic_sigma_mps") + GYRO_BIAS_NOISE_KEYS
    return keys + PREINT_NOISE_KEYS + (("motion_sigma_v_mps",) if n.initial_velocity_sigma_mps is None else ())


def graph_noise_used(n: VislamNoiseConfig, g: VislamGtsamConfig, preint: bool) -> dict[str, float | None]:
    """The noise values (sigmas, densities) a graph uses, resolved, under their config key names (the stereo
    row model, not a value, is in the saved config)."""
    out: dict[str, float | None] = {"sigma_px": stereo_sigma_px(n, g)}
    for k in graph_noise_keys(n, g, preint):
        if k == "stereo_row":
            continue
        if k not in ("sigma_px", "motion_sigma_v_mps") or not preint:
            out[k] = getattr(n, k)
    if preint:
        out["initial_velocity_sigma_mps"] = initial_velocity_sigma_mps(n)
    return out


def to_ekf_cov(cov_gtsam_rot_trans: np.ndarray) -> np.ndarray:
    """GTSAM Pose3 marginal ([w; v], right perturbation of T_w_i) -> slamlab [v; w]."""
    return reorder_vw_wv(cov_gtsam_rot_trans)


class _StereoBook:
    """Buffers stereo observations until a landmark has enough of them; builds the factors."""

    def __init__(self, seq: VISequence, n: VislamNoiseConfig, g: VislamGtsamConfig) -> None:
        self.seq, self.n, self.g = seq, n, g  # the sequence's calibration and extrinsic only
        self.observed: list[np.ndarray] = []  # landmark ids offered per frame (final cheirality count)
        c = seq.calib
        self.K = gtsam.Cal3_S2Stereo(c.fx_px, c.fy_px, 0.0, c.cx_px, c.cy_px, c.baseline_m)
        self.K_s = c.K_s
        self.noise = stereo_noise_model(n, g)
        self.sigma_px = stereo_sigma_px(n, g)
        self.body_P_sensor = pose3(seq.T_i_c)
        # gtsam.track_error_model "ar1": each landmark's latest factor (frame, measurement), so that an observation
        # in the next frame becomes the prewhitened factor r_k - rho r_{k-1} (sigmas times sqrt(1 - rho^2))
        self.ar1 = g.track_error_model == "ar1"
        if self.ar1:
            self.rho = g.track_autocorrelation
            self.noise_ar1 = stereo_noise_model(n, g, float(np.sqrt(1.0 - self.rho**2)))
            self.last_factor: dict[int, tuple[int, np.ndarray]] = {}
        if n.landmark_prior_sigma_m is not None:
            self.lm_prior = gtsam.noiseModel.Isotropic.Sigma(3, n.landmark_prior_sigma_m)
        self.pending: dict[int, list[tuple[int, np.ndarray]]] = {}
        self.in_graph: set[int] = set()
        self.landmark_init: dict[int, np.ndarray] = {}
        # fixed-lag window (inert for iSAM2 / batch): landmarks marginalised out of the smoother (their
        # observations are skipped, counted in stats["obs_of_marginalised_landmarks"]) and the oldest frame
        # still in the window (older buffered observations still triangulate, but make no factor)
        self.gone: set[int] = set()
        self.first_frame = 0
        self.stats = {"gated_observations": 0, "init_outliers_dropped": 0, "cheirality_skipped": 0, "single_observation_landmarks": 0, "stereo_factors": 0, "far_landmarks_skipped": 0}
        if self.ar1:
            self.stats["prewhitened_stereo_factors"] = 0

    def factor(self, k: int, j: int, z: np.ndarray) -> gtsam.GenericStereoFactor3D:
        """The stereo factor of one 4-number observation z (4,) of landmark j from frame k."""
        return self._factor3(k, j, self.measurements(np.atleast_2d(z))[0])

    def measurements(self, z: np.ndarray) -> np.ndarray:
        """(n, 3) factor measurements (uL, uR, v) of observations z (n, 4): one call of the model for a frame's
        observations (per observation it cost 9 of the 59 s of iSAM2 on 2020/0027, docs/vislam.md)."""
        return three_number_measurement(z, self.sigma_px, graph_stereo_row(self.n))[0]

    def _factor3(self, k: int, j: int, m3: np.ndarray) -> gtsam.NonlinearFactor:
        """Landmark j's factor of measurement m3 (uL, uR, v) from frame k. White errors: GenericStereoFactor3D.
        ``track_error_model: ar1``: the prewhitened CustomFactor on (X(k-1), X(k), L(j)) if the landmark's previous
        factor is from frame k-1 (still in the solver's window), else (a track's first factor, or after a gap)
        the marginal GenericStereoFactor3D; the factors of a landmark must be made in frame order."""
        self.stats["stereo_factors"] += 1
        if self.ar1:
            prev = self.last_factor.get(j)
            self.last_factor[j] = (k, m3)
            if prev is not None and prev[0] == k - 1 and k - 1 >= self.first_frame:
                self.stats["prewhitened_stereo_factors"] += 1
                return prewhitened_stereo_factor(self.noise_ar1, X(k - 1), X(k), L(j), prev[1], m3, self.rho,
                                                 self.K, self.body_P_sensor)
        uL, uR, v = m3.tolist()
        return gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(uL, uR, v), self.noise, X(k), L(j),
                                           self.K, self.body_P_sensor)

    def usable(self, z: np.ndarray) -> np.ndarray:
        """Observations that become factors: positive disparity (no selection on the measured depth unless
        ``observation_max_depth_m`` is set)."""
        disp = z[:, 0] - z[:, 2]
        if self.g.observation_max_depth_m is None:
            return disp > 0.0
        ok = disp >= self.g.min_disparity_px
        depth = self.seq.calib.fx_px * self.seq.calib.baseline_m / np.where(ok, disp, 1.0)
        return ok & (depth <= self.g.observation_max_depth_m)

    def frame(self, k: int, ids: np.ndarray, z: np.ndarray, T_w_i_of, graph: gtsam.NonlinearFactorGraph,
              values: gtsam.Values, landmark_of=None) -> None:
        """Add frame k's observations (ids (n,), z (n, 4)): factors for landmarks in the graph, new
        landmarks when ready. ``T_w_i_of(k)`` returns the current estimate of a pose (for triangulation);
        ``landmark_of(j)`` the solver's current estimate of a landmark in the graph, against which an
        observation is gated with ``gtsam.factor_gate_reference: estimate`` (None: the initial value)."""
        self.observed.append(ids)
        ok = self.usable(z)
        self.stats["cheirality_skipped"] += int((~ok).sum())
        ids_ok, z_ok = ids[ok].tolist(), z[ok]
        m3 = self.measurements(z_ok)
        # the gate of the observations of landmarks in the graph: one projection from frame k's pose for all
        # of them (the same test as _reprojection_ok, per row)
        live = [i for i, j in enumerate(ids_ok) if j in self.in_graph and j not in self.gone]
        passed = np.zeros(len(ids_ok), dtype=bool)
        live_set = set(live)
        if live:
            m_ref = np.array([self._gate_reference(ids_ok[i], landmark_of) for i in live])
            passed[live] = self.reprojection_ok(m_ref, T_w_i_of(k), z_ok[live])
        for i, j in enumerate(ids_ok):
            if j in self.gone:
                self.stats["obs_of_marginalised_landmarks"] += 1
                continue
            if j in self.in_graph:
                # (not in live: an id repeated in this frame after its landmark was admitted: gated alone)
                if not (passed[i] if i in live_set else
                        self._reprojection_ok(self._gate_reference(j, landmark_of), T_w_i_of(k), z_ok[i])):
                    self.stats["gated_observations"] += 1
                    continue
                graph.add(self._factor3(k, j, m3[i]))
                continue
            buf = self.pending.setdefault(j, [])
            buf.append((k, z_ok[i], m3[i]))
            if len(buf) >= self.g.min_observations:
                self._try_admit(j, k, buf, T_w_i_of, graph, values)

    def _gate_reference(self, j: int, landmark_of) -> np.ndarray:
        """The point the factor gate compares landmark j's observations with: its initial triangulation or,
        with ``factor_gate_reference = "estimate"``, the solver's current estimate."""
        if self.g.factor_gate_reference == "estimate" and landmark_of is not None:
            return landmark_of(j)
        return self.landmark_init[j]

    def reprojection_ok(self, m_w: np.ndarray, T_w_i: np.ndarray, z: np.ndarray) -> np.ndarray:
        """(n,) bool: (uL, vL, uR) of observations z (n, 4) within factor_gate_px of the projections of the
        points m_w (n, 3) from the one pose T_w_i (the stereo factor's three numbers); a point behind the
        camera projects to NaN and fails."""
        z_hat, _ = project(self.K_s, self.seq.T_c_i @ inv_se3(T_w_i), m_w)
        return np.linalg.norm(z_hat[:, :3] - z[:, :3], axis=1) <= self.g.factor_gate_px

    def _reprojection_ok(self, m_w: np.ndarray, T_w_i: np.ndarray, z: np.ndarray) -> bool:
        """:meth:`reprojection_ok` of one point m_w (3,) and observation z (4,)."""
        return bool(self.reprojection_ok(m_w[None], T_w_i, z[None])[0])

    def _try_admit(self, j: int, k: int, buf, T_w_i_of, graph, values) -> None:
        """Landmark j enters the graph when >= min_observations triangulations agree with their median.
        ``buf``: its buffered (frame, z (4,), factor measurement (3,)) observations."""
        Z = np.array([zk for _, zk, _ in buf])
        tri = Z[:, 0] - Z[:, 2] >= self.g.min_disparity_px  # only these are triangulated (depth ~ 1/disparity)
        if tri.sum() < self.g.min_observations:
            return
        T_w_c = np.array([T_w_i_of(kk) @ self.seq.T_i_c for (kk, _, _), t in zip(buf, tri) if t])
        pts = np.full((len(buf), 3), np.nan)
        pts[tri] = np.einsum("nij,nj->ni", T_w_c[:, :3, :3], triangulate(self.seq.calib, Z[tri])) + T_w_c[:, :3, 3]
        med = np.median(pts[tri], axis=0)
        dist = np.linalg.norm(pts - med, axis=1)
        tol = self.g.init_agree_rel * np.linalg.norm(med - T_w_i_of(k)[:3, 3]) + self.g.init_agree_abs_m
        agree = tri & (np.nan_to_num(dist, nan=np.inf) < tol)
        if agree.sum() < self.g.min_observations:
            if len(buf) >= self.g.max_pending_observations:
                buf.pop(0)
                self.stats["init_outliers_dropped"] += 1
            return
        m_w = pts[agree].mean(axis=0)
        if self.g.max_depth_m is not None:
            p_c = self.seq.T_c_i @ inv_se3(T_w_i_of(k)) @ np.r_[m_w, 1.0]
            if p_c[2] > self.g.max_depth_m:  # per landmark, never per observation (module docstring)
                self.stats["far_landmarks_skipped"] += 1
                del self.pending[j]
                return
        # low-disparity observations were not triangulated: they join when they reproject near m_w
        use = agree.copy()
        for i in np.nonzero(~tri)[0].tolist():
            use[i] = self._reprojection_ok(m_w, T_w_i_of(buf[i][0]), Z[i])
        self.stats["init_outliers_dropped"] += int((~use).sum())
        values.insert(L(j), gtsam.Point3(*m_w))
        self.landmark_init[j] = m_w
        if self.n.landmark_prior_sigma_m is not None:
            graph.add(gtsam.PriorFactorPoint3(L(j), gtsam.Point3(*m_w), self.lm_prior))
        for (kk, _, mk), a in zip(buf, use):
            if a and kk < self.first_frame:
                self.stats["obs_outside_window_skipped"] += 1
            elif a:
                graph.add(self._factor3(kk, j, mk))
        self.in_graph.add(j)
        del self.pending[j]

    def finish(self) -> None:
        self.stats["single_observation_landmarks"] = sum(1 for b in self.pending.values() if len(b) < self.g.min_observations)


def _between_noise(tau: float, n: VislamNoiseConfig):
    """The velocity-input motion factor's noise: the EKF's and the track gate's per-step sigmas
    (:func:`app.vislam.outliers.motion_step_sigmas`, per axis with noise.nonholonomic_sigma_mps) in GTSAM's
    [w; v] order."""
    s = motion_step_sigmas(tau, n)
    return gtsam.noiseModel.Diagonal.Sigmas(np.r_[s[3:], s[:3]])


def biased_motion_factor(key_i: int, key_j: int, key_b: int, u: np.ndarray, tau_s: float, noise) -> gtsam.CustomFactor:
    """The velocity-input motion factor with a gyro bias variable ``key_b`` (Vector3, rad/s, body frame) on the
    measured twist u = [v; w] (slamlab order) held over tau_s: error ``Log(exp(tau (u - [0; b]))^-1 X_i^-1 X_j)``
    in GTSAM's [w; v] order with analytic Jacobians (:func:`factors.between.biased_motion_error_gtsam`, right
    increments = GTSAM's Pose3 retraction). At b = 0 its error is BetweenFactorPose3's with
    ``exp(tau u)``; ``noise`` is that factor's (:func:`_between_noise`)."""
    u = np.asarray(u, dtype=float).copy()

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        ki, kj, kb = this.keys()
        e, J_i, J_j, J_b = biased_motion_error_gtsam(values.atPose3(ki), values.atPose3(kj), u, tau_s,
                                                     values.atVector(kb), jacobians is not None)
        if jacobians is not None:
            jacobians[0], jacobians[1], jacobians[2] = J_i, J_j, J_b
        return e

    return gtsam.CustomFactor(noise, gtsam.KeyVector([key_i, key_j, key_b]), error)


def _gyro_bias_extra(values: gtsam.Values, key: int, cov_of) -> dict[str, list[float] | None]:
    """The final gyro bias estimate [rad/s] of a velocity-input graph with a bias variable and its marginal sigma
    (``cov_of(key)`` -> 3x3, None where the solver gives no marginal)."""
    out: dict[str, list[float] | None] = {"gyro_bias_radps": np.asarray(values.atVector(key), float).tolist(),
                                          "gyro_bias_sigma_radps": None}
    try:
        cov = cov_of(key)
    except RuntimeError:
        cov = None
    if cov is not None:
        out["gyro_bias_sigma_radps"] = np.sqrt(np.diag(np.asarray(cov))).tolist()
    return out


def _prior_noise(n: VislamNoiseConfig):
    return gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, n.prior_sigma_rad), np.full(3, n.prior_sigma_m)])


def _landmark_priors(values: gtsam.Values, sigma_m: float) -> gtsam.NonlinearFactorGraph:
    fg = gtsam.NonlinearFactorGraph()
    noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma_m)
    for key in gtsam.KeyVector(values.keys()):
        if gtsam.Symbol(key).chr() == ord("l"):
            fg.add(gtsam.PriorFactorPoint3(key, values.atPoint3(key), noise))
    return fg


def _cheirality_violations(values: gtsam.Values, book: _StereoBook) -> int:
    """Observations whose final landmark estimate lies behind the camera (they stopped constraining)."""
    bad = 0
    for k, ids in enumerate(book.observed):
        T_c_w = book.seq.T_c_i @ inv_se3(values.atPose3(X(k)).matrix())
        for j in ids.tolist():
            if j in book.in_graph and values.exists(L(j)):
                m = values.atPoint3(L(j))
                if (T_c_w[:3, :3] @ m + T_c_w[:3, 3])[2] <= 0:
                    bad += 1
    return bad


def _stereo_factors_behind(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, T_c_i: np.ndarray) -> int:
    """Stereo factors whose landmark lies behind the camera in ``values`` (GenericStereoFactor3D then gives a
    constant error with a zero Jacobian: such a landmark never comes back)."""
    bad = 0
    for i in range(graph.size()):
        f = graph.at(i)
        keys = f.keys() if f is not None else []
        if isinstance(f, gtsam.GenericStereoFactor3D) or (  # or a prewhitened one: (X(k-1), X(k), L(j))
                isinstance(f, gtsam.CustomFactor) and len(keys) == 3 and _is_landmark(keys[2])):
            kx, kl = keys[-2], keys[-1]
            T_c_w = T_c_i @ inv_se3(values.atPose3(kx).matrix())
            m = values.atPoint3(kl)
            bad += int((T_c_w[2, :3] @ m + T_c_w[2, 3]) <= 0)
    return bad


def _result(name, kind, stamps_s, values, book, extra, marg=None, gate: TrackGate | None = None) -> EstimatorResult:
    n = len(stamps_s)
    poses = np.array([values.atPose3(X(k)).matrix() for k in range(n)])
    lms = {j: np.asarray(values.atPoint3(L(j))) for j in book.in_graph if values.exists(L(j))}
    covs = None
    lcovs = {}
    if marg is not None:
        covs = np.array([to_ekf_cov(marg.marginalCovariance(X(k))) for k in range(n)])
    extra = dict(extra)
    extra.update(book.stats)
    extra["landmarks_in_graph"] = len(lms)
    extra["cheirality_violations_final"] = _cheirality_violations(values, book)
    if gate is not None:  # landmarks under their original ids; the gate's counts
        lms, lcovs = gate.fold_landmarks(lms, lcovs)
        extra.update(gate.stats)
    return EstimatorResult(name, kind, np.asarray(stamps_s, dtype=float), poses, pose_covs=covs,
                           landmarks=lms, landmark_covs=lcovs, step_unit="frame", extra=extra)


def _marginals(graph, values):
    try:
        return gtsam.Marginals(graph, values)
    except RuntimeError:
        return None


class _Builder:
    """Shared frame-by-frame construction of motion factors for both graph kinds."""

    def __init__(self, seq: VISequence, n: VislamNoiseConfig, g: VislamGtsamConfig, preint: bool) -> None:
        self.T_w_i0, self.n, self.g, self.preint = seq.T_w_i0, n, g, preint
        self.t_prev = 0.0          # stamp and measured twist of the previous frame (velocity input)
        self.u_prev = np.zeros(6)
        # velocity input with noise.gyro_bias_prior_sigma_radps: the gyro bias variables (module docstring)
        self.gyro_bias_sigma = None if preint else n.gyro_bias_prior_sigma_radps
        self.gyro_bias_walk = n.gyro_bias_walk_radps_per_sqrt_s
        self.gyro_bias_guess = np.zeros(3)  # the latest bias estimate handed in (initial values of the next)
        if preint:
            if seq.raw_imu is None:
                raise ValueError("the IMU-preintegration graph needs raw IMU (simulator dataset)")
            if not seq.world_z_up:
                raise ValueError("the IMU-preintegration graph needs a gravity-aligned z-up world at frame 0 "
                                 "(simulator: dataset.initial_pose ground_truth)")
            prm = gtsam.PreintegrationCombinedParams.MakeSharedU(g.gravity_mps2)
            prm.setAccelerometerCovariance(np.eye(3) * n.accel_noise_density**2)
            prm.setGyroscopeCovariance(np.eye(3) * n.gyro_noise_density**2)
            prm.setBiasAccCovariance(np.eye(3) * n.accel_bias_rw_density**2)
            prm.setBiasOmegaCovariance(np.eye(3) * n.gyro_bias_rw_density**2)
            prm.setIntegrationCovariance(np.eye(3) * n.imu_integration_sigma**2)
            self.prm = prm
            self.bias = gtsam.imuBias.ConstantBias()

    @property
    def gyro_bias(self) -> bool:
        """Whether the velocity-input graph has gyro bias variables."""
        return self.gyro_bias_sigma is not None

    def gyro_bias_key(self, k: int) -> int:
        """The gyro bias variable of the interval that starts at frame k: G(k) with a random walk, else G(0)."""
        return G(k) if self.gyro_bias_walk > 0.0 else G(0)

    def initial(self, frame: ViFrame, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """Priors and initial values of frame 0. Preintegration: the initial world velocity is the first
        measured body velocity rotated by the initial pose, with the prior sigma of that measurement."""
        n = self.n
        graph.add(gtsam.PriorFactorPose3(X(0), pose3(self.T_w_i0), _prior_noise(n)))
        values.insert(X(0), pose3(self.T_w_i0))
        if self.gyro_bias:
            graph.add(gtsam.PriorFactorVector(G(0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, self.gyro_bias_sigma)))
            values.insert(G(0), np.zeros(3))
        if self.preint:
            v0 = self.T_w_i0[:3, :3] @ frame.linear_velocity_mps
            graph.add(gtsam.PriorFactorVector(V(0), v0, gtsam.noiseModel.Isotropic.Sigma(3, initial_velocity_sigma_mps(n))))
            graph.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(
                np.r_[np.full(3, n.bias_prior_sigma_accel_mps2), np.full(3, n.bias_prior_sigma_gyro_radps)])))
            values.insert(V(0), v0)
            values.insert(B(0), gtsam.imuBias.ConstantBias())
            self.nav = gtsam.NavState(pose3(self.T_w_i0), v0)
        self.t_prev, self.u_prev = frame.stamp_s, frame.twist

    def step(self, k: int, frame: ViFrame, smoother, online_prev: np.ndarray | None, graph, values) -> np.ndarray:
        """Frame k's motion factors and initial values (frame 0: the priors) for an incremental smoother
        (ISAM2 or a fixed-lag smoother: anything with calculateEstimate*); returns the pose guess."""
        if k == 0:
            self.initial(frame, graph, values)
            return self.T_w_i0
        nav_prev = bias_prev = None
        if self.gyro_bias:
            self.gyro_bias_guess = np.asarray(smoother.calculateEstimateVector(self.gyro_bias_key(k - 1)), float)
        if self.preint:
            nav_prev = gtsam.NavState(smoother.calculateEstimatePose3(X(k - 1)),
                                      smoother.calculateEstimateVector(V(k - 1)))
            bias_prev = smoother.calculateEstimateConstantBias(B(k - 1))
        return self.motion(k, frame, online_prev, graph, values, nav_prev, bias_prev)

    def motion(self, k: int, frame: ViFrame, T_prev: np.ndarray | None, graph, values, nav_prev=None,
               bias_prev=None) -> np.ndarray:
        """Add the factor(s) from frame k-1 to k and initial values of frame k; returns the guess T_w_i(k)."""
        tau = frame.stamp_s - self.t_prev
        if not self.preint:
            if not self.gyro_bias:
                E = exp_se3(tau * self.u_prev)
                graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), pose3(E), _between_noise(tau, self.n)))
            else:
                b = self.gyro_bias_guess
                graph.add(biased_motion_factor(X(k - 1), X(k), self.gyro_bias_key(k - 1), self.u_prev, tau,
                                               _between_noise(tau, self.n)))
                if self.gyro_bias_walk > 0.0:
                    graph.add(gtsam.BetweenFactorVector(G(k - 1), G(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(
                        3, self.gyro_bias_walk * np.sqrt(tau))))
                    values.insert(G(k), b)
                E = exp_se3(tau * (self.u_prev - np.r_[np.zeros(3), b]))
            guess = T_prev @ E
            values.insert(X(k), pose3(guess))
            self.t_prev, self.u_prev = frame.stamp_s, frame.twist
            return guess
        pim = gtsam.PreintegratedCombinedMeasurements(self.prm, bias_prev if bias_prev is not None else self.bias)
        integrate_interval(pim, frame.imu, frame.stamp_s, trapezoid=self.g.imu_integration == "trapezoid")
        graph.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
        nav = nav_prev if nav_prev is not None else self.nav
        b = bias_prev if bias_prev is not None else self.bias
        pred = pim.predict(nav, b)
        values.insert(X(k), pred.pose())
        values.insert(V(k), pred.velocity())
        values.insert(B(k), b)
        self.nav = pred
        self.t_prev, self.u_prev = frame.stamp_s, frame.twist
        return pred.pose().matrix()


# iSAM2's final convergence (gtsam.isam2_final_relinearizations) stops when an update lowers the graph error by
# less than this fraction: GTSAM's Levenberg-Marquardt default relativeErrorTol, the batch graphs' stopping rule
FINAL_RELATIVE_ERROR_TOL = 1e-5


def _isam2_params(g: VislamGtsamConfig, relinearize_skip: int | None = None) -> gtsam.ISAM2Params:
    ip = gtsam.ISAM2Params()
    ip.setRelinearizeThreshold(g.relinearize_threshold)
    ip.relinearizeSkip = g.relinearize_skip if relinearize_skip is None else relinearize_skip
    # check only the variables whose delta this update touched (top of the Bayes tree), not all of
    # them: the full check made every relinearize_skip-th frame cost 140-320 ms on 2020/0027
    ip.enablePartialRelinearizationCheck = g.partial_relinearization_check
    return ip


class _GraphEstimator(Estimator):
    """A GTSAM smoother configured by the ``noise`` and ``gtsam`` config sections themselves."""

    def __init__(self, name: str, noise: VislamNoiseConfig, gtsam_cfg: VislamGtsamConfig,
                 max_features_per_frame: int | None = None, preintegration: bool = False,
                 tracks: VislamTracksConfig | None = None) -> None:
        super().__init__(name)
        self.n, self.g, self.max_features_per_frame, self.preint = noise, gtsam_cfg, max_features_per_frame, preintegration
        self.tracks = tracks if tracks is not None else VislamTracksConfig()
        self.gate: TrackGate | None = None
        if preintegration:
            self.kind = f"{self.kind}_preint"
            if noise.nonholonomic_sigma_mps is not None:
                raise ConfigError("key 'noise.nonholonomic_sigma_mps': applies only to the velocity-input "
                                  f"estimators; {name!r} integrates raw IMU and would ignore it")

    def frames(self, sequence: VISequence):
        """The frames with the NHC-fused body velocity (noise.nonholonomic_sigma_mps; the sequence as given when
        null): the velocity-input graph's motion factors and its track gate use the same fused twist."""
        return iter(sequence if self.preint else nonholonomic_sequence(sequence, self.n))

    def _new_gate(self, seq: VISequence) -> None:
        """The per-frame track gate shared with the EKF (app/vislam/outliers.py), if enabled."""
        self.gate = TrackGate(seq, self.n, self.tracks) if self.tracks.frame_gate else None

    def _features(self, k: int, frame: ViFrame) -> tuple[np.ndarray, np.ndarray]:
        """Frame k's observations (max_features_per_frame), through the track gate."""
        ids, z = first_features(frame, self.max_features_per_frame)
        if self.gate is not None:
            ids, z = self.gate.frame(k, frame.stamp_s, frame.twist, ids, z)
        return ids, z

    def noise_keys(self) -> tuple[str, ...]:
        """The keys of the ``noise`` section this estimator uses."""
        return graph_noise_keys(self.n, self.g, self.preint)

    def noise_used(self) -> dict[str, float | None]:
        """The noise values (sigmas, densities) this estimator uses, under their config key names."""
        return graph_noise_used(self.n, self.g, self.preint)


class ViIsam2(_GraphEstimator):
    """One iSAM2 update per frame (``step``); the final smoothed estimate (and marginals) in ``finish``."""

    kind = "gtsam_isam2"

    def _new_isam(self) -> gtsam.ISAM2:
        return gtsam.ISAM2(_isam2_params(self.g))

    def start(self, seq: VISequence) -> None:
        self.isam = self._new_isam()
        self.book = _StereoBook(seq, self.n, self.g)
        self.builder = _Builder(seq, self.n, self.g, self.preint)
        self.full_graph, self.full_values = gtsam.NonlinearFactorGraph(), gtsam.Values()  # for recovery only
        self.online: list[np.ndarray] = []
        self.stamps: list[float] = []
        self.recoveries = 0
        self._new_gate(seq)

    def step(self, k: int, frame: ViFrame) -> None:
        ids, z = self._features(k, frame)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        isam = self.isam
        guess = self.builder.step(k, frame, isam, self.online[-1] if k else None, graph, values)

        cache = {k: guess}  # one calculateEstimatePose3 per buffered frame, not per observation

        def pose_of(kk: int) -> np.ndarray:
            if kk not in cache:
                cache[kk] = isam.calculateEstimatePose3(X(kk)).matrix()
            return cache[kk]

        self.book.frame(k, ids, z, pose_of, graph, values,
                        lambda j: np.asarray(isam.calculateEstimatePoint3(L(j))))
        self.full_graph.push_back(graph)
        self.full_values.insert(values)
        try:
            isam.update(graph, values)
        except RuntimeError:
            # under-determined system: rebuild from everything so far with weak landmark priors
            self.recoveries += 1
            isam = self.isam = self._new_isam()
            fg = gtsam.NonlinearFactorGraph(self.full_graph)
            fg.push_back(_landmark_priors(self.full_values, self.n.recovery_landmark_prior_sigma_m))
            isam.update(fg, self.full_values)
        self.online.append(isam.calculateEstimatePose3(X(k)).matrix())
        self.stamps.append(frame.stamp_s)

    def _converge_at_end(self) -> int:
        """Up to ``gtsam.isam2_final_relinearizations`` updates that relinearise every variable and solve the
        whole tree (Gauss-Newton steps on iSAM2's own graph), until the graph error decreases by less than
        FINAL_RELATIVE_ERROR_TOL of itself (a Gauss-Newton step that raised it would be kept: iSAM2 has no
        undo); returns the number of updates done."""
        if not self.g.isam2_final_relinearizations:
            return 0
        err = self.full_graph.error(self.isam.calculateEstimate())
        done = 0
        for _ in range(self.g.isam2_final_relinearizations):
            up = gtsam.ISAM2UpdateParams()
            up.force_relinearize = True  # every variable, not only those beyond relinearize_threshold
            up.forceFullSolve = True     # back-substitute the whole tree (no wildfire stop)
            try:
                self.isam.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), up)
            except RuntimeError:  # an indeterminant relinearised system: keep the estimate reached so far
                break
            done += 1
            new = self.full_graph.error(self.isam.calculateEstimate())
            if err - new < FINAL_RELATIVE_ERROR_TOL * err:
                break
            err = new
        return done

    def finish(self) -> EstimatorResult:
        self.book.finish()
        done = self._converge_at_end()
        current = self.isam.calculateEstimate()
        self.final_values = current  # ViBatch(batch_init="isam2") starts from it
        marg = _marginals(self.full_graph, current) if self.g.compute_marginals else None
        res = _result(self.name, self.kind, self.stamps, current, self.book,
                      {"indeterminant_recoveries": self.recoveries, "final_relinearizations": done,
                       "online_ate_note": "poses = final smoothed estimate; extra.online_final_position_m = "
                                          "the filtered estimate of the last frame"}, marg, self.gate)
        res.extra["online_final_position_m"] = self.online[-1][:3, 3].tolist()
        if self.builder.gyro_bias:
            res.extra.update(_gyro_bias_extra(current, self.builder.gyro_bias_key(len(self.stamps) - 1),
                                              marg.marginalCovariance if marg is not None else self.isam.marginalCovariance))
        return res


def _optimize_lm(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int,
                 lambda_initial: float, python_loop: bool = False) -> tuple[gtsam.Values, int, list[float]]:
    """Levenberg-Marquardt; returns the result, the iteration count and each iteration's wall time [ms]
    (GTSAM's iteration hook; the first also holds the optimizer's start). ``python_loop``: the same algorithm
    driven from Python (:func:`_lm_python_loop`), for graphs with Python ``CustomFactor``s."""
    if python_loop:
        return _lm_python_loop(graph, values, max_iterations, lambda_initial)
    prm = gtsam.LevenbergMarquardtParams()
    prm.setMaxIterations(max_iterations)
    prm.setlambdaInitial(lambda_initial)
    marks: list[float] = []
    prm.iterationHook = lambda it, err_before, err_after: marks.append(time.perf_counter())
    t0 = time.perf_counter()
    opt = gtsam.LevenbergMarquardtOptimizer(graph, values, prm)
    result = opt.optimize()
    ms = list(1e3 * np.diff(np.r_[t0, marks]))
    return result, int(opt.iterations()), ms


def _lm_python_loop(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, max_iterations: int,
                    lambda_initial: float) -> tuple[gtsam.Values, int, list[float]]:
    """GTSAM's Levenberg-Marquardt (default LevenbergMarquardtParams but ``max_iterations`` / ``lambda_initial``:
    COLAMD ordering of the nonlinear graph, multifrontal Cholesky, damping ``lambda I`` on every variable, lambda
    / 10 after an accepted step and * 10 after a rejected one up to 1e5, a step accepted when the model fidelity
    exceeds 1e-3, the trials of an iteration stopped when the cost changes by less than 1e-5 of itself, the
    iterations stopped by the relative / absolute decrease tolerances 1e-5) with every linearisation and error
    evaluation called from Python on a Python-held ``gtsam.Values``.

    Why: a ``gtsam.CustomFactor`` called from inside a GTSAM optimizer receives that optimizer's Values as a COPY
    (pybind11 copies an unregistered C++ object handed to Python), one copy of every variable per factor call;
    called with a Python-held Values it gets a reference. On 2020/0027 (1105 bias motion factors, 5626
    variables) that made one LM iteration 7-12x the CPU time of its linearisation + solve + error
    (docs/vislam_real_drives.md section 14)."""
    lambda_factor, lambda_upper, min_fidelity, rel_tol, abs_tol = 10.0, 1e5, 1e-3, 1e-5, 1e-5
    ordering = graph.orderingCOLAMD()
    current = gtsam.Values(values)
    error = graph.error(current)
    lam = lambda_initial
    zero = current.zeroVectors()
    keys = list(current.keys())
    dims = [len(zero.at(k)) for k in keys]
    iterations, ms = 0, []
    t0 = time.perf_counter()
    while iterations < max_iterations and error > 0.0:
        previous = error
        linear = graph.linearize(current)
        old_linear_error = linear.error(zero)
        while True:  # one iteration: lambda trials until a step is accepted or the search stops
            damped = gtsam.GaussianFactorGraph()
            damped.push_back(linear)
            for k, d in zip(keys, dims):
                damped.push_back(gtsam.JacobianFactor(k, np.eye(d), np.zeros(d),
                                                      gtsam.noiseModel.Isotropic.Sigma(d, 1.0 / np.sqrt(lam))))
            accepted = stop = False
            try:
                delta = damped.optimize(ordering)
            except RuntimeError as exc:  # an indeterminate damped system: a failed trial (GTSAM's LM tries a
                if "ndetermina" not in str(exc):  # larger lambda); any other error propagates, as from GTSAM
                    raise
                delta = None
            if delta is not None:
                linear_change = old_linear_error - linear.error(delta)
                if linear_change >= 0.0:
                    trial = current.retract(delta)
                    trial_error = graph.error(trial)
                    cost_change = error - trial_error
                    if linear_change > np.finfo(float).eps * old_linear_error:
                        accepted = cost_change / linear_change > min_fidelity
                    stop = abs(cost_change) < rel_tol * error
            if accepted:
                current, error = trial, trial_error
                lam /= lambda_factor
                iterations += 1
                break
            if stop:
                break
            lam *= lambda_factor
            if lam >= lambda_upper:
                break
        ms.append(1e3 * (time.perf_counter() - t0))
        decrease = previous - error
        if error <= 0.0 or decrease <= abs_tol or decrease / previous <= rel_tol:
            break
    return current, iterations, list(np.diff(np.r_[0.0, ms]))


class ViBatch(_GraphEstimator):
    """Levenberg-Marquardt on the full graph. ``step`` adds one frame's factors and initial values
    (from dead reckoning) or, with ``batch_init="isam2"``, runs one update of an iSAM2 pass whose final
    estimate gives the initial values; ``finish`` builds (isam2) and solves the graph. Each LM iteration's
    time is in ``extra["iteration_ms"]``."""

    kind = "gtsam_batch"

    def start(self, seq: VISequence) -> None:
        self.graph, self.values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        self.book = _StereoBook(seq, self.n, self.g)
        self.builder = _Builder(seq, self.n, self.g, self.preint)
        self.T_c_i = seq.T_c_i
        self.guesses: list[np.ndarray] = [seq.T_w_i0]
        self.stamps: list[float] = []
        self.frames_kept: list[ViFrame] = []
        self.inner: ViIsam2 | None = None
        self.seq = seq
        self._new_gate(seq)
        if self.g.batch_init == "isam2":
            # LM continues from the pass: no final convergence of iSAM2 there
            inner_g = self.g.model_copy(update={"compute_marginals": False, "isam2_final_relinearizations": 0})
            self.inner = ViIsam2(f"{self.name}_init", self.n, inner_g,
                                 self.max_features_per_frame, self.preint, self.tracks)
            self.inner.start(seq)

    def step(self, k: int, frame: ViFrame) -> None:
        self.stamps.append(frame.stamp_s)
        if self.inner is not None:
            self.inner.step(k, frame)
            self.frames_kept.append(frame)
            return
        graph, values, guesses = self.graph, self.values, self.guesses
        ids, z = self._features(k, frame)
        if k == 0:
            self.builder.initial(frame, graph, values)
        else:
            t_prev, u_prev = self.builder.t_prev, self.builder.u_prev
            guesses.append(self.builder.motion(k, frame, guesses[-1], graph, values))
            if self.preint:
                # raw-IMU dead reckoning drifts quadratically (accel bias): over 30 s it is tens of
                # metres off, the stereo gate then drops most observations and LM starts far from
                # the optimum. Initial values (only) from the body-velocity dead reckoning instead.
                guesses[-1] = guesses[-2] @ exp_se3((frame.stamp_s - t_prev) * u_prev)
                values.update(X(k), pose3(guesses[-1]))
                values.update(V(k), guesses[-1][:3, :3] @ frame.linear_velocity_mps)
        self.book.frame(k, ids, z, lambda kk: guesses[kk], graph, values)

    def _build_from_isam2(self) -> None:
        """The same factors, built at the iSAM2 pass's poses, with its estimate as initial values."""
        self.inner.finish()
        init = self.inner.final_values
        graph, values, guesses = self.graph, self.values, self.guesses
        self._new_gate(self.seq)  # the same gate decisions as the iSAM2 pass (measurements only)
        for k, frame in enumerate(self.frames_kept):
            ids, z = self._features(k, frame)
            if k == 0:
                self.builder.initial(frame, graph, values)
            else:
                self.builder.motion(k, frame, guesses[-1], graph, values)  # the same factors; values replaced
                guesses.append(init.atPose3(X(k)).matrix())
                values.update(X(k), init.atPose3(X(k)))
            if self.preint:
                values.update(V(k), init.atVector(V(k)))
                values.update(B(k), init.atConstantBias(B(k)))
            self.book.frame(k, ids, z, lambda kk: guesses[kk], graph, values,
                            lambda j: np.asarray(init.atPoint3(L(j))) if init.exists(L(j)) else self.book.landmark_init[j])
        if self.builder.gyro_bias:  # gyro bias variables: iSAM2's estimate
            for key in gtsam.KeyVector(values.keys()):
                if gtsam.Symbol(key).chr() == ord("g"):
                    values.update(key, init.atVector(key))
        # landmarks: iSAM2's estimate (the book triangulated at iSAM2's poses otherwise)
        for j in self.book.in_graph:
            if init.exists(L(j)):
                values.update(L(j), init.atPoint3(L(j)))

    def finish(self) -> EstimatorResult:
        g = self.g
        if self.inner is not None:
            self._build_from_isam2()
        self.book.finish()
        graph, values = self.graph, self.values
        recoveries = 0
        # the bias motion factors and the prewhitened stereo factors are Python CustomFactors: LM driven from Python
        py = self.builder.gyro_bias or self.book.ar1
        try:
            current, iters, iteration_ms = _optimize_lm(graph, values, g.batch_max_iterations, g.batch_lambda_initial, py)
        except RuntimeError:
            recoveries += 1
            graph.push_back(_landmark_priors(values, self.n.recovery_landmark_prior_sigma_m))
            current, iters, iteration_ms = _optimize_lm(graph, values, g.batch_max_iterations, g.batch_lambda_initial, py)
        behind = _stereo_factors_behind(graph, current, self.T_c_i) if g.batch_retry_lambda is not None else 0
        retry = "none"
        if behind:
            cur2, iters2, ms2 = _optimize_lm(graph, values, g.batch_max_iterations, g.batch_retry_lambda, py)
            e1, e2 = graph.error(current), graph.error(cur2)
            retry = "kept_retry" if e2 < e1 else "kept_first"
            iters += iters2
            iteration_ms += ms2
            if e2 < e1:
                current = cur2
        marg = _marginals(graph, current) if g.compute_marginals else None
        res = _result(self.name, self.kind, self.stamps, current, self.book,
                      {"indeterminant_recoveries": recoveries, "lm_iterations": iters,
                       "iteration_ms": iteration_ms,
                       "final_error": float(graph.error(current)), "batch_init": g.batch_init,
                       "lm_retry": retry, "lm_behind_factors_first": behind}, marg, self.gate)
        if self.builder.gyro_bias:
            m = marg if marg is not None else _marginals(graph, current)
            res.extra.update(_gyro_bias_extra(current, self.builder.gyro_bias_key(len(self.stamps) - 1),
                                              m.marginalCovariance if m is not None else (lambda key: None)))
        return res


def _is_landmark(key: int) -> bool:
    return gtsam.Symbol(key).chr() == ord("l")


class ViFixedLag(_GraphEstimator):
    """Fixed-lag smoother (``gtsam.IncrementalFixedLagSmoother``: iSAM2 + marginalisation of the keys older
    than ``fixed_lag_s``) on the same graphs as ViIsam2 (``_Builder`` motion factors, ``_StereoBook``).

    Key timestamps: X/V/B(k) get t_k; a landmark gets the stamp of its latest observation (refreshed on
    every frame that observes it, also when the observation is gated out), so it stays while it is tracked. The smoother marginalises, inside update k, every
    key with stamp < t_k - lag; the same rule is mirrored here (a lazy heap over landmark stamps, a pointer
    over frames) so that each leaving key's latest in-window estimate is read just before update k.
    Observations of marginalised landmarks are skipped (``obs_of_marginalised_landmarks``); buffered
    observations from frames that left the window still triangulate new landmarks (with the kept
    per-frame estimates) but make no factor (``obs_outside_window_skipped``).
    Result poses: each frame's estimate when it left the window, the final estimate for frames still in it;
    landmarks: the final window's plus the marginalised ones' last estimates. No marginals (the full
    graph no longer exists).
    """

    kind = "gtsam_fixed_lag"

    def _new_smoother(self):
        return gtsam.IncrementalFixedLagSmoother(self.g.fixed_lag_s, _isam2_params(self.g, self.g.fixed_lag_relinearize_skip))

    def _rebuild(self, old, graph, values, k: int, stamp: dict[int, float]):
        """After a solver exception: a new smoother on the old one's window (factors incl. the marginal
        factors, linearisation point), frame k's factors unless the failed update already holds them, and
        weak priors on all landmarks (as ViIsam2's recovery)."""
        old_f = old.getFactors()
        fg = gtsam.NonlinearFactorGraph()
        for i in range(old_f.size()):
            f = old_f.at(i)
            if f is not None:
                fg.add(f)
        vals = gtsam.Values(old.getLinearizationPoint())
        if not vals.exists(X(k)):
            fg.push_back(graph)
            vals.insert(values)
        fg.push_back(_landmark_priors(vals, self.n.recovery_landmark_prior_sigma_m))
        sm = self._new_smoother()
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        for key in gtsam.KeyVector(vals.keys()):
            ts[key] = stamp[key]
        sm.update(fg, vals, ts)
        return sm

    def start(self, seq: VISequence) -> None:
        self.sm = self._new_smoother()
        self.book = _StereoBook(seq, self.n, self.g)
        self.book.stats.update(obs_of_marginalised_landmarks=0, obs_outside_window_skipped=0)
        self.builder = _Builder(seq, self.n, self.g, self.preint)
        self.t: list[float] = []  # frame stamps
        self.stamp: dict[int, float] = {}  # key -> stamp given to the smoother, for the keys in the window
        self.heap: list[tuple[float, int]] = []  # (stamp, landmark id); stale entries skipped on pop
        self.left_pose: dict[int, np.ndarray] = {}  # frame -> estimate when it left the window
        self.lm_last: dict[int, np.ndarray] = {}  # marginalised landmark -> its last estimate
        self.online: list[np.ndarray] = []
        self.recoveries = 0
        self._new_gate(seq)

    def _frame_keys(self, kk: int) -> tuple[int, ...]:
        if self.preint:
            return (X(kk), V(kk), B(kk))
        return (X(kk), G(kk)) if self.builder.gyro_bias and self.builder.gyro_bias_walk > 0.0 else (X(kk),)

    def step(self, k: int, frame: ViFrame) -> None:
        g, book, stamp, heap, left_pose, t = self.g, self.book, self.stamp, self.heap, self.left_pose, self.t
        t.append(frame.stamp_s)
        ids, z = self._features(k, frame)
        sm = self.sm
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        guess = self.builder.step(k, frame, sm, self.online[-1] if k else None, graph, values)
        cache = {k: guess}

        def pose_of(kk: int) -> np.ndarray:
            if kk not in cache:
                cache[kk] = left_pose[kk] if kk in left_pose else sm.calculateEstimatePose3(X(kk)).matrix()
            return cache[kk]

        book.frame(k, ids, z, pose_of, graph, values, lambda j: np.asarray(sm.calculateEstimatePoint3(L(j))))
        new_ts = gtsam.FixedLagSmootherKeyTimestampMap()
        for key in gtsam.KeyVector(values.keys()):
            new_ts[key] = t[k]
        if self.builder.gyro_bias and self.builder.gyro_bias_walk == 0.0:
            new_ts[G(0)] = t[k]  # the one constant bias stays in the window
        for j in ids.tolist():  # every landmark in the window observed now (also by an
            if j in book.in_graph and j not in book.gone:  # observation the gate dropped): refreshed
                new_ts[L(j)] = t[k]
        for key, tk in new_ts.items():
            stamp[key] = tk
            if _is_landmark(key):
                heapq.heappush(heap, (tk, gtsam.Symbol(key).index()))
        # keys the smoother marginalises inside this update: read their latest estimates first
        cutoff = t[k] - g.fixed_lag_s
        leaving_frames = []
        m = book.first_frame
        while m < k and t[m] < cutoff:
            leaving_frames.append((m, pose_of(m)))
            m += 1
        leaving_lms = []
        while heap and heap[0][0] < cutoff:
            tj, j = heapq.heappop(heap)
            if stamp.get(L(j)) == tj:
                leaving_lms.append((j, np.asarray(sm.calculateEstimatePoint3(L(j)))))
        try:
            sm.update(graph, values, new_ts)
        except RuntimeError:
            self.recoveries += 1
            sm = self.sm = self._rebuild(sm, graph, values, k, stamp)
        for mm, T in leaving_frames:
            left_pose[mm] = T
            for key in self._frame_keys(mm):
                del stamp[key]
        book.first_frame = m
        for j, mj in leaving_lms:
            self.lm_last[j] = mj
            book.gone.add(j)
            del stamp[L(j)]
        self.online.append(sm.calculateEstimatePose3(X(k)).matrix())

    def finish(self) -> EstimatorResult:
        book, sm, left_pose = self.book, self.sm, self.left_pose
        n = len(self.t)
        book.finish()
        final = sm.calculateEstimate()
        window_keys = set(sm.timestamps().keys())
        values = gtsam.Values()
        for k in range(n):
            values.insert(X(k), pose3(left_pose[k]) if k in left_pose else final.atPose3(X(k)))
        for j in book.in_graph:
            if final.exists(L(j)):
                values.insert(L(j), final.atPoint3(L(j)))
            elif j in self.lm_last:
                values.insert(L(j), gtsam.Point3(*self.lm_last[j]))
        res = _result(self.name, self.kind, self.t, values, book,
                      {"indeterminant_recoveries": self.recoveries, "fixed_lag_s": self.g.fixed_lag_s,
                       "marginalised_landmarks": len(book.gone), "frames_in_window_final": n - len(left_pose),
                       # 0 unless the mirrored marginalisation rule disagrees with the smoother's window
                       "window_key_mismatch": len(window_keys ^ set(self.stamp)),
                       "online_ate_note": "poses = estimate when the frame left the window"}, gate=self.gate)
        res.extra["online_final_position_m"] = self.online[-1][:3, 3].tolist()
        if self.builder.gyro_bias:
            res.extra.update(_gyro_bias_extra(final, self.builder.gyro_bias_key(n - 1), sm.marginalCovariance))
        return res

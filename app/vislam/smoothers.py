"""GTSAM smoothers on the same inputs as the EKF: velocity-input graph and IMU-preintegration graph.

Velocity-input graph (identical information to the EKF):
- ``X(k)``: Pose3 = ``T_w_i`` at frame k; prior on X(0) = the known initial pose (EKF prior sigmas).
- ``BetweenFactorPose3(X(k), X(k+1), exp(tau_k hat(u_k)))`` with noise sigmas ``tau_k * sigma`` in
  GTSAM's [rot; trans] order (the EKF's W: the motion noise enters as a body-frame perturbation of the
  pose at k+1, the same as a BetweenFactor's error ``Log(meas^-1 X_k^-1 X_{k+1})``).
- ``GenericStereoFactor3D(StereoPoint2(uL, uR, vL), Isotropic(3, sigma_px), X(k), L(j),
  Cal3_S2Stereo(fx, fy, 0, cx, cy, b), body_P_sensor=T_i_c)`` under a Huber kernel. GTSAM's stereo
  point has one row coordinate (rectified), so ``vR`` is not used (the EKF uses all four numbers).
- A landmark enters the graph once it has >= ``min_observations`` usable observations (a landmark
  seen once is unconstrained along the ray for a Huber-weighted graph -> IndeterminantLinearSystem);
  its initial value is triangulated from its first observation with the current pose estimate.
  Every observation with a positive disparity becomes a factor (non-positive ones are counted in
  "cheirality_skipped"); ``min_disparity_px`` only limits which observations are TRIANGULATED for the
  initial value. There is deliberately no cut on an observation's measured depth: selecting observations
  by their own noisy disparity keeps the too-large disparities of far landmarks and drops the too-small
  ones, so far landmarks come out too near and the whole trajectory too short (simulator, 30 s, 1 px:
  scale -0.74 %, batch ATE 0.46 m with EXACT velocities; without the cut 0.07 m; docs/vislam.md). An
  optional ``max_depth_m`` is applied per LANDMARK, to the mean of its agreeing triangulations (a landmark
  skipped as too far is retried with its next observations; ``far_landmarks_skipped`` counts attempts);
  ``observation_max_depth_m`` restores the per-observation cut (real-data configs, as an outlier filter).
- iSAM2: one update per frame; batch: Levenberg-Marquardt on the full graph from the dead-reckoning
  + triangulation initial values (or, ``batch_init="isam2"``, from an iSAM2 pass); if LM's result has stereo
  factors with the landmark behind the camera (flipped by a ~Gauss-Newton first step: constant error, zero
  Jacobian, stuck), LM is re-run with ``batch_retry_lambda`` and the lower-error result kept; fixed-lag
  (``ViFixedLag``): the same per-frame updates into a ``gtsam.IncrementalFixedLagSmoother`` that
  marginalises keys older than ``fixed_lag_s`` (relinearisation checked every ``fixed_lag_relinearize_skip``
  updates, so leaving keys are not marginalised at a stale linearisation point).
If GTSAM throws (IndeterminantLinearSystemException and similar arrive as RuntimeError), the run is
not aborted: weak priors (``fallback_landmark_sigma_m``) are added on all landmarks, the solver is
rebuilt, the event is counted in ``extra["indeterminant_recoveries"]``.

IMU-preintegration graph (simulator raw IMU): ``X(k)``, ``V(k)`` (world velocity m/s), ``B(k)``
(imuBias.ConstantBias) per camera frame; ``CombinedImuFactor`` from ``PreintegratedCombinedMeasurements``
with ``PreintegrationCombinedParams.MakeSharedU(g)`` (z-up world). ``set*Covariance`` take sigma^2 of
continuous-time densities (accel (m/s^2)^2/Hz, gyro (rad/s)^2/Hz, bias random walk); the stereo
factors are those of the velocity graph.
"""
from __future__ import annotations

import dataclasses
import heapq
import time
from dataclasses import dataclass

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, L, V, X

from app.vislam.data.ece276a import VISequence
from app.core.estimator import Estimator, EstimatorResult, StepCallback
from factors.se3 import exp_se3, inv_se3
from factors.stereo import landmark_from_stereo

# initialisation: triangulations of one landmark from different frames agree within
# INIT_AGREE_REL * range + INIT_AGREE_ABS_M (stereo depth error grows with range; DR pose drift ~0.5 m)
INIT_AGREE_REL = 0.1
INIT_AGREE_ABS_M = 1.0
MAX_PENDING = 6  # observations buffered per not-yet-initialised landmark

# permutation between slamlab's [v; w] and GTSAM's [w; v] tangent order
_PERM = np.r_[3, 4, 5, 0, 1, 2]


@dataclass(frozen=True)
class ViGraphParams:
    sigma_px: float = 2.0
    sigma_v_mps: float = 0.5
    sigma_w_radps: float = 0.05
    prior_sigma_m: float = 1e-3
    prior_sigma_rad: float = 1e-4
    # GTSAM's Robust model applies the m-estimator to the NORM of the whitened 3-vector, so 1.345 (the
    # scalar 95 %-efficiency value) down-weights 61 % of exact-model inliers; sqrt(chi2_3(0.95)) = 2.80
    huber_k: float = 2.8
    min_observations: int = 2
    min_disparity_px: float = 1.0
    max_depth_m: float | None = None  # per landmark (mean triangulation), None = no limit
    # per OBSERVATION (the old rule: disparity >= min_disparity_px and measured depth <= this). Biased under
    # Gaussian pixel noise (module docstring); on the real files it acts as an outlier filter for bad
    # far matches (2020/0027 iSAM2 ATE 9.5 m with it, 10.2 m without: docs/vislam.md)
    observation_max_depth_m: float | None = None
    max_features_per_frame: int | None = None
    relinearize_threshold: float = 0.1
    relinearize_skip: int = 10
    partial_relinearization_check: bool = True
    batch_max_iterations: int = 50
    # Batch LM start. "dead_reckoning": DR (+ single-pose triangulation) initial values; "isam2": an iSAM2 pass
    # on the same inputs first (graph built at its poses, LM from its estimate; its time is in runtime_s,
    # extra["init_s"]). From DR, GTSAM's default lambdaInitial 1e-5 makes LM's first step ~Gauss-Newton: over
    # 30 s it throws far landmarks behind the camera, where GenericStereoFactor3D returns a constant error (2 fx
    # per row) with a ZERO Jacobian, so they never come back and LM stops in a worse minimum (sim_preint seed 1:
    # error 138667 vs 39667 at the iSAM2 solution, ATE 0.244 vs 0.148 m; docs/vislam.md).
    batch_init: str = "dead_reckoning"
    # LM's initial damping (GTSAM's default 1e-5). 1.0 from the start also avoids the flips on the simulator,
    # but needs 171 iterations on 2020/0027 (ATE 13.2 m at the 50-iteration cap vs 9.56 m): not the default
    batch_lambda_initial: float = 1e-5
    # If LM's result has stereo FACTORS whose landmark is behind the camera (flipped during LM; the initial
    # values have none: the gate requires a positive depth), LM is re-run from the same initial values with
    # this lambdaInitial and the lower-error result is kept (extra["lm_retry"], "lm_behind_factors_first"). None = no retry (old).
    # Simulator: triggers where LM flipped landmarks (sim_preint seed 1 both graphs, seed 2 preint); 2020/0027
    # never triggers (no factor behind the camera at its result).
    batch_retry_lambda: float | None = 1.0
    fallback_landmark_sigma_m: float = 100.0
    landmark_prior_sigma_m: float | None = 50.0
    factor_gate_px: float = 50.0  # drop an observation this far from the landmark's initial reprojection  # weak prior at the triangulated initial value
    compute_marginals: bool = False
    fixed_lag_s: float = 3.0  # ViFixedLag: window length [s] (keys older than newest stamp - lag are marginalised)
    # ViFixedLag's relinearize_skip (None = relinearize_skip, the old behaviour). A key leaves the window with
    # a marginal factor linearised at its CURRENT linearisation point; checked only every 10th update, a
    # pose/landmark may leave still linearised at its dead-reckoning / triangulation guess and the
    # marginal then anchors the window there (sim_preint seed 1, velocity graph: ATE 0.438 -> 0.147 m with 1)
    fixed_lag_relinearize_skip: int | None = 1
    # IMU preintegration
    velocity_prior_sigma_mps: float = 0.1
    bias_prior_sigma_accel_mps2: float = 0.1
    bias_prior_sigma_gyro_radps: float = 0.01
    integration_sigma: float = 1e-4
    imu_integration: str = "trapezoid"  # or "euler" (hold each sample over its interval)


def _pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, dtype=float))


def to_ekf_cov(cov_gtsam_rot_trans: np.ndarray) -> np.ndarray:
    """GTSAM Pose3 marginal ([w; v], right perturbation of T_w_i) -> slamlab [v; w]."""
    return cov_gtsam_rot_trans[np.ix_(_PERM, _PERM)]


class _StereoBook:
    """Buffers stereo observations until a landmark has enough of them; builds the factors."""

    def __init__(self, seq: VISequence, p: ViGraphParams) -> None:
        self.seq, self.p = seq, p
        c = seq.calib
        self.K = gtsam.Cal3_S2Stereo(c.fx_px, c.fy_px, 0.0, c.cx_px, c.cy_px, c.baseline_m)
        base = gtsam.noiseModel.Isotropic.Sigma(3, p.sigma_px)
        self.noise = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(p.huber_k), base)
        self.body_P_sensor = _pose3(seq.T_i_c)
        if p.landmark_prior_sigma_m is not None:
            self.lm_prior = gtsam.noiseModel.Isotropic.Sigma(3, p.landmark_prior_sigma_m)
        self.pending: dict[int, list[tuple[int, np.ndarray]]] = {}
        self.in_graph: set[int] = set()
        self.landmark_init: dict[int, np.ndarray] = {}
        # fixed-lag window (inert for iSAM2 / batch): landmarks marginalised out of the smoother (their
        # observations are skipped, counted in stats["obs_of_marginalised_landmarks"]) and the oldest frame
        # still in the window (older buffered observations still triangulate, but make no factor)
        self.gone: set[int] = set()
        self.first_frame = 0
        self.stats = {"gated_observations": 0, "init_outliers_dropped": 0, "cheirality_skipped": 0, "single_observation_landmarks": 0, "stereo_factors": 0, "far_landmarks_skipped": 0}

    def factor(self, k: int, j: int, z: np.ndarray) -> gtsam.GenericStereoFactor3D:
        self.stats["stereo_factors"] += 1
        return gtsam.GenericStereoFactor3D(gtsam.StereoPoint2(z[0], z[2], z[1]), self.noise, X(k), L(j),
                                           self.K, self.body_P_sensor)

    def usable(self, z: np.ndarray) -> np.ndarray:
        """Observations that become factors: positive disparity (no selection on the measured depth unless
        ``observation_max_depth_m`` is set)."""
        disp = z[:, 0] - z[:, 2]
        if self.p.observation_max_depth_m is None:
            return disp > 0.0
        ok = disp >= self.p.min_disparity_px
        depth = self.seq.calib.fx_px * self.seq.calib.baseline_m / np.where(ok, disp, 1.0)
        return ok & (depth <= self.p.observation_max_depth_m)

    def frame(self, k: int, T_w_i_of, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """Add frame k's observations: factors for landmarks in the graph, new landmarks when ready.
        ``T_w_i_of(k)`` returns the current estimate of a pose (for triangulation)."""
        ids, z = self.seq.obs_ids[k], self.seq.obs_z[k]
        ok = self.usable(z)
        self.stats["cheirality_skipped"] += int((~ok).sum())
        for j, zz in zip(ids[ok].tolist(), z[ok]):
            if j in self.gone:
                self.stats["obs_of_marginalised_landmarks"] += 1
                continue
            if j in self.in_graph:
                if not self._reprojection_ok(self.landmark_init[j], T_w_i_of(k), zz):
                    self.stats["gated_observations"] += 1
                    continue
                graph.add(self.factor(k, j, zz))
                continue
            buf = self.pending.setdefault(j, [])
            buf.append((k, zz))
            if len(buf) >= self.p.min_observations:
                self._try_admit(j, k, buf, T_w_i_of, graph, values)

    def _reprojection_ok(self, m_w: np.ndarray, T_w_i: np.ndarray, z: np.ndarray) -> bool:
        T_c_w = self.seq.T_c_i @ inv_se3(T_w_i)
        pc = T_c_w[:3, :3] @ m_w + T_c_w[:3, 3]
        return bool(pc[2] > 0 and np.linalg.norm(project_point(self.seq.calib, pc) - z[[0, 1, 2]]) <= self.p.factor_gate_px)

    def _try_admit(self, j: int, k: int, buf, T_w_i_of, graph, values) -> None:
        """Landmark j enters the graph when >= min_observations triangulations agree with their median."""
        disp = np.array([zk[0] - zk[2] for _, zk in buf])
        tri = disp >= self.p.min_disparity_px  # only these are triangulated (depth ~ 1/disparity)
        if tri.sum() < self.p.min_observations:
            return
        pts = np.full((len(buf), 3), np.nan)
        pts[tri] = [landmark_from_stereo(self.seq.calib, T_w_i_of(kk) @ self.seq.T_i_c, zk[None])[0][0]
                    for (kk, zk), t in zip(buf, tri) if t]
        med = np.median(pts[tri], axis=0)
        dist = np.linalg.norm(pts - med, axis=1)
        tol = INIT_AGREE_REL * np.linalg.norm(med - T_w_i_of(k)[:3, 3]) + INIT_AGREE_ABS_M
        agree = tri & (np.nan_to_num(dist, nan=np.inf) < tol)
        if agree.sum() < self.p.min_observations:
            if len(buf) >= MAX_PENDING:
                buf.pop(0)
                self.stats["init_outliers_dropped"] += 1
            return
        m_w = pts[agree].mean(axis=0)
        if self.p.max_depth_m is not None:
            p_c = self.seq.T_c_i @ inv_se3(T_w_i_of(k)) @ np.r_[m_w, 1.0]
            if p_c[2] > self.p.max_depth_m:  # per landmark, never per observation (module docstring)
                self.stats["far_landmarks_skipped"] += 1
                del self.pending[j]
                return
        # low-disparity observations were not triangulated: they join when they reproject near m_w
        use = agree | (~tri & np.array([self._reprojection_ok(m_w, T_w_i_of(kk), zk) for kk, zk in buf]))
        self.stats["init_outliers_dropped"] += int((~use).sum())
        values.insert(L(j), gtsam.Point3(*m_w))
        self.landmark_init[j] = m_w
        if self.p.landmark_prior_sigma_m is not None:
            graph.add(gtsam.PriorFactorPoint3(L(j), gtsam.Point3(*m_w), self.lm_prior))
        for (kk, zk), a in zip(buf, use):
            if a and kk < self.first_frame:
                self.stats["obs_outside_window_skipped"] += 1
            elif a:
                graph.add(self.factor(kk, j, zk))
        self.in_graph.add(j)
        del self.pending[j]

    def finish(self) -> None:
        self.stats["single_observation_landmarks"] = sum(1 for b in self.pending.values() if len(b) < self.p.min_observations)


def project_point(calib, p_c: np.ndarray) -> np.ndarray:
    """(uL, vL, uR) of one camera point."""
    u = calib.fx_px * p_c[0] / p_c[2] + calib.cx_px
    v = calib.fy_px * p_c[1] / p_c[2] + calib.cy_px
    return np.array([u, v, u - calib.fx_px * calib.baseline_m / p_c[2]])


def _between_noise(tau: float, p: ViGraphParams):
    return gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, tau * p.sigma_w_radps), np.full(3, tau * p.sigma_v_mps)])


def _prior_noise(p: ViGraphParams):
    return gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, p.prior_sigma_rad), np.full(3, p.prior_sigma_m)])


def _landmark_priors(values: gtsam.Values, sigma_m: float) -> gtsam.NonlinearFactorGraph:
    g = gtsam.NonlinearFactorGraph()
    noise = gtsam.noiseModel.Isotropic.Sigma(3, sigma_m)
    for key in gtsam.KeyVector(values.keys()):
        if gtsam.Symbol(key).chr() == ord("l"):
            g.add(gtsam.PriorFactorPoint3(key, values.atPoint3(key), noise))
    return g


def _cheirality_violations(seq: VISequence, values: gtsam.Values, n_frames: int, book: _StereoBook) -> int:
    """Observations whose final landmark estimate lies behind the camera (they stopped constraining)."""
    bad = 0
    for k in range(n_frames):
        T_c_w = seq.T_c_i @ inv_se3(values.atPose3(X(k)).matrix())
        for j in seq.obs_ids[k].tolist():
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
        if isinstance(f, gtsam.GenericStereoFactor3D):
            kx, kl = f.keys()
            T_c_w = T_c_i @ inv_se3(values.atPose3(kx).matrix())
            m = values.atPoint3(kl)
            bad += int((T_c_w[2, :3] @ m + T_c_w[2, 3]) <= 0)
    return bad


def _result(name, kind, seq, values, steps, runtime, book, extra, marg=None, unit="frame") -> EstimatorResult:
    n = seq.num_frames
    poses = np.array([values.atPose3(X(k)).matrix() for k in range(n)])
    lms = {j: np.asarray(values.atPoint3(L(j))) for j in book.in_graph if values.exists(L(j))}
    covs = None
    lcovs = {}
    if marg is not None:
        covs = np.array([to_ekf_cov(marg.marginalCovariance(X(k))) for k in range(n)])
    extra = dict(extra)
    extra.update(book.stats)
    extra["landmarks_in_graph"] = len(lms)
    extra["cheirality_violations_final"] = _cheirality_violations(seq, values, n, book)
    return EstimatorResult(name, kind, seq.stamps_s.copy(), poses, steps, runtime, pose_covs=covs,
                           landmarks=lms, landmark_covs=lcovs, step_unit=unit, extra=extra)


def _marginals(graph, values):
    try:
        return gtsam.Marginals(graph, values)
    except RuntimeError:
        return None


class _Builder:
    """Shared frame-by-frame construction of motion factors for both graph kinds."""

    def __init__(self, seq: VISequence, p: ViGraphParams, preint: bool) -> None:
        self.seq, self.p, self.preint = seq, p, preint
        if preint:
            if seq.raw_imu is None or seq.v_w_i0_mps is None:
                raise ValueError("the IMU-preintegration graph needs raw IMU (simulator dataset)")
            imu = seq.raw_imu
            prm = gtsam.PreintegrationCombinedParams.MakeSharedU(imu.gravity_mps2)
            prm.setAccelerometerCovariance(np.eye(3) * imu.accel_noise_density**2)
            prm.setGyroscopeCovariance(np.eye(3) * imu.gyro_noise_density**2)
            prm.setBiasAccCovariance(np.eye(3) * imu.accel_bias_rw_density**2)
            prm.setBiasOmegaCovariance(np.eye(3) * imu.gyro_bias_rw_density**2)
            prm.setIntegrationCovariance(np.eye(3) * p.integration_sigma**2)
            self.prm = prm
            self.nav = gtsam.NavState(_pose3(seq.T_w_i0), seq.v_w_i0_mps)
            self.bias = gtsam.imuBias.ConstantBias()
            self.imu_k = 0

    def initial(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        seq, p = self.seq, self.p
        graph.add(gtsam.PriorFactorPose3(X(0), _pose3(seq.T_w_i0), _prior_noise(p)))
        values.insert(X(0), _pose3(seq.T_w_i0))
        if self.preint:
            graph.add(gtsam.PriorFactorVector(V(0), seq.v_w_i0_mps, gtsam.noiseModel.Isotropic.Sigma(3, p.velocity_prior_sigma_mps)))
            graph.add(gtsam.PriorFactorConstantBias(B(0), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(
                np.r_[np.full(3, p.bias_prior_sigma_accel_mps2), np.full(3, p.bias_prior_sigma_gyro_radps)])))
            values.insert(V(0), seq.v_w_i0_mps)
            values.insert(B(0), gtsam.imuBias.ConstantBias())

    def step(self, k: int, smoother, online_prev: np.ndarray | None, graph, values) -> np.ndarray:
        """Frame k's motion factors and initial values (frame 0: the priors) for an incremental smoother
        (ISAM2 or a fixed-lag smoother: anything with calculateEstimate*); returns the pose guess."""
        if k == 0:
            self.initial(graph, values)
            return self.seq.T_w_i0
        nav_prev = bias_prev = None
        if self.preint:
            nav_prev = gtsam.NavState(smoother.calculateEstimatePose3(X(k - 1)),
                                      smoother.calculateEstimateVector(V(k - 1)))
            bias_prev = smoother.calculateEstimateConstantBias(B(k - 1))
        return self.motion(k, online_prev, graph, values, nav_prev, bias_prev)

    def motion(self, k: int, T_prev: np.ndarray, graph, values, nav_prev=None, bias_prev=None) -> np.ndarray:
        """Add the factor(s) from frame k-1 to k and initial values of frame k; returns the guess T_w_i(k)."""
        seq, p = self.seq, self.p
        tau = seq.stamps_s[k] - seq.stamps_s[k - 1]
        if not self.preint:
            u = np.r_[seq.linear_velocity_mps[k - 1], seq.angular_velocity_radps[k - 1]]
            E = exp_se3(tau * u)
            graph.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), _pose3(E), _between_noise(tau, p)))
            guess = T_prev @ E
            values.insert(X(k), _pose3(guess))
            return guess
        imu = seq.raw_imu
        pim = gtsam.PreintegratedCombinedMeasurements(self.prm, bias_prev if bias_prev is not None else self.bias)
        t0, t1 = seq.stamps_s[k - 1], seq.stamps_s[k]
        st = imu.stamps_s
        i = self.imu_k
        while i + 1 < len(st) and st[i] < t1 - 1e-9:
            if st[i] >= t0 - 1e-9:
                dt = min(st[i + 1], t1) - st[i]
                if dt > 0:
                    if p.imu_integration == "trapezoid":
                        # the mean of the two bracketing samples: the simulator's samples are instantaneous,
                        # holding the first one over dt is a first-order (Euler) error: noise-free,
                        # 200 Hz, 30 s: 0.50 m position drift (Euler) -> see docs/vislam.md
                        a = 0.5 * (imu.accel_mps2[i] + imu.accel_mps2[i + 1])
                        w = 0.5 * (imu.gyro_radps[i] + imu.gyro_radps[i + 1])
                    else:
                        a, w = imu.accel_mps2[i], imu.gyro_radps[i]
                    pim.integrateMeasurement(a, w, dt)
            i += 1
        self.imu_k = i
        graph.add(gtsam.CombinedImuFactor(X(k - 1), V(k - 1), X(k), V(k), B(k - 1), B(k), pim))
        nav = nav_prev if nav_prev is not None else self.nav
        b = bias_prev if bias_prev is not None else self.bias
        pred = pim.predict(nav, b)
        values.insert(X(k), pred.pose())
        values.insert(V(k), pred.velocity())
        values.insert(B(k), b)
        self.nav = pred
        return pred.pose().matrix()


def _isam2_params(p: ViGraphParams, relinearize_skip: int | None = None) -> gtsam.ISAM2Params:
    ip = gtsam.ISAM2Params()
    ip.setRelinearizeThreshold(p.relinearize_threshold)
    ip.relinearizeSkip = p.relinearize_skip if relinearize_skip is None else relinearize_skip
    # check only the variables whose delta this update touched (top of the Bayes tree), not all of
    # them: the full check made every relinearize_skip-th frame cost 140-320 ms on 2020/0027
    ip.enablePartialRelinearizationCheck = p.partial_relinearization_check
    return ip


class ViIsam2(Estimator):
    kind = "gtsam_isam2"

    def __init__(self, name: str, params: ViGraphParams, preintegration: bool = False) -> None:
        super().__init__(name)
        self.p, self.preint = params, preintegration
        if preintegration:
            self.kind = "gtsam_isam2_preint"

    def _new_isam(self) -> gtsam.ISAM2:
        return gtsam.ISAM2(_isam2_params(self.p))

    def run(self, seq: VISequence, on_step: StepCallback | None = None) -> EstimatorResult:
        p = self.p
        t_start = time.perf_counter()
        seq = seq.subsample_features(p.max_features_per_frame)
        n = seq.num_frames
        isam = self._new_isam()
        book = _StereoBook(seq, p)
        builder = _Builder(seq, p, self.preint)
        full_graph, full_values = gtsam.NonlinearFactorGraph(), gtsam.Values()  # for recovery only
        steps = np.zeros(n)
        online = np.zeros((n, 4, 4))
        recoveries = 0
        for k in range(n):
            ts = time.perf_counter()
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            guess = builder.step(k, isam, online[k - 1] if k else None, graph, values)

            cache = {k: guess}  # one calculateEstimatePose3 per buffered frame, not per observation

            def pose_of(kk: int, _cache=cache) -> np.ndarray:
                if kk not in _cache:
                    _cache[kk] = isam.calculateEstimatePose3(X(kk)).matrix()
                return _cache[kk]

            book.frame(k, pose_of, graph, values)
            full_graph.push_back(graph)
            full_values.insert(values)
            try:
                isam.update(graph, values)
            except RuntimeError:
                # under-determined system: rebuild from everything so far with weak landmark priors
                recoveries += 1
                isam = self._new_isam()
                g = gtsam.NonlinearFactorGraph(full_graph)
                g.push_back(_landmark_priors(full_values, p.fallback_landmark_sigma_m))
                isam.update(g, full_values)
            online[k] = isam.calculateEstimatePose3(X(k)).matrix()
            steps[k] = time.perf_counter() - ts
            if on_step:
                on_step()
        book.finish()
        current = isam.calculateEstimate()
        self.final_values = current  # ViBatch(batch_init="isam2") starts from it
        runtime = time.perf_counter() - t_start
        marg = _marginals(full_graph, current) if p.compute_marginals else None
        res = _result(self.name, self.kind, seq, current, steps, runtime, book,
                      {"indeterminant_recoveries": recoveries,
                       "online_ate_note": "poses = final smoothed estimate; extra.online_poses = filtered"}, marg)
        res.extra["online_final_position_m"] = online[-1, :3, 3].tolist()
        self.online_poses = online
        return res


class ViBatch(Estimator):
    kind = "gtsam_batch"

    def __init__(self, name: str, params: ViGraphParams, preintegration: bool = False) -> None:
        super().__init__(name)
        self.p, self.preint = params, preintegration
        if preintegration:
            self.kind = "gtsam_batch_preint"

    def run(self, seq: VISequence, on_step: StepCallback | None = None) -> EstimatorResult:
        p = self.p
        t_start = time.perf_counter()
        if p.batch_init not in ("dead_reckoning", "isam2"):
            raise ValueError(f"batch_init must be 'dead_reckoning' or 'isam2', got {p.batch_init!r}")
        init = None
        if p.batch_init == "isam2":
            i2 = ViIsam2(f"{self.name}_init", dataclasses.replace(p, compute_marginals=False), self.preint)
            i2.run(seq)
            init = i2.final_values
        init_s = time.perf_counter() - t_start
        seq = seq.subsample_features(p.max_features_per_frame)
        n = seq.num_frames
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        book = _StereoBook(seq, p)
        builder = _Builder(seq, p, self.preint)
        builder.initial(graph, values)
        guesses = [seq.T_w_i0]
        for k in range(n):
            if init is not None:
                if k > 0:
                    builder.motion(k, guesses[-1], graph, values)  # the same factors; values replaced below
                    guesses.append(init.atPose3(X(k)).matrix())
                    values.update(X(k), init.atPose3(X(k)))
                if self.preint:
                    values.update(V(k), init.atVector(V(k)))
                    values.update(B(k), init.atConstantBias(B(k)))
            elif k > 0:
                guesses.append(builder.motion(k, guesses[-1], graph, values))
                if self.preint:
                    # raw-IMU dead reckoning drifts quadratically (accel bias): over 30 s it is tens of
                    # metres off, the stereo gate then drops most observations and LM starts far from
                    # the optimum. Initial values (only) from the body-velocity dead reckoning instead.
                    tau = seq.stamps_s[k] - seq.stamps_s[k - 1]
                    u = np.r_[seq.linear_velocity_mps[k - 1], seq.angular_velocity_radps[k - 1]]
                    guesses[-1] = guesses[-2] @ exp_se3(tau * u)
                    values.update(X(k), _pose3(guesses[-1]))
                    values.update(V(k), guesses[-1][:3, :3] @ seq.linear_velocity_mps[k])
            book.frame(k, lambda kk: guesses[kk], graph, values)
        book.finish()
        if init is not None:  # landmarks: iSAM2's estimate (the book triangulated at iSAM2's poses otherwise)
            for j in book.in_graph:
                if init.exists(L(j)):
                    values.update(L(j), init.atPoint3(L(j)))
        lm_params = gtsam.LevenbergMarquardtParams()
        lm_params.setMaxIterations(p.batch_max_iterations)
        lm_params.setlambdaInitial(p.batch_lambda_initial)
        recoveries = 0
        ts = time.perf_counter()
        try:
            opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm_params)
            current = opt.optimize()
        except RuntimeError:
            recoveries += 1
            graph.push_back(_landmark_priors(values, p.fallback_landmark_sigma_m))
            opt = gtsam.LevenbergMarquardtOptimizer(graph, values, lm_params)
            current = opt.optimize()
        iters = max(int(opt.iterations()), 1)
        behind = _stereo_factors_behind(graph, current, seq.T_c_i) if p.batch_retry_lambda is not None else 0
        retry = "none"
        if behind:
            lm2 = gtsam.LevenbergMarquardtParams()
            lm2.setMaxIterations(p.batch_max_iterations)
            lm2.setlambdaInitial(p.batch_retry_lambda)
            opt2 = gtsam.LevenbergMarquardtOptimizer(graph, values, lm2)
            cur2 = opt2.optimize()
            e1, e2 = graph.error(current), graph.error(cur2)
            retry = "kept_retry" if e2 < e1 else "kept_first"
            iters += max(int(opt2.iterations()), 1)
            if e2 < e1:
                current = cur2
        steps = [(time.perf_counter() - ts) / iters] * iters  # mean time per LM iteration (both runs)
        if on_step:
            on_step()
        runtime = time.perf_counter() - t_start
        marg = _marginals(graph, current) if p.compute_marginals else None
        return _result(self.name, self.kind, seq, current, np.array(steps), runtime, book,
                       {"indeterminant_recoveries": recoveries, "lm_iterations": iters,
                        "final_error": float(graph.error(current)), "batch_init": p.batch_init,
                        "init_s": init_s, "lm_retry": retry,
                        "lm_behind_factors_first": behind}, marg, unit="LM iteration")


def _is_landmark(key: int) -> bool:
    return gtsam.Symbol(key).chr() == ord("l")


class ViFixedLag(Estimator):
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

    def __init__(self, name: str, params: ViGraphParams, preintegration: bool = False) -> None:
        super().__init__(name)
        self.p, self.preint = params, preintegration
        if preintegration:
            self.kind = "gtsam_fixed_lag_preint"

    def _new_smoother(self):
        return gtsam.IncrementalFixedLagSmoother(self.p.fixed_lag_s, _isam2_params(self.p, self.p.fixed_lag_relinearize_skip))

    def _rebuild(self, old, graph, values, k: int, stamp: dict[int, float]):
        """After a solver exception: a new smoother on the old one's window (factors incl. the marginal
        factors, linearisation point), frame k's factors unless the failed update already holds them, and
        weak priors on all landmarks (as ViIsam2's recovery)."""
        old_f = old.getFactors()
        g = gtsam.NonlinearFactorGraph()
        for i in range(old_f.size()):
            f = old_f.at(i)
            if f is not None:
                g.add(f)
        vals = gtsam.Values(old.getLinearizationPoint())
        if not vals.exists(X(k)):
            g.push_back(graph)
            vals.insert(values)
        g.push_back(_landmark_priors(vals, self.p.fallback_landmark_sigma_m))
        sm = self._new_smoother()
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        for key in gtsam.KeyVector(vals.keys()):
            ts[key] = stamp[key]
        sm.update(g, vals, ts)
        return sm

    def run(self, seq: VISequence, on_step: StepCallback | None = None) -> EstimatorResult:
        p = self.p
        lag = p.fixed_lag_s
        t_start = time.perf_counter()
        seq = seq.subsample_features(p.max_features_per_frame)
        n, t = seq.num_frames, seq.stamps_s
        sm = self._new_smoother()
        book = _StereoBook(seq, p)
        book.stats.update(obs_of_marginalised_landmarks=0, obs_outside_window_skipped=0)
        builder = _Builder(seq, p, self.preint)
        frame_keys = (lambda kk: (X(kk), V(kk), B(kk))) if self.preint else (lambda kk: (X(kk),))
        stamp: dict[int, float] = {}  # key -> stamp given to the smoother, for the keys in the window
        heap: list[tuple[float, int]] = []  # (stamp, landmark id); stale entries skipped on pop
        left_pose: dict[int, np.ndarray] = {}  # frame -> estimate when it left the window
        lm_last: dict[int, np.ndarray] = {}  # marginalised landmark -> its last estimate
        steps = np.zeros(n)
        online = np.zeros((n, 4, 4))
        recoveries = 0
        for k in range(n):
            ts0 = time.perf_counter()
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            guess = builder.step(k, sm, online[k - 1] if k else None, graph, values)
            cache = {k: guess}

            def pose_of(kk: int, _cache=cache) -> np.ndarray:
                if kk not in _cache:
                    _cache[kk] = left_pose[kk] if kk in left_pose else sm.calculateEstimatePose3(X(kk)).matrix()
                return _cache[kk]

            book.frame(k, pose_of, graph, values)
            new_ts = gtsam.FixedLagSmootherKeyTimestampMap()
            for key in gtsam.KeyVector(values.keys()):
                new_ts[key] = t[k]
            for j in seq.obs_ids[k].tolist():  # every landmark in the window observed now (also by an
                if j in book.in_graph and j not in book.gone:  # observation the gate dropped): refreshed
                    new_ts[L(j)] = t[k]
            for key, tk in new_ts.items():
                stamp[key] = tk
                if _is_landmark(key):
                    heapq.heappush(heap, (tk, gtsam.Symbol(key).index()))
            # keys the smoother marginalises inside this update: read their latest estimates first
            cutoff = t[k] - lag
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
                recoveries += 1
                sm = self._rebuild(sm, graph, values, k, stamp)
            for mm, T in leaving_frames:
                left_pose[mm] = T
                for key in frame_keys(mm):
                    del stamp[key]
            book.first_frame = m
            for j, mj in leaving_lms:
                lm_last[j] = mj
                book.gone.add(j)
                del stamp[L(j)]
            online[k] = sm.calculateEstimatePose3(X(k)).matrix()
            steps[k] = time.perf_counter() - ts0
            if on_step:
                on_step()
        book.finish()
        final = sm.calculateEstimate()
        window_keys = set(sm.timestamps().keys())
        runtime = time.perf_counter() - t_start
        values = gtsam.Values()
        for k in range(n):
            values.insert(X(k), _pose3(left_pose[k]) if k in left_pose else final.atPose3(X(k)))
        for j in book.in_graph:
            if final.exists(L(j)):
                values.insert(L(j), final.atPoint3(L(j)))
            elif j in lm_last:
                values.insert(L(j), gtsam.Point3(*lm_last[j]))
        res = _result(self.name, self.kind, seq, values, steps, runtime, book,
                      {"indeterminant_recoveries": recoveries, "fixed_lag_s": lag,
                       "marginalised_landmarks": len(book.gone), "frames_in_window_final": n - len(left_pose),
                       # 0 unless the mirrored marginalisation rule disagrees with the smoother's window
                       "window_key_mismatch": len(window_keys ^ set(stamp)),
                       "online_ate_note": "poses = estimate when the frame left the window"})
        res.extra["online_final_position_m"] = online[-1, :3, 3].tolist()
        self.online_poses = online
        return res

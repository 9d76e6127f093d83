"""Monocular visual-inertial smoothers on real IMU + feature tracks (EuRoC): GTSAM iSAM2, incremental
fixed-lag and batch Levenberg-Marquardt on one graph, and IMU-only integration as the floor.

Configured by the ``noise`` section (the one noise config shared with the filter) and the ``vio`` section
(:class:`app.vislam.config.VioConfig`). Every estimator starts from the same :class:`StaticInit`.

Graph (keyframes every ``vio.keyframe_every`` frames; k below is a keyframe's frame index):
- ``X(k)`` Pose3 ``T_w_i``, ``V(k)`` world velocity [m/s], ``B(k)`` imuBias.ConstantBias (accel, gyro).
- Priors at frame 0: X on ``init.T_w_i0`` (``noise.prior_sigma_rad`` / ``prior_sigma_m``), V on
  ``init.v_w0_mps`` (``noise.initial_velocity_sigma_mps``), B on the static-start biases
  (``noise.bias_prior_sigma_accel_mps2`` / ``_gyro_radps``).
- ``CombinedImuFactor`` between consecutive keyframes: ``PreintegrationCombinedParams.MakeSharedU(g)``
  with the continuous-time densities ``noise.accel_noise_density`` ... squared; samples integrated with the
  mean of each interval's two bracketing samples (``gtsam.imu_integration`` trapezoid, as the simulator
  graph).
- Vision (``vio.vision_factor``):
  ``projection``: ``GenericProjectionFactorCal3_S2`` in PIXELS (``body_P_sensor = T_i_c``) on landmark
  variables ``L(n)`` under a Huber kernel whose threshold is ``vio.huber_px`` pixels; a track becomes a
  landmark once ``vio.min_track_observations`` keyframe observations triangulate (midpoint of the rays from
  the current pose estimates) with: depth in every camera in ``[min_depth_m, max_depth_m]`` (cheirality),
  the widest ray angle >= ``min_parallax_deg`` (parallax) and every reprojection <= ``max_reprojection_px``
  (the worst observation is dropped and the track re-triangulated while that fails). Later observations
  join when they reproject within ``vio.obs_gate_px`` of the landmark at the predicted pose.
  ``smart``: one ``SmartProjectionPoseFactorCal3_S2`` per track (pixels, ``body_P_sensor``), rebuilt with
  each new observation (the old factor removed); triangulation checks are GTSAM's SmartProjectionParams:
  ``setRankTolerance(vio.rank_tolerance_px)`` - IN MEASUREMENT UNITS (pixels here: with normalised
  coordinates the default 1 rejects every track, docs/vislam.md), ``setLandmarkDistanceThreshold
  (max_depth_m)``, ``setDynamicOutlierRejectionThreshold(max_reprojection_px)``, ZERO_ON_DEGENERACY. GTSAM's
  smart factors take only an isotropic noise model: no Huber (the outlier threshold does that job).
- Solvers: ``VioIsam2`` one iSAM2 update per keyframe; ``VioFixedLag`` the same updates into an
  IncrementalFixedLagSmoother (``vio.fixed_lag_s``; a landmark's stamp is its latest observation; a track
  seen again after its landmark was marginalised starts a new landmark; projection factors only);
  ``VioBatch`` LM on the whole graph every ``vio.batch_every_s`` of camera time (from the previous
  solution + IMU prediction) and at the end (the sliding-batch reference design, all keyframes kept).
Result poses: keyframes from the final estimate; frames between keyframes are the IMU prediction from the
previous keyframe's final state. ``extra``: final biases and their sigmas (marginals of the last B);
``bias_history``: every keyframe's bias (iSAM2 / batch: of the final estimate; fixed lag: its estimate when it
left the window, the final one for those still in it) as a dict of arrays (``t_s`` (K,), ``accel_mps2``,
``accel_sigma_mps2``, ``gyro_radps``, ``gyro_sigma_radps`` (K, 3)); the sigmas (else None) are the B(k)
marginals of the final factorisation, taken where the pose marginals of every keyframe are taken from it (iSAM2 /
batch with ``vio.compute_covariances``; iSAM2's from one batch elimination of its factors at its linearisation
point, ``vio.isam2_marginals``: V1_01 30 s, X and B of 301 keyframes 5.2 s instead of 84 s through the iSAM2
tree); the fixed lag has none (its pose marginal is computed inside each update; one of B(k) there
measured +24 % of its runtime). metrics.json leaves the dict out (it keeps scalar and list extras only);
``final_graph_error`` (iSAM2 / batch): the graph's error (sum of 0.5 * whitened squared residuals, robust
kernels applied) at the final estimate. iSAM2 relinearises lazily (``relinearize_threshold`` /
``relinearize_skip``), so its final estimate is not the optimum of its graph: on V1_01 30 s LM continued from it
lowers the error by 11 % (docs/vio_euroc.md); the batch's final LM solve is converged.
"""
from __future__ import annotations

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, L, V, X

from app.core.estimator import Estimator, EstimatorResult
from app.vislam.config import VIO_NOISE_KEYS, VioConfig, VislamNoiseConfig
from app.vislam.data.euroc import MonoFrame, MonoViSequence
from app.vislam.data.sequence import IMU_STAMP_TOL_S, ImuSamples, integrate_interval
from app.vislam.vio_init import StaticInit
from factors.gtsam_adapters import pose3, reorder_vw_wv
from factors.se3 import inv_se3

IMU_ONLY_NOISE_KEYS = ("accel_noise_density", "gyro_noise_density", "accel_bias_rw_density",
                       "gyro_bias_rw_density", "imu_integration_sigma")
# initial velocity sigma when noise.initial_velocity_sigma_mps is null: the static start is at rest
STATIC_VELOCITY_SIGMA_MPS = 0.01


def preintegration_params(n: VislamNoiseConfig, gravity_mps2: float, combined: bool = True):
    """GTSAM's preintegration parameters of a z-up world from the noise section (densities squared =
    continuous-time covariances); ``combined``: with the bias random walks (CombinedImuFactor)."""
    prm = (gtsam.PreintegrationCombinedParams if combined else gtsam.PreintegrationParams).MakeSharedU(gravity_mps2)
    prm.setAccelerometerCovariance(np.eye(3) * n.accel_noise_density**2)
    prm.setGyroscopeCovariance(np.eye(3) * n.gyro_noise_density**2)
    if combined:
        prm.setBiasAccCovariance(np.eye(3) * n.accel_bias_rw_density**2)
        prm.setBiasOmegaCovariance(np.eye(3) * n.gyro_bias_rw_density**2)
    prm.setIntegrationCovariance(np.eye(3) * n.imu_integration_sigma**2)
    return prm


def new_pim(prm, bias):
    """An empty preintegration of the kind ``prm`` is for."""
    if isinstance(prm, gtsam.PreintegrationCombinedParams):
        return gtsam.PreintegratedCombinedMeasurements(prm, bias)
    return gtsam.PreintegratedImuMeasurements(prm, bias)


def bias_walk_noise(n: VislamNoiseConfig, dt_s: float):
    """BetweenFactorConstantBias noise over ``dt_s``: the random-walk densities times sqrt(dt)."""
    return gtsam.noiseModel.Diagonal.Sigmas(np.r_[np.full(3, n.accel_bias_rw_density * np.sqrt(dt_s)),
                                                  np.full(3, n.gyro_bias_rw_density * np.sqrt(dt_s))])


def initial_bias(init: StaticInit):
    return gtsam.imuBias.ConstantBias(np.asarray(init.accel_bias_mps2, float), np.asarray(init.gyro_bias_radps, float))


def initial_velocity_sigma(n: VislamNoiseConfig) -> float:
    return STATIC_VELOCITY_SIGMA_MPS if n.initial_velocity_sigma_mps is None else n.initial_velocity_sigma_mps


def smart_params(cfg: VioConfig, rank_tolerance: float | None = None) -> gtsam.SmartProjectionParams:
    """SmartProjectionParams of the ``smart`` vision factor; ``rank_tolerance`` in measurement units
    (default ``cfg.rank_tolerance_px``: the factors work in pixels)."""
    p = gtsam.SmartProjectionParams()
    p.setLinearizationMode(gtsam.LinearizationMode.HESSIAN)
    p.setDegeneracyMode(gtsam.DegeneracyMode.ZERO_ON_DEGENERACY)
    p.setRankTolerance(cfg.rank_tolerance_px if rank_tolerance is None else rank_tolerance)
    p.setLandmarkDistanceThreshold(cfg.max_depth_m)
    p.setDynamicOutlierRejectionThreshold(cfg.max_reprojection_px)
    return p


def triangulate_midpoint(T_w_c: np.ndarray, rays_c: np.ndarray) -> np.ndarray:
    """Least-squares point closest to the rays (camera poses (m,4,4), unit rays in camera (m,3))."""
    d = np.einsum("mij,mj->mi", T_w_c[:, :3, :3], rays_c)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = P.sum(axis=0)
    b = np.einsum("mij,mj->i", P, T_w_c[:, :3, 3])
    return np.linalg.solve(A, b)


class _Track:
    __slots__ = ("obs", "key", "factor_index", "last_stamp")

    def __init__(self) -> None:
        self.obs: list[tuple[int, np.ndarray]] = []  # (keyframe frame index, uv px)
        self.key: int | None = None                  # landmark key once admitted (projection)
        self.factor_index: int | None = None          # smart factor's index in the smoother (smart)
        self.last_stamp = 0.0


class _VioGraph(Estimator):
    """Frame bookkeeping shared by the smoothers; subclasses define ``_solve`` and the smoother."""

    kind = "vio_graph"
    supports_smart = True

    def __init__(self, name: str, noise: VislamNoiseConfig, cfg: VioConfig, init: StaticInit) -> None:
        super().__init__(name)
        if cfg.vision_factor == "smart" and not self.supports_smart:
            raise ValueError(f"{name}: vio.vision_factor 'smart' is not supported by {type(self).__name__}")
        self.n, self.cfg, self.init = noise, cfg, init

    def noise_used(self) -> dict[str, float | None]:
        out = {k: getattr(self.n, k) for k in VIO_NOISE_KEYS}
        out["initial_velocity_sigma_mps"] = initial_velocity_sigma(self.n)
        return out

    # ------------------------------------------------------------------ start
    def start(self, seq: MonoViSequence) -> None:
        n, c = self.n, self.cfg
        fx, fy, cx, cy = seq.fx_fy_cx_cy
        self.cal = gtsam.Cal3_S2(fx, fy, 0.0, cx, cy)
        self.T_i_c = np.asarray(seq.T_i_c, float)
        self.T_c_i = inv_se3(self.T_i_c)
        self.body_P_sensor = pose3(self.T_i_c)
        self.fx = fx
        self.Kinv = np.linalg.inv(self.cal.K())
        self.K2, self.c2 = np.array([[fx, 0.0], [0.0, fy]]), np.array([cx, cy])
        self.pix_noise = gtsam.noiseModel.Isotropic.Sigma(2, n.sigma_px)
        self.proj_noise = gtsam.noiseModel.Robust.Create(
            gtsam.noiseModel.mEstimator.Huber.Create(c.huber_px / n.sigma_px), self.pix_noise)
        self.sparams = smart_params(c)
        self.combined = c.imu_factor == "combined"
        self.prm = preintegration_params(n, self.init.gravity_mps2, self.combined)
        self.bias0 = initial_bias(self.init)
        self.stamps: list[float] = []
        self.frame_imu: list[ImuSamples | None] = []
        self.kf_of_frame: list[int] = []  # the keyframe at or before each frame
        self.keyframes: list[int] = []
        self.tracks: dict[int, _Track] = {}
        self.next_landmark = 0
        self.landmark_track: dict[int, int] = {}
        self.pim = None
        self.nav = gtsam.NavState(pose3(self.init.T_w_i0), np.asarray(self.init.v_w0_mps, float))
        self.bias = self.bias0
        self.stats = {"landmarks": 0, "projection_factors": 0, "gated_observations": 0,
                      "triangulation_failed": 0, "observations_dropped_at_admission": 0, "smart_factors": 0,
                      "new_track_segments": 0, "indeterminant_recoveries": 0, "zero_velocity_frames": 0}
        self.online: list[np.ndarray] = []
        self._start_solver()

    def _start_solver(self) -> None:
        raise NotImplementedError

    # ------------------------------------------------------------------ step
    def step(self, k: int, frame: MonoFrame) -> None:
        self.stamps.append(frame.stamp_s)
        self.frame_imu.append(frame.imu)
        try:
            self._step(k, frame)
        finally:
            self.prev_tracks = (frame.track_ids, frame.uv_px)

    def _step(self, k: int, frame: MonoFrame) -> None:
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            self._priors(graph, values)
            self._keyframe(k, frame, graph, values)
            self.online.append(np.asarray(self.init.T_w_i0, float))
            return
        integrate_interval(self.pim, frame.imu, frame.stamp_s)
        if k % self.cfg.keyframe_every:
            self.kf_of_frame.append(self.keyframes[-1])
            self.online.append(self.pim.predict(self.nav, self.bias).pose().matrix())
            return
        kp = self.keyframes[-1]
        if self.cfg.zupt and self._still(frame):
            # standing still: v_w = 0 at this keyframe (the static start gives the tracks no parallax)
            graph.add(gtsam.PriorFactorVector(V(k), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, self.cfg.zupt_sigma_mps)))
            self.stats["zero_velocity_frames"] += 1
        if self.combined:
            graph.add(gtsam.CombinedImuFactor(X(kp), V(kp), X(k), V(k), B(kp), B(k), self.pim))
        else:
            graph.add(gtsam.ImuFactor(X(kp), V(kp), X(k), V(k), B(kp), self.pim))
            graph.add(gtsam.BetweenFactorConstantBias(B(kp), B(k), gtsam.imuBias.ConstantBias(),
                                                      bias_walk_noise(self.n, frame.stamp_s - self.stamps[kp])))
        pred = self.pim.predict(self.nav, self.bias)
        values.insert(X(k), pred.pose())
        values.insert(V(k), pred.velocity())
        values.insert(B(k), self.bias)
        self._keyframe(k, frame, graph, values, pred.pose().matrix())

    def _still(self, frame: MonoFrame) -> bool:
        """Median pixel motion of the tracks seen in this frame and the previous one below
        ``vio.zupt_max_disparity_px`` (the filter's still-frame test)."""
        prev_ids, prev_uv = self.prev_tracks
        _, a, b = np.intersect1d(frame.track_ids, prev_ids, assume_unique=True, return_indices=True)
        if len(a) == 0:
            return False
        return bool(np.median(np.linalg.norm(frame.uv_px[a] - prev_uv[b], axis=1)) < self.cfg.zupt_max_disparity_px)

    def _priors(self, graph, values) -> None:
        n, init = self.n, self.init
        x0, v0 = pose3(init.T_w_i0), np.asarray(init.v_w0_mps, float)
        graph.add(gtsam.PriorFactorPose3(X(0), x0, gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[np.full(3, n.prior_sigma_rad), np.full(3, n.prior_sigma_m)])))
        graph.add(gtsam.PriorFactorVector(V(0), v0, gtsam.noiseModel.Isotropic.Sigma(3, initial_velocity_sigma(n))))
        graph.add(gtsam.PriorFactorConstantBias(B(0), self.bias0, gtsam.noiseModel.Diagonal.Sigmas(
            np.r_[np.full(3, n.bias_prior_sigma_accel_mps2), np.full(3, n.bias_prior_sigma_gyro_radps)])))
        values.insert(X(0), x0)
        values.insert(V(0), v0)
        values.insert(B(0), self.bias0)

    def _keyframe(self, k: int, frame: MonoFrame, graph, values, T_pred: np.ndarray | None = None) -> None:
        self.keyframes.append(k)
        self.kf_of_frame.append(k)
        self.pose_cache = {k: np.asarray(self.init.T_w_i0 if T_pred is None else T_pred, float)}
        timestamps: dict[int, float] = {}
        remove: list[int] = []
        self._before_vision(k, frame.stamp_s)
        for tid, uv in zip(frame.track_ids.tolist(), frame.uv_px):
            tr = self.tracks.get(tid)
            if tr is None:
                tr = self.tracks[tid] = _Track()
            if self.cfg.vision_factor == "smart":
                tr.obs.append((k, uv))
                if len(tr.obs) >= 2:
                    f = gtsam.SmartProjectionPoseFactorCal3_S2(self.pix_noise, self.cal, self.body_P_sensor,
                                                                self.sparams)
                    for kk, z in tr.obs:
                        f.add(gtsam.Point2(*z), X(kk))
                    if tr.factor_index is not None:
                        remove.append(tr.factor_index)
                    tr.factor_index = -1 - graph.size()  # placeholder: resolved after the update
                    graph.add(f)
                    self.stats["smart_factors"] += 1
                continue
            self._projection_obs(k, frame.stamp_s, tid, tr, uv, graph, values, timestamps)
        for key in gtsam.KeyVector(values.keys()):
            timestamps.setdefault(key, frame.stamp_s)
        new_indices = self._update(k, graph, values, timestamps, remove)
        if self.cfg.vision_factor == "smart":
            for tr in self.tracks.values():
                if tr.factor_index is not None and tr.factor_index < 0:
                    tr.factor_index = int(new_indices[-1 - tr.factor_index])
        self.online.append(self.nav.pose().matrix())
        self.pim = new_pim(self.prm, self.bias)  # the next keyframe interval

    def _before_vision(self, k: int, stamp: float) -> None:
        """Hook: the fixed-lag smoother retires landmarks that left its window."""

    def _pose_estimate(self, kk: int) -> np.ndarray:
        if kk not in self.pose_cache:
            self.pose_cache[kk] = self._estimate_pose(kk)
        return self.pose_cache[kk]

    def _reproject(self, T_w_i: np.ndarray, p_w: np.ndarray) -> tuple[np.ndarray, float]:
        T_c_w = self.T_c_i @ inv_se3(T_w_i)
        pc = T_c_w[:3, :3] @ p_w + T_c_w[:3, 3]
        K = self.cal.K()
        return (K[:2, :2] @ (pc[:2] / pc[2]) + K[:2, 2]) if pc[2] > 0 else np.full(2, np.inf), float(pc[2])

    def _projection_obs(self, k, stamp, tid, tr: _Track, uv, graph, values, timestamps) -> None:
        c = self.cfg
        if tr.key is not None:
            if not self._landmark_alive(tr, stamp):
                self.stats["new_track_segments"] += 1
                tr.key, tr.obs = None, []
            else:
                z_hat, _ = self._reproject(self._pose_estimate(k), self._landmark_estimate(tr.key))
                if np.linalg.norm(z_hat - uv) > c.obs_gate_px:
                    self.stats["gated_observations"] += 1
                    return
                graph.add(gtsam.GenericProjectionFactorCal3_S2(gtsam.Point2(*uv), self.proj_noise, X(k), tr.key,
                                                               self.cal, self.body_P_sensor))
                self.stats["projection_factors"] += 1
                tr.last_stamp = stamp
                timestamps[tr.key] = stamp
                return
        tr.obs.append((k, uv))
        tr.obs = [o for o in tr.obs if self._pose_alive(o[0], stamp)]
        if len(tr.obs) < c.min_track_observations:
            return
        p_w, used = self._triangulate(tr.obs)
        if p_w is None:
            self.stats["triangulation_failed"] += 1
            if len(tr.obs) >= c.max_pending_observations:
                tr.obs.pop(0)
            return
        key = L(self.next_landmark)
        self.landmark_track[self.next_landmark] = tid
        self.next_landmark += 1
        tr.key = key
        values.insert(key, gtsam.Point3(*p_w))
        self.stats["landmarks"] += 1
        self.stats["observations_dropped_at_admission"] += len(tr.obs) - len(used)
        for kk, z in used:
            graph.add(gtsam.GenericProjectionFactorCal3_S2(gtsam.Point2(*z), self.proj_noise, X(kk), key,
                                                           self.cal, self.body_P_sensor))
            self.stats["projection_factors"] += 1
        tr.obs = []
        tr.last_stamp = stamp
        timestamps[key] = stamp

    def _triangulate(self, obs) -> tuple[np.ndarray | None, list]:
        """Midpoint triangulation with the cheirality / parallax / reprojection checks (module docstring);
        drops the worst observation while the reprojection check fails."""
        c = self.cfg
        obs = list(obs)
        T_w_c = np.array([self._pose_estimate(kk) @ self.T_i_c for kk, _ in obs])
        z = np.array([zz for _, zz in obs])
        uv1 = np.column_stack([z, np.ones(len(z))])
        rays = uv1 @ self.Kinv.T
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        keep = np.ones(len(obs), dtype=bool)
        while keep.sum() >= c.min_track_observations:
            Tk, rk, zk = T_w_c[keep], rays[keep], z[keep]
            d = np.einsum("mij,mj->mi", Tk[:, :3, :3], rk)
            if np.degrees(np.arccos(np.clip(np.min(d @ d.T), -1.0, 1.0))) < c.min_parallax_deg:
                return None, []
            p = triangulate_midpoint(Tk, rk)
            pc = np.einsum("mji,mj->mi", Tk[:, :3, :3], p[None] - Tk[:, :3, 3])  # R^T (p - t)
            depth = pc[:, 2]
            if np.any(depth < c.min_depth_m) or np.any(depth > c.max_depth_m):
                return None, []
            zh = pc[:, :2] / depth[:, None] @ self.K2.T + self.c2
            err = np.linalg.norm(zh - zk, axis=1)
            if np.all(err <= c.max_reprojection_px):
                return p, [o for o, kp in zip(obs, keep) if kp]
            keep[np.nonzero(keep)[0][int(np.argmax(err))]] = False
        return None, []

    # hooks the solvers define
    def _landmark_alive(self, tr: _Track, stamp: float) -> bool:
        return True

    def _pose_alive(self, kk: int, stamp: float) -> bool:
        return True

    def _estimate_pose(self, kk: int) -> np.ndarray:
        raise NotImplementedError

    def _landmark_estimate(self, key: int) -> np.ndarray:
        raise NotImplementedError

    def _update(self, k, graph, values, timestamps, remove) -> list[int]:
        raise NotImplementedError

    # ------------------------------------------------------------------ finish
    def _result(self, est: gtsam.Values, kf_pose, kf_nav_bias, covs: dict[int, np.ndarray] | None,
                bias_cov: np.ndarray | None, extra: dict,
                bias_covs: dict[int, np.ndarray] | None = None) -> EstimatorResult:
        """Poses of every frame: keyframes from ``kf_pose(k)``; other frames predicted from the previous
        keyframe's (nav, bias) = ``kf_nav_bias(k)``. ``bias_covs``: keyframe -> 6x6 marginal of B(k)
        (accel, gyro) for the bias history's sigmas, or None."""
        poses, pose_covs = [], []
        pim = None
        for k, kf in enumerate(self.kf_of_frame):
            if k == kf:
                poses.append(kf_pose(k))
                nav, bias = kf_nav_bias(k)
                pim = new_pim(self.prm, bias)
            else:
                integrate_interval(pim, self.frame_imu[k], self.stamps[k])
                poses.append(pim.predict(nav, bias).pose().matrix())
            if covs is not None:
                pose_covs.append(covs[kf])
        last = self.keyframes[-1]
        _, b = kf_nav_bias(last)
        extra = {**self.stats, **extra, "keyframes": len(self.keyframes), "keyframe_indices": list(self.keyframes),
                 "final_accel_bias_mps2": np.asarray(b.accelerometer()).tolist(),
                 "final_gyro_bias_radps": np.asarray(b.gyroscope()).tolist()}
        if bias_cov is not None:
            s = np.sqrt(np.diag(bias_cov))
            extra["final_accel_bias_sigma_mps2"] = s[:3].tolist()
            extra["final_gyro_bias_sigma_radps"] = s[3:].tolist()
        extra["online_final_position_m"] = self.online[-1][:3, 3].tolist()
        extra["bias_history"] = self._bias_history(kf_nav_bias, bias_covs)
        landmarks = {}
        for n_idx, tid in self.landmark_track.items():
            if est.exists(L(n_idx)):
                landmarks[n_idx] = np.asarray(est.atPoint3(L(n_idx)))
        return EstimatorResult(self.name, self.kind, np.asarray(self.stamps), np.array(poses),
                               pose_covs=np.array(pose_covs) if covs is not None else None,
                               landmarks=landmarks, extra=extra)


    def _bias_history(self, kf_nav_bias, bias_covs: dict[int, np.ndarray] | None) -> dict[str, np.ndarray | None]:
        """Every keyframe's bias ``kf_nav_bias(k)[1]`` at its stamp, with the sigmas of ``bias_covs`` (None
        without)."""
        b = np.array([np.r_[bb.accelerometer(), bb.gyroscope()] for bb in
                      (kf_nav_bias(k)[1] for k in self.keyframes)]).reshape(-1, 6)
        s = None if bias_covs is None else np.sqrt(np.array([np.diag(bias_covs[k]) for k in self.keyframes]))
        return {"t_s": np.array([self.stamps[k] for k in self.keyframes]),
                "accel_mps2": b[:, :3], "accel_sigma_mps2": None if s is None else s[:, :3],
                "gyro_radps": b[:, 3:], "gyro_sigma_radps": None if s is None else s[:, 3:]}


def _isam2_params(cfg: VioConfig) -> gtsam.ISAM2Params:
    p = gtsam.ISAM2Params()
    p.setRelinearizeThreshold(cfg.relinearize_threshold)
    p.relinearizeSkip = cfg.relinearize_skip
    # Cholesky throws IndeterminantLinearSystem on the first CombinedImuFactor of a static start (Hessian
    # eigenvalues 49 .. 4e11 with gyro bias walk 1e-5 rad/s^2/sqrt(Hz) over 50 ms); QR factorises it, and
    # Cholesky factorises ImuFactor + BetweenFactorConstantBias on the same samples
    p.setFactorization(cfg.isam2_factorization)
    return p


class VioIsam2(_VioGraph):
    """iSAM2: one update per keyframe (smart factors: the track's old factor removed, the new one added)."""

    kind = "gtsam_vio_isam2"

    def _start_solver(self) -> None:
        self.isam = gtsam.ISAM2(_isam2_params(self.cfg))
        self.est = gtsam.Values()

    def _estimate_pose(self, kk: int) -> np.ndarray:
        return self.est.atPose3(X(kk)).matrix()

    def _landmark_estimate(self, key: int) -> np.ndarray:
        return np.asarray(self.est.atPoint3(key))

    def _update(self, k, graph, values, timestamps, remove) -> list[int]:
        res = self.isam.update(graph, values, list(remove))
        for _ in range(self.cfg.extra_isam2_updates):
            self.isam.update()
        self.est = self.isam.calculateEstimate()
        self.nav = gtsam.NavState(self.est.atPose3(X(k)), self.est.atVector(V(k)))
        self.bias = self.est.atConstantBias(B(k))
        return list(res.getNewFactorsIndices())

    def _marginals(self):
        """The object whose ``marginalCovariance(key)`` gives the final marginals, and its name: with
        ``vio.isam2_marginals = "batch"`` gtsam.Marginals of iSAM2's factors at its LINEARISATION POINT -- the
        Gaussian its Bayes tree holds (every cached linear factor is linearised there), eliminated once more
        in a fill-reducing (COLAMD) order; ``"incremental"`` (or a batch elimination that throws) the iSAM2
        tree itself, whose incremental order makes each old keyframe's marginal a long walk (V1_01 30 s, 301
        keyframes' X and B: 84 s vs 5.2 s, relative difference <= 4e-10; at the estimate instead of the
        linearisation point the sigmas differ by up to 17 %, docs/vio_euroc.md)."""
        if self.cfg.isam2_marginals == "batch":
            try:
                return gtsam.Marginals(self.isam.getFactorsUnsafe(), self.isam.getLinearizationPoint()), "batch"
            except RuntimeError:  # an indeterminant batch elimination (counted): the iSAM2 tree's own marginals
                self.stats["indeterminant_recoveries"] += 1
        return self.isam, "incremental"

    def finish(self) -> EstimatorResult:
        est = self.est
        covs, bias_covs = None, None
        last = self.keyframes[-1]
        extra = {"final_graph_error": float(self.isam.getFactorsUnsafe().error(est))}
        if self.cfg.compute_covariances:
            marg, extra["marginals"] = self._marginals()
            covs = {k: reorder_vw_wv(marg.marginalCovariance(X(k))) for k in self.keyframes}
            bias_covs = {k: marg.marginalCovariance(B(k)) for k in self.keyframes}
            bias_cov = bias_covs[last]
        else:  # the newest bias only: at the iSAM2 tree's root, cheap
            bias_cov = self.isam.marginalCovariance(B(last))
        return self._result(est, lambda k: est.atPose3(X(k)).matrix(),
                            lambda k: (gtsam.NavState(est.atPose3(X(k)), est.atVector(V(k))), est.atConstantBias(B(k))),
                            covs, bias_cov, extra, bias_covs)


class VioFixedLag(_VioGraph):
    """IncrementalFixedLagSmoother over ``vio.fixed_lag_s`` (projection factors only). Each keyframe's result
    pose and bias are its estimate when it leaves the window (the final estimate for those still in it);
    covariances are the newest pose's marginal right after its update (``vio.compute_covariances``); no bias
    marginals but the final one (the bias history has no sigmas)."""

    kind = "gtsam_vio_fixed_lag"
    supports_smart = False

    def _start_solver(self) -> None:
        self.sm = gtsam.IncrementalFixedLagSmoother(self.cfg.fixed_lag_s, _isam2_params(self.cfg))
        self.est = gtsam.Values()
        self.kf_stamp: dict[int, float] = {}
        self.left: dict[int, tuple] = {}   # keyframe -> (Pose3, velocity, bias) when it left the window
        self.covs: dict[int, np.ndarray] = {}
        self.t_now = -np.inf

    def _before_vision(self, k: int, stamp: float) -> None:
        self.kf_stamp[k] = stamp

    def _cutoff(self) -> float:
        # keys with a stamp below this were marginalised by the latest update (and before this one)
        return self.t_now - self.cfg.fixed_lag_s

    def _landmark_alive(self, tr: _Track, stamp: float) -> bool:
        return tr.last_stamp >= self._cutoff() + IMU_STAMP_TOL_S

    def _pose_alive(self, kk: int, stamp: float) -> bool:
        return self.kf_stamp[kk] >= max(self._cutoff(), stamp - self.cfg.fixed_lag_s) + IMU_STAMP_TOL_S

    def _estimate_pose(self, kk: int) -> np.ndarray:
        if kk in self.left:
            return self.left[kk][0].matrix()
        return self.est.atPose3(X(kk)).matrix()

    def _landmark_estimate(self, key: int) -> np.ndarray:
        return np.asarray(self.est.atPoint3(key))

    def _update(self, k, graph, values, timestamps, remove) -> list[int]:
        ts = gtsam.FixedLagSmootherKeyTimestampMap()
        for key, t in timestamps.items():
            ts[key] = t
        stamp = self.kf_stamp[k]
        cutoff = stamp - self.cfg.fixed_lag_s
        for kk in self.keyframes[:-1]:  # keyframes this update marginalises: keep their latest estimate
            if kk not in self.left and self.kf_stamp[kk] < cutoff:
                self.left[kk] = (self.est.atPose3(X(kk)), self.est.atVector(V(kk)), self.est.atConstantBias(B(kk)))
        self.sm.update(graph, values, ts)
        self.t_now = stamp
        self.est = self.sm.calculateEstimate()
        self.nav = gtsam.NavState(self.est.atPose3(X(k)), self.est.atVector(V(k)))
        self.bias = self.est.atConstantBias(B(k))
        if self.cfg.compute_covariances:
            self.covs[k] = reorder_vw_wv(self.sm.marginalCovariance(X(k)))
        return []

    def _state(self, k: int):
        if k in self.left:
            return self.left[k]
        return self.est.atPose3(X(k)), self.est.atVector(V(k)), self.est.atConstantBias(B(k))

    def finish(self) -> EstimatorResult:
        last = self.keyframes[-1]
        bias_cov = self.sm.marginalCovariance(B(last))

        def nav_bias(k):
            p, v, b = self._state(k)
            return gtsam.NavState(p, v), b

        return self._result(self.est, lambda k: self._state(k)[0].matrix(), nav_bias,
                            self.covs if self.cfg.compute_covariances else None, bias_cov,
                            {"fixed_lag_s": self.cfg.fixed_lag_s, "keyframes_marginalised": len(self.left)})


class VioBatch(_VioGraph):
    """Levenberg-Marquardt on the whole graph every ``vio.batch_every_s`` of camera time and at the end;
    between solves new keyframes get the IMU prediction from the latest solution. Covariances: the final
    graph's marginals."""

    kind = "gtsam_vio_batch"

    def _start_solver(self) -> None:
        self.graph = gtsam.NonlinearFactorGraph()
        self.est = gtsam.Values()
        self.last_solve_s = None
        self.iterations: list[int] = []

    def _estimate_pose(self, kk: int) -> np.ndarray:
        return self.est.atPose3(X(kk)).matrix()

    def _landmark_estimate(self, key: int) -> np.ndarray:
        return np.asarray(self.est.atPoint3(key))

    def _solve(self, final: bool = False) -> None:
        """LM on the whole graph; an intermediate solve stops once an iteration lowers the error by less than
        ``vio.batch_relative_error_tol`` (its later iterations each gained < 0.1 % on V1_01 30 s and took 42 % of
        the LM time: docs/vio_euroc.md), the final one at GTSAM's default tolerance (converged)."""
        p = gtsam.LevenbergMarquardtParams()
        p.setMaxIterations(self.cfg.batch_max_iterations)
        if not final:
            p.setRelativeErrorTol(self.cfg.batch_relative_error_tol)
        opt = gtsam.LevenbergMarquardtOptimizer(self.graph, self.est, p)
        self.est = opt.optimize()
        self.iterations.append(int(opt.iterations()))

    def _update(self, k, graph, values, timestamps, remove) -> list[int]:
        first = self.graph.size()
        for i in sorted(remove, reverse=True):
            self.graph.remove(i)
        self.graph.push_back(graph)
        self.est.insert(values)
        stamp = self.stamps[-1]
        if self.last_solve_s is None:
            self.last_solve_s = stamp
        if stamp - self.last_solve_s >= self.cfg.batch_every_s - IMU_STAMP_TOL_S:
            self._solve()
            self.last_solve_s = stamp
        self.nav = gtsam.NavState(self.est.atPose3(X(k)), self.est.atVector(V(k)))
        self.bias = self.est.atConstantBias(B(k))
        return list(range(first, first + graph.size()))

    def finish(self) -> EstimatorResult:
        self._solve(final=True)
        est = self.est
        covs, bias_cov, bias_covs = None, None, None
        try:
            marg = gtsam.Marginals(self.graph, est)
            bias_cov = marg.marginalCovariance(B(self.keyframes[-1]))
            if self.cfg.compute_covariances:
                covs = {k: reorder_vw_wv(marg.marginalCovariance(X(k))) for k in self.keyframes}
                bias_covs = {k: marg.marginalCovariance(B(k)) for k in self.keyframes[:-1]}
                bias_covs[self.keyframes[-1]] = bias_cov
        except RuntimeError:  # an indeterminant system: no marginals, the estimate is kept
            self.stats["indeterminant_recoveries"] += 1
        return self._result(est, lambda k: est.atPose3(X(k)).matrix(),
                            lambda k: (gtsam.NavState(est.atPose3(X(k)), est.atVector(V(k))), est.atConstantBias(B(k))),
                            covs, bias_cov, {"lm_solves": len(self.iterations), "lm_iterations": self.iterations,
                                             "final_graph_error": float(self.graph.error(est))}, bias_covs)


class ImuOnly(Estimator):
    """IMU integration from the static-start state with its biases held (no vision): the floor."""

    kind = "imu_only"

    def __init__(self, name: str, noise: VislamNoiseConfig, cfg: VioConfig, init: StaticInit) -> None:
        super().__init__(name)
        self.n, self.init = noise, init

    def noise_used(self) -> dict[str, float | None]:
        return {k: getattr(self.n, k) for k in IMU_ONLY_NOISE_KEYS}

    def start(self, seq: MonoViSequence) -> None:
        self.prm = preintegration_params(self.n, self.init.gravity_mps2, combined=False)
        self.bias = initial_bias(self.init)
        self.nav = gtsam.NavState(pose3(self.init.T_w_i0), np.asarray(self.init.v_w0_mps, float))
        self.stamps: list[float] = []
        self.poses: list[np.ndarray] = []

    def step(self, k: int, frame: MonoFrame) -> None:
        self.stamps.append(frame.stamp_s)
        if k > 0:
            pim = new_pim(self.prm, self.bias)
            integrate_interval(pim, frame.imu, frame.stamp_s)
            self.nav = pim.predict(self.nav, self.bias)
        self.poses.append(self.nav.pose().matrix())

    def finish(self) -> EstimatorResult:
        b = self.bias
        return EstimatorResult(self.name, self.kind, np.asarray(self.stamps), np.array(self.poses),
                               extra={"final_accel_bias_mps2": np.asarray(b.accelerometer()).tolist(),
                                      "final_gyro_bias_radps": np.asarray(b.gyroscope()).tolist()})

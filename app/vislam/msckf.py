"""Error-state EKF for monocular visual-inertial odometry: the MSCKF (Mourikis & Roumeliotis 2007).

State: the IMU core ``(R_w_i, v_w, p_w, b_g, b_a)`` with the 15-dim error of :mod:`factors.imu`
(``[dtheta, dv, dp, db_g, db_a]``, body-frame attitude error) and a sliding window of stochastic clones of
the IMU pose ``(R_w_i, p_w)`` at past camera frames, each with the error ``[dtheta_k, dp_k]`` of the same
convention. Configured by the ``msckf`` section (:mod:`app.vislam.msckf_config`); the noise values are the
shared ``noise`` section's (the same the GTSAM graph uses): ``sigma_px``, the four IMU densities and the priors
on the static-start state: ``bias_prior_sigma_*``, ``prior_sigma_m`` (position), ``prior_sigma_rad``
(attitude about the up axis: the yaw gauge), ``initial_velocity_sigma_mps`` (null: ``motion_sigma_v_mps``), as
the GTSAM graphs' priors. The tilt and the accelerometer bias start with one joint covariance
(:func:`app.vislam.vio_init.static_start_prior_covariance`): the still start measures ``g u + b_a``, so its
tilt error is its horizontal accel-bias error over g (tilt sigma ``bias_prior_sigma_accel_mps2 / g`` combined
with the standard error of the mean specific force, fully correlated with the bias); the graphs' isotropic
``prior_sigma_rad`` is that tilt sigma (tests/test_vio_consistency.py) without the correlation.

Per camera frame (``step``):

1. Propagation through the frame's IMU samples (the loader's window, with a sample at each frame stamp:
   :func:`app.vislam.data.sequence.imu_window`): :func:`factors.imu.propagate` (GTSAM's discretisation,
   sample intervals clipped to the frame stamps) gives the mean and ``Phi``, ``Q``; the core covariance
   becomes ``Phi P_II Phi^T + Q`` and the core-clone cross-covariance ``Phi P_IC``.
2. Zero-velocity update (``msckf.zupt``) when the tracks stand still (median pixel motion since the
   previous frame below ``zupt_max_disparity_px``) and ``v_w = 0`` passes the chi-square gate. A still frame
   is not cloned (identical clones carry no parallax).
3. Otherwise a clone of the IMU pose is appended (exact augmentation: its error IS the core's).
4. Tracks that ended (not seen in this frame), and tracks seen in the oldest clone when the window is full,
   are used once with all their cloned observations: triangulated from the clone cameras
   (:func:`factors.monocular.triangulate`, inverse-depth Gauss-Newton), checked (cheirality / depth range,
   parallax, reprojection in pixels), linearised with :func:`factors.monocular.observe`, projected onto
   the left null space of their landmark Jacobian ``H_f`` (so the landmark drops out of the residual:
   ``A^T r ~ A^T H_x dx + A^T n`` with ``A^T H_f = 0``), chi-square gated at ``gate_probability``
   (2m - 3 dof), stacked, QR-compressed to at most the state dimension and applied in one EKF update
   (on the columns it touches). Then the oldest clone is marginalised (its rows and columns dropped).

Outputs the IMU pose of every frame, its 6x6 covariance in the body-frame ``[v; w]`` tangent of ``T_w_i``
(:func:`app.vislam.vio_pipeline.right_nees`: ``T = T_hat exp([rho; dtheta])`` with ``rho = R^T dp``), and the
final biases with their sigmas in ``extra``, and ``extra["bias_history"]``: the biases after every frame's
step with their sigmas (square roots of the diagonal of the ``b_g`` / ``b_a`` blocks of ``P``), a dict of
arrays (``t_s`` (K,), ``accel_mps2``, ``accel_sigma_mps2``, ``gyro_radps``, ``gyro_sigma_radps`` (K, 3)), which
the run's metrics.json leaves out (it keeps scalar and list extras only).
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.stats import chi2

from app.core.estimator import Estimator, EstimatorResult
from app.vislam.config import VislamNoiseConfig
from app.vislam.data.euroc import MonoFrame, MonoViSequence
from app.vislam.msckf_config import MsckfConfig
from app.vislam.vio_init import StaticInit, has_still_measurement, static_start_prior_covariance
from factors.imu import BA, BG, POS, STATE_DIM, TH, VEL, gravity_vector, propagate
from factors.monocular import PinholeCalib, observe, triangulate
from factors.se3 import exp_so3, hat3

CLONE_DIM = 6
# rows of the core error that a clone copies: attitude and position
CLONE_ROWS = np.r_[0:3, 6:9]
# the noise keys (config section ``noise``) the filter uses
MSCKF_NOISE_KEYS = ("sigma_px", "gyro_noise_density", "accel_noise_density", "gyro_bias_rw_density",
                    "accel_bias_rw_density", "bias_prior_sigma_gyro_radps", "bias_prior_sigma_accel_mps2",
                    "prior_sigma_m", "prior_sigma_rad", "initial_velocity_sigma_mps")
# IMU intervals shorter than this are skipped (duplicate stamps) [s]
MIN_INTERVAL_S = 1e-9


def imu_intervals(imu, t0_s: float, t1_s: float, mode: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(w (n, 3), a (n, 3), dt (n,))`` of the sample intervals between ``t0_s`` and ``t1_s`` (clipped to
    them). ``mode`` 'midpoint': the mean of the readings at the ends of the clipped interval (linear
    interpolation between the samples); 'zero_order_hold': the interval's first sample."""
    st = imu.stamps_s
    lo = np.maximum(st[:-1], t0_s)
    hi = np.minimum(st[1:], t1_s)
    keep = hi - lo > MIN_INTERVAL_S
    lo, hi = lo[keep], hi[keep]
    j = np.nonzero(keep)[0]
    gyro, acc = imu.gyro_radps, imu.accel_mps2
    if mode == "zero_order_hold":
        return gyro[j], acc[j], hi - lo
    span = (st[j + 1] - st[j])[:, None]
    mid = (0.5 * (lo + hi))[:, None]
    frac = (mid - st[j][:, None]) / span
    w = gyro[j] + frac * (gyro[j + 1] - gyro[j])
    a = acc[j] + frac * (acc[j + 1] - acc[j])
    return w, a, hi - lo


def nullspace_projection(H_x: np.ndarray, H_f: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(A^T H_x, A^T r)`` with ``A`` (2m, 2m - 3) an orthonormal basis of the left null space of ``H_f``
    (2m, 3) (complete QR: its last 2m - 3 columns). Orthonormal, so white pixel noise stays white."""
    Qf, _ = np.linalg.qr(H_f, mode="complete")
    A = Qf[:, 3:]
    return A.T @ H_x, A.T @ r


def compress(H: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """QR compression of a tall stacked measurement: ``(R1, Q1^T r)`` with ``H = Q1 R1`` (thin QR of its
    non-zero columns) when ``H`` has more rows than non-zero columns; unchanged otherwise (isotropic noise
    stays isotropic)."""
    cols = np.flatnonzero(np.any(H != 0.0, axis=0))
    if H.shape[0] <= len(cols):
        return H, r
    Q1, R1 = np.linalg.qr(H[:, cols], mode="reduced")  # zero columns stay zero
    Hc = np.zeros((len(cols), H.shape[1]))
    Hc[:, cols] = R1
    return Hc, Q1.T @ r


def ekf_update(P: np.ndarray, H: np.ndarray, r: np.ndarray, var: float) -> tuple[np.ndarray, np.ndarray]:
    """``(dx, P+)`` of the linear update ``r = H dx + n``, ``n ~ N(0, var I)``: ``K = P H^T S^-1``,
    ``P+ = P - K S K^T`` (symmetrised), computed on the columns where ``H`` is not zero (a track touches
    only its clones)."""
    cols = np.flatnonzero(np.any(H != 0.0, axis=0))
    Hs = H[:, cols]
    PHt = P[:, cols] @ Hs.T
    S = Hs @ PHt[cols] + var * np.eye(len(r))
    c = cho_factor(S)
    K = cho_solve(c, PHt.T).T
    P_new = P - K @ PHt.T
    return K @ r, 0.5 * (P_new + P_new.T)


def fej_transition(Phi: np.ndarray, first_start, first_end, dt_s: float, g_w: np.ndarray) -> np.ndarray:
    """A frame's composite transition with its attitude columns at first estimates (FEJ, Li & Mourikis 2013).

    Over a frame the composite blocks are exactly ``Phi_thth = R_1^T R_0``, ``Phi_vth = -hat3(v_1 - v_0 -
    g dt) R_0`` and ``Phi_pth = -hat3(p_1 - p_0 - v_0 dt - g dt^2 / 2) R_0`` of its start and end states;
    here the start is the first estimate (the propagated state before that frame's updates) and the end
    the new propagated state, so the unobservable yaw direction ``(R^T e_z, [e_z]x v, [e_z]x p)`` at one
    frame's first estimate maps onto the next one's. With ``first_start`` equal to the state the frame was
    propagated from this returns ``Phi`` unchanged (tested)."""
    R0, v0, p0 = first_start
    R1, v1, p1 = first_end
    Phi = Phi.copy()
    Phi[TH, TH] = R1.T @ R0
    Phi[VEL, TH] = -hat3(v1 - v0 - g_w * dt_s) @ R0
    Phi[POS, TH] = -hat3(p1 - p0 - v0 * dt_s - 0.5 * g_w * dt_s**2) @ R0
    return Phi


def pose_error_jacobian(R_w_i: np.ndarray) -> np.ndarray:
    """(6, 15) map from the core error to the body-frame pose error ``[rho; phi]`` of
    ``T = T_hat exp([rho; phi])`` (:func:`app.vislam.vio_pipeline.right_nees`'s tangent): ``phi = dtheta``,
    ``rho = R^T dp`` (to first order)."""
    J = np.zeros((6, STATE_DIM))
    J[0:3, POS] = R_w_i.T
    J[3:6, TH] = np.eye(3)
    return J


class Msckf(Estimator):
    """MSCKF visual-inertial odometry on a :class:`MonoViSequence` from a :class:`StaticInit`."""

    kind = "msckf"

    def __init__(self, name: str, noise: VislamNoiseConfig, cfg: MsckfConfig, init: StaticInit) -> None:
        super().__init__(name)
        self.noise, self.cfg, self.init = noise, cfg, init

    def noise_keys(self) -> tuple[str, ...]:
        """The keys of the ``noise`` section this estimator uses."""
        return MSCKF_NOISE_KEYS

    def noise_used(self) -> dict[str, float]:
        """The noise values this estimator uses, under their config key names (the initial-velocity sigma
        as used, after its fallback)."""
        used = {k: getattr(self.noise, k) for k in self.noise_keys()}
        if used["initial_velocity_sigma_mps"] is None:
            used["initial_velocity_sigma_mps"] = self.noise.motion_sigma_v_mps
        return used

    # ------------------------------------------------------------------ start
    def start(self, seq: MonoViSequence) -> None:
        n, c, init = self.noise, self.cfg, self.init
        self.cal = PinholeCalib.from_K(seq.K)
        self.R_i_c, self.p_i_c = seq.T_i_c[:3, :3].copy(), seq.T_i_c[:3, 3].copy()
        self.g_w = gravity_vector(init.gravity_mps2)
        self.densities = (n.gyro_noise_density, n.accel_noise_density, n.gyro_bias_rw_density, n.accel_bias_rw_density)
        self.R = init.T_w_i0[:3, :3].copy()
        self.p = init.T_w_i0[:3, 3].copy()
        self.v = np.asarray(init.v_w0_mps, dtype=float).copy()
        self.bg = np.asarray(init.gyro_bias_radps, dtype=float).copy()
        self.ba = np.asarray(init.accel_bias_mps2, dtype=float).copy()
        sig_v = n.initial_velocity_sigma_mps if n.initial_velocity_sigma_mps is not None else n.motion_sigma_v_mps
        sig = np.r_[np.full(3, n.prior_sigma_rad), np.full(3, sig_v), np.full(3, n.prior_sigma_m),
                    np.full(3, n.bias_prior_sigma_gyro_radps), np.full(3, n.bias_prior_sigma_accel_mps2)]
        self.P = np.diag(sig**2)
        if has_still_measurement(init):
            # attitude and accelerometer bias jointly: the static start's tilt error IS its horizontal accel-bias
            # error over g (vio_init.static_start_prior_covariance); prior_sigma_rad is the yaw (heading gauge)
            # sigma. A start without a still reading (the ground-truth diagnosis start) keeps independent priors.
            J = np.r_[TH, BA]
            self.P[np.ix_(J, J)] = static_start_prior_covariance(init, n.bias_prior_sigma_accel_mps2,
                                                                 n.prior_sigma_rad)
        self.var_px = n.sigma_px**2
        self.clone_k: list[int] = []
        self.clone_R = np.zeros((0, 3, 3))
        self.clone_p = np.zeros((0, 3))
        self.fej_R = np.zeros((0, 3, 3))  # each clone's first estimate (its value when cloned)
        self.fej_p = np.zeros((0, 3))
        self.tracks: dict[int, tuple[list[int], list[np.ndarray]]] = {}
        self.prev_frame: tuple[np.ndarray, np.ndarray] = (np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
        self.t_prev = float(init.stamp_s)
        self.fej_core = (self.R.copy(), self.v.copy(), self.p.copy())  # core first estimate at the last frame
        self.moving_frames = 0
        self.gate_cache: dict[int, float] = {}
        self.zupt_gate = float(chi2.ppf(c.gate_probability, 3))
        self.nis_sum, self.nis_dof, self.px_rss = 0.0, 0, 0.0  # the used tracks' innovation statistics
        # load (or compile) the numba kernels here, not in the first timed step
        propagate(self.R, self.v, self.p, self.bg, self.ba, np.zeros((1, 3)), np.zeros((1, 3)), np.full(1, 1e-3),
                  self.g_w, self.densities)
        triangulate(self.cal, np.stack([np.eye(3)] * 2), np.array([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]]),
                    np.array([[self.cal.cx_px, self.cal.cy_px], [self.cal.cx_px - 1.0, self.cal.cy_px]]), 1, 1.0)
        self._stamps: list[float] = []
        self._poses: list[np.ndarray] = []
        self._covs: list[np.ndarray] = []
        self._bias: list[np.ndarray] = []        # per frame: [b_g, b_a]
        self._bias_sigma: list[np.ndarray] = []  # per frame: sqrt(diag P) of [b_g, b_a]
        self.counts = {k: 0 for k in ("tracks_used", "too_short", "triangulation_failed", "depth", "parallax",
                                      "reprojection", "chi2", "zupt_frames", "zupt_rejected", "updates")}

    # ------------------------------------------------------------------ step
    def step(self, k: int, frame: MonoFrame) -> None:
        if frame.imu is not None and frame.stamp_s > self.t_prev:
            self._propagate(frame.imu, self.t_prev, frame.stamp_s)
            self.t_prev = frame.stamp_s
        obs = dict(zip(frame.track_ids.tolist(), frame.uv_px))
        still = k > 0 and self.cfg.zupt and self._still(frame) and self._zupt()
        if not still:
            self.moving_frames += 1
        if not still and (self.moving_frames - 1) % self.cfg.clone_every_frames == 0:
            self._augment(k)
            for tid, uv in obs.items():
                ks, uvs = self.tracks.setdefault(tid, ([], []))
                ks.append(k)
                uvs.append(uv)
        ended = [t for t in self.tracks if t not in obs]
        leaving: list[int] = []
        if len(self.clone_k) > self.cfg.window_clones:
            oldest = self.clone_k[0]
            leaving = [t for t, (ks, _) in self.tracks.items() if ks[0] == oldest and t in obs]
        self._visual_update(ended + leaving)
        for t in ended + leaving:
            del self.tracks[t]
        if len(self.clone_k) > self.cfg.window_clones:
            self._marginalise_oldest()
        self.prev_frame = (frame.track_ids, frame.uv_px)
        self._record(frame.stamp_s)

    def _propagate(self, imu, t0: float, t1: float) -> None:
        w, a, dt = imu_intervals(imu, t0, t1, self.cfg.imu_integration)
        if len(dt) == 0:
            return
        self.R, self.v, self.p, Phi, Q = propagate(self.R, self.v, self.p, self.bg, self.ba, w, a, dt, self.g_w,
                                                   self.densities)
        if self.cfg.first_estimate_jacobians:
            Phi = fej_transition(Phi, self.fej_core, (self.R, self.v, self.p), float(dt.sum()), self.g_w)
            self.fej_core = (self.R.copy(), self.v.copy(), self.p.copy())
        P = self.P
        P[:STATE_DIM, :] = Phi @ P[:STATE_DIM, :]
        P[:, :STATE_DIM] = P[:, :STATE_DIM] @ Phi.T
        P[:STATE_DIM, :STATE_DIM] += Q

    def _still(self, frame: MonoFrame) -> bool:
        ids0, uv0 = self.prev_frame
        _, i1, i0 = np.intersect1d(frame.track_ids, ids0, assume_unique=True, return_indices=True)
        if len(i1) == 0:
            return False
        d = np.linalg.norm(frame.uv_px[i1] - uv0[i0], axis=1)
        return bool(np.median(d) < self.cfg.zupt_max_disparity_px)

    def _zupt(self) -> bool:
        """The update ``v_w = 0`` (sigma zupt_sigma_mps) if it passes the chi-square(3) gate."""
        D = len(self.P)
        H = np.zeros((3, D))
        H[:, VEL] = np.eye(3)
        r = -self.v
        var = self.cfg.zupt_sigma_mps**2
        S = self.P[VEL, VEL] + var * np.eye(3)
        if float(r @ np.linalg.solve(S, r)) > self.zupt_gate:
            self.counts["zupt_rejected"] += 1
            return False
        dx, self.P = ekf_update(self.P, H, r, var)
        self._apply(dx)
        self.counts["zupt_frames"] += 1
        return True

    def _col(self, i: int) -> int:
        """First covariance column of clone ``i`` (list order, oldest first): the newest clone sits right
        after the core, the oldest last, so marginalising it is dropping the last rows and columns."""
        return STATE_DIM + CLONE_DIM * (len(self.clone_k) - 1 - i)

    def _augment(self, k: int) -> None:
        D, S, C = len(self.P), STATE_DIM, CLONE_DIM
        P = np.empty((D + C, D + C))
        P[:S, :S] = self.P[:S, :S]
        P[:S, S + C:] = self.P[:S, S:]
        P[S + C:, :S] = self.P[S:, :S]
        P[S + C:, S + C:] = self.P[S:, S:]
        rows = self.P[CLONE_ROWS, :]  # the new clone's error is the core's attitude and position error
        P[S:S + C, :S] = rows[:, :S]
        P[S:S + C, S + C:] = rows[:, S:]
        P[:S, S:S + C] = rows[:, :S].T
        P[S + C:, S:S + C] = rows[:, S:].T
        P[S:S + C, S:S + C] = rows[:, CLONE_ROWS]
        self.P = P
        self.clone_k.append(k)
        self.clone_R = np.concatenate([self.clone_R, self.R[None]])
        self.clone_p = np.concatenate([self.clone_p, self.p[None]])
        fR, _, fp = self.fej_core if self.cfg.first_estimate_jacobians else (self.R, None, self.p)
        self.fej_R = np.concatenate([self.fej_R, fR[None]])
        self.fej_p = np.concatenate([self.fej_p, fp[None]])

    def _marginalise_oldest(self) -> None:
        self.P = np.ascontiguousarray(self.P[:-CLONE_DIM, :-CLONE_DIM])
        del self.clone_k[0]
        self.clone_R, self.clone_p = self.clone_R[1:], self.clone_p[1:]
        self.fej_R, self.fej_p = self.fej_R[1:], self.fej_p[1:]

    def _gate(self, dof: int) -> float:
        if dof not in self.gate_cache:
            self.gate_cache[dof] = float(chi2.ppf(self.cfg.gate_probability, dof))
        return self.gate_cache[dof]

    def _track_rows(self, ks: Sequence[int], uvs: Sequence[np.ndarray], index: dict[int, int]):
        """The null-space rows ``(H_o, r_o)`` of one track, or the name of the check it failed."""
        c = self.cfg
        idx = [index[k] for k in ks if k in index]
        uv = np.array([u for k, u in zip(ks, uvs) if k in index])
        m = len(idx)
        if m < c.min_track_observations:
            return "too_short"
        R_w_i = self.clone_R[idx]
        p_w_i = self.clone_p[idx]
        R_w_c = R_w_i @ self.R_i_c
        p_w_c = p_w_i + R_w_i @ self.p_i_c
        tri = triangulate(self.cal, R_w_c, p_w_c, uv, c.triangulation_iterations, c.triangulation_step_tol)
        if tri is None:
            return "triangulation_failed"
        if tri.parallax_rad < c.min_parallax_rad:
            return "parallax"
        if np.any(tri.depths_m < c.min_depth_m) or np.any(tri.depths_m > c.max_depth_m):
            return "depth"
        if np.max(tri.reprojection_px) > c.max_reprojection_px:
            return "reprojection"
        uv_hat, H_th, H_p, H_f, _ = observe(self.cal, R_w_i, p_w_i, self.R_i_c, self.p_i_c, tri.point_w)
        if c.first_estimate_jacobians:  # Jacobians at the clones' first estimates, residual at the current
            _, H_th, H_p, H_f, _ = observe(self.cal, self.fej_R[idx], self.fej_p[idx], self.R_i_c, self.p_i_c,
                                           tri.point_w)
        # the rows on the track's own clone columns only (zero elsewhere): block j = [H_theta_j, H_p_j]
        H_c = np.zeros((m, 2, m, CLONE_DIM))
        H_c[np.arange(m), :, np.arange(m), :] = np.concatenate([H_th, H_p], axis=2)
        H_c = H_c.reshape(2 * m, CLONE_DIM * m)
        cols = (np.array([self._col(ci) for ci in idx])[:, None] + np.arange(CLONE_DIM)).ravel()
        H_o, r_o = nullspace_projection(H_c, H_f.reshape(2 * m, 3), (uv - uv_hat).ravel())
        S = H_o @ self.P[np.ix_(cols, cols)] @ H_o.T + self.var_px * np.eye(len(r_o))
        d2 = float(r_o @ np.linalg.solve(S, r_o))
        if d2 > self._gate(len(r_o)):
            return "chi2"
        self.nis_sum += d2
        self.nis_dof += len(r_o)
        # the part of the residual the pixel noise alone explains: r_o^T r_o / sigma_px^2 per dof is >= NIS
        self.px_rss += float(r_o @ r_o)
        return cols, H_o, r_o

    def _visual_update(self, tids: list[int]) -> None:
        if not tids or not self.clone_k:
            return
        index = {k: i for i, k in enumerate(self.clone_k)}
        rows = []
        for t in tids:
            ks, uvs = self.tracks[t]
            out = self._track_rows(ks, uvs, index)
            if isinstance(out, str):
                self.counts[out] += 1
                continue
            rows.append(out)
            self.counts["tracks_used"] += 1
        if not rows:
            return
        H = np.zeros((sum(len(r) for _, _, r in rows), len(self.P)))
        i = 0
        for cols, H_o, r_o in rows:
            H[i:i + len(r_o), cols] = H_o
            i += len(r_o)
        H, r = compress(H, np.concatenate([r for _, _, r in rows]))
        dx, self.P = ekf_update(self.P, H, r, self.var_px)
        self._apply(dx)
        self.counts["updates"] += 1

    def _apply(self, dx: np.ndarray) -> None:
        self.R = self.R @ exp_so3(dx[TH])
        self.v = self.v + dx[VEL]
        self.p = self.p + dx[POS]
        self.bg = self.bg + dx[BG]
        self.ba = self.ba + dx[BA]
        if len(self.clone_k):
            dc = dx[STATE_DIM:].reshape(-1, CLONE_DIM)[::-1]  # covariance order is newest first
            self.clone_R = self.clone_R @ exp_so3(dc[:, :3])
            self.clone_p = self.clone_p + dc[:, 3:]

    def _record(self, stamp_s: float) -> None:
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.p
        J = pose_error_jacobian(self.R)
        self._stamps.append(stamp_s)
        self._poses.append(T)
        self._covs.append(J @ self.P[:STATE_DIM, :STATE_DIM] @ J.T)
        d = np.diag(self.P)
        self._bias.append(np.r_[self.bg, self.ba])
        self._bias_sigma.append(np.sqrt(np.r_[d[BG], d[BA]]))

    # ------------------------------------------------------------------ finish
    def finish(self) -> EstimatorResult:
        sg = np.sqrt(np.diag(self.P)[BG])
        sa = np.sqrt(np.diag(self.P)[BA])
        extra = {"accel_bias_mps2": self.ba.tolist(), "gyro_bias_radps": self.bg.tolist(),
                 "accel_bias_sigma_mps2": sa.tolist(), "gyro_bias_sigma_radps": sg.tolist(),
                 "tracks": dict(self.counts), "window_clones": self.cfg.window_clones,
                 # normalised innovation squared per dof of the used tracks' null-space residuals (1 when
                 # sigma_px and the clone covariance are right) and their rms in pixels per dof
                 "nis_per_dof": self.nis_sum / max(self.nis_dof, 1),
                 "residual_rms_px": float(np.sqrt(self.px_rss / max(self.nis_dof, 1)))}
        b, sb = np.array(self._bias).reshape(-1, 6), np.array(self._bias_sigma).reshape(-1, 6)
        extra["bias_history"] = {"t_s": np.array(self._stamps), "accel_mps2": b[:, 3:], "accel_sigma_mps2": sb[:, 3:],
                                 "gyro_radps": b[:, :3], "gyro_sigma_radps": sb[:, :3]}
        return EstimatorResult(self.name, self.kind, np.array(self._stamps), np.array(self._poses),
                               pose_covs=np.array(self._covs), step_unit="frame", extra=extra)

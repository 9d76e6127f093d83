"""EKF-SLAM for planar range-bearing landmarks (exercise 4.1), numpy only.

State ``x = [x, y, theta, l_1x, l_1y, ..., l_nx, l_ny]`` (world frame) with covariance P. Landmarks are
appended on their first observation (unknown number of landmarks; storage grows geometrically, an
id -> slot map keeps the association). Per step:

* prediction: robot block ``G P_rr G^T + Sigma_d`` and robot-landmark cross terms ``G P_rl``; the
  landmark-landmark block is not touched — O(n).
* new landmarks: initialised from their first observation with the inverse-observation model
  ``l = f(x_r, z)``: ``P_ll = J_r P_rr J_r^T + J_z Sigma_m J_z^T``, ``P_l* = J_r P_r*`` — O(n) each. That
  measurement is consumed by the initialisation (it is not used again in the correction).
* correction: all other measurements of the step stacked into ONE update with innovation
  ``wrap(z - h(x))``; H is sparse (robot columns + 2 columns per observed landmark), so ``P H^T``
  costs O(n M) and the covariance update ``P - W W^T`` (``W = P H^T L^-T``, ``S = L L^T``) costs
  O(n^2 M); the only factorisation is of the 2M x 2M innovation covariance S. Every block update
  is exactly symmetric (``W W^T`` via in-place BLAS syrk + mirror), so P stays exactly symmetric without an O(n^2)
  symmetrisation pass (tested bit for bit).

See ``docs/planar_models.md``.
"""
from __future__ import annotations

import numpy as np
from scipy.linalg import cho_factor, cho_solve, solve_triangular

from app.planar.config import EkfEstimatorConfig, PlanarNoiseConfig
from app.planar.sequence import PlanarSequence, PlanarStep
from app.core.estimator import Estimator, EstimatorResult
from app.core.linalg import downdate_symmetric
from factors import noise
from factors.planar import (
    h_jacobians_fast,
    h_fast,
    landmark_from_observation_jacobians_fast,
    landmark_from_observation_fast,
    as_control,
    as_pose,
    motion_jacobians_fast,
    wrap_angle,
)

ROBOT_DIM = 3
LANDMARK_DIM = 2


class PlanarEKF(Estimator):
    """EKF-SLAM with known data association. Kind ``"ekf"``.

    ``cfg.initial_capacity``: landmarks preallocated before the first growth (storage doubles when full).
    ``snapshot_indices``: pose indices at which landmark means/covariances are copied for the video.
    """

    kind = "ekf"

    def __init__(
        self,
        name: str,
        cfg: EkfEstimatorConfig,
        noise_cfg: PlanarNoiseConfig,
        snapshot_indices: object = None,
    ) -> None:
        super().__init__(name)
        if cfg.kind != self.kind:
            raise ValueError(f"PlanarEKF needs an estimator config of kind 'ekf', got {cfg.kind!r}")
        self.cfg = cfg
        self.noise_cfg = noise_cfg
        self._q = noise.motion_cov(noise_cfg)
        self._r = noise.meas_cov(noise_cfg)
        self._initial_capacity = int(cfg.initial_capacity)
        # pose indices at which landmark means/covariances are copied for the video (None: never)
        self._snapshots = None if snapshot_indices is None else {int(i) for i in snapshot_indices}
        self.reset(np.zeros(3))

    # ----------------------------------------------------------------------------------- state
    def reset(self, initial_pose: object, initial_cov: np.ndarray | None = None) -> None:
        """Start over at ``initial_pose`` with covariance ``initial_cov`` (default: the prior)."""
        pose = as_pose(initial_pose, "initial pose")
        cov = noise.prior_cov(self.noise_cfg) if initial_cov is None else np.asarray(initial_cov, float)
        if cov.shape != (3, 3) or not np.all(np.isfinite(cov)):
            raise ValueError(f"initial covariance must be a finite 3x3 matrix, got shape {cov.shape}")
        cap = ROBOT_DIM + LANDMARK_DIM * self._initial_capacity
        self._x = np.zeros(cap)
        self._p = np.zeros((cap, cap))
        self._x[:3] = pose
        self._x[2] = wrap_angle(pose[2])
        self._p[:3, :3] = cov
        self._dim = ROBOT_DIM
        self._slot: dict[int, int] = {}  # landmark id -> index of its x coordinate in the state

    @property
    def dim(self) -> int:
        """Current state dimension ``3 + 2 n``."""
        return self._dim

    @property
    def num_landmarks(self) -> int:
        return (self._dim - ROBOT_DIM) // LANDMARK_DIM

    @property
    def capacity(self) -> int:
        """Landmarks that fit in the preallocated storage."""
        return (self._x.shape[0] - ROBOT_DIM) // LANDMARK_DIM

    @property
    def x(self) -> np.ndarray:
        """Copy of the state vector (``dim``,)."""
        return self._x[: self._dim].copy()

    @property
    def P(self) -> np.ndarray:  # noqa: N802 - the conventional name
        """Copy of the state covariance (``dim``, ``dim``)."""
        return self._p[: self._dim, : self._dim].copy()

    @property
    def pose(self) -> np.ndarray:
        return self._x[:3].copy()

    @property
    def pose_cov(self) -> np.ndarray:
        return self._p[:3, :3].copy()

    @property
    def landmark_slots(self) -> dict[int, int]:
        """Landmark id -> index of its x coordinate in :attr:`x` (y follows)."""
        return dict(self._slot)

    def landmarks(self) -> tuple[dict[int, np.ndarray], dict[int, np.ndarray]]:
        """(id -> (2,) position, id -> (2, 2) covariance) of every landmark in the state."""
        pos = {i: self._x[s : s + 2].copy() for i, s in self._slot.items()}
        cov = {i: self._p[s : s + 2, s : s + 2].copy() for i, s in self._slot.items()}
        return pos, cov

    def _ensure_capacity(self, extra_landmarks: int) -> None:
        need = self._dim + LANDMARK_DIM * extra_landmarks
        cap = self._x.shape[0]
        if need <= cap:
            return
        new_cap = ROBOT_DIM + LANDMARK_DIM * max(2 * self.capacity, (need - ROBOT_DIM) // LANDMARK_DIM)
        x = np.zeros(new_cap)
        p = np.zeros((new_cap, new_cap))
        d = self._dim
        x[:d] = self._x[:d]
        p[:d, :d] = self._p[:d, :d]
        self._x, self._p = x, p

    # ------------------------------------------------------------------------------ prediction
    def predict(self, u: object) -> None:
        """Propagate with odometry ``u = [r1_rad, t_m, r2_rad]``; touches only the robot row/column.

        Mean through :func:`factors.planar.g` (via ``motion_jacobians_fast``, which returns the new pose
        and ``G = dg/dpose``); ``P_rr <- G P_rr G^T + Sigma_d``, ``P_rl <- G P_rl``. The additive
        world-frame noise enters with ``V = I`` (``Sigma_d`` is the covariance of the pose increment),
        the model the simulator draws from (docs/planar_models.md §1).
        """
        r1, t, r2 = as_control(u)
        x, p, d = self._x, self._p, self._dim
        new_pose, gj = motion_jacobians_fast(x[:3], r1, t, r2)
        x[:3] = new_pose
        p_rr_new = gj @ p[:3, :3] @ gj.T + self._q
        p[:3, :3] = 0.5 * (p_rr_new + p_rr_new.T)  # keeps P exactly symmetric
        if d > ROBOT_DIM:
            # G = I + (heading column): G P_rl adds gx, gy times the theta row — O(n), no n-size matrix.
            cross = p[:3, 3:d]
            cross[0] += gj[0, 2] * cross[2]
            cross[1] += gj[1, 2] * cross[2]
            p[3:d, :3] = cross.T

    # ------------------------------------------------------------------------------ correction
    def _validate_measurements(self, z: object, ids: object) -> tuple[np.ndarray, np.ndarray]:
        zz = np.asarray(z, dtype=float)
        ii = np.asarray(ids)
        if zz.ndim != 2 or zz.shape[1] != 2:
            raise ValueError(f"measurements z must have shape (M, 2) [range_m, bearing_rad], got {zz.shape}")
        if ii.ndim != 1 or ii.shape[0] != zz.shape[0]:
            raise ValueError(f"landmark ids must have shape ({zz.shape[0]},) matching z, got {ii.shape}")
        if ii.size and not np.issubdtype(ii.dtype, np.integer):
            raise ValueError(f"landmark ids must be integers, got dtype {ii.dtype}")
        if not np.all(np.isfinite(zz)):
            raise ValueError("measurements z contain NaN or inf")
        if np.any(zz[:, 0] <= 0.0):
            raise ValueError(f"measurement ranges must be > 0 m, got {zz[zz[:, 0] <= 0.0, 0].tolist()}")
        return zz, ii.astype(np.int64, copy=False)

    def correct(self, z: object, ids: object) -> None:
        """Use one step's measurements ``z`` (M, 2) ``[range_m, bearing_rad]`` of landmarks ``ids`` (M,).

        First observations of unseen ids initialise those landmarks (the measurement is consumed there);
        all remaining measurements are fused in one joint EKF correction.
        """
        zz, ii = self._validate_measurements(z, ids)
        if zz.shape[0] == 0:
            return
        known = np.fromiter((i in self._slot for i in ii.tolist()), dtype=bool, count=ii.size)
        if not known.all():
            new_rows = np.flatnonzero(~known)
            _, first = np.unique(ii[new_rows], return_index=True)
            init_rows = new_rows[np.sort(first)]
            self._add_landmarks(zz[init_rows], ii[init_rows])
            used = np.zeros(ii.size, dtype=bool)
            used[init_rows] = True
            zz, ii = zz[~used], ii[~used]
        if ii.size:
            self._update(zz, ii)

    def _add_landmarks(self, z: np.ndarray, ids: np.ndarray) -> None:
        k = ids.size
        self._ensure_capacity(k)
        x, p, d = self._x, self._p, self._dim
        pose = x[:3]
        lm = landmark_from_observation_fast(pose, z)  # (k, 2)
        j_r, j_z = landmark_from_observation_jacobians_fast(pose, z)  # (k, 2, 3), (k, 2, 2)
        a = j_r.reshape(2 * k, 3)  # stacked robot Jacobian
        new = slice(d, d + 2 * k)
        x[new] = lm.reshape(-1)
        # cross covariance with the whole existing state: J_r P_r* (2k x d)
        cross = a @ p[:3, :d]
        p[new, :d] = cross
        p[:d, new] = cross.T
        # new-new block: J_r P_rr J_r^T + blkdiag(J_z R J_z^T)
        nn = cross[:, :3] @ a.T
        jzr = np.einsum("kab,bc,kdc->kad", j_z, self._r, j_z)
        for j in range(k):  # k new landmarks, 2x2 diagonal blocks only
            nn[2 * j : 2 * j + 2, 2 * j : 2 * j + 2] += jzr[j]
        p[new, new] = 0.5 * (nn + nn.T)
        for j, lid in enumerate(ids.tolist()):
            self._slot[lid] = d + 2 * j
        self._dim = d + 2 * k

    def _update(self, z: np.ndarray, ids: np.ndarray) -> None:
        x, p, d = self._x, self._p, self._dim
        m = ids.size
        cols = np.fromiter((self._slot[i] for i in ids.tolist()), dtype=np.int64, count=m)
        lm = np.column_stack([x[cols], x[cols + 1]])
        pose = x[:3].copy()
        h_p, h_l = h_jacobians_fast(pose, lm)  # (m, 2, 3), (m, 2, 2)
        nu = (z - h_fast(pose, lm)).reshape(-1)
        nu[1::2] = wrap_angle(nu[1::2])
        hr = h_p.reshape(2 * m, 3)
        lcols = np.column_stack([cols, cols + 1])  # (m, 2)
        pv = p[:d, :d]
        # P H^T (d x 2m): robot part + each measurement's own landmark columns — O(n m)
        pht = pv[:, :3] @ hr.T
        p_lm = pv[:, lcols.reshape(-1)].reshape(d, m, 2)  # P[:, landmark columns of each row pair]
        pht += np.einsum("dmb,mab->dma", p_lm, h_l).reshape(d, 2 * m)
        # S = H P H^T + R (2m x 2m): rows of P H^T at the robot and landmark indices
        rows_l = pht[lcols.reshape(-1)].reshape(m, 2, 2 * m)
        s = hr @ pht[:3] + np.einsum("mab,mbc->mac", h_l, rows_l).reshape(2 * m, 2 * m)
        s = 0.5 * (s + s.T)
        idx = np.arange(m)
        s4 = s.reshape(m, 2, m, 2)
        s4[idx, :, idx, :] += self._r
        try:
            chol = cho_factor(s, lower=True, check_finite=False)
        except np.linalg.LinAlgError as err:
            raise ValueError(f"EKF innovation covariance is not positive definite ({err})") from err
        x[:d] += pht @ cho_solve(chol, nu, check_finite=False)
        x[2] = wrap_angle(x[2])
        # P -= W^T W with W = L^-1 H P (2m x d), i.e. K S K^T; O(n^2 m). In place through BLAS syrk on the
        # view of the preallocated buffer, triangle mirrored (app/core/linalg.py): exactly
        # symmetric, so P stays exactly symmetric without a symmetrisation pass, and no d x d temporary.
        w = solve_triangular(chol[0], pht.T, lower=True, check_finite=False)
        downdate_symmetric(pv, w)

    # ---------------------------------------------------------------------- start / step / finish
    def start(self, sequence: PlanarSequence) -> None:
        """Reset to the sequence's initial pose (the gauge) with the prior covariance."""
        self.reset(sequence.initial_pose)
        n = sequence.num_steps
        self._seq_name = sequence.name
        self._stamps_s = np.asarray(sequence.stamps_s, dtype=float)
        self._poses = np.empty((n + 1, 3))
        self._covs = np.empty((n + 1, 3, 3))
        self._poses[0] = self._x[:3]
        self._covs[0] = self._p[:3, :3]
        self._history = None if self._snapshots is None else [None] * (n + 1)
        self._record(0)

    def _record(self, i: int) -> None:
        if self._history is not None and i in self._snapshots:
            lm_pos, lm_cov = self.landmarks()
            self._history[i] = {j: (lm_pos[j], lm_cov[j]) for j in lm_pos}

    def step(self, k: int, frame: PlanarStep) -> None:
        """Predict with step k's odometry, then initialise / correct with its measurements."""
        try:
            self.predict(frame.odometry)
            self.correct(frame.z, frame.landmark_ids)
        except ValueError as err:
            raise ValueError(f"{self._seq_name} step {k}: {err}") from err
        self._poses[k + 1] = self._x[:3]
        self._covs[k + 1] = self._p[:3, :3]
        self._record(k + 1)

    def finish(self) -> EstimatorResult:
        lms, lm_covs = self.landmarks()
        return EstimatorResult(
            name=self.name,
            kind=self.kind,
            stamps_s=self._stamps_s,
            poses=self._poses,
            pose_covs=self._covs,
            landmarks=lms,
            landmark_covs=lm_covs,
            step_unit="step",
            extra={"num_landmarks": self.num_landmarks, "state_dim": self._dim},
            landmark_history=self._history,
        )

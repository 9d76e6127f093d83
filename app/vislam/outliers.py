"""Per-frame outlier rejection of stereo tracks against the predicted motion, shared by the filter and the graphs.

Configured by the ``tracks`` config section (:class:`app.vislam.config.VislamTracksConfig`) and the ``noise``
section (the same pixel and velocity sigmas the estimators assume). The gate uses measurements only (the
previous frame's observation of the track and the measured twist), never an estimator's state, so the EKF
and every smoother that enable it see exactly the same observations.

For an observation ``z1`` of a track whose previous observation ``z0`` is from the previous frame, the
point triangulated from ``z0`` is moved by the measured motion ``E = exp(tau u_{k-1})`` and projected
(:func:`factors.stereo.predict_next_observation`); the residual ``r = z1 - z1_hat`` is gated with

    S = J_z0 C J_z0^T + J_delta W J_delta^T + C,   (A r)^T (A S A^T)^-1 (A r) < chi2_m(p),

``W = motion_covariance(tau, noise)`` (the EKF's per-step process noise, the graphs' between-factor noise, per
axis with ``noise.nonholonomic_sigma_mps``; the twist is the estimator's, the NHC-fused one of
:func:`nonholonomic_sequence`),
``A`` (m, 4) the rows of the estimators' stereo measurement ``noise.stereo_row`` and ``C`` its 4-number pixel
covariance (:func:`factors.stereo.stereo_rows`, :func:`factors.stereo.stereo_pixel_covariance_px2`): the gate
counts the rows the estimators use (m = 3 for 'left' / 'mean', 4 for 'both').
A rejected observation breaks the track (``on_reject``):

- ``split``: it and the rest of the track become a NEW landmark (a fresh id): a tracker that re-seeds a track
  at a wrong position follows another scene point from then on (the ECE 276A files: 91 of 1100 frames of
  2020/0027 repeat the previous frame's pixels of every old track, docs/vislam_real_drives.md). With
  ``split_after_rejections`` n > 1 a track splits only at its n-th CONSECUTIVE rejected observation; the
  rejected ones before it are dropped, and the track's next observation is gated against its last accepted
  one, predicted over the gap with the composed measured motion ``E = E_1 ... E_g`` and its covariance
  (``W <- Ad(E_i^-1) W Ad(E_i^-1)^T + W_i``, the right-perturbation of the product): a single bad observation
  (a copied pixel, a mismatch) costs the track one observation, not its landmark, while a track that really
  moved to another scene point keeps failing against the old point's prediction and splits n frames later
  (n = 1: the split at the first rejection). On the ECE 276A files the premise fails: after a repeated frame
  222 of the 229 tracks that pass again (n = 2, 2020/0027) are another scene point a few pixels off, which the
  wider two-step gate lets through, so their configs keep n = 1 (docs/vislam_real_drives.md, section 9);
- ``drop``: the observation is discarded and the track keeps its id (its next observation is not gated,
  having no previous-frame observation).

A track seen for the first time, or after a gap of more than one frame in the data, is not gated.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.stats import chi2

from app.vislam.config import VislamNoiseConfig, VislamTracksConfig
from app.vislam.data.sequence import VISequence
from factors.se3 import adjoint, exp_se3, inv_se3
from factors.stereo import StereoCalib, predict_next_observation, stereo_pixel_covariance_px2, stereo_rows
from factors.vehicle_motion import motion_step_sigmas as vehicle_motion_step_sigmas
from factors.vehicle_motion import nonholonomic_velocity, velocity_sigmas_mps


def velocity_sigmas(n: VislamNoiseConfig) -> np.ndarray:
    """Per-axis body-velocity sigma (3,) [m/s] of the velocity input: ``noise.motion_sigma_v_mps``, on y and z
    fused with ``noise.nonholonomic_sigma_mps`` (:func:`factors.vehicle_motion.nonholonomic_velocity`)."""
    return velocity_sigmas_mps(n.motion_sigma_v_mps, n.nonholonomic_sigma_mps)


def motion_step_sigmas(tau_s: float, n: VislamNoiseConfig) -> np.ndarray:
    """Per-step sigmas (6,) of the body-frame motion error ``[v; w]``: ``tau * sigma`` per axis from the velocity
    sigmas (:func:`velocity_sigmas`, ``noise.motion_sigma_w_radps``) -- the one motion noise of the EKF's W, the
    track gate and the graphs' between factors (:func:`factors.vehicle_motion.motion_step_sigmas`)."""
    return vehicle_motion_step_sigmas(tau_s, velocity_sigmas(n), n.motion_sigma_w_radps)


def motion_covariance(tau_s: float, n: VislamNoiseConfig) -> np.ndarray:
    """Per-step covariance of the body-frame motion error ``[v; w]``: ``diag(motion_step_sigmas)^2``
    (without the NHC ``diag((tau sigma_v)^2, (tau sigma_w)^2)``) -- the EKF's W and the track gate's."""
    return np.diag(motion_step_sigmas(tau_s, n) ** 2)


def nonholonomic_sequence(seq: VISequence, n: VislamNoiseConfig) -> VISequence:
    """The sequence the velocity-input estimators run on: its body velocities fused with the NHC
    (``noise.nonholonomic_sigma_mps``, :func:`factors.vehicle_motion.nonholonomic_velocity`), the same fused
    velocity every estimator (dead reckoning, the EKFs, the graphs) and its track gate apply; the sequence
    itself (no copy) when the key is null."""
    if n.nonholonomic_sigma_mps is None:
        return seq
    v, _ = nonholonomic_velocity(seq.linear_velocity_mps, n.motion_sigma_v_mps, n.nonholonomic_sigma_mps)
    return dataclasses.replace(seq, linear_velocity_mps=v,
                               info={**seq.info, "nonholonomic_sigma_mps": list(n.nonholonomic_sigma_mps)})


def consecutive_frame_d2(calib: StereoCalib, T_c_i: np.ndarray, E_i0_i1: np.ndarray, W: np.ndarray,
                         sigma_px: float, z0: np.ndarray, z1: np.ndarray, row: str = "both") -> np.ndarray:
    """Mahalanobis distances (N,) of the observations ``z1`` (N, 4) from their prediction out of the previous
    frame's ``z0`` (N, 4) after the IMU motion ``E_i0_i1`` with motion covariance ``W`` (6, 6, [v; w]) and
    pixel sigma ``sigma_px`` on both frames' pixels, over the rows of the stereo measurement model ``row``
    (``noise.stereo_row``; chi-square with ``len(stereo_rows(row))`` degrees of freedom). Rows without a
    prediction (non-positive disparity in z0, point behind the camera) are +inf."""
    z1_hat, J_z0, J_d = predict_next_observation(calib, T_c_i, E_i0_i1, z0)
    A, C = stereo_rows(row), stereo_pixel_covariance_px2(sigma_px, row)
    S = J_z0 @ C @ J_z0.transpose(0, 2, 1) + J_d @ W @ J_d.transpose(0, 2, 1) + C
    S = A @ S @ A.T
    r = (np.asarray(z1, dtype=float) - z1_hat) @ A.T
    ok = np.all(np.isfinite(r), axis=1) & np.all(np.isfinite(S), axis=(1, 2))
    d2 = np.full(len(r), np.inf)
    if ok.any():
        d2[ok] = np.einsum("ni,nij,nj->n", r[ok], np.linalg.inv(S[ok]), r[ok])
    return d2


def compose_motion(steps: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """The motion ``E = E_1 E_2 ... E_g`` (IMU frame a -> a+g) of consecutive per-step motions ``(E_i, W_i)``
    and the covariance of its body-frame right perturbation ``E exp(hat(delta))``, ``delta = [v; w]``:
    ``E_1 exp(d_1) E_2 = E_1 E_2 exp(Ad(E_2^-1) d_1)``, so ``W <- Ad(E_i^-1) W Ad(E_i^-1)^T + W_i``."""
    E, W = steps[0][0].copy(), steps[0][1].copy()
    for E_i, W_i in steps[1:]:
        A = adjoint(inv_se3(E_i))
        W = A @ W @ A.T + W_i
        E = E @ E_i
    return E, W


class TrackGate:
    """Stateful per-run gate (one per estimator run): ``frame`` takes a frame's (ids, z) and returns the
    accepted observations under their (possibly new) track ids. New ids start at the sequence's
    ``num_landmarks``; :attr:`capacity` bounds every id this gate can return, :meth:`original_id` maps back."""

    def __init__(self, seq: VISequence, noise: VislamNoiseConfig, cfg: VislamTracksConfig) -> None:
        self.calib, self.T_c_i, self.noise, self.cfg = seq.calib, seq.T_c_i, noise, cfg
        self.threshold = chi2.ppf(cfg.frame_gate_probability, len(stereo_rows(noise.stereo_row)))
        self.capacity = seq.num_landmarks + sum(len(i) for i in seq.obs_ids)
        self.next_id = seq.num_landmarks
        self.alias: dict[int, int] = {}          # original id -> its current track id (only split ones)
        self.origin: dict[int, int] = {}         # new track id -> original id
        # original id (seen in the previous frame) -> (frame, z) of its last accepted observation, and the
        # number of its consecutive rejected observations since (all dropped; < split_after_rejections)
        self.prev: dict[int, tuple[int, np.ndarray, int]] = {}
        self.prev_k = -2
        self.t_prev = 0.0
        self.u_prev = np.zeros(6)
        self.steps: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # frame k -> (E, W) of the step k-1 -> k
        self.counts: dict[int, int] = {}         # track id -> observations returned
        self.stats = {"frame_gate_checked": 0, "frame_gate_rejected": 0, "frame_gate_new_tracks": 0,
                      "frame_gate_dropped": 0}

    def original_id(self, j: int) -> int:
        return self.origin.get(j, j)

    def frame(self, k: int, stamp_s: float, twist: np.ndarray, ids: np.ndarray, z: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray]:
        """Gate frame k's observations ``ids (n,)``, ``z (n, 4)``; ``twist`` is this frame's measured
        ``[v; w]`` (used for the motion to the next frame). Returns (track ids, z) of the accepted ones."""
        keep = np.ones(len(ids), dtype=bool)
        split_after = self.cfg.split_after_rejections
        consecutive = k == self.prev_k + 1
        if consecutive:
            tau = stamp_s - self.t_prev
            self.steps[k] = (exp_se3(tau * self.u_prev), motion_covariance(tau, self.noise))
        else:
            self.prev, self.steps = {}, {}
        for kk in [kk for kk in self.steps if kk <= k - split_after]:
            del self.steps[kk]
        state = {}  # original id -> (frame, z, rejections) after this frame
        if consecutive and len(ids):
            idx = np.array([i for i, j in enumerate(ids.tolist()) if j in self.prev], dtype=int)
            bad_ids: list[int] = []
            for k_acc in sorted({self.prev[int(ids[i])][0] for i in idx}):
                sel = np.array([i for i in idx if self.prev[int(ids[i])][0] == k_acc], dtype=int)
                E, W = compose_motion([self.steps[kk] for kk in range(k_acc + 1, k + 1)])
                z0 = np.array([self.prev[int(ids[i])][1] for i in sel])
                d2 = consecutive_frame_d2(self.calib, self.T_c_i, E, W, self.noise.sigma_px, z0, z[sel],
                                          self.noise.stereo_row)
                self.stats["frame_gate_checked"] += len(sel)
                bad_ids += ids[sel[~(d2 < self.threshold)]].tolist()
            self.stats["frame_gate_rejected"] += len(bad_ids)
            for j in bad_ids:
                i = int(np.nonzero(ids == j)[0][0])
                k_acc, z_acc, n_rej = self.prev[j]
                if self.cfg.on_reject == "drop":
                    keep[i] = False            # no previous-frame observation: its next one is not gated
                    self.stats["frame_gate_dropped"] += 1
                elif n_rej + 1 < split_after:
                    keep[i] = False            # dropped; the next one is gated against the last accepted
                    state[j] = (k_acc, z_acc, n_rej + 1)
                    self.stats["frame_gate_dropped"] += 1
                else:                          # split: this observation starts a new track
                    self.alias[j] = self.next_id
                    self.origin[self.next_id] = j
                    self.next_id += 1
                    self.stats["frame_gate_new_tracks"] += 1
        for j, zz, kp in zip(ids.tolist(), z, keep):
            if kp:
                state[int(j)] = (k, zz, 0)
        self.prev = state
        self.prev_k, self.t_prev, self.u_prev = k, stamp_s, np.asarray(twist, dtype=float)
        out = np.array([self.alias.get(int(j), int(j)) for j in ids[keep]], dtype=int)
        for j in out.tolist():
            self.counts[j] = self.counts.get(j, 0) + 1
        return out, z[keep]

    def held(self) -> set[int]:
        """Track ids (as returned) whose observation in the last frame was rejected and dropped, the track kept
        (``split_after_rejections`` > 1): a filter keeps their landmarks in its state, as a graph keeps them."""
        return {self.alias.get(j, j) for j, (_, _, n_rej) in self.prev.items() if n_rej > 0}

    def fold_landmarks(self, landmarks: dict, covs: dict) -> tuple[dict, dict]:
        """Landmarks under their ORIGINAL ids (evaluation compares ids with the ground truth): of the tracks
        an original id was split into, the one with the most accepted observations."""
        counts = self.counts
        best: dict[int, int] = {}
        for j in landmarks:
            o = self.original_id(int(j))
            if o not in best or counts.get(int(j), 0) > counts.get(best[o], 0):
                best[o] = int(j)
        return ({o: landmarks[j] for o, j in best.items()},
                {o: covs[j] for o, j in best.items() if j in covs})

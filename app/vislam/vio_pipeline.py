"""The monocular visual-inertial stages of the vislam pipeline (dataset kind ``euroc_eqvio``): load the
EuRoC tracks + IMU, compute ONE static-start initial state from the measurements, run the estimators from
it, evaluate against the EuRoC ground truth (which only this evaluation sees).

Evaluation per estimator: ATE after an SE(3) (Umeyama, evo) alignment and after a yaw-only (4-DoF: rotation
about gravity + translation) alignment fitted over the whole trajectory (what the field reports; the trajectory
figure uses it too), the per-second RPE, the pose NEES with its chi-square band, the final IMU biases against the
ground-truth biases (within 2 sigma per axis), ms per frame (median, p95, mean; the pipeline times each ``step``)
and over the camera period.

The NEES compares against the ground truth in the ESTIMATOR'S gauge. Every estimator starts from the static-start
state with a tight prior on frame 0's position and yaw, so its covariances are uncertainties relative to frame 0:
the ground truth is anchored at frame 0 (:func:`frame0_anchor`: the rotation about gravity + translation that puts
the ground-truth pose of the first matched frame onto the estimate's position and yaw there; roll and pitch are
not moved, gravity makes them observable and the estimate's error in them counts). ``nees_mean`` is that
(``nees_gauge: frame0_anchored``); ``nees_mean_yaw_aligned`` is the NEES against the ground truth after the
whole-trajectory yaw alignment, kept for comparison (it adds the alignment's residual at the start, where the
covariance is millimetres). The error is ``log(T_gt^-1 T_est) = [v; w]`` (translation, rotation; body frame),
the order of every estimator's ``pose_covs`` (the smoothers reorder GTSAM's ``[w; v]`` Pose3 marginals; the
filter maps its state with ``pose_error_jacobian``); ``nees_position_*`` and ``nees_attitude_*`` are the
3-dof NEES of the ``v`` and ``w`` blocks against their marginal covariance blocks (3-dof chi-square band).

Figures (docs/vislam.md, "The run report"): top view and altitude, pose NEES with its chi-square band, the
position and attitude NEES blocks with their 3-dof bands, IMU biases over time against the ground truth, final
bias errors in sigma, ms of every frame's step.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.core.consistency import block_nees, nees_band, nees_of_errors
from app.core.errors import DataError
from app.core.estimator import Estimator, EstimatorResult, run_estimator
from app.core.pipeline import require_paths
from app.core.ground_truth import annotate_scoring
from app.core.progress import progress
from app.core.trajectory_metrics import ate, rpe_per_second, step_stats
from app.vislam.config import EurocEqvioDatasetConfig, VislamExperimentConfig
from app.vislam.data.euroc import MonoViSequence, load_eqvio, load_euroc_ground_truth
from app.vislam.data.sequence import ViGroundTruth
from app.vislam.vio_init import StaticInit, gravity_aligned_rotation, static_start_init
from factors.se3 import inv_se3, log_se3

GTSAM_PREFIX = "gtsam:"
# a ground-truth row belongs to a camera frame when their stamps differ by less than this [s]
# (V1_01: the 20 Hz rows equal the frame stamps within 2.4e-7 s)
GT_MATCH_TOL_S = 1e-3
POSE_DOF = 6
# the [v; w] order of the pose error and of every estimator's pose_covs: translation (rho) first, rotation second
POSITION, ATTITUDE = slice(0, 3), slice(3, 6)
NEES_BLOCKS = {"position": POSITION, "attitude": ATTITUDE}
BLOCK_DOF = 3
NEES_GAUGE = "frame0_anchored"
BIAS_SIGMAS = 2.0  # the target: final biases within 2 sigma of the ground truth


@dataclass
class MonoViData:
    sequence: MonoViSequence
    ground_truth: ViGroundTruth
    init: StaticInit


def resolve_measurements(ref: str, data_root: Path) -> Path:
    """``gtsam:NAME`` -> gtsam.findExampleDataFile(NAME); otherwise ``data_root / ref``."""
    if ref.startswith(GTSAM_PREFIX):
        import gtsam

        name = ref[len(GTSAM_PREFIX):]
        try:
            return Path(gtsam.findExampleDataFile(name))
        except (FileNotFoundError, RuntimeError, IndexError, ValueError) as exc:
            raise DataError(ref, f"not a gtsam example data file ({' '.join(str(exc).split())})") from None
    return Path(data_root) / ref


def check_mono_inputs(cfg: VislamExperimentConfig, data_root: Path) -> None:
    d = cfg.dataset
    if d.path.startswith(GTSAM_PREFIX):
        resolve_measurements(d.path, data_root)
    require_paths(data_root, {"dataset.path": None if d.path.startswith(GTSAM_PREFIX) else d.path,
                              "dataset.ground_truth": d.ground_truth})


def match_ground_truth(stamps_s: np.ndarray, gt: ViGroundTruth) -> np.ndarray:
    """Index of the ground-truth row of each stamp (-1 where none is within GT_MATCH_TOL_S)."""
    g = gt.stamps_s
    i = np.clip(np.searchsorted(g, stamps_s), 1, len(g) - 1)
    j = np.where(np.abs(g[i - 1] - stamps_s) <= np.abs(g[i] - stamps_s), i - 1, i)
    return np.where(np.abs(g[j] - stamps_s) <= GT_MATCH_TOL_S, j, -1)


def ground_truth_init(seq: MonoViSequence, gt: ViGroundTruth, gravity_mps2: float) -> StaticInit:
    """Diagnosis only (dataset.initial_state ground_truth): the ground truth's tilt, velocity and biases at
    frame 0, yaw and position zero as in the static start."""
    j = int(match_ground_truth(seq.stamps_s[:1], gt)[0])
    if j < 0:
        raise DataError(gt.info.get("file", "ground truth"), f"no row at the first frame {seq.stamps_s[0]} s")
    R = gt.T_w_i[j, :3, :3]
    R0, _, _ = gravity_aligned_rotation(R.T @ np.array([0.0, 0.0, 1.0]))
    T = np.eye(4)
    T[:3, :3] = R0
    v_b = R.T @ gt.v_w_mps[j]
    return StaticInit(stamp_s=float(seq.stamps_s[0]), T_w_i0=T, v_w0_mps=R0 @ v_b,
                      gyro_bias_radps=gt.gyro_bias_radps[j].copy(), accel_bias_mps2=gt.accel_bias_mps2[j].copy(),
                      gravity_mps2=gravity_mps2, info={"source": "ground truth at frame 0 (diagnosis option)"})


def yaw_alignment(est_xyz: np.ndarray, ref_xyz: np.ndarray) -> np.ndarray:
    """4x4 ``T`` (rotation about z + translation) minimising sum |T est - ref|^2 (closed form)."""
    me, mr = est_xyz.mean(axis=0), ref_xyz.mean(axis=0)
    e, r = est_xyz - me, ref_xyz - mr
    yaw = np.arctan2(np.sum(e[:, 0] * r[:, 1] - e[:, 1] * r[:, 0]), np.sum(e[:, 0] * r[:, 0] + e[:, 1] * r[:, 1]))
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = mr - T[:3, :3] @ me
    return T


def yaw_aligned_ate(est_T: np.ndarray, ref_T: np.ndarray) -> tuple[float, np.ndarray]:
    """RMSE [m] of the positions after :func:`yaw_alignment`, and the alignment (estimate -> reference)."""
    T = yaw_alignment(est_T[:, :3, 3], ref_T[:, :3, 3])
    p = est_T[:, :3, 3] @ T[:3, :3].T + T[:3, 3]
    return float(np.sqrt(np.mean(np.sum((p - ref_T[:, :3, 3]) ** 2, axis=1)))), T


def best_fit_yaw(R_from: np.ndarray, R_to: np.ndarray) -> float:
    """Angle [rad] of the rotation ``Rz`` about the world z axis that minimises ``|Rz R_from - R_to|_F`` (closed
    form; well defined at any attitude, unlike a yaw Euler angle, and exact when ``R_to = Rz R_from``)."""
    M = np.asarray(R_from, dtype=float) @ np.asarray(R_to, dtype=float).T
    return float(np.arctan2(M[0, 1] - M[1, 0], M[0, 0] + M[1, 1]))


def frame0_anchor(est_T0: np.ndarray, gt_T0: np.ndarray) -> np.ndarray:
    """4x4 ``A`` (rotation about gravity + translation) that maps the ground-truth pose of frame 0 onto the
    estimate's frame-0 pose in yaw and position: ``A gt_T0`` has ``est_T0``'s position, and its rotation is
    ``Rz gt_R0`` with the :func:`best_fit_yaw` to ``est_R0`` (roll and pitch stay the ground truth's).
    ``A gt_T`` is the ground truth in the estimator's gauge (frame 0's position and yaw fixed by its prior)."""
    psi = best_fit_yaw(gt_T0[:3, :3], est_T0[:3, :3])
    c, s = np.cos(psi), np.sin(psi)
    A = np.eye(4)
    A[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    A[:3, 3] = est_T0[:3, 3] - A[:3, :3] @ gt_T0[:3, 3]
    return A


def right_errors(est_T: np.ndarray, gt_T: np.ndarray) -> np.ndarray:
    """(N,6) body-frame errors ``log(T_gt^-1 T_est) = [v; w]`` (m, rad)."""
    return np.array([log_se3(inv_se3(g) @ p) for p, g in zip(est_T, gt_T)])


def right_nees(est_T: np.ndarray, gt_T: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """NEES of the body-frame error log(T_gt^-1 T_est) = [v; w] with (N,6,6) covariances (GTSAM's right
    perturbation reordered to [v; w])."""
    return nees_of_errors(right_errors(est_T, gt_T), covs)


def anchored_pose_nees(est_T: np.ndarray, gt_T: np.ndarray, covs: np.ndarray) -> dict[str, np.ndarray]:
    """Per-frame NEES against the ground truth anchored at frame 0 (:func:`frame0_anchor` of the first pose):
    ``pose`` (6 dof), ``position`` and ``attitude`` (3 dof each, marginal blocks), and ``error_over_sigma``
    ((N,6) error / marginal sigma per axis, ``[v x y z, w x y z]``)."""
    A = frame0_anchor(est_T[0], gt_T[0])
    e = right_errors(est_T, A[None] @ gt_T)
    sig = np.sqrt(np.diagonal(covs, axis1=1, axis2=2))
    return {"pose": nees_of_errors(e, covs), **block_nees(e, covs, NEES_BLOCKS), "error_over_sigma": e / sig}


def _nees_summary(nees: np.ndarray, band: tuple[float, float], block: str = "",
                  variant: str = "") -> dict[str, float]:
    """``nees{block}_mean{variant}``, ``..._median...``, ``..._fraction_in_band...`` of a per-frame NEES."""
    return {f"nees{block}_mean{variant}": float(np.mean(nees)), f"nees{block}_median{variant}": float(np.median(nees)),
            f"nees{block}_fraction_in_band{variant}": float(np.mean((nees >= band[0]) & (nees <= band[1])))}


def make_mono_estimator(name: str, cfg: VislamExperimentConfig, init: StaticInit) -> Estimator:
    if name == "msckf":
        from app.vislam.msckf import Msckf

        return Msckf(name, cfg.noise, cfg.msckf, init)
    from app.vislam.vio_smoothers import ImuOnly, VioBatch, VioFixedLag, VioIsam2

    cls = {"imu_only": ImuOnly, "vio_isam2": VioIsam2, "vio_fixed_lag": VioFixedLag, "vio_batch": VioBatch}[name]
    return cls(name, cfg.noise, cfg.vio, init)


class MonoStages:
    """load / estimate / ground_truth / evaluate / plot of :class:`app.vislam.pipeline.VislamPipeline` for
    dataset kind euroc_eqvio."""

    def __init__(self, pipeline) -> None:
        self.p = pipeline
        self.cfg: VislamExperimentConfig = pipeline.cfg
        # per-frame NEES of evaluate, for the plots: name -> {"pose", "position", "attitude"}
        self.nees_series: dict[str, dict[str, np.ndarray]] = {}

    def load(self) -> MonoViData:
        d: EurocEqvioDatasetConfig = self.cfg.dataset
        seq = load_eqvio(resolve_measurements(d.path, self.p.data_root))
        if d.max_frames:
            seq = seq.truncated(min(d.max_frames, seq.num_frames))
        gt = load_euroc_ground_truth(self.p.data_root / d.ground_truth) if d.ground_truth else ViGroundTruth()
        g = self.cfg.gtsam.gravity_mps2
        if d.initial_state == "ground_truth":
            if gt.T_w_i is None:
                raise DataError("dataset.ground_truth", "initial_state ground_truth needs a ground-truth file")
            init = ground_truth_init(seq, gt, g)
        else:
            init = static_start_init(seq, d.still_s, g, d.init_accel_bias)
        seq = dataclasses.replace(seq, info={**seq.info, "initial_state": d.initial_state, "static_init": init.info})
        self.p.log.info("dataset %s: %d frames, %d IMU samples; initial state %s", seq.name, seq.num_frames,
                        len(seq.raw_imu.stamps_s), d.initial_state)
        return MonoViData(seq, gt, init)

    def estimate(self, data: MonoViData) -> list[EstimatorResult]:
        """Each estimator from the one initial state, on the measurements only."""
        results = []
        for name in self.cfg.estimators:
            est = make_mono_estimator(name, self.cfg, data.init)
            with progress(data.sequence.num_frames, name) as advance:
                r = self.p.guarded(name, est.kind, lambda: run_estimator(est, data.sequence, on_step=advance))
            if r is None:
                continue
            r.extra["noise"] = est.noise_used()
            self.p.log.info("%s: %.2f s", name, r.runtime_s)
            results.append(r)
        return results

    def _matched(self, data: MonoViData) -> tuple[np.ndarray, np.ndarray]:
        """(frame indices with a ground-truth row, their rows)."""
        j = match_ground_truth(data.sequence.stamps_s, data.ground_truth)
        k = np.nonzero(j >= 0)[0]
        return k, j[k]

    def ground_truth(self, data: MonoViData):
        if data.ground_truth.T_w_i is None:
            return None
        _, j = self._matched(data)
        return data.ground_truth.stamps_s[j], data.ground_truth.T_w_i[j]

    def evaluate(self, data: MonoViData, results: list[EstimatorResult]) -> dict[str, Any]:
        seq, gt = data.sequence, data.ground_truth
        out: dict[str, Any] = {}
        has_gt = gt.T_w_i is not None
        if has_gt:
            kk, jj = self._matched(data)
            gt_T = gt.T_w_i[jj]
        band, band3 = nees_band(POSE_DOF, 1), nees_band(BLOCK_DOF, 1)
        for r in results:
            m: dict[str, Any] = {"kind": r.kind, "runtime_s": r.runtime_s, "step_ms": step_stats(r.step_s),
                                 "step_ms_mean": float(1e3 * np.mean(r.step_s)) if len(r.step_s) else None,
                                 **real_time_ratios(r.step_s, seq.stamps_s),
                                 "step_unit": r.step_unit, "finish_s": r.finish_s,
                                 "ate_rmse_m": None, "ate_yaw_aligned_rmse_m": None, "nees_mean": None}
            if has_gt:
                a = ate(r.stamps_s, r.poses, gt.stamps_s[jj], gt_T)
                m["ate_rmse_m"], m["ate_max_m"] = a["rmse_m"], a["max_m"]
                # the ATE flag and the ground-truth coverage (flags when low), as in the other families
                annotate_scoring(m, a, len(r.poses), len(gt.T_w_i))
                if np.all(np.isfinite(r.poses[kk])):
                    m["ate_yaw_aligned_rmse_m"], T_al = yaw_aligned_ate(r.poses[kk], gt_T)
                    if r.pose_covs is not None:
                        covs = r.pose_covs[kk]
                        an = anchored_pose_nees(r.poses[kk], gt_T, covs)
                        self.nees_series[r.name] = {k: an[k] for k in ("pose", *NEES_BLOCKS)}
                        m.update(_nees_summary(an["pose"], band))
                        m["nees_dof"], m["nees_band_95"], m["nees_gauge"] = POSE_DOF, list(band), NEES_GAUGE
                        for block in NEES_BLOCKS:
                            m.update(_nees_summary(an[block], band3, block=f"_{block}"))
                        m["nees_block_dof"], m["nees_block_band_95"] = BLOCK_DOF, list(band3)
                        m["nees_error_over_sigma_rms"] = np.sqrt(np.mean(an["error_over_sigma"] ** 2, axis=0)).tolist()
                        # the same NEES against the whole-trajectory yaw-aligned ground truth, for comparison
                        gt_est = inv_se3(T_al)[None] @ gt_T  # ground truth in the estimate's world
                        m.update(_nees_summary(right_nees(r.poses[kk], gt_est, covs), band, variant="_yaw_aligned"))
                rpe = rpe_per_second(r.stamps_s, r.poses, gt.stamps_s[jj], gt_T)
                m["rpe_trans_rmse_m_per_s"], m["rpe_rot_rmse_deg_per_s"] = rpe["trans_rmse_m_per_s"], rpe["rot_rmse_deg_per_s"]
                m.update(self._bias_check(r, gt, int(jj[-1])))
            kf = r.extra.get("keyframe_indices")
            if kf is not None and len(r.step_s):  # a keyframe step (solver update) vs an IMU-only frame
                is_kf = np.zeros(len(r.step_s), dtype=bool)
                is_kf[np.asarray(kf, dtype=int)] = True
                m["keyframe_step_ms"] = step_stats(r.step_s[is_kf])
                m["other_frame_step_ms"] = step_stats(r.step_s[~is_kf])
            m.update({k: v for k, v in r.extra.items()
                      if k not in ("noise", "keyframe_indices") and isinstance(v, (int, float, str, bool, list))})
            m["noise"] = r.extra["noise"]
            out[r.name] = m
        notes = ["Every estimator starts from one initial state: " + (
                 "static start (IMU of the first dataset.still_s seconds: gyro bias, gravity direction; yaw 0, "
                 "position 0, velocity 0)" if self.cfg.dataset.initial_state == "static_start"
                 else "GROUND TRUTH at frame 0 (dataset.initial_state: ground_truth, a diagnosis option)"),
                 "ate_rmse_m: SE(3)-aligned (evo Umeyama); ate_yaw_aligned_rmse_m: rotation about gravity + "
                 "translation only, fitted over the whole trajectory (also the trajectory figure's alignment).",
                 "nees_mean: pose NEES (6 dof, body-frame [v; w], band at 95 %) against the ground truth anchored "
                 "at frame 0 (rotation about gravity + translation putting its first pose on the estimate's "
                 "position and yaw; roll and pitch not moved): the estimators' gauge, their covariances are "
                 "relative to frame 0. nees_position_* / nees_attitude_*: its translation and rotation blocks "
                 "(3 dof each, marginal covariance blocks). nees_mean_yaw_aligned: against the whole-trajectory "
                 "yaw-aligned ground truth instead (adds the alignment residual at the start), for comparison.",
                 "step_ms: each frame's step (IMU integration, and on keyframes the vision factors and solver "
                 "update; vio_batch: its periodic LM solves)."]
        dataset = {**seq.info, "ground_truth": gt.info or None}
        return {"experiment": self.cfg.experiment, "family": "vislam", "dataset": dataset, "estimators": out,
                "notes": notes}

    @staticmethod
    def _bias_check(r: EstimatorResult, gt: ViGroundTruth, j: int) -> dict[str, Any]:
        out: dict[str, Any] = {"gt_accel_bias_mps2": gt.accel_bias_mps2[j].tolist(),
                               "gt_gyro_bias_radps": gt.gyro_bias_radps[j].tolist()}
        for part, gtb in (("accel", gt.accel_bias_mps2[j]), ("gyro", gt.gyro_bias_radps[j])):
            unit = "mps2" if part == "accel" else "radps"
            # the smoothers' final_*; the filter's keys have no prefix
            est = r.extra.get(f"final_{part}_bias_{unit}", r.extra.get(f"{part}_bias_{unit}"))
            sig = r.extra.get(f"final_{part}_bias_sigma_{unit}", r.extra.get(f"{part}_bias_sigma_{unit}"))
            if est is None:
                continue
            err = np.asarray(est) - gtb
            out[f"{part}_bias_error_{unit}"] = err.tolist()
            if sig is not None:
                z = np.abs(err) / np.asarray(sig)
                out[f"{part}_bias_error_sigmas"] = z.tolist()
                out[f"{part}_bias_error_sigmas_max"] = float(np.max(z))  # the worst axis: the headline's column
                out[f"{part}_bias_within_2sigma"] = bool(np.all(z <= BIAS_SIGMAS))
        return out

    def plot(self, data: MonoViData, results: list[EstimatorResult], metrics: dict[str, Any]) -> None:
        from app.core.figures import imu_bias_figure, nees_figure, new_figure, step_time_figure, trajectory_and_altitude

        if not results:
            return
        seq, gt = data.sequence, data.ground_truth
        t0 = seq.stamps_s[0]
        self.p.run_folder.add_plot(
            step_time_figure({r.name: r.step_s for r in results}, "frame",
                             f"{seq.name}: wall-clock time of every frame's step", frame_period_ms(seq.stamps_s)),
            "vio_step_times", "Milliseconds of every frame's step per estimator (log scale; keyframe steps are the "
            "peaks), median and p95 in the legend; dashed: the camera period (real time)")
        if gt.T_w_i is None:
            return
        kk, jj = self._matched(data)
        gt_T = gt.T_w_i[jj]
        t = seq.stamps_s[kk] - t0
        items = []
        for r in results:
            if not np.all(np.isfinite(r.poses[kk])):
                continue
            _, T = yaw_aligned_ate(r.poses[kk], gt_T)
            p = r.poses[kk][:, :3, 3] @ T[:3, :3].T + T[:3, 3]
            if r.kind == "imu_only":  # tens of metres off: clipped to the ground truth's extent
                span = np.ptp(gt_T[:, :3, 3], axis=0).max()
                keep = np.linalg.norm(p - gt_T[:, :3, 3], axis=1) < span
                p = np.where(keep[:, None], p, np.nan)
            items.append((r.name, t, p))
        fig = trajectory_and_altitude(items, (t, gt_T[:, :3, 3]), f"{seq.name}: estimates yaw-aligned to the "
                                      "ground truth")
        self.p.run_folder.add_plot(fig, "vio_trajectories", "Top view and altitude (z over time), yaw-aligned to "
                                   "the ground truth (imu_only clipped where it leaves the room)")
        if self.nees_series:
            def curves(block: str) -> dict[str, tuple[np.ndarray, np.ndarray]]:
                return {name: (t[: len(s[block])], s[block]) for name, s in self.nees_series.items()}

            fig = nees_figure(curves("pose"), POSE_DOF, 1, "t [s]", f"{seq.name}: pose NEES against the ground "
                              "truth anchored at frame 0 (6 dof, body frame)")
            self.p.run_folder.add_plot(fig, "vio_nees", "Pose NEES per frame against the ground truth anchored at "
                                       "frame 0 (the estimators' gauge: yaw and position of the first pose), its "
                                       f"expected value {POSE_DOF} and the chi-square 95 % band (6 dof, one run)")
            for block in NEES_BLOCKS:
                fig = nees_figure(curves(block), BLOCK_DOF, 1, "t [s]", f"{seq.name}: {block} block of the pose "
                                  "NEES (3 dof, ground truth anchored at frame 0)")
                self.p.run_folder.add_plot(fig, f"vio_nees_{block}", f"The {block} block of the pose NEES per frame "
                                           f"(3 dof, its marginal covariance), expected value {BLOCK_DOF} and the "
                                           "chi-square 95 % band")
        if gt.accel_bias_mps2 is not None:
            span = (gt.stamps_s >= t0 - GT_MATCH_TOL_S) & (gt.stamps_s <= seq.stamps_s[-1] + GT_MATCH_TOL_S)
            ref = {"accel": (gt.stamps_s[span] - t0, gt.accel_bias_mps2[span]),
                   "gyro": (gt.stamps_s[span] - t0, gt.gyro_bias_radps[span])}
            tracks = {r.name: final_bias_tracks(r, r.stamps_s[-1] - t0) for r in results}
            tracks = {n: tr for n, tr in tracks.items() if tr}
            if tracks:
                fig = imu_bias_figure(ref, tracks, f"{seq.name}: IMU biases, estimates ±{BIAS_SIGMAS:g} σ vs "
                                      "ground truth")
                self.p.run_folder.add_plot(fig, "vio_bias_time", "IMU biases per axis over time: the ground truth "
                                           f"(dashed) and each estimator's bias with ±{BIAS_SIGMAS:g} σ: msckf "
                                           "per frame, the smoothers per keyframe (vio_isam2 / vio_batch: the final "
                                           "estimate; vio_fixed_lag: each keyframe's estimate when it left the "
                                           "window; sigmas: vio_isam2 / vio_batch with vio.compute_covariances, "
                                           "none for vio_fixed_lag); imu_only keeps the static-start bias, no sigma "
                                           "(one marker)")
        est = metrics["estimators"]
        rows = [(n, e) for n, e in est.items() if "gyro_bias_error_sigmas" in e and "accel_bias_error_sigmas" in e]
        if rows:
            fig = new_figure(figsize=(9, 3.5))
            axes = fig.subplots(1, 2)
            for ax, part in zip(axes, ("accel", "gyro")):
                for i, (name, e) in enumerate(rows):
                    ax.bar(np.arange(3) + 0.8 * i / len(rows), e[f"{part}_bias_error_sigmas"], 0.8 / len(rows),
                           label=name)
                ax.axhline(BIAS_SIGMAS, color="k", ls="--", lw=1)
                ax.set_xticks(np.arange(3) + 0.4 - 0.4 / len(rows), ["x", "y", "z"])
                ax.set_title(f"{part} bias |est - gt| / sigma at the end")
            axes[0].legend(fontsize=7)
            fig.tight_layout()
            self.p.run_folder.add_plot(fig, "vio_biases", "Final IMU bias errors against the ground truth in "
                                       "sigmas (dashed: the 2 sigma target)")


def frame_period_ms(stamps_s: np.ndarray) -> float | None:
    """The median spacing of the frame stamps [ms] (the sensor period real time allows per frame)."""
    d = np.diff(np.asarray(stamps_s, dtype=float))
    return float(1e3 * np.median(d)) if len(d) else None


def real_time_ratios(step_s: np.ndarray, stamps_s: np.ndarray) -> dict[str, float | None]:
    """Step time over the frame period: ``step_median_over_period`` and ``step_p95_over_period`` (< 1: the
    median / p95 frame is processed within the camera period), and ``frame_period_ms``."""
    period = frame_period_ms(stamps_s)
    if period is None or not len(step_s):
        return {"frame_period_ms": period, "step_median_over_period": None, "step_p95_over_period": None}
    s = step_stats(step_s)
    return {"frame_period_ms": period, "step_median_over_period": s["median"] / period,
            "step_p95_over_period": s["p95"] / period}


def final_bias_tracks(r: EstimatorResult, t_s: float) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """The IMU biases an estimator records as tracks for :func:`app.core.figures.imu_bias_figure`: its
    ``extra["bias_history"]`` (per frame / keyframe, sigmas or None) where it has one, its stamps shifted so
    that the result's last stamp falls at ``t_s``; else the final biases (the smoothers' ``final_*`` keys, the
    filter's unprefixed ones) as single-sample tracks at ``t_s``; empty when it records none."""
    out = {}
    hist = r.extra.get("bias_history")
    for part, unit in (("accel", "mps2"), ("gyro", "radps")):
        if hist is not None and hist.get(f"{part}_{unit}") is not None and len(hist["t_s"]):
            sig = hist.get(f"{part}_sigma_{unit}")
            out[part] = (np.asarray(hist["t_s"], dtype=float) - (r.stamps_s[-1] - t_s),
                         np.asarray(hist[f"{part}_{unit}"], dtype=float),
                         None if sig is None else np.asarray(sig, dtype=float))
            continue
        est = r.extra.get(f"final_{part}_bias_{unit}", r.extra.get(f"{part}_bias_{unit}"))
        sig = r.extra.get(f"final_{part}_bias_sigma_{unit}", r.extra.get(f"{part}_bias_sigma_{unit}"))
        if est is not None:
            out[part] = (np.array([t_s]), np.asarray(est, dtype=float)[None],
                         None if sig is None else np.asarray(sig, dtype=float)[None])
    return out

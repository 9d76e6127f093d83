"""Visual-inertial SLAM pipeline: dead reckoning / visual mapping / VI-SLAM EKF vs GTSAM iSAM2, batch and
fixed-lag smoothing."""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.vislam.config import Ece276aDatasetConfig, EurocEqvioDatasetConfig, VislamExperimentConfig
from app.vislam.data.ece276a import load_ece276a, load_kitti_ground_truth
from app.vislam.data.sequence import ViGroundTruth, VISequence
from app.vislam.data.simulator import simulate
from app.core.errors import ConfigError, DataError
from app.core.estimator import Estimator, EstimatorResult, run_estimator
from app.vislam.ekf import DeadReckoning, ViSlamEkf, VisualMapping
from app.vislam.smoothers import ViBatch, ViFixedLag, ViIsam2
from app.vislam.vio_pipeline import frame_period_ms, real_time_ratios, yaw_aligned_ate
from app.core.ground_truth import annotate_scoring
from app.core.consistency import nees_band
from app.core.trajectory_metrics import (NO_MEASUREMENTS_USED, add_flag, ate, equals_dead_reckoning, rpe_per_second,
                                         step_stats)
from app.core.pipeline import Pipeline
from app.core.progress import progress
from app.core.run_folder import se3_to_tum_line
from factors.se3 import inv_se3, log_se3

POSE_DOF = 6
PLOT_MAX_COLUMNS = 3  # trajectories_landmarks grid: readable on a laptop screen


@dataclass
class ViData:
    """A loaded dataset: the measurements the estimators get, and the ground truth only evaluation sees."""

    sequence: VISequence
    ground_truth: ViGroundTruth


def twist_from_interval_end(seq: VISequence) -> VISequence:
    """The sequence whose frame-k twist is the stored sample of frame k+1 (``dataset.twist_sample: end``): the
    motion from frame k to k+1 is then the one measured at the end of that interval. The last frame keeps its
    own sample (no interval starts there, so no estimator applies it)."""
    v, w = seq.linear_velocity_mps, seq.angular_velocity_radps
    return dataclasses.replace(seq, linear_velocity_mps=np.concatenate([v[1:], v[-1:]]),
                               angular_velocity_radps=np.concatenate([w[1:], w[-1:]]),
                               info={**seq.info, "twist_sample": "end (frame k+1's sample drives k -> k+1)"})


def load_ece276a_sequence(d: Ece276aDatasetConfig, data_root) -> VISequence:
    """The measurements of an ECE 276A dataset section (its ``twist_sample`` and ``max_frames`` applied, in that
    order: a truncated sequence's last interval still uses the sample after it); no ground truth."""
    seq = load_ece276a(Path(data_root) / d.path, d.extrinsic, d.extrinsic_translation)
    if d.twist_sample == "end":
        seq = twist_from_interval_end(seq)
    return seq.truncated(min(d.max_frames, seq.num_frames)) if d.max_frames else seq


def load_vislam_dataset(cfg: VislamExperimentConfig, data_root) -> ViData:
    d = cfg.dataset
    if isinstance(d, Ece276aDatasetConfig):
        seq = load_ece276a_sequence(d, data_root)
        gt = load_kitti_ground_truth(seq, data_root / d.ground_truth) if d.ground_truth else ViGroundTruth()
        return ViData(seq, gt)
    return ViData(*simulate(d, cfg.seed, data_root))


def make_estimator(name: str, cfg: VislamExperimentConfig) -> Estimator:
    """The estimator ``name`` configured by the config sections themselves (noise, ekf, gtsam)."""
    n, e, g, mf, tr = cfg.noise, cfg.ekf, cfg.gtsam, cfg.max_features_per_frame, cfg.tracks
    if name == "dead_reckoning":
        return DeadReckoning(name, n)
    if name == "visual_mapping":
        return VisualMapping(name, n, e)
    if name == "ekf_vislam":
        return ViSlamEkf(name, n, e, mf, tr)
    cls = {"isam2": ViIsam2, "batch": ViBatch, "fixed_lag": ViFixedLag}[name.removesuffix("_preint")]
    return cls(name, n, g, mf, name.endswith("_preint"), tr)


def pose_nees(poses: np.ndarray, gt: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """NEES of the body-frame pose error log(T_gt^-1 T_est) = [v; w] with (N,6,6) covariances."""
    e = np.array([log_se3(inv_se3(g) @ p) for p, g in zip(poses, gt)])
    return np.einsum("ni,ni->n", e, np.linalg.solve(covs, e[:, :, None])[:, :, 0])


def ground_truth_in_estimate_world(seq: VISequence, gt: ViGroundTruth) -> tuple[np.ndarray, np.ndarray | None]:
    """Ground-truth poses (and landmarks) in the estimators' world: the frame in which the IMU pose of
    frame 0 is ``seq.T_w_i0`` (their gauge). Identity when T_w_i0 is the true first pose."""
    if gt.stamps_s[0] != seq.stamps_s[0]:
        raise DataError("ground truth", f"first pose at {gt.stamps_s[0]} s, the sequence starts at "
                        f"{seq.stamps_s[0]} s: the gauge (frame 0) cannot be matched")
    G = seq.T_w_i0 @ inv_se3(gt.T_w_i[0])
    T = G[None] @ gt.T_w_i
    L = None if gt.landmarks_w is None else gt.landmarks_w @ G[:3, :3].T + G[:3, 3]
    return T, L


def _noise_text(v) -> str:
    """A noise value of the notes: 'none', a number, or a list of numbers (noise.nonholonomic_sigma_mps)."""
    if v is None:
        return "none"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(f"{x:g}" for x in v) + "]"
    return f"{v:g}"


def final_pose_tum(T_w_i: np.ndarray) -> list[float]:
    """``[x, y, z, qx, qy, qz, qw]`` of one pose (the TUM line without its stamp, full precision)."""
    return [float(v) for v in se3_to_tum_line(0.0, T_w_i).split()[1:]]


class VislamPipeline(Pipeline):
    cfg: VislamExperimentConfig

    @classmethod
    def check_inputs(cls, cfg: VislamExperimentConfig, data_root) -> None:
        if isinstance(cfg.dataset, EurocEqvioDatasetConfig):
            from app.vislam.vio_pipeline import check_mono_inputs

            check_mono_inputs(cfg, data_root)

    def _mono(self):
        if not hasattr(self, "_mono_stages"):
            from app.vislam.vio_pipeline import MonoStages

            self._mono_stages = MonoStages(self)
        return self._mono_stages

    def load(self):
        if isinstance(self.cfg.dataset, EurocEqvioDatasetConfig):
            return self._mono().load()
        return self._load_stereo()

    def estimate(self, data) -> list[EstimatorResult]:
        if isinstance(self.cfg.dataset, EurocEqvioDatasetConfig):
            return self._mono().estimate(data)
        return self._estimate_stereo(data)

    def ground_truth(self, data):
        if isinstance(self.cfg.dataset, EurocEqvioDatasetConfig):
            return self._mono().ground_truth(data)
        return self._ground_truth_stereo(data)

    def evaluate(self, data, results: list[EstimatorResult]) -> dict[str, Any]:
        if isinstance(self.cfg.dataset, EurocEqvioDatasetConfig):
            return self._mono().evaluate(data, results)
        return self._evaluate_stereo(data, results)

    def plot(self, data, results: list[EstimatorResult], metrics: dict[str, Any]) -> None:
        if isinstance(self.cfg.dataset, EurocEqvioDatasetConfig):
            return self._mono().plot(data, results, metrics)
        return self._plot_stereo(data, results, metrics)

    def _load_stereo(self) -> ViData:
        data = load_vislam_dataset(self.cfg, self.data_root)
        seq = data.sequence
        needs_imu = any(n.endswith("_preint") for n in self.cfg.estimators)
        if needs_imu and seq.raw_imu is None:
            raise ConfigError("key 'estimators': the *_preint estimators need raw IMU (dataset kind 'vi_sim')")
        if needs_imu and not seq.world_z_up:
            raise ConfigError("key 'dataset.initial_pose': the *_preint estimators need the gravity direction at "
                              "frame 0; set it to 'ground_truth' (the simulated data has no other source)")
        self.log.info("dataset %s: %d frames, %d landmarks, %s", seq.name, seq.num_frames, seq.num_landmarks,
                      seq.info.get("extrinsic", ""))
        return data

    def _estimate_stereo(self, data: ViData) -> list[EstimatorResult]:
        """Each configured estimator on the measurements only (never the ground truth)."""
        seq = data.sequence
        results = []
        for name in self.cfg.estimators:
            est = make_estimator(name, self.cfg)
            with progress(seq.num_frames, name) as advance:
                # a singular or diverged estimator is recorded as failed; the others' results are kept
                r = self.guarded(name, est.kind, lambda: run_estimator(est, seq, on_step=advance))
            if r is None:
                continue
            r.extra["noise"] = est.noise_used()
            self.log.info("%s: %.2f s", name, r.runtime_s)
            results.append(r)
        return results

    def _ground_truth_stereo(self, data: ViData):
        gt = data.ground_truth
        return None if gt.T_w_i is None else (gt.stamps_s, ground_truth_in_estimate_world(data.sequence, gt)[0])

    def _evaluate_stereo(self, data: ViData, results: list[EstimatorResult]) -> dict[str, Any]:
        seq, gt = data.sequence, data.ground_truth
        gt_T = gt_L = None
        if gt.T_w_i is not None:
            gt_T, gt_L = ground_truth_in_estimate_world(seq, gt)
        out: dict[str, Any] = {}
        notes = ["step_ms: one step call per frame for every estimator (a filter's predict + update, an "
                 "incremental smoother's update, the batch smoother's factor bookkeeping); finish_s: the work "
                 "done once at the end (batch LM solve, marginals); iteration_ms: the batch LM's iterations "
                 "inside finish.",
                 f"initial pose: {seq.info.get('initial_pose', '')}"]
        if gt.accel_bias_mps2 is not None:
            notes.append("IMU biases: the data has ground-truth biases, but no stereo estimator records its bias "
                         "estimate (the *_preint graphs estimate them without exporting them): no bias figure.")
        band = nees_band(POSE_DOF, 1)
        dead_reckoning = next((r for r in results if r.kind == DeadReckoning.kind), None)
        for r in results:
            m: dict[str, Any] = {"kind": r.kind, "runtime_s": r.runtime_s, "step_ms": step_stats(r.step_s),
                                 "step_unit": r.step_unit, "finish_s": r.finish_s,
                                 **real_time_ratios(r.step_s, seq.stamps_s),
                                 "final_pose": final_pose_tum(r.poses[-1]),
                                 "landmarks": len(r.landmarks), "ate_rmse_m": None, "ate_max_m": None,
                                 "rpe_trans_rmse_m_per_s": None, "rpe_rot_rmse_deg_per_s": None, "rpe_pairs": None,
                                 "landmark_rmse_m": None, "landmark_median_error_m": None, "nees_mean": None,
                                 "nees_dof": None}
            a = None
            if gt_T is not None:
                n = len(gt_T)
                a = ate(r.stamps_s[:n], r.poses[:n], gt.stamps_s, gt_T)
                m["ate_rmse_m"] = a["rmse_m"]
                m["ate_max_m"] = a["max_m"]
                rpe = rpe_per_second(r.stamps_s[:n], r.poses[:n], gt.stamps_s, gt_T)
                m["rpe_trans_rmse_m_per_s"] = rpe["trans_rmse_m_per_s"]  # top level, as the RGB-D family
                m["rpe_rot_rmse_deg_per_s"] = rpe["rot_rmse_deg_per_s"]
                m["rpe_pairs"] = rpe["pairs"]
                if seq.world_z_up and np.all(np.isfinite(r.poses[:n])):
                    # gravity along the world z: the 4-DoF (yaw + translation) alignment of the VIO runs
                    m["ate_yaw_aligned_rmse_m"] = yaw_aligned_ate(r.poses[:n], gt_T[:len(r.poses)])[0]
                if r.pose_covs is not None:
                    nees = pose_nees(r.poses[:n], gt_T, r.pose_covs[:n])
                    m["nees_mean"] = float(np.mean(nees))
                    m["nees_dof"] = POSE_DOF
                    m["nees_band_95"] = list(band)
                    m["nees_fraction_in_band"] = float(np.mean((nees >= band[0]) & (nees <= band[1])))
            # ATE flag (tracking lost / alignment failed) and ground-truth coverage, as every family records them
            annotate_scoring(m, a, len(r.poses), 0 if gt_T is None else len(gt_T))
            if r.kind != DeadReckoning.kind and not r.landmarks:
                # a visual estimator with no landmark used no camera measurement: its result is dead
                # reckoning (features all -1 / NaN, every observation gated), which must not pass as its own
                add_flag(m, NO_MEASUREMENTS_USED, f"0 landmarks from {seq.info.get('observations', 'the')} "
                         "observations: no camera measurement was used, the result is dead reckoning")
            elif r.kind not in (DeadReckoning.kind, VisualMapping.kind) and dead_reckoning is not None \
                    and equals_dead_reckoning(r.poses, dead_reckoning.poses):
                # landmarks, but no weight: every pose is the dead-reckoned one (e.g. noise.sigma_px 1e300);
                # visual_mapping keeps the dead-reckoned poses by design (its measurements map landmarks)
                add_flag(m, NO_MEASUREMENTS_USED, f"{len(r.landmarks)} landmarks, but every position equals "
                         f"{dead_reckoning.name}'s: the camera measurements had no weight")
            if gt_L is not None and r.landmarks:
                ids = np.array(sorted(r.landmarks))
                est = np.array([r.landmarks[i] for i in ids])
                err = np.linalg.norm(est - gt_L[ids], axis=1)
                m["landmark_rmse_m"] = float(np.sqrt(np.mean(err**2)))
                m["landmark_median_error_m"] = float(np.median(err))
            if "iteration_ms" in r.extra:  # batch LM: its iterations inside finish
                m["iteration_ms"] = step_stats(1e-3 * np.asarray(r.extra["iteration_ms"], dtype=float))
            m.update({k: v for k, v in r.extra.items()
                      if k not in ("iteration_ms", "noise") and isinstance(v, (int, float, str, bool, list))})
            m["noise"] = r.extra["noise"]  # the noise values this estimator used (sigmas, densities)
            notes.append(f"{r.name} noise: " + ", ".join(f"{k} {_noise_text(v)}" for k, v in r.extra["noise"].items()))
            out[r.name] = m
        dataset = {**seq.info, "ground_truth": gt.info or None}
        return {"experiment": self.cfg.experiment, "family": "vislam", "dataset": dataset, "estimators": out,
                "notes": notes}

    def _plot_stereo(self, data: ViData, results: list[EstimatorResult], metrics: dict[str, Any]) -> None:
        from app.core.figures import new_figure

        gt_T = None
        if data.ground_truth.T_w_i is not None:
            gt_T = ground_truth_in_estimate_world(data.sequence, data.ground_truth)[0]
        ncols = min(PLOT_MAX_COLUMNS, len(results))
        nrows = -(-len(results) // ncols)
        fig = new_figure(figsize=(4.5 * ncols, 4.0 * nrows))
        axes = fig.subplots(nrows, ncols, squeeze=False)
        for ax in axes.ravel()[len(results):]:
            ax.set_visible(False)
        for ax, r in zip(axes.ravel(), results):
            if r.landmarks:
                L = np.array(list(r.landmarks.values()))
                ax.scatter(L[:, 0], L[:, 1], s=1, c="tab:green", label="landmarks")
            if gt_T is not None:
                ax.plot(gt_T[:, 0, 3], gt_T[:, 1, 3], "k--", lw=1, label="ground truth")
            ax.plot(r.poses[:, 0, 3], r.poses[:, 1, 3], "r", lw=1.5, label=r.name)
            ax.set_title(r.name)
            ax.set_xlabel("x [m]")
            ax.set_ylabel("y [m]")
            ax.set_aspect("equal", adjustable="datalim")
            ax.legend(fontsize=7)
        fig.tight_layout()
        self.run_folder.add_plot(fig, "trajectories_landmarks", "Trajectories and landmarks, top view (estimators' world)")
        fig = new_figure(figsize=(7, 6))
        ax = fig.subplots()
        if gt_T is not None:
            ax.plot(gt_T[:, 0, 3], gt_T[:, 1, 3], "k--", lw=1, label="ground truth")
        for r in results:
            ax.plot(r.poses[:, 0, 3], r.poses[:, 1, 3], lw=1.2, label=r.name)
        ax.axis("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.legend(fontsize=8)
        self.run_folder.add_plot(fig, "trajectories_superimposed", "All estimators superimposed (top view)")
        from app.core.figures import error_coloured_trajectories, nees_figure, step_time_figure, trajectory_and_altitude

        seq = data.sequence
        t0 = seq.stamps_s[0]
        self.run_folder.add_plot(
            step_time_figure({r.name: r.step_s for r in results}, "frame", f"{seq.name}: wall-clock time of every "
                             "frame's step", frame_period_ms(seq.stamps_s)),
            "step_times", "Milliseconds of every frame's step per estimator (log scale), median and p95 in the "
            "legend; dashed: the camera period (real time)")
        self.run_folder.add_plot(
            trajectory_and_altitude([(r.name, r.stamps_s - t0, r.poses[:, :3, 3]) for r in results],
                                    None if gt_T is None else (data.ground_truth.stamps_s - t0, gt_T[:, :3, 3]),
                                    f"{seq.name}: estimators' world, no alignment"),
            "trajectories_altitude", "Top view and altitude (z over time) of every estimator and the ground truth "
            "(estimators' world: the frame-0 gauge, no alignment)")
        if gt_T is None:
            return

        n = len(gt_T)
        items = [(r.name, r.poses[:n, :2, 3], np.linalg.norm(r.poses[:n, :3, 3] - gt_T[:len(r.poses), :3, 3], axis=1))
                 for r in results]
        fig = error_coloured_trajectories(items, gt_T[:, :2, 3], "x [m]", "y [m]",
                                          f"{data.sequence.name}: trajectories coloured by 3-D position error "
                                          "(estimators' world, no alignment)")
        self.run_folder.add_plot(fig, "trajectory_error", "Each estimator's trajectory (top view) coloured by its "
                                 "3-D position error against ground truth at every frame (one colour scale, metres; "
                                 "no alignment: every estimator shares the frame-0 gauge)")
        t0 = data.sequence.stamps_s[0]
        curves = {}
        for r in results:
            if r.pose_covs is None:
                continue
            m = min(n, len(r.pose_covs))
            ok = np.all(np.isfinite(r.pose_covs[:m].reshape(m, -1)), axis=1)
            ok[0] = False  # frame 0: the gauge (no error, a prior covariance)
            if ok.any():
                curves[r.name] = (r.stamps_s[:m][ok] - t0, pose_nees(r.poses[:m][ok], gt_T[:m][ok], r.pose_covs[:m][ok]))
        if curves:
            fig = nees_figure(curves, POSE_DOF, 1, "time [s]", f"{data.sequence.name}: pose NEES (6-DoF, body frame)")
            self.run_folder.add_plot(fig, "nees", "Pose NEES of every estimator with pose covariances (one run), its "
                                     f"expected value {POSE_DOF} and the chi-square 95 % band")

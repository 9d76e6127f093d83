"""RGB-D pipeline: TUM-format sequence (real or rendered) -> direct VO, pose-graph SLAM, Open3D peer ->
ATE / RPE / keyframe NEES.

Loading splits the sequence into what the estimators receive (:class:`~app.rgbd.measurements.RgbdFrames`:
stamps, intrinsics, images) and the ground truth, which only evaluation (and, when
``initialise_from_ground_truth`` is set, the start pose) sees. Each estimator runs through
:func:`app.core.estimator.run_estimator`, which times it: ``step_ms`` per frame, frame decoding apart
(``read_ms``), the final solve as ``finish_s``; ``fps`` = frames / ``runtime_s`` is end to end.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.core.consistency import se3_left_nees
from app.core.estimator import Estimator, EstimatorResult, run_estimator
from app.core.figures import new_figure
from app.core.pipeline import Pipeline
from app.core.ground_truth import annotate_scoring
from app.core.progress import progress
from app.core.trajectory_metrics import as_se3, ate, rpe_per_second, step_stats
from app.rgbd.config import RgbdExperimentConfig, SyntheticDatasetConfig
from app.rgbd.frontend.alignment import warm_up
from app.rgbd.frontend.tracker import DirectVO
from app.rgbd.measurements import RgbdFrames, RgbdGroundTruth, split_ground_truth
from app.rgbd.open3d_peer import Open3DOdometry, Open3DOdometryConfig
from app.rgbd.render import existing_render_matches, frame_stamps, orbit_trajectory, render_sequence
from app.rgbd.slam_estimator import (
    PoseGraphEstimatorConfig,
    PoseGraphSLAM,
    export_map_to_run,
    pose_graph_notes,
)
from app.rgbd.tum import TumDatasetConfig, load_tum_sequence, matrices_to_tum, read_tum_trajectory

BUILTIN_ORBIT = "builtin:orbit"
MIN_SCORED_POSES = 3  # an SE(3)-aligned ATE needs at least 3 matched poses (evo's Umeyama fit)


@dataclass
class RgbdData:
    frames: RgbdFrames  # what the estimators receive
    ground_truth: RgbdGroundTruth  # evaluation only
    info: dict[str, Any]  # the loader's description of the sequence (metrics.json "dataset")
    render_info: dict[str, Any] | None = None

    @property
    def gt_stamps_s(self) -> np.ndarray:
        return self.ground_truth.stamps_s

    @property
    def gt_T_w_c(self) -> np.ndarray:
        return self.ground_truth.T_w_c


def make_rgbd_estimator(est_cfg: Any, exp: RgbdExperimentConfig, T_w_c0: np.ndarray | None = None) -> Estimator:
    """The estimator of one config section, with the experiment's keyframe policy unless it has its own;
    ``T_w_c0`` = its first pose (None: identity)."""
    kf = exp.keyframes_for(est_cfg)
    cfg = est_cfg.model_copy(update={"keyframes": kf})
    if isinstance(est_cfg, Open3DOdometryConfig):
        return Open3DOdometry(cfg, T_w_c0=T_w_c0)
    if isinstance(est_cfg, PoseGraphEstimatorConfig):
        return PoseGraphSLAM(cfg, T_w_c0=T_w_c0)
    return DirectVO(cfg, T_w_c0=T_w_c0)


def start_pose(cfg: RgbdExperimentConfig, gt: RgbdGroundTruth) -> np.ndarray | None:
    """The estimators' first pose: the ground truth at the first frame with ``initialise_from_ground_truth``
    (if the first frame has one), else None (identity)."""
    if cfg.initialise_from_ground_truth and gt.first_frame:
        return np.array(gt.T_w_c[0], dtype=float)
    return None


def synthetic_tum_config(ds: SyntheticDatasetConfig, folder: Path, K: np.ndarray) -> TumDatasetConfig:
    """How a rendered sequence in ``folder`` (intrinsics ``K``) is loaded: the frame selection of ``ds``."""
    K = np.asarray(K, dtype=float)
    return TumDatasetConfig(path=str(Path(folder).resolve()), camera="custom", fx=K[0, 0], fy=K[1, 1],
                            cx=K[0, 2], cy=K[1, 2], depth_scale=ds.render.depth_scale,
                            max_time_diff_s=ds.max_time_diff_s, start=ds.start, max_frames=ds.max_frames,
                            stride=ds.stride)


def _trajectory(ds: SyntheticDatasetConfig, data_root: Path) -> tuple[np.ndarray, str]:
    if ds.trajectory == BUILTIN_ORBIT:
        return orbit_trajectory(), BUILTIN_ORBIT
    p = Path(ds.trajectory)
    p = p if p.is_absolute() else data_root / p
    return read_tum_trajectory(p), str(p)


def prepare_synthetic(ds: SyntheticDatasetConfig, data_root: Path, run_cache: Path, log) -> tuple[Path, dict]:
    """Render (or re-use) the sequence; the folder appears only when complete (temp folder + rename)."""
    traj, source = _trajectory(ds, data_root)
    h = ds.render.config_hash(traj)
    base = Path(ds.cache_dir) if ds.cache_dir is not None else run_cache
    out = base / f"render_{h[:16]}"
    if existing_render_matches(out, ds.render, traj):
        log.info("re-using render %s (config hash %s)", out, h[:16])
        return out, json.loads((out / "render.json").read_text())
    tmp = base / f".render_{h[:16]}.tmp-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    n = len(frame_stamps(traj, ds.render))
    try:
        with progress(n, "render") as advance:
            info = render_sequence(traj, tmp, ds.render, on_step=advance, source=source, log=log.info)
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    return out, info


ROTATION_ORTHO_TOL = 1e-3  # |R R^T - I| beyond this is not a rotation (a diverged estimate)


def _drop_invalid(r: EstimatorResult, log) -> EstimatorResult:
    """A diverged estimator may return NaN/inf poses or non-rotations: keep the valid poses and say so."""
    poses = np.asarray(r.poses, dtype=float)
    ok = np.isfinite(poses).all(axis=(1, 2))
    R = np.where(ok[:, None, None], poses[:, :3, :3], np.eye(3))
    ok &= np.abs(R @ np.swapaxes(R, 1, 2) - np.eye(3)).max(axis=(1, 2)) < ROTATION_ORTHO_TOL
    ok &= np.linalg.det(R) > 0
    r.extra["invalid_poses"] = int((~ok).sum())
    if ok.all():
        return r
    first = int(np.argmin(ok))
    log.warning("%s: %d invalid (non-finite or non-rotation) poses, first at frame %d (t=%.6f): dropped "
                "from the trajectory and the metrics", r.name, int((~ok).sum()), first, float(r.stamps_s[first]))
    r.extra["first_invalid_frame"] = first
    r.stamps_s, r.poses = np.asarray(r.stamps_s)[ok], poses[ok]
    if r.pose_covs is not None:
        r.pose_covs = np.asarray(r.pose_covs)[ok]
    return r


def keyframe_nees(r: EstimatorResult, gt_stamps_s: np.ndarray, gt_T_w_c: np.ndarray) -> dict[str, Any] | None:
    """NEES of the keyframe poses that carry a marginal covariance (pose graph with ``pgo.marginals``).

    The graph's gauge is its first keyframe (fixed by a prior), so ground truth is expressed in the
    estimate's frame through that keyframe: ``T_gt'_k = T_est_g T_gt_g^-1 T_gt_k``, and the gauge itself
    is left out. Keyframe errors are correlated along the chain, so the mean is compared with its
    expectation (6, the pose's dof), not with an independent-samples chi-square band.
    """
    if r.pose_covs is None:
        return None
    covs = np.asarray(r.pose_covs, dtype=float)
    has = np.isfinite(covs).all(axis=(1, 2))
    gt_index = {float(t): n for n, t in enumerate(np.asarray(gt_stamps_s, dtype=float))}
    idx = [k for k in np.flatnonzero(has) if float(r.stamps_s[k]) in gt_index]
    if len(idx) < 2:
        return None
    g, rest = idx[0], idx[1:]
    gt = np.asarray(gt_T_w_c, dtype=float)[[gt_index[float(r.stamps_s[k])] for k in idx]]
    gt_in_est = r.poses[g] @ np.linalg.inv(gt[0]) @ gt[1:]
    nees = se3_left_nees(r.poses[rest], gt_in_est, covs[rest])
    return {"nees_mean": float(nees.mean()), "nees_median": float(np.median(nees)),
            "nees_dof": 6, "nees_poses": len(rest), "nees_of": "keyframes (pose-graph marginals, gauge excluded)"}


class RgbdPipeline(Pipeline):
    cfg: RgbdExperimentConfig

    def load(self) -> RgbdData:
        ds = self.cfg.dataset
        info = None
        if isinstance(ds, SyntheticDatasetConfig):
            folder, info = prepare_synthetic(ds, self.data_root, self.run_folder.path / "cache", self.log)
            tum = synthetic_tum_config(ds, folder, np.asarray(info["K"], dtype=float))
        else:
            tum = ds
        seq = load_tum_sequence(tum, self.data_root)
        frames, gt = split_ground_truth(seq)
        self.log.info("sequence %s: %d frames, %d with ground truth", seq.name, len(frames), len(gt))
        return RgbdData(frames, gt, dict(seq.info), info)

    def estimate(self, data: RgbdData) -> list[EstimatorResult]:
        """Every estimator on the same frames; none of them sees the ground truth, except the start pose
        with ``initialise_from_ground_truth``."""
        frames = data.frames
        T0 = start_pose(self.cfg, data.ground_truth)
        if self.cfg.initialise_from_ground_truth and T0 is None:
            self.log.warning("initialise_from_ground_truth: the first frame has no ground-truth pose; "
                             "estimates start at the identity")
        self._initialised_from_ground_truth = T0 is not None
        estimators = [make_rgbd_estimator(c, self.cfg, T0) for c in self.cfg.estimators]
        self._jit_warmup_s = None
        if any(isinstance(e, (DirectVO, PoseGraphSLAM)) for e in estimators):
            # load the alignment's numba kernels once, outside every estimator's clock (a per-process
            # cost, not a per-frame one)
            self._jit_warmup_s = warm_up()
        results = []
        for est in estimators:
            with progress(len(frames), est.name) as advance:
                # lost frames are NaN until _drop_invalid, so only the error / exception is checked here
                r = self.guarded(est.name, est.kind, lambda: run_estimator(est, frames, on_step=advance),
                                 finite_poses=False)
            if r is None:
                continue
            self.log.info("%s: %d frames in %.2f s (steps %.2f s, reading %.2f s, finish %.2f s)", r.name,
                          len(r.stamps_s), r.runtime_s, float(np.sum(r.step_s)), float(np.sum(r.read_s)),
                          r.finish_s)
            if isinstance(est, PoseGraphSLAM) and est.cfg.export_map:
                r.extra["map"] = export_map_to_run(frames, est, self.run_folder.path, est.cfg)
                self.log.info("%s: map %s", r.name, r.extra["map"])
            results.append(_drop_invalid(r, self.log))
        return results

    def evaluate(self, data: RgbdData, results: list[EstimatorResult]) -> dict[str, Any]:

        estimators: dict[str, Any] = {}
        self._aligned: dict[str, dict[str, np.ndarray]] = {}
        for r in results:
            m: dict[str, Any] = {
                "kind": r.kind,
                "runtime_s": r.runtime_s,
                "frames": len(r.step_s),
                "fps": len(r.step_s) / r.runtime_s if r.runtime_s > 0 else None,
                "step_ms": step_stats(r.step_s),
                "step_unit": r.step_unit,
                "read_ms": step_stats(r.read_s),
                "tracking_s": float(np.sum(r.step_s)),
                "reading_s": float(np.sum(r.read_s)),
                "finish_s": r.finish_s,
                "final_pose": matrices_to_tum([0.0], r.poses[-1:])[0, 1:].tolist() if len(r.poses) else None,
                "ate_rmse_m": None,
                "rpe_trans_rmse_m_per_s": None,
                "rpe_rot_rmse_deg_per_s": None,
                "nees_mean": None,  # defined for pose graphs with pgo.marginals (keyframe NEES)
            }
            a = None
            if len(data.gt_stamps_s) >= MIN_SCORED_POSES and len(r.poses) >= MIN_SCORED_POSES:
                a = ate(r.stamps_s, r.poses, data.gt_stamps_s, data.gt_T_w_c, align="se3")
                rpe = rpe_per_second(r.stamps_s, r.poses, data.gt_stamps_s, data.gt_T_w_c)
                diverged = r.extra.get("invalid_poses", 0) > 0
                # a diverged estimate has no ATE: the valid-only figure would flatter it
                m.update({"ate_rmse_m": None if diverged else a["rmse_m"], "ate_max_m": a["max_m"],
                          "ate_rmse_valid_only_m": a["rmse_m"], "ate_matched_poses": a["matched_poses"],
                          "rpe_trans_rmse_m_per_s": None if diverged else rpe["trans_rmse_m_per_s"],
                          "rpe_rot_rmse_deg_per_s": None if diverged else rpe["rot_rmse_deg_per_s"],
                          "rpe_pairs": rpe["pairs"]})
                self._aligned[r.name] = {"est": a["aligned_positions"], "ref": a["ref_positions"]}
                consistency = keyframe_nees(r, data.gt_stamps_s, data.gt_T_w_c)
                if consistency is not None and not diverged:
                    m.update(consistency)
            # ATE flag (tracking lost / alignment failed) and ground-truth coverage, as every family records them
            annotate_scoring(m, a, len(r.poses), int(data.info.get("groundtruth_poses") or 0))
            m.update({k: v for k, v in r.extra.items() if k != "keyframe_indices"})
            estimators[r.name] = m
        dataset = dict(data.info)
        dataset["name"] = data.frames.name
        dataset["ground_truth_frames"] = len(data.gt_stamps_s)
        if data.render_info is not None:
            dataset["render"] = {k: data.render_info[k] for k in ("config_hash", "frames", "timing", "source_trajectory")}
        initialised = start_pose(self.cfg, data.ground_truth) is not None
        out = {"experiment": self.cfg.experiment, "family": "rgbd", "dataset": dataset,
               "initialised_from_ground_truth": initialised, "jit_warmup_s": getattr(self, "_jit_warmup_s", None),
               "estimators": estimators}
        notes = [
            "step_ms: one step call per frame (pyramid + alignment for the direct VO and the pose graphs' "
            "tracking, image conversion + odometry for Open3D); read_ms: decoding that frame's images, "
            "outside step_ms; finish_s: work done once at the end (the pose graphs' loop closure and "
            "optimisation); fps = frames / runtime_s (all of it). The alignment's numba kernels are loaded "
            "once before the estimators (jit_warmup_s), outside every estimator's time.",
        ]
        if len(data.gt_stamps_s) < MIN_SCORED_POSES:
            msg = (f"no ground truth to score against ({len(data.gt_stamps_s)} ground-truth poses; the folder has no "
                   "groundtruth.txt or none of its poses): ATE, RPE and NEES are not computed")
            self.log.warning(msg)
            notes.append(msg)
        if initialised:
            notes.append("initialise_from_ground_truth: every estimate starts at the ground-truth pose of the "
                         "first frame (the only ground truth the estimators received); ATE / RPE do not "
                         "depend on it (SE(3) alignment, relative poses).")
        notes += pose_graph_notes(estimators)
        out["notes"] = notes
        return out

    def plot(self, data: RgbdData, results: list[EstimatorResult], metrics: dict[str, Any]) -> None:
        for r in results:  # TSDF maps of the estimators configured to export one
            mp = r.extra.get("map")
            if mp:
                self.run_folder.add_plot(self.run_folder.path / mp["top_view_png"], f"{r.name}_map_top",
                                         f"{r.name}: TSDF map of {mp['frames_integrated']} keyframes at the "
                                         "optimised poses, top view, trajectory in red")
                self.run_folder.add_artifact_note(mp["mesh_ply"], f"{r.name}: TSDF mesh ({mp['vertices']} "
                                                  f"vertices, {mp['triangles']} triangles)")
                self.run_folder.add_artifact_note(mp["cloud_ply"], f"{r.name}: coloured point cloud "
                                                  f"({mp['points']} points)")
        if not self.cfg.plots.trajectories or len(data.gt_stamps_s) < 2:
            return
        gt = data.gt_T_w_c[:, :3, 3]
        spread = gt.max(0) - gt.min(0)
        ax_i = np.argsort(spread)[::-1][:2]  # "top view": the two axes of largest extent
        names = "xyz"
        fig = new_figure(figsize=(6.5, 6))
        ax = fig.subplots()
        ax.plot(gt[:, ax_i[0]], gt[:, ax_i[1]], "k-", lw=2, label="ground truth")
        for r in results:
            p = self._aligned.get(r.name, {}).get("est", np.asarray(r.poses)[:, :3, 3])
            ate_v = metrics["estimators"][r.name]["ate_rmse_m"]
            lab = f"{r.name}" + (f" (ATE {100 * ate_v:.1f} cm)" if ate_v is not None else "")
            ax.plot(p[:, ax_i[0]], p[:, ax_i[1]], "-", lw=1.2, label=lab)
        ax.set_xlabel(f"{names[ax_i[0]]} [m]")
        ax.set_ylabel(f"{names[ax_i[1]]} [m]")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(f"{data.frames.name}: trajectories (SE(3)-aligned to ground truth)")
        self.run_folder.add_plot(fig, "trajectory_top", "Top view (two axes of largest extent), estimates "
                                 "SE(3)-aligned to the ground truth")
        items = [(r.name, al["est"][:, ax_i], np.linalg.norm(al["est"] - al["ref"], axis=1))
                 for r in results if (al := self._aligned.get(r.name)) is not None and len(al["est"])]
        if items:
            from app.core.figures import error_coloured_trajectories

            fig = error_coloured_trajectories(items, gt[:, ax_i], f"{names[ax_i[0]]} [m]", f"{names[ax_i[1]]} [m]",
                                              f"{data.frames.name}: trajectories coloured by position error "
                                              "(SE(3)-aligned)")
            self.run_folder.add_plot(fig, "trajectory_error", "Each estimator's trajectory (top view) coloured by "
                                     "its position error against ground truth at every matched frame after the "
                                     "SE(3) alignment of its ATE (one colour scale, metres)")
        fig = new_figure(figsize=(8, 7))
        axs = fig.subplots(3, 1, sharex=True)
        t0 = data.gt_stamps_s[0]
        for k in range(3):
            axs[k].plot(data.gt_stamps_s - t0, gt[:, k], "k-", lw=2, label="ground truth")
            for r in results:
                al = self._aligned.get(r.name)
                if al is None:
                    continue
                # the aligned positions are those matched to ground truth, in frame order
                ts = r.stamps_s[np.isin(np.round(r.stamps_s, 6), np.round(data.gt_stamps_s, 6))]
                if len(ts) == len(al["est"]):
                    axs[k].plot(ts - t0, al["est"][:, k], "-", lw=1.2, label=r.name)
            axs[k].set_ylabel(f"{names[k]} [m]")
            axs[k].grid(alpha=0.3)
        axs[0].legend(fontsize=8)
        axs[-1].set_xlabel("time [s]")
        self.run_folder.add_plot(fig, "trajectory_xyz", "Position vs time (estimates SE(3)-aligned)")

    def write_trajectories(self, data: RgbdData, results: list[EstimatorResult]) -> None:
        """Every trajectory, plus each estimator's keyframes as ``<name>_keyframes.tum`` (the keyframe list
        at full precision: the frames the pose graph optimises)."""
        super().write_trajectories(data, results)
        for r in results:
            idx = np.asarray(r.extra.get("keyframe_indices") or [], dtype=int)
            idx = idx[idx < r.extra.get("first_invalid_frame", len(r.stamps_s))]  # indices valid before a drop
            if len(idx):
                self.run_folder.write_trajectory_tum(f"{r.name}_keyframes", r.stamps_s[idx], as_se3(r.poses[idx]))
            if r.pose_covs is not None:
                self._write_keyframe_covariances(r)

    def _write_keyframe_covariances(self, r: EstimatorResult) -> None:
        """``trajectories/<name>_keyframe_covariances.txt``: stamp + the 36 entries (row-major) of each
        keyframe's marginal covariance, full precision."""
        covs = np.asarray(r.pose_covs, dtype=float)
        has = np.isfinite(covs).all(axis=(1, 2))
        rows = np.column_stack([np.asarray(r.stamps_s, dtype=float)[has], covs[has].reshape(-1, 36)])
        path = self.run_folder.path / "trajectories" / f"{r.name}_keyframe_covariances.txt"
        header = ("marginal covariance of each keyframe pose T_w_c (world-frame left perturbation "
                  "T = exp(e^) T_est, e = [v (m); w (rad)]): stamp_s then the 6x6 matrix row-major")
        tmp = path.with_suffix(".txt.tmp")
        np.savetxt(tmp, rows, fmt="%.17g", header=header)
        os.replace(tmp, path)

    def ground_truth(self, data: RgbdData):
        if len(data.ground_truth) == 0:
            return None
        return data.gt_stamps_s, data.gt_T_w_c

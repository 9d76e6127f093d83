"""RGB-D odometry pipeline: TUM-format sequence (real or rendered) -> direct VO + Open3D peer -> ATE/RPE."""
from __future__ import annotations

import inspect
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np  # noqa: E402

from app.rgbd.config import RgbdExperimentConfig, SyntheticDatasetConfig  # noqa: E402
from app.rgbd.tum import (  # noqa: E402
    TumDatasetConfig,
    TumSequence,
    load_tum_sequence,
    matrices_to_tum,
    read_tum_trajectory,
)
from app.core.figures import new_figure  # noqa: E402
from app.core.errors import ConfigError  # noqa: E402
from app.core.estimator import Estimator, EstimatorResult  # noqa: E402
from app.rgbd.open3d_peer import Open3DOdometry, Open3DOdometryConfig  # noqa: E402
from app.rgbd.slam_estimator import (  # noqa: E402 (issue 4: pose-graph SLAM)
    PoseGraphEstimatorConfig,
    PoseGraphSLAM,
    export_map_to_run,
    pose_graph_notes,
    register_vo,
)
from app.core.consistency import se3_left_nees  # noqa: E402
from app.core.trajectory_metrics import as_se3, ate, rpe_per_second, step_stats  # noqa: E402
from app.core.pipeline import Pipeline  # noqa: E402
from app.core.progress import progress  # noqa: E402
from app.rgbd.frontend.tracker import DirectVO  # noqa: E402
from app.rgbd.render import existing_render_matches, orbit_trajectory, render_sequence  # noqa: E402

BUILTIN_ORBIT = "builtin:orbit"


@dataclass
class RgbdData:
    sequence: TumSequence
    gt_stamps_s: np.ndarray  # frame stamps with a ground-truth pose
    gt_T_w_c: np.ndarray  # (M, 4, 4)
    render_info: dict[str, Any] | None = None


def make_rgbd_estimator(est_cfg: Any, exp: RgbdExperimentConfig) -> Estimator:
    kf = exp.keyframes_for(est_cfg)
    if isinstance(est_cfg, Open3DOdometryConfig):
        return Open3DOdometry(est_cfg.model_copy(update={"keyframes": kf}))
    if isinstance(est_cfg, PoseGraphEstimatorConfig):
        return PoseGraphSLAM(est_cfg.model_copy(update={"keyframes": kf}))
    return DirectVO(est_cfg.model_copy(update={"keyframes": kf}))


def _trajectory(ds: SyntheticDatasetConfig, data_root: Path) -> tuple[np.ndarray, str]:
    if ds.trajectory == BUILTIN_ORBIT:
        return orbit_trajectory(), BUILTIN_ORBIT
    p = Path(ds.trajectory)
    p = p if p.is_absolute() else data_root / p
    return read_tum_trajectory(p), str(p)


def prepare_synthetic(ds: SyntheticDatasetConfig, data_root: Path, run_cache: Path, log) -> tuple[Path, dict]:
    """Render (or re-use) the sequence; the folder appears only when complete (temp folder + rename)."""
    import json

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
    from app.rgbd.render import frame_stamps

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
            K = info["K"]
            tum = TumDatasetConfig(path=str(folder.resolve()), camera="custom", fx=K[0][0], fy=K[1][1],
                                   cx=K[0][2], cy=K[1][2], depth_scale=ds.render.depth_scale,
                                   max_time_diff_s=ds.max_time_diff_s, start=ds.start,
                                   max_frames=ds.max_frames, stride=ds.stride)
        else:
            tum = ds
        seq = load_tum_sequence(tum, self.data_root)
        T, ok = seq.gt_T_w_c()
        self.log.info("sequence %s: %d frames, %d with ground truth", seq.name, len(seq), int(ok.sum()))
        return RgbdData(seq, seq.stamps_s[ok], T[ok], info)

    def estimate(self, data: RgbdData) -> list[EstimatorResult]:
        seq = data.sequence
        T0 = None
        if self.cfg.initialise_from_ground_truth and len(data.gt_stamps_s) and data.gt_stamps_s[0] == seq.stamps_s[0]:
            T0 = data.gt_T_w_c[0]
        results = []
        vo_cache: dict = {}  # one DirectVO run per frontend setting, shared by the pose-graph estimators
        for est_cfg in self.cfg.estimators:
            est = make_rgbd_estimator(est_cfg, self.cfg)
            kwargs = {"T_w_c0": T0} if "T_w_c0" in inspect.signature(est.run).parameters else {}
            if isinstance(est, PoseGraphSLAM):
                kwargs["vo_cache"] = vo_cache
            with progress(len(seq), est_cfg.name) as advance:
                r = est.run(seq, on_step=advance, **kwargs)
            self.log.info("%s: %d frames in %.2f s", r.name, len(r.stamps_s), r.runtime_s)
            register_vo(vo_cache, est, r, T0)  # a plain DirectVO run is offered to the pose graphs
            if isinstance(est, PoseGraphSLAM) and est.cfg.export_map:
                r.extra["map"] = export_map_to_run(seq, est, self.run_folder.path, est.cfg)
                self.log.info("%s: map %s", r.name, r.extra["map"])
            results.append(_drop_invalid(r, self.log))
        return results

    def evaluate(self, data: RgbdData, results: list[EstimatorResult]) -> dict[str, Any]:
        seq = data.sequence
        estimators: dict[str, Any] = {}
        self._aligned: dict[str, dict[str, np.ndarray]] = {}
        for r in results:
            m: dict[str, Any] = {
                "kind": r.kind,
                "runtime_s": r.runtime_s,
                "frames": len(r.step_s),
                "fps": len(r.step_s) / r.runtime_s if r.runtime_s > 0 else None,
                "step_ms": step_stats(r.step_s),
                "final_pose": matrices_to_tum([0.0], r.poses[-1:])[0, 1:].tolist() if len(r.poses) else None,
                "ate_rmse_m": None,
                "rpe_trans_rmse_m_per_s": None,
                "rpe_rot_rmse_deg_per_s": None,
                "nees_mean": None,  # defined for pose graphs with pgo.marginals (keyframe NEES)
            }
            if len(data.gt_stamps_s) >= 3 and len(r.poses) >= 3:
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
            m.update({k: v for k, v in r.extra.items() if k != "keyframe_indices"})
            estimators[r.name] = m
        dataset = dict(seq.info)
        dataset["name"] = seq.name
        dataset["ground_truth_frames"] = len(data.gt_stamps_s)
        if data.render_info is not None:
            dataset["render"] = {k: data.render_info[k] for k in ("config_hash", "frames", "timing", "source_trajectory")}
        out = {"experiment": self.cfg.experiment, "family": "rgbd", "dataset": dataset, "estimators": estimators}
        notes = pose_graph_notes(estimators)
        if notes:
            out["notes"] = notes
        return out

    def plot(self, data: RgbdData, results: list[EstimatorResult], metrics: dict[str, Any]) -> None:
        for r in results:  # TSDF maps of the estimators configured to export one (issue 4)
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
        ax.set_title(f"{data.sequence.name}: trajectories (SE(3)-aligned to ground truth)")
        self.run_folder.add_plot(fig, "trajectory_top", "Top view (two axes of largest extent), estimates "
                                 "SE(3)-aligned to the ground truth")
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
        if len(data.gt_stamps_s) == 0:
            return None
        return data.gt_stamps_s, data.gt_T_w_c

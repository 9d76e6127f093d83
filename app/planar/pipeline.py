"""Planar landmark SLAM pipeline: EKF-SLAM vs GTSAM batch / iSAM2 on identical measurements."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from app.planar.config import PlanarEstimatorConfig, PlanarExperimentConfig
from app.planar.sequence import PlanarGroundTruth, PlanarSequence
from app.planar.data import load_planar_dataset
from app.core.estimator import Estimator, EstimatorResult, run_estimator
from app.core.consistency import nees_band, planar_pose_nees
from app.core.trajectory_metrics import ate, step_stats
from app.core.pipeline import Pipeline, require_paths
from app.core.run_folder import safe_component
from app.core.progress import progress
from app.planar.plots import video_frame_indices

POSE_DOF = 3
# per-step / per-iteration arrays: too large for metrics.json, or summarised into their own key
EXTRA_SKIP = {"online_poses", "iteration_ms"}


def make_planar_estimator(cfg: PlanarEstimatorConfig, exp: PlanarExperimentConfig,
                          snapshot_indices: np.ndarray | None = None) -> Estimator:
    """Build an estimator from its config and the experiment's one noise section (nothing else: no
    ground truth); ``snapshot_indices``: pose indices where the EKF keeps landmark snapshots (video)."""
    if cfg.kind == "ekf":
        from app.planar.ekf import PlanarEKF

        return PlanarEKF(cfg.name, cfg, exp.noise, snapshot_indices=snapshot_indices)
    from app.planar.smoothers import PlanarGtsamBatch, PlanarGtsamISAM2

    if cfg.kind == "gtsam_batch":
        return PlanarGtsamBatch(cfg.name, cfg, exp.noise)
    if cfg.kind == "gtsam_isam2":
        return PlanarGtsamISAM2(cfg.name, cfg, exp.noise)
    raise ValueError(f"unknown planar estimator kind {cfg.kind!r}")


@dataclass
class PlanarData:
    """One entry per Monte Carlo run (seed, seed+1, ...): the measurements estimators receive and,
    kept apart, the ground truth only evaluation and plots read."""

    sequences: list[PlanarSequence]
    truths: list[PlanarGroundTruth]
    seeds: list[int]


class PlanarPipeline(Pipeline):
    cfg: PlanarExperimentConfig

    def load(self) -> PlanarData:
        cfg = self.cfg
        runs = cfg.monte_carlo.runs  # > 1 only for the simulator (the config rejects it otherwise)
        seeds = [cfg.seed + k for k in range(runs)]
        loaded = [load_planar_dataset(cfg.dataset, self.data_root, cfg.noise, s) for s in seeds]
        seqs = [seq for seq, _ in loaded]
        s0 = seqs[0]
        self.log.info("dataset %s: %d steps, %d landmarks, %d runs", s0.name, s0.num_steps,
                      len(s0.landmark_ids), runs)
        return PlanarData(seqs, [truth for _, truth in loaded], seeds)

    def estimate(self, data: PlanarData) -> list[EstimatorResult]:
        results = []
        video_est = self._video_estimator_name()
        # iSAM2 estimators run before the batch smoothers that start from an iSAM2 pass (which reuse theirs);
        # results stay in config order
        order = sorted(self.cfg.estimators, key=lambda e: e.kind == "gtsam_batch" and e.init == "isam2")
        for k, seq in enumerate(data.sequences):
            done: list[EstimatorResult] = []
            for ecfg in order:
                snaps = None
                if k == 0 and ecfg.name == video_est:
                    out = self.cfg.output
                    snaps = video_frame_indices(seq.num_steps + 1, out.video_stride, out.video_max_frames)
                label = ecfg.name if len(data.sequences) == 1 else f"{ecfg.name} (seed {data.seeds[k]})"
                name = ecfg.name if k == 0 else f"{ecfg.name}_seed{data.seeds[k]}"

                def run(ecfg=ecfg, snaps=snaps, label=label, seq=seq, done=done) -> EstimatorResult:
                    est = make_planar_estimator(ecfg, self.cfg, snaps)
                    if ecfg.kind == "gtsam_batch":  # init: isam2 reuses an iSAM2 estimator's pass of this sequence
                        from app.planar.smoothers import reusable_init_pass

                        est.use_init_pass(reusable_init_pass(ecfg, done))
                    with progress(seq.num_steps, label) as advance:
                        return run_estimator(est, seq, on_step=advance)

                # an estimator that fails on this input (singular marginals, overflow) is recorded as
                # failed; the others go on
                r = self.guarded(name, ecfg.kind, run)
                if r is None:
                    continue
                r.extra["estimator"] = ecfg.name
                r.extra["run_index"] = k
                r.name = name
                self.log.info("%s: %.3f s", r.name, r.runtime_s)
                if r.extra.get("init_reused_from"):
                    self.log.info("%s: started from the iSAM2 pass of %s (not run again)", r.name,
                                  r.extra["init_reused_from"])
                done.append(r)
            rank = {e.name: i for i, e in enumerate(self.cfg.estimators)}
            results += sorted(done, key=lambda r: rank[r.extra["estimator"]])
        return results

    def _video_estimator_name(self) -> str | None:
        if not self.cfg.output.video:
            return None
        ekfs = [e.name for e in self.cfg.estimators if e.kind == "ekf"]
        return ekfs[0] if ekfs else self.cfg.estimators[0].name

    def evaluate(self, data: PlanarData, results: list[EstimatorResult]) -> dict[str, Any]:
        s0 = data.sequences[0]
        by_est: dict[str, list[EstimatorResult]] = {}
        for r in results:
            by_est.setdefault(r.extra["estimator"], []).append(r)
        runs = len(data.sequences)
        graphs = [smoothing_graph(seq, self.cfg) for seq in data.sequences]
        objective = {id(r): smoothing_objective(graphs[r.extra["run_index"]], r) for r in results}
        reference = _reference_name(self.cfg, by_est, objective)
        ref_run0 = by_est[reference][0] if reference else None
        estimators: dict[str, Any] = {}
        nees_curves: dict[str, np.ndarray] = {}
        for name, rs in by_est.items():
            per_run = [_run_metrics(r, data.sequences[r.extra["run_index"]].stamps_s,
                                    data.truths[r.extra["run_index"]], ref_run0) for r in rs]
            for m, r in zip(per_run, rs):
                m["graph_error"] = objective[id(r)]
            r0 = rs[0]
            entry: dict[str, Any] = {
                "kind": r0.kind,
                "runtime_s": float(np.mean([r.runtime_s for r in rs])),
                "finish_s": float(np.mean([r.finish_s for r in rs])),
                "step_ms": step_stats(np.concatenate([r.step_s for r in rs])),
                "step_unit": r0.step_unit,
                "final_pose": [float(v) for v in r0.poses[-1]],
                "final_landmarks": {str(i): [float(v) for v in p] for i, p in sorted(r0.landmarks.items())},
                "noise": self.cfg.noise.model_dump(mode="json"),  # what this estimator was given
            }
            if "iteration_ms" in r0.extra:  # batch solvers: LM iterations inside finish, pooled over runs
                entry["iteration_ms"] = step_stats(
                    1e-3 * np.concatenate([np.asarray(r.extra["iteration_ms"], dtype=float) for r in rs]))
            for key in ("ate_rmse_m", "ate_rmse_aligned_m", "landmark_rmse_m", "nees_mean", "graph_error",
                        "landmark_rms_diff_to_reference_m", "pose_rms_diff_to_reference_m"):
                vals = [m[key] for m in per_run if m.get(key) is not None]
                entry[key] = float(np.mean(vals)) if vals else None
            flagged = [m for m in per_run if m.get("ate_flag")]
            if flagged:
                entry["ate_flag"], entry["ate_flag_reason"] = flagged[0]["ate_flag"], flagged[0]["ate_flag_reason"]
                entry["ate_flagged_runs"] = len(flagged)
                self.log.warning("%s: ATE null in %d of %d runs (%s: %s)", name, len(flagged), runs,
                                 flagged[0]["ate_flag"], flagged[0]["ate_flag_reason"])
            if runs > 1:
                entry["ate_rmse_m_std"] = _std([m.get("ate_rmse_m") for m in per_run])
                entry["per_run"] = per_run
            curves = [m.pop("_nees_curve") for m in per_run if m.get("_nees_curve") is not None]
            for m in per_run:
                m.pop("_nees_curve", None)
            if curves and len(curves) == runs:
                avg = np.mean(np.stack(curves), axis=0)
                lo, hi = nees_band(POSE_DOF, runs)
                nees_curves[name] = avg
                entry["nees_band_95"] = [lo, hi]
                entry["nees_fraction_in_band"] = float(np.mean((avg >= lo) & (avg <= hi)))
            entry.update({k: v for k, v in r0.extra.items()
                          if k not in EXTRA_SKIP and k not in ("estimator", "run_index")})
            estimators[name] = entry
        self._nees_curves = nees_curves
        t0 = data.truths[0]
        dataset = dict(s0.info)
        dataset.update(t0.info)
        dataset.update({"name": s0.name, "steps": s0.num_steps, "landmarks": len(s0.landmark_ids),
                        "ground_truth_poses": t0.poses is not None,
                        "ground_truth_landmarks": t0.landmarks is not None,
                        "monte_carlo_runs": runs, "seeds": data.seeds,
                        "reference_estimator": reference})
        notes = [
            "EKF poses are filtered (each estimated from data up to its step); smoother poses are the "
            "final smoothed estimates of every step. NEES uses each estimator's own pose covariance in "
            "world-additive (x, y, theta) coordinates.",
            "ate_rmse_m: no alignment (all estimators share the known initial pose as gauge: "
            f"{s0.info.get('initial_pose', 'the sequence initial pose')}); "
            "ate_rmse_aligned_m: SE(3) Umeyama alignment without scale (evo).",
            "step_ms: one step call (predict + update; an iSAM2 update; the batch smoother's factor "
            "bookkeeping) for every estimator; finish_s: the work done once at the end (batch LM solve, "
            "marginals); iteration_ms: the batch LM's iterations inside finish.",
            "noise used by every estimator (config section noise, variances): motion_var "
            f"{list(self.cfg.noise.motion_var)}, meas_var {list(self.cfg.noise.meas_var)}, prior_var "
            f"{list(self.cfg.noise.prior_var)}.",
        ]
        notes.append("graph_error: the smoothing objective 1/2 sum ||r||^2_Sigma of the full factor graph "
                     "(same measurements, same noise) evaluated at each estimator's final poses and landmarks "
                     "— lower explains the data better; the EKF's filtered poses are not expected to minimise it.")
        if reference:
            notes.append(f"*_diff_to_reference_m: RMS difference to '{reference}' (the smoother with the lowest "
                         "graph_error): map and trajectory agreement.")
        return {"experiment": self.cfg.experiment, "family": "planar", "dataset": dataset,
                "estimators": estimators, "notes": notes}

    def plot(self, data: PlanarData, results: list[EstimatorResult], metrics: dict[str, Any]) -> None:
        from app.planar import plots as planar_plots  # noqa: PLC0415 (matplotlib only when plotting)

        s0, t0 = data.sequences[0], data.truths[0]
        run0 = [r for r in results if r.extra["run_index"] == 0]
        plots = self.run_folder.plots_dir
        self.run_folder.add_plot(planar_plots.plot_planar_overlay(s0, t0, run0, plots / "overlay.png"),
                                 "overlay", "Trajectories and landmark maps of every estimator "
                                 "(95 % landmark ellipses)" + (" against ground truth" if t0.poses is not None else ""))
        err = planar_plots.plot_planar_errors(s0, t0, run0, plots / "errors.png")
        if err is not None:
            self.run_folder.add_plot(err, "errors", "Position and heading error vs step (first run)")
        if t0.poses is not None and run0:
            from app.core.figures import error_coloured_trajectories

            n_gt = len(t0.poses)
            items = [(r.name, r.poses[:n_gt, :2], np.linalg.norm(r.poses[:n_gt, :2] - t0.poses[:len(r.poses), :2], axis=1))
                     for r in run0]
            fig = error_coloured_trajectories(items, t0.poses[:, :2], "x [m]", "y [m]",
                                              f"{s0.name}: trajectories coloured by position error (no alignment, "
                                              "first run)")
            self.run_folder.add_plot(fig, "trajectory_error", "Each estimator's trajectory coloured by its "
                                     "position error against ground truth at every step (one colour scale, "
                                     "metres; first run)")
        runs = len(data.sequences)
        if self._nees_curves:
            from app.core.figures import nees_figure

            curves = {name: (np.arange(1, len(c) + 1), c) for name, c in self._nees_curves.items()}
            fig = nees_figure(curves, POSE_DOF, runs, "step",
                              f"{s0.name}: pose NEES (x, y, θ) averaged over {runs} run(s)")
            self.run_folder.add_plot(fig, "nees", f"Pose NEES of every estimator averaged over {runs} Monte Carlo "
                                     f"run(s), with its expected value {POSE_DOF} and the chi-square 95 % band "
                                     f"for {runs} run(s)")
        out = self.cfg.output
        ekf = next((r for r in run0 if r.name == self._video_estimator_name()), None)
        if out.video and ekf is None:
            self.log.warning("no video: its estimator %s failed", self._video_estimator_name())
        if out.video and ekf is not None:
            mp4 = plots / f"video_{safe_component(ekf.name)}.mp4"
            frames = video_frame_indices(len(ekf.poses), out.video_stride, out.video_max_frames)
            with progress(len(frames), f"video {ekf.name}") as advance:
                planar_plots.render_planar_video(
                    s0, t0, ekf, plots / f"frames_{safe_component(ekf.name)}" if out.video_frames_png else None,
                    mp4, stride=out.video_stride,
                    max_frames=out.video_max_frames, fps=out.fps,
                    per_step_landmarks=ekf.landmark_history, on_frame=advance)
            self.run_folder.add_artifact_note(str(mp4.relative_to(self.run_folder.path)),
                                              f"{ekf.name}: state estimate with covariance ellipses per step (MP4"
                                              + ("; PNG frames beside it)" if out.video_frames_png else ")"))

    @classmethod
    def check_inputs(cls, cfg: PlanarExperimentConfig, data_root) -> None:
        """The dataset files the config names exist (before any run folder is made)."""
        ds = cfg.dataset
        paths = {f"dataset.{key}": getattr(ds, key, None) for key in ("sensor_file", "world_file", "file")}
        require_paths(data_root, {k: v for k, v in paths.items() if not (isinstance(v, str) and v.startswith("gtsam:"))})

    def ground_truth(self, data: PlanarData):
        t0 = data.truths[0]
        if t0.poses is None:
            return None
        return data.sequences[0].stamps_s, t0.poses

    def ground_truth_for(self, data: PlanarData, result: EstimatorResult):
        """Each Monte Carlo run is scored against its own ground truth (``ground_truth_seed<seed>.tum``)."""
        k = result.extra.get("run_index", 0)
        truth = data.truths[k]
        if truth.poses is None:
            return None
        stem = "ground_truth" if k == 0 else f"ground_truth_seed{data.seeds[k]}"
        return stem, data.sequences[k].stamps_s, truth.poses


def _reference_name(cfg: PlanarExperimentConfig, by_est: dict[str, list[EstimatorResult]],
                    objective: dict[int, float]) -> str | None:
    """The smoother whose first-run estimate has the lowest smoothing objective."""
    # the first run's result of each smoother that did not fail
    smoothers = [e.name for e in cfg.estimators if e.kind != "ekf" and e.name in by_est
                 and by_est[e.name][0].extra["run_index"] == 0]
    if not smoothers:
        return None
    return min(smoothers, key=lambda n: objective[id(by_est[n][0])])


def smoothing_graph(seq: PlanarSequence, cfg: PlanarExperimentConfig):
    """The full GTSAM smoothing graph of a sequence (the batch smoother's), its initial values, landmark ids."""
    from app.planar.smoothers import build_graph

    return build_graph(seq, cfg.noise)


def smoothing_objective(graph_values_ids, r: EstimatorResult) -> float:
    """``graph.error`` of the smoothing graph at the estimator's poses and final landmarks."""
    import gtsam
    from gtsam.symbol_shorthand import L, X

    graph, initial, lm_ids = graph_values_ids
    values = gtsam.Values()
    for i, p in enumerate(np.asarray(r.poses, dtype=float)):
        values.insert(X(i), gtsam.Pose2(float(p[0]), float(p[1]), float(p[2])))
    for lid in lm_ids:
        lm = r.landmarks.get(lid)
        values.insert(L(lid), initial.atPoint2(L(lid)) if lm is None else np.asarray(lm, dtype=float))
    return float(graph.error(values))


def _std(vals: list[float | None]) -> float | None:
    v = [x for x in vals if x is not None]
    return float(np.std(v, ddof=1)) if len(v) > 1 else None


def _run_metrics(r: EstimatorResult, stamps_s: np.ndarray, truth: PlanarGroundTruth,
                 ref: EstimatorResult | None) -> dict[str, Any]:
    """Per-run figures: errors against the ground truth (poses at the sequence's ``stamps_s``) and
    agreement with the reference smoother."""
    m: dict[str, Any] = {"seed_run": r.extra["run_index"], "runtime_s": r.runtime_s}
    if truth.poses is not None:
        unaligned = ate(r.stamps_s, r.poses, stamps_s, truth.poses, align="none")
        aligned = ate(r.stamps_s, r.poses, stamps_s, truth.poses, align="se3")
        m["ate_rmse_m"], m["ate_rmse_aligned_m"] = unaligned["rmse_m"], aligned["rmse_m"]
        flagged = unaligned if unaligned["flag"] else aligned
        if flagged["flag"]:  # the trajectory could not be scored: ATE null, and why
            m["ate_flag"], m["ate_flag_reason"] = flagged["flag"], flagged["flag_reason"]
        if r.pose_covs is not None and np.all(np.isfinite(r.pose_covs[1:])):
            curve = planar_pose_nees(r.poses[1:], truth.poses[1:], r.pose_covs[1:])
            m["nees_mean"] = float(np.mean(curve))
            m["_nees_curve"] = curve
    if truth.landmarks:
        common = [i for i in r.landmarks if i in truth.landmarks]
        if common:
            d = np.array([r.landmarks[i] - truth.landmarks[i] for i in common])
            m["landmark_rmse_m"] = float(np.sqrt(np.mean(np.sum(d**2, axis=1))))
    if ref is not None and ref is not r and ref.extra["run_index"] == r.extra["run_index"]:
        common = [i for i in r.landmarks if i in ref.landmarks]
        if common:
            d = np.array([r.landmarks[i] - ref.landmarks[i] for i in common])
            m["landmark_rms_diff_to_reference_m"] = float(np.sqrt(np.mean(np.sum(d**2, axis=1))))
        if len(ref.poses) == len(r.poses):
            dp = r.poses[:, :2] - ref.poses[:, :2]
            m["pose_rms_diff_to_reference_m"] = float(np.sqrt(np.mean(np.sum(dp**2, axis=1))))
    return m


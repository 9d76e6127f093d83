"""Monocular VIO on the 30 s of EuRoC V1_01_easy: ms per 20 Hz frame (median, p95, mean) of every estimator,
with its SE(3)- and yaw-aligned ATE, printed as a table.

Usage: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_vio.py [--data-root ../shared/data]
       [--set vio.keyframe_every=2 ...] [--estimators imu_only,msckf,vio_isam2]
Configured by configs/vio_euroc_v1_01.yaml (``--config``) with ``--set`` overrides, as ``slamlab run`` would;
every estimator starts from the one static-start state. Timings depend on the machine's load: the header
prints /proc/loadavg; compare estimators of one run, not runs.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from app.core.estimator import run_estimator
from app.core.trajectory_metrics import ate, step_stats
from app.experiment import load_config
from app.vislam.vio_pipeline import MonoStages, make_mono_estimator, match_ground_truth, yaw_aligned_ate

ROOT = Path(__file__).resolve().parents[1]


class _Host:
    """What MonoStages.load needs of a pipeline: config, data root, a logger."""

    def __init__(self, cfg, data_root: Path) -> None:
        import logging

        self.cfg, self.data_root, self.log = cfg, data_root, logging.getLogger("bench_vio")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data-root", type=Path, default=Path(os.environ.get("SLAMLAB_DATA", "../shared/data")))
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "vio_euroc_v1_01.yaml")
    ap.add_argument("--set", action="append", default=[], help="config override KEY=VALUE (repeatable)")
    ap.add_argument("--estimators", default=None, help="comma-separated subset of the config's estimators")
    a = ap.parse_args()
    cfg = load_config(a.config, a.set)
    names = a.estimators.split(",") if a.estimators else list(cfg.estimators)
    data = MonoStages(_Host(cfg, a.data_root)).load()
    seq, gt = data.sequence, data.ground_truth
    j = match_ground_truth(seq.stamps_s, gt)
    with open("/proc/loadavg") as fh:
        load = fh.read().split()[:3]
    print(f"{seq.name}: {seq.num_frames} frames, {len(seq.raw_imu.stamps_s)} IMU samples; load {' '.join(load)}")
    print(f"{'estimator':14s} {'median':>8s} {'p95':>8s} {'mean':>8s}  ms/frame  {'ATE SE3':>9s} {'ATE yaw':>9s}  total s")
    for name in names:
        r = run_estimator(make_mono_estimator(name, cfg, data.init), seq)
        s = step_stats(r.step_s)
        e = ate(r.stamps_s, r.poses, gt.stamps_s[j], gt.T_w_i[j])["rmse_m"]
        y = yaw_aligned_ate(r.poses, gt.T_w_i[j])[0]
        kf = r.extra.get("keyframe_indices")
        kf_med = f"  keyframe steps median {1e3 * np.median(r.step_s[np.asarray(kf, dtype=int)]):.2f}" if kf else ""
        print(f"{name:14s} {s['median']:8.2f} {s['p95']:8.2f} {1e3 * np.mean(r.step_s):8.2f}            "
              f"{e:9.4f} {y:9.4f}  {r.runtime_s:7.1f}{kf_med}")


if __name__ == "__main__":
    main()

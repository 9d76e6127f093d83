"""Monocular VIO on the 30 s of EuRoC V1_01_easy: ms per 20 Hz frame (median, p95, mean) of every estimator,
the ratio to real time (step median / p95 over the 50 ms camera period; the whole run, start + steps + finish,
over the sequence's duration), with its SE(3)- and yaw-aligned ATE, printed as a table.

Usage: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_vio.py [--data-root ../shared/data]
       [--set vio.keyframe_every=2 ...] [--estimators imu_only,msckf,vio_isam2] [--clock cpu]
Configured by configs/vio_euroc_v1_01.yaml (``--config``) with ``--set`` overrides, as ``slamlab run`` would;
every estimator starts from the one static-start state. Timings depend on the machine's load: the header
prints /proc/loadavg; compare estimators of one run, not runs. ``--clock cpu`` times with the process's CPU time
(all its threads) instead of the wall clock (whose frames include the time other processes held the cores).
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from app.core.estimator import run_estimator
from app.core.trajectory_metrics import ate, step_stats
from app.experiment import load_config
from app.vislam.vio_pipeline import (MonoStages, make_mono_estimator, match_ground_truth, real_time_ratios,
                                     yaw_aligned_ate)

ROOT = Path(__file__).resolve().parents[1]
CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}
FINISH_SHOWN_S = 0.01  # a finish (final solve, marginals) longer than this is printed beside the row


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
    ap.add_argument("--clock", choices=tuple(CLOCKS), default="wall", help="wall clock or process CPU time")
    a = ap.parse_args()
    cfg = load_config(a.config, a.set)
    names = a.estimators.split(",") if a.estimators else list(cfg.estimators)
    data = MonoStages(_Host(cfg, a.data_root)).load()
    seq, gt = data.sequence, data.ground_truth
    j = match_ground_truth(seq.stamps_s, gt)
    duration_s = float(seq.stamps_s[-1] - seq.stamps_s[0])
    period_ms = real_time_ratios(np.zeros(1), seq.stamps_s)["frame_period_ms"]
    print(f"{seq.name}: {seq.num_frames} frames over {duration_s:.1f} s (camera period {period_ms:.1f} ms), "
          f"{len(seq.raw_imu.stamps_s)} IMU samples; {a.clock} clock; load {_load()}")
    print(f"{'':14s} {'ms per frame':^26s}  {'step / period':^13s}  {'run / real time':^15s}  {'ATE [m]':^19s}")
    print(f"{'estimator':14s} {'median':>8s} {'p95':>8s} {'mean':>8s}  {'median':>6s} {'p95':>6s}  "
          f"{'total s':>7s} {'ratio':>7s}  {'SE3':>9s} {'yaw':>9s}")
    for name in names:
        r = run_estimator(make_mono_estimator(name, cfg, data.init), seq, clock=CLOCKS[a.clock])
        s = step_stats(r.step_s)
        rt = real_time_ratios(r.step_s, seq.stamps_s)
        e = ate(r.stamps_s, r.poses, gt.stamps_s[j], gt.T_w_i[j])["rmse_m"]
        y = yaw_aligned_ate(r.poses, gt.T_w_i[j])[0]
        kf = r.extra.get("keyframe_indices")
        kf_med = f"  keyframe steps median {1e3 * np.median(r.step_s[np.asarray(kf, dtype=int)]):.2f} ms" if kf else ""
        fin = f"  finish {r.finish_s:.2f} s" if r.finish_s > FINISH_SHOWN_S else ""
        print(f"{name:14s} {s['median']:8.2f} {s['p95']:8.2f} {1e3 * np.mean(r.step_s):8.2f}  "
              f"{rt['step_median_over_period']:6.3f} {rt['step_p95_over_period']:6.3f}  "
              f"{r.runtime_s:7.1f} {r.runtime_s / duration_s:7.3f}  {e:9.4f} {y:9.4f}{kf_med}{fin}")
    print(f"load at the end {_load()} (ratio < 1: faster than real time)")


def _load() -> str:
    with open("/proc/loadavg") as fh:
        return " ".join(fh.read().split()[:3])


if __name__ == "__main__":
    main()

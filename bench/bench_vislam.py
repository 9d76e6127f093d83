"""VI-SLAM EKF, iSAM2 and fixed-lag ms/frame (median, p95) on the 2020 0027 file with ALL features; ATE vs KITTI 07.

Usage: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_vislam.py [--data-root ../shared/data]
       [--set gtsam.relinearize_skip=1 ...] [--estimators ekf_vislam,isam2] [--clock cpu]
The estimators are configured by configs/vislam_ece276a_0027.yaml (``--config``) with ``--set`` overrides, as
``slamlab run`` would. Single-threaded BLAS: multi-threaded OpenBLAS on 2 cores that other work shares is
~10x slower. ``--clock cpu`` times with the process's CPU time (all its threads) instead of the wall clock: on a
shared machine the wall time of a frame includes the time other processes held the cores (load printed).
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from app.core.estimator import run_estimator
from app.core.trajectory_metrics import ate, step_stats
from app.experiment import load_config
from app.vislam.pipeline import ground_truth_in_estimate_world, load_vislam_dataset, make_estimator

DATA_RATE_HZ = 10.0
ROOT = Path(__file__).resolve().parents[1]
ESTIMATORS = ("dead_reckoning", "ekf_vislam", "isam2", "fixed_lag")
CLOCKS = {"wall": time.perf_counter, "cpu": time.process_time}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data-root", type=Path, default=Path(os.environ.get("SLAMLAB_DATA", "../shared/data")))
    ap.add_argument("--config", type=Path, default=ROOT / "configs" / "vislam_ece276a_0027.yaml")
    ap.add_argument("--set", action="append", default=[], help="config override KEY=VALUE (repeatable)")
    ap.add_argument("--estimators", default=",".join(ESTIMATORS), help="comma-separated subset")
    ap.add_argument("--clock", choices=tuple(CLOCKS), default="wall", help="wall clock or process CPU time")
    a = ap.parse_args()
    cfg = load_config(a.config, a.set)
    data = load_vislam_dataset(cfg, a.data_root)
    seq = data.sequence
    gt_T, _ = ground_truth_in_estimate_world(seq, data.ground_truth)
    print(f"{seq.name}: {seq.num_frames} frames, {seq.num_landmarks} features, {seq.info['observations']} observations; "
          f"{a.clock} clock; load {_load()}")
    n = len(gt_T)
    for name in a.estimators.split(","):
        r = run_estimator(make_estimator(name, cfg), seq, clock=CLOCKS[a.clock])
        s = step_stats(r.step_s)
        e = ate(r.stamps_s[:n], r.poses[:n], data.ground_truth.stamps_s, gt_T)["rmse_m"]
        ok = "yes" if max(s["p95"], s["median"]) < 1e3 / DATA_RATE_HZ else "no"
        print(f"{r.name:15s} ms/frame median {s['median']:7.2f}  p95 {s['p95']:7.2f}  max {s['max']:7.1f}  "
              f"(p95 < 100 ms: {ok})  ATE {e:7.4f} m  total {r.runtime_s:6.1f} s")
    print(f"load at the end {_load()}")


def _load() -> str:
    with open("/proc/loadavg") as fh:
        return " ".join(fh.read().split()[:3])


if __name__ == "__main__":
    main()

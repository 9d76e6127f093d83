"""VI-SLAM EKF, iSAM2 and fixed-lag ms/frame (median, p95) on the 2020 0027 file with ALL features; ATE vs KITTI 07.

Usage: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_vislam.py [--data-root ../shared/data]
       [--set gtsam.relinearize_skip=1 ...] [--estimators ekf_vislam,isam2,batch] [--clock cpu] [--batch-lm]
The estimators are configured by configs/vislam_ece276a_0027.yaml (``--config``) with ``--set`` overrides, as
``slamlab run`` would. Single-threaded BLAS: multi-threaded OpenBLAS on 2 cores that other work shares is
~10x slower. ``--clock cpu`` times with the process's CPU time (all its threads) instead of the wall clock: on a
shared machine the wall time of a frame includes the time other processes held the cores (load printed).
``batch`` prints its Levenberg-Marquardt iterations and their median time. ``--batch-lm`` builds the batch graph
(``gtsam.batch_init`` as configured) and solves it twice in this process, with the Levenberg-Marquardt loop driven
from Python (what the batch runs with the gyro bias factors) and with GTSAM's LevenbergMarquardtOptimizer, and
prints both times, their ratio and how far the two results are apart (docs/vislam_real_drives.md section 14).
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np
from gtsam.symbol_shorthand import X

from app.core.estimator import run_estimator
from app.core.trajectory_metrics import ate, step_stats
from app.experiment import load_config
from app.vislam.pipeline import ground_truth_in_estimate_world, load_vislam_dataset, make_estimator
from app.vislam.smoothers import _optimize_lm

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
    ap.add_argument("--batch-lm", action="store_true", help="time the batch graph's LM: Python-driven vs GTSAM's")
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
        if "lm_iterations" in r.extra:
            print(f"{'':15s} LM {r.extra['lm_iterations']} iterations, median {np.median(r.extra['iteration_ms']):.0f} ms (wall) "
                  f"each; finish {r.finish_s:.1f} s")
    if a.batch_lm:
        _batch_lm(cfg, seq, a.clock)
    print(f"load at the end {_load()}")


def _batch_lm(cfg, seq, clock_name: str) -> None:
    """The batch graph solved by both LM drivers in this process (the graph is built once); total times on the
    chosen clock, per-iteration times on the wall clock."""
    clock = CLOCKS[clock_name]
    est = make_estimator("batch", cfg)
    est.start(seq)
    for k, frame in enumerate(est.frames(seq)):
        est.step(k, frame)
    if est.inner is not None:
        est._build_from_isam2()
    est.book.finish()
    g, out = cfg.gtsam, {}
    for python_loop in (True, False):
        t0 = clock()
        res, its, ms = _optimize_lm(est.graph, est.values, g.batch_max_iterations, g.batch_lambda_initial, python_loop)
        out[python_loop] = (clock() - t0, res)
        print(f"batch LM {'Python-driven' if python_loop else 'GTSAM       '}: {out[python_loop][0]:7.1f} s ({clock_name}), {its} iterations, "
              f"median {np.median(ms):6.0f} ms (wall) each, final error {est.graph.error(res):.6f}  (load {_load()})")
    (t_py, r_py), (t_gt, r_gt) = out[True], out[False]
    dx = max(np.abs(r_py.atPose3(X(k)).translation() - r_gt.atPose3(X(k)).translation()).max()
             for k in range(len(est.stamps)))
    print(f"batch LM GTSAM / Python-driven time ratio {t_gt / t_py:.2f}; max position difference {dx:.3g} m")


def _load() -> str:
    with open("/proc/loadavg") as fh:
        return " ".join(fh.read().split()[:3])


if __name__ == "__main__":
    main()

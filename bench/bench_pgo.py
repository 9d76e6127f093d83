"""Benchmark: our Gauss-Newton vs GTSAM Levenberg-Marquardt on the pose graphs shipped with gtsam.

    .venv/bin/python bench/bench_pgo.py [--runs 3] [--graphs sphere2500.txt pose3example.txt]

Prints, per graph, the final error (GTSAM's graph.error of the between factors, the same number for
both) and the median wall time over ``--runs`` runs of each solver in this one process, the error
gap and the time ratio; for sphere2500 also the position RMSE against sphere2500_groundtruth.txt
(same gauge: pose 0). Target (issue 4): our error within 0.1 % of GTSAM's in <= 2x GTSAM's time.
"""
from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from app.rgbd.backend.gauss_newton import GaussNewtonConfig
from app.rgbd.backend.gauss_newton import optimise as gn_optimise
from app.rgbd.backend.gtsam_solver import optimise_lm
from app.rgbd.backend.graph import read_graph, resolve_graph_path
from app.core.errors import DataError

ERROR_GAP_TARGET = 1e-3  # relative
TIME_RATIO_TARGET = 2.0
TARGET_GRAPH = "sphere2500.txt"  # the target is stated for this graph


def _position_rmse(poses: dict, ref: dict) -> float:
    ids = sorted(set(poses) & set(ref))
    d = np.array([poses[k][:3, 3] - ref[k][:3, 3] for k in ids])
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def bench(name: str, runs: int) -> dict:
    t = time.perf_counter()
    graph = read_graph(resolve_graph_path(f"gtsam:{name}"))
    read_s = time.perf_counter() - t
    gn_times, lm_times = [], []
    gn = lm = None
    for _ in range(runs):  # interleaved so machine load hits both alike
        gn = gn_optimise(graph, GaussNewtonConfig())
        gn_times.append(gn.runtime_s)
        lm = optimise_lm(graph)
        lm_times.append(lm.runtime_s)
    row = dict(graph=name, poses=len(graph.poses), edges=len(graph.edges), read_s=read_s,
               initial_error=gn.initial_error, gn_error=gn.final_error, lm_error=lm.final_error,
               gn_iterations=gn.iterations, lm_iterations=lm.iterations,
               gn_time_s=statistics.median(gn_times), lm_time_s=statistics.median(lm_times))
    row["error_gap_rel"] = (row["gn_error"] - row["lm_error"]) / row["lm_error"]
    row["time_ratio"] = row["gn_time_s"] / row["lm_time_s"]
    row["pose_diff_m"] = max(float(np.linalg.norm(gn.poses[k][:3, 3] - lm.poses[k][:3, 3]))
                             for k in graph.poses)
    stem = name.rsplit(".", 1)[0]
    try:
        gt = read_graph(resolve_graph_path(f"gtsam:{stem}_groundtruth.txt"))
    except DataError as exc:  # a missing ground truth is reported, not fatal
        row["groundtruth"] = f"none ({exc})"
    else:
        row["gn_rmse_vs_gt_m"] = _position_rmse(gn.poses, gt.poses)
        row["lm_rmse_vs_gt_m"] = _position_rmse(lm.poses, gt.poses)
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--graphs", nargs="+", default=["sphere2500.txt", "pose3example.txt"])
    args = ap.parse_args()
    for name in args.graphs:
        r = bench(name, args.runs)
        ok = r["error_gap_rel"] <= ERROR_GAP_TARGET and r["time_ratio"] <= TIME_RATIO_TARGET
        print(f"== {name}: {r['poses']} poses, {r['edges']} edges (read {r['read_s']:.2f} s), "
              f"initial error {r['initial_error']:.6g}")
        print(f"  ours GN   : error {r['gn_error']:.6f}  {r['gn_iterations']:3d} it  "
              f"median {r['gn_time_s']:.3f} s")
        print(f"  GTSAM LM  : error {r['lm_error']:.6f}  {r['lm_iterations']:3d} it  "
              f"median {r['lm_time_s']:.3f} s")
        print(f"  error gap {100 * r['error_gap_rel']:+.4f} %  time ratio ours/GTSAM "
              f"{r['time_ratio']:.2f}  max position diff {r['pose_diff_m']:.2e} m  "
              + (f"target {'MET' if ok else 'MISSED'}" if name == TARGET_GRAPH else "(no target: tiny graph)"))
        if "gn_rmse_vs_gt_m" in r:
            print(f"  position RMSE vs ground truth: ours {r['gn_rmse_vs_gt_m']:.4f} m, "
                  f"GTSAM {r['lm_rmse_vs_gt_m']:.4f} m")


if __name__ == "__main__":
    main()

"""Benchmark: our Gauss-Newton vs GTSAM's Gauss-Newton and Levenberg-Marquardt on gtsam's pose graphs.

    .venv/bin/python bench/bench_pgo.py [--runs 3] [--graphs sphere2500.txt pose3example.txt]
                                        [--linear-solver block_cholesky|splu]

Per graph, in this one process (runs interleaved, so machine load hits every solver alike; medians):

- reading the file: our ``read_graph`` vs ``gtsam.readG2o``;
- each solver's final error (GTSAM's ``graph.error`` of the between factors: the same quantity for
  all), iterations, total time and time per iteration (= total / iterations for every solver; GTSAM's
  iterations are its optimizer's ``iterations()``; linearisation, ordering and error evaluation are
  inside both totals), median and [min-max] over the repeats; the ratios are taken per repeat (our run
  and GTSAM's adjacent in time) and summarised the same way. GTSAM's times are its ``optimize()`` on a
  graph built beforehand; ours is ``optimise()`` whole (problem set-up, ordering, symbolic
  factorisation, every iteration including damped retries);
- for sphere2500 the targets (on the median ratio; the worst repeat is shown too): per-iteration time
  <= 1.2x GTSAM GN's, total <= 0.5x GTSAM LM's,
  final error no worse than GTSAM LM's (+0.001 %), and the position RMSE against the ground truth.

The first run includes numba's compilation unless its cache is warm (reported as ``first run``).
"""
from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from app.core.errors import DataError
from app.rgbd.backend.gauss_newton import GaussNewtonConfig
from app.rgbd.backend.gauss_newton import optimise as gn_optimise
from app.rgbd.backend.graph import read_graph, resolve_graph_path, to_gtsam, values_to_poses

PER_ITERATION_RATIO_TARGET = 1.2  # ours / GTSAM GN, time per iteration
TOTAL_RATIO_TARGET = 0.5  # ours / GTSAM LM, total time
ERROR_GAP_TARGET = 1e-5  # relative: ours may not be worse than GTSAM LM's error by more than this
TARGET_GRAPH = "sphere2500.txt"  # the targets are stated for this graph


def _load() -> str:
    with open("/proc/loadavg") as f:
        return " ".join(f.read().split()[:3])


def _position_rmse(poses: dict, ref: dict) -> float:
    ids = sorted(set(poses) & set(ref))
    d = np.array([poses[k][:3, 3] - ref[k][:3, 3] for k in ids])
    return float(np.sqrt(np.mean(np.sum(d**2, axis=1))))


def _gtsam(graph, kind: str) -> dict:
    import gtsam

    fg, values = to_gtsam(graph, with_prior=True)
    fg_edges, _ = to_gtsam(graph, with_prior=False)
    t = time.perf_counter()
    if kind == "gn":
        opt = gtsam.GaussNewtonOptimizer(fg, values, gtsam.GaussNewtonParams())
    else:
        opt = gtsam.LevenbergMarquardtOptimizer(fg, values, gtsam.LevenbergMarquardtParams())
    result = opt.optimize()
    time_s = time.perf_counter() - t
    return dict(error=fg_edges.error(result), iterations=opt.iterations(), time_s=time_s,
                poses=values_to_poses(result, graph.ids()))


def bench(name: str, runs: int, linear_solver: str) -> dict:
    import gtsam

    path = resolve_graph_path(f"gtsam:{name}")
    t = time.perf_counter()
    graph = read_graph(path)
    read_s = time.perf_counter() - t
    t = time.perf_counter()
    gtsam.readG2o(str(path), True)
    gtsam_read_s = time.perf_counter() - t
    cfg = GaussNewtonConfig(linear_solver=linear_solver)
    t = time.perf_counter()
    gn_optimise(graph, cfg)  # warm-up: numba compilation / cache load
    first_s = time.perf_counter() - t
    rows: dict[str, list[dict]] = {"ours GN": [], "GTSAM GN": [], "GTSAM LM": []}
    for _ in range(runs):
        res = gn_optimise(graph, cfg)
        rows["ours GN"].append(dict(error=res.final_error, iterations=res.iterations, time_s=res.runtime_s,
                                    poses=res.poses, rejections=sum(x.rejections for x in res.log)))
        rows["GTSAM GN"].append(_gtsam(graph, "gn"))
        rows["GTSAM LM"].append(_gtsam(graph, "lm"))
    out = dict(graph=name, poses=len(graph.poses), edges=len(graph.edges), read_s=read_s,
               gtsam_read_s=gtsam_read_s, first_s=first_s, initial_error=res.initial_error, solvers={},
               runs=runs)
    for k, rs in rows.items():
        times = [r["time_s"] for r in rs]
        per_it = [r["time_s"] / max(r["iterations"], 1) for r in rs]
        out["solvers"][k] = dict(error=rs[-1]["error"], iterations=rs[-1]["iterations"],
                                 time_s=statistics.median(times), time_range=(min(times), max(times)),
                                 per_iteration_s=statistics.median(per_it), per_it_range=(min(per_it), max(per_it)),
                                 poses=rs[-1]["poses"], rejections=rs[-1].get("rejections", 0),
                                 errors=[r["error"] for r in rs], per_it_all=per_it, times_all=times)
    s = out["solvers"]
    # ratios of the same repeat (ours and GTSAM's runs are adjacent in time): median and range
    out["per_it_ratios"] = [a / b for a, b in zip(s["ours GN"]["per_it_all"], s["GTSAM GN"]["per_it_all"])]
    out["total_ratios"] = [a / b for a, b in zip(s["ours GN"]["times_all"], s["GTSAM LM"]["times_all"])]
    stem = name.rsplit(".", 1)[0]
    try:
        out["groundtruth"] = read_graph(resolve_graph_path(f"gtsam:{stem}_groundtruth.txt")).poses
    except DataError:  # a missing ground truth is reported, not fatal
        out["groundtruth"] = None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--graphs", nargs="+", default=["sphere2500.txt", "pose3example.txt"])
    ap.add_argument("--linear-solver", default="block_cholesky", choices=["block_cholesky", "splu"])
    args = ap.parse_args()
    print(f"load average {_load()}, {os.cpu_count()} cores, "
          f"median [min-max] of {args.runs} interleaved repeats, our linear solver {args.linear_solver}")
    for name in args.graphs:
        r = bench(name, args.runs, args.linear_solver)
        s = r["solvers"]
        print(f"== {name}: {r['poses']} poses, {r['edges']} edges, initial error {r['initial_error']:.6g}")
        print(f"  read: ours {r['read_s']:.3f} s, gtsam.readG2o {r['gtsam_read_s']:.3f} s "
              f"(ratio {r['read_s'] / max(r['gtsam_read_s'], 1e-9):.1f}); our first run {r['first_s']:.2f} s")
        for k, v in s.items():
            extra = f"  ({v['rejections']} rejected steps)" if k == "ours GN" else ""
            print(f"  {k:9s}: error {v['error']:.9f}  {v['iterations']:3d} it  total {v['time_s']:.3f} s "
                  f"[{v['time_range'][0]:.3f}-{v['time_range'][1]:.3f}]  per it {1e3 * v['per_iteration_s']:.1f} ms "
                  f"[{1e3 * v['per_it_range'][0]:.1f}-{1e3 * v['per_it_range'][1]:.1f}]{extra}")
            if max(v["errors"]) != min(v["errors"]):
                print(f"    final error differs between repeats: {min(v['errors']):.12g}..{max(v['errors']):.12g}")
        ours, gn, lm = s["ours GN"], s["GTSAM GN"], s["GTSAM LM"]
        pr, tr = r["per_it_ratios"], r["total_ratios"]
        per_it, total = statistics.median(pr), statistics.median(tr)
        gap = (ours["error"] - lm["error"]) / lm["error"]
        spread = (f"per repeat: per-iteration ours/GTSAM GN median {per_it:.2f} [{min(pr):.2f}-{max(pr):.2f}], "
                  f"total ours/GTSAM LM median {total:.2f} [{min(tr):.2f}-{max(tr):.2f}] over {r['runs']} repeats")
        print("  " + spread)
        if name == TARGET_GRAPH:
            print(f"  targets: per-iteration {per_it:.2f} <= {PER_ITERATION_RATIO_TARGET}: "
                  f"{'MET' if per_it <= PER_ITERATION_RATIO_TARGET else 'MISSED'} (worst repeat "
                  f"{max(pr):.2f}: {'MET' if max(pr) <= PER_ITERATION_RATIO_TARGET else 'MISSED'}); total {total:.2f} "
                  f"<= {TOTAL_RATIO_TARGET}: {'MET' if total <= TOTAL_RATIO_TARGET else 'MISSED'}; "
                  f"error vs LM {100 * gap:+.4f} % ({'MET' if gap <= ERROR_GAP_TARGET else 'MISSED'})")
        else:
            print(f"  error vs LM {100 * gap:+.4f} % (no target: tiny graph)")
        if r["groundtruth"] is not None:
            print("  position RMSE vs ground truth: " + ", ".join(
                f"{k} {_position_rmse(v['poses'], r['groundtruth']):.4f} m" for k, v in s.items()))
    print(f"load average at the end {_load()}")


if __name__ == "__main__":
    main()

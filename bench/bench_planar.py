"""Planar benchmarks: Victoria Park full run (EKF vs iSAM2 ms/step) and the Freiburg experiment wall time.

Usage: .venv/bin/python bench/bench_planar.py [--data-root ../shared/data] [--skip-freiburg] [--skip-victoria]
Prints medians/p95 per step and the iSAM2/EKF ratio measured in the same process.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path


from app.experiment import load_config
from app.planar.data import load_planar_dataset
from app.core.estimator import run_estimator
from app.core.trajectory_metrics import step_stats
from app.planar.pipeline import make_planar_estimator
from app.runner import run_experiment

REPO = Path(__file__).resolve().parent.parent
FREIBURG_TARGET_S = 60.0  # issue 2: the Freiburg experiment (3 estimators, with video) in under a minute


def bench_victoria() -> None:
    cfg = load_config(REPO / "configs" / "planar_victoria_park.yaml")
    seq, _ = load_planar_dataset(cfg.dataset, REPO / "data", cfg.noise, cfg.seed)  # truth unused
    print(f"Victoria Park: {seq.num_steps} steps, {len(seq.landmark_ids)} landmarks")
    rows = {}
    for ecfg in cfg.estimators:
        if ecfg.kind == "gtsam_batch":
            continue
        est = make_planar_estimator(ecfg, cfg)
        t0 = time.perf_counter()
        r = run_estimator(est, seq)
        total = time.perf_counter() - t0
        s = step_stats(r.step_s)
        rows[ecfg.name] = (s, total)
        print(f"  {ecfg.name:12s} ms/step median {s['median']:.3f}  p95 {s['p95']:.3f}  max {s['max']:.1f}"
              f"  total {total:.2f} s")
    if "ekf" in rows and "gtsam_isam2" in rows:
        ratio = rows["gtsam_isam2"][0]["median"] / rows["ekf"][0]["median"]
        print(f"  median ms/step ratio isam2/ekf = {ratio:.2f}; total ratio = "
              f"{rows['gtsam_isam2'][1] / rows['ekf'][1]:.2f}")


def bench_freiburg(data_root: Path) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = run_experiment(REPO / "configs" / "planar_freiburg.yaml", [], data_root, Path(tmp) / "run")
        wall = time.perf_counter() - t0
    print(f"Freiburg experiment (3 estimators + video): {wall:.1f} s wall "
          f"(target < {FREIBURG_TARGET_S:.0f} s: {'met' if wall < FREIBURG_TARGET_S else 'MISSED'})")
    for name, e in res.metrics["estimators"].items():
        it = e.get("iteration_ms")
        lm_iter = f"  LM ms/iteration median {it['median']:.2f}" if it else ""
        print(f"  {name:12s} runtime {e['runtime_s']:.3f} s  ms/step median {e['step_ms']['median']:.3f}"
              f"  finish {e['finish_s']:.3f} s{lm_iter}  landmark RMSE {e['landmark_rmse_m']:.4f} m")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data-root", type=Path,
                    default=Path(os.environ.get("SLAMLAB_DATA", REPO.parent / "shared" / "data")))
    ap.add_argument("--skip-freiburg", action="store_true")
    ap.add_argument("--skip-victoria", action="store_true")
    a = ap.parse_args()
    if not a.skip_victoria:
        bench_victoria()
    if not a.skip_freiburg:
        bench_freiburg(a.data_root)


if __name__ == "__main__":
    main()

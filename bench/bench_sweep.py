"""Sweep throughput: 64 short planar simulator runs, serial (1 worker) vs 2 local workers.

    .venv/bin/python bench/bench_sweep.py [--runs 64] [--steps 30] [--workers 2]

Both sweeps use the same executor (a process per run from the preloaded fork server), so the ratio
measures parallel speed-up of whole runs. Target: 2 workers take <= 60 % of the serial wall time.
The figures depend on how busy the machine is; run it on an otherwise idle box.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import yaml

from app.sweep.runner import run_sweep

REPO = Path(__file__).resolve().parent.parent
TARGET_RATIO = 0.60


def write_sweep(folder: Path, runs: int, steps: int) -> Path:
    base = yaml.safe_load((REPO / "configs" / "planar_sim.yaml").read_text())
    base["dataset"]["num_steps"] = steps
    (folder / "base.yaml").write_text(yaml.safe_dump(base))
    path = folder / "bench.yaml"
    path.write_text(yaml.safe_dump({
        "name": "bench", "base": "base.yaml", "set": {"monte_carlo.runs": 1, "output.video": False},
        "matrix": {"estimators": [[{"name": "ekf", "kind": "ekf"}, {"name": "gtsam_batch", "kind": "gtsam_batch"}]],
                   "seeds": {"start": 0, "count": runs}},
        "retries": 0,
    }))
    return path


def timed(sweep: Path, out: Path, workers: int) -> float:
    t0 = time.perf_counter()
    result = run_sweep(sweep, out, workers=workers, show_progress=False)
    wall = time.perf_counter() - t0
    if result.count("ok") != len(result.index):
        raise SystemExit(f"bench: {len(result.index) - result.count('ok')} runs failed, see {out}/index.csv")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=64)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        tmp_path = Path(tmp)
        sweep = write_sweep(tmp_path, args.runs, args.steps)
        # warm-up: start the fork server (imports numpy/gtsam/matplotlib once) outside the timings
        timed(write_sweep(Path(tempfile.mkdtemp(dir=tmp)), 1, args.steps), tmp_path / "warmup", 1)
        serial = timed(sweep, tmp_path / "serial", 1)
        parallel = timed(sweep, tmp_path / "parallel", args.workers)
    ratio = parallel / serial
    print(f"{args.runs} planar simulator runs ({args.steps} steps, ekf + gtsam_batch)")
    print(f"serial (1 worker):        {serial:7.1f} s  ({serial / args.runs:.2f} s/run)")
    print(f"parallel ({args.workers} workers):     {parallel:7.1f} s")
    print(f"ratio parallel/serial:    {ratio:7.2f}  (target <= {TARGET_RATIO:.2f}: "
          f"{'met' if ratio <= TARGET_RATIO else 'NOT met'})")


if __name__ == "__main__":
    main()

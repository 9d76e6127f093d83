"""EKF correction cost vs number of landmarks n (issue 2: must grow no worse than O(n^2)).

Synthetic state: n landmarks on a grid around the robot, all initialised once; then ``--steps``
corrections, each fusing ``--meas`` measurements of random known landmarks. Prints the median and
p95 of the correction time per step and the growth ratio between successive n (O(n^2) => x16 for
4x landmarks; O(n^3) would be x64).

    .venv/bin/python bench/bench_ekf_scaling.py [--steps 300] [--meas 8] [--seed 0]
"""
from __future__ import annotations

import argparse
import os
import time

# Single-threaded BLAS unless the caller says otherwise (must precede the numpy import): the EKF's
# matrices are small, and on a 2-core machine threaded OpenBLAS ran the n=50 correction ~50x slower
# (spin-waiting threads) than one thread did.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

from app.core import linalg  # noqa: E402
from app.planar.config import EkfEstimatorConfig, PlanarNoiseConfig  # noqa: E402
from app.planar.ekf import PlanarEKF  # noqa: E402
from factors.planar import h  # noqa: E402

SIZES = (50, 200, 800)


def bench(n: int, steps: int, meas: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    side = int(np.ceil(np.sqrt(n)))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n]
    lms = (grid - side / 2 + 0.5) * 3.0 + rng.normal(0, 0.2, (n, 2))
    noise_cfg = PlanarNoiseConfig(meas_var=(0.01, 1e-4))
    ekf = PlanarEKF("bench", EkfEstimatorConfig(name="bench", kind="ekf", initial_capacity=n), noise_cfg)
    pose = np.array([0.1, -0.2, 0.3])
    ekf.reset(pose)
    ekf.correct(h(pose, lms), np.arange(n))  # initialise all n landmarks (not timed)
    times = np.empty(steps)
    for k in range(steps):
        ids = rng.choice(n, size=meas, replace=False)
        z = h(pose, lms[ids]) + rng.normal(0, [0.1, 0.01], (meas, 2))
        t0 = time.perf_counter()
        ekf.correct(z, ids)
        times[k] = time.perf_counter() - t0
    assert ekf.num_landmarks == n
    return times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--meas", type=int, default=8, help="measurements per correction")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    blas = os.environ["OPENBLAS_NUM_THREADS"]
    print(f"EKF correction, {args.meas} measurements/step, {args.steps} steps per size, OPENBLAS_NUM_THREADS={blas}")
    print(f"{'n':>6} {'state':>6} {'median ms':>10} {'p95 ms':>8} {'ratio':>7}")
    _table(args)
    print("ratio = median(n) / median(previous n); n grows x4: O(n^2) -> x16, O(n^3) -> x64")
    # Peer in the same run: the covariance downdate through numpy's temporary (P -= W^T W) instead of
    # the in-place BLAS path (app/core/linalg.py) — what the EKF did before.
    linalg.SMALL_DIM = 1 << 30
    print("peer: numpy temporary downdate (P -= W^T @ W)")
    _table(args)


def _table(args: argparse.Namespace) -> None:
    prev = None
    for n in SIZES:
        t = bench(n, args.steps, args.meas, args.seed) * 1e3
        med, p95 = np.median(t), np.percentile(t, 95)
        ratio = f"x{med / prev:.1f}" if prev else "-"
        print(f"{n:>6} {3 + 2 * n:>6} {med:>10.3f} {p95:>8.3f} {ratio:>7}")
        prev = med


if __name__ == "__main__":
    main()

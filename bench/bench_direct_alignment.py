"""Benchmark of the direct RGB-D tracking step, and what the alignment achieves on the fr2/desk frames.

    .venv/bin/python bench/bench_direct_alignment.py [--repeats 100] [--data-root ../shared/data]

1. Speed. One *tracking step* = build the 5-level pyramid of a new 640x480 frame (intensity, depth,
   gradients) + align the keyframe to it at levels coarsest..1 (finest 320x240), on the real fr1/xyz
   exercise pair (3 frames = 0.1 s apart at 30 Hz), after a JIT warm-up:
   - "identity init": from T = I (the whole 0.1 s motion, 3x a 30 Hz step);
   - "motion prior":  from exp(2/3 xi*) — a constant-velocity guess that leaves one frame's worth of
     motion (what frame-to-keyframe tracking at 30 Hz sees).
   Prints ms/frame (median, p95), frames per second and ms per iteration on every level. Target: >= 60 fps
   on the project's 2-core machine. Timings are wall-clock: other processes on the machine inflate them
   (the load average is printed).
2. Accuracy on large motion: the three fr2/desk frames (~1.2 s apart) against the ground truth.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from app.rgbd.frontend.alignment import DirectAlignmentConfig, align
from app.rgbd.frontend.pyramid import build_pyramid
from app.rgbd.tum import (
    CAMERAS,
    interpolate_poses,
    read_color,
    read_depth_raw,
    read_file_list,
    read_tum_trajectory,
    rgb_to_gray,
)
from factors.se3 import exp_se3, inv_se3, rotation_angle

REPO = Path(__file__).resolve().parents[1]

FR1 = "tum_rgbd/rgbd_dataset_freiburg1_xyz"
FR2 = "tum_rgbd/rgbd_dataset_freiburg2_desk"


def read_frame(root: Path, rgb: str, depth: str) -> tuple[np.ndarray, np.ndarray]:
    return rgb_to_gray(read_color(root / rgb)), read_depth_raw(root / depth).astype(np.float32) / 5000.0


def bench_speed(root: Path, repeats: int, cfg: DirectAlignmentConfig) -> None:
    K = CAMERAS["fr1"].K
    ref = read_frame(root, "rgb/1305031102.275326.png", "depth/1305031102.262886.png")
    tgt = read_frame(root, "rgb/1305031102.175304.png", "depth/1305031102.160407.png")
    kf = build_pyramid(*ref, K, cfg.levels)
    _ = kf[cfg.finest_level].points  # the keyframe's points are computed once per keyframe, not per frame
    xi_star = align(kf, build_pyramid(*tgt, K, cfg.levels), cfg).xi  # JIT warm-up (and cached kernels)
    for name, T_init in (("identity init", np.eye(4)), ("motion prior", exp_se3(2.0 / 3.0 * xi_star))):
        t_frame, t_pyr, levels, iters = [], [], {}, []
        for _ in range(repeats):
            t0 = time.perf_counter()
            pyr = build_pyramid(*tgt, K, cfg.levels)
            t1 = time.perf_counter()
            res = align(kf, pyr, cfg, T_init)
            t_frame.append(time.perf_counter() - t0)
            t_pyr.append(t1 - t0)
            iters.append(res.total_iterations)
            for s in res.levels:
                levels.setdefault(s.level, []).append((s.time_s, s.iterations, s.width, s.height))
        ms = 1e3 * np.asarray(t_frame)
        print(f"  {name:14s} ms/frame median {np.median(ms):6.2f}  p95 {np.percentile(ms, 95):6.2f}  "
              f"-> {1e3 / np.median(ms):5.1f} fps   (pyramid {1e3 * np.median(t_pyr):.2f} ms, "
              f"{np.mean(iters):.1f} iterations, xi = {np.round(res.xi, 4).tolist()})")
        for lvl in sorted(levels, reverse=True):
            t = np.array([x[0] for x in levels[lvl]])
            n = np.array([x[1] for x in levels[lvl]])
            w, h = levels[lvl][0][2:]
            print(f"      level {lvl} ({w:3d}x{h:3d}): {np.mean(n):4.1f} iterations, "
                  f"{1e3 * np.median(t / np.maximum(n, 1)):6.3f} ms/iteration, {1e3 * np.median(t):6.2f} ms")


def bench_fr2_desk(root: Path) -> None:
    K = CAMERAS["fr2"].K
    rgb_t, rgb_n = read_file_list(root / "rgb.txt")
    dep_t, dep_n = read_file_list(root / "depth.txt")
    frames = [read_frame(root, r, d) for r, d in zip(rgb_n, dep_n)]
    T_gt, ok = interpolate_poses(read_tum_trajectory(root / "groundtruth.txt"), rgb_t)
    assert ok.all()
    configs = {
        "default (levels 4..1)": DirectAlignmentConfig(),
        "levels 4..0": DirectAlignmentConfig(finest_level=0),
        "levels 3..1": DirectAlignmentConfig(coarsest_level=3),
        "huber": DirectAlignmentConfig(robust="huber"),
        "depth term": DirectAlignmentConfig(depth_term=True),
        "LM": DirectAlignmentConfig(solver="levenberg_marquardt"),
    }
    pyrs = [build_pyramid(g, d, K, 5) for g, d in frames]
    for a, b in ((0, 1), (1, 2), (0, 2)):
        T_true = inv_se3(T_gt[b]) @ T_gt[a]  # reference a, target b
        mot_t = np.linalg.norm(T_true[:3, 3])
        mot_r = np.degrees(rotation_angle(T_true))
        print(f"  pair {a}->{b} ({rgb_t[b] - rgb_t[a]:.2f} s apart; true motion {100 * mot_t:.1f} cm, {mot_r:.1f} deg)")
        for name, cfg in configs.items():
            res = align(pyrs[a], pyrs[b], cfg)
            E = res.T_t_r @ inv_se3(T_true)
            et = np.linalg.norm(res.T_r_t[:3, 3] - inv_se3(T_true)[:3, 3])
            er = np.degrees(rotation_angle(E))
            print(f"      {name:22s} error {100 * et:6.2f} cm {er:6.2f} deg  success={res.success} "
                  f"valid {100 * res.valid_fraction:4.1f}%  residual scale {res.robust_scale:.3f} ({res.relative_residual_scale:.2f} of the intensity std)  "
                  f"iterations {res.total_iterations}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=100)
    ap.add_argument("--data-root", type=Path,
                    default=Path(os.environ.get("SLAMLAB_DATA", REPO.parent / "shared" / "data")))
    args = ap.parse_args()
    import numba

    cfg = DirectAlignmentConfig()
    print(f"numba threads {numba.get_num_threads()}, load average {os.getloadavg()}")
    print(f"config: levels {cfg.coarsest_level}..{cfg.finest_level}, {cfg.solver}, {cfg.robust}, "
          f"step_tol {cfg.step_tol}, rel_cost_tol {cfg.rel_cost_tol}")
    root = args.data_root / FR1
    if (root / "rgb").is_dir():
        print("tracking step, fr1/xyz exercise pair (640x480 in, finest level 320x240):")
        bench_speed(root, args.repeats, cfg)
    else:
        print(f"skipped speed: {root} not found")
    root = args.data_root / FR2
    if (root / "rgb").is_dir():
        print("fr2/desk frames (large motion), alignment from identity vs ground truth:")
        bench_fr2_desk(root)
    else:
        print(f"skipped fr2/desk: {root} not found")
    print(f"load average at the end {os.getloadavg()}")


if __name__ == "__main__":
    main()

"""Render speed of the synthetic RGB-D renderer along the real fr2/desk ground truth (prints figures).

    .venv/bin/python bench/render_speed.py [--frames 300] [--width 640 --height 480] [--out DIR]

Writes a complete TUM sequence (PNG encoding included) into a temporary folder unless --out is given.
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

from app.rgbd.tum import read_tum_trajectory
from app.rgbd.render import RenderConfig, render_sequence

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--width", type=int, default=640)
    ap.add_argument("--height", type=int, default=480)
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--data-root", type=Path,
                    default=Path(os.environ.get("SLAMLAB_DATA", REPO.parent / "shared" / "data")))
    args = ap.parse_args()
    traj = read_tum_trajectory(args.data_root / "tum_rgbd/rgbd_dataset_freiburg2_desk/groundtruth.txt")
    cfg = RenderConfig(width=args.width, height=args.height, fps=args.fps,
                       duration_s=(args.frames - 0.5) / args.fps)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp) / "seq"
        c0, w0 = time.process_time(), time.perf_counter()
        info = render_sequence(traj, out, cfg, source="fr2/desk groundtruth")
        cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    n = info["frames"]
    t = info["timing"]
    print(f"frames: {n} at {args.width}x{args.height}, os.cpu_count={os.cpu_count()}, "
          f"load average {os.getloadavg()[0]:.1f}")
    print(f"wall: {wall:.1f} s total, {1e3 * wall / n:.0f} ms/frame mean, {1e3 * t['frame_median_s']:.0f} ms/frame median,"
          f" {1e3 * t['frame_max_s']:.0f} ms max; scene build {1e3 * t['scene_build_s']:.0f} ms")
    print(f"process CPU: {cpu:.1f} s ({1e3 * cpu / n:.0f} ms/frame, all threads)")


if __name__ == "__main__":
    main()

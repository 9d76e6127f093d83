"""Benchmark: `slamlab run` end to end (metrics.json ``fps``) of our direct VO next to the Open3D peer.

    .venv/bin/python bench/bench_rgbd_pipeline.py [--input 7scenes|tum] [--tum-folder DIR]
        [--wait-policy PASSIVE ACTIVE] [--threads 2] [--competing 0 1] [--frames 300]

Each setting is one `slamlab run` in a fresh process (the OpenMP wait policy and numba's thread count
are read when numba starts, so they are environment variables of that process), with both estimators
on the same frames in the same run: ``direct_vo`` (frame-to-keyframe VO) and ``open3d_hybrid``
(Open3D RGB-D odometry, hybrid term). ``--competing 1`` runs one busy process
(``python -c "while 1: pass"``) during the run and ends it after. Input: 640x480 JPEG colour + 16-bit
PNG depth of 7-Scenes redkitchen (``--input 7scenes``, data root /work/shared/data by default) or a
TUM-layout folder of 640x480 PNGs (``--input tum --tum-folder DIR``, e.g. one made with
``slamlab render --trajectory .../groundtruth.txt --out DIR --duration 10``).

Printed per setting: fps of each estimator (frames / runtime_s, everything: decoding, pyramid,
alignment), step and read medians / p95 [ms], the JIT warm-up of the run (outside the fps) and the
load average before and after (the machine is shared: compare ratios within one invocation).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FPS_TARGET = 60.0  # end to end, idle machine
CONTENTION_SLOWDOWN_TARGET = 1.5  # fps idle / fps with one competing busy process


def _loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def _run(args, policy: str, threads: int, competing: bool, out: Path) -> dict:
    env = {**os.environ, "OMP_WAIT_POLICY": policy, "NUMBA_NUM_THREADS": str(threads),
           "PYTHONPATH": str(REPO), "MPLBACKEND": "Agg"}
    if args.input == "7scenes":
        cmd = [sys.executable, "-m", "app.cli", "run", str(REPO / "configs/rgbd_7scenes_redkitchen.yaml"),
               "--data-root", args.data_root, "--set", f"dataset.max_frames={args.frames}"]
    else:
        folder = Path(args.tum_folder).resolve()
        cfg = out.parent / f"{out.name}.yaml"
        cfg.write_text(
            "family: rgbd\nexperiment: bench_tum_png\n"
            f"dataset: {{kind: tum_rgbd, path: {folder.name}, camera: fr2, depth_scale: 5000, "
            f"max_time_diff_s: 0.02, max_frames: {args.frames}}}\n"
            "keyframes: {max_translation_m: 0.10, max_rotation_deg: 5.0}\n"
            "estimators:\n  - {kind: direct_vo, name: direct_vo}\n"
            "  - {kind: open3d_rgbd_odometry, name: open3d_hybrid, backend: legacy, term: hybrid}\n")
        cmd = [sys.executable, "-m", "app.cli", "run", str(cfg), "--data-root", str(folder.parent)]
    cmd += ["--out", str(out)]
    busy = subprocess.Popen([sys.executable, "-c", "while 1: pass"]) if competing else None
    try:
        before = _loadavg()
        proc = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True)
        after = _loadavg()
    finally:
        if busy is not None:
            busy.kill()
            busy.wait()
    if proc.returncode != 0:
        raise SystemExit(f"slamlab run failed ({proc.returncode}): {proc.stderr.strip()[-2000:]}")
    m = json.loads((out / "metrics.json").read_text())
    return dict(metrics=m, load_before=before, load_after=after)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--input", choices=["7scenes", "tum"], default="7scenes")
    ap.add_argument("--tum-folder", default=None)
    ap.add_argument("--data-root", default=os.environ.get("SLAMLAB_DATA", "/work/shared/data"))
    ap.add_argument("--wait-policy", nargs="+", default=["PASSIVE", "ACTIVE"])
    ap.add_argument("--threads", nargs="+", type=int, default=[2])
    ap.add_argument("--competing", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--frames", type=int, default=300)
    args = ap.parse_args()
    if args.input == "tum" and not args.tum_folder:
        ap.error("--input tum needs --tum-folder")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench_rgbd_") as tmp:
        for policy in args.wait_policy:
            for threads in args.threads:
                for competing in args.competing:
                    out = Path(tmp) / f"{policy}_{threads}_{competing}"
                    r = _run(args, policy, threads, bool(competing), out)
                    est = r["metrics"]["estimators"]
                    ours, peer = est["direct_vo"], est["open3d_hybrid"]
                    rows.append((policy, threads, competing, ours["fps"], peer["fps"]))
                    print(f"{args.input} {policy:7s} threads {threads} competing {competing}: "
                          f"direct_vo {ours['fps']:5.1f} fps (step {ours['step_ms']['median']:.1f}/"
                          f"{ours['step_ms']['p95']:.1f} ms, read {ours['read_ms']['median']:.1f}/"
                          f"{ours['read_ms']['p95']:.1f} ms, ATE {100 * ours['ate_rmse_m']:.2f} cm)  "
                          f"open3d {peer['fps']:5.1f} fps (ATE {100 * peer['ate_rmse_m']:.2f} cm)  "
                          f"ratio {ours['fps'] / peer['fps']:.2f}  JIT warm-up {r['metrics'].get('jit_warmup_s', 0):.1f} s  "
                          f"load {r['load_before']} -> {r['load_after']}", flush=True)
    for policy, threads, competing, fps, _ in rows:
        if competing:
            idle = [f for p, t, c, f, _ in rows if p == policy and t == threads and not c]
            if idle:
                print(f"{policy} threads {threads}: slowdown with one competing process {idle[0] / fps:.2f}x "
                      f"(target <= {CONTENTION_SLOWDOWN_TARGET})")
    print(f"target: >= {FPS_TARGET} fps end to end on an idle machine")


if __name__ == "__main__":
    main()

"""Benchmark: `slamlab run` end to end (metrics.json ``fps``) of our direct VO next to the Open3D peer.

    .venv/bin/python bench/bench_rgbd_pipeline.py [--input 7scenes tum] [--tum-folder DIR]
        [--wait-policy PASSIVE] [--threads 2] [--competing 0 1] [--frames 300] [--repeats 3]
        [--reader N]

Each setting is one `slamlab run` in a fresh process per repeat (the OpenMP wait policy and numba's
thread count are read when numba starts, so they are environment variables of that process), with both
estimators on the same frames in the same run: ``direct_vo`` (frame-to-keyframe VO, Huber weights as
configs/rgbd_7scenes_redkitchen.yaml, no window) and ``open3d_hybrid`` (Open3D RGB-D odometry, hybrid
term). ``--competing 1`` runs one busy process (``python -c "while 1: pass"``) during the run and ends it
after. Inputs: 640x480 JPEG colour + 16-bit PNG depth of 7-Scenes redkitchen (``7scenes``, data root
/work/shared/data by default, the config's depth registration) and a TUM-layout folder of 640x480 PNGs
(``tum --tum-folder DIR``, e.g. one made with
``slamlab render --trajectory .../groundtruth.txt --out DIR --duration 10``).

Printed per run: fps of each estimator (frames / runtime_s, everything: decoding, pyramid, alignment),
their ratio, step / read medians [ms], ATE, the JIT warm-up of the run (outside the fps) and the load
average before and after; then per setting the medians over the repeats, and the slowdown with one
competing process. The machine is shared: compare ratios within one invocation.

``--reader N``: instead, the frame reader alone, in this process, on N frames of each input: wall and
process CPU time (``time.process_time``, all threads) per frame of what the prefetch thread runs for the
tracker (``read_frame_at_level`` at level 1: colour and depth decoded on two threads) next to its peer in
the same loop, the same images with the two files decoded one after the other on one thread, and the same
one after the other with OpenCV's decoders (``cv2.imread``; app/rgbd/tum.py decodes PNG frames with
libdeflate and its own unfiltering, the same arrays): medians, the wall ratio and the CPU ratio of the decoders.
Before that, per input, the thread CPU time (``time.thread_time``) of each stage, all on this thread: the file's
chunks, the inflate, the decode straight from the rows to level 1 (PNG colour: unfilter + grey + 2x2 mean; PNG
depth without registration: unfilter + metres + mean of valid depths; with a 'reproject' registration:
unfilter + metres + z-buffer), next to the full-size path of the same images (unfilter to the full image,
BGR->grey, metres / registration, the pyramid's halving), the JPEG's reduced decode, and
``read_frame_at_level(1)`` on the calling thread and the process (both decoding threads).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
FPS_TARGET = 60.0  # end to end, idle machine
CONTENTION_SLOWDOWN_TARGET = 1.5  # fps idle / fps with one competing busy process


def _loadavg() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def _run(args, inp: str, policy: str, threads: int, competing: bool, out: Path) -> dict:
    env = {**os.environ, "OMP_WAIT_POLICY": policy, "NUMBA_NUM_THREADS": str(threads),
           "PYTHONPATH": str(REPO), "MPLBACKEND": "Agg"}
    ours = "{kind: direct_vo, name: direct_vo, alignment: {robust: huber}}"
    peer = "{kind: open3d_rgbd_odometry, name: open3d_hybrid, backend: legacy, term: hybrid}"
    if inp == "7scenes":
        cmd = [sys.executable, "-m", "app.cli", "run", str(REPO / "configs/rgbd_7scenes_redkitchen.yaml"),
               "--data-root", args.data_root, "--set", f"dataset.max_frames={args.frames}",
               "--set", f"estimators=[{ours}, {peer}]"]
    else:
        folder = Path(args.tum_folder).resolve()
        cfg = out.parent / f"{out.name}.yaml"
        cfg.write_text(
            "family: rgbd\nexperiment: bench_tum_png\n"
            f"dataset: {{kind: tum_rgbd, path: {folder.name}, camera: fr2, depth_scale: 5000, "
            f"max_time_diff_s: 0.02, max_frames: {args.frames}}}\n"
            "keyframes: {max_translation_m: 0.10, max_rotation_deg: 5.0}\n"
            f"estimators:\n  - {ours}\n  - {peer}\n")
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


def _reader(args) -> None:
    import time

    from app.experiment import load_config
    from app.rgbd.frontend.pyramid import downscale
    import cv2

    from app.rgbd.tum import (TumDatasetConfig, _gray_of, is_jpeg, load_tum_sequence, read_gray,
                              read_gray_reduced_jpeg)

    for inp in args.input:
        if inp == "7scenes":
            ds = load_config(REPO / "configs/rgbd_7scenes_redkitchen.yaml", []).dataset
            seq = load_tum_sequence(ds, Path(args.data_root))
        else:
            folder = Path(args.tum_folder).resolve()
            seq = load_tum_sequence(TumDatasetConfig(path=folder.name, camera="fr2", depth_scale=5000),
                                    folder.parent)
        n = min(args.reader, len(seq))
        seq.read_frame_at_level(0, 1)  # JIT of the serial kernels, outside the timing
        jpeg = is_jpeg(seq.rgb_paths[0])
        cols: dict[str, list[float]] = {f"{k} {q}": [] for k in ("ours", "seq", "opencv") for q in ("wall", "CPU")}
        def sequential(i: int) -> None:
            # the peer: the same images with the two files decoded one after the other on this thread
            depth = seq.read_depth(i)
            if jpeg:
                read_gray_reduced_jpeg(seq.rgb_paths[i], 1, seq.shape)
                downscale(depth, depth, seq.K, parallel=False)
            else:
                downscale(read_gray(seq.rgb_paths[i]), depth, seq.K, parallel=False)

        def opencv(i: int) -> None:
            # the peer of the decoders: ``sequential`` with both files decoded by cv2.imread (the same images)
            depth = seq._depth_of(i, cv2.imread(str(seq.depth_paths[i]), cv2.IMREAD_UNCHANGED))
            if jpeg:
                read_gray_reduced_jpeg(seq.rgb_paths[i], 1, seq.shape)
                downscale(depth, depth, seq.K, parallel=False)
            else:
                gray = _gray_of(seq.rgb_paths[i], cv2.imread(str(seq.rgb_paths[i]), cv2.IMREAD_UNCHANGED))
                downscale(gray, depth, seq.K, parallel=False)

        for i in range(n):
            # rotate which one reads the frame's files first (the others find them in the page cache)
            order = (("ours", lambda: seq.read_frame_at_level(i, 1)), ("seq", lambda: sequential(i)),
                     ("opencv", lambda: opencv(i)))
            for name, fn in order[i % 3:] + order[: i % 3]:
                w0, c0 = time.perf_counter(), time.process_time()
                fn()
                cols[f"{name} wall"].append(time.perf_counter() - w0)
                cols[f"{name} CPU"].append(time.process_time() - c0)
        _stages(seq, n, inp)
        m = {k: 1e3 * float(np.median(v)) for k, v in cols.items()}
        print(f"{inp:7s} reader, {n} frames: read_frame_at_level(1) {m['ours wall']:.2f} ms wall / "
              f"{m['ours CPU']:.2f} ms CPU per frame, one file after the other {m['seq wall']:.2f} ms wall / "
              f"{m['seq CPU']:.2f} ms CPU, wall ratio {m['seq wall'] / m['ours wall']:.2f}; the same with OpenCV's "
              f"decoders {m['opencv wall']:.2f} ms wall / {m['opencv CPU']:.2f} ms CPU, CPU ratio one after the "
              f"other ours / OpenCV {m['seq CPU'] / m['opencv CPU']:.2f}  load {_loadavg()}", flush=True)


def _stages(seq, n: int, inp: str) -> None:
    """Thread CPU time (``time.thread_time``) of each stage of reading a frame at level 1, medians over ``n``
    frames, all on this thread: the level-1 decode (``read_frame_at_level`` as it runs, the PNG colour and
    unregistered PNG depth straight to level 1) and the full-size path of the same images as its peer (PNG
    unfiltered to the full image, BGR->grey, to metres, registration, the pyramid's halving)."""
    import time

    import cv2
    import deflate

    from app.rgbd.frontend.pyramid import downscale
    from app.rgbd.tum import (_REDUCED_COLOR, _gray_of, _png_image_data, _png_unfilter, _png_unfilter_depth_half,
                              _png_unfilter_gray_half, _png_unfilter_reproject, _reduced_gray_of, is_jpeg)

    st: dict[str, list[float]] = {}
    reg = seq.registration
    T_c_d = np.ascontiguousarray(np.asarray(reg.T_c_d if reg is not None and reg.T_c_d is not None else np.eye(4),
                                            dtype=float))

    def _png_decode_reprojected_of(src, h, w):
        out = np.zeros(seq.shape, dtype=np.float32)
        K = seq.K
        _png_unfilter_reproject(src, h, w, float(seq.depth_scale), reg.depth_fx, reg.depth_fy, reg.depth_cx,
                                reg.depth_cy, T_c_d, K[0, 0], K[1, 1], K[0, 2], K[1, 2], out)
        return out

    def timed(name: str, fn, *a):
        t0 = time.thread_time()
        out = fn(*a)
        st.setdefault(name, []).append(time.thread_time() - t0)
        return out

    def png_stages(path, what: str, units_per_m: float | None):
        """The level-1 decode's stages of a PNG and the full-size peer's; returns the full-size image."""
        w, h, bit_depth, bpp, zdata = timed(f"{what}: file, chunks, CRC", _png_image_data, path)
        size = h * (1 + w * bpp)
        half = np.empty((h // 2, w // 2), dtype=np.float32)
        src = np.frombuffer(timed(f"{what}: inflate", deflate.zlib_decompress, zdata, size), dtype=np.uint8)
        if units_per_m is None:
            timed(f"{what}: level 1 straight from the rows (unfilter + grey + 2x2)", _png_unfilter_gray_half,
                  src, h, w, bpp, half)
        elif seq.registration is None:
            timed(f"{what}: level 1 straight from the rows (unfilter + metres + 2x2)", _png_unfilter_depth_half,
                  src, h, w, float(units_per_m), half)
        elif seq.registration.mode == "reproject":
            timed(f"{what}: registered straight from the rows (unfilter + metres + z-buffer)",
                  _png_decode_reprojected_of, src, h, w)
        src = np.frombuffer(deflate.zlib_decompress(zdata, size), dtype=np.uint8)
        if bit_depth == 16:
            img = np.empty((h, w), dtype=np.uint16)
            layout = 1
        else:
            img = np.empty((h, w, bpp) if bpp > 1 else (h, w), dtype=np.uint8)
            layout = {1: 0, 3: 2, 4: 3}[bpp]
        timed(f"{what}: unfilter to the full image", _png_unfilter, src, h, w * bpp, bpp, layout,
              img.reshape(h, -1).view(np.uint8))
        return img

    for i in range(n):
        cpath, dpath = seq.rgb_paths[i], seq.depth_paths[i]
        raw = png_stages(dpath, "depth", seq.depth_scale)
        depth = timed("depth: registration of the full image (with the conversion to metres)" if reg is not None
                      else "depth: to metres (full size)", seq._depth_of, i, raw)
        if is_jpeg(cpath):
            bgr = timed("colour: JPEG decoded at 1/2 size", cv2.imread, str(cpath), _REDUCED_COLOR[1])
            timed("colour: JPEG BGR->grey", _reduced_gray_of, cpath, bgr, 1, seq.shape)
            timed("depth: 2x2 halving (full size -> level 1)", downscale, depth, depth, seq.K, False)
        else:
            img = png_stages(cpath, "colour", None)
            gray = timed("colour: BGR->grey float32 (full size)", _gray_of, cpath, img)
            timed("grey + depth: 2x2 halving (full size -> level 1)", downscale, gray, depth, seq.K, False)
        t0, c0 = time.thread_time(), time.process_time()
        seq.read_frame_at_level(i, 1)
        st.setdefault("read_frame_at_level(1): calling thread", []).append(time.thread_time() - t0)
        st.setdefault("read_frame_at_level(1): process (both threads)", []).append(time.process_time() - c0)
    print(f"{inp:7s} reader stages, thread CPU, median of {n} frames (load {_loadavg()}):")
    for name, v in st.items():
        print(f"    {name:64s} {1e3 * float(np.median(v)):6.2f} ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--input", nargs="+", choices=["7scenes", "tum"], default=["7scenes", "tum"])
    ap.add_argument("--tum-folder", default=None)
    ap.add_argument("--data-root", default=os.environ.get("SLAMLAB_DATA", "/work/shared/data"))
    ap.add_argument("--wait-policy", nargs="+", default=["PASSIVE"])
    ap.add_argument("--threads", nargs="+", type=int, default=[2])
    ap.add_argument("--competing", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--reader", type=int, default=0, metavar="N",
                    help="time the frame reader alone on N frames per input (no slamlab run)")
    args = ap.parse_args()
    if "tum" in args.input and not args.tum_folder:
        ap.error("--input tum needs --tum-folder")
    if args.reader:
        _reader(args)
        return
    runs: dict[tuple, list[tuple[float, float]]] = {}
    with tempfile.TemporaryDirectory(prefix="bench_rgbd_") as tmp:
        for rep in range(args.repeats):  # repeats outermost: a load change hits every setting alike
            for inp in args.input:
                for policy in args.wait_policy:
                    for threads in args.threads:
                        for competing in args.competing:
                            key = (inp, policy, threads, competing)
                            out = Path(tmp) / f"{inp}_{policy}_{threads}_{competing}_{rep}"
                            r = _run(args, inp, policy, threads, bool(competing), out)
                            est = r["metrics"]["estimators"]
                            ours, peer = est["direct_vo"], est["open3d_hybrid"]
                            runs.setdefault(key, []).append((ours["fps"], peer["fps"]))
                            print(f"{inp:7s} {policy:7s} threads {threads} competing {competing} repeat {rep}: "
                                  f"direct_vo {ours['fps']:5.1f} fps (step {ours['step_ms']['median']:.1f}/"
                                  f"{ours['step_ms']['p95']:.1f} ms, read {ours['read_ms']['median']:.2f} ms, "
                                  f"ATE {100 * ours['ate_rmse_m']:.2f} cm)  open3d {peer['fps']:5.1f} fps "
                                  f"(ATE {100 * peer['ate_rmse_m']:.2f} cm)  ours/peer {ours['fps'] / peer['fps']:.2f}  "
                                  f"JIT warm-up {r['metrics'].get('jit_warmup_s') or 0:.1f} s  "
                                  f"load {r['load_before']} -> {r['load_after']}", flush=True)
    print(f"medians over {args.repeats} repeats:")
    med = {k: (float(np.median([a for a, _ in v])), float(np.median([b for _, b in v]))) for k, v in runs.items()}
    for (inp, policy, threads, competing), (ours, peer) in med.items():
        line = (f"  {inp:7s} {policy:7s} threads {threads} competing {competing}: direct_vo {ours:5.1f} fps, "
                f"open3d {peer:5.1f} fps, ours/peer {ours / peer:.2f} (target >= {FPS_TARGET} fps idle)")
        idle = med.get((inp, policy, threads, 0))
        if competing and idle:
            line += (f"; slowdown with one competing process: ours {idle[0] / ours:.2f}x, open3d "
                     f"{idle[1] / peer:.2f}x (target <= {CONTENTION_SLOWDOWN_TARGET})")
        print(line)


if __name__ == "__main__":
    main()

"""VI-SLAM EKF, iSAM2 and fixed-lag ms/frame (median, p95) on the 2020 0027 file with ALL features; ATE vs KITTI 07.

Usage: OPENBLAS_NUM_THREADS=1 .venv/bin/python bench/bench_vislam.py [--data-root ../shared/data]
(single-threaded BLAS: on this shared 2-core machine multi-threaded OpenBLAS is ~10x slower under load).
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path


from app.vislam.data.ece276a import load_ece276a, load_kitti_ground_truth
from app.vislam.ekf import DeadReckoning, ViEkfParams, ViSlamEkf
from app.vislam.smoothers import ViFixedLag, ViGraphParams, ViIsam2
from app.core.trajectory_metrics import ate, step_stats

DATA_RATE_HZ = 10.0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--data-root", type=Path, default=Path(os.environ.get("SLAMLAB_DATA", "../shared/data")))
    # defaults = configs/vislam_ece276a_0027.yaml (tuned, docs/vislam.md)
    ap.add_argument("--sigma-v", type=float, default=0.5)
    ap.add_argument("--sigma-w", type=float, default=0.01)
    ap.add_argument("--sigma-px", type=float, default=2.0)
    ap.add_argument("--relinearize-skip", type=int, default=10)
    ap.add_argument("--relinearize-threshold", type=float, default=1.0)
    ap.add_argument("--huber-k", type=float, default=1.345)
    ap.add_argument("--observation-max-depth", type=float, default=80.0)
    ap.add_argument("--landmark-param", default="cartesian", choices=["cartesian", "inverse_depth"])
    ap.add_argument("--fixed-lag", type=float, default=3.0, help="fixed_lag window [s]")
    a = ap.parse_args()
    seq = load_ece276a(a.data_root / "ece276a/2020/0027.npz")
    gt = load_kitti_ground_truth(seq, a.data_root / "kitti_odometry/poses/07.txt")
    print(f"2020/0027: {seq.num_frames} frames, {seq.num_landmarks} features, {seq.info['observations']} observations")
    ep = ViEkfParams(sigma_px=a.sigma_px, sigma_v_mps=a.sigma_v, sigma_w_radps=a.sigma_w,
                     landmark_param=a.landmark_param)
    gp = ViGraphParams(sigma_px=a.sigma_px, sigma_v_mps=a.sigma_v, sigma_w_radps=a.sigma_w,
                       relinearize_skip=a.relinearize_skip, relinearize_threshold=a.relinearize_threshold,
                       huber_k=a.huber_k, observation_max_depth_m=a.observation_max_depth,
                       fixed_lag_s=a.fixed_lag)
    n = len(gt.T_w_i)
    for est in (DeadReckoning("dead_reckoning", ep), ViSlamEkf("ekf_vislam", ep), ViIsam2("isam2", gp),
                ViFixedLag("fixed_lag", gp)):
        r = est.run(seq)
        s = step_stats(r.step_s)
        e = ate(r.stamps_s[:n], r.poses[:n], gt.stamps_s, gt.T_w_i)["rmse_m"]
        ok = "yes" if max(s["p95"], s["median"]) < 1e3 / DATA_RATE_HZ else "no"
        print(f"{r.name:15s} ms/frame median {s['median']:7.2f}  p95 {s['p95']:7.2f}  max {s['max']:7.1f}  "
              f"(p95 < 100 ms: {ok})  ATE {e:7.2f} m  total {r.runtime_s:6.1f} s")


if __name__ == "__main__":
    main()

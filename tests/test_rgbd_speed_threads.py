"""alignment.num_threads: the kernels' thread count for one align call, restored after it."""
from __future__ import annotations

import numba
import numpy as np
from _rgbd_synth import K_FR1, pose, render

from app.rgbd.frontend.alignment import DirectAlignmentConfig, align
from app.rgbd.frontend.pyramid import build_pyramid
from factors import photometric as ph
from factors.se3 import inv_se3

# one thread vs the default: the chunked sums are the same chunks (4 per thread -> fewer chunks), so the
# poses differ by rounding of the reductions only
THREAD_POSE_TOL_M = 1e-9


def test_num_threads_gives_the_same_pose_and_restores_the_count(monkeypatch):
    g0, d0 = render(pose([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]), K_FR1, 320, 240, noise_sigma=0.01, noise_seed=1)
    g1, d1 = render(pose([0.02, 0.0, 0.01], [0.0, 0.01, 0.0]), K_FR1, 320, 240, noise_sigma=0.01, noise_seed=2)
    ref, tgt = build_pyramid(g0, d0, K_FR1, 4), build_pyramid(g1, d1, K_FR1, 4)
    before = numba.get_num_threads()
    inside: list[int] = []
    kernel = ph.warp_accumulate

    def recording(*args):
        inside.append(numba.get_num_threads())
        return kernel(*args)

    monkeypatch.setattr(ph, "warp_accumulate", recording)
    seen = []
    res = {}
    for n in (0, 1):
        cfg = DirectAlignmentConfig(levels=4, finest_level=0, coarsest_level=3, num_threads=n)
        inside.clear()
        res[n] = align(ref, tgt, cfg)
        seen.append(numba.get_num_threads())
        assert inside and set(inside) == {before if n == 0 else 1}
    assert seen == [before, before]
    assert res[0].success and res[1].success
    d = inv_se3(res[0].T_t_r) @ res[1].T_t_r
    assert np.linalg.norm(d[:3, 3]) < THREAD_POSE_TOL_M

"""Exact ray-cast RGB-D frames of a small textured room, for alignment and VO tests (not `slamlab render`).

The room is the box ``[-2, 2] x [-1.5, 1.5] x [-1, 4]`` m (camera frame at the origin looks along +z, y
down), with three boxes at 1.5-3 m, so frames have depth structure, edges and occlusions. Intensity is a smooth
solid texture (32 sinusoids in world coordinates, wavelengths 10 cm .. 1 m, std ~0.12 around 0.5) in
[0, 1]; depth is the exact z of the hit point [m]. Deterministic for a given seed.
"""
from __future__ import annotations

import numpy as np

ROOM_MIN = np.array([-2.0, -1.5, -1.0])
ROOM_MAX = np.array([2.0, 1.5, 4.0])
# axis-aligned boxes (min corner, max corner) [m]: a crate on the floor, a tall box, a shelf on the left
# wall — depth structure at several distances keeps every motion direction well observable
BOXES = (
    (np.array([-0.9, 0.6, 2.0]), np.array([0.1, 1.5, 2.8])),
    (np.array([0.5, 0.2, 1.6]), np.array([1.1, 1.5, 2.1])),
    (np.array([-2.0, -0.3, 1.5]), np.array([-1.4, 0.3, 2.5])),
)
TEXTURE_MIN_M, TEXTURE_MAX_M, TEXTURE_AMP = 0.1, 1.0, 0.03
K_FR1 = np.array([[517.3, 0.0, 318.6], [0.0, 516.5, 255.3], [0.0, 0.0, 1.0]])


def _texture(P: np.ndarray, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    out = np.full(P.shape[:-1], 0.5)
    n_waves = 32
    wavelengths = np.exp(rng.uniform(np.log(TEXTURE_MIN_M), np.log(TEXTURE_MAX_M), n_waves))
    for lam in wavelengths:
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        out += TEXTURE_AMP * np.sin((2 * np.pi / lam) * (P @ d) + rng.uniform(0, 2 * np.pi))
    return np.clip(out, 0.0, 1.0)


def render(T_w_c: np.ndarray, K: np.ndarray = K_FR1, width: int = 640, height: int = 480, seed: int = 0,
           noise_sigma: float = 0.0, noise_seed: int | None = None):
    """Grey image (float32, [0, 1]) and depth (float32 metres) seen by a camera with pose ``T_w_c``.

    ``noise_sigma`` > 0 adds Gaussian image noise and quantises to 8 bits, like a real camera (noise-free
    renders have a tiny residual scale, which makes robust costs needlessly non-convex)."""
    u, v = np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float))
    rays_c = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)
    R, o = T_w_c[:3, :3], T_w_c[:3, 3]
    d = rays_c @ R.T  # world directions; hit point = o + t d, camera depth Z = t
    with np.errstate(divide="ignore", invalid="ignore"):
        # inside the room: the exit distance along each axis, the nearest wall wins
        t_room = np.min(np.where(d > 0, (ROOM_MAX - o) / d, (ROOM_MIN - o) / d), axis=-1)
        t = t_room
        for lo, hi in BOXES:  # slab test
            t1 = (lo - o) / d
            t2 = (hi - o) / d
            t_near = np.max(np.minimum(t1, t2), axis=-1)
            t_far = np.min(np.maximum(t1, t2), axis=-1)
            t = np.where((t_near <= t_far) & (t_near > 0) & (t_near < t), t_near, t)
    P = o + t[..., None] * d
    gray = _texture(P, seed)
    if noise_sigma > 0:
        gray = gray + np.random.default_rng(noise_seed).normal(0.0, noise_sigma, gray.shape)
        gray = np.round(np.clip(gray, 0.0, 1.0) * 255.0) / 255.0
    return gray.astype(np.float32), t.astype(np.float32)


def pose(t_xyz, rotvec) -> np.ndarray:
    """4x4 pose from a translation and a rotation vector."""
    from factors.se3 import exp_so3

    T = np.eye(4)
    T[:3, :3] = exp_so3(np.asarray(rotvec, dtype=float))
    T[:3, 3] = t_xyz
    return T


def noisy_pair_alignments(T_w_ref: np.ndarray, T_ref_tgt: np.ndarray, configs, draws: int, noise_sigma: float,
                          levels: int = 5, seed: int = 0) -> list[list[tuple[np.ndarray, object]]]:
    """Monte Carlo of pixel noise on one rendered pair: per draw, fresh Gaussian noise of ``noise_sigma`` on
    both images, then one alignment per config of ``configs`` on the same noisy pyramids. Returns, per draw,
    ``[(e, result), ...]`` in the order of ``configs``, with ``e = log(T_t_r T_true^-1)`` the left pose error."""
    from app.rgbd.frontend.alignment import align
    from app.rgbd.frontend.pyramid import build_pyramid
    from factors.se3 import inv_se3, log_se3

    T_w_tgt = T_w_ref @ T_ref_tgt
    gr, zr = render(T_w_ref)
    gt, zt = render(T_w_tgt)
    T_true = inv_se3(T_w_tgt) @ T_w_ref
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(draws):
        a = np.clip(gr + rng.normal(0, noise_sigma, gr.shape), 0, 1).astype(np.float32)
        b = np.clip(gt + rng.normal(0, noise_sigma, gt.shape), 0, 1).astype(np.float32)
        pa, pb = build_pyramid(a, zr, K_FR1, levels), build_pyramid(b, zt, K_FR1, levels)
        row = []
        for cfg in configs:
            res = align(pa, pb, cfg)
            assert res.success
            row.append((log_se3(res.T_t_r @ inv_se3(T_true)), res))
        out.append(row)
    return out

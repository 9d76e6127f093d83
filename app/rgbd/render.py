"""Synthetic TUM-format RGB-D sequences: a textured room with a desk and objects, ray cast with Open3D.

Scene frame S: z up, origin at the point the camera optical axes converge to (least squares), which is
also the centre of the desk top (z = 0). The room (floor, walls, ceiling) is sized from the camera
positions. The up direction comes from the camera x axes (a hand-held Kinect rarely rolls: the x axes
span the horizontal plane); it can be overridden.

Rendering per frame (all vectorised numpy + Embree through ``open3d.t.geometry.RaycastingScene``):
rays through the pixel centres with camera-frame directions (x, y, 1), so ``t_hit`` IS the depth z;
albedo from solid procedural textures evaluated at the 3-D hit point in S (multi-octave value noise,
wood rings, marble, tiles, checker/stripes, "poster" blobs), Lambertian shading from static lights
(view independent, so brightness constancy holds up to exposure), optional hard shadows.

Sensor model (``SensorConfig``, seeded per frame from ``seed`` and the frame index): depth noise
sigma = k * z^2, quantisation to 1/depth_scale, depth missing outside [min, max] range, at grazing angles and
(with a probability) at depth discontinuities plus random dropout; image gain drift (slow sinusoids),
Gaussian image noise in 8-bit levels, optional motion blur (average of sub-frame renders over the exposure).
"""
from __future__ import annotations

import hashlib
import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numba
import numpy as np
import open3d as o3d
from pydantic import Field

from app.core.config import StrictModel
from app.rgbd.tum import (
    CAMERAS,
    DEPTH_SCALE_TUM,
    TumCamera,
    interpolate_poses,
    tum_to_matrices,
    write_tum_trajectory,
)
from app.core.errors import ConfigError

RENDER_INFO_FILE = "render.json"
RENDER_FORMAT_VERSION = 1  # bump when the renderer's output for the same config changes


# ---------------------------------------------------------------------------------------------- config


class SceneConfig(StrictModel):
    desk_size_m: tuple[float, float] = Field((2.0, 1.0), description="Desk top (length, width) [m].")
    desk_top_offset_m: float = Field(
        0.4, description="Desk top above the optical-axis convergence point along up [m] (cameras circling a "
        "desk converge below its top; 0.4 m gives fr2/desk views like the real frames).")
    desk_height_m: float = Field(0.75, gt=0.2, description="Desk top above the floor [m].")
    num_desk_objects: int = Field(
        10, ge=0, le=40, description="Random solids (boxes, cylinders, spheres, cones, tori) placed on the desk "
        "top without overlap (fewer if they do not fit).")
    num_floor_objects: int = Field(
        6, ge=0, le=40, description="Larger random solids on the floor, kept away from the desk and the camera "
        "path (fewer if they do not fit).")
    num_posters: int = Field(16, ge=0, le=40, description="Textured posters (thin boxes) spread over the four walls.")
    room_margin_m: float = Field(0.9, gt=0.2, description="Walls this far beyond the camera positions [m].")
    ceiling_height_m: float = Field(2.9, gt=1.0, description="Ceiling above the floor [m] (raised if needed).")
    up: tuple[float, float, float] | None = Field(None, description="World up direction; null = estimate.")
    centre: tuple[float, float, float] | None = Field(None, description="Desk-top centre in the world; null = "
                                                      "where the optical axes converge.")
    shadows: bool = Field(True, description="Hard shadows: a shadow ray per hit point; shadowed points get a "
                          "quarter of the direct light.")
    ambient: float = Field(0.35, ge=0.0, le=1.0, description="Ambient share of the illumination.")


class SensorConfig(StrictModel):
    depth_noise_k_per_m: float = Field(0.0015, ge=0.0, description="Depth noise sigma = k * z^2 [m] (Kinect ~1.5e-3).")
    depth_min_m: float = Field(0.45, ge=0.0, description="Depth below this is missing (0 in the depth image) [m].")
    depth_max_m: float = Field(6.0, gt=0.0, description="Depth beyond this is missing (0 in the depth image) [m].")
    grazing_max_deg: float = Field(80.0, gt=0.0, le=90.0, description="No depth beyond this incidence angle.")
    edge_rel_jump: float = Field(0.04, gt=0.0, description="Depth discontinuity: neighbour jump > this * z.")
    edge_dropout_prob: float = Field(0.6, ge=0.0, le=1.0, description="Probability of losing an edge pixel.")
    random_dropout: float = Field(0.002, ge=0.0, le=1.0, description="Fraction of randomly missing depth pixels.")
    image_noise_sigma: float = Field(1.5, ge=0.0, description="Gaussian image noise sigma [8-bit grey levels].")
    exposure_drift: float = Field(0.06, ge=0.0, lt=0.9, description="Relative amplitude of the slow gain drift.")
    exposure_period_s: float = Field(23.0, gt=0.0, description="Period of the main gain sinusoid [s].")
    motion_blur_samples: int = Field(1, ge=1, le=16, description="Sub-frame renders averaged (1 = no blur).")
    exposure_time_s: float = Field(0.02, ge=0.0, description="Exposure window for motion blur [s].")


class RenderConfig(StrictModel):
    camera: Literal["fr1", "fr2", "fr3"] = Field(
        "fr2", description="Intrinsics of this TUM Freiburg Kinect colour camera (fr1, fr2 or fr3), rendered "
        "without distortion.")
    width: int = Field(640, ge=16, le=4096, description="Intrinsics are scaled from 640x480 if different.")
    height: int = Field(480, ge=12, le=4096, description="Image height [px]; intrinsics are scaled from 640x480.")
    fps: float = Field(30.0, gt=0.0, description="Frame rate of the rendered sequence [Hz].")
    start_s: float = Field(0.0, ge=0.0, description="Offset from the trajectory's first stamp [s].")
    duration_s: float | None = Field(None, gt=0.0, description="null = to the end of the trajectory.")
    seed: int = Field(0, ge=0, description="Seeds the scene layout and textures and the per-frame sensor noise.")
    depth_scale: float = Field(
        DEPTH_SCALE_TUM, gt=0.0, description="Depth PNG units per metre (TUM: 5000); depth is quantised to "
        "1/depth_scale [m].")
    supersample: Literal[1, 3] = Field(1, description="Colour rays per pixel side (anti-aliasing).")
    scene: SceneConfig = Field(default_factory=SceneConfig, description="Room, desk, objects and lighting.")
    sensor: SensorConfig = Field(
        default_factory=SensorConfig, description="Depth noise and dropout, image noise, exposure drift, motion blur.")

    def camera_model(self) -> TumCamera:
        """Benchmark intrinsics scaled to width x height (pixel centres at integers: c' = (c + 0.5) s - 0.5)."""
        base = CAMERAS[self.camera]
        sx, sy = self.width / base.width, self.height / base.height
        return TumCamera(base.fx * sx, base.fy * sy, (base.cx + 0.5) * sx - 0.5, (base.cy + 0.5) * sy - 0.5,
                         width=self.width, height=self.height)

    def config_hash(self, trajectory: np.ndarray) -> str:
        h = hashlib.sha256()
        h.update(json.dumps(self.model_dump(mode="json"), sort_keys=True).encode())
        h.update(np.ascontiguousarray(trajectory, dtype=np.float64).tobytes())
        h.update(str(RENDER_FORMAT_VERSION).encode())
        return h.hexdigest()


# ---------------------------------------------------------------------------------------------- noise


class ValueNoise:
    """Seeded 3-D value noise on the integer lattice (permutation-table hash, smoothstep trilinear)."""

    def __init__(self, seed: int) -> None:
        rng = np.random.default_rng(seed)
        self.perm = np.tile(rng.permutation(256), 2).astype(np.int64)
        self.vals = np.tile(rng.random(256), 2)

    def __call__(self, p: np.ndarray) -> np.ndarray:
        return _fbm_kernel(np.ascontiguousarray(p, dtype=np.float64), self.perm, self.vals, 1, 0.5)

    def fbm(self, p: np.ndarray, octaves: int = 4, gain: float = 0.5) -> np.ndarray:
        """Sum of octaves at doubling frequencies, normalised to [0, 1]."""
        return _fbm_kernel(np.ascontiguousarray(p, dtype=np.float64), self.perm, self.vals, octaves, gain)


@numba.njit(cache=True, fastmath=True)
def _fbm_kernel(p: np.ndarray, perm: np.ndarray, vals: np.ndarray, octaves: int, gain: float) -> np.ndarray:
    n = p.shape[0]
    out = np.empty(n)
    for k in range(n):
        total = 0.0
        amp = 1.0
        norm = 0.0
        freq = 1.0
        for o in range(octaves):
            x = p[k, 0] * freq + 17.31 * o
            y = p[k, 1] * freq + 17.31 * o
            z = p[k, 2] * freq + 17.31 * o
            fx, fy, fz = np.floor(x), np.floor(y), np.floor(z)
            ix, iy, iz = int(fx) & 255, int(fy) & 255, int(fz) & 255
            ux, uy, uz = x - fx, y - fy, z - fz
            ux = ux * ux * (3.0 - 2.0 * ux)
            uy = uy * uy * (3.0 - 2.0 * uy)
            uz = uz * uz * (3.0 - 2.0 * uz)
            acc = 0.0
            for dx in range(2):
                wx = ux if dx else 1.0 - ux
                px = perm[ix + dx]
                for dy in range(2):
                    wy = uy if dy else 1.0 - uy
                    pxy = perm[px + iy + dy]
                    acc += wx * wy * ((1.0 - uz) * vals[pxy + iz] + uz * vals[pxy + iz + 1])
            total += amp * acc
            norm += amp
            amp *= gain
            freq *= 2.0
        out[k] = total / norm
    return out


# ---------------------------------------------------------------------------------------------- scene


@dataclass
class Material:
    pattern: str
    color_a: np.ndarray
    color_b: np.ndarray
    scale: float  # pattern frequency [1/m]
    seed: int


@dataclass
class SceneObject:
    name: str
    kind: str  # box | sphere | cylinder | cone | torus | plane
    material: Material
    centre_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    radius_m: float = 0.0


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    rgb = cv2.cvtColor(np.array([[[h * 179.0, s * 255.0, v * 255.0]]], np.float32).astype(np.uint8),
                       cv2.COLOR_HSV2RGB)
    return rgb.reshape(3).astype(float) / 255.0


def _random_material(rng: np.random.Generator, patterns: list[str]) -> Material:
    h = rng.random()
    a = _hsv(h, rng.uniform(0.25, 0.8), rng.uniform(0.55, 0.95))
    b = _hsv((h + rng.uniform(0.05, 0.5)) % 1.0, rng.uniform(0.2, 0.8), rng.uniform(0.2, 0.6))
    return Material(str(rng.choice(patterns)), a, b, float(rng.uniform(4.0, 12.0)), int(rng.integers(1 << 30)))


def estimate_scene_frame(T_w_c: np.ndarray, cfg: SceneConfig) -> np.ndarray:
    """T_w_s: origin where the optical axes converge (least squares), z along the estimated up."""
    c = T_w_c[:, :3, 3]
    if cfg.centre is not None:
        centre = np.asarray(cfg.centre, dtype=float)
    else:
        d = T_w_c[:, :3, 2]
        P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
        A = P.sum(0)
        if np.linalg.cond(A) > 1e6:  # all axes parallel: look 2 m ahead of the mean pose
            centre = c.mean(0) + 2.0 * d.mean(0) / np.linalg.norm(d.mean(0))
        else:
            centre = np.linalg.solve(A, np.einsum("nij,nj->i", P, c))
    y_mean = T_w_c[:, :3, 1].mean(0)
    if cfg.up is not None:
        up = np.asarray(cfg.up, dtype=float)
    else:
        x = T_w_c[:, :3, 0]
        w, V = np.linalg.eigh(x.T @ x / len(x))
        if w[1] > 5.0 * w[0] + 1e-3:
            up = V[:, 0]  # x axes span a plane: its normal is up
        else:  # x axes nearly constant: up = -mean(y) made orthogonal to the dominant x
            up = -y_mean - np.dot(-y_mean, V[:, 2]) * V[:, 2]
        if np.dot(up, -y_mean) < 0:
            up = -up
    up = up / np.linalg.norm(up)
    fwd = T_w_c[:, :3, 2].mean(0)
    xs = fwd - np.dot(fwd, up) * up
    if np.linalg.norm(xs) < 1e-6:
        xs = np.cross(up, [1.0, 0.0, 0.0]) if abs(up[0]) < 0.9 else np.cross(up, [0.0, 1.0, 0.0])
    xs /= np.linalg.norm(xs)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = xs, np.cross(up, xs), up, centre + cfg.desk_top_offset_m * up
    return T


class SyntheticScene:
    """Meshes + materials in the scene frame S, and the Open3D ray-casting scene."""

    def __init__(self, cfg: SceneConfig, T_w_s: np.ndarray, cam_positions_s: np.ndarray, seed: int) -> None:
        self.cfg = cfg
        self.T_w_s = T_w_s
        self.rcs = o3d.t.geometry.RaycastingScene()
        self.objects: list[SceneObject] = []
        self.planes_s: dict[str, tuple[np.ndarray, float]] = {}  # name -> (n, d) with n.x = d, in S
        rng = np.random.default_rng(seed)
        self._build(rng, cam_positions_s)
        self.light_s = np.array([0.3, -0.4, self.ceiling_z - 0.25])
        self.fill_dir_s = np.array([0.4, 0.5, 0.75]) / np.linalg.norm([0.4, 0.5, 0.75])

    # -- geometry helpers
    def _add(self, mesh: o3d.geometry.TriangleMesh, obj: SceneObject) -> None:
        gid = self.rcs.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        assert gid == len(self.objects)
        self.objects.append(obj)

    def _box(self, name: str, lo, hi, mat: Material) -> None:
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        m = o3d.geometry.TriangleMesh.create_box(*(hi - lo))
        m.translate(lo)
        self._add(m, SceneObject(name, "box", mat, (lo + hi) / 2))

    def _build(self, rng: np.random.Generator, cams: np.ndarray) -> None:
        cfg = self.cfg
        floor_z = -cfg.desk_height_m
        self.floor_z = floor_z
        lo = np.minimum(cams[:, :2].min(0), [-cfg.desk_size_m[0] / 2, -cfg.desk_size_m[1] / 2]) - cfg.room_margin_m
        hi = np.maximum(cams[:, :2].max(0), [cfg.desk_size_m[0] / 2, cfg.desk_size_m[1] / 2]) + cfg.room_margin_m
        lo, hi = np.minimum(lo, -2.0), np.maximum(hi, 2.0)
        ceiling = max(floor_z + cfg.ceiling_height_m, cams[:, 2].max() + 0.4)
        self.ceiling_z = ceiling
        self.room_lo, self.room_hi = lo, hi
        # room: six big planes (two triangles each), so the plane equations are exact
        plaster = Material("plaster", _hsv(rng.uniform(0.05, 0.15), 0.12, 0.85), _hsv(0.1, 0.1, 0.6), 3.0,
                           int(rng.integers(1 << 30)))
        floor_mat = Material(str(rng.choice(["tiles", "wood"])), _hsv(rng.uniform(0.05, 0.12), 0.45, 0.7),
                             _hsv(0.07, 0.5, 0.35), 2.5, int(rng.integers(1 << 30)))
        ceil_mat = Material("plaster", np.array([0.92, 0.92, 0.9]), np.array([0.7, 0.7, 0.7]), 2.0,
                            int(rng.integers(1 << 30)))
        x0, y0, x1, y1 = lo[0], lo[1], hi[0], hi[1]
        quads = {
            "floor": ([[x0, y0, floor_z], [x1, y0, floor_z], [x1, y1, floor_z], [x0, y1, floor_z]], floor_mat, [0, 0, 1], floor_z),
            "ceiling": ([[x0, y0, ceiling], [x1, y0, ceiling], [x1, y1, ceiling], [x0, y1, ceiling]], ceil_mat, [0, 0, 1], ceiling),
            "wall_x0": ([[x0, y0, floor_z], [x0, y1, floor_z], [x0, y1, ceiling], [x0, y0, ceiling]], plaster, [1, 0, 0], x0),
            "wall_x1": ([[x1, y0, floor_z], [x1, y1, floor_z], [x1, y1, ceiling], [x1, y0, ceiling]], plaster, [1, 0, 0], x1),
            "wall_y0": ([[x0, y0, floor_z], [x1, y0, floor_z], [x1, y0, ceiling], [x0, y0, ceiling]], plaster, [0, 1, 0], y0),
            "wall_y1": ([[x0, y1, floor_z], [x1, y1, floor_z], [x1, y1, ceiling], [x0, y1, ceiling]], plaster, [0, 1, 0], y1),
        }
        for name, (v, mat, n, d) in quads.items():
            m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(v, float)),
                                          o3d.utility.Vector3iVector(np.array([[0, 1, 2], [0, 2, 3]])))
            self._add(m, SceneObject(name, "plane", mat))
            self.planes_s[name] = (np.asarray(n, float), float(d))
        # desk
        L, Wd = cfg.desk_size_m
        desk_mat = Material("wood", _hsv(0.08, 0.55, 0.75), _hsv(0.06, 0.6, 0.4), 14.0, int(rng.integers(1 << 30)))
        self._box("desk_top", [-L / 2, -Wd / 2, -0.04], [L / 2, Wd / 2, 0.0], desk_mat)
        self.planes_s["desk_top"] = (np.array([0.0, 0.0, 1.0]), 0.0)  # its top face only
        leg = Material("noise", np.array([0.25, 0.25, 0.28]), np.array([0.1, 0.1, 0.1]), 20.0, 1)
        for sx in (-1, 1):
            for sy in (-1, 1):
                cx, cy = sx * (L / 2 - 0.06), sy * (Wd / 2 - 0.06)
                self._box("desk_leg", [cx - 0.025, cy - 0.025, floor_z], [cx + 0.025, cy + 0.025, -0.04], leg)
        # desk objects: rejection-sampled footprints on the desk top
        patterns = ["noise", "marble", "checker", "stripes", "wood", "poster"]
        placed: list[tuple[float, float, float]] = []
        for k in range(cfg.num_desk_objects * 20):
            if len(placed) >= cfg.num_desk_objects:
                break
            kind = str(rng.choice(["box", "box", "box", "cylinder", "cylinder", "sphere", "cone", "torus"]))
            r = float(rng.uniform(0.05, 0.16))
            x, y = rng.uniform(-L / 2 + r, L / 2 - r), rng.uniform(-Wd / 2 + r, Wd / 2 - r)
            if any(math.hypot(x - px, y - py) < r + pr + 0.03 for px, py, pr in placed):
                continue
            placed.append((x, y, r))
            self._solid(kind, f"desk_{kind}_{k}", np.array([x, y, 0.0]), r, rng, _random_material(rng, patterns))
        # floor objects away from the camera path
        placed_f: list[tuple[float, float, float]] = [(0.0, 0.0, math.hypot(L, Wd) / 2)]
        for k in range(cfg.num_floor_objects * 30):
            if len(placed_f) - 1 >= cfg.num_floor_objects:
                break
            kind = str(rng.choice(["box", "box", "cylinder", "sphere"]))
            r = float(rng.uniform(0.15, 0.4))
            x, y = rng.uniform(lo[0] + r + 0.05, hi[0] - r - 0.05), rng.uniform(lo[1] + r + 0.05, hi[1] - r - 0.05)
            if any(math.hypot(x - px, y - py) < r + pr + 0.05 for px, py, pr in placed_f):
                continue
            if np.min(np.hypot(cams[:, 0] - x, cams[:, 1] - y)) < r + 0.5:
                continue
            placed_f.append((x, y, r))
            self._solid(kind, f"floor_{kind}_{k}", np.array([x, y, floor_z]), r, rng,
                        _random_material(rng, patterns), tall=True)
        # posters: thin boxes on the walls
        walls = ["wall_x0", "wall_x1", "wall_y0", "wall_y1"]
        for k in range(cfg.num_posters):
            wall = walls[k % 4]
            w, h = rng.uniform(0.4, 1.1), rng.uniform(0.4, 0.9)
            zc = floor_z + rng.uniform(1.0, 1.8)
            t = 0.012
            mat = _random_material(rng, ["poster", "poster", "checker", "stripes", "marble"])
            if wall.startswith("wall_x"):
                xw = lo[0] if wall == "wall_x0" else hi[0]
                yc = rng.uniform(lo[1] + w, hi[1] - w)
                a, b = (xw, xw + t) if wall == "wall_x0" else (xw - t, xw)
                self._box(f"poster_{k}", [a, yc - w / 2, zc - h / 2], [b, yc + w / 2, zc + h / 2], mat)
            else:
                yw = lo[1] if wall == "wall_y0" else hi[1]
                xc = rng.uniform(lo[0] + w, hi[0] - w)
                a, b = (yw, yw + t) if wall == "wall_y0" else (yw - t, yw)
                self._box(f"poster_{k}", [xc - w / 2, a, zc - h / 2], [xc + w / 2, b, zc + h / 2], mat)

    def _solid(self, kind: str, name: str, base: np.ndarray, r: float, rng: np.random.Generator,
               mat: Material, tall: bool = False) -> None:
        """An object standing on ``base`` (its footprint radius ~ r)."""
        if kind == "box":
            sx, sy = r * rng.uniform(0.9, 1.4), r * rng.uniform(0.6, 1.4)
            h = r * rng.uniform(0.6, 3.0 if tall else 2.2)
            m = o3d.geometry.TriangleMesh.create_box(2 * sx, 2 * sy, h)
            m.translate([-sx, -sy, 0.0])
            m.rotate(o3d.geometry.get_rotation_matrix_from_xyz([0, 0, rng.uniform(0, np.pi)]), center=[0, 0, 0])
            m.translate(base)
            self._add(m, SceneObject(name, "box", mat, base + [0, 0, h / 2]))
        elif kind == "cylinder":
            h = r * rng.uniform(1.0, 3.0 if tall else 2.5)
            m = o3d.geometry.TriangleMesh.create_cylinder(r, h, resolution=48, split=2)
            m.translate(base + [0, 0, h / 2])
            self._add(m, SceneObject(name, "cylinder", mat, base + [0, 0, h / 2], r))
        elif kind == "sphere":
            m = o3d.geometry.TriangleMesh.create_sphere(r, resolution=32)
            m.translate(base + [0, 0, r])
            self._add(m, SceneObject(name, "sphere", mat, base + [0, 0, r], r))
        elif kind == "cone":
            h = r * rng.uniform(1.2, 2.5)
            m = o3d.geometry.TriangleMesh.create_cone(r, h, resolution=48, split=2)
            m.translate(base)
            self._add(m, SceneObject(name, "cone", mat, base + [0, 0, h / 3]))
        else:  # torus lying on the desk
            tube = r * 0.3
            m = o3d.geometry.TriangleMesh.create_torus(r - tube, tube, radial_resolution=48, tubular_resolution=24)
            m.translate(base + [0, 0, tube])
            self._add(m, SceneObject(name, "torus", mat, base + [0, 0, tube]))

    # -- shading (pixels grouped by object with one stable sort instead of a mask per object)
    @staticmethod
    def _groups(gid: np.ndarray):
        order = np.argsort(gid, kind="stable")
        g_sorted = gid[order]
        starts = np.flatnonzero(np.r_[True, g_sorted[1:] != g_sorted[:-1]])
        ends = np.r_[starts[1:], len(g_sorted)]
        return order, [(int(g_sorted[a]), a, b) for a, b in zip(starts, ends)]

    def albedo(self, gid: np.ndarray, p_s: np.ndarray) -> np.ndarray:
        order, groups = self._groups(gid)
        p_sorted = p_s[order]
        out_sorted = np.zeros((len(gid), 3))
        for g, a, b in groups:
            if 0 <= g < len(self.objects):
                out_sorted[a:b] = _texture(self.objects[g].material, p_sorted[a:b])
        out = np.empty_like(out_sorted)
        out[order] = out_sorted
        return out

    def smooth_normals(self, gid: np.ndarray, p_s: np.ndarray, n_face: np.ndarray) -> np.ndarray:
        """Analytic normals on spheres and cylinder sides (the meshes are faceted)."""
        n = np.array(n_face, dtype=np.float64)
        curved = [i for i, o in enumerate(self.objects) if o.kind in ("sphere", "cylinder")]
        sel_any = np.isin(gid, curved)
        if not sel_any.any():
            return n
        idx = np.flatnonzero(sel_any)
        order, groups = self._groups(gid[idx])
        idx = idx[order]
        for g, a, b in groups:
            ob = self.objects[g]
            ii = idx[a:b]
            d = p_s[ii] - ob.centre_s
            if ob.kind == "cylinder":
                side = np.abs(n[ii, 2]) < 0.5
                d[:, 2] = 0.0
                d[~side] = n[ii][~side]
            n[ii] = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
        return n


def _texture(mat: Material, p: np.ndarray) -> np.ndarray:
    """Albedo (n, 3) in [0, 1] of a solid texture at points p (n, 3) in S [m]."""
    nz = ValueNoise(mat.seed)
    s = mat.scale
    if mat.pattern == "plaster":
        t = 0.55 * nz.fbm(p * s, 3) + 0.45 * nz.fbm(p * 9.0 * s + 5.0, 2)
        t = 0.6 + 0.4 * t
        return mat.color_a[None] * t[:, None]
    if mat.pattern == "wood":
        q = p * np.array([0.25, 1.0, 1.0])
        ring = np.sqrt(q[:, 1] ** 2 + q[:, 2] ** 2) * s + 3.0 * nz.fbm(p * 2.0, 3)
        g = np.abs(np.sin(np.pi * ring)) ** 0.6
        grain = nz.fbm(p * np.array([3.0, 40.0, 40.0]), 2)
        t = np.clip(0.7 * g + 0.3 * grain, 0, 1)[:, None]
        return (1 - t) * mat.color_b[None] + t * mat.color_a[None]
    if mat.pattern == "tiles":
        tile = 0.4
        u, v = p[:, 0] / tile, p[:, 1] / tile
        fu, fv = u - np.floor(u), v - np.floor(v)
        grout = (np.minimum(np.minimum(fu, 1 - fu), np.minimum(fv, 1 - fv)) < 0.025)
        cell = np.stack([np.floor(u), np.floor(v), np.zeros_like(u)], 1)
        tone = 0.7 + 0.3 * nz(cell * 0.999 + 0.5)
        t = tone * (0.8 + 0.2 * nz.fbm(p * 6.0, 4))
        col = mat.color_a[None] * t[:, None]
        col[grout] = 0.35 * mat.color_b
        return col
    if mat.pattern == "marble":
        t = 0.5 + 0.5 * np.sin(p[:, 0] * s + p[:, 2] * 0.5 * s + 6.0 * nz.fbm(p * 2.5, 4))
        t = t[:, None] ** 0.7
        return (1 - t) * mat.color_b[None] + t * mat.color_a[None]
    if mat.pattern == "checker":
        c = (np.floor(p[:, 0] * s) + np.floor(p[:, 1] * s) + np.floor(p[:, 2] * s)) % 2
        t = (0.25 + 0.75 * c) * (0.85 + 0.15 * nz.fbm(p * 15.0, 2))
        t = t[:, None]
        return (1 - t) * mat.color_b[None] + t * mat.color_a[None]
    if mat.pattern == "stripes":
        t = 0.5 + 0.5 * np.sign(np.sin((p[:, 0] + p[:, 1] + 0.3 * p[:, 2]) * s * np.pi + 2.0 * nz.fbm(p * 3.0, 2)))
        t = (0.2 + 0.8 * t) * (0.85 + 0.15 * nz.fbm(p * 20.0, 2))
        t = t[:, None]
        return (1 - t) * mat.color_b[None] + t * mat.color_a[None]
    if mat.pattern == "poster":
        n1 = nz.fbm(p * 3.0, 4)
        n2 = nz.fbm(p * 5.0 + 11.0, 3)
        c3 = np.array([0.95, 0.9, 0.8])
        col = np.where((n1 > 0.5)[:, None], mat.color_a[None], mat.color_b[None])
        col = np.where((n2 > 0.58)[:, None], c3[None], col)
        return col * (0.8 + 0.2 * nz.fbm(p * 25.0, 2))[:, None]
    # "noise"
    t = nz.fbm(p * s, 5)[:, None]
    return (1 - t) * mat.color_b[None] + t * mat.color_a[None]


# ---------------------------------------------------------------------------------------------- renderer


@dataclass
class RenderedFrame:
    rgb: np.ndarray  # (H, W, 3) uint8
    depth_raw: np.ndarray  # (H, W) uint16, depth_scale units, 0 = missing
    z_clean_m: np.ndarray  # (H, W) float32 noise-free depth (inf = no hit)
    geometry_ids: np.ndarray  # (H, W) int64 object index (-1 = none)


class SyntheticRenderer:
    """Renders frames of a scene placed around a camera trajectory (T_w_c, camera-to-world)."""

    def __init__(self, cfg: RenderConfig, T_w_c_all: np.ndarray) -> None:
        self.cfg = cfg
        self.cam = cfg.camera_model()
        self.T_w_s = estimate_scene_frame(T_w_c_all, cfg.scene)
        self.T_s_w = np.linalg.inv(self.T_w_s)
        cams_s = (self.T_s_w[:3, :3] @ T_w_c_all[:, :3, 3].T).T + self.T_s_w[:3, 3]
        self.scene = SyntheticScene(cfg.scene, self.T_w_s, cams_s, cfg.seed)
        H, W, ss = cfg.height, cfg.width, cfg.supersample
        off = (np.arange(ss) - (ss - 1) / 2) / ss
        u = (np.arange(W)[:, None] + off[None]).reshape(-1)
        v = (np.arange(H)[:, None] + off[None]).reshape(-1)
        uu, vv = np.meshgrid(u, v)  # (H*ss, W*ss)
        self.dirs_c = np.stack([(uu - self.cam.cx) / self.cam.fx, (vv - self.cam.cy) / self.cam.fy,
                                np.ones_like(uu)], -1).reshape(-1, 3).astype(np.float32)
        self.centre_index = (ss - 1) // 2  # the sub-sample at the pixel centre (ss odd)
        rng = np.random.default_rng([cfg.seed, 7])
        self.gain_phase = rng.uniform(0, 2 * np.pi, 2)

    def gain(self, t_rel_s: float) -> float:
        s = self.cfg.sensor
        a = s.exposure_drift
        return float(1.0 + a * np.sin(2 * np.pi * t_rel_s / s.exposure_period_s + self.gain_phase[0])
                     + 0.5 * a * np.sin(2 * np.pi * t_rel_s / (0.37 * s.exposure_period_s) + self.gain_phase[1]))

    def _cast(self, T_w_c: np.ndarray):
        T_s_c = self.T_s_w @ T_w_c
        rays = np.empty((len(self.dirs_c), 6), np.float32)
        rays[:, :3] = T_s_c[:3, 3]
        np.matmul(self.dirs_c, T_s_c[:3, :3].T.astype(np.float32), out=rays[:, 3:])
        d = rays[:, 3:]
        hit = self.scene.rcs.cast_rays(o3d.core.Tensor.from_numpy(rays))
        t = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy().astype(np.int64)
        n = hit["primitive_normals"].numpy()
        miss = ~np.isfinite(t)
        gid[miss] = -1
        t[miss] = np.inf
        return T_s_c, d, t, gid, n

    def _radiance(self, T_w_c: np.ndarray):
        T_s_c, d, t, gid, n_face = self._cast(T_w_c)
        ok = gid >= 0
        p = T_s_c[:3, 3] + d * np.where(ok, t, 0.0)[:, None]
        n = self.scene.smooth_normals(gid, p, n_face)
        flip = np.einsum("ij,ij->i", n, d) > 0
        n[flip] *= -1.0
        L = np.zeros((len(t), 3))
        if ok.any():
            pa, na = p[ok], n[ok]
            alb = self.scene.albedo(gid[ok], pa)
            to_l = self.scene.light_s - pa
            dist = np.linalg.norm(to_l, axis=1)
            lam = np.clip(np.einsum("ij,ij->i", na, to_l) / dist, 0.0, None)
            if self.scene.cfg.shadows:
                orig = pa + 2e-3 * na
                rays = o3d.core.Tensor(np.concatenate([orig, self.scene.light_s - orig], 1).astype(np.float32))
                th = self.scene.rcs.cast_rays(rays)["t_hit"].numpy()
                lam = np.where(th < 0.999, 0.25 * lam, lam)
            fill = 0.5 + 0.5 * np.einsum("ij,j->i", na, self.scene.fill_dir_s)
            amb = self.scene.cfg.ambient
            shade = amb * (0.6 + 0.4 * fill) + (1.0 - amb) * lam
            L[ok] = alb * shade[:, None]
        # cos of the incidence angle for the grazing-angle depth dropout
        cos_inc = np.abs(np.einsum("ij,ij->i", n, d)) / np.linalg.norm(d, axis=1)
        return L, t, gid, cos_inc

    def render_frame(self, stamp_s: float, T_w_c: np.ndarray, frame_index: int,
                     T_w_c_blur: np.ndarray | None = None) -> RenderedFrame:
        """One frame; ``T_w_c_blur`` (S, 4, 4) = sub-frame poses for motion blur (None = no blur)."""
        cfg, s = self.cfg, self.cfg.sensor
        H, W, ss = cfg.height, cfg.width, cfg.supersample
        L, t, gid, cos_inc = self._radiance(T_w_c)
        if T_w_c_blur is not None and len(T_w_c_blur) > 1:
            acc = np.zeros_like(L)
            for T in T_w_c_blur:
                acc += self._radiance(T)[0]
            L = acc / len(T_w_c_blur)
        img = L.reshape(H, ss, W, ss, 3).mean(axis=(1, 3)) if ss > 1 else L.reshape(H, W, 3)
        c = self.centre_index
        z = t.reshape(H * ss, W * ss)[c::ss, c::ss] if ss > 1 else t.reshape(H, W)
        g = gid.reshape(H * ss, W * ss)[c::ss, c::ss] if ss > 1 else gid.reshape(H, W)
        ci = cos_inc.reshape(H * ss, W * ss)[c::ss, c::ss] if ss > 1 else cos_inc.reshape(H, W)
        rng = np.random.default_rng([cfg.seed, frame_index])
        # colour: gain drift, noise, 8-bit
        img = 255.0 * self.gain(stamp_s) * img
        if s.image_noise_sigma > 0:
            img = img + rng.normal(0.0, s.image_noise_sigma, img.shape)
        rgb = np.clip(np.rint(img), 0, 255).astype(np.uint8)
        # depth: noise, holes, quantisation
        zf = np.where(np.isfinite(z), z, 0.0)
        valid = np.isfinite(z) & (z >= s.depth_min_m) & (z <= s.depth_max_m)
        valid &= ci >= np.cos(np.deg2rad(s.grazing_max_deg))
        if s.edge_dropout_prob > 0:
            pad = np.pad(zf, 1, mode="edge")
            jump = np.maximum.reduce([np.abs(pad[1:-1, :-2] - zf), np.abs(pad[1:-1, 2:] - zf),
                                      np.abs(pad[:-2, 1:-1] - zf), np.abs(pad[2:, 1:-1] - zf)])
            edge = jump > s.edge_rel_jump * zf
            valid &= ~(edge & (rng.random(zf.shape) < s.edge_dropout_prob))
        if s.random_dropout > 0:
            valid &= rng.random(zf.shape) >= s.random_dropout
        zn = zf + (rng.normal(0.0, 1.0, zf.shape) * s.depth_noise_k_per_m * zf**2 if s.depth_noise_k_per_m > 0 else 0.0)
        raw = np.clip(np.rint(zn * cfg.depth_scale), 0, 65535).astype(np.uint16)
        raw[~valid] = 0
        return RenderedFrame(rgb, raw, z.astype(np.float32), g)


def frame_stamps(traj: np.ndarray, cfg: RenderConfig) -> np.ndarray:
    """Frame stamps at ``fps`` inside the trajectory's span, from start_s for duration_s."""
    t0 = traj[0, 0] + cfg.start_s
    t1 = traj[-1, 0] if cfg.duration_s is None else min(traj[-1, 0], t0 + cfg.duration_s)
    if t1 < t0:
        raise ConfigError(f"render: start_s={cfg.start_s} is beyond the trajectory's {traj[-1, 0] - traj[0, 0]:.3f} s")
    n = int(math.floor((t1 - t0) * cfg.fps + 1e-9)) + 1
    stamps = np.round(t0 + np.arange(n) / cfg.fps, 6)  # exactly the 6-decimal names in rgb.txt
    return stamps[(stamps >= traj[0, 0]) & (stamps <= traj[-1, 0])]


def orbit_trajectory(duration_s: float = 10.0, rate_hz: float = 100.0, radius_m: float = 1.8,
                     height_m: float = 0.8, revolutions: float = 0.25, wobble_m: float = 0.05,
                     t0_s: float = 0.0) -> np.ndarray:
    """A built-in TUM trajectory (z up): the camera circles the origin at ``radius_m``, ``height_m``
    above it, looking at a point 0.3 m below the origin (like a hand-held loop around a desk)."""
    t = np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz)
    a = 2 * np.pi * revolutions * t / duration_s
    pos = np.stack([radius_m * np.cos(a), radius_m * np.sin(a),
                    height_m + wobble_m * np.sin(2 * np.pi * t / 3.1)], 1)
    target = np.array([0.0, 0.0, -0.3])
    T = np.tile(np.eye(4), (len(t), 1, 1))
    for i, c in enumerate(pos):
        z = (target - c) / np.linalg.norm(target - c)
        x = np.cross(z, [0.0, 0.0, 1.0])
        x /= np.linalg.norm(x)
        T[i, :3, :3] = np.stack([x, np.cross(z, x), z], 1)
        T[i, :3, 3] = c
    from app.rgbd.tum import matrices_to_tum

    return matrices_to_tum(t + t0_s, T)


def render_sequence(traj: np.ndarray, out_dir: Path, cfg: RenderConfig,
                    on_step: Callable[[], None] | None = None, source: str = "",
                    log: Callable[[str], None] | None = None) -> dict:
    """Write a complete TUM sequence into ``out_dir``; ``render.json`` (written last) marks completion.

    traj: (M, 8) TUM rows (camera-to-world). Returns the render info dict.
    """
    out_dir = Path(out_dir)
    stamps = frame_stamps(traj, cfg)
    T_w_c, ok = interpolate_poses(traj, stamps)
    if not ok.all():
        raise ConfigError("render: frame stamps outside the trajectory")  # cannot happen by construction
    t_start = time.perf_counter()
    renderer = SyntheticRenderer(cfg, tum_to_matrices(traj))
    t_scene = time.perf_counter() - t_start
    (out_dir / "rgb").mkdir(parents=True, exist_ok=True)
    (out_dir / "depth").mkdir(exist_ok=True)
    info_path = out_dir / RENDER_INFO_FILE
    if info_path.exists():
        info_path.unlink()
    s = cfg.sensor
    names = [f"{t:.6f}" for t in stamps]
    frame_s = []
    for i, (t, T) in enumerate(zip(stamps, T_w_c)):
        t0 = time.perf_counter()
        blur = None
        if s.motion_blur_samples > 1 and s.exposure_time_s > 0:
            sub = t + (np.arange(s.motion_blur_samples) / (s.motion_blur_samples - 1) - 0.5) * s.exposure_time_s
            sub = np.clip(sub, traj[0, 0], traj[-1, 0])
            blur = interpolate_poses(traj, sub)[0]
        fr = renderer.render_frame(float(t - stamps[0]), T, i, blur)
        cv2.imwrite(str(out_dir / "rgb" / f"{names[i]}.png"), fr.rgb[:, :, ::-1])
        cv2.imwrite(str(out_dir / "depth" / f"{names[i]}.png"), fr.depth_raw)
        frame_s.append(time.perf_counter() - t0)
        if on_step is not None:
            on_step()
    hdr = f"synthetic sequence rendered by slamlab from {source or 'a trajectory'}"
    for kind in ("rgb", "depth"):
        with open(out_dir / f"{kind}.txt", "w", encoding="utf-8") as f:
            f.write(f"# {'color images' if kind == 'rgb' else 'depth maps'}\n# {hdr}\n# timestamp filename\n")
            for n in names:
                f.write(f"{n} {kind}/{n}.png\n")
    write_tum_trajectory(out_dir / "groundtruth.txt", stamps, T_w_c, header=f"ground truth trajectory\n{hdr}")
    fs = np.asarray(frame_s)
    info = {
        "format_version": RENDER_FORMAT_VERSION,
        "config_hash": cfg.config_hash(traj),
        "config": cfg.model_dump(mode="json"),
        "source_trajectory": source,
        "frames": len(stamps),
        "K": renderer.cam.K.tolist(),
        "T_w_s": renderer.T_w_s.tolist(),
        "scene_objects": [o.name for o in renderer.scene.objects],
        "timing": {"scene_build_s": t_scene, "frame_median_s": float(np.median(fs)),
                   "frame_max_s": float(fs.max()), "total_s": float(time.perf_counter() - t_start)},
        "complete": True,
    }
    info_path.write_text(json.dumps(info, indent=2))
    if log is not None:
        log(f"rendered {len(stamps)} frames into {out_dir} in {info['timing']['total_s']:.1f} s "
            f"({1e3 * info['timing']['frame_median_s']:.0f} ms/frame median)")
    return info


def existing_render_matches(out_dir: Path, cfg: RenderConfig, traj: np.ndarray) -> bool:
    """True when ``out_dir`` holds a complete render of exactly this config and trajectory."""
    p = Path(out_dir) / RENDER_INFO_FILE
    if not p.is_file():
        return False
    try:
        info = json.loads(p.read_text())
    except json.JSONDecodeError:
        return False
    return bool(info.get("complete")) and info.get("config_hash") == cfg.config_hash(traj)

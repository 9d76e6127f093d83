"""TSDF map of the keyframes at their optimised poses (Open3D tensor ``VoxelBlockGrid``).

(The legacy ``ScalableTSDFVolume`` of the open3d 0.20 CPU wheel here extracts nothing -- 0 points even
from a single clean synthetic frame with identity pose, while ``UniformTSDFVolume`` and the tensor
``VoxelBlockGrid`` work -- so the voxel-block grid is used.)

Inputs per keyframe: colour (H,W,3) uint8 RGB, depth in METRES (H,W) float (0 or non-finite =
invalid), intrinsics K (3x3, pixels), pose ``T_w_c`` (camera-to-world). Open3D's ``integrate`` takes the
extrinsic ``T_c_w`` (world-to-camera): we pass ``inv(T_w_c)``; depth scale 1.0 (metres in).

Outputs (:func:`export_map`): ``<name>_mesh.ply`` (marching cubes, vertex colours),
``<name>_cloud.ply`` (coloured points, voxel-downsampled) and ``<name>_top.png``: the points seen
from above (projected on ``top_view_plane``), coloured, with the trajectory overlaid, so a report
reader can judge the map without a 3-D viewer.
"""
from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import Field

from app.core.config import StrictModel
from factors.se3 import inv_se3

_PLANE_AXES = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}
# at most this many points are drawn in the top view (random subset, seeded)
TOP_VIEW_MAX_POINTS = 150_000


class TSDFMapConfig(StrictModel):
    voxel_length_m: float = Field(0.01, description="TSDF voxel edge length [m].")
    sdf_trunc_m: float = Field(
        0.04, description="Truncation distance of the signed distance [m] (~4 voxels).")
    depth_trunc_m: float = Field(4.0, description="Depth beyond this is not integrated [m].")
    min_weight: float = Field(
        0.5, description="Voxels whose integration weight is not above this are not extracted (Open3D compares "
        "strictly: 1.0 drops everything seen by one frame only; 0.5 keeps single observations).")
    block_resolution: int = Field(8, description="Voxels per block edge of the tensor VoxelBlockGrid.")
    block_count: int = Field(
        4000, description="Initial hash-map capacity in blocks (Open3D grows it on demand); allocated up front: "
        "block_count * block_resolution^3 * 5 floats (4000 * 512 * 20 B = 41 MB).")
    keyframe_stride: int = Field(1, description="Integrate every N-th keyframe.")
    cloud_voxel_m: float = Field(
        0.01, description="Voxel size for downsampling the exported point cloud [m]; 0 = no downsampling.")
    top_view_plane: Literal["xy", "xz", "yz"] = Field(
        "xy", description="World-frame plane the top-view PNG projects on (the ground plane): 'xy' looks "
        "along z, 'xz' along y, 'yz' along x.")
    top_view_dpi: int = Field(110, description="Resolution of the top-view PNG [dots per inch].")
    top_view_point_size: float = Field(2.0, description="Marker area of the top-view points [pt^2] (matplotlib).")
    seed: int = Field(
        0, description="Seed of the random subset of points drawn in the top view (at most 150000).")


@dataclass
class MapFrame:
    rgb: np.ndarray  # (H,W,3) uint8
    depth_m: np.ndarray  # (H,W) float, metres
    K: np.ndarray  # (3,3)
    T_w_c: np.ndarray  # (4,4)


@dataclass
class MapExport:
    mesh_ply: Path
    cloud_ply: Path
    top_view_png: Path
    vertices: int
    triangles: int
    points: int
    frames_integrated: int

    def as_dict(self) -> dict:
        return {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(self).items()}


def integrate(frames: Iterable[MapFrame], cfg: TSDFMapConfig | None = None):
    """Fuse the frames; returns (open3d.t VoxelBlockGrid, number of frames integrated)."""
    import open3d as o3d
    import open3d.core as o3c

    cfg = cfg or TSDFMapConfig()
    device = o3c.Device("CPU:0")
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight", "color"), attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
        attr_channels=((1), (1), (3)), voxel_size=cfg.voxel_length_m,
        block_resolution=cfg.block_resolution, block_count=cfg.block_count, device=device)
    # the tensor API's truncation is in voxels: sdf_trunc = trunc_voxel_multiplier * voxel_size
    trunc_mult = cfg.sdf_trunc_m / cfg.voxel_length_m
    n = 0
    for k, f in enumerate(frames):
        if k % cfg.keyframe_stride:
            continue
        depth = np.asarray(f.depth_m, dtype=np.float32).copy()
        depth[~np.isfinite(depth)] = 0.0
        h, w = depth.shape
        rgb = np.asarray(f.rgb)[..., :3]
        if rgb.shape[:2] != (h, w):
            raise ValueError(f"frame {k}: colour {rgb.shape[:2]} and depth {(h, w)} differ in size")
        color = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0))
        depth_img = o3d.t.geometry.Image(o3c.Tensor(depth))
        K = o3c.Tensor(np.asarray(f.K, dtype=np.float64))
        T_c_w = o3c.Tensor(inv_se3(f.T_w_c))
        blocks = vbg.compute_unique_block_coordinates(depth_img, K, T_c_w, 1.0, cfg.depth_trunc_m,
                                                      trunc_mult)
        vbg.integrate(blocks, depth_img, color, K, K, T_c_w, 1.0, cfg.depth_trunc_m, trunc_mult)
        n += 1
    return vbg, n


def plot_top_view(points: np.ndarray, colors: np.ndarray, trajectory_T_w_c: np.ndarray | None,
                  path: Path, cfg: TSDFMapConfig, title: str = "map (top view)") -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    a, b = _PLANE_AXES[cfg.top_view_plane]
    fig = Figure(figsize=(7, 7))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    if len(points):
        if len(points) > TOP_VIEW_MAX_POINTS:
            idx = np.random.default_rng(cfg.seed).choice(len(points), TOP_VIEW_MAX_POINTS, replace=False)
            points, colors = points[idx], colors[idx]
        # draw low points first so the top surface is what one sees from above
        c = 3 - a - b
        order = np.argsort(points[:, c])
        ax.scatter(points[order, a], points[order, b], c=np.clip(colors[order], 0, 1), s=cfg.top_view_point_size,
                   marker=".", linewidths=0, rasterized=True)
    if trajectory_T_w_c is not None and len(trajectory_T_w_c):
        t = np.asarray(trajectory_T_w_c)[:, :3, 3]
        ax.plot(t[:, a], t[:, b], "-", color="crimson", lw=1.5, label="trajectory")
        ax.plot(t[0, a], t[0, b], "o", color="crimson", ms=5, label="start")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"{'xyz'[a]} [m]")
    ax.set_ylabel(f"{'xyz'[b]} [m]")
    ax.set_title(title)
    ax.grid(True, lw=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=cfg.top_view_dpi)
    return path


def export_map(volume, out_dir: Path, trajectory_T_w_c: np.ndarray | None = None,
               cfg: TSDFMapConfig | None = None, name: str = "map", frames_integrated: int = 0
               ) -> MapExport:
    import open3d as o3d

    cfg = cfg or TSDFMapConfig()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    mesh = volume.extract_triangle_mesh(weight_threshold=cfg.min_weight).to_legacy()
    mesh.compute_vertex_normals()
    # the coloured cloud is the mesh's vertex set: VoxelBlockGrid.extract_point_cloud of open3d 0.20
    # returned only a few hundred points, biased by ~2 voxels, on the test scene (the mesh is right)
    cloud = o3d.geometry.PointCloud(mesh.vertices)
    cloud.colors = mesh.vertex_colors
    if cfg.cloud_voxel_m > 0 and len(cloud.points):
        cloud = cloud.voxel_down_sample(cfg.cloud_voxel_m)
    mesh_p, cloud_p, top_p = (out_dir / f"{name}_mesh.ply", out_dir / f"{name}_cloud.ply",
                              out_dir / f"{name}_top.png")
    o3d.io.write_triangle_mesh(str(mesh_p), mesh)
    o3d.io.write_point_cloud(str(cloud_p), cloud)
    pts, cols = np.asarray(cloud.points), np.asarray(cloud.colors)
    if len(cols) != len(pts):
        cols = np.full((len(pts), 3), 0.3)
    plot_top_view(pts, cols, trajectory_T_w_c, top_p, cfg)
    return MapExport(mesh_p, cloud_p, top_p, len(mesh.vertices), len(mesh.triangles), len(pts),
                     frames_integrated)


def build_and_export(frames: Iterable[MapFrame], out_dir: Path, cfg: TSDFMapConfig | None = None,
                     name: str = "map") -> MapExport:
    """Integrate the frames (streamed: images are not kept) and write mesh, cloud and top view, with
    the frames' poses as the trajectory."""
    cfg = cfg or TSDFMapConfig()
    poses: list[np.ndarray] = []

    def tap():
        for f in frames:
            poses.append(np.asarray(f.T_w_c, dtype=float))
            yield f

    vol, n = integrate(tap(), cfg)
    traj = np.stack(poses) if poses else None
    return export_map(vol, out_dir, traj, cfg, name, n)

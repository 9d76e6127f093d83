"""TSDF map export on a few analytically rendered depth frames (a wall with a box in front)."""
from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest

from app.rgbd.backend.tsdf import MapFrame, TSDFMapConfig, build_and_export

W, H, F = 160, 120, 120.0  # pixels, focal length [px]
WALL_Y_M, BOX_Y_M, BOX_HALF_M = 2.0, 1.5, 0.3  # wall plane y = 2, box front face y = 1.5
VOXEL_M = 0.02
# extracted surface points lie within ~1 voxel of the analytic surfaces (marching-cubes / TSDF
# interpolation error is a fraction of a voxel; allow 1.5 voxels)
SURFACE_TOL_M = 1.5 * VOXEL_M

K = np.array([[F, 0, W / 2 - 0.5], [0, F, H / 2 - 0.5], [0, 0, 1.0]])
R_W_C = np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]])  # camera z -> world +y, camera y -> world -z


def _render(T_w_c):
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    d_c = np.stack([(u - K[0, 2]) / F, (v - K[1, 2]) / F, np.ones_like(u, float)], axis=-1)
    d_w = d_c @ T_w_c[:3, :3].T
    o = T_w_c[:3, 3]
    depth = (WALL_Y_M - o[1]) / d_w[..., 1]  # ray parameter = depth because d_c.z = 1
    t_box = (BOX_Y_M - o[1]) / d_w[..., 1]
    hit = o + t_box[..., None] * d_w
    on_box = (np.abs(hit[..., 0]) < BOX_HALF_M) & (np.abs(hit[..., 2]) < BOX_HALF_M)
    depth = np.where(on_box, t_box, depth)
    p = o + depth[..., None] * d_w
    checker = ((np.floor(p[..., 0] * 5) + np.floor(p[..., 2] * 5)) % 2).astype(bool)
    rgb = np.where(checker[..., None], [200, 60, 40], [40, 160, 220]).astype(np.uint8)
    rgb[on_box] = [230, 220, 30]
    return rgb, depth.astype(np.float32)


def _frames(n=4):
    out = []
    for k in range(n):
        T = np.eye(4)
        T[:3, :3] = R_W_C
        T[:3, 3] = [0.1 * k - 0.15, 0.0, 0.05 * k]
        rgb, depth = _render(T)
        out.append(MapFrame(rgb, depth, K, T))
    return out


def test_map_export_produces_mesh_cloud_and_top_view(tmp_path):
    cfg = TSDFMapConfig(voxel_length_m=VOXEL_M, sdf_trunc_m=4 * VOXEL_M, cloud_voxel_m=VOXEL_M,
                        top_view_plane="xy")
    res = build_and_export(_frames(), tmp_path, cfg)
    assert res.frames_integrated == 4
    assert res.triangles > 100 and res.vertices > 100 and res.points > 100
    mesh = o3d.io.read_triangle_mesh(str(res.mesh_ply))
    assert len(mesh.triangles) == res.triangles and mesh.has_vertex_colors()
    cloud = o3d.io.read_point_cloud(str(res.cloud_ply))
    pts = np.asarray(cloud.points)
    # every point is on the wall or on the box's front face
    d_wall = np.abs(pts[:, 1] - WALL_Y_M)
    d_box = np.where((np.abs(pts[:, 0]) < BOX_HALF_M + SURFACE_TOL_M)
                     & (np.abs(pts[:, 2]) < BOX_HALF_M + SURFACE_TOL_M),
                     np.abs(pts[:, 1] - BOX_Y_M), np.inf)
    d = np.minimum(d_wall, d_box)
    assert np.quantile(d, 0.95) < SURFACE_TOL_M
    # the rest are TSDF jump-edge artefacts along the box silhouette, inside the truncation band
    assert d.max() < cfg.sdf_trunc_m
    assert np.sum(d_wall < SURFACE_TOL_M) > np.sum(d_box < SURFACE_TOL_M)
    assert np.sum(d_box < SURFACE_TOL_M) > 20  # the box is in the map, not only the wall
    # colours survived integration: the box is yellow
    cols = np.asarray(cloud.colors)[d_box < SURFACE_TOL_M]
    assert np.median(cols[:, 2]) < 0.5 < np.median(cols[:, 0])
    png = res.top_view_png.read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000


def test_mismatched_frame_sizes_are_refused(tmp_path):
    f = _frames(1)[0]
    bad = MapFrame(f.rgb[:-1], f.depth_m, f.K, f.T_w_c)
    with pytest.raises(ValueError, match="differ in size"):
        build_and_export([bad], tmp_path)


def test_single_frame_map_is_not_empty(tmp_path):
    res = build_and_export(_frames(1), tmp_path, TSDFMapConfig(voxel_length_m=VOXEL_M))
    assert res.frames_integrated == 1 and res.triangles > 100

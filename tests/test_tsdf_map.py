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
BOX_RGB = (230, 220, 30)
WALL_RGBS = ((200, 60, 40), (40, 160, 220))  # the wall's checker colours
# The map ends up to ~1.5 voxels inside the analytic frustum footprint (marching cubes needs a voxel of
# support beyond the last observed surface; measured 0.032 m at the bottom edge): allow 2 voxels.
EXTENT_TOL_M = 2 * VOXEL_M
# The single-frame mesh area is 2.5 % below the analytic visible area (measured 4.853 vs 4.976 m^2: the mesh
# stops half a voxel short of the image border and of the box silhouette): 5 %.
AREA_REL_TOL = 0.05
# Top-view PNG: marker antialiasing blends point colours with the white background (8-bit levels); positions
# read from it are good to ~2 markers, ~0.02 m at 200 px/m (measured errors: 0.007 m width, 0.004 m depth).
COLOUR_TOL = 40
TOP_VIEW_TOL_M = 0.05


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
    rgb = np.where(checker[..., None], WALL_RGBS[0], WALL_RGBS[1]).astype(np.uint8)
    rgb[on_box] = BOX_RGB
    return rgb, depth.astype(np.float32)


def _camera_xz(k):
    return 0.1 * k - 0.15, 0.05 * k


def _frames(n=4):
    out = []
    for k in range(n):
        T = np.eye(4)
        T[:3, :3] = R_W_C
        x, z = _camera_xz(k)
        T[:3, 3] = [x, 0.0, z]
        rgb, depth = _render(T)
        out.append(MapFrame(rgb, depth, K, T))
    return out


def _wall_footprint(n):
    """(x_min, x_max, z_min, z_max) of the wall seen by the first ``n`` cameras: the rays through the extreme
    pixel centres (u = 0, W - 1; v = 0, H - 1) from each camera centre, at the wall's distance."""
    half_x = (W / 2 - 0.5) / F * WALL_Y_M
    half_z = (H / 2 - 0.5) / F * WALL_Y_M
    xs, zs = zip(*(_camera_xz(k) for k in range(n)))
    return min(xs) - half_x, max(xs) + half_x, min(zs) - half_z, max(zs) + half_z


def _pixels(img, rgb):
    """(row, column) of the top-view pixels drawn in colour ``rgb``."""
    return np.argwhere(np.abs(img.astype(int) - np.asarray(rgb)).max(axis=-1) < COLOUR_TOL)


def test_map_export_mesh_and_cloud_cover_the_scene(tmp_path):
    cfg = TSDFMapConfig(voxel_length_m=VOXEL_M, sdf_trunc_m=4 * VOXEL_M, cloud_voxel_m=VOXEL_M,
                        top_view_plane="xy")
    res = build_and_export(_frames(), tmp_path, cfg)
    assert res.frames_integrated == 4
    mesh = o3d.io.read_triangle_mesh(str(res.mesh_ply))
    assert len(mesh.triangles) == res.triangles and len(mesh.vertices) == res.vertices and mesh.has_vertex_colors()
    cloud = o3d.io.read_point_cloud(str(res.cloud_ply))
    pts = np.asarray(cloud.points)
    assert len(pts) == res.points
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
    # the wall covers the union of the four frusta's footprints, no less and no more
    wall = pts[d_wall < SURFACE_TOL_M]
    extent = (wall[:, 0].min(), wall[:, 0].max(), wall[:, 2].min(), wall[:, 2].max())
    np.testing.assert_allclose(extent, _wall_footprint(4), atol=EXTENT_TOL_M)


def test_top_view_shows_box_in_front_of_wall_at_scale(tmp_path):
    """The top-view PNG (x right, y up) draws the box 0.5 m in front of the wall with its true width: positions
    read back from the picture, with the wall's known length as the ruler."""
    from PIL import Image

    cfg = TSDFMapConfig(voxel_length_m=VOXEL_M, sdf_trunc_m=4 * VOXEL_M, cloud_voxel_m=VOXEL_M,
                        top_view_plane="xy")
    img = np.asarray(Image.open(build_and_export(_frames(), tmp_path, cfg).top_view_png).convert("RGB"))
    wall = np.concatenate([_pixels(img, c) for c in WALL_RGBS])
    wall_row = np.median(wall[:, 0])
    wall = wall[np.abs(wall[:, 0] - wall_row) < 3]  # the wall's line, not the trajectory or the legend
    x_min, x_max, _, _ = _wall_footprint(4)
    px_per_m = np.ptp(wall[:, 1]) / (x_max - x_min)
    box = _pixels(img, BOX_RGB)
    assert np.ptp(box[:, 1]) / px_per_m == pytest.approx(2 * BOX_HALF_M, abs=TOP_VIEW_TOL_M)
    assert (np.median(box[:, 0]) - wall_row) / px_per_m == pytest.approx(WALL_Y_M - BOX_Y_M, abs=TOP_VIEW_TOL_M)


def test_mismatched_frame_sizes_are_refused(tmp_path):
    f = _frames(1)[0]
    bad = MapFrame(f.rgb[:-1], f.depth_m, f.K, f.T_w_c)
    with pytest.raises(ValueError, match="differ in size"):
        build_and_export([bad], tmp_path)


def test_single_frame_mesh_area_is_the_visible_area(tmp_path):
    """One frame: the mesh covers what the camera sees, the wall footprint less the box's shadow on it plus the
    box's front face, computed from the scene geometry."""
    res = build_and_export(_frames(1), tmp_path, TSDFMapConfig(voxel_length_m=VOXEL_M))
    assert res.frames_integrated == 1
    x_min, x_max, z_min, z_max = _wall_footprint(1)
    cam_x, cam_z = _camera_xz(0)
    shadow_scale = WALL_Y_M / BOX_Y_M  # the box's silhouette, projected from the camera centre onto the wall
    sx = (np.array([-BOX_HALF_M, BOX_HALF_M]) - cam_x) * shadow_scale + cam_x
    sz = (np.array([-BOX_HALF_M, BOX_HALF_M]) - cam_z) * shadow_scale + cam_z
    assert x_min < sx[0] and sx[1] < x_max and z_min < sz[0] and sz[1] < z_max  # the shadow is inside the view
    visible_m2 = (x_max - x_min) * (z_max - z_min) - np.ptp(sx) * np.ptp(sz) + (2 * BOX_HALF_M) ** 2
    area = o3d.io.read_triangle_mesh(str(res.mesh_ply)).get_surface_area()
    assert area == pytest.approx(visible_m2, rel=AREA_REL_TOL)

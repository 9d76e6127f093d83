"""Image pyramids of RGB-D frames (exercise 4.2 (a): the exercise's ``downscale``).

``downscale(gray, depth, K)`` halves the resolution:

- intensity: mean of each 2x2 block;
- depth: mean of the VALID (non-zero) depths of each 2x2 block, 0 where none is valid (averaging an
  invalid 0 in would invent depths that no surface has);
- intrinsics: ``fx' = fx/2, fy' = fy/2, cx' = (cx + 0.5)/2 - 0.5, cy' = (cy + 0.5)/2 - 0.5``.

Pixel-centre convention (0-based, as everywhere in slamlab): the centre of pixel (u, v) is at the integer
coordinates (u, v). Coarse pixel u' covers fine pixels 2u' and 2u'+1, so its centre is the fine
coordinate 2u' + 0.5, i.e. ``u = 2u' + 0.5  <=>  u' = (u + 0.5)/2 - 0.5``. Applying this to
``u = fx X/Z + cx`` gives ``u' = (fx/2) X/Z + (cx + 0.5)/2 - 0.5`` — the formulas above. (Dividing cx by 2
alone would shift every coarse image by a quarter pixel against its projection model.)

Odd widths/heights drop their last column/row. Images are float32 (intensity in whatever unit the caller
uses — slamlab's loaders give [0, 1]; depth in metres, 0 = invalid); K is 3x3 float64.
"""
from __future__ import annotations

import types
from dataclasses import dataclass, field

import numpy as np
from numba import njit, prange

from factors.photometric import select_threading_layer
from factors.photometric import backproject, depth_gradients, image_gradients, pack_target_gradients
from factors.photometric import select_gradient_pixels


def _downscale_py(gray, depth):
    h = gray.shape[0] // 2
    w = gray.shape[1] // 2
    g2 = np.empty((h, w), dtype=np.float32)
    d2 = np.empty((h, w), dtype=np.float32)
    for y in prange(h):
        for x in range(w):
            y0 = 2 * y
            x0 = 2 * x
            g2[y, x] = 0.25 * (gray[y0, x0] + gray[y0, x0 + 1] + gray[y0 + 1, x0] + gray[y0 + 1, x0 + 1])
            s = 0.0
            n = 0
            for dy in range(2):
                for dx in range(2):
                    d = depth[y0 + dy, x0 + dx]
                    if d > 0.0:
                        s += d
                        n += 1
            d2[y, x] = s / n if n > 0 else 0.0
    return g2, d2


# one Python body, two compilations: the parallel one for the tracking thread, the serial one for the
# frame reader's thread (app/rgbd/tum.py, decoding at a pyramid level), which runs beside the alignment on
# the other core and must not start OpenMP threads of its own; prange is range in the serial one, so both
# give the same images. numba's on-disk cache is keyed by the function's qualified name and first line, so
# the serial compilation gets its own name: with one name both compilations shared one cache entry and the
# reader's "serial" halving could load the parallel code (measured: 3.98 ms thread / 7.98 ms process CPU
# per 640x480 frame, OpenMP threads started from the reader's thread)
_downscale_serial_py = types.FunctionType(_downscale_py.__code__, _downscale_py.__globals__, "_downscale_serial_py")
_downscale_serial_py.__qualname__ = "_downscale_serial_py"
_downscale_kernel = njit(cache=True, nogil=True, parallel=True)(_downscale_py)
_downscale_serial = njit(cache=True, nogil=True)(_downscale_serial_py)


@njit(cache=True, nogil=True)
def reference_depth_edges(depth, rel_tol, dilation_px):
    """Mask of the pixels with valid depth next to a depth discontinuity: a pixel ``Z > 0`` is marked when
    one of its 8 neighbours inside the image has no depth (``<= 0``) or a depth off ``Z`` by more than
    ``rel_tol * Z``; the marks are then dilated by a square of ``dilation_px`` pixels (Chebyshev radius),
    restricted to the pixels with depth. Neighbours outside the image do not mark (the border is not an
    edge). A reference pixel there may carry the other surface's depth when the depth is registered to
    the colour image only approximately (7-Scenes: two unregistered cameras)."""
    h, w = depth.shape
    edge = np.zeros((h, w), dtype=np.bool_)
    for y in range(h):
        for x in range(w):
            z = depth[y, x]
            if not z > 0.0:
                continue
            tol = rel_tol * z
            hit = False
            for dy in range(-1, 2):
                yy = y + dy
                if yy < 0 or yy >= h:
                    continue
                for dx in range(-1, 2):
                    xx = x + dx
                    if xx < 0 or xx >= w or (dy == 0 and dx == 0):
                        continue
                    zn = depth[yy, xx]
                    if not zn > 0.0 or abs(zn - z) > tol:
                        hit = True
            edge[y, x] = hit
    if dilation_px <= 0:
        return edge
    out = np.zeros((h, w), dtype=np.bool_)
    k = dilation_px
    for y in range(h):
        for x in range(w):
            if not edge[y, x]:
                continue
            for yy in range(max(0, y - k), min(h, y + k + 1)):
                for xx in range(max(0, x - k), min(w, x + k + 1)):
                    if depth[yy, xx] > 0.0:
                        out[yy, xx] = True
    return out


def scale_intrinsics(K: np.ndarray, sx: float = 0.5, sy: float | None = None) -> np.ndarray:
    """Intrinsics of the image resized by ``sx`` horizontally and ``sy`` (default ``sx``) vertically,
    pixel centres at integer coordinates (see the module docstring): ``u' = (u + 0.5) sx - 0.5``, so
    ``fx' = fx sx``, ``skew' = skew sx``, ``cx' = (cx + 0.5) sx - 0.5`` and likewise ``fy', cy'`` with
    ``sy``. The default halves the resolution (one pyramid level)."""
    sy = sx if sy is None else sy
    K = np.asarray(K, dtype=float)
    K2 = K.copy()
    K2[0, :2] = K[0, :2] * sx
    K2[1, 1] = K[1, 1] * sy
    K2[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return K2


def downscale(gray: np.ndarray, depth: np.ndarray, K: np.ndarray, parallel: bool = True
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half-resolution ``(gray, depth, K)``: 2x2 intensity mean, mean of valid depths, scaled K.
    ``parallel=False`` runs the same kernel on the calling thread only (the frame reader)."""
    gray = np.ascontiguousarray(gray, dtype=np.float32)
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    if gray.ndim != 2 or gray.shape != depth.shape:
        raise ValueError(f"gray {gray.shape} and depth {depth.shape} must be 2-D images of one size")
    if gray.shape[0] < 2 or gray.shape[1] < 2:
        raise ValueError(f"image {gray.shape} too small to downscale")
    g2, d2 = (_downscale_kernel if parallel else _downscale_serial)(gray, depth)
    return g2, d2, scale_intrinsics(K)


def level_intrinsics(K: np.ndarray, level: int) -> np.ndarray:
    """Intrinsics of pyramid level ``level`` (``level`` halvings of :func:`scale_intrinsics`)."""
    K = np.asarray(K, dtype=float)
    for _ in range(level):
        K = scale_intrinsics(K)
    return K


@dataclass
class PyramidLevel:
    """One pyramid level: ``level`` 0 = input resolution, each level halves it.

    Gradients (intensity and depth) are computed on first use and cached: a frame used only as the
    reference of an alignment never needs them.
    """

    level: int
    gray: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    _grad: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    _dgrad: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    _points: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    _packed: np.ndarray | None = field(default=None, repr=False)
    _selected: dict[tuple, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.gray.shape  # (height, width)

    @property
    def gradients(self) -> tuple[np.ndarray, np.ndarray]:
        """Central-difference intensity gradients (gx, gy) per pixel."""
        if self._grad is None:
            self._grad = image_gradients(self.gray)
        return self._grad

    @property
    def packed(self) -> np.ndarray:
        """``(H, W, 4)`` float32 ``[I, gx, gy, Z]``: the layout the alignment kernels read as target."""
        if self._packed is None:
            # the intensity gradients in the same pass: the same values as packing self.gradients
            self._packed = pack_target_gradients(self.gray, self.depth)
        return self._packed

    @property
    def depth_gradients(self) -> tuple[np.ndarray, np.ndarray]:
        """Depth gradients [m/px], NaN next to invalid depth."""
        if self._dgrad is None:
            self._dgrad = depth_gradients(self.depth)
        return self._dgrad


    @property
    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """``(pts (N, 3) [m], intensities (N,))`` of the pixels with valid depth, back-projected with K."""
        if self._points is None:
            K = self.K
            pts, inten, _ = backproject(self.gray, self.depth, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
            self._points = (pts, inten)
        return self._points

    def selected_points(self, fraction: float, block_px: int, edge_rel_tol: float = 0.0,
                        edge_dilation_px: int = 0) -> tuple[np.ndarray, np.ndarray]:
        """:attr:`points` of the informative pixels only: per ``block_px`` block the ``fraction`` of the
        valid-depth pixels with the largest intensity gradient (``factors.photometric.select_gradient_pixels``);
        ``fraction >= 1`` is :attr:`points`. ``edge_rel_tol > 0``: the pixels of
        :func:`reference_depth_edges` (``edge_rel_tol``, ``edge_dilation_px``) are removed first, so the
        selection picks among the others; 0 = no mask. Built once per argument tuple and cached: a keyframe
        is the reference of many alignments."""
        if edge_rel_tol <= 0.0:
            if fraction >= 1.0:
                return self.points
            key = (float(fraction), int(block_px))
            depth = self.depth
        else:
            key = (float(fraction), int(block_px), float(edge_rel_tol), int(edge_dilation_px))
            depth = None
        if key not in self._selected:
            if depth is None:
                edges = reference_depth_edges(self.depth, float(edge_rel_tol), int(edge_dilation_px))
                depth = np.where(edges, np.float32(0.0), self.depth)
            if fraction < 1.0:
                mask = select_gradient_pixels(self.gray, depth, float(fraction), int(block_px))
                depth = np.where(mask, depth, np.float32(0.0))
            K = self.K
            pts, inten, _ = backproject(self.gray, depth, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
            self._selected[key] = (pts, inten)
        return self._selected[key]


def build_pyramid(gray: np.ndarray, depth: np.ndarray, K: np.ndarray, levels: int = 5,
                  first_level: int = 0) -> list[PyramidLevel | None]:
    """``levels`` levels (the input plus levels-1 downsamplings by 2), finest first.

    The default 5 levels turn 640x480 into 320x240, 160x120, 80x60 and 40x30. ``first_level > 0``: the
    images are already pyramid level ``first_level`` of the full-resolution frame (e.g. decoded at half
    size) while ``K`` stays the full-resolution intrinsics; the list still has ``levels`` entries indexed
    by level, those below ``first_level`` are None (never built).
    """
    if levels < 1:
        raise ValueError("levels must be >= 1")
    if not 0 <= first_level < levels:
        raise ValueError(f"first_level {first_level} must be in [0, levels={levels})")
    select_threading_layer()
    g = np.ascontiguousarray(gray, dtype=np.float32)
    d = np.ascontiguousarray(depth, dtype=np.float32)
    if g.ndim != 2 or g.shape != d.shape:
        raise ValueError(f"gray {g.shape} and depth {d.shape} must be 2-D images of one size")
    K = np.asarray(K, dtype=float)
    if K.shape != (3, 3):
        raise ValueError(f"K must be 3x3, got {K.shape}")
    pyr: list[PyramidLevel | None] = [None] * first_level
    pyr.append(PyramidLevel(first_level, g, d, level_intrinsics(K, first_level).copy()))
    for lvl in range(first_level + 1, levels):
        g, d, K_l = downscale(g, d, pyr[-1].K)
        pyr.append(PyramidLevel(lvl, g, d, K_l))
    return pyr

"""Numba kernels of direct (photometric + optional geometric) RGB-D image alignment.

Conventions (shared with ``factors.se3`` and ``app.rgbd.frontend.alignment``):

- pixel coordinates ``(u, v)`` = (column, row), 0-based, the centre of the top-left pixel is ``(0, 0)``;
  ``u = fx X/Z + cx``, ``v = fy Y/Z + cy``;
- ``T`` (4x4) maps reference-camera points into the target camera (``T_t_r``);
- a twist is ``xi = [v; w]``; increments are left-multiplied: ``T <- exp(delta^) T``.

Photometric residual of a reference pixel p with valid depth ``Z_r(p)``::

    P  = Z_r(p) K^-1 [p; 1]          (reference camera)
    P' = T P = [X, Y, Z]             (target camera)
    r  = I_t(pi(P')) - I_r(p)

Its Jacobian wrt the left increment: ``d P' / d delta = [I_3, -hat(P')]`` (because
``exp(delta^) P' ~= P' + v + w x P'``), so for any scalar residual whose derivative wrt P' is the row
``q = dr/dP'`` the 1x6 Jacobian is ``[q, P' x q]`` (``-q hat(P') = (P' x q)^T``). For the photometric term
``q = [gx fx/Z, gy fy/Z, -(gx fx X + gy fy Y)/Z^2]`` with ``(gx, gy)`` the target image gradient at the
warped position. The optional depth residual ``r_d = Z_t(pi(P')) - Z`` has
``q = [zx fx/Z, zy fy/Z, -(zx fx X + zy fy Y)/Z^2 - 1]`` with ``(zx, zy)`` the target depth gradient.

Image gradients are central differences (one-sided at the border), interpolated bilinearly at the warped
position, as in the TUM exercise and DVO. A warp is valid when the projected point lies inside
``[0, W-1] x [0, H-1]``, ``Z > MIN_DEPTH_M`` and (occlusion gate, ``occl_rel_tol > 0``) none of the four
target pixels the bilinear look-up reads has a valid depth differing from ``Z`` by more than
``occl_rel_tol * Z``: such a pixel is occluded in the target, or its interpolated intensity mixes the
surface with another one across a depth edge. Without the gate those pixels bias the estimate along the
translation/rotation ambiguity (sideways translation vs rotation about the vertical axis): mixed pixels
move with neither surface, so the images show less parallax than the depths predict, the translation is
under-estimated and a rotation makes up the mean image shift (docs/rgbd_direct_alignment.md). Target
pixels without depth do not gate (holes are common exactly at depth edges of real sensors). The depth term
additionally needs the four target depth neighbours valid (> 0) and a finite depth gradient.

Robust weights take the residual divided by its scale, ``x = r / sigma``:
Huber ``w = 1 if |x| <= k else k/|x|``; Student-t ``w = (nu + 1) / (nu + x^2)`` (Kerl et al., DVO 2013).

Kernels never allocate per pixel and never call back into Python; per-pixel loops are ``prange`` loops.
Every kernel releases the GIL (``nogil``): the frame reader's thread (decoding, depth registration, its
serial halving) then runs beside the alignment instead of waiting for each kernel to return.
"""
from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

from factors.se3 import _SER_COS, _SER_SIN3, _SER_SINC, SERIES_ANGLE_RAD
from factors.threads import configure_thread_environment

# Parallel kernels: OpenMP first. numba's default order tries TBB first, and the libtbb Open3D brings
# is too old for numba (a NumbaWarning in every run log). OpenMP and workqueue behave the same here.
THREADING_LAYER_PRIORITY = ("omp", "workqueue", "tbb")


def select_threading_layer() -> None:
    """Set numba's threading-layer order and the OpenMP wait policy (PASSIVE unless set, see
    factors/threads.py) before the first parallel launch (numba fixes the layer then, libgomp reads the
    policy when it is loaded); called by the entry points that launch kernels (pyramid build, alignment)."""
    configure_thread_environment()
    numba.config.THREADING_LAYER_PRIORITY = list(THREADING_LAYER_PRIORITY)

MIN_DEPTH_M = 1e-3  # warped points closer than this (or behind the camera) are invalid
# depth neighbours (two pixels apart) differing by more than this fraction of the depth = a depth edge;
# 10 % leaves slanted surfaces (a floor seen at 60 deg from its normal at the coarsest level) usable
DEPTH_EDGE_REL_STEP = 0.1
# occlusion gate of the warp (see the module docstring): 5 % of the depth is ~7 sigma of Kinect noise at 5 m
# (1.5e-3 z^2 at 1 m) and a 2.5x margin over 2 %, where the gate starts to reject good pixels (measured on the
# synthetic fr2/desk keyframe pairs: 2 % lost one pair, 3-10 % all gave the same bias reduction)
OCCLUSION_REL_TOL = 0.05

ROBUST_NONE = 0
ROBUST_HUBER = 1
ROBUST_STUDENT_T = 2

FLAG_PHOTO = np.uint8(1)  # the photometric residual of this pixel is valid
FLAG_DEPTH = np.uint8(2)  # the depth residual of this pixel is valid

# layout of one accumulation row: 21 upper-triangular H entries, 6 g entries, then sums/counts
_N_ACC = 32
_I_SWRR_PHOTO = 27
_I_SWRR_DEPTH = 28
_I_N_PHOTO = 29
_I_N_DEPTH = 30
_ZERO27 = (0.0,) * 27
# LLVM fast-math without 'nnan'/'ninf': NaN tests (invalid depth, warps outside the image) must survive
_FASTMATH = {"contract", "reassoc", "arcp", "nsz"}


# ----------------------------------------------------------------------------------- robust weights


@njit(cache=True, nogil=True)
def huber_weight(x: float, k: float) -> float:
    """IRLS weight of the Huber loss for a scale-normalised residual x (threshold k)."""
    a = abs(x)
    if a <= k:
        return 1.0
    return k / a


@njit(cache=True, nogil=True)
def student_t_weight(x: float, nu: float) -> float:
    """IRLS weight of the Student-t loss (nu degrees of freedom) for a scale-normalised residual x."""
    return (nu + 1.0) / (nu + x * x)


@njit(cache=True, nogil=True)
def robust_weight(kind: int, x: float, param: float) -> float:
    """``kind`` is ROBUST_NONE | ROBUST_HUBER (param = k) | ROBUST_STUDENT_T (param = nu)."""
    if kind == ROBUST_HUBER:
        return huber_weight(x, param)
    if kind == ROBUST_STUDENT_T:
        return student_t_weight(x, param)
    return 1.0


# ------------------------------------------------------------------------------------ image helpers


@njit(cache=True, nogil=True, inline="always")
def _gradient_at(img, y, x, h, w):
    """``(gx, gy)`` of ``img`` at (y, x): central differences inside, one-sided at the border. The one
    definition of the image gradient for every kernel (:func:`image_gradients`, the pixel selection, the packed
    target)."""
    ym = max(y - 1, 0)
    yp = min(y + 1, h - 1)
    xm = max(x - 1, 0)
    xp = min(x + 1, w - 1)
    return (img[y, xp] - img[y, xm]) / max(xp - xm, 1), (img[yp, x] - img[ym, x]) * (1.0 / max(yp - ym, 1))


@njit(cache=True, nogil=True, parallel=True)
def image_gradients(img):
    """Central-difference gradients ``(gx, gy)`` of a 2-D image (one-sided differences at the border)."""
    h, w = img.shape
    gx = np.zeros((h, w), dtype=np.float32)
    gy = np.zeros((h, w), dtype=np.float32)
    for y in prange(h):
        for x in range(w):
            gx[y, x], gy[y, x] = _gradient_at(img, y, x, h, w)
    return gx, gy


@njit(cache=True, nogil=True, parallel=True)
def depth_gradients(depth, max_rel_step=DEPTH_EDGE_REL_STEP):
    """Central-difference gradients of a depth image [m/px]; NaN where a needed neighbour is invalid (<= 0)
    or where the two neighbours differ by more than ``max_rel_step`` times the depth (a depth edge).

    At a depth discontinuity the interpolated depth mixes two surfaces and its "gradient" is metres per
    pixel: such pixels would dominate the depth term's normal equations whatever their (small) robust
    weight, so the depth term drops them, as it drops pixels next to holes and at the image border.
    """
    h, w = depth.shape
    gx = np.full((h, w), np.nan, dtype=np.float32)
    gy = np.full((h, w), np.nan, dtype=np.float32)
    for y in prange(1, h - 1):
        for x in range(1, w - 1):
            z = depth[y, x]
            if z <= 0.0:
                continue
            lim = max_rel_step * z
            a = depth[y, x - 1]
            b = depth[y, x + 1]
            if a > 0.0 and b > 0.0 and abs(b - a) <= lim:
                gx[y, x] = 0.5 * (b - a)
            a = depth[y - 1, x]
            b = depth[y + 1, x]
            if a > 0.0 and b > 0.0 and abs(b - a) <= lim:
                gy[y, x] = 0.5 * (b - a)
    return gx, gy


@njit(cache=True, nogil=True)
def bilinear(img, x: float, y: float) -> float:
    """Bilinear interpolation at (x, y); the caller guarantees ``0 <= x <= W-1``, ``0 <= y <= H-1``."""
    h, w = img.shape
    x0 = min(int(x), w - 2)
    y0 = min(int(y), h - 2)
    ax = x - x0
    ay = y - y0
    top = (1.0 - ax) * img[y0, x0] + ax * img[y0, x0 + 1]
    bot = (1.0 - ax) * img[y0 + 1, x0] + ax * img[y0 + 1, x0 + 1]
    return (1.0 - ay) * top + ay * bot


@njit(cache=True, nogil=True)
def bilinear_depth(depth, x: float, y: float) -> float:
    """Bilinear depth at (x, y), NaN unless all four neighbours are valid (> 0)."""
    h, w = depth.shape
    x0 = min(int(x), w - 2)
    y0 = min(int(y), h - 2)
    d00 = depth[y0, x0]
    d01 = depth[y0, x0 + 1]
    d10 = depth[y0 + 1, x0]
    d11 = depth[y0 + 1, x0 + 1]
    if d00 <= 0.0 or d01 <= 0.0 or d10 <= 0.0 or d11 <= 0.0:
        return np.nan
    ax = x - x0
    ay = y - y0
    return (1.0 - ay) * ((1.0 - ax) * d00 + ax * d01) + ay * ((1.0 - ax) * d10 + ax * d11)


@njit(cache=True, nogil=True)
def backproject(gray, depth, fx: float, fy: float, cx: float, cy: float):
    """Points ``(N, 3)`` [m] of every pixel with valid depth (row-major order), their intensities ``(N,)``
    and pixel coordinates ``(N, 2)`` as (u, v)."""
    h, w = depth.shape
    n = 0
    for y in range(h):
        for x in range(w):
            if depth[y, x] > 0.0:
                n += 1
    pts = np.empty((n, 3), dtype=np.float64)
    inten = np.empty(n, dtype=np.float64)
    pix = np.empty((n, 2), dtype=np.float64)
    i = 0
    for y in range(h):
        for x in range(w):
            z = depth[y, x]
            if z > 0.0:
                pts[i, 0] = (x - cx) / fx * z
                pts[i, 1] = (y - cy) / fy * z
                pts[i, 2] = z
                inten[i] = gray[y, x]
                pix[i, 0] = x
                pix[i, 1] = y
                i += 1
    return pts, inten, pix


@njit(cache=True, nogil=True, inline="always")
def _gradient_sq(gray, y, x, h, w):
    """gx^2 + gy^2 at (y, x) (:func:`_gradient_at`)."""
    gx, gy = _gradient_at(gray, y, x, h, w)
    return gx * gx + gy * gy


@njit(cache=True, nogil=True)
def select_gradient_pixels(gray, depth, fraction, block_px):
    """Mask ``(H, W)`` of the informative pixels: in every ``block_px x block_px`` block the
    ``ceil(fraction * n)`` of its ``n`` pixels with valid depth (> 0) that have the largest squared
    intensity-gradient magnitude ``gx^2 + gy^2`` (the central / one-sided differences of
    :func:`image_gradients`); ties at the block's threshold are all kept. Per block rather than one global
    threshold, so that weakly textured regions keep their best pixels and the pixels stay spread over the
    image (DSO's region-adaptive selection, Engel et al. 2018). A photometric residual's Jacobian is
    proportional to the gradient, so the dropped pixels carry the least information."""
    h, w = gray.shape
    mask = np.zeros((h, w), dtype=np.bool_)
    buf = np.empty(block_px * block_px, dtype=np.float32)
    for by in range(0, h, block_px):
        for bx in range(0, w, block_px):
            n = 0
            for y in range(by, min(by + block_px, h)):
                for x in range(bx, min(bx + block_px, w)):
                    if depth[y, x] > 0.0:
                        buf[n] = _gradient_sq(gray, y, x, h, w)
                        n += 1
            if n == 0:
                continue
            k = int(np.ceil(fraction * n))
            if k >= n:
                thr = -1.0
            else:
                thr = np.sort(buf[:n])[n - k]
            for y in range(by, min(by + block_px, h)):
                for x in range(bx, min(bx + block_px, w)):
                    if depth[y, x] > 0.0 and np.float32(_gradient_sq(gray, y, x, h, w)) >= thr:
                        mask[y, x] = True
    return mask


# --------------------------------------------------------------------------------- warp + residual


@njit(cache=True, nogil=True, parallel=True)
def pack_target(gray, gx, gy, depth):
    """Interleave a target image, its gradients and its depth as ``(H, W, 4)`` float32 ``[I, gx, gy, Z]``:
    one bilinear look-up (and the occlusion gate) then reads two contiguous 32-byte runs instead of sixteen
    scattered values."""
    h, w = gray.shape
    out = np.zeros((h, w, 4), dtype=np.float32)
    for y in prange(h):
        for x in range(w):
            out[y, x, 0] = gray[y, x]
            out[y, x, 1] = gx[y, x]
            out[y, x, 2] = gy[y, x]
            out[y, x, 3] = depth[y, x]
    return out


@njit(cache=True, nogil=True, parallel=True)
def pack_target_gradients(gray, depth):
    """:func:`pack_target` of ``gray``, its :func:`image_gradients` and ``depth`` in one pass: the same
    values (the same central / one-sided differences), without the two gradient images in between (one
    kernel launch and one (H, W, 4) array per pyramid level instead of two launches and three arrays)."""
    h, w = gray.shape
    out = np.zeros((h, w, 4), dtype=np.float32)
    for y in prange(h):
        for x in range(w):
            out[y, x, 0] = gray[y, x]
            out[y, x, 1], out[y, x, 2] = _gradient_at(gray, y, x, h, w)
            out[y, x, 3] = depth[y, x]
    return out


@njit(cache=True, inline="always", fastmath=_FASTMATH)
def _occluded(tp, x, y, z, tol):
    """True when one of the four target pixels around (x, y) has a valid depth (> 0) off ``z`` by more
    than ``tol`` [m] (the occlusion gate of the module docstring)."""
    x0 = min(int(x), tp.shape[1] - 2)
    y0 = min(int(y), tp.shape[0] - 2)
    for dy in range(2):
        for dx in range(2):
            zn = tp[y0 + dy, x0 + dx, 3]
            if zn > 0.0 and abs(zn - z) > tol:
                return True
    return False


@njit(cache=True, inline="always", fastmath=_FASTMATH)
def _bilinear3(tp, x, y):
    """Bilinear (I, gx, gy) from a packed target at (x, y) inside ``[0, W-1] x [0, H-1]``."""
    h = tp.shape[0]
    w = tp.shape[1]
    x0 = min(int(x), w - 2)
    y0 = min(int(y), h - 2)
    ax = x - x0
    ay = y - y0
    w00 = (1.0 - ax) * (1.0 - ay)
    w01 = ax * (1.0 - ay)
    w10 = (1.0 - ax) * ay
    w11 = ax * ay
    i = w00 * tp[y0, x0, 0] + w01 * tp[y0, x0 + 1, 0] + w10 * tp[y0 + 1, x0, 0] + w11 * tp[y0 + 1, x0 + 1, 0]
    gx = w00 * tp[y0, x0, 1] + w01 * tp[y0, x0 + 1, 1] + w10 * tp[y0 + 1, x0, 1] + w11 * tp[y0 + 1, x0 + 1, 1]
    gy = w00 * tp[y0, x0, 2] + w01 * tp[y0, x0 + 1, 2] + w10 * tp[y0 + 1, x0, 2] + w11 * tp[y0 + 1, x0 + 1, 2]
    return i, gx, gy


@njit(cache=True, inline="always")
def _pose_tuple(T):
    """The top 3x4 of T as a 12-tuple, row by row: read once before a pixel loop, the entries stay in
    registers (loads from the array inside the loop are repeated: the loop's stores may alias it)."""
    return (T[0, 0], T[0, 1], T[0, 2], T[0, 3], T[1, 0], T[1, 1], T[1, 2], T[1, 3],
            T[2, 0], T[2, 1], T[2, 2], T[2, 3])


@njit(cache=True, inline="always", fastmath=_FASTMATH)
def _warp_pixel(px, py, pz, ref_i, Tt, fx, fy, cx, cy, tp, depth_t, dzx_t, dzy_t, use_depth, occl_rel_tol):
    """Warp one reference point with the pose ``Tt`` (:func:`_pose_tuple`): returns
    ``(flag, Z', r, q0, q1, q2, rd, d0, d1, d2, X, Y)`` with ``q = dr/dP'`` and ``d = dr_d/dP'`` (see the
    module docstring); flag 0 = invalid."""
    X = Tt[0] * px + Tt[1] * py + Tt[2] * pz + Tt[3]
    Y = Tt[4] * px + Tt[5] * py + Tt[6] * pz + Tt[7]
    Z = Tt[8] * px + Tt[9] * py + Tt[10] * pz + Tt[11]
    if not Z > MIN_DEPTH_M:
        return 0, Z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, X, Y
    iz = 1.0 / Z
    u = fx * X * iz + cx
    v = fy * Y * iz + cy
    if not (u >= 0.0 and u <= tp.shape[1] - 1.0 and v >= 0.0 and v <= tp.shape[0] - 1.0):  # rejects NaN
        return 0, Z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, X, Y
    if occl_rel_tol > 0.0 and _occluded(tp, u, v, Z, occl_rel_tol * Z):
        return 0, Z, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, X, Y
    it, gx, gy = _bilinear3(tp, u, v)
    a = gx * fx * iz
    b = gy * fy * iz
    q2 = -(a * X + b * Y) * iz
    flag = 1
    rd = 0.0
    d0 = 0.0
    d1 = 0.0
    d2 = 0.0
    if use_depth:
        zt = bilinear_depth(depth_t, u, v)
        if zt == zt:
            zx = bilinear(dzx_t, u, v)
            zy = bilinear(dzy_t, u, v)
            if zx == zx and zy == zy:
                rd = zt - Z
                d0 = zx * fx * iz
                d1 = zy * fy * iz
                d2 = -(d0 * X + d1 * Y) * iz - 1.0
                flag = 3
    return flag, Z, it - ref_i, a, b, q2, rd, d0, d1, d2, X, Y


@njit(cache=True, nogil=True)
def _jacobian_row(q0: float, q1: float, q2: float, X: float, Y: float, Z: float, out, i: int) -> None:
    """out[i] = [q, P' x q]: the 1x6 Jacobian of a residual with dr/dP' = q under T <- exp(delta^) T."""
    out[i, 0] = q0
    out[i, 1] = q1
    out[i, 2] = q2
    out[i, 3] = Y * q2 - Z * q1
    out[i, 4] = Z * q0 - X * q2
    out[i, 5] = X * q1 - Y * q0


@njit(cache=True, nogil=True, parallel=True)
def warp_residuals(
    pts, ref_int, T, fx, fy, cx, cy, tp, depth_t, dzx_t, dzy_t, use_depth, r, J, rd, Jd, zw, flags,
    occl_rel_tol=OCCLUSION_REL_TOL,
):
    """Warp every reference point with T, fill residuals, Jacobians and validity flags (in place).

    pts (N, 3) reference-camera points, ref_int (N,) their intensities; ``fx..cy`` the TARGET intrinsics;
    tp the packed target ``[I, gx, gy, Z]`` (:func:`pack_target`); depth_t/dzx_t/dzy_t the target depth [m]
    and its gradients (only read when ``use_depth``); ``occl_rel_tol`` the occlusion gate (0 = off). Outputs: r (N,) photometric residual, J (N, 6),
    rd (N,) depth residual [m], Jd (N, 6), zw (N,) transformed depth Z' [m], flags (N,) uint8
    (FLAG_PHOTO | FLAG_DEPTH). Returns the number of pixels with a valid photometric residual.
    """
    n = pts.shape[0]
    count = 0
    Tt = _pose_tuple(T)
    for i in prange(n):
        flag, Z, e, q0, q1, q2, ed, d0, d1, d2, X, Y = _warp_pixel(
            pts[i, 0], pts[i, 1], pts[i, 2], ref_int[i], Tt, fx, fy, cx, cy, tp, depth_t, dzx_t, dzy_t,
            use_depth, occl_rel_tol,
        )
        flags[i] = flag
        zw[i] = Z
        if flag == 0:
            continue
        r[i] = e
        _jacobian_row(q0, q1, q2, X, Y, Z, J, i)
        if flag & 2:
            rd[i] = ed
            _jacobian_row(d0, d1, d2, X, Y, Z, Jd, i)
        count += 1
    return count


@njit(cache=True, nogil=True, parallel=True)
def warp_residuals_only(
    pts, ref_int, T, fx, fy, cx, cy, tp, depth_t, dzx_t, dzy_t, use_depth, r, rd, zw, flags,
    occl_rel_tol=OCCLUSION_REL_TOL,
):
    """:func:`warp_residuals` without the Jacobians: fills r, rd, zw and flags (same validity rules) and
    returns the number of valid photometric residuals. For what needs the residuals only (the robust
    scale fit at the start of a level, the residual statistics of the result): no (N, 6) rows written."""
    n = pts.shape[0]
    count = 0
    Tt = _pose_tuple(T)
    for i in prange(n):
        flag, Z, e, q0, q1, q2, ed, d0, d1, d2, X, Y = _warp_pixel(
            pts[i, 0], pts[i, 1], pts[i, 2], ref_int[i], Tt, fx, fy, cx, cy, tp, depth_t, dzx_t, dzy_t,
            use_depth, occl_rel_tol,
        )
        flags[i] = flag
        zw[i] = Z
        if flag == 0:
            continue
        r[i] = e
        if flag & 2:
            rd[i] = ed
        count += 1
    return count


@njit(cache=True, inline="always", fastmath=_FASTMATH)
def _acc_row(s, q0, q1, q2, X, Y, Z, e, ws):
    """Return the 27-tuple s (21 upper-triangular H entries row by row, then 6 g entries) plus
    ``ws J^T J`` and ``ws J^T e`` for ``J = [q, P' x q]``. A tuple (not an array) keeps the running sums
    in registers inside the pixel loop."""
    j0 = q0
    j1 = q1
    j2 = q2
    j3 = Y * q2 - Z * q1
    j4 = Z * q0 - X * q2
    j5 = X * q1 - Y * q0
    w0 = ws * j0
    w1 = ws * j1
    w2 = ws * j2
    w3 = ws * j3
    w4 = ws * j4
    w5 = ws * j5
    return (
        s[0] + w0 * j0, s[1] + w0 * j1, s[2] + w0 * j2,
        s[3] + w0 * j3, s[4] + w0 * j4, s[5] + w0 * j5,
        s[6] + w1 * j1, s[7] + w1 * j2, s[8] + w1 * j3,
        s[9] + w1 * j4, s[10] + w1 * j5, s[11] + w2 * j2,
        s[12] + w2 * j3, s[13] + w2 * j4, s[14] + w2 * j5,
        s[15] + w3 * j3, s[16] + w3 * j4, s[17] + w3 * j5,
        s[18] + w4 * j4, s[19] + w4 * j5, s[20] + w5 * j5,
        s[21] + w0 * e, s[22] + w1 * e, s[23] + w2 * e,
        s[24] + w3 * e, s[25] + w4 * e, s[26] + w5 * e,
    )


@njit(cache=True, nogil=True, parallel=True, fastmath=_FASTMATH)
def warp_accumulate(
    pts, ref_int, T, fx, fy, cx, cy, tp, depth_t, dzx_t, dzy_t, use_depth,
    robust_kind, robust_param, sigma_photo, depth_weight, depth_sigma_m, nchunks,
    occl_rel_tol=OCCLUSION_REL_TOL,
):
    """Fused warp + robust weighting + normal equations in ONE pass, nothing stored per pixel.

    Weights use the given photometric scale ``sigma_photo`` (e.g. from the previous iteration); the
    returned ``sw_photo = sum w r^2`` divided by ``n_photo`` is the next fixed-point iterate of the
    Student-t scale (and with robust 'none' the mean squared residual). Same normalisation and outputs
    as :func:`accumulate_normal_equations`.
    """
    n = pts.shape[0]
    acc = np.zeros((nchunks, _N_ACC), dtype=np.float64)
    chunk = (n + nchunks - 1) // nchunks
    inv_sp = 1.0 / sigma_photo if sigma_photo > 0.0 else 1.0
    inv_s2 = inv_sp * inv_sp
    Tt = _pose_tuple(T)
    for c in prange(nchunks):
        s = _ZERO27
        sw_p = 0.0
        sw_d = 0.0
        n_p = 0
        n_d = 0
        for i in range(c * chunk, min(n, c * chunk + chunk)):
            flag, Z, e, q0, q1, q2, ed, d0, d1, d2, X, Y = _warp_pixel(
                pts[i, 0], pts[i, 1], pts[i, 2], ref_int[i], Tt, fx, fy, cx, cy, tp, depth_t, dzx_t, dzy_t,
                use_depth, occl_rel_tol,
            )
            if flag == 0:
                continue
            wgt = robust_weight(robust_kind, e * inv_sp, robust_param)
            sw_p += wgt * e * e
            n_p += 1
            s = _acc_row(s, q0, q1, q2, X, Y, Z, e, wgt * inv_s2)
            if flag & 2:
                inv_sd = 1.0 / (depth_sigma_m * Z * Z)
                wgt = robust_weight(robust_kind, ed * inv_sd, robust_param)
                ws = depth_weight * wgt * inv_sd * inv_sd
                sw_d += ws * ed * ed
                n_d += 1
                s = _acc_row(s, d0, d1, d2, X, Y, Z, ed, ws)
        for k in range(27):
            acc[c, k] = s[k]
        acc[c, _I_SWRR_PHOTO] = sw_p
        acc[c, _I_SWRR_DEPTH] = sw_d
        acc[c, _I_N_PHOTO] = n_p
        acc[c, _I_N_DEPTH] = n_d
    return _reduce(acc)


@njit(cache=True, nogil=True, parallel=True, fastmath=_FASTMATH)
def warp_accumulate_scaled(
    pts, ref_int, inv_s_pix, T, fx, fy, cx, cy, tp, depth_t, dzx_t, dzy_t, use_depth,
    robust_kind, robust_param, sigma_photo, depth_weight, depth_sigma_m, nchunks,
    occl_rel_tol=OCCLUSION_REL_TOL,
):
    """:func:`warp_accumulate` with a per-pixel photometric scale: the residual of reference point i has
    the scale ``sigma_photo / inv_s_pix[i]`` (heteroscedastic noise, app/rgbd/frontend/radial_weights.py).
    Its robust weight is that of ``r inv_s_pix[i] / sigma_photo``, its normal-equation weight carries
    ``inv_s_pix[i]^2`` as well, and ``sw_photo = sum w (r inv_s_pix)^2``. The depth term is unchanged.
    A separate kernel so that :func:`warp_accumulate` (no per-pixel scale) stays as it is."""
    n = pts.shape[0]
    acc = np.zeros((nchunks, _N_ACC), dtype=np.float64)
    chunk = (n + nchunks - 1) // nchunks
    inv_sp = 1.0 / sigma_photo if sigma_photo > 0.0 else 1.0
    inv_s2 = inv_sp * inv_sp
    Tt = _pose_tuple(T)
    for c in prange(nchunks):
        s = _ZERO27
        sw_p = 0.0
        sw_d = 0.0
        n_p = 0
        n_d = 0
        for i in range(c * chunk, min(n, c * chunk + chunk)):
            flag, Z, e, q0, q1, q2, ed, d0, d1, d2, X, Y = _warp_pixel(
                pts[i, 0], pts[i, 1], pts[i, 2], ref_int[i], Tt, fx, fy, cx, cy, tp, depth_t, dzx_t, dzy_t,
                use_depth, occl_rel_tol,
            )
            if flag == 0:
                continue
            k2 = inv_s_pix[i] * inv_s_pix[i]
            wgt = robust_weight(robust_kind, e * inv_s_pix[i] * inv_sp, robust_param)
            sw_p += wgt * k2 * e * e
            n_p += 1
            s = _acc_row(s, q0, q1, q2, X, Y, Z, e, wgt * k2 * inv_s2)
            if flag & 2:
                inv_sd = 1.0 / (depth_sigma_m * Z * Z)
                wgt = robust_weight(robust_kind, ed * inv_sd, robust_param)
                ws = depth_weight * wgt * inv_sd * inv_sd
                sw_d += ws * ed * ed
                n_d += 1
                s = _acc_row(s, d0, d1, d2, X, Y, Z, ed, ws)
        for k in range(27):
            acc[c, k] = s[k]
        acc[c, _I_SWRR_PHOTO] = sw_p
        acc[c, _I_SWRR_DEPTH] = sw_d
        acc[c, _I_N_PHOTO] = n_p
        acc[c, _I_N_DEPTH] = n_d
    return _reduce(acc)


# ------------------------------------------------------------------------------------ robust scale


@njit(cache=True, nogil=True)
def _weighted_sq_sum_student(r, flags, bit, nu, lam):
    # serial: called up to scale_max_iterations times in a row, each call would be a thread barrier
    s = 0.0
    n = 0
    for i in range(r.shape[0]):
        if flags[i] & bit:
            e2 = r[i] * r[i]
            s += e2 * (nu + 1.0) / (nu + lam * e2)
            n += 1
    return s, n


@njit(cache=True, nogil=True)
def student_t_scale(r, flags, bit, nu, sigma_init, max_iter, rel_tol):
    """Scale sigma of the Student-t distribution fitted to the flagged residuals, iteratively as DVO:
    ``sigma^2 <- mean(r^2 (nu + 1) / (nu + r^2 / sigma^2))`` until the relative change < rel_tol.

    ``sigma_init <= 0`` starts from the RMS of the residuals. Returns 0 when no residual is flagged.
    """
    if sigma_init > 0.0:
        var = sigma_init * sigma_init
    else:
        s = 0.0
        n = 0
        for i in range(r.shape[0]):
            if flags[i] & bit:
                s += r[i] * r[i]
                n += 1
        if n == 0:
            return 0.0
        var = s / n
    if var <= 0.0:
        return 0.0
    for _ in range(max_iter):
        s, n = _weighted_sq_sum_student(r, flags, bit, nu, 1.0 / var)
        if n == 0:
            return 0.0
        new_var = s / n
        if new_var <= 0.0:
            return 0.0
        done = abs(new_var - var) <= rel_tol * var
        var = new_var
        if done:
            break
    return np.sqrt(var)


@njit(cache=True, nogil=True)
def median_abs(r, flags, bit):
    """Median of |r| over the flagged residuals (0 if none)."""
    n = 0
    for i in range(r.shape[0]):
        if flags[i] & bit:
            n += 1
    if n == 0:
        return 0.0
    a = np.empty(n, dtype=np.float64)
    j = 0
    for i in range(r.shape[0]):
        if flags[i] & bit:
            a[j] = abs(r[i])
            j += 1
    return np.median(a)


# ---------------------------------------------------------------------------- normal equations


@njit(cache=True, nogil=True)
def _reduce(acc):
    nchunks = acc.shape[0]
    tot = np.zeros(_N_ACC, dtype=np.float64)
    for c in range(nchunks):
        for k in range(_N_ACC):
            tot[k] += acc[c, k]
    H = np.empty((6, 6), dtype=np.float64)
    k = 0
    for p in range(6):
        for q in range(p, 6):
            H[p, q] = tot[k]
            H[q, p] = tot[k]
            k += 1
    g = tot[21:27].copy()
    return H, g, tot[_I_SWRR_PHOTO], tot[_I_SWRR_DEPTH], int(tot[_I_N_PHOTO]), int(tot[_I_N_DEPTH])


@njit(cache=True, inline="always")
def _add_stored_row(a, J, i, e, ws):
    """a[0:21] += ws J_i^T J_i (upper triangle, row by row), a[21:27] += ws J_i^T e."""
    k = 0
    for p in range(6):
        jp = J[i, p] * ws
        a[21 + p] += jp * e
        for q in range(p, 6):
            a[k] += jp * J[i, q]
            k += 1


@njit(cache=True, nogil=True, parallel=True)
def accumulate_normal_equations(
    r, J, rd, Jd, zw, flags, robust_kind, robust_param, sigma_photo, depth_weight, depth_sigma_m, nchunks
):
    """One pass over stored residuals: ``H = sum w J^T J / s^2``, ``g = sum w J^T r / s^2`` of both terms.

    Photometric residuals are normalised by ``sigma_photo``; depth residuals by
    ``depth_sigma_m * Z'^2`` (noise grows with depth squared, depth_sigma_m is the sigma at 1 m) and scaled
    by ``depth_weight``. The robust weight of each term uses its normalised residual.
    Returns ``H (6, 6)``, ``g (6,)``, ``sw_photo = sum w r^2`` (un-normalised, intensity^2),
    ``sw_depth = sum depth_weight * w (r_d/s_d)^2``, ``n_photo``, ``n_depth``.
    """
    n = r.shape[0]
    acc = np.zeros((nchunks, _N_ACC), dtype=np.float64)
    chunk = (n + nchunks - 1) // nchunks
    inv_sp = 1.0 / sigma_photo if sigma_photo > 0.0 else 1.0
    inv_s2 = inv_sp * inv_sp
    for c in prange(nchunks):
        a = acc[c]
        for i in range(c * chunk, min(n, c * chunk + chunk)):
            f = flags[i]
            if f & FLAG_PHOTO:
                e = r[i]
                wgt = robust_weight(robust_kind, e * inv_sp, robust_param)
                a[_I_SWRR_PHOTO] += wgt * e * e
                a[_I_N_PHOTO] += 1.0
                _add_stored_row(a, J, i, e, wgt * inv_s2)
            if f & FLAG_DEPTH:
                z = zw[i]
                inv_sd = 1.0 / (depth_sigma_m * z * z)
                e = rd[i]
                ws = depth_weight * robust_weight(robust_kind, e * inv_sd, robust_param) * inv_sd * inv_sd
                a[_I_SWRR_DEPTH] += ws * e * e
                a[_I_N_DEPTH] += 1.0
                _add_stored_row(a, Jd, i, e, ws)
    return _reduce(acc)


# ------------------------------------------------------------------ information calibration (scores)


@njit(cache=True, nogil=True)
def block_scores(
    pts, r, J, rd, Jd, zw, flags, fx, fy, cx, cy, block_px, n_bx, n_by,
    robust_kind, robust_param, sigma_photo, depth_weight, depth_sigma_m,
):
    """Per image block, the sum of the per-pixel scores (gradient contributions) of the robust cost.

    A reference point ``pts[i]`` lies in block ``(floor(u / block_px), floor(v / block_px))`` of the
    reference image (``u, v`` its pixel, re-projected with the REFERENCE intrinsics ``fx..cy``); its score
    is ``w r J / sigma^2`` for the photometric term and ``depth_weight w r_d J_d / s_d^2`` for the depth
    term, with the weights and normalisations of :func:`accumulate_normal_equations`. Returns
    ``(n_by * n_bx, 6)`` block sums and the ``(n_by * n_bx,)`` count of valid residuals per block.

    The outer products of these sums estimate the score covariance without assuming the pixels inside a
    block independent (the "meat" of a cluster-robust sandwich covariance, app/rgbd/frontend/covariance.py).
    Serial: one pass over stored residuals, a fraction of one alignment iteration.
    """
    nb = n_bx * n_by
    G = np.zeros((nb, 6), dtype=np.float64)
    cnt = np.zeros(nb, dtype=np.int64)
    inv_sp = 1.0 / sigma_photo if sigma_photo > 0.0 else 1.0
    inv_s2 = inv_sp * inv_sp
    for i in range(r.shape[0]):
        f = flags[i]
        if f == 0:
            continue
        z = pts[i, 2]
        u = fx * pts[i, 0] / z + cx
        v = fy * pts[i, 1] / z + cy
        bx = min(max(int(u / block_px), 0), n_bx - 1)
        by = min(max(int(v / block_px), 0), n_by - 1)
        b = by * n_bx + bx
        if f & FLAG_PHOTO:
            e = r[i]
            ws = robust_weight(robust_kind, e * inv_sp, robust_param) * inv_s2 * e
            for k in range(6):
                G[b, k] += ws * J[i, k]
            cnt[b] += 1
        if f & FLAG_DEPTH:
            zt = zw[i]
            inv_sd = 1.0 / (depth_sigma_m * zt * zt)
            e = rd[i]
            ws = depth_weight * robust_weight(robust_kind, e * inv_sd, robust_param) * inv_sd * inv_sd * e
            for k in range(6):
                G[b, k] += ws * Jd[i, k]
            cnt[b] += 1
    return G, cnt


@njit(cache=True, nogil=True)
def block_scores_scaled(
    pts, inv_s_pix, r, J, rd, Jd, zw, flags, fx, fy, cx, cy, block_px, n_bx, n_by,
    robust_kind, robust_param, sigma_photo, depth_weight, depth_sigma_m,
):
    """:func:`block_scores` with the per-pixel photometric scale of :func:`warp_accumulate_scaled`: the
    photometric score of point i is ``w (r inv_s_pix[i]^2) J / sigma^2`` with the robust weight of
    ``r inv_s_pix[i] / sigma`` (the gradient of the cost that kernel minimises)."""
    nb = n_bx * n_by
    G = np.zeros((nb, 6), dtype=np.float64)
    cnt = np.zeros(nb, dtype=np.int64)
    inv_sp = 1.0 / sigma_photo if sigma_photo > 0.0 else 1.0
    inv_s2 = inv_sp * inv_sp
    for i in range(r.shape[0]):
        f = flags[i]
        if f == 0:
            continue
        z = pts[i, 2]
        u = fx * pts[i, 0] / z + cx
        v = fy * pts[i, 1] / z + cy
        bx = min(max(int(u / block_px), 0), n_bx - 1)
        by = min(max(int(v / block_px), 0), n_by - 1)
        b = by * n_bx + bx
        if f & FLAG_PHOTO:
            e = r[i]
            k = inv_s_pix[i]
            ws = robust_weight(robust_kind, e * k * inv_sp, robust_param) * inv_s2 * k * k * e
            for j in range(6):
                G[b, j] += ws * J[i, j]
            cnt[b] += 1
        if f & FLAG_DEPTH:
            zt = zw[i]
            inv_sd = 1.0 / (depth_sigma_m * zt * zt)
            e = rd[i]
            ws = depth_weight * robust_weight(robust_kind, e * inv_sd, robust_param) * inv_sd * inv_sd * e
            for j in range(6):
                G[b, j] += ws * Jd[i, j]
            cnt[b] += 1
    return G, cnt


# ------------------------------------------------------------------------------ Gauss-Newton update


@njit(cache=True, nogil=True)
def _horner(series, t2):
    acc = series[len(series) - 1]
    for k in range(len(series) - 2, -1, -1):
        acc = acc * t2 + series[k]
    return acc


@njit(cache=True, nogil=True)
def exp_se3_nb(xi):
    """``exp_se3`` of one twist ``[v; w]`` (factors/se3.py, the same closed forms and Taylor series below
    SERIES_ANGLE_RAD), compiled: the alignment's update without numpy's per-call overhead."""
    w0, w1, w2 = xi[3], xi[4], xi[5]
    t = np.sqrt(w0 * w0 + w1 * w1 + w2 * w2)
    if t < SERIES_ANGLE_RAD:
        t2 = t * t
        a = _horner(_SER_SINC, t2)
        b = _horner(_SER_COS, t2)
        c = _horner(_SER_SIN3, t2)
    else:
        a = np.sin(t) / t
        b = (1.0 - np.cos(t)) / (t * t)
        c = (t - np.sin(t)) / (t * t * t)
    W = np.zeros((3, 3))
    W[0, 1], W[0, 2] = -w2, w1
    W[1, 0], W[1, 2] = w2, -w0
    W[2, 0], W[2, 1] = -w1, w0
    W2 = W @ W
    T = np.zeros((4, 4))
    for i in range(3):
        for j in range(3):
            e = 1.0 if i == j else 0.0
            T[i, j] = e + a * W[i, j] + b * W2[i, j]
        s = 0.0
        for j in range(3):
            e = 1.0 if i == j else 0.0
            s += (e + b * W[i, j] + c * W2[i, j]) * xi[j]
        T[i, 3] = s
    T[3, 3] = 1.0
    return T


@njit(cache=True, nogil=True)
def gauss_newton_update(H, g, lam, T):
    """One (damped) Gauss-Newton step: ``delta = -(H + lam diag(H))^-1 g`` by Cholesky and the updated
    pose ``exp(delta^) T``. Returns ``(ok, T_new, |delta|)``; ``ok`` is False when the matrix is not
    positive definite (a pivot <= 0 or NaN, where numpy's Cholesky raises) or delta is not finite."""
    A = H.copy()
    if lam > 0.0:
        for i in range(6):
            A[i, i] += lam * H[i, i]
    L = np.zeros((6, 6))
    for j in range(6):
        d = A[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return False, T, np.inf
        L[j, j] = np.sqrt(d)
        for i in range(j + 1, 6):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    y = np.zeros(6)
    for i in range(6):
        s = -g[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    delta = np.zeros(6)
    for i in range(5, -1, -1):
        s = y[i]
        for k in range(i + 1, 6):
            s -= L[k, i] * delta[k]
        delta[i] = s / L[i, i]
    nrm = 0.0
    for i in range(6):
        nrm += delta[i] * delta[i]
    nrm = np.sqrt(nrm)
    if not np.isfinite(nrm):
        return False, T, np.inf
    return True, exp_se3_nb(delta) @ T, nrm

"""In-place dense covariance updates for the EKFs (no d x d temporaries).

``P -= W^T @ W`` in numpy allocates a d x d temporary (BLAS syrk), mirrors its triangle (a transposed,
cache-unfriendly pass) and then streams P, the temporary and P again: at d = 1603 (800 planar
landmarks, a 20 MB covariance that no longer fits the cache) that is ~3x the time of the BLAS kernel
alone, and the correction's growth from n = 200 to 800 landmarks was x25 instead of O(n^2)'s x16.

:func:`downdate_symmetric` calls BLAS ``dsyrk`` through SciPy's ``cython_blas`` capsule with the
leading dimension of the (possibly strided) view — the EKF's covariance is the top-left ``d x d`` block
of a larger preallocated buffer — so the update happens in place, then mirrors the updated triangle
with a cache-blocked numba kernel. Every element of the result is computed once and copied, so P stays
exactly symmetric (as with numpy's syrk path), in half the flops of a full ``gemm``.
"""
from __future__ import annotations

import ctypes
from functools import lru_cache

import numba
import numpy as np

_MIRROR_BLOCK = 64  # 64 x 64 doubles = 32 KB per block: one block pair fits a 64 KB L1/L2 slice
SMALL_DIM = 192  # below this the matrix is cache resident and numpy's temporary costs less than the FFI call


@lru_cache(maxsize=1)
def _dsyrk() -> ctypes._CFuncPtr:
    """SciPy's Fortran ``dsyrk`` (the BLAS SciPy links, LP64 ints) as a ctypes function."""
    from scipy.linalg import cython_blas

    capsule = cython_blas.__pyx_capi__["dsyrk"]
    get_name = ctypes.pythonapi.PyCapsule_GetName
    get_name.restype, get_name.argtypes = ctypes.c_char_p, [ctypes.py_object]
    get_ptr = ctypes.pythonapi.PyCapsule_GetPointer
    get_ptr.restype, get_ptr.argtypes = ctypes.c_void_p, [ctypes.py_object, ctypes.c_char_p]
    addr = get_ptr(capsule, get_name(capsule))
    pc, pi, pd = ctypes.c_char_p, ctypes.POINTER(ctypes.c_int), ctypes.POINTER(ctypes.c_double)
    # uplo, trans, n, k, alpha, a, lda, beta, c, ldc
    proto = ctypes.CFUNCTYPE(None, pc, pc, pi, pi, pd, ctypes.c_void_p, pi, pd, ctypes.c_void_p, pi)
    return proto(addr)


@numba.njit(cache=True, nogil=True)
def _mirror_upper_to_lower(a: np.ndarray) -> None:  # pragma: no cover - compiled
    n = a.shape[0]
    b = _MIRROR_BLOCK
    for ib in range(0, n, b):
        iend = min(ib + b, n)
        for jb in range(0, ib + 1, b):
            jend = min(jb + b, n)
            for i in range(ib, iend):
                for j in range(jb, min(jend, i)):
                    a[i, j] = a[j, i]


def downdate_symmetric(p: np.ndarray, w: np.ndarray) -> None:
    """``p -= w.T @ w`` in place, exactly symmetric; ``p``: symmetric (d, d) float64 view with unit
    column stride (any row stride), ``w``: (k, d)."""
    d = p.shape[0]
    if p.ndim != 2 or p.shape[1] != d or w.ndim != 2 or w.shape[1] != d:
        raise ValueError(f"downdate_symmetric: shapes {p.shape} and {w.shape} do not match (d, d), (k, d)")
    if p.dtype != np.float64 or p.strides[1] != 8 or p.strides[0] % 8 or p.strides[0] < 8 * d:
        raise ValueError("downdate_symmetric: p must be a float64 view with unit column stride")
    if d < SMALL_DIM:
        p -= w.T @ w
        return
    w = np.ascontiguousarray(w, dtype=np.float64)
    k = w.shape[0]
    ldc = p.strides[0] // 8
    # Row-major p (row stride ldc) is column-major p^T = p with ldc; row-major w (k x d) is column-major
    # A = w^T (d x k, lda = d). Column-major C := C - A A^T on the lower triangle == row-major upper.
    c_int, c_double = ctypes.c_int, ctypes.c_double
    _dsyrk()(b"L", b"N", ctypes.byref(c_int(d)), ctypes.byref(c_int(k)), ctypes.byref(c_double(-1.0)),
             w.ctypes.data, ctypes.byref(c_int(d)), ctypes.byref(c_double(1.0)), p.ctypes.data,
             ctypes.byref(c_int(ldc)))
    _mirror_upper_to_lower(p)

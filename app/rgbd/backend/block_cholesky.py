"""Sparse Cholesky ``H = L L^T`` of a symmetric positive-definite matrix of dense 6x6 blocks (numba).

The pose graph's normal equations have one 6x6 block per pose pair joined by an edge. Factorising
them as a scalar sparse matrix (SciPy's SuperLU, the previous solver) pays for LU (both factors),
pivoting bookkeeping and per-entry indexing; here the sparsity is handled at the level of poses:

- **Symbolic phase, once per graph** (:class:`BlockCholesky`): the block pattern of L in the given
  (fill-reducing) order by the elimination-tree column merge; fundamental supernodes (runs of
  block columns with nested patterns) stored as dense row-major panels; the position of every
  edge block in that storage. Reused by every numeric factorisation of the same graph (every
  Gauss-Newton iteration and every damped retry).
- **Numeric phase** (:meth:`BlockCholesky.factorise`): right-looking supernodal: per supernode the
  dense Cholesky of its diagonal part (LAPACK ``dpotrf``), the panel below times its inverse
  transpose (BLAS ``dtrsm``), the lower triangle of the update ``U = L_below L_below^T`` (BLAS
  ``dsyrk``) scattered into the later panels; SciPy's BLAS/LAPACK, called from numba through function
  pointers. A supernode of one block column (most of them) runs as direct 6x6 loops instead (no
  LAPACK call). No pivoting; a non-positive pivot raises :class:`NotPositiveDefinite`.
- **Assembly** (:meth:`BlockCholesky.assemble` from edge blocks, :meth:`BlockCholesky.assemble_opposite`
  from one Jacobian per edge when the other end's is its negative): straight into the panels.
- **Solve** (:meth:`BlockCholesky.solve`): forward and backward substitution by panels.

Measured on sphere2500 (2499 free poses, 14994 unknowns, block minimum-degree order): L holds
35893 off-diagonal blocks (1.34 M scalars, 0.27 GFlop per factorisation) in 1877 supernodes
(1728 of one column; those of >= 4 columns hold 84 % of the flops); see docs/pose_graph.md.
"""
from __future__ import annotations

import ctypes

import numpy as np
from numba import njit
from numba.extending import get_cython_function_address

B = 6  # block size (an SE(3) pose)
# LLVM fast-math without 'nnan'/'ninf': the pivot test must see a NaN (reassociation lets the 6-term
# dot products vectorise)
_FASTMATH = {"contract", "reassoc", "arcp", "nsz"}


# SciPy's BLAS / LAPACK (the library numba's own np.linalg calls), Fortran interface: every argument a
# pointer. Passed to the kernels as arguments (not globals), so numba's on-disk cache stays valid.
_VP = ctypes.c_void_p


def _fortran(module: str, name: str, nargs: int):
    return ctypes.CFUNCTYPE(None, *([_VP] * nargs))(get_cython_function_address(f"scipy.linalg.{module}", name))


_POTRF = _fortran("cython_lapack", "dpotrf", 5)  # uplo, n, a, lda, info
_TRSM = _fortran("cython_blas", "dtrsm", 11)  # side, uplo, transa, diag, m, n, alpha, a, lda, b, ldb
_SYRK = _fortran("cython_blas", "dsyrk", 10)  # uplo, trans, n, k, alpha, a, lda, beta, c, ldc


class NotPositiveDefinite(RuntimeError):
    """The matrix has a non-positive pivot: singular or indefinite (e.g. a pose without edges)."""


@njit(cache=True)
def _symbolic(n, a_rows, a_cols):  # pragma: no cover - numba
    """Block pattern of L from the strictly-lower block pattern (a_rows > a_cols) of H.

    Returns (colptr, rows): column k's blocks are rows[colptr[k]:colptr[k+1]], its diagonal first,
    then the off-diagonal row blocks ascending."""
    # lower pattern of A by column
    cnt = np.zeros(n + 1, np.int64)
    for e in range(a_rows.size):
        cnt[a_cols[e] + 1] += 1
    aptr = np.cumsum(cnt)
    fill = aptr[:-1].copy()
    aidx = np.empty(a_rows.size, np.int64)
    for e in range(a_rows.size):
        c = a_cols[e]
        aidx[fill[c]] = a_rows[e]
        fill[c] += 1
    # column structures: struct(L_k) = struct(A_k) U struct(children) \ {k}
    child_head = np.full(n, -1, np.int64)
    child_next = np.full(n, -1, np.int64)
    mark = np.full(n, -1, np.int64)
    structs = []
    buf = np.empty(n, np.int64)
    for k in range(n):
        m = 0
        mark[k] = k
        for p in range(aptr[k], aptr[k + 1]):
            i = aidx[p]
            if mark[i] != k:
                mark[i] = k
                buf[m] = i
                m += 1
        c = child_head[k]
        while c >= 0:
            sc = structs[c]
            for p in range(sc.size):
                i = sc[p]
                if mark[i] != k:
                    mark[i] = k
                    buf[m] = i
                    m += 1
            c = child_next[c]
        s = np.sort(buf[:m])
        structs.append(s)
        if m > 0:
            parent = s[0]
            child_next[k] = child_head[parent]
            child_head[parent] = k
    colptr = np.zeros(n + 1, np.int64)
    for k in range(n):
        colptr[k + 1] = colptr[k] + 1 + structs[k].size
    rows = np.empty(colptr[n], np.int64)
    for k in range(n):
        rows[colptr[k]] = k
        rows[colptr[k] + 1:colptr[k + 1]] = structs[k]
    return colptr, rows


# ------------------------------------------------------------------------------------- supernodal


@njit(cache=True)
def _supernodes(n, colptr, rows):  # pragma: no cover - numba
    """Fundamental supernodes: column k+1 joins k's when struct(L_k) = {k+1} U struct(L_k+1).
    Returns (sn_start (S+1,), sn_of (n,), sn_rowptr (S+1,), sn_rows): supernode s holds block columns
    sn_start[s]..sn_start[s+1]-1; its panel's block rows are sn_rows[sn_rowptr[s]:sn_rowptr[s+1]]
    (its own columns, then the rows below, ascending)."""
    starts = [0]
    for k in range(n - 1):
        m = colptr[k + 1] - colptr[k] - 1
        m1 = colptr[k + 2] - colptr[k + 1] - 1
        if not (m >= 1 and rows[colptr[k] + 1] == k + 1 and m - 1 == m1):
            starts.append(k + 1)
    starts.append(n)
    S = len(starts) - 1
    sn_start = np.array(starts, np.int64)
    sn_of = np.empty(n, np.int64)
    sn_rowptr = np.zeros(S + 1, np.int64)
    for s in range(S):
        c0, c1 = sn_start[s], sn_start[s + 1]
        sn_of[c0:c1] = s
        sn_rowptr[s + 1] = sn_rowptr[s] + (c1 - c0) + (colptr[c1] - colptr[c1 - 1] - 1)
    sn_rows = np.empty(sn_rowptr[S], np.int64)
    for s in range(S):
        c0, c1 = sn_start[s], sn_start[s + 1]
        p = sn_rowptr[s]
        for c in range(c0, c1):
            sn_rows[p] = c
            p += 1
        for q in range(colptr[c1 - 1] + 1, colptr[c1]):
            sn_rows[p] = rows[q]
            p += 1
    return sn_start, sn_of, sn_rowptr, sn_rows


@njit(cache=True)
def _element(sn_start, sn_of, sn_rowptr, sn_rows, sn_off, i, j):  # pragma: no cover - numba
    """Flat index of the top-left scalar of block (i, j), i >= j, in the panel storage."""
    s = sn_of[j]
    lo, hi = sn_rowptr[s], sn_rowptr[s + 1]
    nc = B * (sn_start[s + 1] - sn_start[s])
    w = sn_start[s + 1] - sn_start[s]
    if i < sn_start[s + 1]:
        rp = i - sn_start[s]
    else:
        rp = w + np.searchsorted(sn_rows[lo + w:hi], i)
    return sn_off[s] + B * rp * nc + B * (j - sn_start[s])


@njit(cache=True, fastmath=_FASTMATH)
def _narrow_column(V, P, s, nb, sn_start, sn_rowptr, sn_rows, sn_off, sn_of, scratch):  # pragma: no cover
    """Supernode of one block column: 6x6 Cholesky, off-diagonal blocks times its inverse transpose,
    block updates of the later panels. False on a non-positive pivot."""
    for c in range(B):
        t = P[c, c]
        for q in range(c):
            t -= P[c, q] * P[c, q]
        if not t > 0.0:
            return False
        t = np.sqrt(t)
        P[c, c] = t
        for r in range(c + 1, B):
            u = P[r, c]
            for q in range(c):
                u -= P[r, q] * P[c, q]
            P[r, c] = u / t
        for r in range(c):
            P[r, c] = 0.0
    for r in range(B, B * nb):  # X <- X D^-T, row by row
        for c in range(B):
            u = P[r, c]
            for q in range(c):
                u -= P[r, q] * P[c, q]
            P[r, c] = u / P[c, c]
    base_rows = sn_rowptr[s]
    t_prev = -1
    for b in range(1, nb):
        j = sn_rows[base_rows + b]
        t = sn_of[j]
        if t != t_prev:
            lo, hi = sn_rowptr[t], sn_rowptr[t + 1]
            for q in range(lo, hi):
                scratch[sn_rows[q]] = q - lo
            t_prev = t
        tnc = B * (sn_start[t + 1] - sn_start[t])
        col0 = sn_off[t] + B * (j - sn_start[t])
        for a in range(b, nb):
            base = col0 + B * scratch[sn_rows[base_rows + a]] * tnc
            for r in range(B):
                for c in range(B):
                    u = 0.0
                    for q in range(B):
                        u += P[B * a + r, q] * P[B * b + c, q]
                    V[base + r * tnc + c] -= u
    return True


@njit(cache=True)
def _sn_factorise(V, sn_start, sn_rowptr, sn_rows, sn_off, sn_of, scratch, U,
                  potrf, trsm, syrk):  # pragma: no cover - numba
    """In-place supernodal right-looking Cholesky; -1 on success, else the failing supernode.

    A row-major (nr, nc) panel is, to BLAS, the column-major (nc, nr) matrix ``[D^T | X^T]``: LAPACK
    ``potrf('U')`` on its first nc columns leaves the row-major lower factor L (reads only the row-major
    lower triangle), ``trsm('L', 'U', 'T')`` turns ``X^T`` into ``L^-1 X^T`` (the panel below, times
    ``L^-T``, in place) and ``syrk('U', 'T')`` forms the row-major lower triangle of the update
    ``L_below L_below^T`` into ``U``, from which the lower blocks are subtracted from later panels."""
    S = sn_start.size - 1
    ch = np.array([ord("U"), ord("T"), ord("L"), ord("N")], np.uint8)
    ints = np.zeros(4, np.int32)  # n, ld, m, info
    dbl = np.array([1.0, 0.0, -1.0])
    for s in range(S):
        w = sn_start[s + 1] - sn_start[s]
        nb = sn_rowptr[s + 1] - sn_rowptr[s]
        nc, nr = B * w, B * nb
        P = V[sn_off[s]:sn_off[s] + nr * nc].reshape(nr, nc)
        if w == 1:  # a single 6x6 column (most supernodes): direct loops, no LAPACK call
            if not _narrow_column(V, P, s, nb, sn_start, sn_rowptr, sn_rows, sn_off, sn_of, scratch):
                return s
            continue
        ints[0] = nc
        ints[1] = nc
        ints[3] = 0
        potrf(ch[0:].ctypes, ints[0:].ctypes, P.ctypes, ints[1:].ctypes, ints[3:].ctypes)
        if ints[3] != 0:
            return s
        if nb == w:
            continue
        m = nb - w
        ints[2] = B * m
        below_ptr = P[nc:].ctypes
        # X^T <- L^-1 X^T: side L, uplo U, trans T, diag N, (nc x 6m), alpha 1
        trsm(ch[2:].ctypes, ch[0:].ctypes, ch[1:].ctypes, ch[3:].ctypes, ints[0:].ctypes, ints[2:].ctypes,
             dbl[0:].ctypes, P.ctypes, ints[1:].ctypes, below_ptr, ints[1:].ctypes)
        # U (6m x 6m, row-major lower) <- L_below L_below^T
        Um = U[:B * m * B * m].reshape(B * m, B * m)
        syrk(ch[0:].ctypes, ch[1:].ctypes, ints[2:].ctypes, ints[0:].ctypes, dbl[0:].ctypes, below_ptr,
             ints[1:].ctypes, dbl[1:].ctypes, Um.ctypes, ints[2:].ctypes)
        below = sn_rows[sn_rowptr[s] + w:sn_rowptr[s + 1]]
        t_prev = -1
        for b in range(m):
            j = below[b]
            t = sn_of[j]
            if t != t_prev:  # row positions of the target panel
                lo, hi = sn_rowptr[t], sn_rowptr[t + 1]
                for q in range(lo, hi):
                    scratch[sn_rows[q]] = q - lo
                t_prev = t
            tnc = B * (sn_start[t + 1] - sn_start[t])
            col0 = sn_off[t] + B * (j - sn_start[t])
            base = col0 + B * scratch[below[b]] * tnc  # diagonal block: its lower triangle only
            for r in range(B):
                for c in range(r + 1):
                    V[base + r * tnc + c] -= Um[B * b + r, B * b + c]
            for a in range(b + 1, m):
                base = col0 + B * scratch[below[a]] * tnc
                for r in range(B):
                    for c in range(B):
                        V[base + r * tnc + c] -= Um[B * a + r, B * b + c]
    return -1


@njit(cache=True, fastmath=_FASTMATH)
def _sn_solve(V, sn_start, sn_rowptr, sn_rows, sn_off, rhs):  # pragma: no cover - numba
    S = sn_start.size - 1
    y = rhs.copy().ravel()
    for s in range(S):
        w = sn_start[s + 1] - sn_start[s]
        nb = sn_rowptr[s + 1] - sn_rowptr[s]
        nc, nr = B * w, B * nb
        P = V[sn_off[s]:sn_off[s] + nr * nc].reshape(nr, nc)
        x0 = B * sn_start[s]
        for r in range(nc):  # forward substitution with the diagonal part
            t = y[x0 + r]
            for q in range(r):
                t -= P[r, q] * y[x0 + q]
            y[x0 + r] = t / P[r, r]
        for a in range(w, nb):
            i = B * sn_rows[sn_rowptr[s] + a]
            for r in range(B):
                t = 0.0
                for q in range(nc):
                    t += P[B * a + r, q] * y[x0 + q]
                y[i + r] -= t
    for s in range(S - 1, -1, -1):
        w = sn_start[s + 1] - sn_start[s]
        nb = sn_rowptr[s + 1] - sn_rowptr[s]
        nc, nr = B * w, B * nb
        P = V[sn_off[s]:sn_off[s] + nr * nc].reshape(nr, nc)
        x0 = B * sn_start[s]
        for a in range(w, nb):
            i = B * sn_rows[sn_rowptr[s] + a]
            for q in range(nc):
                t = 0.0
                for r in range(B):
                    t += P[B * a + r, q] * y[i + r]
                y[x0 + q] -= t
        for r in range(nc - 1, -1, -1):  # backward substitution with the diagonal part transposed
            t = y[x0 + r]
            for q in range(r + 1, nc):
                t -= P[q, r] * y[x0 + q]
            y[x0 + r] = t / P[r, r]
    return y


@njit(cache=True)
def _sn_slots(sn_start, sn_of, sn_rowptr, sn_rows, sn_off, fi, fj):  # pragma: no cover - numba
    E = fi.size
    sii = np.full(E, -1, np.int64)
    sjj = np.full(E, -1, np.int64)
    soff = np.full(E, -1, np.int64)
    flip = np.zeros(E, np.bool_)
    for e in range(E):
        a, b = fi[e], fj[e]
        if a >= 0:
            sii[e] = _element(sn_start, sn_of, sn_rowptr, sn_rows, sn_off, a, a)
        if b >= 0:
            sjj[e] = _element(sn_start, sn_of, sn_rowptr, sn_rows, sn_off, b, b)
        if a >= 0 and b >= 0 and a != b:
            if a > b:
                soff[e] = _element(sn_start, sn_of, sn_rowptr, sn_rows, sn_off, a, b)
            else:
                soff[e] = _element(sn_start, sn_of, sn_rowptr, sn_rows, sn_off, b, a)
                flip[e] = True
    return sii, sjj, soff, flip


@njit(cache=True)
def _sn_assemble(size, sn_of, sn_start, fi, sii, sjj, soff, flip, Hii, Hij, Hjj, fj):  # pragma: no cover
    V = np.zeros(size)
    for e in range(sii.size):
        # row stride of the panel holding each block = 6 x (width of the supernode of its column)
        if sii[e] >= 0:
            st = B * (sn_start[sn_of[fi[e]] + 1] - sn_start[sn_of[fi[e]]])
            for r in range(B):
                for c in range(B):
                    V[sii[e] + r * st + c] += Hii[e, r, c]
            if sii[e] == sjj[e]:  # self-edge: H_ij + H_ji on the diagonal
                for r in range(B):
                    for c in range(B):
                        V[sii[e] + r * st + c] += Hij[e, r, c] + Hij[e, c, r]
        if sjj[e] >= 0:
            st = B * (sn_start[sn_of[fj[e]] + 1] - sn_start[sn_of[fj[e]]])
            for r in range(B):
                for c in range(B):
                    V[sjj[e] + r * st + c] += Hjj[e, r, c]
        o = soff[e]
        if o >= 0:
            col = min(fi[e], fj[e])
            st = B * (sn_start[sn_of[col] + 1] - sn_start[sn_of[col]])
            for r in range(B):
                for c in range(B):
                    V[o + r * st + c] += Hij[e, c, r] if flip[e] else Hij[e, r, c]
    return V


@njit(cache=True, fastmath=_FASTMATH)
def _sn_assemble_opposite(size, n, sn_of, sn_start, fi, fj, sii, sjj, soff, flip, J, Om, r):  # pragma: no cover
    """Normal equations of edges whose Jacobians wrt their two ends are -J and J: per edge
    ``A = J^T Om J`` enters as Hii = Hjj = A, Hij = -A and ``g = J^T Om r`` as b_i -= g, b_j += g."""
    V = np.zeros(size)
    bvec = np.zeros(B * n)
    OJ = np.empty((B, B))
    A = np.empty((B, B))
    Or = np.empty(B)
    for e in range(sii.size):
        for p in range(B):  # OJ = Om J, Or = Om r
            u = 0.0
            for q in range(B):
                u += Om[e, p, q] * r[e, q]
            Or[p] = u
            for c in range(B):
                u = 0.0
                for q in range(B):
                    u += Om[e, p, q] * J[e, q, c]
                OJ[p, c] = u
        for p in range(B):  # A = J^T OJ (symmetric: lower half computed, mirrored)
            for c in range(p + 1):
                u = 0.0
                for q in range(B):
                    u += J[e, q, p] * OJ[q, c]
                A[p, c] = u
                A[c, p] = u
        a, bb = fi[e], fj[e]
        for p in range(B):
            u = 0.0
            for q in range(B):
                u += J[e, q, p] * Or[q]
            if a >= 0:
                bvec[B * a + p] -= u
            if bb >= 0:
                bvec[B * bb + p] += u
        if sii[e] >= 0:
            st = B * (sn_start[sn_of[a] + 1] - sn_start[sn_of[a]])
            for p in range(B):
                for c in range(B):
                    V[sii[e] + p * st + c] += A[p, c]
            if sii[e] == sjj[e]:  # self-edge: H_ij + H_ji = -2A on the diagonal
                for p in range(B):
                    for c in range(B):
                        V[sii[e] + p * st + c] -= 2.0 * A[p, c]
        if sjj[e] >= 0:
            st = B * (sn_start[sn_of[bb] + 1] - sn_start[sn_of[bb]])
            for p in range(B):
                for c in range(B):
                    V[sjj[e] + p * st + c] += A[p, c]
        o = soff[e]
        if o >= 0:  # -A is symmetric: the same block whichever end comes first
            st = B * (sn_start[sn_of[min(a, bb)] + 1] - sn_start[sn_of[min(a, bb)]])
            for p in range(B):
                for c in range(B):
                    V[o + p * st + c] -= A[p, c]
    return V, bvec


class BlockCholesky:
    """Symbolic analysis of one block pattern, reused by every numeric factorisation.

    ``fi, fj``: (E,) block indices (position in the elimination order, -1 = fixed pose) of each
    edge's two ends; ``n``: number of free blocks.
    """

    def __init__(self, n: int, fi: np.ndarray, fj: np.ndarray) -> None:
        fi = np.asarray(fi, dtype=np.int64)
        fj = np.asarray(fj, dtype=np.int64)
        m = (fi >= 0) & (fj >= 0) & (fi != fj)
        lo, hi = np.minimum(fi[m], fj[m]), np.maximum(fi[m], fj[m])
        self.n = int(n)
        self.fi, self.fj = fi, fj
        colptr, rows = _symbolic(self.n, hi, lo)
        self.nnz_blocks = int(rows.size - self.n)  # off-diagonal blocks of L
        self.sn_start, self.sn_of, self.sn_rowptr, self.sn_rows = _supernodes(self.n, colptr, rows)
        width = np.diff(self.sn_start)
        height = np.diff(self.sn_rowptr)
        self.sn_off = np.r_[0, np.cumsum(B * B * width * height)].astype(np.int64)
        self.size = int(self.sn_off[-1])
        self.sn_off = self.sn_off[:-1].copy()
        self.sii, self.sjj, self.soff, self.flip = _sn_slots(
            self.sn_start, self.sn_of, self.sn_rowptr, self.sn_rows, self.sn_off, fi, fj)
        # flat index of every scalar diagonal entry (damping, diagonal())
        k = np.arange(self.n)
        top = np.array([_element(self.sn_start, self.sn_of, self.sn_rowptr, self.sn_rows, self.sn_off, j, j)
                        for j in k], dtype=np.int64)
        stride = B * width[self.sn_of]
        self.diag_index = (top[:, None] + np.arange(B)[None, :] * (stride[:, None] + 1)).ravel()
        self._scratch = np.zeros(max(self.n, 1), np.int64)
        below = B * (height - width)
        self._update = np.empty(max(int((below**2).max()) if below.size else 0, 1))  # syrk output
        self.L: np.ndarray | None = None
        self._factor_buf: np.ndarray | None = None

    @property
    def n_supernodes(self) -> int:
        return int(self.sn_start.size - 1)

    def assemble(self, Hii: np.ndarray, Hij: np.ndarray, Hjj: np.ndarray) -> np.ndarray:
        """Lower blocks of ``H = sum_e`` [[Hii, Hij], [Hij^T, Hjj]] of each edge, in L's panel storage."""
        return _sn_assemble(self.size, self.sn_of, self.sn_start, self.fi, self.sii, self.sjj, self.soff,
                            self.flip, np.ascontiguousarray(Hii), np.ascontiguousarray(Hij),
                            np.ascontiguousarray(Hjj), self.fj)

    def assemble_opposite(self, J: np.ndarray, Om: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(V, b): the lower blocks of ``H = sum_e J_e^T Om_e J_e`` in L's panel storage and
        ``b = sum_e J_e^T Om_e r_e`` (6n,) for edges whose Jacobians are ``-J_e`` (end i) and ``J_e``
        (end j), e.g. the SE(3) between factor with left increments; one pass, no (E,6,6) temporaries.
        ``J, Om`` (E,6,6), ``r`` (E,6)."""
        return _sn_assemble_opposite(self.size, self.n, self.sn_of, self.sn_start, self.fi, self.fj, self.sii,
                                     self.sjj, self.soff, self.flip, np.ascontiguousarray(J, dtype=float),
                                     np.ascontiguousarray(Om, dtype=float), np.ascontiguousarray(r, dtype=float))

    def diagonal(self, V: np.ndarray) -> np.ndarray:
        """(6n,) scalar diagonal of the assembled H."""
        return V[self.diag_index].copy()

    def factorise(self, V: np.ndarray, add_diag: np.ndarray | None = None) -> None:
        """Numeric factorisation of the assembled ``V`` (copied) plus an optional scalar diagonal
        ``add_diag`` (6n,) (Levenberg-Marquardt damping). Raises NotPositiveDefinite."""
        if self._factor_buf is None:  # kept: a fresh 12 MB copy per factorisation costs its page faults
            self._factor_buf = np.empty(self.size)
        L = self._factor_buf
        np.copyto(L, V)
        if add_diag is not None:
            L[self.diag_index] += add_diag
        s = _sn_factorise(L, self.sn_start, self.sn_rowptr, self.sn_rows, self.sn_off, self.sn_of, self._scratch,
                          self._update, _POTRF, _TRSM, _SYRK)
        if s >= 0:
            self.L = None
            raise NotPositiveDefinite(f"not positive definite in block columns {self.sn_start[s]}.."
                                      f"{self.sn_start[s + 1] - 1}")
        self.L = L

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """x with H x = rhs for the last factorisation; rhs (6n,)."""
        if self.L is None:
            raise RuntimeError("solve() before a successful factorise()")
        return _sn_solve(self.L, self.sn_start, self.sn_rowptr, self.sn_rows, self.sn_off,
                         np.ascontiguousarray(rhs, dtype=float))

"""Sparse Cholesky ``H = L L^T`` of a symmetric positive-definite matrix of dense 6x6 blocks (numba).

The pose graph's normal equations have one 6x6 block per pose pair joined by an edge. Factorising
them as a scalar sparse matrix (SciPy's SuperLU, the previous solver) pays for LU (both factors),
pivoting bookkeeping and per-entry indexing; here the sparsity is handled at the level of poses:

- **Symbolic phase, once per graph** (:class:`BlockCholesky`): the block pattern of L in the given
  (fill-reducing) order by the elimination-tree column merge, the position of every edge block in
  L's storage, and the flat list of block updates ``L_ij -= L_ik L_jk^T`` (source, source,
  destination) in elimination order. Reused by every numeric factorisation of the same graph
  (every Gauss-Newton iteration and every damped retry).
- **Numeric phase** (:meth:`BlockCholesky.factorise`): right-looking: for each block column k, the
  6x6 Cholesky of its diagonal block, the off-diagonal blocks times its inverse transpose, then
  its updates of later columns. No pivoting; a non-positive pivot (singular or indefinite H)
  raises :class:`NotPositiveDefinite`.
- **Solve** (:meth:`BlockCholesky.solve`): block forward and backward substitution.

Measured on sphere2500 (2499 free poses, 14994 unknowns, block minimum-degree order): L holds
35893 off-diagonal blocks (1.34 M scalars), 621452 block updates (0.27 GFlop); see
docs/pose_graph.md for timings.
"""
from __future__ import annotations

import numpy as np
from numba import njit

B = 6  # block size (an SE(3) pose)
# LLVM fast-math without 'nnan'/'ninf': the pivot test must see a NaN (reassociation lets the 6-term
# dot products vectorise)
_FASTMATH = {"contract", "reassoc", "arcp", "nsz"}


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


@njit(cache=True)
def _find(colptr, rows, i, j):  # pragma: no cover - numba
    """Storage index of block (i, j), i >= j (must be in the pattern)."""
    lo, hi = colptr[j], colptr[j + 1]
    return lo + np.searchsorted(rows[lo:hi], i)


@njit(cache=True)
def _updates(n, colptr, rows):  # pragma: no cover - numba
    """Flat block updates V[dst] -= V[src_i] V[src_j]^T grouped by eliminated column (uptr)."""
    total = 0
    for k in range(n):
        m = colptr[k + 1] - colptr[k] - 1
        total += m * (m + 1) // 2
    src_i = np.empty(total, np.int64)
    src_j = np.empty(total, np.int64)
    dst = np.empty(total, np.int64)
    uptr = np.zeros(n + 1, np.int64)
    t = 0
    for k in range(n):
        lo, hi = colptr[k] + 1, colptr[k + 1]
        for pj in range(lo, hi):
            j = rows[pj]
            for pi in range(pj, hi):
                src_i[t] = pi
                src_j[t] = pj
                dst[t] = _find(colptr, rows, rows[pi], j)
                t += 1
        uptr[k + 1] = t
    return uptr, src_i, src_j, dst


@njit(cache=True, fastmath=_FASTMATH)
def _factorise(V, colptr, uptr, src_i, src_j, dst):  # pragma: no cover - numba
    """In-place right-looking block Cholesky of V (lower blocks of H in L's pattern).
    Returns -1 on success, else the block column with a non-positive pivot."""
    n = colptr.size - 1
    LjT = np.empty((B, B))
    for k in range(n):
        d = colptr[k]
        D = V[d]
        # dense 6x6 Cholesky of the diagonal block (lower triangle; upper zeroed)
        for c in range(B):
            s = D[c, c]
            for m in range(c):
                s -= D[c, m] * D[c, m]
            if not s > 0.0:
                return k
            s = np.sqrt(s)
            D[c, c] = s
            for r in range(c + 1, B):
                t = D[r, c]
                for m in range(c):
                    t -= D[r, m] * D[c, m]
                D[r, c] = t / s
            for r in range(c):
                D[r, c] = 0.0
        # off-diagonal blocks: X <- X D^-T (row-wise forward substitution)
        for p in range(d + 1, colptr[k + 1]):
            X = V[p]
            for r in range(B):
                for c in range(B):
                    t = X[r, c]
                    for m in range(c):
                        t -= X[r, m] * D[c, m]
                    X[r, c] = t / D[c, c]
        # updates of later columns, grouped by destination column j (L_jk^T loaded once)
        t = uptr[k]
        while t < uptr[k + 1]:
            pj = src_j[t]
            Lj = V[pj]
            for r in range(B):
                for c in range(B):
                    LjT[r, c] = Lj[c, r]
            while t < uptr[k + 1] and src_j[t] == pj:
                Li = V[src_i[t]]
                Y = V[dst[t]]
                for r in range(B):
                    for c in range(B):
                        s = 0.0
                        for m in range(B):
                            s += Li[r, m] * LjT[m, c]
                        Y[r, c] -= s
                t += 1
    return -1


@njit(cache=True)
def _solve(V, colptr, rows, rhs):  # pragma: no cover - numba
    """x with L L^T x = rhs, rhs (n, 6) (not modified)."""
    n = colptr.size - 1
    y = rhs.copy()
    for k in range(n):
        D = V[colptr[k]]
        for r in range(B):
            t = y[k, r]
            for m in range(r):
                t -= D[r, m] * y[k, m]
            y[k, r] = t / D[r, r]
        for p in range(colptr[k] + 1, colptr[k + 1]):
            i = rows[p]
            X = V[p]
            for r in range(B):
                t = 0.0
                for m in range(B):
                    t += X[r, m] * y[k, m]
                y[i, r] -= t
    for k in range(n - 1, -1, -1):
        for p in range(colptr[k] + 1, colptr[k + 1]):
            i = rows[p]
            X = V[p]
            for r in range(B):
                t = 0.0
                for m in range(B):
                    t += X[m, r] * y[i, m]
                y[k, r] -= t
        D = V[colptr[k]]
        for r in range(B - 1, -1, -1):
            t = y[k, r]
            for m in range(r + 1, B):
                t -= D[m, r] * y[k, m]
            y[k, r] = t / D[r, r]
    return y


@njit(cache=True)
def _edge_slots(colptr, rows, fi, fj):  # pragma: no cover - numba
    """Storage indices of each edge's blocks: (ii, jj, lower off-diagonal) or -1 for a fixed end;
    ``flip`` = the lower block is H_ij^T (fi < fj), else H_ij."""
    E = fi.size
    sii = np.full(E, -1, np.int64)
    sjj = np.full(E, -1, np.int64)
    soff = np.full(E, -1, np.int64)
    flip = np.zeros(E, np.bool_)
    for e in range(E):
        a, b = fi[e], fj[e]
        if a >= 0:
            sii[e] = colptr[a]
        if b >= 0:
            sjj[e] = colptr[b]
        if a >= 0 and b >= 0 and a != b:
            if a > b:
                soff[e] = _find(colptr, rows, a, b)
            else:
                soff[e] = _find(colptr, rows, b, a)
                flip[e] = True
    return sii, sjj, soff, flip


@njit(cache=True)
def _assemble(nslots, sii, sjj, soff, flip, Hii, Hij, Hjj):  # pragma: no cover - numba
    """Lower blocks of H = sum over edges, in L's storage (fill blocks zero)."""
    V = np.zeros((nslots, B, B))
    for e in range(sii.size):
        if sii[e] >= 0:
            V[sii[e]] += Hii[e]
        if sjj[e] >= 0:
            V[sjj[e]] += Hjj[e]
        if sii[e] == sjj[e] and sii[e] >= 0:  # self-edge (i == j): H_ij + H_ji on the diagonal
            V[sii[e]] += Hij[e] + Hij[e].T
        o = soff[e]
        if o >= 0:
            if flip[e]:
                V[o] += Hij[e].T
            else:
                V[o] += Hij[e]
    return V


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
        self.colptr, self.rows = _symbolic(self.n, hi, lo)
        self.uptr, self.src_i, self.src_j, self.dst = _updates(self.n, self.colptr, self.rows)
        self.sii, self.sjj, self.soff, self.flip = _edge_slots(self.colptr, self.rows, fi, fj)
        self.diag_slots = self.colptr[:-1]
        self.L: np.ndarray | None = None

    @property
    def nnz_blocks(self) -> int:
        """Off-diagonal blocks of L."""
        return int(self.rows.size - self.n)

    @property
    def n_updates(self) -> int:
        return int(self.dst.size)

    def assemble(self, Hii: np.ndarray, Hij: np.ndarray, Hjj: np.ndarray) -> np.ndarray:
        """Lower blocks of ``H = sum_e`` [[Hii, Hij], [Hij^T, Hjj]] of each edge, in L's storage."""
        return _assemble(self.rows.size, self.sii, self.sjj, self.soff, self.flip,
                         np.ascontiguousarray(Hii), np.ascontiguousarray(Hij), np.ascontiguousarray(Hjj))

    def diagonal(self, V: np.ndarray) -> np.ndarray:
        """(6n,) scalar diagonal of the assembled H."""
        return np.diagonal(V[self.diag_slots], axis1=1, axis2=2).ravel().copy()

    def factorise(self, V: np.ndarray, add_diag: np.ndarray | None = None) -> None:
        """Numeric factorisation of the assembled ``V`` (copied) plus an optional scalar diagonal
        ``add_diag`` (6n,) (Levenberg-Marquardt damping). Raises NotPositiveDefinite."""
        L = V.copy()
        if add_diag is not None:
            idx = np.arange(B)
            L[self.diag_slots[:, None], idx[None, :], idx[None, :]] += add_diag.reshape(-1, B)
        k = _factorise(L, self.colptr, self.uptr, self.src_i, self.src_j, self.dst)
        if k >= 0:
            self.L = None
            raise NotPositiveDefinite(f"non-positive pivot in block column {k}")
        self.L = L

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        """x with H x = rhs for the last factorisation; rhs (6n,)."""
        if self.L is None:
            raise RuntimeError("solve() before a successful factorise()")
        return _solve(self.L, self.colptr, self.rows, np.ascontiguousarray(rhs, dtype=float).reshape(-1, B)).ravel()

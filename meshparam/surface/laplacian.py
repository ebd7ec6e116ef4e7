"""Cotangent and stretch Laplacians of triangle meshes on a fixed sparsity pattern.

Sign convention (the paper's, eq. 4.2): ``L`` is **positive** semi-definite,
``L[i, j] = -w_ij`` for an edge, ``L[i, i] = sum_k w_ik``, so ``L @ 1 = 0``.
This is the negative of libigl's ``igl.cotmatrix``.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..geometry import cross_columns, dot_columns, element_columns, face_areas

#: Cotangent magnitudes are clamped to this value. Sliver triangles (angles of
#: 1e-3 degrees occur in real scans) otherwise give weights of 1e5 and more that
#: wreck the conditioning (DESIGN.md section 6, trap "slivers").
COT_CLAMP = 1.0e4


def cotangents(V: np.ndarray, F: np.ndarray, *, clamp: float = COT_CLAMP) -> np.ndarray:
    """Cotangent of the angle at every corner, shape (m, 3), guarded against slivers.

    Column ``k`` is the cotangent of the angle at vertex ``F[:, k]``, i.e. the angle
    opposite the edge ``(F[:, k+1], F[:, k+2])``. When a face has a cotangent larger than
    ``clamp`` in magnitude, all three of its cotangents are scaled down by the same
    factor: this keeps every element matrix positive semi-definite (clamping one entry
    alone would not). A degenerate face (zero area) gets zero weights.
    """
    out = np.empty(F.shape, dtype=float)
    p = element_columns(V, np.ascontiguousarray(np.asarray(F).T))
    crn = None
    for k in range(3):
        a = [p[(k + 1) % 3][i] - p[k][i] for i in range(3)]
        b = [p[(k + 2) % 3][i] - p[k][i] for i in range(3)]
        out[:, k] = dot_columns(a, b)
        if crn is None:
            cr = cross_columns(a, b)
            crn = np.sqrt(dot_columns(cr, cr))  # twice the area, the same at every corner
    return _guarded(out, crn, clamp)


def _guarded(dots: np.ndarray, twice_area: np.ndarray, clamp: float) -> np.ndarray:
    """Cotangents ``dots / twice_area`` per corner with the guards of :func:`cotangents`: a degenerate
    face gets zeros, a face with a cotangent above ``clamp`` has all three scaled down together."""
    with np.errstate(divide="ignore", invalid="ignore"):
        out = dots / twice_area[:, None]
    out[~np.all(np.isfinite(out), axis=1)] = 0.0
    big = np.abs(out).max(axis=1)
    scale = np.where(big > clamp, clamp / np.maximum(big, 1e-300), 1.0)
    return out * scale[:, None]


class LaplacianPattern:
    """The fixed sparsity pattern of a triangle mesh's vertex Laplacian.

    Builds once the CSC structure (all edges plus the diagonal) and, for every face
    corner, the positions of its four contributions in the data array, so that any
    Laplacian of the form ``sum_faces sum_corners c_fk * (e_i - e_j)(e_i - e_j)^T``
    is assembled with a single ``np.bincount`` (no sorting, no duplicate summing).

    Parameters
    ----------
    F : (m, 3) int array
        Triangles.
    n : int
        Number of vertices.
    """

    def __init__(self, F: np.ndarray, n: int):
        F = np.asarray(F, dtype=np.int64)
        self.n = int(n)
        self.m = F.shape[0]
        # half-edge of corner k: (F[:, k+1], F[:, k+2])
        I = np.concatenate([F[:, (k + 1) % 3] for k in range(3)])
        J = np.concatenate([F[:, (k + 2) % 3] for k in range(3)])
        e = 3 * self.m
        found = self._twinned(I, J)
        if found is None:
            pos_ij, pos_ji, self.diag_pos = self._general(I, J)
        else:
            pos_ij, pos_ji, self.diag_pos = found
        self.row = self.indices.astype(np.int64)
        self.col = np.repeat(np.arange(self.n, dtype=np.int64), np.diff(self.indptr))
        self.nnz = self.indices.size
        pos_ii = self.diag_pos[I]
        pos_jj = self.diag_pos[J]
        self._diag_face = np.stack([self.diag_pos[F[:, k]] for k in range(3)], axis=1)
        self._pos_ij = pos_ij.reshape(3, self.m)
        self._pos_ji = pos_ji.reshape(3, self.m)
        # gather list: corner-weight index -> data position, with sign
        self._scatter = np.concatenate([pos_ij, pos_ji, pos_ii, pos_jj])
        self._sign = np.concatenate([-np.ones(2 * e), np.ones(2 * e)])

    def _twinned(self, I, J):
        """Positions on a closed manifold mesh, where every half-edge ``(i, j)`` appears once and so
        does its twin ``(j, i)``: the entries are exactly the half-edges and the diagonal, placed by
        SciPy's counting sort (13 ms against 30 ms for :meth:`_general`'s ``np.unique`` on 100K faces). Returns None when
        the mesh is not like that (open, non-manifold, duplicate faces); :meth:`_general` then builds it.
        """
        n, e = self.n, I.size
        diag = np.arange(n, dtype=np.int64)
        # entry (I_h, J_h) holds h + 1, the diagonal entry (v, v) holds e + v + 1
        tag = np.arange(1, e + n + 1, dtype=np.int64)
        M = sp.csc_matrix((tag, (np.concatenate([I, diag]), np.concatenate([J, diag]))), shape=(n, n))
        if M.nnz != e + n:  # two equal half-edges (summed by the conversion)
            return None
        M.sort_indices()
        T = M.T.tocsc()
        T.sort_indices()
        if not (np.array_equal(T.indptr, M.indptr) and np.array_equal(T.indices, M.indices)):
            return None  # a half-edge without its twin
        self.indices = M.indices.astype(np.int32)
        self.indptr = M.indptr.astype(np.int32)
        pos = np.empty(e + n, dtype=np.int64)
        pos[M.data - 1] = np.arange(e + n)
        # T holds at the position of (i, j) the tag of (j, i)
        pos_ji = pos[T.data[pos[:e]] - 1]
        return pos[:e], pos_ji, pos[e:]

    def _general(self, I, J):
        """Positions for any triangle list, by sorting all entry keys (see :meth:`_twinned`)."""
        n, e = self.n, I.size
        diag = np.arange(n, dtype=np.int64)
        rows = np.concatenate([I, J, diag])
        cols = np.concatenate([J, I, diag])
        key = cols * n + rows  # CSC order: by column, then row
        ukey, inv = np.unique(key, return_inverse=True)
        self.indices = (ukey % n).astype(np.int32)
        self.indptr = np.searchsorted(ukey // n, np.arange(n + 1)).astype(np.int32)
        return inv[:e], inv[e:2 * e], inv[2 * e:]

    def face_pair_positions(self) -> np.ndarray:
        """Data position of entry ``(F[f, a], F[f, b])`` for every face, shape (m, 3, 3)."""
        out = np.empty((self.m, 3, 3), dtype=np.int64)
        out[:, [0, 1, 2], [0, 1, 2]] = self._diag_face
        for a in range(3):
            for b in range(3):
                if a == b:
                    continue
                k = 3 - a - b
                out[:, a, b] = self._pos_ij[k] if (k + 1) % 3 == a else self._pos_ji[k]
        return out

    def assemble(self, corner_weights: np.ndarray) -> sp.csc_matrix:
        """Laplacian whose edge weight from corner k of face f is ``corner_weights[f, k]``."""
        return self.matrix(self.assemble_data(corner_weights))

    def assemble_data(self, corner_weights: np.ndarray) -> np.ndarray:
        """CSC data array (pattern of this object) for the given corner weights."""
        w = np.asarray(corner_weights, dtype=float).T.reshape(-1)  # corner-major, matches I/J
        w4 = np.concatenate([w, w, w, w]) * self._sign
        return np.bincount(self._scatter, weights=w4, minlength=self.nnz)

    def matrix(self, data: np.ndarray) -> sp.csc_matrix:
        """A CSC matrix on this pattern, explicit zeros kept."""
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))


def cotangent_corner_weights(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Per-corner half-cotangent weights ``cot(alpha)/2`` (eq. 4.2), shape (m, 3)."""
    return 0.5 * cotangents(V, F)


def cotangent_laplacian(V: np.ndarray, F: np.ndarray, *, pattern: LaplacianPattern | None = None):
    """Cotangent Laplacian ``L_D`` of eq. (4.2), positive semi-definite.

    Parameters
    ----------
    V : (n, 3) float array
    F : (m, 3) int array
    pattern : LaplacianPattern, optional
        Reuse a precomputed pattern of ``F``.

    Returns
    -------
    L : (n, n) scipy.sparse.csc_matrix
        ``L[i, j] = -(cot a_ij + cot a_ji) / 2`` on edges, rows sum to 0.
        Equal to ``-igl.cotmatrix(V, F)`` up to the sliver clamp :data:`COT_CLAMP`.

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0]]); F = np.array([[0, 1, 2]])
    >>> L = cotangent_laplacian(V, F)
    >>> np.allclose(L @ np.ones(3), 0)
    True
    """
    pattern = pattern or LaplacianPattern(F, V.shape[0])
    return pattern.assemble(cotangent_corner_weights(V, F))


def stretch_corner_weights(V: np.ndarray, F: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Per-corner weights of the stretch Laplacian ``L_S(f)`` (eq. 4.9), shape (m, 3).

    The cotangents are those of the image triangle ``f(t)`` (vertices ``U``), divided by
    the stretch factor ``sigma(t) = |t| / |f(t)|``. Each face's element matrix is
    therefore PSD (DESIGN.md section 6).
    """
    sigma = face_areas(V, F) / np.maximum(face_areas(U, F), 1e-300)
    return 0.5 * cotangents(U, F) / sigma[:, None]


def stretch_laplacian(V: np.ndarray, F: np.ndarray, U: np.ndarray, *, pattern: LaplacianPattern | None = None):
    """Stretch Laplacian ``L_S(f)`` of eq. (4.9), positive semi-definite, ``L_S @ 1 = 0``.

    Parameters
    ----------
    V : (n, 3) float array
        Source mesh vertices.
    F : (m, 3) int array
    U : (n, k) float array
        Image ``f`` of the vertices (k = 2 for a planar map, 3 for a spherical one).
    """
    if U.shape[1] == 2:
        U = np.column_stack([U, np.zeros(U.shape[0])])
    pattern = pattern or LaplacianPattern(F, V.shape[0])
    return pattern.assemble(stretch_corner_weights(V, F, U))


def intrinsic_delaunay(V: np.ndarray, F: np.ndarray):
    """The intrinsic Delaunay triangulation of a surface (libigl, edge flips on the edge lengths).

    Returns ``(F_i, W_i)``: the intrinsic faces (same vertices, flipped edges) and their per-corner
    half-cotangent weights ``cot(alpha)/2`` from the intrinsic edge lengths, ready for
    ``LaplacianPattern(F_i, n).assemble_data(W_i)``. On a Delaunay mesh this is ``F`` and the
    weights of (4.2). Its Laplacian has no negative edge weight (the cotangent sums of a Delaunay
    triangulation are >= 0), so the harmonic maps of CEM stay closer to conformal on meshes with
    obtuse triangles (measured: bulldog_100k 1.0205 deg against 1.0246 deg with (4.2)).
    """
    import igl

    _, lengths, F_i = igl.intrinsic_delaunay_cotmatrix(np.ascontiguousarray(V, dtype=np.float64),
                                                       np.ascontiguousarray(F, dtype=np.int64))
    # libigl: lengths[:, k] is the edge opposite corner k; cot = (b^2 + c^2 - a^2) / (4 area)
    sq = lengths * lengths
    a, b, c = lengths[:, 0], lengths[:, 1], lengths[:, 2]
    area4 = np.sqrt(np.maximum((a + b + c) * (-a + b + c) * (a - b + c) * (a + b - c), 0.0))  # Heron
    dots = np.stack([sq[:, (k + 1) % 3] + sq[:, (k + 2) % 3] - sq[:, k] for k in range(3)], axis=1)
    return np.asarray(F_i, dtype=np.int64), 0.5 * _guarded(dots, area4, COT_CLAMP)

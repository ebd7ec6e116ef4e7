"""Volumetric cotangent and stretch Laplacians of tetrahedral meshes on a fixed sparsity pattern.

Sign convention (the paper's, eq. 4.12): ``L`` is **positive** semi-definite,
``L[i, j] = -w_ij`` for an edge, ``L[i, i] = sum_k w_ik``, so ``L @ 1 = 0``. This is the negative of
libigl's ``igl.cotmatrix(V, T)``.

Edge order of every per-tet ``(k, 6)`` array (libigl's ``cotmatrix_entries`` order), :data:`TET_EDGES`::

    column   0       1       2       3       4       5
    edge    (1, 2)  (2, 0)  (0, 1)  (3, 0)  (3, 1)  (3, 2)     (local corners of T[t])

Column ``e`` and column ``(e + 3) % 6`` are opposite edges. A tet is positively oriented when
``det[p1 - p0, p2 - p0, p3 - p0] > 0`` (:func:`tet_volumes` is then positive, as ``igl.volume``).

Formulas (per tet, ``N_a`` the area vector of the face opposite corner ``a``, ``|N_a| = 2 |face|``,
all four outward or all four inward): the weight of edge ``(a, b)`` with opposite edge ``(c, d)`` is

    w_ab = |e_cd| cot(theta_cd) / 6 = |F_a| |F_b| cos(theta_cd) / (9 |tau|) = -(N_a . N_b) / (36 |tau|)

(eqs. 4.13, 4.14), ``theta_cd`` the dihedral angle at edge ``(c, d)``. The element matrix
``sum_e w_e (e_a - e_b)(e_a - e_b)^T`` is the P1 stiffness matrix ``|tau| grad(phi_a) . grad(phi_b)``,
hence PSD, and ``u^T L u = int |grad u|^2``.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..geometry import corner_edges, cross_columns, dot_columns, element_columns
from ..surface.laplacian import COT_CLAMP

__all__ = [
    "TET_EDGES",
    "TetLaplacianPattern",
    "tet_volumes",
    "tet_dihedral_angles",
    "min_dihedral_angle",
    "tet_cotangent_edge_weights",
    "tet_stretch_edge_weights",
    "volumetric_laplacian",
    "volumetric_stretch_laplacian",
    "volumetric_stretch_energy",
]

#: Local corners ``(a, b)`` of the six edges, in the column order of every ``(k, 6)`` array.
TET_EDGES = np.array([[1, 2], [2, 0], [0, 1], [3, 0], [3, 1], [3, 2]], dtype=np.int64)
_EA, _EB = TET_EDGES[:, 0], TET_EDGES[:, 1]
_OPP = (np.arange(6) + 3) % 6


# --------------------------------------------------------------------------------------------------
# per-tet geometry
# --------------------------------------------------------------------------------------------------
def _cross(a, b):
    return np.stack([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def _tet_terms(X: np.ndarray, T: np.ndarray):
    """(6 * signed volume (k,), W = -(N_a . N_b) / 36 per edge (6, k), edge lengths (6, k)).

    ``X`` is ``(3, n)``; work on component rows so that every operation is a flat vector op.
    """
    p0 = X[:, T[:, 0]]
    d1 = X[:, T[:, 1]] - p0
    d2 = X[:, T[:, 2]] - p0
    d3 = X[:, T[:, 3]] - p0
    # outward area vectors of a positive tet: faces (0,3,2), (0,1,3), (0,2,1) opposite corners 1, 2, 3
    N1 = _cross(d3, d2)
    N2 = _cross(d1, d3)
    N3 = _cross(d2, d1)
    N0 = -(N1 + N2 + N3)
    vol6 = -(d1 * N1).sum(axis=0)
    N = (N0, N1, N2, N3)
    W = np.stack([-(N[a] * N[b]).sum(axis=0) for a, b in TET_EDGES]) / 36.0
    edges = (d2 - d1, -d2, d1, -d3, d1 - d3, d2 - d3)
    lengths = np.stack([np.sqrt((e * e).sum(axis=0)) for e in edges])
    return vol6, W, lengths


def _components(V, name: str) -> np.ndarray:
    V = np.asarray(V, dtype=np.float64)
    if V.ndim != 2 or V.shape[1] != 3:
        raise ValueError(f"{name} must have shape (n, 3), got {V.shape}")
    return np.ascontiguousarray(V.T)


def tet_volumes(V: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Signed volume of every tet, shape (k,): ``det[p1 - p0, p2 - p0, p3 - p0] / 6``.

    Positive for positively oriented tets; equal to ``igl.volume(V, T)``.
    """
    d1, d2, d3 = _tet_edges(V, T)
    return dot_columns(d1, cross_columns(d2, d3)) / 6.0


def _tet_edges(V, T):
    """Edge vectors from corner 0 to corners 1, 2, 3 of every tet, as column triples (:mod:`meshparam.geometry`)."""
    X = _components(V, "V")  # (3, n): its transpose gathers each coordinate from a contiguous column
    return corner_edges(element_columns(X.T, np.ascontiguousarray(np.asarray(T, dtype=np.int64).reshape(-1, 4).T)))


def tet_dihedral_angles(V: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Interior dihedral angles (radians), shape (k, 6), in libigl's ``dihedral_angles`` order.

    Column ``e`` is the angle ``theta_cd`` at the edge ``(c, d)`` *opposite* :data:`TET_EDGES` ``[e]``,
    i.e. the angle in the weight of edge ``e``: ``w_e = |e_cd| cot(theta[:, e]) / 6``. Computed as
    ``atan2(6 |tau| |e_cd|, -N_a . N_b)``, accurate for slivers. A degenerate tet gives 0 or pi.
    Equal to ``igl.dihedral_angles(V, T)[0]``.
    """
    X = _components(V, "V")
    vol6, W, lengths = _tet_terms(X, np.asarray(T, dtype=np.int64))
    return np.arctan2(np.abs(vol6) * lengths[_OPP], 36.0 * W).T


def min_dihedral_angle(V: np.ndarray, T: np.ndarray, *, candidates: int = 64) -> float:
    """The smallest interior dihedral angle (radians) of the tets ``T``: ``tet_dihedral_angles(V, T).min()``.

    Ranks the tets by the largest cosine of their dihedral angles, ``-N_a . N_b / (|N_a| |N_b|)`` from the
    four face normals (no edge lengths, no arc tangents: at 1M tets 0.25-0.35 s against 0.55-1.28 s for the
    minimum of all angles), then measures the ``candidates`` best-ranked tets exactly with
    :func:`tet_dihedral_angles` (accurate for slivers, whose cosines round to 1). ``nan`` for no tets.
    """
    T = np.asarray(T, dtype=np.int64)
    if len(T) == 0:
        return float("nan")
    d1, d2, d3 = _tet_edges(V, T)
    N1, N2, N3 = cross_columns(d3, d2), cross_columns(d1, d3), cross_columns(d2, d1)
    N = ([-(N1[a] + N2[a] + N3[a]) for a in range(3)], N1, N2, N3)
    with np.errstate(invalid="ignore", divide="ignore"):
        inv = [1.0 / np.sqrt(dot_columns(M, M)) for M in N]
        cos = np.max([-dot_columns(N[a], N[b]) * inv[a] * inv[b] for a, b in TET_EDGES], axis=0)
    cos = np.where(np.isnan(cos), 2.0, cos)  # a degenerate face ranks first
    k = min(candidates, len(T))
    pick = np.argpartition(-cos, k - 1)[:k]
    return float(tet_dihedral_angles(V, T[pick]).min())


def _guarded_weights(vol6_src, vol6_img, W_img, len_img, clamp):
    """``s * W_img / |tau|`` with ``s = min(1, clamp / max |cot theta(img)|)`` per tet; 0 if degenerate.

    ``cot theta_cd(img) = 6 W_ab / (|f(tau)| |f(e_cd)|)``; the test is written without dividing by
    ``|f(tau)|`` so that flat images stay finite. Scaling the six weights of a tet by one factor keeps
    its element matrix PSD (clamping one entry alone would not).
    """
    vol_src = np.abs(vol6_src) / 6.0
    vol_img = np.abs(vol6_img) / 6.0
    with np.errstate(divide="ignore", invalid="ignore"):
        cot_times_vol = (6.0 * np.abs(W_img) / len_img[_OPP]).max(axis=0)  # max |cot| * |f(tau)|
        s = np.minimum(1.0, clamp * vol_img / cot_times_vol)
        w = (s / vol_src) * W_img
    bad = ~np.all(np.isfinite(w), axis=0) | (vol_src == 0) | (vol_img == 0)
    w[:, bad] = 0.0
    return np.ascontiguousarray(w.T)


def tet_cotangent_edge_weights(V: np.ndarray, T: np.ndarray, *, clamp: float = COT_CLAMP) -> np.ndarray:
    """Cotangent weights ``|e_cd| cot(theta_cd) / 6`` of eq. (4.13) per tet edge, shape (k, 6).

    Parameters
    ----------
    V : (n, 3) float array
    T : (k, 4) int array
    clamp : float
        Largest allowed ``|cot(theta)|`` of a dihedral angle (default
        :data:`meshparam.surface.laplacian.COT_CLAMP`). A sliver tet exceeding it has all six weights scaled
        by the same factor, which keeps its element matrix PSD. A degenerate tet gets zero weights.

    Returns
    -------
    (k, 6) float array
        Column ``e`` is the weight of edge :data:`TET_EDGES` ``[e]``; it may be zero or negative
        (right or obtuse opposite dihedral angle). Equal to ``igl.cotmatrix_entries(V, T)`` up to the
        clamp. Independent of the tet's orientation.
    """
    X = _components(V, "V")
    vol6, W, lengths = _tet_terms(X, np.asarray(T, dtype=np.int64))
    return _guarded_weights(vol6, vol6, W, lengths, clamp)


def tet_stretch_edge_weights(V: np.ndarray, T: np.ndarray, U: np.ndarray, *,
                             clamp: float = COT_CLAMP) -> np.ndarray:
    """Stretch weights ``w_ij(f)`` of eq. (4.17) per tet edge, shape (k, 6).

    The cotangent weights of the image tet ``f(tau)`` (vertices ``U``) divided by the stretch factor
    ``sigma(tau) = |tau| / |f(tau)|``, i.e. ``-(N_a(f) . N_b(f)) / (36 |tau|)``: each element matrix is
    the image's P1 stiffness matrix times ``|f(tau)| / |tau|``, PSD (DESIGN.md section 6).

    Notes
    -----
    Volumes are unsigned, so an inverted image tet still gives a PSD element. The sliver guard is
    applied to the image's dihedral cotangents (as :func:`tet_cotangent_edge_weights` does to the
    source's), so a flat image tet gets (near-)zero weights, as a degenerate image face does in
    :func:`meshparam.surface.laplacian.stretch_corner_weights`. ``U = V`` gives exactly
    :func:`tet_cotangent_edge_weights`; ``U = c V`` gives ``c**4`` times it.
    """
    X = _components(V, "V")
    Y = _components(U, "U")
    if X.shape != Y.shape:
        raise ValueError(f"U must have the shape of V {V.shape[0], 3}, got {U.shape}")
    T = np.asarray(T, dtype=np.int64)
    vol6 = tet_volumes(V, T) * 6.0
    vol6_img, W_img, len_img = _tet_terms(Y, T)
    return _guarded_weights(vol6, vol6_img, W_img, len_img, clamp)


# --------------------------------------------------------------------------------------------------
# fixed pattern
# --------------------------------------------------------------------------------------------------
class TetLaplacianPattern:
    """The fixed sparsity pattern of a tet mesh's vertex Laplacian.

    Builds once the CSC structure (all edges plus the diagonal) and, for every tet edge, the index
    of its unique edge, so that any Laplacian ``sum_tets sum_edges w_te (e_a - e_b)(e_a - e_b)^T`` is
    assembled by one ``np.bincount`` over the ``6 k`` tet edges and three scatters over the unique
    edges (no sorting, no duplicate summing). Same interface as
    :class:`meshparam.surface.laplacian.LaplacianPattern`, so it plugs into
    :class:`meshparam.linalg.solvers.DirichletSolver`.

    Parameters
    ----------
    T : (k, 4) int array
        Tetrahedra.
    n : int
        Number of vertices (unreferenced vertices get an explicit zero diagonal entry).

    Attributes
    ----------
    indices, indptr : int arrays
        CSC structure, rows sorted within each column.
    row, col : (nnz,) int64 arrays
        Row and column of every stored entry.
    diag_pos : (n,) int64 array
        Data position of ``(i, i)``.
    nnz : int
    edges : (ne, 2) int64 array
        Unique edges ``(lo, hi)``, ``lo < hi``, sorted.
    edge_of : (k, 6) int64 array
        Unique edge of every tet edge (the gather list), columns in :data:`TET_EDGES` order.
    edge_pos : (ne, 2) int64 array
        Data positions of ``(lo, hi)`` and ``(hi, lo)``.
    """

    def __init__(self, T: np.ndarray, n: int):
        T = np.asarray(T, dtype=np.int64)
        self.n = int(n)
        self.k = T.shape[0]
        n = self.n
        A = T[:, _EA]
        B = T[:, _EB]
        key = np.minimum(A, B) * n + np.maximum(A, B)  # (k, 6)
        ukey, inv = np.unique(key.ravel(), return_inverse=True)
        self.edge_of = inv.reshape(self.k, 6)
        elo, ehi = ukey // n, ukey % n
        self.edges = np.column_stack([elo, ehi])
        ne = ukey.size
        diag = np.arange(n, dtype=np.int64)
        rows = np.concatenate([elo, ehi, diag])
        cols = np.concatenate([ehi, elo, diag])
        order = np.argsort(cols * n + rows, kind="stable")  # CSC: by column, then row
        pos = np.empty_like(order)
        pos[order] = np.arange(order.size)
        self.nnz = int(order.size)
        itype = np.int32 if max(self.nnz, n) < 2 ** 31 - 1 else np.int64
        self.row = rows[order]
        self.col = cols[order]
        self.indices = self.row.astype(itype)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(self.col, minlength=n))]).astype(itype)
        self.edge_pos = np.column_stack([pos[:ne], pos[ne:2 * ne]])
        self.diag_pos = pos[2 * ne:]
        self._elo, self._ehi = elo, ehi

    def tet_pair_positions(self, T: np.ndarray) -> np.ndarray:
        """Data position of entry ``(T[t, a], T[t, b])`` for every tet of ``T``, shape (k, 4, 4)."""
        T = np.asarray(T, dtype=np.int64)
        pos = np.empty((len(T), 4, 4), dtype=np.int64)
        for a in range(4):
            pos[:, a, a] = self.diag_pos[T[:, a]]
        for e, (a, b) in enumerate(TET_EDGES):
            ue = self.edge_of[:, e]
            lo_first = T[:, a] < T[:, b]
            pos[:, a, b] = np.where(lo_first, self.edge_pos[ue, 0], self.edge_pos[ue, 1])
            pos[:, b, a] = np.where(lo_first, self.edge_pos[ue, 1], self.edge_pos[ue, 0])
        return pos

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])

    def edge_sums(self, edge_weights: np.ndarray) -> np.ndarray:
        """Total weight of every unique edge, shape (ne,), from per-tet weights (k, 6)."""
        w = np.asarray(edge_weights, dtype=np.float64)
        if w.shape != (self.k, 6):
            raise ValueError(f"edge_weights must have shape ({self.k}, 6), got {w.shape}")
        return np.bincount(self.edge_of.ravel(), weights=w.ravel(), minlength=self.n_edges)

    def assemble_data(self, edge_weights: np.ndarray) -> np.ndarray:
        """CSC data array (pattern of this object) for per-tet edge weights (k, 6)."""
        ew = self.edge_sums(edge_weights)
        data = np.empty(self.nnz, dtype=np.float64)
        data[self.edge_pos[:, 0]] = -ew
        data[self.edge_pos[:, 1]] = -ew
        data[self.diag_pos] = (np.bincount(self._elo, weights=ew, minlength=self.n)
                               + np.bincount(self._ehi, weights=ew, minlength=self.n))
        return data

    def assemble(self, edge_weights: np.ndarray) -> sp.csc_matrix:
        """Laplacian whose weight from edge ``e`` of tet ``t`` is ``edge_weights[t, e]``."""
        return self.matrix(self.assemble_data(edge_weights))

    def matrix(self, data: np.ndarray) -> sp.csc_matrix:
        """A CSC matrix on this pattern, explicit zeros kept."""
        return sp.csc_matrix((data, self.indices, self.indptr), shape=(self.n, self.n))


# --------------------------------------------------------------------------------------------------
# operators
# --------------------------------------------------------------------------------------------------
def volumetric_laplacian(V: np.ndarray, T: np.ndarray, *, pattern: TetLaplacianPattern | None = None,
                         clamp: float = COT_CLAMP) -> sp.csc_matrix:
    """Volumetric cotangent Laplacian ``L_D`` of eqs. (4.12)-(4.14), positive semi-definite.

    Parameters
    ----------
    V : (n, 3) float array
    T : (k, 4) int array
    pattern : TetLaplacianPattern, optional
        Reuse a precomputed pattern of ``T``.
    clamp : float
        Sliver guard, see :func:`tet_cotangent_edge_weights`.

    Returns
    -------
    L : (n, n) scipy.sparse.csc_matrix
        ``L[i, j] = -w_ij``, rows sum to 0; ``u^T L u = int |grad u|^2`` for a P1 function ``u``, so
        ``E_D(f) = trace(f^T L f) / 2`` (4.11) is ``3 |M| / 2`` for the identity. Equal to
        ``-igl.cotmatrix(V, T)`` up to the clamp.

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]); T = np.array([[0, 1, 2, 3]])
    >>> L = volumetric_laplacian(V, T)
    >>> bool(np.allclose(L @ np.ones(4), 0)), float(0.5 * np.trace(V.T @ (L @ V)))
    (True, 0.25)
    """
    pattern = pattern or TetLaplacianPattern(T, V.shape[0])
    return pattern.assemble(tet_cotangent_edge_weights(V, T, clamp=clamp))


def volumetric_stretch_laplacian(V: np.ndarray, T: np.ndarray, U: np.ndarray, *,
                                 pattern: TetLaplacianPattern | None = None,
                                 clamp: float = COT_CLAMP) -> sp.csc_matrix:
    """Volumetric stretch Laplacian ``L_S(f)`` of eqs. (4.17), (4.19), PSD, ``L_S @ 1 = 0``.

    Parameters
    ----------
    V : (n, 3) float array
        Source mesh vertices.
    T : (k, 4) int array
    U : (n, 3) float array
        Image ``f`` of the vertices.
    pattern : TetLaplacianPattern, optional
    clamp : float
        Sliver guard on the image's dihedral cotangents.

    Notes
    -----
    Element contributions are the image's cotangent weights divided by ``sigma(tau) = |tau|/|f(tau)|``
    (see :func:`tet_stretch_edge_weights`). ``L_S(V) = L_D``; ``L_S(c V) = c**4 L_D``.
    """
    pattern = pattern or TetLaplacianPattern(T, V.shape[0])
    return pattern.assemble(tet_stretch_edge_weights(V, T, U, clamp=clamp))


def volumetric_stretch_energy(V: np.ndarray, T: np.ndarray, U: np.ndarray, *,
                              clamp: float = COT_CLAMP) -> float:
    """Volumetric stretch energy ``E_S(f) = trace(f^T L_S(f) f) / 2`` of eq. (4.18).

    Evaluated per element, without assembling: ``1/2 sum_t sum_e w_te(f) |f_a - f_b|^2``.

    Notes
    -----
    Closed form: the element matrix of ``tau`` is ``|f(tau)|/|tau|`` times the P1 stiffness matrix
    of ``f(tau)``, and the identity of ``f(tau)`` has Dirichlet integral ``3 |f(tau)|``, so

        E_S(f) = (3/2) sum_tau |f(tau)|**2 / |tau|

    (for tets untouched by the sliver guard). By Cauchy-Schwarz ``E_S(f) >= (3/2) |f(M)|**2 / |M|``
    with equality exactly when ``sigma`` is the same on every tet: the minimisers at fixed image
    volume are the volume-preserving maps (up to a global scale). ``E_S(id) = E_D(id) = 3 |M| / 2``,
    ``E_S(c id) = c**6 E_S(id)``: normalise ``|M|`` to ``|f(M)|`` before comparing energies.
    """
    Y = _components(U, "U")
    T = np.asarray(T, dtype=np.int64)
    w = tet_stretch_edge_weights(V, T, U, clamp=clamp)
    A, B = T[:, _EA], T[:, _EB]
    sq = np.zeros(w.shape)
    for Yc in Y:  # one coordinate at a time: (k, 6) temporaries only
        d = Yc[A] - Yc[B]
        sq += d * d
    return float(0.5 * np.einsum("ke,ke->", w, sq))

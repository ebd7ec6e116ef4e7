"""Gather lists: how element values add up into the CSC data array of a fixed pattern.

A :class:`GatherStage` maps ``n_in`` input values to ``n_out`` sums: sum ``i`` adds the entries
``offsets[i] .. offsets[i + 1] - 1`` of ``sources``, each naming an input value, a negative entry
``s`` standing for ``-values[~s]``. The sums then need no float atomics (one work-item per sum).
The entries of each sum are in the order in which the library's ``np.bincount`` adds them, so the
result equals ``pattern.assemble_data`` to rounding (bitwise for the surface pattern).

A :class:`PreparedPattern` is the chain of stages of one pattern, built once on the host and cached
per pattern object (:func:`prepare_pattern`):

- :class:`meshparam.surface.laplacian.LaplacianPattern`: one stage, the ``3 m`` corner weights (face-major,
  as the kernels write them) to the ``nnz`` data entries, from the pattern's ``_scatter``/``_sign``.
- :class:`meshparam.solid.laplacian.TetLaplacianPattern`: two stages, the ``6 k`` tet edge weights to
  the unique edges (``edge_of``), then the edge sums to the data entries (``-w`` at ``edge_pos``,
  the incident sums at ``diag_pos``), as ``TetLaplacianPattern.assemble_data`` does.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from ..solid.laplacian import TetLaplacianPattern
from ..surface.laplacian import LaplacianPattern

__all__ = ["GatherStage", "PreparedPattern", "gather_stage", "pattern_info", "prepare_pattern"]

_INT32_MAX = np.iinfo(np.int32).max


@dataclass(frozen=True, eq=False)
class GatherStage:
    """One gather: ``sums[i] = sum_j ±values[sources[j]]`` over ``offsets[i] <= j < offsets[i+1]``."""

    offsets: np.ndarray
    sources: np.ndarray
    n_in: int

    @property
    def n_out(self) -> int:
        return int(self.offsets.size - 1)

    @property
    def index_dtype(self) -> np.dtype:
        return self.offsets.dtype


def gather_stage(targets: np.ndarray, sources: np.ndarray, negative: np.ndarray | None,
                 n_out: int, n_in: int) -> GatherStage:
    """The stage that adds ``±values[sources[j]]`` into ``sums[targets[j]]``, in the order of ``j``.

    Indices are int32 when everything fits, else int64 (the kernel is then built with
    ``-DGATHER_INDEX=long``).
    """
    targets = np.asarray(targets, dtype=np.int64)
    if targets.size and (targets.min() < 0 or targets.max() >= n_out):
        raise ValueError(f"gather targets must lie in [0, {n_out}), got {targets.min()}..{targets.max()}")
    itype = np.int32 if max(targets.size, n_in) < _INT32_MAX else np.int64
    # group the entries by target, keeping their order inside a group (bincount's summation
    # order): SciPy's COO -> CSR conversion (columns j, all distinct) is that counting sort, with
    # the sources carried along as the data; 6x faster than a stable argsort at 10M entries
    src = np.asarray(sources, dtype=np.int64)
    if negative is not None:
        src = np.where(np.asarray(negative, dtype=bool), ~src, src)
    j = np.arange(targets.size, dtype=itype)
    grouped = sp.coo_matrix((src.astype(itype), (targets, j)),
                            shape=(n_out, max(targets.size, 1))).tocsr()
    if not np.array_equal(grouped.indptr[-1:], [targets.size]):  # nothing merged or dropped
        raise AssertionError("gather list lost entries")
    offsets = grouped.indptr.astype(itype)
    src = grouped.data.astype(itype)
    return GatherStage(offsets=offsets, sources=src, n_in=int(n_in))


@dataclass(frozen=True, eq=False)
class PreparedPattern:
    """The gather stages of one pattern, with the sizes the backends check arrays against.

    Attributes
    ----------
    kind : {"surface", "tet"}
    n : int
        Vertices.
    n_elements : int
        Faces ``m`` or tets ``k``.
    values_per_element : int
        3 corner weights per face, 6 edge weights per tet.
    nnz : int
    stages : tuple of GatherStage
    """

    kind: str
    n: int
    n_elements: int
    values_per_element: int
    nnz: int
    stages: tuple

    @property
    def nbytes(self) -> int:
        return sum(s.offsets.nbytes + s.sources.nbytes for s in self.stages)


def _prepare_surface(p: LaplacianPattern) -> PreparedPattern:
    m = p.m
    j = np.arange(12 * m, dtype=np.int64) % (3 * m)  # index into the corner-major weights
    face_major = (j % m) * 3 + j // m  # the same weight in the kernels' (m, 3) C order
    stage = gather_stage(p._scatter, face_major, p._sign < 0, p.nnz, 3 * m)
    return PreparedPattern("surface", p.n, m, 3, int(p.nnz), (stage,))


def _prepare_tet(p: TetLaplacianPattern) -> PreparedPattern:
    k, ne = p.k, p.n_edges
    to_edges = gather_stage(p.edge_of.ravel(), np.arange(6 * k), None, ne, 6 * k)
    e = np.arange(ne, dtype=np.int64)
    lo, hi = p.edges[:, 0], p.edges[:, 1]
    targets = np.concatenate([p.edge_pos[:, 0], p.edge_pos[:, 1], p.diag_pos[lo], p.diag_pos[hi]])
    negative = np.concatenate([np.ones(2 * ne, bool), np.zeros(2 * ne, bool)])
    to_data = gather_stage(targets, np.concatenate([e, e, e, e]), negative, int(p.nnz), ne)
    return PreparedPattern("tet", p.n, k, 6, int(p.nnz), (to_edges, to_data))


def pattern_info(pattern) -> tuple:
    """``(kind, n, n_elements, values_per_element, nnz)`` of a pattern, without building anything."""
    if isinstance(pattern, PreparedPattern):
        p = pattern
        return p.kind, p.n, p.n_elements, p.values_per_element, p.nnz
    if isinstance(pattern, LaplacianPattern):
        return "surface", pattern.n, pattern.m, 3, int(pattern.nnz)
    if isinstance(pattern, TetLaplacianPattern):
        return "tet", pattern.n, pattern.k, 6, int(pattern.nnz)
    raise TypeError(f"pattern must be a LaplacianPattern or TetLaplacianPattern, got "
                    f"{type(pattern).__name__}")


_CACHE: "weakref.WeakKeyDictionary[object, PreparedPattern]" = weakref.WeakKeyDictionary()


def prepare_pattern(pattern) -> PreparedPattern:
    """The :class:`PreparedPattern` of a surface or tet pattern, built once per pattern object.

    Parameters
    ----------
    pattern : LaplacianPattern, TetLaplacianPattern or PreparedPattern
        A prepared pattern is returned as it is.

    Notes
    -----
    The cache holds the pattern weakly: dropping the pattern drops its gather lists.
    """
    if isinstance(pattern, PreparedPattern):
        return pattern
    prepared = _CACHE.get(pattern)
    if prepared is None:
        if isinstance(pattern, LaplacianPattern):
            prepared = _prepare_surface(pattern)
        elif isinstance(pattern, TetLaplacianPattern):
            prepared = _prepare_tet(pattern)
        else:
            raise TypeError(f"pattern must be a LaplacianPattern or TetLaplacianPattern, got "
                            f"{type(pattern).__name__}")
        _CACHE[pattern] = prepared
    return prepared

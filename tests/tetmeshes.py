"""Synthetic tet meshes for the tests: structured cube grids (6 tets per cell) and a ball.

Every generator returns positively oriented tets (``det[p1 - p0, p2 - p0, p3 - p0] > 0``).
"""
from __future__ import annotations

from itertools import permutations, product

import numpy as np
import pytest
from conftest import TET_MESHES  # noqa: E402 - the one place the shared folder is resolved


def shared_tet(name: str):
    """(V, T) of a shared tet mesh, or skip when the shared folder is missing."""
    from meshparam.solid.io import read_tet_mesh

    path = TET_MESHES / name
    if not path.exists():
        pytest.skip(f"shared tet mesh {name} not available at {path}")
    return read_tet_mesh(path)


def _signed_volumes(V, T):
    P = V[T]
    return np.einsum("ij,ij->i", P[:, 1] - P[:, 0], np.cross(P[:, 2] - P[:, 0], P[:, 3] - P[:, 0])) / 6.0


def cube_grid(nx: int, ny: int | None = None, nz: int | None = None, *, cells=None,
              lo=(0.0, 0.0, 0.0), hi=(1.0, 1.0, 1.0), compact: bool = True):
    """Box ``[lo, hi]`` cut into ``nx * ny * nz`` cells, each into 6 tets around its main diagonal.

    The Freudenthal (Kuhn) subdivision: for every permutation ``p`` of the axes, the tet
    ``c, c + e_p0, c + e_p0 + e_p1, c + (1, 1, 1)``; conforming across cells. Odd permutations
    have two corners swapped, so every tet is positively oriented.

    Parameters
    ----------
    cells : (nx, ny, nz) bool array, optional
        Keep only these cells (cavities, rings). Default all.
    compact : bool
        Drop vertices no kept cell uses (and renumber), so that the result has no unreferenced vertex.
    """
    ny = nx if ny is None else ny
    nz = nx if nz is None else nz
    xs = [np.linspace(lo[a], hi[a], m + 1) for a, m in enumerate((nx, ny, nz))]
    X, Y, Z = np.meshgrid(*xs, indexing="ij")
    V = np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])

    def vid(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    I, J, K = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    keep = np.ones((nx, ny, nz), bool) if cells is None else np.asarray(cells, bool)
    I, J, K = I[keep], J[keep], K[keep]
    tets = []
    for p in permutations(range(3)):
        corner = np.zeros(3, dtype=np.int64)
        path = [corner.copy()]
        for axis in p[:2]:
            corner[axis] += 1
            path.append(corner.copy())
        path.append(np.ones(3, dtype=np.int64))
        ids = [vid(I + c[0], J + c[1], K + c[2]) for c in path]
        odd = sum(p[a] > p[b] for a in range(3) for b in range(a + 1, 3)) % 2
        if odd:
            ids[1], ids[2] = ids[2], ids[1]
        tets.append(np.stack(ids, axis=1))
    # cell-major order: the six tets of a cell are consecutive
    T = np.stack(tets, axis=1).reshape(-1, 4).astype(np.int64)
    if compact:
        used = np.unique(T)
        remap = np.full(len(V), -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        V, T = V[used], remap[T]
    assert np.all(_signed_volumes(V, T) > 0)
    return V, T


def ball_grid(n: int):
    """Unit ball: the grid of ``[-1, 1]^3`` (``n`` cells a side) mapped radially, ``x |x|_inf / |x|_2``.

    Boundary vertices land exactly on the unit sphere. The map preserves orientation, and the test
    below checks that every tet stays positively oriented.
    """
    V, T = cube_grid(n, lo=(-1.0, -1.0, -1.0), hi=(1.0, 1.0, 1.0))
    r2 = np.linalg.norm(V, axis=1)
    rinf = np.abs(V).max(axis=1)
    scale = np.divide(rinf, r2, out=np.zeros_like(r2), where=r2 > 0)
    U = V * scale[:, None]
    on_box = np.isclose(rinf, 1.0)
    U[on_box] /= np.linalg.norm(U[on_box], axis=1, keepdims=True)  # exactly radius 1 to rounding
    return U, T


def symmetric_ball_grid(n: int):
    """Unit ball with the symmetry of the octants: ``ball_grid``'s construction on one octant's grid
    (``n`` cells a side), reflected into the other seven.

    The reflections map the coordinate planes onto themselves, so the eight copies are conforming;
    every octant of the result is a mirror image of the first, with exactly the same volume.
    """
    Vq, Tq = cube_grid(n)
    Vs, Ts = [], []
    for k, signs in enumerate(product((1.0, -1.0), repeat=3)):
        T = Tq.copy()
        if np.prod(signs) < 0:  # a reflection: swap two corners to stay positively oriented
            T[:, [1, 2]] = T[:, [2, 1]]
        Vs.append(Vq * np.array(signs))
        Ts.append(T + k * len(Vq))
    V = np.vstack(Vs)
    T = np.vstack(Ts)
    V, inverse = np.unique(np.round(V, 12), axis=0, return_inverse=True)
    T = inverse.reshape(-1)[T]
    r2 = np.linalg.norm(V, axis=1)
    rinf = np.abs(V).max(axis=1)
    scale = np.divide(rinf, r2, out=np.zeros_like(r2), where=r2 > 0)
    U = V * scale[:, None]
    on_box = np.isclose(rinf, 1.0)
    U[on_box] /= np.linalg.norm(U[on_box], axis=1, keepdims=True)
    assert np.all(_signed_volumes(U, T) > 0)
    return U, T


def single_tet():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    return V, np.array([[0, 1, 2, 3]], dtype=np.int64)


def two_tets():
    """Two positively oriented tets sharing the face (0, 1, 2) (6 boundary faces, 5 vertices)."""
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0.2, 0.2, 1], [0.3, 0.3, -1]])
    T = np.array([[0, 1, 2, 3], [0, 2, 1, 4]], dtype=np.int64)
    assert np.all(_signed_volumes(V, T) > 0)
    return V, T

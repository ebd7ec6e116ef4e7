"""Bijectivity check (App. B.1) and repair (App. B.2, with growing regions) of sphere maps."""
from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .geometry import corner_angles, cross_columns, dot_columns, element_columns
from .maps.stereographic import inverse_stereographic, stereographic

log = logging.getLogger(__name__)


def face_dets(U: np.ndarray, F: np.ndarray) -> np.ndarray:
    """``n(t) . c(t)`` per face, shape (m,), App. B.1: ``n = (p1 - p0) x (p2 - p0)``, ``c`` the centroid.

    Mathematically this is ``det(p0, p1, p2)``, but computed from the edge vectors it keeps its sign
    for triangles far smaller than the sphere: ``p0 . (p1 x p2)`` of three nearly equal unit vectors
    cancels to rounding noise (about 1e-16 absolute) once the edges are below ~1e-8, and reported
    thousands of folds on maps whose limbs are compressed that far (human_man_14k: 1378 against 78).
    Its sign does not change when the vertices are rescaled onto the sphere.
    """
    p0, p1, p2 = element_columns(U, np.ascontiguousarray(F.T))
    a = [p1[i] - p0[i] for i in range(3)]
    b = [p2[i] - p0[i] for i in range(3)]
    n = cross_columns(a, b)
    return dot_columns(n, [(p0[i] + p1[i] + p2[i]) / 3.0 for i in range(3)])


def folded_faces(U: np.ndarray, F: np.ndarray, *, orientation: float = 1.0) -> np.ndarray:
    """Indices of the folded faces of a sphere map (App. B.1): ``orientation * n(t) . c(t) <= 0``.

    Parameters
    ----------
    U : (n, 3) float array
        Image vertices on the unit sphere.
    F : (m, 3) int array
    orientation : float
        +1 if the faces of the source mesh point outward, -1 if inward: the map keeps the
        source's orientation, so its folds are counted relative to it.

    Returns
    -------
    (k,) int array
    """
    return np.flatnonzero(orientation * face_dets(U, F) <= 0)


def mean_value_weights(V: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """Row-stochastic matrix of mean value weights (eq. B.2) of the mesh ``(V, F)``.

    ``W[i, j] = (tan(phi1 / 2) + tan(phi2 / 2)) / |v_j - v_i|`` normalised per row; all
    weights are positive, so solving with them gives a convex combination map.
    """
    n = V.shape[0]
    ang = corner_angles(V, F)
    t = np.tan(0.5 * np.clip(ang, 1e-12, np.pi - 1e-12))
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, l = F[:, k], F[:, (k + 1) % 3], F[:, (k + 2) % 3]
        for other in (j, l):
            d = np.linalg.norm(V[other] - V[i], axis=1)
            rows.append(i)
            cols.append(other)
            vals.append(t[:, k] / np.maximum(d, 1e-300))
    W = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    rs = np.asarray(W.sum(axis=1)).ravel()
    return sp.diags(1.0 / np.maximum(rs, 1e-300)) @ W


def _rotation_to_south(d: np.ndarray) -> np.ndarray:
    """Rotation matrix taking the unit vector ``d`` to (0, 0, -1)."""
    target = np.array([0.0, 0.0, -1.0])
    v = np.cross(d, target)
    c = float(np.dot(d, target))
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


def repair_sphere_folds(V: np.ndarray, F: np.ndarray, U: np.ndarray, *, orientation: float = 1.0,
                        max_rounds: int = 60) -> tuple[np.ndarray, int]:
    """Unfold the folded faces of a sphere map (App. B.2, made robust).

    Each round frees the vertices of the folded faces plus ``k`` rings around them,
    rotates their centre to the south pole, projects stereographically (a conformal
    chart in which the region is near the origin), re-solves the free vertices as a
    convex combination of their neighbours with the mean value weights (B.2) of the
    source mesh, and maps back. If a round does not reduce the number of folds, the
    region grows by one ring. All other vertices are untouched.

    Returns
    -------
    U : (n, 3) float array
        The repaired map (a copy).
    repaired : int
        Number of faces that were folded at the start.
    """
    U = np.array(U, dtype=float, copy=True)
    folded = folded_faces(U, F, orientation=orientation)
    start = folded.size
    if start == 0:
        return U, 0
    n = V.shape[0]
    W = mean_value_weights(V, F)
    adj = (W + W.T).tocsr()
    adj.data[:] = 1.0
    rings, best = 1, folded.size
    for rnd in range(max_rounds):
        free = np.zeros(n, dtype=bool)
        free[F[folded].ravel()] = True
        for _ in range(rings):
            free |= (adj @ free.astype(float)) > 0
        if free.sum() > 0.5 * n:
            log.warning("bijectivity repair: region grew to half the mesh; stopping with %d folds", folded.size)
            break
        centre = U[free].mean(axis=0)
        R = _rotation_to_south(centre / np.linalg.norm(centre))
        h = stereographic(U @ R.T)
        I = np.flatnonzero(free)
        B = np.flatnonzero(~free)
        A = sp.identity(n, format="csr") - W
        A_II = A[I][:, I].tocsc()
        rhs = -(A[I][:, B] @ np.column_stack([h[B].real, h[B].imag]))
        sol = spla.splu(A_II).solve(rhs)
        Un = U.copy()  # only the free vertices move; the others keep their exact values
        Un[I] = inverse_stereographic(sol[:, 0] + 1j * sol[:, 1]) @ R
        new_folded = folded_faces(Un, F, orientation=orientation)
        if new_folded.size < best:
            U, folded, best = Un, new_folded, new_folded.size
        else:
            rings += 1
        if folded.size == 0:
            log.info("bijectivity repair: %d folded faces fixed in %d rounds", start, rnd + 1)
            break
    return U, start

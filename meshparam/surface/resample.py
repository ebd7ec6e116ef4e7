"""A surface on a standard grid through its sphere map: icosphere resampling and spherical harmonics.

A bijective sphere map ``U`` of a surface ``(V, F)`` has an inverse: a point ``p`` of the unit sphere
lies in exactly one spherical triangle of the map (the radial projection of the flat triangle
``U[F[f]]``), at barycentric coordinates ``b``, and the surface point there is ``b . V[F[f]]``.
Sampling every surface of a dataset at the vertices of one icosphere puts them in one-to-one
correspondence (FreeSurfer's ``ic`` surfaces, spherical CNNs); a least-squares fit of real spherical
harmonics to the samples gives SPHARM coefficients.
"""
from __future__ import annotations

import numpy as np

from ..errors import MeshParamError, MeshValidationError

__all__ = ["icosphere", "locate_on_sphere", "resample_surface", "SphereLocator", "spharm_fit", "spharm_evaluate",
           "MAX_ICOSPHERE_LEVEL"]

#: Level 8: 655,362 vertices, 1,310,720 faces.
MAX_ICOSPHERE_LEVEL = 8
#: Points located at once with 12 candidates (fewer with more: the candidates' arrays stay near 25 MB).
LOCATE_CHUNK = 16384
#: Most nearest-centroid candidates tried for a point; past them, the point is tested against every face.
MAX_CANDIDATES = 96


def icosphere(level: int = 3):
    """The unit icosphere: the icosahedron subdivided ``level`` times, vertices projected to radius 1.

    Returns ``(P, G)``: ``10 * 4**level + 2`` vertices and ``20 * 4**level`` outward triangles; the
    vertices of a level are the first rows of the next level's.
    """
    if not 0 <= int(level) <= MAX_ICOSPHERE_LEVEL:
        raise MeshParamError(f"icosphere level {level}: expected an integer in [0, {MAX_ICOSPHERE_LEVEL}]")
    t = (1.0 + 5 ** 0.5) / 2.0
    P = np.array([[-1, t, 0], [1, t, 0], [-1, -t, 0], [1, -t, 0], [0, -1, t], [0, 1, t],
                  [0, -1, -t], [0, 1, -t], [t, 0, -1], [t, 0, 1], [-t, 0, -1], [-t, 0, 1]], dtype=float)
    G = np.array([[0, 11, 5], [0, 5, 1], [0, 1, 7], [0, 7, 10], [0, 10, 11], [1, 5, 9], [5, 11, 4],
                  [11, 10, 2], [10, 7, 6], [7, 1, 8], [3, 9, 4], [3, 4, 2], [3, 2, 6], [3, 6, 8],
                  [3, 8, 9], [4, 9, 5], [2, 4, 11], [6, 2, 10], [8, 6, 7], [9, 8, 1]], dtype=np.int64)
    P /= np.linalg.norm(P, axis=1, keepdims=True)
    for _ in range(int(level)):
        edges = np.sort(np.concatenate([G[:, [0, 1]], G[:, [1, 2]], G[:, [2, 0]]]), axis=1)
        uniq, inv = np.unique(edges, axis=0, return_inverse=True)
        inv = inv.ravel()
        mid = P[uniq].mean(axis=1)
        mid /= np.linalg.norm(mid, axis=1, keepdims=True)
        m = len(G)
        e01, e12, e20 = inv[:m] + len(P), inv[m:2 * m] + len(P), inv[2 * m:] + len(P)
        P = np.vstack([P, mid])
        G = np.vstack([np.column_stack([G[:, 0], e01, e20]), np.column_stack([G[:, 1], e12, e01]),
                       np.column_stack([G[:, 2], e20, e12]), np.column_stack([e01, e12, e20])])
    return P, G


def _barycentric(U, F, faces, P):
    """Barycentric coordinates (q, k, 3) of the rays through ``P`` (q, 3) in the flat triangles
    ``U[F[faces]]`` (``faces`` (q, k)); NaN where a ray misses a triangle's plane on the far side."""
    A, B, C = (U[F[faces, i]] for i in range(3))
    n = np.cross(B - A, C - A)
    denom = np.einsum("qkj,qj->qk", n, P)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.einsum("qkj,qkj->qk", n, A) / denom
    X = t[..., None] * P[:, None, :]
    nn = np.einsum("qkj,qkj->qk", n, n)
    with np.errstate(divide="ignore", invalid="ignore"):
        b0 = np.einsum("qkj,qkj->qk", n, np.cross(B - X, C - X)) / nn
        b1 = np.einsum("qkj,qkj->qk", n, np.cross(C - X, A - X)) / nn
    b = np.stack([b0, b1, 1.0 - b0 - b1], axis=-1)
    b[~(t > 0)] = np.nan
    return b


class SphereLocator:
    """Point location in a sphere map, for many queries: the nearest-centroid tree is built once.

    ``SphereLocator(U, F).locate(P)`` is :func:`locate_on_sphere`.
    """

    def __init__(self, U, F, *, name: str = "sphere map"):
        from scipy.spatial import cKDTree

        from .bijectivity import folded_faces

        self.U = np.asarray(U, dtype=np.float64)
        self.F = np.asarray(F, dtype=np.int64)
        self.name = name
        if not np.isfinite(self.U).all():
            raise MeshValidationError(name, "non_finite", f"{int((~np.isfinite(self.U)).any(axis=1).sum())} rows of "
                                      "the sphere map are not finite")
        folds = folded_faces(self.U, self.F).size
        if folds:  # a folded map has points in no face, or in two
            raise MeshValidationError(name, "map_not_bijective", f"{folds} faces of the sphere map are folded "
                                      "(App. B.1): it has no inverse")
        centroids = self.U[self.F].mean(axis=1)
        centroids /= np.linalg.norm(centroids, axis=1, keepdims=True)
        self.tree = cKDTree(centroids)

    def locate(self, P, *, candidates: int = 12, tolerance: float = 1e-9):
        U, F = self.U, self.F
        P = np.asarray(P, dtype=np.float64)
        P = P / np.linalg.norm(P, axis=1, keepdims=True)
        q = len(P)
        face = np.full(q, -1, dtype=np.int64)
        bary = np.zeros((q, 3))
        todo = np.arange(q)
        k = min(candidates, len(F))
        while todo.size:
            missed = []
            chunk = max(256, LOCATE_CHUNK * candidates // k)
            for start in range(0, len(todo), chunk):  # bounded memory: chunks of the points
                part = todo[start:start + chunk]
                if k < len(F) and k <= MAX_CANDIDATES:
                    _, idx = self.tree.query(P[part], k=k, workers=-1)
                    idx = idx.reshape(len(part), -1)
                else:  # every face, a few points at a time (rare: points on edges the neighbours missed)
                    self._every_face(P, part, face, bary, tolerance)
                    missed.append(part[face[part] < 0])
                    continue
                b = _barycentric(U, F, idx, P[part])
                worst = np.where(np.isnan(b).any(axis=2), -np.inf, b.min(axis=2))
                best = worst.argmax(axis=1)
                found = worst[np.arange(len(part)), best] >= -tolerance
                face[part[found]] = idx[found, best[found]]
                bary[part[found]] = b[found, best[found]]
                missed.append(part[~found])
            todo = np.concatenate(missed)
            if k >= len(F) or k > MAX_CANDIDATES:
                break
            k = min(len(F), k * 8)
        if todo.size:
            raise MeshValidationError(self.name, "map_not_bijective", f"{todo.size} of {q} sphere points lie in no "
                                      f"face of the map (first: {P[todo[0]]}): it does not cover the sphere once")
        return face, bary

    def _every_face(self, P, part, face, bary, tolerance):
        step = max(1, 2_000_000 // max(len(self.F), 1))
        everything = np.arange(len(self.F))
        for i in range(0, len(part), step):
            rows = part[i:i + step]
            idx = np.broadcast_to(everything, (len(rows), len(everything)))
            b = _barycentric(self.U, self.F, idx, P[rows])
            worst = np.where(np.isnan(b).any(axis=2), -np.inf, b.min(axis=2))
            best = worst.argmax(axis=1)
            ok = worst[np.arange(len(rows)), best] >= -tolerance
            face[rows[ok]] = best[ok]
            bary[rows[ok]] = b[ok, best[ok]]


def locate_on_sphere(U, F, P, *, candidates: int = 12, tolerance: float = 1e-9):
    """The face of the sphere map ``U`` whose spherical triangle holds each point ``P``, and where.

    Parameters
    ----------
    U : (n, 3) float array
        A fold-free sphere map (unit vectors) of the faces ``F``.
    F : (m, 3) int array
    P : (q, 3) float array
        Points of the unit sphere.
    candidates : int
        The faces with the nearest centroids tried first (more for the points none of them holds).
    tolerance : float
        A point is in a face when its smallest barycentric coordinate is at least ``-tolerance``.

    Returns
    -------
    face : (q,) int array
    bary : (q, 3) float array
        Barycentric coordinates in ``U[F[face]]`` of the ray through the point (they sum to 1; the
        point is the radial projection of ``bary . U[F[face]]``).

    Raises
    ------
    MeshValidationError
        ``U`` is not finite, has folded faces, or a point lies in no face: it is not a bijective sphere
        map of ``F`` (exit 3 on the command line).
    """
    return SphereLocator(U, F).locate(P, candidates=candidates, tolerance=tolerance)


def resample_surface(V, F, U, P, *, locator: SphereLocator | None = None, name: str = "sphere map"):
    """The surface ``(V, F)`` sampled at the sphere points ``P`` through the inverse of its sphere map ``U``.

    Returns ``(X, face, bary)``: ``X[i] = bary[i] . V[F[face[i]]]`` (q, 3), the face and barycentric
    coordinates of :func:`locate_on_sphere` (any per-vertex attribute ``a`` of the surface resamples
    the same way: ``(bary * a[F[face]]).sum(axis=1)``). ``locator``: a :class:`SphereLocator` of
    ``(U, F)`` kept for many calls.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    face, bary = (locator or SphereLocator(U, F, name=name)).locate(P)
    X = np.einsum("qi,qij->qj", bary, V[F[face]])
    return X, face, bary


def _real_sph_harm(degree: int, P):
    """Real orthonormal spherical harmonics up to ``degree`` at the unit vectors ``P``: (q, (degree+1)^2),
    column ``l^2 + l + m`` for ``-l <= m <= l``: ``Y_l^0``, and for ``m > 0`` ``sqrt(2) Re Y_l^m``
    (``m``) and ``sqrt(2) Im Y_l^m`` (``-m``) of the complex ``Y_l^m`` with the Condon-Shortley phase
    (SciPy's ``sph_harm_y``). The normalised associated Legendre functions come from the stable
    three-term recurrences in ``l`` (O(degree^2) passes over the points, not one special-function call
    per ``(l, m)``: 163K points to degree 20 in 0.6 s against 16 s).
    """
    z = np.clip(P[:, 2], -1.0, 1.0)
    s = np.sqrt(np.maximum(0.0, 1.0 - z * z))  # sin(theta)
    phi = np.arctan2(P[:, 1], P[:, 0])
    cols = np.empty((len(P), (degree + 1) ** 2))
    pmm = np.full(len(P), np.sqrt(1.0 / (4.0 * np.pi)))
    for m in range(degree + 1):
        if m > 0:
            pmm = -np.sqrt((2.0 * m + 1.0) / (2.0 * m)) * s * pmm
        cos_m, sin_m = (np.cos(m * phi), np.sin(m * phi)) if m else (None, None)
        prev, cur = None, pmm
        for lvl in range(m, degree + 1):
            if lvl == m + 1:
                prev, cur = cur, np.sqrt(2.0 * m + 3.0) * z * cur
            elif lvl > m + 1:
                a = np.sqrt((4.0 * lvl * lvl - 1.0) / (lvl * lvl - m * m))
                b = np.sqrt(((lvl - 1.0) ** 2 - m * m) / (4.0 * (lvl - 1.0) ** 2 - 1.0))
                prev, cur = cur, a * (z * cur - b * prev)
            if m == 0:
                cols[:, lvl * lvl + lvl] = cur
            else:
                cols[:, lvl * lvl + lvl + m] = np.sqrt(2.0) * cur * cos_m
                cols[:, lvl * lvl + lvl - m] = np.sqrt(2.0) * cur * sin_m
    return cols


def spharm_fit(P, X, degree: int) -> dict:
    """Least-squares real spherical-harmonic coefficients of the samples ``X`` (q, c) at the sphere points
    ``P`` (q, 3), to ``degree``; ``{"degree", "coefficients" ((degree+1)^2, c), "rms_error"}`` (the RMS
    distance between ``X`` and its reconstruction at ``P``)."""
    if not 0 <= int(degree) <= 60:
        raise MeshParamError(f"spherical-harmonic degree {degree}: expected an integer in [0, 60]")
    P = np.asarray(P, dtype=np.float64)
    X = np.asarray(X, dtype=np.float64)
    if (int(degree) + 1) ** 2 > len(P):
        raise MeshParamError(f"degree {degree} needs {(int(degree) + 1) ** 2} coefficients per coordinate, more "
                             f"than the {len(P)} samples: use a finer icosphere")
    P = P / np.linalg.norm(P, axis=1, keepdims=True)
    # the normal equations, accumulated over chunks of samples (the whole basis matrix at level 8, degree
    # 60 would take 20 GB): on well-spread samples (an icosphere) A^T A is near (q / 4 pi) I (condition
    # 1.3 at level 7, degree 20) and costs a tenth of a QR factorization; lstsq where it is not
    chunk = max(1, 4_000_000 // (int(degree) + 1) ** 2)
    G, R = 0.0, 0.0
    for i in range(0, len(P), chunk):
        A = _real_sph_harm(int(degree), P[i:i + chunk])
        G, R = G + A.T @ A, R + A.T @ X[i:i + chunk]
    try:
        import scipy.linalg as sla

        if np.linalg.cond(G) > 1e8:
            raise np.linalg.LinAlgError
        C = sla.cho_solve(sla.cho_factor(G), R)
    except np.linalg.LinAlgError:
        C, *_ = np.linalg.lstsq(_real_sph_harm(int(degree), P), X, rcond=None)
    sq = 0.0
    for i in range(0, len(P), chunk):
        sq += float(((_real_sph_harm(int(degree), P[i:i + chunk]) @ C - X[i:i + chunk]) ** 2).sum())
    err = float(np.sqrt(sq / len(P)))
    return {"degree": int(degree), "coefficients": C, "rms_error": err}


def spharm_evaluate(coefficients, P):
    """The spherical-harmonic expansion ``coefficients`` ((L+1)^2, c) at the sphere points ``P`` (q, 3)."""
    coefficients = np.asarray(coefficients, dtype=np.float64)
    degree = int(round(np.sqrt(len(coefficients)))) - 1
    P = np.asarray(P, dtype=np.float64)
    return _real_sph_harm(degree, P / np.linalg.norm(P, axis=1, keepdims=True)) @ coefficients

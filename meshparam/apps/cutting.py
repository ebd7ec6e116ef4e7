"""Conforming cuts of a mapped tet mesh along level sets of piecewise-linear fields of the image.

The applications of Sec. 7 cut the unit ball (planes for a partition, a concentric sphere for a
hollow shell) and carry the pieces back to the solid through ``f^{-1}``. The ball map ``f`` is
affine on each tet, so the preimage of a plane cut of an image tet ``f(tau)`` is a plane cut of
``tau`` at the same barycentric positions: cutting the solid's own tets, in image coordinates,
*is* the inverse map of the cut ball, exactly, with no resampling.

:class:`LevelCutMesh` holds the tets in both spaces (``X`` in the solid, ``Y`` in the ball) and a
region label per tet. :meth:`LevelCutMesh.cut` splits the tets of one region along the zero set of
a vertex field (linear in each tet), into tets above and below, *conformingly*: an edge crossed
by the level set gets one new vertex shared by every tet around it, and every clipped face is
triangulated by a rule that depends only on the global vertex numbers of that face (a fan from
its lowest-numbered vertex), so the two tets sharing a face agree on it. Each clipped tet (a
convex polytope) is split by the pulling triangulation from its lowest-numbered vertex, which
induces exactly those face triangulations. The triangulation of a polytope depends only on its
sign pattern and on the order of its vertex numbers, so it is built once per distinct pattern
and applied to all tets that share it, vectorised.

:meth:`LevelCutMesh.volume_above` is the exact volume (in the solid) on the positive side of a
level, in closed form per tet, so that levels can be placed where the solid's volume, not the
ball's, splits as asked.
"""
from __future__ import annotations

from itertools import combinations

import numpy as np

from ..solid.laplacian import tet_volumes
from ..solid.validation import TET_FACES, boundary_faces

__all__ = ["LevelCutMesh", "volume_fraction_above"]

#: Local edges of a tet (vertex pairs) in the order of the edge points 4..9.
EDGES = tuple(combinations(range(4), 2))
_EDGE_ID = {pair: e for e, pair in enumerate(EDGES)} | {pair[::-1]: e for e, pair in enumerate(EDGES)}
_E0 = np.array([a for a, _ in EDGES])
_E1 = np.array([b for _, b in EDGES])

#: Relative distance to a level below which a vertex counts as lying on it (no sliver cut).
SNAP = 1e-10


def volume_fraction_above(D: np.ndarray) -> np.ndarray:
    """Fraction of each tet's volume where a linear field is positive, from its 4 vertex values.

    Parameters
    ----------
    D : (k, 4) float array
        The field at the tets' vertices (linear inside each tet).

    Returns
    -------
    (k,) float array in [0, 1].

    Notes
    -----
    With the values sorted ``d1 <= d2 <= d3 <= d4``: one positive value gives the corner tet at the
    top vertex, ``prod_j d4 / (d4 - dj)``; three give one minus the corner at the bottom vertex; two
    give one minus the prism between the two bottom vertices and the four edge points, split into
    three tets: ``t13 t14 (1 - t24) + t13 t24 (1 - t23) + t23 t24`` with ``tij = -di / (dj - di)``.
    Every denominator is a difference of values of opposite sign, so no cancellation occurs.
    """
    D = np.sort(np.asarray(D, dtype=np.float64), axis=1)
    d1, d2, d3, d4 = D.T
    above = (D > 0).sum(axis=1)
    out = np.zeros(len(D))
    out[above == 4] = 1.0
    one = above == 1
    if one.any():
        a, b, c, d = d1[one], d2[one], d3[one], d4[one]
        out[one] = (d / (d - a)) * (d / (d - b)) * (d / (d - c))
    three = above == 3
    if three.any():
        a, b, c, d = d1[three], d2[three], d3[three], d4[three]
        out[three] = 1.0 - (a / (a - b)) * (a / (a - c)) * (a / (a - d))
    two = above == 2
    if two.any():
        a, b, c, d = d1[two], d2[two], d3[two], d4[two]
        t13, t14, t23, t24 = a / (a - c), a / (a - d), b / (b - c), b / (b - d)
        out[two] = 1.0 - (t13 * t14 * (1.0 - t24) + t13 * t24 * (1.0 - t23) + t23 * t24)
    return np.clip(out, 0.0, 1.0)


class LevelCutMesh:
    """A tet mesh in two spaces, solid ``X`` and ball ``Y``, with a region label per tet.

    Parameters
    ----------
    X : (n, 3) float array
        Vertices in the solid.
    Y : (n, 3) float array
        Their images (the ball map), same rows.
    T : (k, 4) int array
        Positively oriented tets (in both spaces: the map must have no inverted tet).
    labels : (k,) int array, optional
        Initial region of each tet (default 0 for all).

    Attributes
    ----------
    X, Y, T, labels
        Grow with every :meth:`cut`: new vertices are appended, cut tets are replaced by their
        pieces (the order of the tets is not kept).
    """

    def __init__(self, X, Y, T, labels=None):
        self.X = np.asarray(X, dtype=np.float64)
        self.Y = np.asarray(Y, dtype=np.float64)
        self.T = np.asarray(T, dtype=np.int64)
        self.labels = (np.zeros(len(self.T), dtype=np.int64) if labels is None
                       else np.asarray(labels, dtype=np.int64).copy())
        self._volumes = np.abs(tet_volumes(self.X, self.T))

    @property
    def volumes(self) -> np.ndarray:
        """Volume of each tet in the solid ``X``."""
        return self._volumes

    def region_volume(self, region) -> float:
        """Volume in the solid of the tets of ``region`` (a label, a mask, or None for all)."""
        return float(self._volumes[self._mask(region)].sum())

    def _mask(self, region) -> np.ndarray:
        if region is None:
            return np.ones(len(self.T), dtype=bool)
        if isinstance(region, np.ndarray) and region.dtype == bool:
            return region
        return self.labels == region

    def volume_above(self, field: np.ndarray, level: float, region=None) -> float:
        """Volume in the solid of the part of ``region`` where ``field > level``.

        ``field`` holds one value per vertex, read as its piecewise-linear interpolant (exact for
        a linear function of ``Y``, such as a plane's). ``region``: a label, a boolean mask over
        the tets, or None for all tets.
        """
        mask = self._mask(region)
        D = np.asarray(field, dtype=np.float64)[self.T[mask]] - level
        return float((self._volumes[mask] * volume_fraction_above(D)).sum())

    def level_for_volume(self, field: np.ndarray, volume: float, region=None, *, bracket=None) -> float:
        """The level at which the part of ``region`` above it has ``volume`` (in the solid).

        Solved by Brent's method on the exact, monotone :meth:`volume_above` (to round-off), within
        the field's range over the region or within ``bracket``.
        """
        from scipy.optimize import brentq

        mask = self._mask(region)
        if bracket is None:
            values = np.asarray(field, dtype=np.float64)[np.unique(self.T[mask])]
            bracket = (float(values.min()), float(values.max()))
        lo, hi = bracket
        total = float(self._volumes[mask].sum())
        if not 0.0 < volume < total:
            raise ValueError(f"requested volume {volume:.6g} is not inside (0, {total:.6g}), the region's volume")
        return brentq(lambda c: self.volume_above(field, c, mask) - volume, lo, hi,
                      xtol=1e-15 * max(1.0, abs(hi - lo)), rtol=4 * np.finfo(float).eps, maxiter=200)

    def cut(self, field: np.ndarray, level: float, *, region=None, above: int | None = None,
            below: int | None = None) -> int:
        """Split the tets of ``region`` along ``field == level``; label the pieces ``above``/``below``.

        ``region`` as in :meth:`volume_above`; ``above``/``below`` None keep the pieces' labels.
        Vertices within :data:`SNAP` (relative to the field's range over the region) of the level
        count as on it, so no piece is a sliver between a vertex and a cut point next to it. Returns
        the number of tets that were cut.
        """
        field = np.asarray(field, dtype=np.float64)
        if field.shape != (len(self.X),):
            raise ValueError(f"field must have one value per vertex ({len(self.X)}), got shape {field.shape}")
        mask = self._mask(region)
        d = field - level
        used = self.T[mask]
        scale = float(np.abs(field[used]).max()) if used.size else 1.0
        sign = np.sign(d).astype(np.int64)
        sign[np.abs(d) <= SNAP * max(scale, np.finfo(float).tiny)] = 0
        S = sign[self.T]
        has_pos = (S > 0).any(axis=1)
        has_neg = (S < 0).any(axis=1)
        crossing = mask & has_pos & has_neg
        if above is not None:
            self.labels[mask & ~crossing & has_pos] = above
        if below is not None:
            self.labels[mask & ~crossing & ~has_pos] = below
        ncut = int(crossing.sum())
        if ncut == 0:
            return 0

        Tc = self.T[crossing]
        Sc = S[crossing]
        n = len(self.X)
        edge_cross = Sc[:, _E0] * Sc[:, _E1] < 0
        a = Tc[:, _E0][edge_cross]
        b = Tc[:, _E1][edge_cross]
        lo_v, hi_v = np.minimum(a, b), np.maximum(a, b)
        keys, inverse = np.unique(lo_v * n + hi_v, return_inverse=True)
        ea, eb = keys // n, keys % n
        t = d[ea] / (d[ea] - d[eb])
        self.X = np.vstack([self.X, self.X[ea] + t[:, None] * (self.X[eb] - self.X[ea])])
        self.Y = np.vstack([self.Y, self.Y[ea] + t[:, None] * (self.Y[eb] - self.Y[ea])])

        P = np.full((ncut, 10), -1, dtype=np.int64)
        P[:, :4] = Tc
        edge_points = np.full((ncut, 6), -1, dtype=np.int64)
        edge_points[edge_cross] = n + inverse.reshape(-1)
        P[:, 4:] = edge_points
        ranked = np.where(P >= 0, P, np.iinfo(np.int64).max)
        order = np.argsort(ranked, axis=1, kind="stable")
        pattern = ((Sc + 1) * np.array([1, 3, 9, 27])).sum(axis=1)
        keyrows = np.column_stack([pattern, order])
        unique_rows, group = np.unique(keyrows, axis=0, return_inverse=True)
        group = group.reshape(-1)

        parent = np.flatnonzero(crossing)
        new_above, new_below, from_above, from_below = [], [], [], []
        for g, row in enumerate(unique_rows):
            members = P[group == g]
            signs = [int(row[0]) // 3 ** i % 3 - 1 for i in range(4)]
            rank = np.empty(10, dtype=np.int64)
            rank[row[1:]] = np.arange(10)
            up, down = _templates(tuple(signs), tuple(rank))
            if up:
                new_above.append(members[:, np.array(up)].reshape(-1, 4))
                from_above.append(np.repeat(parent[group == g], len(up)))
            if down:
                new_below.append(members[:, np.array(down)].reshape(-1, 4))
                from_below.append(np.repeat(parent[group == g], len(down)))
        kept = ~crossing
        Ta = np.vstack(new_above) if new_above else np.zeros((0, 4), np.int64)
        Tb = np.vstack(new_below) if new_below else np.zeros((0, 4), np.int64)
        self.T = np.vstack([self.T[kept], Ta, Tb])
        old = self.labels
        la = old[np.concatenate(from_above)] if from_above else np.zeros(0, np.int64)
        lb = old[np.concatenate(from_below)] if from_below else np.zeros(0, np.int64)
        if above is not None:
            la = np.full(len(Ta), above)
        if below is not None:
            lb = np.full(len(Tb), below)
        self.labels = np.concatenate([old[kept], la, lb]).astype(np.int64)
        self._volumes = np.concatenate([self._volumes[kept], np.abs(tet_volumes(self.X, Ta)),
                                        np.abs(tet_volumes(self.X, Tb))])
        return ncut

    def refine(self) -> None:
        """Split every tet into 8 (edge midpoints, in both spaces), conformingly; labels are inherited.

        The map is affine on each tet, so the midpoints of ``X`` and ``Y`` correspond and the refined
        mesh carries the same map. A field read at the vertices (such as ``|Y|^2``) is then sampled
        twice as finely: the piecewise-linear interpolant of a quadratic gets 4 times closer to it.
        """
        T, n = self.T, len(self.X)
        a, b = T[:, _E0], T[:, _E1]
        lo, hi = np.minimum(a, b), np.maximum(a, b)
        keys, inverse = np.unique((lo * n + hi).ravel(), return_inverse=True)
        ea, eb = keys // n, keys % n
        self.X = np.vstack([self.X, 0.5 * (self.X[ea] + self.X[eb])])
        self.Y = np.vstack([self.Y, 0.5 * (self.Y[ea] + self.Y[eb])])
        m = (n + inverse).reshape(-1, 6)  # midpoints in the order of EDGES: 01 02 03 12 13 23
        v0, v1, v2, v3 = T.T
        m01, m02, m03, m12, m13, m23 = m.T
        children = np.array([
            [v0, m01, m02, m03], [m01, v1, m12, m13], [m02, m12, v2, m23], [m03, m13, m23, v3],
            # the inner octahedron around its diagonal m02-m13; the other four midpoints form a cycle
            [m02, m13, m01, m03], [m02, m13, m03, m23], [m02, m13, m23, m12], [m02, m13, m12, m01],
        ]).transpose(2, 0, 1)  # (k, 8, 4)
        Tn = children.reshape(-1, 4)
        vol = tet_volumes(self.X, Tn)
        flip = vol < 0
        Tn[flip] = Tn[flip][:, [0, 1, 3, 2]]
        self.T = Tn
        self.labels = np.repeat(self.labels, 8)
        self._volumes = np.abs(vol)

    def region_tets(self, region) -> np.ndarray:
        """The tets of ``region`` (a label or a mask; indices into :attr:`X`)."""
        return self.T[self._mask(region)]

    def region_solid(self, region: int):
        """The tets labelled ``region`` on their own vertices: ``(Vr, Tr)`` in solid coordinates."""
        Tr = self.region_tets(region)
        return _compact(self.X, Tr)

    def region_surface(self, region: int):
        """Boundary of the tets labelled ``region``: ``(Vs, Fs)``, only the vertices the faces use.

        ``Fs`` is oriented outward (faces as in their tets, :data:`TET_FACES`).
        """
        Tr = self.region_tets(region)
        Fr = boundary_faces(Tr) if len(Tr) else np.zeros((0, 3), np.int64)
        return _compact(self.X, Fr)


def _compact(X: np.ndarray, E: np.ndarray):
    """``(X[used], E renumbered)`` for the vertices ``used`` by the elements ``E``."""
    used = np.unique(E)
    remap = np.full(len(X), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return X[used], remap[E]


# --------------------------------------------------------------------------------------------------
_BARY = np.vstack([np.eye(4)] + [(np.eye(4)[a] + np.eye(4)[b]) / 2.0 for a, b in EDGES])
_TEMPLATE_CACHE: dict = {}


def _templates(signs: tuple, rank: tuple):
    """Pieces of a tet with vertex signs ``signs`` above and below the level, as local 4-tuples.

    Local points: 0-3 the tet's vertices, 4-9 the edge points of :data:`EDGES`. ``rank`` orders the
    points by global vertex number. The geometry used to order a section polygon and to orient the
    pieces puts every edge point at its edge's midpoint: that is a plane cut of the same
    combinatorial type (through the same vertices and edges), and neither a convex polygon's cyclic
    order nor the sign of a non-degenerate piece changes along that deformation.
    """
    key = (signs, rank)
    if key not in _TEMPLATE_CACHE:
        _TEMPLATE_CACHE[key] = (_pieces(signs, rank, +1), _pieces(signs, rank, -1))
    return _TEMPLATE_CACHE[key]


def _pieces(signs, rank, side):
    crossing = [4 + e for e, (a, b) in enumerate(EDGES) if signs[a] * signs[b] < 0]
    points = [v for v in range(4) if signs[v] * side >= 0] + crossing
    faces = []
    for a, b, c in TET_FACES:
        poly = []
        for u, v in ((a, b), (b, c), (c, a)):
            if signs[u] * side >= 0:
                poly.append(u)
            if signs[u] * signs[v] < 0:
                poly.append(4 + _EDGE_ID[u, v])
        if len(poly) >= 3 and any(p < 4 and signs[p] * side > 0 for p in poly):
            faces.append(poly)
    section = [v for v in range(4) if signs[v] == 0] + crossing
    if len(section) >= 3:
        faces.append(_cyclic(section))
    apex = min(points, key=lambda p: rank[p])
    pieces = []
    for poly in faces:
        if apex in poly:
            continue
        start = min(range(len(poly)), key=lambda i: rank[poly[i]])
        poly = poly[start:] + poly[:start]
        for j in range(1, len(poly) - 1):
            tet = [apex, poly[0], poly[j], poly[j + 1]]
            if _orientation(tet) < 0:
                tet[2], tet[3] = tet[3], tet[2]
            pieces.append(tuple(tet))
    return pieces


def _cyclic(points):
    """The points of a planar convex polygon (at the midpoint geometry) in cyclic order."""
    if len(points) == 3:
        return list(points)
    P = _BARY[points, 1:]
    C = P - P.mean(axis=0)
    _, _, Vt = np.linalg.svd(C)
    angles = np.arctan2(C @ Vt[1], C @ Vt[0])
    return [points[i] for i in np.argsort(angles)]


def _orientation(tet) -> float:
    P = _BARY[list(tet), 1:]
    return float(np.linalg.det(P[1:] - P[0]))

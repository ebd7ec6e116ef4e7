"""The inverse of a ball map: points of the unit ball back into the solid (Sec. 7 of the paper).

A ball map ``U = f(V)`` (VSEM, Alg. 4.4) is piecewise linear on the tets ``T``; its inverse on the
image tet ``f(tau)`` is the barycentric interpolation of the corners of ``tau`` (App. A). The
applications of Sec. 7 (equal-volume partitions, hollowing for 3D printing) build a uniform mesh
of the ball in spherical coordinates (:func:`meshparam.apps.ballmesh.uniform_ball_mesh`) and pull it back through
``f^{-1}`` (:func:`inverse_map_mesh`); :class:`TetLocator` finds the image tet of each point.
"""
from __future__ import annotations

import logging

import numpy as np

from ..errors import MeshParamError, MeshValidationError
from ..params import check_options

log = logging.getLogger(__name__)

#: Face ``j`` of a tet is the one opposite its corner ``j``.
_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)

#: Grid cell edge as a fraction of the cube root of the mean tet bounding-box volume: smaller cells
#: mean fewer candidates per query but more bucket entries per tet (about (1 / 0.5 + 1)^3 = 27).
_CELL_SCALE = 0.5
#: The grid is coarsened until it holds at most this many bucket entries per tet (a few huge or
#: needle-shaped tets would otherwise fill millions of cells) and as many cells per tet.
_ENTRIES_PER_TET = 40
_CELLS_PER_TET = 8
#: (point, candidate) pairs examined at once: small enough for the temporaries to stay in cache (docs/decisions.md
#: D14).
_PAIR_CHUNK = 1 << 16
#: A tet with ``|det| <= _DEGENERATE * (bounding-box edge)^3`` has no barycentric frame: skipped.
_DEGENERATE = 1e-14


class TetLocator:
    """Point location in a tet mesh: the tet holding each query point and its barycentric coordinates.

    Built once for the image of a ball map and queried many times (the solver-object pattern).

    Parameters
    ----------
    U : (n, 3) float array
        Vertex positions, typically a ball map ``U = f(V)``.
    T : (k, 4) int array
        Tets, positively oriented in ``U``. Inverted tets are located like the others; tets of
        (numerically) zero volume have no barycentric frame and are skipped, so points in them go
        to a neighbour.
    name : str
        Name of the mesh in error messages.

    Attributes
    ----------
    degenerate_count : int
        Tets skipped for their zero volume.
    inverted_count : int
        Tets with negative orientation in ``U`` (the inverse is then not single-valued there).
    last_outside_count : int
        Query points of the last :meth:`locate` in no tet (within ``tolerance``).
    last_outside_distance_max : float
        Largest distance from one of those points to the mesh (0 when there were none).

    Raises
    ------
    MeshValidationError
        ``U`` or ``T`` has the wrong shape or dtype, non-finite values, out-of-range indices, or
        every tet is degenerate.

    Notes
    -----
    A uniform grid buckets the tets' bounding boxes (cell edge about half the cube root of the mean
    box volume); a query tests the tets of its cell with the precomputed inverse of
    ``[p1 - p0, p2 - p0, p3 - p0]``, the barycentric formula of App. A, and keeps the candidate with
    the largest smallest coordinate. A point within the mesh always lies in a tet of its own cell,
    so the grid never misses it. Points in no tet (just outside the unit sphere, which the image's
    polyhedral boundary only inscribes, or in round-off gaps) go to the nearest point of the
    boundary faces (exact, through a k-d tree of the face centroids) or of their best cell
    candidate, whichever is closer; their barycentric coordinates are those of that nearest point,
    hence non-negative with sum 1.

    Examples
    --------
    >>> import numpy as np
    >>> U = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    >>> tet, bary = TetLocator(U, [[0, 1, 2, 3]]).locate([[0.1, 0.2, 0.3]])
    >>> tet.tolist(), np.allclose(bary, [[0.4, 0.1, 0.2, 0.3]])
    ([0], True)
    """

    def __init__(self, U, T, *, name: str = "mesh"):
        self.U = _check_points(U, "U", error=_mesh_error(name))
        self.T = _check_tets(T, self.U.shape[0], name)
        self.name = name
        p0 = self.U[self.T[:, 0]]
        e1, e2, e3 = (self.U[self.T[:, j]] - p0 for j in (1, 2, 3))
        rows = np.stack([np.cross(e2, e3), np.cross(e3, e1), np.cross(e1, e2)], axis=1)
        det = np.einsum("ij,ij->i", e1, rows[:, 0])
        corners = self.U[self.T]
        lo, hi = corners.min(axis=1), corners.max(axis=1)
        ok = np.abs(det) > _DEGENERATE * (hi - lo).max(axis=1) ** 3
        self.degenerate_count = int((~ok).sum())
        self.inverted_count = int((ok & (det < 0)).sum())
        if not ok.any():
            raise MeshValidationError(name, "degenerate_tets", f"all {len(det)} tets have zero volume in U")
        self._live = np.flatnonzero(ok)
        # rows of the inverse of [e1 e2 e3] and the offsets: lambda_1..3 = R p + c (App. A)
        R = rows[ok] / det[ok, None, None]
        c = -np.einsum("kij,kj->ki", R, p0[ok])
        self._coef = np.ascontiguousarray(np.concatenate([R, c[:, :, None]], axis=2).reshape(-1, 12).T)
        self._grid = _Grid(lo[ok], hi[ok])
        self._btet, self._bface = _boundary_faces(self.T)
        self._tree = None
        self.last_outside_count = 0
        self.last_outside_distance_max = 0.0

    def locate(self, P, *, tolerance: float = 1e-9, max_distance: float | None = None):
        """Containing tet and barycentric coordinates of each query point.

        Parameters
        ----------
        P : (m, 3) float array
            Query points.
        tolerance : float
            A point is in a tet when its barycentric coordinates are all ``>= -tolerance``; the
            small negative ones are then clamped to 0 and the row renormalised.
        max_distance : float, optional
            Refuse points farther than this from the mesh. Default: no limit.

        Returns
        -------
        tet : (m,) int64 array
            Row of ``T`` holding each point (the nearest tet for points outside the mesh); on a
            shared face or edge, any one of the tets around it.
        bary : (m, 4) float64 array
            Barycentric coordinates in that tet, non-negative, rows summing to 1.

        Raises
        ------
        MeshParamError
            ``P`` is malformed, an option is out of range, or some point lies farther than
            ``max_distance`` outside the mesh (the message gives their count and the largest
            distance).
        """
        P = _check_points(P, "P", error=MeshParamError, letter="m")
        tolerance = _check_nonnegative(tolerance, "tolerance")
        if max_distance is not None:
            max_distance = _check_nonnegative(max_distance, "max_distance")
        m = P.shape[0]
        tet = np.full(m, -1, dtype=np.int64)
        bary = np.zeros((m, 4))
        score = np.full(m, -np.inf)
        self._scan_cells(P, tet, bary, score)
        inside = score >= -tolerance
        b = np.maximum(bary[inside], 0.0)
        bary[inside] = b / b.sum(axis=1, keepdims=True)
        out = np.flatnonzero(~inside)
        dist = np.zeros(out.size)
        if out.size:
            tet[out], bary[out], dist = self._nearest(P[out], tet[out])
        self.last_outside_count = int(out.size)
        self.last_outside_distance_max = float(dist.max()) if out.size else 0.0
        if out.size:
            log.debug("%s: %d of %d points outside the mesh, at most %.3g away", self.name, out.size, m,
                      self.last_outside_distance_max)
        if max_distance is not None and self.last_outside_distance_max > max_distance:
            far = int((dist > max_distance).sum())
            raise MeshParamError(f"{self.name}: {far} of {m} query points lie farther than max_distance="
                                 f"{max_distance:g} outside the mesh (the farthest is "
                                 f"{self.last_outside_distance_max:.6g} away)")
        return tet, bary

    # ----------------------------------------------------------------------------------------------
    def _scan_cells(self, P, tet, bary, score):
        """Best candidate of each point's grid cell: the tet with the largest smallest coordinate."""
        g = self._grid
        cells = g.cell_of(P)
        order = np.argsort(cells, kind="stable")  # neighbours share candidates: the gathers hit the cache
        counts = g.start[cells[order] + 1] - g.start[cells[order]]
        for a, b in _chunks(counts, _PAIR_CHUNK):
            pts = order[a + np.flatnonzero(counts[a:b])]
            if pts.size == 0:
                continue
            cnt = g.start[cells[pts] + 1] - g.start[cells[pts]]
            pair_pt, pos = _expand(g.start[cells[pts]], cnt)
            cand = g.items[pos]
            lam = _barycentric(self._coef, cand, *(np.repeat(P[pts, d], cnt) for d in range(3)))
            low = np.minimum(np.minimum(lam[0], lam[1]), np.minimum(lam[2], lam[3]))
            first = np.cumsum(cnt) - cnt
            best = np.maximum.reduceat(low, first)
            hit = np.flatnonzero(low == best[pair_pt])
            keep = hit[np.r_[True, pair_pt[hit[1:]] != pair_pt[hit[:-1]]]]
            tet[pts] = self._live[cand[keep]]
            bary[pts] = np.column_stack([lam[j][keep] for j in range(4)])
            score[pts] = best

    def _nearest(self, Q, cand):
        """Nearest point of the mesh to points in no tet: on a boundary face or the cell's best tet."""
        tet, bary, dist = self._nearest_boundary(Q)
        has = np.flatnonzero(cand >= 0)
        if has.size:
            bt, dt = _closest_in_tets(Q[has], self.U[self.T[cand[has]]])
            closer = dt < dist[has]
            sel = has[closer]
            tet[sel], bary[sel], dist[sel] = cand[sel], bt[closer], dt[closer]
        return tet, bary, dist

    def _nearest_boundary(self, Q):
        """Exact nearest boundary face, from ever more nearest face centroids until a bound proves it."""
        from scipy.spatial import cKDTree

        if self._tree is None:
            tri = self.U[self.T[self._btet[:, None], _FACES[self._bface]]]
            centre = tri.mean(axis=1)
            radius = np.linalg.norm(tri - centre[:, None], axis=2).max()
            self._tree = (cKDTree(centre), np.ascontiguousarray(tri.transpose(1, 2, 0)), float(radius))
        tree, tri, radius = self._tree
        nb = tri.shape[2]
        m = Q.shape[0]
        face = np.zeros(m, dtype=np.int64)
        lam = np.zeros((m, 3))
        dist = np.full(m, np.inf)
        todo = np.arange(m)
        k = min(8, nb)
        while todo.size:
            step = max(1, _PAIR_CHUNK // k)
            done = []
            for s in range(0, todo.size, step):
                rows = todo[s:s + step]
                dc, fi = tree.query(Q[rows], k=k)
                dc, fi = dc.reshape(rows.size, k), fi.reshape(rows.size, k)
                flat = fi.ravel()
                b3, d = _closest_on_triangles(np.repeat(Q[rows], k, axis=0).T, *(tri[c][:, flat] for c in range(3)))
                d = d.reshape(rows.size, k)
                j = d.argmin(axis=1)
                r = np.arange(rows.size)
                face[rows], dist[rows] = fi[r, j], d[r, j]
                lam[rows] = b3.reshape(3, rows.size, k)[:, r, j].T
                # a face whose centroid is farther than d + radius cannot be closer than d
                done.append((k >= nb) | (dc[:, -1] > dist[rows] + radius))
            todo = todo[~np.concatenate(done)]
            k = min(4 * k, nb)
        bary = np.zeros((m, 4))
        np.put_along_axis(bary, _FACES[self._bface[face]], lam, axis=1)
        return self._btet[face], bary, dist


def inverse_map(V, T, U, P, *, tolerance: float = 1e-9, max_distance: float | None = None,
                name: str = "mesh"):
    """Map points of the ball back into the solid through the inverse of the ball map (Sec. 7).

    Parameters
    ----------
    V : (n, 3) float array
        The solid's vertices.
    T : (k, 4) int array
        Its tets, positively oriented in ``U``.
    U : (n, 3) float array
        The ball map ``f(V)``, same rows as ``V`` (e.g. from
        :func:`meshparam.maps.ball.ball_volume_preserving_map`).
    P : (m, 3) float array
        Points of the ball.
    tolerance, max_distance
        As in :meth:`TetLocator.locate`.
    name : str
        Name of the mesh in error messages.

    Returns
    -------
    X : (m, 3) float64 array
        ``f^{-1}(P)``: ``sum_j bary_j V[T[tet, j]]``. Points outside the image go through its
        nearest point.

    Raises
    ------
    MeshValidationError
        ``V``, ``T`` or ``U`` is malformed (the message names the argument and its shape).
    MeshParamError
        ``P`` is malformed or a point lies farther than ``max_distance`` outside the image.

    Notes
    -----
    The inverse is the piecewise-linear map of App. A, ``f^{-1}|_{f(tau)}(u) = sum_s
    lambda_s(u) v_s``, exact at the vertices: ``inverse_map(V, T, U, U) == V`` up to rounding. One
    call builds a :class:`TetLocator`; keep one for repeated queries on the same map.

    Examples
    --------
    >>> import numpy as np
    >>> V = np.array([[0.0, 0, 0], [2, 0, 0], [0, 2, 0], [0, 0, 2]])
    >>> X = inverse_map(V, [[0, 1, 2, 3]], V / 2, [[0.25, 0.25, 0.25]])
    >>> np.allclose(X, [[0.5, 0.5, 0.5]])
    True
    """
    check_options("inverse_map", locals())
    V = _check_points(V, "V", error=_mesh_error(name))
    U = _check_points(U, "U", rows=V.shape[0], error=_mesh_error(name))
    locator = TetLocator(U, T, name=name)
    tet, bary = locator.locate(P, tolerance=tolerance, max_distance=max_distance)
    return np.einsum("mj,mjd->md", bary, V[locator.T[tet]])


def inverse_map_mesh(V, T, U, B, *, tolerance: float = 1e-9, max_distance: float | None = None,
                     name: str = "mesh"):
    """Pull a mesh built in the ball back into the solid: its vertices through ``f^{-1}`` (Sec. 7).

    Parameters
    ----------
    V, T, U
        The solid and its ball map, as in :func:`inverse_map`.
    B : (p, 3) float array
        Vertices of a mesh of the ball, e.g. from :func:`meshparam.apps.ballmesh.uniform_ball_mesh`.
    tolerance, max_distance, name
        As in :func:`inverse_map`.

    Returns
    -------
    X : (p, 3) float64 array
        The vertices in the solid, same rows as ``B``: the connectivity of the ball mesh is kept
        unchanged and describes the pulled-back mesh.

    Raises
    ------
    MeshValidationError, MeshParamError
        As in :func:`inverse_map`.

    Notes
    -----
    Sec. 7.1 slices the uniform ball mesh with the planes x = 0, y = 0, z = 0 and maps the eight
    parts back: as ``f`` preserves volume, each part of the solid has about 1/8 of its volume. Only
    the vertices move, so a pulled-back tet may fold where a ball tet spans several image tets.

    Examples
    --------
    >>> import numpy as np
    >>> from meshparam.apps.ballmesh import uniform_ball_mesh
    >>> B, TB = uniform_ball_mesh(2)
    >>> np.allclose(inverse_map_mesh(B, TB, B, B), B)
    True
    """
    check_options("inverse_map_mesh", locals())
    return inverse_map(V, T, U, B, tolerance=tolerance, max_distance=max_distance, name=name)


# --------------------------------------------------------------------------------------------------
class _Grid:
    """Uniform grid over axis-aligned boxes ``[lo, hi]``: per cell, the boxes meeting it (CSR)."""

    def __init__(self, lo, hi):
        k = lo.shape[0]
        self.origin = lo.min(axis=0)
        extent = hi.max(axis=0) - self.origin
        span = max(float(extent.max()), 1e-300)
        mean_volume = float(np.prod(hi - lo, axis=1).mean())
        h = _CELL_SCALE * mean_volume ** (1.0 / 3.0) if mean_volume > 0 else span / max(k, 1) ** (1.0 / 3.0)
        h = max(h, span * 1e-6)
        while True:
            dims = np.maximum(np.ceil(extent / h), 1).astype(np.int64)
            ilo, ihi = self._index(lo, h, dims), self._index(hi, h, dims)
            counts = np.prod(ihi - ilo + 1, axis=1)
            if counts.sum() <= _ENTRIES_PER_TET * k + 4096 and dims.prod() <= _CELLS_PER_TET * k + 4096:
                break
            h *= 1.25
        self.h, self.dims = h, dims
        item, local = _expand(np.zeros(k, dtype=np.int64), counts)
        size = (ihi - ilo + 1)[item]
        ix = ilo[item, 0] + local // (size[:, 1] * size[:, 2])
        iy = ilo[item, 1] + (local // size[:, 2]) % size[:, 1]
        iz = ilo[item, 2] + local % size[:, 2]
        cell = (ix * dims[1] + iy) * dims[2] + iz
        order = np.argsort(cell, kind="stable")
        self.items = item[order]
        self.start = np.zeros(int(dims.prod()) + 1, dtype=np.int64)
        np.cumsum(np.bincount(cell, minlength=int(dims.prod())), out=self.start[1:])

    def _index(self, X, h, dims):
        return np.clip(np.floor((X - self.origin) / h), 0, dims - 1).astype(np.int64)

    def cell_of(self, P):
        i = self._index(P, self.h, self.dims)
        return (i[:, 0] * self.dims[1] + i[:, 1]) * self.dims[2] + i[:, 2]


def _expand(start, count):
    """For runs ``start[i] .. start[i] + count[i] - 1``: the run of each element and its position."""
    run = np.repeat(np.arange(count.size), count)
    offset = np.arange(run.size) - np.repeat(np.cumsum(count) - count, count)
    return run, start[run] + offset


def _chunks(counts, size):
    """Consecutive ranges ``[a, b)`` of points whose counts sum to about ``size`` (at least one point)."""
    total = np.cumsum(counts)
    a = 0
    while a < counts.size:
        base = total[a - 1] if a else 0
        b = max(int(np.searchsorted(total, base + size, side="right")), a + 1)
        yield a, b
        a = b


def _barycentric(coef, cand, x, y, z):
    """Barycentric coordinates (4 arrays) of the points ``(x, y, z)`` in the tets ``cand``.

    ``coef`` (12, k) holds, per coordinate ``i = 1, 2, 3``, the row of the inverse frame and the
    offset: one contiguous array per coefficient keeps the gathers cheap.
    """
    lam = [None] * 4
    for i in range(3):
        c = coef[4 * i:4 * i + 4]
        lam[i + 1] = c[0][cand] * x + c[1][cand] * y + c[2][cand] * z + c[3][cand]
    lam[0] = 1.0 - lam[1] - lam[2] - lam[3]
    return lam


def _closest_on_triangles(q, a, b, c):
    """Nearest point of the triangles ``abc`` to the points ``q``, all (3, r): barycentrics (3, r), distance.

    The foot of the perpendicular on the plane when it falls inside the triangle, else the nearest
    of the three edges' nearest points; a flat triangle has only its edges.
    """
    e0, e1, w = b - a, c - a, q - a
    a00, a01, a11 = _dot(e0, e0), _dot(e0, e1), _dot(e1, e1)
    b0, b1 = _dot(e0, w), _dot(e1, w)
    det = a00 * a11 - a01 * a01
    flat = ~(det > 1e-12 * a00 * a11)
    safe = np.where(flat, 1.0, det)
    s, t = (a11 * b0 - a01 * b1) / safe, (a00 * b1 - a01 * b0) / safe
    foot = ~flat & (s >= 0) & (t >= 0) & (s + t <= 1)
    e2, w2 = c - b, q - b
    a22, b2 = _dot(e2, e2), _dot(e2, w2)
    u = [np.clip(np.divide(bb, aa, out=np.zeros_like(bb), where=aa > 0), 0.0, 1.0)
         for aa, bb in ((a00, b0), (a11, b1), (a22, b2))]
    d2 = np.stack([np.where(foot, _dot(*(w - s * e0 - t * e1,) * 2), np.inf),
                   _dot(*(w - u[0] * e0,) * 2), _dot(*(w - u[1] * e1,) * 2), _dot(*(w2 - u[2] * e2,) * 2)])
    j = d2.argmin(axis=0)
    zero = np.zeros_like(s)
    lam1 = np.choose(j, [s, u[0], zero, 1.0 - u[2]])
    lam2 = np.choose(j, [t, zero, u[1], u[2]])
    lam = np.stack([1.0 - lam1 - lam2, lam1, lam2])
    lam[0] = np.where(j == 3, 0.0, lam[0])  # exactly 0 on the edge bc
    return np.maximum(lam, 0.0), np.sqrt(np.take_along_axis(d2, j[None], axis=0)[0])


def _closest_in_tets(Q, corners):
    """Nearest point of each tet (corners (r, 4, 3)) to ``Q`` outside it: barycentrics (r, 4), distance."""
    r = Q.shape[0]
    q, x = np.ascontiguousarray(Q.T), np.ascontiguousarray(corners.transpose(1, 2, 0))
    bary = np.zeros((r, 4))
    dist = np.full(r, np.inf)
    for f in _FACES:
        b3, d = _closest_on_triangles(q, x[f[0]], x[f[1]], x[f[2]])
        better = d < dist
        dist[better] = d[better]
        bary[better] = 0.0
        bary[np.ix_(better, f)] = b3[:, better].T
    return bary, dist


def _boundary_faces(T):
    """Tet and local face (opposite corner) of every face that belongs to exactly one tet."""
    S = np.sort(T[:, _FACES], axis=2).reshape(-1, 3)
    order = np.lexsort((S[:, 2], S[:, 1], S[:, 0]))
    Ss = S[order]
    new = np.r_[True, (Ss[1:] != Ss[:-1]).any(axis=1), True]
    single = order[new[:-1] & new[1:]]
    single.sort()
    return single // 4, single % 4


def _dot(a, b):
    """Column-wise dot products of (3, r) arrays."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _mesh_error(name):
    return lambda detail: MeshValidationError(name, "bad_input", detail)


def _check_points(X, what, *, rows=None, error, letter="n"):
    try:
        X = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise error(f"{what} must be an array of floats: {exc}") from None
    if X.ndim != 2 or X.shape[1] != 3 or (rows is not None and X.shape[0] != rows):
        expected = f"({letter}, 3)" if rows is None else f"({rows}, 3)"
        raise error(f"{what} must have shape {expected}, got {X.shape}")
    finite = np.isfinite(X).all(axis=1)
    if not finite.all():
        raise error(f"{what} has {int((~finite).sum())} rows with non-finite coordinates "
                    f"(first: row {int(np.flatnonzero(~finite)[0])})")
    return X


def _check_tets(T, n, name):
    T = np.asarray(T)
    if T.ndim != 2 or T.shape[1] != 4 or T.shape[0] == 0:
        raise MeshValidationError(name, "bad_input", f"T must have shape (k, 4) with k >= 1, got {T.shape}")
    if not np.issubdtype(T.dtype, np.integer):
        raise MeshValidationError(name, "bad_input", f"T must hold integers, got {T.dtype}")
    if T.min() < 0 or T.max() >= n:
        raise MeshValidationError(name, "bad_input", f"T has vertex indices in [{T.min()}, {T.max()}], "
                                  f"outside [0, {n - 1}] for U with {n} rows")
    return T.astype(np.int64)


def _check_nonnegative(value, what):
    try:
        value = float(value)
    except (TypeError, ValueError):
        raise MeshParamError(f"{what} must be a number, got {value!r}") from None
    if not (np.isfinite(value) and value >= 0):
        raise MeshParamError(f"{what} must be finite and >= 0, got {value!r}")
    return value

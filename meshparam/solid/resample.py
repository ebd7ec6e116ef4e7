"""Fields of a solid on a regular grid of the unit ball through its ball map, and back.

A bijective ball map ``U`` of a tet mesh ``(V, T)`` is affine on each tet, so its inverse is too: a point
``p`` of the ball lies in one image tet at barycentric coordinates ``b``, and the solid's point there is
``b . V[T[t]]``. A field on the solid (per vertex, per tet, or a voxel image in the solid's space) thus
becomes a field on an ``N^3`` grid of ``[-1, 1]^3`` (NaN outside the ball), the form a volumetric network
takes (the paper's group maps brain MRI onto a ball); read at the map's vertices, the grid gives the field
back on the solid, and the difference measures what the grid kept.
"""
from __future__ import annotations

import numpy as np

from ..errors import MeshParamError

__all__ = ["BallLocator", "ball_grid_points", "field_on_grid", "grid_to_solid", "MAX_GRID", "solid_on_ball_grid"]

#: Largest grid side (512^3 = 134M samples).
MAX_GRID = 512
#: Points located at once with 8 candidates (fewer with more).
CHUNK = 16384


class BallLocator:
    """Point location in the image tets of a ball map (nearest tet centroids, then barycentric tests).

    ``locate(P)`` returns ``(tet, bary)``: ``tet = -1`` for a point in no image tet (outside the ball,
    or in the thin shell between the unit sphere and the inscribed boundary polyhedron).
    """

    def __init__(self, U, T, *, candidates: int = 8):
        from scipy.spatial import cKDTree

        self.U = np.asarray(U, dtype=np.float64)
        self.T = np.asarray(T, dtype=np.int64)
        self.tree = cKDTree(self.U[self.T].mean(axis=1), balanced_tree=False, compact_nodes=False)
        self.k = min(candidates, len(self.T))
        # the affine inverse of each image tet: b[1:] = M^-1 (p - u0)
        E = self.U[self.T[:, 1:]] - self.U[self.T[:, :1]]  # (k, 3, 3) rows are edges
        det = np.linalg.det(E)
        if (np.abs(det) <= 1e-300).any():
            raise MeshParamError(f"{int((np.abs(det) <= 1e-300).sum())} image tets are flat: not a bijective ball map")
        self.Minv = np.linalg.inv(np.transpose(E, (0, 2, 1)))

    def locate(self, P, *, tolerance: float = 1e-9):
        P = np.asarray(P, dtype=np.float64)
        tet, bary = self._locate(P, self.k, tolerance)
        missed = np.flatnonzero(tet < 0)
        if missed.size and self.k < len(self.T):  # the nearest centroids missed: a wider look once
            t2, b2 = self._locate(P[missed], min(len(self.T), 8 * self.k), tolerance)
            tet[missed], bary[missed] = t2, b2
        return tet, bary

    def _locate(self, P, k: int, tolerance: float):
        tet = np.full(len(P), -1, dtype=np.int64)
        bary = np.zeros((len(P), 4))
        chunk = max(1024, CHUNK * 8 // k)
        for start in range(0, len(P), chunk):
            part = slice(start, start + chunk)
            Q = P[part]
            _, idx = self.tree.query(Q, k=k, workers=-1)
            idx = idx.reshape(len(Q), -1)
            rel = Q[:, None, :] - self.U[self.T[idx, 0]]
            c = np.einsum("qkij,qkj->qki", self.Minv[idx], rel)
            b = np.concatenate([1.0 - c.sum(axis=2, keepdims=True), c], axis=2)
            worst = b.min(axis=2)
            best = worst.argmax(axis=1)
            ok = worst[np.arange(len(Q)), best] >= -tolerance
            tet[part][ok] = idx[ok, best[ok]]  # (basic slices are views)
            bary[part][ok] = b[ok, best[ok]]
        return tet, bary


def ball_grid_points(n: int) -> np.ndarray:
    """The ``n^3`` cell centres of ``[-1, 1]^3``, C order (x slowest), shape (n^3, 3)."""
    if not 2 <= int(n) <= MAX_GRID:
        raise MeshParamError(f"grid {n}: expected an integer in [2, {MAX_GRID}]")
    axis = (np.arange(n) + 0.5) * (2.0 / n) - 1.0
    X, Y, Z = np.meshgrid(axis, axis, axis, indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])


def field_on_grid(V, T, U, field, n: int, *, kind: str = "vertex", affine=None):
    """The solid's ``field`` on the ``n^3`` grid of the ball through the inverse ball map.

    Parameters
    ----------
    V, T, U : arrays
        The solid and its bijective ball map.
    field : array
        ``kind="vertex"``: one value (or row) per vertex, interpolated by the barycentric coordinates;
        ``"tet"``: one per tet, constant on each; ``"image"``: a 3-D voxel image in the solid's space,
        read trilinearly at the solid's point, ``affine`` (4 x 4) taking voxel indices to coordinates.
    n : int

    Returns
    -------
    grid : (n, n, n[, c]) float array
        NaN where no image tet holds the cell centre.
    inside : float
        The share of the cells inside the ball that an image tet holds.
    """
    V = np.asarray(V, dtype=np.float64)
    T = np.asarray(T, dtype=np.int64)
    field = np.asarray(field, dtype=np.float64)
    P = ball_grid_points(n)
    loc = BallLocator(U, T)
    in_ball = (P ** 2).sum(axis=1) <= 1.0
    tet = np.full(len(P), -1, dtype=np.int64)
    bary = np.zeros((len(P), 4))
    tet[in_ball], bary[in_ball] = loc.locate(P[in_ball])
    held = tet >= 0
    tail = field.shape[1:] if kind != "image" else ()
    values = np.full((len(P),) + tail, np.nan)
    if kind == "vertex":
        if len(field) != len(V):
            raise MeshParamError(f"a per-vertex field needs {len(V)} values, got {len(field)}")
        values[held] = np.einsum("qi,qi...->q...", bary[held], field[T[tet[held]]])
    elif kind == "tet":
        if len(field) != len(T):
            raise MeshParamError(f"a per-tet field needs {len(T)} values, got {len(field)}")
        values[held] = field[tet[held]]
    elif kind == "image":
        from scipy.ndimage import map_coordinates

        if field.ndim != 3 or affine is None:
            raise MeshParamError("an image field is a 3-D array with a 4 x 4 affine (voxel indices -> coordinates)")
        X = np.einsum("qi,qij->qj", bary[held], V[T[tet[held]]])
        ijk = (np.linalg.inv(np.asarray(affine, dtype=np.float64)) @ np.column_stack([X, np.ones(len(X))]).T)[:3]
        values[held] = map_coordinates(field, ijk, order=1, mode="nearest")
    else:
        raise MeshParamError(f"kind must be 'vertex', 'tet' or 'image', got {kind!r}")
    share = float(held.sum() / max(in_ball.sum(), 1))
    return values.reshape((n, n, n) + tail), share


def grid_to_solid(grid, U):
    """A grid field of :func:`field_on_grid` read back at the ball map's vertices ``U`` (trilinear;
    the cells next to the sphere are filled from their nearest held neighbour first)."""
    from scipy.interpolate import RegularGridInterpolator
    from scipy.ndimage import distance_transform_edt

    grid = np.asarray(grid, dtype=np.float64)
    n = grid.shape[0]
    axis = (np.arange(n) + 0.5) * (2.0 / n) - 1.0
    flat = grid.reshape(n, n, n, -1)
    missing = np.isnan(flat[..., 0])
    if missing.all():
        raise MeshParamError("the grid holds no value")
    _, nearest = distance_transform_edt(missing, return_indices=True)
    filled = flat[tuple(nearest)]
    interp = RegularGridInterpolator((axis, axis, axis), filled, bounds_error=False, fill_value=None)
    out = interp(np.clip(np.asarray(U, dtype=np.float64), axis[0], axis[-1]))
    return out.reshape((len(U),) + grid.shape[3:])


def solid_on_ball_grid(V, T, U, n: int, *, field: str = "position"):
    """The solid's coordinates (``field="position"``) or its tets' stretch factors (4.16)
    (``"stretch_factor"``) on the ``n^3`` grid of the ball through the inverse ball map, and the round trip.

    Returns
    -------
    grid : (n, n, n, 3) or (n, n, n) float array
        NaN where no image tet holds the cell centre (outside the ball, in the shell between the sphere and
        the inscribed boundary).
    inside : float
        The share of the cells inside the ball that an image tet holds.
    round_trip_error : float
        ``position``: the RMS distance between the solid's vertices and the grid read back at their ball
        positions, over the solid's bounding-box diagonal; ``stretch_factor``: the RMS log ratio of the
        stretch factors read back at the image tets' centroids to the tets' own.
    """
    V = np.asarray(V, dtype=np.float64)
    U = np.asarray(U, dtype=np.float64)
    T = np.asarray(T, dtype=np.int64)
    if field == "position":
        grid, inside = field_on_grid(V, T, U, V, n, kind="vertex")
        back = grid_to_solid(grid, U)
        diagonal = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
        error = float(np.sqrt(((back - V) ** 2).sum(axis=1).mean()) / diagonal)
    elif field == "stretch_factor":
        from ..backends import get_backend

        sigma = get_backend("numpy").tet_stretch_factors(V, T, U)
        grid, inside = field_on_grid(V, T, U, sigma, n, kind="tet")
        back = grid_to_solid(grid, U[T].mean(axis=1))
        with np.errstate(divide="ignore", invalid="ignore"):
            error = float(np.sqrt(np.mean(np.log(back / sigma) ** 2)))
    else:
        raise MeshParamError(f"field must be 'position' or 'stretch_factor', got {field!r}")
    return grid, inside, error

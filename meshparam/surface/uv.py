"""Texture coordinates from a sphere map: per-wedge UVs of the original mesh, cut along a seam.

A sphere map ``U`` (one point of the unit sphere per vertex) becomes texture coordinates through a
projection of the sphere onto the unit square:

- ``"equirectangular"``: ``s = lon / 2 pi + 1/2``, ``t = lat / pi + 1/2`` with ``lon = atan2(y, x)`` and
  ``lat = asin(z)`` (a spherical panorama or an Earth texture). The seam is the half-meridian
  ``y = 0, x < 0``; the poles are ``z = +-1``.
- ``"octahedral"``: the sphere onto the octahedron ``|x| + |y| + |z| = 1``, its upper half onto the
  square's inner diamond and its lower half folded onto the four corner triangles (the octahedral
  environment-map layout); no pole, and UV areas within 0.6-4.4 times their share of the sphere (an
  icosphere of 20K faces; equirectangular: 0.64-6.5 away from the poles, unbounded at them). The seams
  are the lower half-meridians ``x = 0`` and ``y = 0``.

Each face takes the coordinates of its corners in one chart: a face that crosses a seam gets, for its
corners on the far side, the continuation of its own chart beyond the square's edge (``s`` past 1 for
equirectangular; the reflection through the edge's midpoint for octahedral), so with a repeating
(or, for octahedral, a mirrored-repeat) texture no face is stretched across the image. The seam cuts
wedges, not vertices: vertex rows and faces stay the input's.
"""
from __future__ import annotations

import numpy as np

__all__ = ["sphere_uv", "PROJECTIONS", "uv_signed_areas"]

PROJECTIONS = ("equirectangular", "octahedral")
#: A vertex within this of ``|z| = 1`` is at a pole (equirectangular: its longitude is undefined).
POLE_TOLERANCE = 1e-12


def _equirectangular(U: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lon = np.arctan2(U[:, 1], U[:, 0])
    lat = np.arcsin(np.clip(U[:, 2], -1.0, 1.0))
    s = (lon / (2.0 * np.pi) + 0.5)[F]  # (m, 3)
    t = (lat / np.pi + 0.5)[F]
    at_pole = (np.abs(U[:, 2]) > 1.0 - POLE_TOLERANCE)[F]  # its longitude is undefined
    # a face spanning more than half the longitudes crosses the seam: its western corners go past s = 1
    other = np.where(at_pole, np.nan, s)
    span = np.nanmax(np.where(at_pole.all(axis=1, keepdims=True), 0.0, other), axis=1) - \
        np.nanmin(np.where(at_pole.all(axis=1, keepdims=True), 0.0, other), axis=1)
    seam = span > 0.5
    s[seam] = np.where(s[seam] < 0.5, s[seam] + 1.0, s[seam])
    # a corner at a pole takes the mean longitude of the face's other corners (its triangle then spans
    # the pole's row of the image instead of collapsing)
    pole_corner = at_pole & ~at_pole.all(axis=1, keepdims=True)
    if pole_corner.any():
        mean = np.nanmean(np.where(at_pole, np.nan, s), axis=1, keepdims=True)
        s = np.where(pole_corner, mean, s)
    # a face around a pole (the pole inside it) spans every longitude: no chart holds it
    P = U[F]
    for z in (1.0, -1.0):
        d = [np.linalg.det(np.stack([P[:, a], P[:, b], np.broadcast_to([0.0, 0.0, z], (len(F), 3))], axis=1))
             for a, b in ((0, 1), (1, 2), (2, 0))]
        around = (d[0] > 0) & (d[1] > 0) & (d[2] > 0)
        seam |= around
    return np.stack([s, t], axis=2), seam


def _octahedral(U: np.ndarray, F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    P = U / np.abs(U).sum(axis=1, keepdims=True)
    px, py, pz = P[F, 0], P[F, 1], P[F, 2]  # (m, 3)
    # the face's chart: the signs of its centroid
    c = P[F].mean(axis=1)
    sx = np.where(c[:, 0] >= 0.0, 1.0, -1.0)[:, None]
    sy = np.where(c[:, 1] >= 0.0, 1.0, -1.0)[:, None]
    ax, ay = np.abs(px), np.abs(py)
    lower = pz < 0.0
    # a lower corner in the face's octant: (sx (1 - |y|), sy (1 - |x|)); across x = 0 or y = 0 the same
    # chart continued past the square's edge (the reflection through the edge's midpoint)
    cross_x = lower & (np.where(px >= 0.0, 1.0, -1.0) != sx)
    cross_y = lower & (np.where(py >= 0.0, 1.0, -1.0) != sy)
    u = np.where(lower, sx * np.where(cross_y, 1.0 + ay, 1.0 - ay), px)
    v = np.where(lower, sy * np.where(cross_x, 1.0 + ax, 1.0 - ax), py)
    seam = (cross_x | cross_y).any(axis=1)
    return np.stack([0.5 * (u + 1.0), 0.5 * (v + 1.0)], axis=2), seam


def sphere_uv(U, F, projection: str = "equirectangular") -> tuple[np.ndarray, np.ndarray]:
    """Per-wedge texture coordinates of the faces ``F`` from the sphere map ``U``.

    Parameters
    ----------
    U : (n, 3) float array
        The sphere map (unit vectors), e.g. :func:`meshparam.spherical_conformal_map`'s.
    F : (m, 3) int array
    projection : {"equirectangular", "octahedral"}
        See the module docstring.

    Returns
    -------
    UV : (m, 3, 2) float array
        ``UV[f, k]`` is the texture coordinate of corner ``k`` of face ``f``; inside ``[0, 1]^2`` except
        the far corners of faces across a seam (up to ``s < 1.5`` for equirectangular, within the
        neighbouring mirrored square for octahedral).
    seam : (m,) bool array
        The faces across a seam (equirectangular: also a face with a pole inside it, whose UV triangle
        cannot be right in any chart).
    """
    if projection not in PROJECTIONS:
        raise ValueError(f"projection must be one of {', '.join(PROJECTIONS)}, got {projection!r}")
    U = np.asarray(U, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    U = U / np.linalg.norm(U, axis=1, keepdims=True)
    return _equirectangular(U, F) if projection == "equirectangular" else _octahedral(U, F)


def uv_signed_areas(UV: np.ndarray) -> np.ndarray:
    """Signed area of each face's UV triangle, (m,); positive for counter-clockwise corners."""
    e1 = UV[:, 1] - UV[:, 0]
    e2 = UV[:, 2] - UV[:, 0]
    return 0.5 * (e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])

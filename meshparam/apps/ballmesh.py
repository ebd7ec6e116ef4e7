"""A tet mesh of the unit ball built from concentric spherical shells (Sec. 7).

The paper samples the ball "by the spherical coordinate system" and maps that uniform mesh back to
the solid with the inverse map; :func:`uniform_ball_mesh` builds such a mesh, and
:func:`meshparam.apps.inverse.inverse_map_mesh` carries it back.
"""
from __future__ import annotations

import numpy as np

from ..errors import MeshParamError
from ..solid.laplacian import tet_volumes

__all__ = ["uniform_ball_mesh"]

#: Shell ``k`` holds ``_SHELL_DENSITY * k^2`` points: one per ``(1 / resolution)^2`` of its area
#: ``4 pi (k / resolution)^2``, as far apart as the shells.
_SHELL_DENSITY = 4.0 * np.pi


def uniform_ball_mesh(resolution: int = 8):
    """Tet mesh of the unit ball from concentric spherical shells, as built in Sec. 7 of the paper.

    Parameters
    ----------
    resolution : int
        Number of shells: radii ``k / resolution``, ``k = 1 .. resolution``, plus the centre.

    Returns
    -------
    B : (p, 3) float64 array
        Vertices: the centre, then the shells from the inside out, the last exactly on the unit
        sphere (to rounding).
    TB : (q, 4) int64 array
        Delaunay tets of ``B``, positively oriented (``det[p1 - p0, p2 - p0, p3 - p0] > 0``), every
        one of positive volume; their union is the convex hull of ``B``.

    Raises
    ------
    MeshParamError
        ``resolution`` is not a positive integer.

    Notes
    -----
    Shell ``k`` holds about ``4 pi k^2`` Fibonacci-sphere points (one per ``(1 / resolution)^2`` of
    its area), so the density is roughly uniform and the spacing on a shell matches the radial step;
    each shell is turned about the z axis by its own angle so that no points align radially. The
    paper triangulates with MATLAB's ``delaunayTriangulation``, here :class:`scipy.spatial.Delaunay`;
    the ball is convex, so the Delaunay tets cover it, up to the polyhedron inscribed in the
    sphere. Flat tets Qhull may leave on the hull are dropped (they hold no volume).

    Examples
    --------
    >>> B, TB = uniform_ball_mesh(4)
    >>> B.shape[1], TB.shape[1]
    (3, 4)
    """
    from scipy.spatial import Delaunay

    if isinstance(resolution, bool) or not isinstance(resolution, (int, np.integer)) or resolution < 1:
        raise MeshParamError(f"resolution must be a positive integer, got {resolution!r}")
    shells = [np.zeros((1, 3))]
    for k in range(1, int(resolution) + 1):
        count = max(4, int(round(_SHELL_DENSITY * k * k)))
        shells.append(_fibonacci_sphere(count, twist=float(k)) * (k / resolution))
    B = np.concatenate(shells)
    TB = Delaunay(B).simplices.astype(np.int64)
    vol = tet_volumes(B, TB)
    TB[vol < 0] = TB[vol < 0][:, [0, 2, 1, 3]]
    vol = np.abs(vol)
    TB = TB[vol > 1e-12 * vol.mean()]
    used = np.unique(TB)
    if used.size < B.shape[0]:  # Qhull may leave a point it found coplanar with the hull unused
        remap = np.full(B.shape[0], -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        B, TB = B[used], remap[TB]
    return B, np.ascontiguousarray(TB)


def _fibonacci_sphere(count, *, twist):
    """``count`` points spread evenly on the unit sphere (golden-angle spiral), turned by ``twist``."""
    i = np.arange(count) + 0.5
    z = 1.0 - 2.0 * i / count
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i + twist
    rho = np.sqrt(1.0 - z * z)
    X = np.column_stack([rho * np.cos(phi), rho * np.sin(phi), z])
    return X / np.linalg.norm(X, axis=1, keepdims=True)

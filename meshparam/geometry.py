"""Elementary per-face geometry: areas, normals, corner angles, normalisation.

The products are written coordinate by coordinate on gathered columns: on 100K faces this is
3-4x faster than ``np.cross`` on (m, 3) rows (docs/decisions.md D14).
"""
from __future__ import annotations

import numpy as np


def element_columns(X: np.ndarray, ET: np.ndarray):
    """Corner coordinates of elements as lists of (m,) arrays, ``[[x0, y0, z0], [x1, y1, z1], ...]``.

    ``ET`` is the (c, m) transposed element array (a contiguous copy of ``E.T`` gathers fastest). Each
    coordinate is gathered from its own 1-D column view (faster than 2-D indexing; docs/decisions.md D14).
    """
    cols = [X[:, a] for a in range(3)]
    return [[col[ET[k]] for col in cols] for k in range(ET.shape[0])]


def corner_edges(p):
    """The edge vectors from corner 0 to each other corner, as column triples, of :func:`element_columns` ``p``."""
    return [[p[c][a] - p[0][a] for a in range(3)] for c in range(1, len(p))]


def cross_columns(a, b):
    """``a x b`` of two triples of (m,) arrays."""
    return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]


def dot_columns(a, b):
    """``a . b`` of two triples of (m,) arrays."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def longest_edge_squared(V: np.ndarray, E: np.ndarray) -> np.ndarray:
    """Squared length of the longest edge of each element (triangles or tets), shape (m,)."""
    p = element_columns(V, E.T)
    out = np.zeros(len(E))
    for a in range(E.shape[1]):
        for b in range(a + 1, E.shape[1]):
            np.maximum(out, sum((p[b][i] - p[a][i]) ** 2 for i in range(3)), out=out)
    return out


def _corner_columns(V: np.ndarray, F: np.ndarray):
    return element_columns(V, F.T)


def _edge_cross(V: np.ndarray, F: np.ndarray):
    """``(v1 - v0) x (v2 - v0)`` per face as three (m,) arrays."""
    p0, p1, p2 = _corner_columns(V, F)
    a = (p1[0] - p0[0], p1[1] - p0[1], p1[2] - p0[2])
    b = (p2[0] - p0[0], p2[1] - p0[1], p2[2] - p0[2])
    return cross_columns(a, b)


def face_normals_unnormalized(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Cross product (v1 - v0) x (v2 - v0) per face, shape (m, 3); its norm is twice the area."""
    return np.column_stack(_edge_cross(V, F))


def face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area of each triangle, shape (m,)."""
    cx, cy, cz = _edge_cross(V, F)
    return 0.5 * np.sqrt(cx * cx + cy * cy + cz * cz)


def triple_products(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """``v0 . (v1 x v2)`` per face, shape (m,): six times the signed volume of the cone to the origin."""
    p0, p1, p2 = _corner_columns(V, F)
    return dot_columns(p0, cross_columns(p1, p2))


def corner_angles(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Interior angle (radians) at each corner, shape (m, 3); column k is the angle at F[:, k]."""
    p = _corner_columns(V, F)
    cx, cy, cz = _edge_cross(V, F)
    twice_area = np.sqrt(cx * cx + cy * cy + cz * cz)  # |a x b| is the same at every corner
    out = np.empty(F.shape, dtype=float)
    for k in range(3):
        o, q, r = p[k], p[(k + 1) % 3], p[(k + 2) % 3]
        dot = sum((q[i] - o[i]) * (r[i] - o[i]) for i in range(3))
        out[:, k] = np.arctan2(twice_area, dot)
    return out


def signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    """Signed volume enclosed by a closed triangle mesh (positive when faces point outward).

    The products are taken about one of the mesh's own vertices (the volume of a closed surface does not
    depend on the apex): about the origin, at coordinates ~1e3 and an extent ~1e-6, the plain sum of
    ``v0 . (v1 x v2)`` cancels to the wrong sign (DESIGN.md section 6).
    """
    if not F.size:
        return 0.0
    return float(triple_products(V - V[F[0, 0]], F).sum() / 6.0)


def normalize_surface(V: np.ndarray, F: np.ndarray, *, total_area: float = 4.0 * np.pi):
    """Centre a surface at its area-weighted centroid and scale it to ``total_area``.

    Returns the normalised copy, the centre and the scale factor, so that
    ``V_normalized = (V - centre) * scale``. This removes the units of the boundary
    values (4.6) of Alg. 4.1 (DESIGN.md section 6, trap "Scale").
    """
    A = face_areas(V, F)
    w = np.bincount(F.ravel(), weights=np.repeat(A / 3.0, 3), minlength=V.shape[0])
    cent = (w @ V) / A.sum()
    scale = np.sqrt(total_area / A.sum())
    return (V - cent) * scale, cent, scale

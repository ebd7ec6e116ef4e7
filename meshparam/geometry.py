"""Elementary per-face geometry: areas, normals, corner angles, normalisation."""
from __future__ import annotations

import numpy as np


def face_normals_unnormalized(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Cross product (v1 - v0) x (v2 - v0) per face, shape (m, 3); its norm is twice the area."""
    return np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])


def face_areas(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Area of each triangle, shape (m,)."""
    return 0.5 * np.linalg.norm(face_normals_unnormalized(V, F), axis=1)


def corner_angles(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Interior angle (radians) at each corner, shape (m, 3); column k is the angle at F[:, k]."""
    out = np.empty(F.shape, dtype=float)
    for k in range(3):
        a = V[F[:, (k + 1) % 3]] - V[F[:, k]]
        b = V[F[:, (k + 2) % 3]] - V[F[:, k]]
        cr = np.linalg.norm(np.cross(a, b), axis=1)
        dt = np.einsum("ij,ij->i", a, b)
        out[:, k] = np.arctan2(cr, dt)
    return out


def signed_volume(V: np.ndarray, F: np.ndarray) -> float:
    """Signed volume enclosed by a closed triangle mesh (positive when faces point outward)."""
    return float(np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() / 6.0)


def normalize_surface(V: np.ndarray, F: np.ndarray, *, total_area: float = 4.0 * np.pi):
    """Centre a surface at its area-weighted centroid and scale it to ``total_area``.

    Returns the normalised copy, the centre and the scale factor, so that
    ``V_normalized = (V - centre) * scale``. This removes the units of the boundary
    values (4.6) of Alg. 4.1 (DESIGN.md section 6, trap "Scale").
    """
    A = face_areas(V, F)
    cent = (V[F].mean(axis=1) * A[:, None]).sum(axis=0) / A.sum()
    scale = np.sqrt(total_area / A.sum())
    return (V - cent) * scale, cent, scale

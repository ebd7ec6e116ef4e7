"""Distortion measures of Sec. 6 (and DESIGN.md section 4) for sphere maps."""
from __future__ import annotations

import numpy as np

from ..geometry import corner_angles, face_areas, signed_volume
from .bijectivity import folded_faces


def angle_distortion(V: np.ndarray, F: np.ndarray, U: np.ndarray) -> np.ndarray:
    """|angle in image - angle on mesh| in degrees for every corner, shape (m, 3)."""
    return np.degrees(np.abs(corner_angles(V, F) - corner_angles(U, F)))


def area_ratios(V: np.ndarray, F: np.ndarray, U: np.ndarray) -> np.ndarray:
    """Normalised area ratio ``r = (|f(t)| / |f(S)|) / (|t| / |S|)`` per face."""
    a = face_areas(V, F)
    b = face_areas(U, F)
    return (b / b.sum()) / (a / a.sum())


def sphere_distortion(V: np.ndarray, F: np.ndarray, U: np.ndarray) -> dict:
    """All figures of a sphere map, as a JSON-ready dict.

    Keys: ``angle_distortion_mean_deg``, ``angle_distortion_sd_deg``, ``area_ratio_mean``,
    ``area_ratio_sd``, ``area_distortion`` (= 1/2 sum_t | |t|/|S| - |f(t)|/|f(S)| |),
    ``folded_faces``, ``radius_error_max``.
    """
    ang = angle_distortion(V, F, U)
    a = face_areas(V, F)
    b = face_areas(U, F)
    r = (b / b.sum()) / (a / a.sum())
    orient = 1.0 if signed_volume(V, F) >= 0 else -1.0
    return {
        "angle_distortion_mean_deg": float(ang.mean()),
        "angle_distortion_sd_deg": float(ang.std()),
        "area_ratio_mean": float(r.mean()),
        "area_ratio_sd": float(r.std()),
        "area_distortion": float(0.5 * np.abs(a / a.sum() - b / b.sum()).sum()),
        "folded_faces": int(folded_faces(U, F, orientation=orient).size),
        "radius_error_max": float(np.abs(np.linalg.norm(U, axis=1) - 1.0).max()),
    }

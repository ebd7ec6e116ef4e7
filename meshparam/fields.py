"""Per-vertex and per-element fields of a map, for the files that can hold them (PLY, VTU, VTK).

A sphere map's PLY carries what MeshLab shows as quality (``quality``, per vertex and per face: the
log2 area ratio) and the source position; a ball map's VTU/VTK carries what ParaView colours by: the
source position and the local volume ratio (6.2) per point, the stretch factor sigma (4.16), its log2
and an inverted flag (App. B.3) per tet.
"""
from __future__ import annotations

import numpy as np

from .geometry import face_areas
from .solid.bijectivity import inverted_tet_mask
from .solid.laplacian import tet_volumes
from .solid.validation import face_owner_tets
from .surface.metrics import angle_distortion

__all__ = ["sphere_fields", "ball_fields", "SPHERE_FACE_FIELDS", "BALL_POINT_FIELDS",
           "BALL_CELL_FIELDS"]

SPHERE_FACE_FIELDS = ("quality", "angle_distortion_deg")
BALL_POINT_FIELDS = ("source_position", "volume_ratio")
BALL_CELL_FIELDS = ("sigma", "log2_sigma", "inverted")


def _log2(x: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.log2(x)
    return np.where(np.isfinite(out), out, np.where(x > 0, np.inf, -np.inf))


def sphere_fields(V, F, U):
    """``(vertex_data, face_data)`` of the sphere map ``V -> U`` (dicts of arrays, PLY-ready).

    Face ``quality``: ``log2 r_t`` of the normalised area ratio ``r_t = (|f(t)| / |f(S)|) / (|t| / |S|)``
    (0 where area is preserved; the measure whose SD is the area-ratio SD). Face
    ``angle_distortion_deg``: the mean of the face's three corner angle distortions (the measure whose
    mean is the angle distortion). Vertex ``quality``: ``log2`` of the same ratio over the vertex's star
    (the faces around it). ``source_x/y/z``: the vertex's position on the input mesh.
    """
    V = np.asarray(V, dtype=np.float64)
    U = np.asarray(U, dtype=np.float64)
    F = np.asarray(F, dtype=np.int64)
    a, b = face_areas(V, F), face_areas(U, F)
    a_share, b_share = a / a.sum(), b / b.sum()
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = b_share / a_share
    n = len(V)
    star_a = np.bincount(F.ravel(), weights=np.repeat(a_share, 3), minlength=n)
    star_b = np.bincount(F.ravel(), weights=np.repeat(b_share, 3), minlength=n)
    with np.errstate(divide="ignore", invalid="ignore"):
        star = star_b / star_a
    vertex = {"quality": _log2(star), "source_x": V[:, 0].copy(), "source_y": V[:, 1].copy(),
              "source_z": V[:, 2].copy()}
    face = {"quality": _log2(ratio), "angle_distortion_deg": angle_distortion(V, F, U).mean(axis=1)}
    return vertex, face


def ball_fields(V, T, U):
    """``(point_data, cell_data)`` of the ball map ``V -> U`` (meshio-ready: cell arrays per tet).

    Point ``source_position`` (n, 3); point ``volume_ratio``: the local volume ratio (6.2)
    ``(|N(v)| / |M|) / (|f(N(v))| / |f(M)|)`` of the tets around the vertex (1 where volume is
    preserved; 0 for a vertex in no tet). Cell ``sigma``: the stretch factor (4.16)
    ``(|tau| / |M|) / (|f(tau)| / |f(M)|)`` (``inf`` for a flat image), ``log2_sigma``, and ``inverted``
    (1 for a tet inverted by App. B.3's test, else 0).
    """
    V = np.asarray(V, dtype=np.float64)
    U = np.asarray(U, dtype=np.float64)
    T = np.asarray(T, dtype=np.int64)
    vs, vf = np.abs(tet_volumes(V, T)), np.abs(tet_volumes(U, T))
    M, fM = vs.sum(), vf.sum()
    n = len(V)
    Ns = np.bincount(T.ravel(), weights=np.repeat(vs, 4), minlength=n) / M
    Nf = np.bincount(T.ravel(), weights=np.repeat(vf, 4), minlength=n) / fM
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(Ns > 0, Ns / Nf, 0.0)
        sigma = (vs / M) / (vf / fM)
    sigma = np.where(np.isnan(sigma), np.inf, sigma)
    point = {"source_position": V.copy(), "volume_ratio": np.where(np.isnan(ratio), np.inf, ratio)}
    cell = {"sigma": sigma, "log2_sigma": _log2(sigma),
            "inverted": inverted_tet_mask(U, T, V=V).astype(np.int8)}
    return point, cell


def ball_boundary_quality(V, T, U, boundary_vertices, faces):
    """``(vertex_quality, face_quality)`` for the boundary layer of the ball map ``V -> U``.

    ``faces`` index ``boundary_vertices`` (the layer's rows). Vertex quality: ``log2`` of the local volume
    ratio (6.2) of the vertex's tets (:func:`ball_fields`); face quality: ``log2`` of the stretch factor
    (4.16) of the tet the face bounds. 0 where volume is preserved, as the sphere maps' quality.
    """
    point, cell = ball_fields(V, T, U)
    bv = np.asarray(boundary_vertices, dtype=np.int64)
    owner = face_owner_tets(T, bv[np.asarray(faces, dtype=np.int64)])
    face_q = np.where(owner >= 0, cell["log2_sigma"][owner], np.nan)
    return _log2(point["volume_ratio"][bv]), face_q

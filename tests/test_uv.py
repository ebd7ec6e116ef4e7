"""Texture coordinates from a sphere map (meshparam.surface.uv, ``meshparam sphere --uv``)."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import icosphere

from meshparam.cli import main
from meshparam.surface.io import read_surface, write_surface
from meshparam.surface.uv import PROJECTIONS, sphere_uv, uv_signed_areas


def _rotated_icosphere(level=4, seed=0):
    """An icosphere turned at random (no vertex exactly on a seam or a pole)."""
    V, F = icosphere(level)
    Q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    if np.linalg.det(Q) < 0:
        Q[:, 0] *= -1
    return V @ Q.T, F


def _equirect(P):
    P = P / np.linalg.norm(P, axis=-1, keepdims=True)
    return np.arctan2(P[..., 1], P[..., 0]) / (2 * np.pi) + 0.5, np.arcsin(P[..., 2]) / np.pi + 0.5


@pytest.mark.parametrize("projection", PROJECTIONS)
def test_every_uv_triangle_is_positive_and_the_seam_is_cut(projection):
    V, F = _rotated_icosphere()
    UV, seam = sphere_uv(V, F, projection)
    area = uv_signed_areas(UV)
    assert (area[~seam] > 0).all()  # outward faces keep their orientation in the texture
    assert 0 < seam.sum() < 0.05 * len(F)
    inside = UV[~seam]
    assert inside.min() >= 0.0 and inside.max() <= 1.0
    # no face is stretched across the image: every UV triangle is small
    # (equirectangular: away from the poles, where a face's longitudes spread)
    keep = ~seam & ((np.abs(V[F][..., 2]) < 0.8).all(axis=1) if projection == "equirectangular" else True)
    span = UV[keep].max(axis=1) - UV[keep].min(axis=1)
    assert span.max() < 0.2
    # the UV triangles tile the square once: their areas sum to the square's (equirectangular: less the
    # strips between the poles' rows and the faces around the poles)
    if projection == "octahedral":
        assert area.sum() == pytest.approx(1.0, rel=0.01)
    else:
        assert 0.9 < area[~seam].sum() < 1.0


def test_equirectangular_is_longitude_and_latitude():
    V, F = _rotated_icosphere()
    UV, seam = sphere_uv(V, F, "equirectangular")
    s, t = _equirect(V[F])
    np.testing.assert_allclose(UV[..., 1], t, atol=1e-15)
    np.testing.assert_allclose(np.mod(UV[..., 0], 1.0), s, atol=1e-12)
    # a checkerboard of 8 x 4 squares: each face's UV centroid falls in the square of its centroid's longitude
    # and latitude (faces whose corners lie in one square)
    cu = UV.mean(axis=1)
    cs, ct = _equirect(V[F].mean(axis=1))
    square_uv = (np.floor(np.mod(cu[:, 0], 1.0) * 8), np.floor(cu[:, 1] * 4))
    square_sphere = (np.floor(cs * 8), np.floor(ct * 4))
    one = (np.ptp(np.floor(np.mod(UV[..., 0], 1.0) * 8), axis=1) == 0) & (np.ptp(np.floor(UV[..., 1] * 4), axis=1) == 0)
    assert one.sum() > 0.7 * len(F)
    np.testing.assert_array_equal(square_uv[0][one], square_sphere[0][one])
    np.testing.assert_array_equal(square_uv[1][one], square_sphere[1][one])


def test_equirectangular_pole_vertex_takes_its_faces_longitude():
    V, F = icosphere(3)  # vertices at the poles
    pole = np.flatnonzero(np.abs(V[:, 2]) > 1 - 1e-12)
    assert pole.size == 2
    UV, seam = sphere_uv(V, F, "equirectangular")
    fan = (F == pole[0]).any(axis=1)
    area = uv_signed_areas(UV)
    assert (area[fan & ~seam] > 0).all()
    assert (area[~seam] > 0).all()


def test_octahedral_upper_half_is_the_inner_diamond():
    V, F = _rotated_icosphere()
    UV, _ = sphere_uv(V, F, "octahedral")
    up = (V[F][..., 2] > 0)
    P = V[F] / np.abs(V[F]).sum(axis=-1, keepdims=True)
    np.testing.assert_allclose(UV[up], 0.5 * (P[up][:, :2] + 1.0), atol=1e-15)
    d = np.abs(UV - 0.5).sum(axis=-1)
    assert (d[up] <= 0.5 + 1e-12).all()


def test_cli_uv_writes_the_source_with_texture_coordinates(tmp_path):
    pymeshlab = pytest.importorskip("pymeshlab")
    V, F = icosphere(3)
    V = V * np.array([1.0, 1.4, 0.7])
    src = tmp_path / "ell.obj"
    write_surface(src, V, F)
    for ext in (".obj", ".ply"):
        out = tmp_path / f"tex{ext}"
        assert main(["sphere", str(src), str(out), "--uv", "equirectangular", "--report", str(tmp_path / "r.json"),
                     "-q"]) == 0
        W, G = read_surface(out)
        np.testing.assert_array_equal(W, V)  # IN's surface, rows kept
        np.testing.assert_array_equal(G, F)
        ms = pymeshlab.MeshSet()
        ms.load_new_mesh(str(out))
        uv = ms.current_mesh().wedge_tex_coord_matrix().reshape(-1, 3, 2)
        assert (uv_signed_areas(uv) > 0).all()
        report = json.loads((tmp_path / "r.json").read_text())
        assert report["uv"]["projection"] == "equirectangular" and report["uv"]["uv_faces_not_positive"] == 0
        assert report["output_fields"]["wedge_uv"]
    assert main(["sphere", str(src), str(tmp_path / "x.off"), "--uv", "octahedral"]) == 2
    assert not (tmp_path / "x.off").exists()


def test_texcoord_filter_and_save(tmp_path):
    pymeshlab = pytest.importorskip("pymeshlab")
    from meshparam import filters

    V, F = _rotated_icosphere(3)
    V = V * np.array([1.0, 1.3, 0.8])
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(V, F.astype(np.int32)), "ell")
    sphere = filters.apply(ms, "generate_spherical_conformal_parametrization")
    out = filters.apply(ms, "compute_texcoord_by_spherical_parametrization", projection="octahedral")
    assert out["source_mesh_id"] == sphere["source_mesh_id"] and out["uv_faces_not_positive"] == 0
    mesh = ms.current_mesh()
    np.testing.assert_array_equal(mesh.vertex_matrix(), V)
    UV, _ = sphere_uv(ms.mesh(sphere["mesh_id"]).vertex_matrix(), F, "octahedral")
    np.testing.assert_allclose(mesh.wedge_tex_coord_matrix().reshape(-1, 3, 2), UV, atol=1e-7)
    written = filters.save_current_mesh(ms, tmp_path / "t.obj")
    assert written["fields"] == ["wedge texcoord"]
    back = pymeshlab.MeshSet()
    back.load_new_mesh(str(tmp_path / "t.obj"))
    np.testing.assert_allclose(back.current_mesh().wedge_tex_coord_matrix().reshape(-1, 3, 2), UV, atol=1e-6)
    assert "wedge texcoord" in filters.save_current_mesh(ms, tmp_path / "t.off")["dropped"]

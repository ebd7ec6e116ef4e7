"""Resampling through the inverse sphere map (meshparam.surface.resample, ``meshparam resample``)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from meshparam.cli import main
from meshparam.errors import MeshParamError
from meshparam.surface.io import read_surface, write_surface
from meshparam.surface.resample import icosphere, locate_on_sphere, resample_surface, spharm_evaluate, spharm_fit

AXES = np.array([1.0, 1.5, 0.7])


def _rotation(seed=1):
    Q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return Q if np.linalg.det(Q) > 0 else -Q


def test_icosphere_levels():
    from meshparam.geometry import signed_volume
    from meshparam.surface.validation import check_surface

    for level in (0, 2, 3):
        P, G = icosphere(level)
        assert len(P) == 10 * 4 ** level + 2 and len(G) == 20 * 4 ** level
        np.testing.assert_allclose(np.linalg.norm(P, axis=1), 1.0, atol=1e-15)
        assert check_surface(P, G) == []  # a closed genus-0 manifold: no defect
        assert signed_volume(P, G) > 0  # outward
        # near-uniform: edge lengths within a factor of 1.3 of each other
        e = np.linalg.norm(P[G] - P[np.roll(G, 1, axis=1)], axis=2)
        assert e.max() / e.min() < 1.3
    np.testing.assert_array_equal(icosphere(3)[0], icosphere(4)[0][:642])  # a level's vertices come first
    with pytest.raises(MeshParamError, match="expected an integer"):
        icosphere(9)


def test_an_icosphere_resampled_from_itself_is_itself():
    V, F = icosphere(4)
    X, face, bary = resample_surface(V, F, V, V)
    np.testing.assert_allclose(X, V, rtol=0, atol=1e-12)
    # turned points land on the flat triangles under them: inside the sphere, within the chord's sag
    P = icosphere(3)[0] @ _rotation().T
    X, _, bary = resample_surface(V, F, V, P)
    r = np.linalg.norm(X, axis=1)
    assert (r <= 1 + 1e-12).all() and r.min() > 0.99
    np.testing.assert_allclose(X / r[:, None], P, atol=1e-12)  # the ray through P
    assert (bary >= -1e-9).all() and np.allclose(bary.sum(axis=1), 1.0)


def test_an_ellipsoid_resampled_matches_the_analytic_surface():
    P = icosphere(3)[0] @ _rotation(2).T
    errors = []
    for level in (3, 4, 5):
        V, F = icosphere(level)
        X, _, _ = resample_surface(V * AXES, F, V, P)  # the radial map of the ellipsoid onto the sphere
        errors.append(np.abs(((X / AXES) ** 2).sum(axis=1) - 1.0).max())
    assert errors[-1] < 2e-3
    assert errors[1] < errors[0] / 3 and errors[2] < errors[1] / 3  # second order in the edge length


def test_attributes_resample_by_the_same_barycentrics():
    V, F = icosphere(4)
    E = V * AXES
    P = icosphere(2)[0] @ _rotation(3).T
    X, face, bary = resample_surface(E, F, V, P)
    c = np.array([0.3, -1.2, 2.0])
    a = E @ c + 5.0  # linear on every flat triangle: exact
    np.testing.assert_allclose((bary * a[F[face]]).sum(axis=1), X @ c + 5.0, atol=1e-12)


def test_a_map_that_is_not_bijective_is_refused():
    V, F = icosphere(3)
    U = V.copy()
    U[:, 2] = np.abs(U[:, 2])  # the southern half folded onto the northern
    with pytest.raises(MeshParamError, match="folded"):
        locate_on_sphere(U, F, -np.array([[0.1, 0.2, 1.0]]))


def test_spherical_harmonics_recover_an_expansion():
    P = icosphere(4)[0] @ _rotation(4).T
    C = np.random.default_rng(5).normal(size=(25, 3))  # degree 4
    fit = spharm_fit(P, spharm_evaluate(C, P), 4)
    np.testing.assert_allclose(fit["coefficients"], C, atol=1e-10)
    assert fit["rms_error"] < 1e-10
    # the sphere itself is degree 1; an ellipsoid too
    assert spharm_fit(P, P * AXES, 1)["rms_error"] < 1e-12
    with pytest.raises(MeshParamError, match="more than the"):
        spharm_fit(P[:20], P[:20], 5)


def test_cli_resample(tmp_path):
    V, F = icosphere(4)
    src = tmp_path / "ell.obj"
    write_surface(src, V * AXES, F)
    out = tmp_path / "r.ply"
    assert main(["resample", str(src), str(out), "--icosphere", "3", "--spharm", "4", "--report",
                 str(tmp_path / "r.json"), "-q"]) == 0
    X, G = read_surface(out)
    P, G3 = icosphere(3)
    np.testing.assert_array_equal(G, G3)
    assert np.abs(((X / AXES) ** 2).sum(axis=1) - 1.0).max() < 1e-2
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["n_samples"] == len(P) and report["spharm"]["degree"] == 4
    assert report["output_fields"] == ["source_face", "bary0", "bary1", "bary2"]
    with np.load(tmp_path / "r_spharm.npz") as z:
        assert z["coefficients"].shape == (25, 3)
        recon = spharm_evaluate(z["coefficients"], P)
    assert np.sqrt(((recon - X) ** 2).sum(axis=1).mean()) == pytest.approx(report["spharm"]["rms_error"])
    # with a map given: the radial map of the ellipsoid is itself a sphere map
    write_surface(tmp_path / "map.ply", V, F)
    assert main(["resample", str(src), str(tmp_path / "r2.obj"), "--icosphere", "2", "--map",
                 str(tmp_path / "map.ply"), "-q"]) == 0
    X2, _ = read_surface(tmp_path / "r2.obj")
    np.testing.assert_allclose(X2, icosphere(2)[0] * AXES, atol=1e-12)  # level-2 points are vertices of IN
    # usage errors, nothing written
    write_surface(tmp_path / "other.ply", *icosphere(3))
    for argv in (["--icosphere", "9"], ["--icosphere", "1", "--spharm", "8"],
                 ["--icosphere", "2", "--map", str(tmp_path / "other.ply")]):
        assert main(["resample", str(src), str(tmp_path / "bad.obj"), *argv, "-q"]) == 2, argv
    assert not (tmp_path / "bad.obj").exists()


def test_real_harmonics_match_scipy():
    from scipy.special import sph_harm_y

    from meshparam.surface.resample import _real_sph_harm

    P = icosphere(3)[0] @ _rotation(6).T
    A = _real_sph_harm(10, P)
    theta, phi = np.arccos(P[:, 2]), np.arctan2(P[:, 1], P[:, 0])
    for lvl in range(11):
        for m in range(lvl + 1):
            Y = sph_harm_y(lvl, m, theta, phi)
            if m == 0:
                np.testing.assert_allclose(A[:, lvl * lvl + lvl], Y.real, atol=1e-13)
            else:
                np.testing.assert_allclose(A[:, lvl * lvl + lvl + m], np.sqrt(2) * Y.real, atol=1e-13)
                np.testing.assert_allclose(A[:, lvl * lvl + lvl - m], np.sqrt(2) * Y.imag, atol=1e-13)
    # orthonormal: the quadrature over the near-uniform samples gives nearly the identity
    G = A.T @ A * (4 * np.pi / len(P))
    assert np.abs(G - np.eye(len(G))).max() < 0.05


def test_resampling_filter():
    pymeshlab = pytest.importorskip("pymeshlab")
    from meshparam import filters

    V, F = icosphere(4)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(V * AXES, F.astype(np.int32)), "ell")
    filters.apply(ms, "generate_spherical_area_preserving_parametrization")
    out = filters.apply(ms, "generate_resampling_by_spherical_parametrization", level=3)
    mesh = ms.current_mesh()
    P, G = icosphere(3)
    np.testing.assert_array_equal(mesh.face_matrix(), G)
    X = mesh.vertex_matrix()
    np.testing.assert_allclose((out["bary"][:, :, None] * (V * AXES)[F[out["face"]]]).sum(axis=1), X, atol=1e-12)
    assert np.abs(((X / AXES) ** 2).sum(axis=1) - 1.0).max() < 1e-2


def test_cli_refuses_a_folded_map_and_outputs_over_inputs(tmp_path, capsys):
    V, F = icosphere(3)
    src = tmp_path / "e.obj"
    write_surface(src, V * AXES, F)
    U = V.copy()
    U[:5] = -U[:5]  # five vertices sent to the antipodes: faces fold
    write_surface(tmp_path / "fold.ply", U, F)
    assert main(["resample", str(src), str(tmp_path / "o.obj"), "--icosphere", "2", "--map",
                 str(tmp_path / "fold.ply"), "-q"]) == 3
    assert "folded" in capsys.readouterr().err and not (tmp_path / "o.obj").exists()
    write_surface(tmp_path / "map.ply", V, F)
    before = (tmp_path / "map.ply").read_bytes()
    assert main(["resample", str(src), str(tmp_path / "map.ply"), "--icosphere", "2", "--map",
                 str(tmp_path / "map.ply"), "-q"]) == 2
    assert (tmp_path / "map.ply").read_bytes() == before


def test_seam_faces_take_their_far_corners_past_the_edge():
    V, F = icosphere(3)
    UV, seam = sphere_uv_of(V, F)
    s = UV[seam][..., 0]
    assert (s.max(axis=1) > 1.0).any()  # continued past s = 1, not wrapped across the image
    spans = s.max(axis=1) - s.min(axis=1)
    polar = np.abs(V[F[seam]][..., 2]).max(axis=1) > 0.8  # near a pole a face spreads over longitudes
    assert (~polar).any() and spans[~polar].max() < 0.1


def sphere_uv_of(V, F):
    from meshparam.surface.uv import sphere_uv

    return sphere_uv(V, F, "equirectangular")

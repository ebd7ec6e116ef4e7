"""A solid's fields on a grid of the unit ball and back (meshparam.solid.resample, ``resample-volume``)."""
from __future__ import annotations

import json

import numpy as np
import pytest
from tetmeshes import ball_grid

from meshparam.cli import main
from meshparam.solid.io import write_tet_mesh
from meshparam.solid.resample import BallLocator, ball_grid_points, field_on_grid, grid_to_solid

AXES = np.array([1.0, 1.5, 0.7])
C = np.array([0.3, -1.0, 2.0])


@pytest.fixture(scope="module")
def solid():
    """An ellipsoid solid whose ball map is the tetrahedralized unit ball it was scaled from."""
    U, T = ball_grid(8)
    return U * AXES, T, U


def _held(U, T, n):
    P = ball_grid_points(n)
    tet, bary = BallLocator(U, T).locate(P)
    return P, tet, bary


def test_a_linear_field_is_exact_on_the_grid(solid):
    V, T, U = solid
    grid, share = field_on_grid(V, T, U, V @ C + 1.0, 20)
    P, tet, bary = _held(U, T, 20)
    held = tet >= 0
    X = np.einsum("qi,qij->qj", bary[held], V[T[tet[held]]])
    np.testing.assert_allclose(grid.reshape(-1)[held], X @ C + 1.0, atol=1e-12)
    assert np.isnan(grid.reshape(-1)[~held]).all()
    assert 0.95 < share <= 1.0  # the thin shell outside the inscribed polyhedron is not held


def test_a_per_tet_field_is_constant_on_each_tet(solid):
    V, T, U = solid
    f = np.arange(len(T), dtype=float)
    grid, _ = field_on_grid(V, T, U, f, 12, kind="tet")
    _, tet, _ = _held(U, T, 12)
    held = tet >= 0
    np.testing.assert_array_equal(grid.reshape(-1)[held], f[tet[held]])


def test_an_image_field_is_read_at_the_solids_points(solid):
    V, T, U = solid
    affine = np.diag([0.25, 0.25, 0.2, 1.0])
    affine[:3, 3] = [-1.5, -2.0, -1.0]
    ijk = np.stack(np.meshgrid(*(np.arange(s) for s in (14, 18, 12)), indexing="ij"), axis=-1).reshape(-1, 3)
    xyz = ijk * np.diag(affine)[:3] + affine[:3, 3]
    image = (xyz @ C).reshape(14, 18, 12)  # linear in space: trilinear reading is exact
    grid, _ = field_on_grid(V, T, U, image, 16, kind="image", affine=affine)
    P, tet, bary = _held(U, T, 16)
    held = tet >= 0
    X = np.einsum("qi,qij->qj", bary[held], V[T[tet[held]]])
    np.testing.assert_allclose(grid.reshape(-1)[held], X @ C, atol=1e-12)


def test_the_round_trip_error_falls_as_the_grid_is_refined(solid):
    V, T, U = solid
    f = np.sin(2 * V[:, 0]) * np.cos(V[:, 1]) + V[:, 2] ** 2
    errors = []
    for n in (12, 24, 48):
        grid, _ = field_on_grid(V, T, U, f, n)
        errors.append(float(np.sqrt(np.mean((grid_to_solid(grid, U) - f) ** 2))))
    assert errors[1] < 0.75 * errors[0] and errors[2] < 0.75 * errors[1]
    assert errors[2] < 0.02


def test_cli_resample_volume(solid, tmp_path, capsys):
    V, T, U = solid
    write_tet_mesh(tmp_path / "s.mesh", V, T)
    write_tet_mesh(tmp_path / "b.vtu", U, T)
    np.save(tmp_path / "f.npy", V @ C)
    argv = ["resample-volume", str(tmp_path / "s.mesh"), str(tmp_path / "b.vtu"), str(tmp_path / "f.npy")]
    assert main(argv + [str(tmp_path / "g.npz"), "--grid", "24", "--report", str(tmp_path / "r.json"), "-q"]) == 0
    with np.load(tmp_path / "g.npz") as z:
        assert z["grid"].shape == (24, 24, 24) and z["back"].shape == (len(V),)
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["field_kind"] == "vertex" and report["round_trip_error"]["rms_relative"] < 0.05
    np.save(tmp_path / "short.npy", np.zeros(5))
    write_tet_mesh(tmp_path / "other.vtu", U, T[:-1])  # not the solid's tets
    for bad in ([str(tmp_path / "s.mesh"), str(tmp_path / "b.vtu"), str(tmp_path / "short.npy")],
                [str(tmp_path / "s.mesh"), str(tmp_path / "other.vtu"), str(tmp_path / "f.npy")]):
        assert main(["resample-volume", *bad, str(tmp_path / "x.npz"), "-q"]) == 2
    assert main(argv + [str(tmp_path / "x.npz"), "--grid", "1", "-q"]) == 2
    assert not (tmp_path / "x.npz").exists()
    assert main(argv + [str(tmp_path / "f.npy"), "-q"]) == 2  # OUT over FIELD
    Uinv = U.copy()
    Uinv[np.argmin(np.linalg.norm(U, axis=1))] = [0.9, 0.0, 0.0]  # the centre pushed out: tets invert
    write_tet_mesh(tmp_path / "inv.vtu", Uinv, T)
    assert main(["resample-volume", str(tmp_path / "s.mesh"), str(tmp_path / "inv.vtu"), str(tmp_path / "f.npy"),
                 str(tmp_path / "x.npz"), "-q"]) == 3
    assert "inverted" in capsys.readouterr().err


def test_cli_reads_a_nifti_image_as_its_npz_twin(solid, tmp_path):
    nibabel = pytest.importorskip("nibabel")
    V, T, U = solid
    write_tet_mesh(tmp_path / "s.mesh", V, T)
    write_tet_mesh(tmp_path / "b.vtu", U, T)
    affine = np.diag([0.25, 0.25, 0.2, 1.0])
    affine[:3, 3] = [-1.5, -2.0, -1.0]
    image = np.random.default_rng(0).random((14, 18, 12))
    nibabel.Nifti1Image(image, affine).to_filename(str(tmp_path / "f.nii.gz"))
    np.savez(tmp_path / "f.npz", image=image, affine=affine)
    grids = []
    for name in ("f.nii.gz", "f.npz"):
        out = tmp_path / f"{name}.out.npz"
        assert main(["resample-volume", str(tmp_path / "s.mesh"), str(tmp_path / "b.vtu"), str(tmp_path / name),
                     str(out), "--grid", "10", "-q"]) == 0
        with np.load(out) as z:
            grids.append(z["grid"])
    np.testing.assert_allclose(grids[0], grids[1], atol=1e-6, equal_nan=True)  # NIfTI stores float32
    singular = affine.copy()
    singular[2, 2] = 0.0
    np.savez(tmp_path / "sing.npz", image=image, affine=singular)
    (tmp_path / "bad.nii").write_bytes(b"not a nifti")
    for name, code in (("sing.npz", 2), ("bad.nii", 3)):
        assert main(["resample-volume", str(tmp_path / "s.mesh"), str(tmp_path / "b.vtu"), str(tmp_path / name),
                     str(tmp_path / "x.npz"), "-q"]) == code, name


def test_the_solids_coordinates_on_the_grid_are_its_affine_image(solid):
    from meshparam.errors import MeshParamError
    from meshparam.solid.resample import solid_on_ball_grid

    V, T, U = solid  # the solid is the ball scaled by AXES: its coordinates on the grid are the cells' own
    grid, inside, error = solid_on_ball_grid(V, T, U, 10)
    P = ball_grid_points(10).reshape(10, 10, 10, 3)
    held = ~np.isnan(grid[..., 0])
    np.testing.assert_allclose(grid[held], P[held] * AXES, atol=1e-12)
    assert inside > 0.9 and error < 0.05  # the read-back near the sphere is filled from inside (grid_to_solid)
    sigma, _, sigma_error = solid_on_ball_grid(V, T, U, 10, field="stretch_factor")
    np.testing.assert_allclose(sigma[~np.isnan(sigma)], 1.0, rtol=1e-9)  # a scaling keeps volume shares
    assert sigma_error < 1e-9
    with pytest.raises(MeshParamError, match="field must be"):
        solid_on_ball_grid(V, T, U, 10, field="colour")

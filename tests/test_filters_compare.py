"""The filters that relate shapes through their maps: correspondence of two sphere maps, the ball map's grid."""
from __future__ import annotations

import numpy as np
import pytest

pymeshlab = pytest.importorskip("pymeshlab")

from conftest import MESHES, icosphere
from meshparam.filters import store  # noqa: E402
from meshparam.filters.errors import FilterParameterError, FilterPreconditionError  # noqa: E402

from meshparam import filters  # noqa: E402

SPOT_TET = MESHES / "tet" / "spot_tet.mesh"


def _bumpy(level: int = 3):
    """An icosphere with a smooth bump field: a genus-0 surface whose map is not the identity."""
    P, F = icosphere(level)
    r = 1.0 + 0.2 * P[:, 0] * P[:, 1] + 0.1 * P[:, 2] ** 2
    return P * r[:, None], F


def _two_maps(VA, FA, VB, FB):
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(VA, FA.astype(np.int32)), "A")
    filters.apply(ms, "generate_spherical_conformal_parametrization")
    a_map = ms.current_mesh_id()
    ms.add_mesh(pymeshlab.Mesh(VB, FB.astype(np.int32)), "B")
    filters.apply(ms, "generate_spherical_conformal_parametrization")
    b_map = ms.current_mesh_id()
    return ms, a_map, b_map


def test_correspondence_of_a_surface_with_itself_is_the_identity():
    V, F = _bumpy()
    ms, a_map, b_map = _two_maps(V, F, V, F)
    ms.set_current_mesh(a_map)
    out = filters.apply(ms, "generate_correspondence_by_spherical_parametrization")  # -1: the other map
    assert out["target_mesh_id"] == b_map and ms.current_mesh_id() == out["mesh_id"]
    X, G = store.mesh_arrays(ms.current_mesh())
    np.testing.assert_array_equal(G, F)
    np.testing.assert_allclose(X, V, atol=1e-7)  # every vertex of A lands on itself in B
    np.testing.assert_allclose(out["rotation"], np.eye(3), atol=1e-6)
    assert ms.current_mesh().label() == "A on B"


def test_correspondence_onto_another_shape_lies_on_it():
    VA, F = _bumpy(3)
    VB = VA * np.array([1.3, 1.0, 0.8])  # B: A stretched
    ms, a_map, b_map = _two_maps(VA, F, VB, F)
    ms.set_current_mesh(a_map)
    out = filters.apply(ms, "generate_correspondence_by_spherical_parametrization", target_mesh=b_map)
    X, _ = store.mesh_arrays(ms.current_mesh())
    # each point is the barycentric combination of the B face it names
    np.testing.assert_allclose(X, np.einsum("qi,qij->qj", out["bary"], VB[F[out["face"]]]), atol=1e-12)
    assert (out["bary"] >= -1e-9).all()
    # the stretch is smooth, so the correspondence stays near the stretched vertex
    assert np.linalg.norm(X - VB, axis=1).max() < 0.1 * np.linalg.norm(VB.max(0) - VB.min(0))


def test_correspondence_refuses_a_target_that_is_not_a_sphere_map():
    V, F = _bumpy(2)
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(V, F.astype(np.int32)), "A")
    filters.apply(ms, "generate_spherical_conformal_parametrization")
    a_map = ms.current_mesh_id()
    with pytest.raises(FilterParameterError, match=r"'target_mesh': -1 .* found none"):
        filters.apply(ms, "generate_correspondence_by_spherical_parametrization")
    with pytest.raises(FilterParameterError, match="is the current mesh"):
        filters.apply(ms, "generate_correspondence_by_spherical_parametrization", target_mesh=a_map)
    with pytest.raises(FilterParameterError, match="layer 0 is not a sphere parametrization"):
        filters.apply(ms, "generate_correspondence_by_spherical_parametrization", target_mesh=0)
    with pytest.raises(FilterParameterError, match="there is no layer 7"):
        filters.apply(ms, "generate_correspondence_by_spherical_parametrization", target_mesh=7)
    ms.set_current_mesh(0)  # the source itself is not a map
    with pytest.raises(FilterPreconditionError, match="not a sphere parametrization"):
        filters.apply(ms, "generate_correspondence_by_spherical_parametrization")


@pytest.fixture(scope="module")
def ball_ms():
    if not SPOT_TET.exists():
        pytest.skip(f"shared mesh {SPOT_TET.name} not available")
    ms = pymeshlab.MeshSet()
    filters.load_mesh(ms, SPOT_TET)
    filters.apply(ms, "generate_ball_volume_preserving_parametrization")
    return ms


def test_volume_grid_of_positions_round_trips_better_on_a_finer_grid(ball_ms):
    V = store.layer_record(ball_ms, store.layer_record(ball_ms).source_id).V
    errors = []
    for n in (12, 24):
        out = filters.apply(ball_ms, "compute_volume_grid_by_ball_parametrization", grid=n)
        grid = out["grid"]
        assert grid.shape == (n, n, n, 3) and out["inside"] > 0.97
        held = ~np.isnan(grid[..., 0])
        axis = (np.arange(n) + 0.5) * (2.0 / n) - 1.0
        X, Y, Z = np.meshgrid(axis, axis, axis, indexing="ij")
        assert not held[X ** 2 + Y ** 2 + Z ** 2 > 1.0].any()  # nothing outside the ball
        pts = grid[held]
        assert (pts >= V.min(axis=0) - 1e-9).all() and (pts <= V.max(axis=0) + 1e-9).all()  # inside the solid's box
        errors.append(out["round_trip_error"])
    assert errors[1] < 0.75 * errors[0] and errors[1] < 0.02


def test_volume_grid_of_stretch_factors(ball_ms):
    out = filters.apply(ball_ms, "compute_volume_grid_by_ball_parametrization", grid=10, field="stretch_factor")
    grid = out["grid"]
    assert grid.shape == (10, 10, 10)
    values = grid[~np.isnan(grid)]
    assert (values > 0).all() and 0.5 < np.median(values) < 2.0  # a volume-preserving map: near 1
    assert np.isfinite(out["round_trip_error"])

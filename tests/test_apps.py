"""Applications of Sec. 7: the conforming level-set cut, equal-volume partition, hollow shell."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import icosphere
from tetmeshes import ball_grid, cube_grid, shared_tet, symmetric_ball_grid

from meshparam.apps.cutting import LevelCutMesh, volume_fraction_above
from meshparam.apps.hollow import hollow_shell
from meshparam.apps.partition import equal_volume_partition
from meshparam.cli.apps import surface_topology
from meshparam.errors import MeshValidationError, ParameterError
from meshparam.solid.laplacian import tet_volumes
from meshparam.solid.validation import boundary_faces, validate_tet_mesh
from meshparam.surface.validation import check_surface

ELLIPSOID = np.diag([2.0, 1.0, 0.5])


# --------------------------------------------------------------------------------------------------
# volume_fraction_above
def test_fraction_single_vertex_corner_is_the_cube_of_the_edge_fraction():
    # only vertex 0 above: the corner tet cut at a fraction s of each edge holds s^3 of the volume
    for s in (0.1, 0.5, 0.9):
        D = np.array([[s, s - 1.0, s - 1.0, s - 1.0]])
        assert volume_fraction_above(D)[0] == pytest.approx(s ** 3, rel=1e-13)
        assert volume_fraction_above(-D)[0] == pytest.approx(1 - s ** 3, rel=1e-13)


def test_fraction_is_complementary_and_matches_sampling():
    rng = np.random.default_rng(1)
    D = rng.normal(size=(50, 4))
    np.testing.assert_allclose(volume_fraction_above(D) + volume_fraction_above(-D), 1.0, atol=1e-14)
    lam = rng.dirichlet(np.ones(4), size=400_000)
    sampled = ((lam @ D.T) > 0).mean(axis=0)
    # 4 standard errors of a proportion over 400K samples
    assert np.abs(sampled - volume_fraction_above(D)).max() < 4 * 0.5 / np.sqrt(len(lam))


def test_fraction_two_two_symmetric_split_is_half():
    assert volume_fraction_above(np.array([[1.0, 1.0, -1.0, -1.0]]))[0] == pytest.approx(0.5, abs=1e-15)


def test_fraction_is_continuous_across_the_cases():
    D = np.array([[0.0, 1.0, 2.5, 4.0]])
    levels = np.linspace(-0.5, 4.5, 2001)
    f = np.array([volume_fraction_above(D - c)[0] for c in levels])
    assert np.all(np.diff(f) <= 1e-15)  # monotone
    assert np.abs(np.diff(f)).max() < 5e-3  # no jump where the number of positive values changes


# --------------------------------------------------------------------------------------------------
# LevelCutMesh
def _interior_faces_shared_twice(T):
    F = np.sort(T[:, [[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]]].reshape(-1, 3), axis=1)
    _, counts = np.unique(F, axis=0, return_counts=True)
    return counts.max() <= 2


@pytest.mark.parametrize("field", ["plane", "oblique", "sphere"])
def test_cut_is_conforming_exact_and_positive(field):
    V, T = ball_grid(6)
    mesh = LevelCutMesh(V, V, T)
    values = {"plane": V[:, 2], "oblique": V @ np.array([0.3, -0.5, 0.8]), "sphere": (V ** 2).sum(axis=1)}[field]
    level = {"plane": 0.123, "oblique": -0.21, "sphere": 0.37}[field]
    expected_above = mesh.volume_above(values, level)
    boundary_area = _area(V, boundary_faces(T))
    cut = mesh.cut(values, level, above=1, below=0)
    assert cut > 0
    vol = tet_volumes(mesh.X, mesh.T)
    assert vol.min() > 0
    assert vol.sum() == pytest.approx(np.abs(tet_volumes(V, T)).sum(), rel=1e-13)
    assert mesh.region_volume(1) == pytest.approx(expected_above, rel=1e-12)
    assert _interior_faces_shared_twice(mesh.T)  # conforming: no face in three tets, none split differently
    assert _area(mesh.X, boundary_faces(mesh.T)) == pytest.approx(boundary_area, rel=1e-12)  # no crack inside
    for region in (0, 1):
        Vs, Fs = mesh.region_surface(region)
        assert surface_topology(Vs, Fs)["closed"]
        # each piece lies on its side of the level (the field is linear in the image, read at vertices)
        used = np.unique(mesh.region_tets(region))
        side = (mesh.Y[used] @ np.array([0.3, -0.5, 0.8]) if field == "oblique"
                else mesh.Y[used, 2] if field == "plane" else None)
        if side is not None:
            assert np.all((side - level) * (1 if region else -1) >= -1e-12)


def test_refine_splits_each_tet_into_eight_conformingly():
    V, T = ball_grid(3)
    mesh = LevelCutMesh(V, V * 0.5, T, labels=np.arange(len(T)) % 3)
    mesh.refine()
    assert len(mesh.T) == 8 * len(T)
    vol = tet_volumes(mesh.X, mesh.T)
    assert vol.min() > 0 and vol.sum() == pytest.approx(np.abs(tet_volumes(V, T)).sum(), rel=1e-13)
    assert _interior_faces_shared_twice(mesh.T)
    assert len(boundary_faces(mesh.T)) == 4 * len(boundary_faces(T))
    np.testing.assert_allclose(mesh.Y, 0.5 * mesh.X, atol=1e-15)  # the map rides along
    np.testing.assert_array_equal(np.bincount(mesh.labels), 8 * np.bincount(np.arange(len(T)) % 3))


def test_hollow_refines_a_solid_whose_tets_all_touch_the_boundary():
    # cube_grid(2): one interior vertex, the ball map's tets mostly have all corners at |f| = 1,
    # where the interpolant of |f|^2 cannot dip under the sphere: the tets are split first
    V, T = cube_grid(2)
    V = V - 0.5
    r = np.linalg.norm(V, axis=1, keepdims=True)
    U = np.where(r > 1e-12, V / np.maximum(r, 1e-12), 0.0)  # the centre stays; every other vertex on the sphere
    h = hollow_shell(V, T, U, capacity=0.5)
    assert h.refinements >= 1
    assert h.capacity == pytest.approx(0.5, abs=1e-9)
    assert surface_topology(*h.shell)["closed"] and surface_topology(*h.cavity)["components"] == 1


def test_cut_through_vertices_makes_no_sliver():
    V, T = ball_grid(4)  # vertex layers lie exactly on z = 0
    mesh = LevelCutMesh(V, V, T)
    assert mesh.cut(V[:, 2], 0.0, above=1, below=0) == 0
    assert mesh.region_volume(1) == pytest.approx(mesh.region_volume(0), rel=1e-12)


def _area(V, F):
    P = V[F]
    return 0.5 * np.linalg.norm(np.cross(P[:, 1] - P[:, 0], P[:, 2] - P[:, 0]), axis=1).sum()


# --------------------------------------------------------------------------------------------------
# partition
def test_plain_octants_of_an_octant_symmetric_ellipsoid_are_exact():
    B, T = symmetric_ball_grid(4)
    part = equal_volume_partition(B @ ELLIPSOID, T, B, balance=False)
    np.testing.assert_allclose(part.volumes, 1 / 8, rtol=1e-12)


def test_balanced_octants_are_equal_where_plain_ones_are_not():
    V, T = ball_grid(6)  # Kuhn tets are not octant-symmetric: the plain octants differ a little
    solid = V @ ELLIPSOID + 0.15 * np.sin(3 * V)  # and a non-linear solid: the map is not volume-preserving
    plain = equal_volume_partition(solid, T, V, balance=False)
    balanced = equal_volume_partition(solid, T, V)
    assert plain.volume_sd > 1e-4
    assert balanced.volume_sd < 1e-12
    for result in (plain, balanced):
        assert result.volume_total == pytest.approx(1.0, abs=1e-12)
        for Vs, Fs in result.surfaces:
            top = surface_topology(Vs, Fs)
            assert top["closed"] and top["components"] == 1 and top["euler"] == 2
        assert sum(len(Tp) for _, Tp in result.solids) >= len(T)


@pytest.mark.parametrize("scheme,parts", [("slabs", 5), ("sectors", 2), ("sectors", 3), ("sectors", 6),
                                          ("slabs", 1)])
def test_slabs_and_sectors_have_equal_volumes_and_lie_in_their_region(scheme, parts):
    V, T = ball_grid(6)
    solid = V @ ELLIPSOID
    result = equal_volume_partition(solid, T, V, parts=parts, scheme=scheme, axis="y")
    np.testing.assert_allclose(result.volumes, 1 / parts, atol=1e-12)
    for Vs, Fs in result.surfaces:
        assert surface_topology(Vs, Fs)["closed"]
    if scheme == "slabs" and parts > 1:
        # the parts are stacked along y in the ball, hence in the solid (a linear map)
        tops = [Vs[:, 1].max() for Vs, _ in result.surfaces]
        assert np.all(np.diff(tops) > 0)


def test_inward_oriented_tets_give_outward_parts():
    # every tet negatively oriented (consistent, only inward): the parts still face outward
    V, T = ball_grid(5)
    flipped = T[:, [0, 2, 1, 3]]
    part = equal_volume_partition(V @ ELLIPSOID, flipped, V)
    assert part.volume_sd < 1e-12
    from meshparam.geometry import signed_volume

    for Vs, Fs in part.surfaces:
        assert surface_topology(Vs, Fs)["closed"] and signed_volume(Vs, Fs) > 0
    shell = hollow_shell(V, flipped, V, capacity=0.5)
    assert shell.capacity == pytest.approx(0.5, abs=1e-12) and signed_volume(*shell.shell) > 0


def test_partition_rejects_bad_parameters():
    V, T = ball_grid(2)
    for kwargs in ({"parts": 0, "scheme": "slabs"}, {"parts": 3}, {"parts": 2.5, "scheme": "slabs"},
                   {"scheme": "spiral"}, {"axis": "w", "scheme": "slabs", "parts": 2}):
        with pytest.raises(ParameterError) as err:
            equal_volume_partition(V, T, V, **kwargs)
        assert err.value.exit_code == 2
        assert err.value.option in kwargs


def test_partition_rejects_a_map_with_inverted_tets():
    V, T = ball_grid(3)
    U = V.copy()
    inner = np.flatnonzero(np.linalg.norm(V, axis=1) < 0.9)[0]
    U[inner] = -U[inner] * 3 + 0.4  # fling an interior vertex across its neighbours
    with pytest.raises(MeshValidationError) as err:
        equal_volume_partition(V, T, U)
    assert err.value.defect == "map_not_bijective"
    assert "inverted" in str(err.value)


# --------------------------------------------------------------------------------------------------
# hollow
def test_hollow_ball_has_the_requested_capacity_and_the_analytic_thickness():
    B, T = symmetric_ball_grid(6)
    h = hollow_shell(B, T, B, capacity=0.5)
    assert h.capacity == pytest.approx(0.5, abs=1e-12)
    # the wall of a ball hollowed to half its volume is 1 - 0.5^(1/3) thick (up to the mesh's facets)
    expected = 1 - 0.5 ** (1 / 3)
    assert h.thickness["median"] == pytest.approx(expected, rel=0.08)
    assert h.thickness["max"] - h.thickness["min"] < 0.35 * expected
    top = surface_topology(*h.shell)
    assert top["closed"] and top["components"] == 2 and top["euler"] == 4
    cav = surface_topology(*h.cavity)
    assert cav["closed"] and cav["components"] == 1 and cav["euler"] == 2
    assert not check_surface(*h.cavity)


def test_hollow_ellipsoid_wall_scales_with_the_semi_axes():
    B, T = symmetric_ball_grid(6)
    h = hollow_shell(B @ ELLIPSOID, T, B, capacity=0.63)
    assert h.capacity == pytest.approx(0.63, abs=1e-12)
    r = h.radius
    # a linear map: the wall along each axis is a_i (1 - r); the thinnest is along the shortest axis
    assert h.min_thickness == pytest.approx(0.5 * (1 - r), rel=0.15)
    # every wall is thicker than the shortest axis' and thinner than the longest axis' a_i (1 - r)
    assert 0.5 * (1 - r) * 0.85 < h.thickness["median"] < h.thickness["max"] < 2.0 * (1 - r)
    shell_volume = np.abs(tet_volumes(*h.shell_solid)).sum()
    assert shell_volume == pytest.approx((1 - 0.63) * h.volume, rel=1e-12)


def test_plain_hollow_uses_the_radius_cube_root_of_the_capacity():
    B, T = symmetric_ball_grid(4)
    h = hollow_shell(B, T, B, capacity=0.63, balance=False)
    assert h.radius == pytest.approx(0.63 ** (1 / 3), rel=1e-14)
    assert h.capacity != pytest.approx(0.63, abs=1e-6)  # the facets make the PL sphere's inside smaller
    assert abs(h.capacity - 0.63) < 0.05


def test_hollow_by_thickness_keeps_the_wall():
    B, T = symmetric_ball_grid(4)
    h = hollow_shell(B @ ELLIPSOID, T, B, thickness=0.1)
    assert h.min_thickness >= 0.1
    assert h.min_thickness < 0.1 * 1.05
    assert 0.3 < h.capacity < 0.95


def test_hollow_rejects_bad_parameters():
    V, T = ball_grid(2)
    for kwargs in ({"capacity": 0.0}, {"capacity": 1.0}, {"capacity": 1.5}, {"capacity": -0.2},
                   {"capacity": 0.5, "thickness": 0.1}, {"thickness": -1.0}, {"thickness": 10.0}):
        with pytest.raises(ParameterError) as err:
            hollow_shell(V, T, V, **kwargs)
        assert err.value.option in kwargs


# --------------------------------------------------------------------------------------------------
# a real solid, its real VSEM map
@pytest.fixture(scope="module")
def spot():
    V, T = shared_tet("spot_tet.mesh")
    from meshparam.maps.ball import ball_volume_preserving_map

    T = validate_tet_mesh(V, T).T
    return V, T, ball_volume_preserving_map(V, T)


def test_spot_octants_each_hold_an_eighth(spot):
    V, T, U = spot
    balanced = equal_volume_partition(V, T, U)
    assert balanced.volume_sd <= 1e-4
    np.testing.assert_allclose(balanced.volumes, 1 / 8, atol=1e-9)
    total = np.abs(tet_volumes(V, T)).sum()
    assert sum(np.abs(tet_volumes(*s)).sum() for s in balanced.solids) == pytest.approx(total, rel=1e-3)
    for Vs, Fs in balanced.surfaces:
        assert surface_topology(Vs, Fs)["closed"]
    plain = equal_volume_partition(V, T, U, balance=False)
    # the paper's plain cut measures the map's volume distortion: small, but not round-off
    assert 1e-6 < plain.volume_sd < 2e-3


def test_spot_shell_is_printable(spot):
    import pymeshlab

    V, T, U = spot
    h = hollow_shell(V, T, U, capacity=0.63)
    assert abs(h.capacity - 0.63) <= 0.01 * 0.63
    assert h.min_thickness > 0
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(*h.shell))
    measures = ms.get_topological_measures()
    assert measures["boundary_edges"] == 0 and measures["is_mesh_two_manifold"]
    ms.compute_selection_by_self_intersections_per_face()
    assert ms.current_mesh().selected_face_number() == 0
    volume = ms.get_geometric_measures()["mesh_volume"]
    assert volume == pytest.approx((1 - 0.63) * np.abs(tet_volumes(V, T)).sum(), rel=1e-9)


def test_pockets_of_the_level_set_join_the_region_around_them():
    from meshparam.apps.hollow import _absorb_pockets

    V, T = cube_grid(10)
    mesh = LevelCutMesh(V, V, T)
    c = V[T].mean(axis=1)
    r = np.linalg.norm(c - 0.5, axis=1)
    labels = np.where(r < 0.35, 0, 1)  # a cavity in the middle
    pocket = int(np.argmax(np.linalg.norm(c - 0.05, axis=1) < 0.05))  # one cavity tet in a corner
    island = int(np.argmin(r))  # one shell tet in the middle of the cavity
    labels[pocket], labels[island] = 0, 1
    mesh.labels = labels.copy()
    assert surface_topology(*mesh.region_surface(0))["components"] == 3  # cavity, pocket, island's wall
    changed = _absorb_pockets(mesh)
    assert changed == 2 and mesh.labels[pocket] == 1 and mesh.labels[island] == 0
    expect = np.where(r < 0.35, 0, 1)
    np.testing.assert_array_equal(mesh.labels, expect)
    assert surface_topology(*mesh.region_surface(0))["components"] == 1


def test_exploded_view_moves_every_part_the_same_distance_outwards():
    from meshparam.apps.pictures import explode_offsets

    V, F = icosphere(2)
    parts = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            keep = ((np.sign(V[F].mean(axis=1)[:, 0]) == sx) & (np.sign(V[F].mean(axis=1)[:, 1]) == sy))
            parts.append((V, F[keep]))  # the vertex array is shared; the centroid is of the used faces'
    parts = [(V[np.unique(Fp)], Fp) for _, Fp in parts]
    moves = explode_offsets(parts, 0.9)
    radius = np.linalg.norm(np.vstack([P for P, _ in parts]) - np.vstack([P for P, _ in parts]).mean(axis=0),
                            axis=1).max()
    for (P, _), m in zip(parts, moves):
        assert np.linalg.norm(m) == pytest.approx(0.9 * radius)
        assert m @ (P.mean(axis=0)) > 0  # outwards

"""Tests of meshparam.solid.validation: shared meshes accepted with their figures, each defect named."""
from __future__ import annotations

import pickle

import numpy as np
import pytest
from tetmeshes import ball_grid, cube_grid, shared_tet, single_tet, two_tets

from meshparam.errors import MeshParamError, MeshValidationError
from meshparam.solid.laplacian import tet_dihedral_angles, tet_volumes
from meshparam.solid.validation import (
    TET_DEFECTS,
    TET_FACES,
    TetMeshInfo,
    boundary_faces,
    check_tet_mesh,
    validate_tet_mesh,
)


def defects_of(V, T, **kw):
    return [d for d, _ in check_tet_mesh(V, T, **kw)]


def rejected(V, T, defect, match=None, **kw):
    with pytest.raises(MeshValidationError) as err:
        validate_tet_mesh(V, T, name="bad", **kw)
    assert err.value.defect == defect, err.value
    assert err.value.mesh == "bad"
    if match:
        assert any(defect == d and __import__("re").search(match, t) for d, t in err.value.defects), err.value
    return err.value


def canonical(F):
    """Oriented triangles rotated to start at their smallest index, rows sorted (orientation kept)."""
    F = np.asarray(F)
    r = np.argmin(F, axis=1)
    G = np.stack([F[np.arange(len(F)), (r + j) % 3] for j in range(3)], axis=1)
    return G[np.lexsort(G.T[::-1])]


# ---------------------------------------------------------------------------- valid meshes
def test_single_tet_analytic_figures():
    V, T = single_tet()
    info = validate_tet_mesh(V, T)
    assert isinstance(info, TetMeshInfo)
    assert (info.n_vertices, info.n_tets, info.n_boundary_faces, info.n_boundary_vertices,
            info.n_interior_vertices) == (4, 1, 4, 4, 0)
    assert (info.boundary_genus, info.boundary_components, info.flipped_tets) == (0, 1, 0)
    assert info.volume == pytest.approx(1 / 6)
    assert info.min_dihedral_deg == pytest.approx(np.degrees(np.arccos(1 / np.sqrt(3))))  # 54.7356
    assert np.array_equal(info.T, T)


def test_spot_tet_figures():
    V, T = shared_tet("spot_tet.mesh")
    info = validate_tet_mesh(V, T, name="spot_tet.mesh")
    assert (info.n_vertices, info.n_tets) == (2304, 8103)
    assert (info.n_boundary_vertices, info.n_boundary_faces) == (1661, 3318)
    assert info.n_interior_vertices == 2304 - 1661
    assert (info.boundary_genus, info.boundary_components, info.flipped_tets) == (0, 1, 0)
    assert info.volume == pytest.approx(0.6775, abs=1e-4)
    assert info.min_dihedral_deg == pytest.approx(12.36, abs=0.01)


def test_octopus_low_tet_figures():
    V, T = shared_tet("octopus_low_tet.mesh")
    info = validate_tet_mesh(V, T)
    assert (info.n_vertices, info.n_tets) == (452, 1140)
    assert (info.n_boundary_vertices, info.n_boundary_faces, info.n_interior_vertices) == (451, 898, 1)
    assert (info.boundary_genus, info.boundary_components) == (0, 1)
    assert info.volume == pytest.approx(0.009136, abs=1e-6)
    assert info.min_dihedral_deg == pytest.approx(0.84, abs=0.01)


@pytest.mark.parametrize("name", ["spot_tet.mesh", "octopus_low_tet.mesh"])
def test_boundary_faces_match_libigl_with_orientation(name):
    import igl

    V, T = shared_tet(name)
    F = boundary_faces(T)
    Fi, J, K = igl.boundary_facets(T)
    # same triangles with the same cyclic orientation (libigl may start the cycle elsewhere)
    assert np.array_equal(canonical(F), canonical(Fi))
    # outward: the closed boundary encloses the solid's volume with a positive sign
    P = V[F]
    enclosed = np.einsum("ij,ij->", P[:, 0], np.cross(P[:, 1], P[:, 2])) / 6
    assert enclosed == pytest.approx(tet_volumes(V, T).sum(), rel=1e-9)
    # libigl's K is the corner across from the facet: the facets are our TET_FACES of tets J
    assert np.array_equal(canonical(T[J[:, None], TET_FACES[K]]), canonical(Fi))


def test_dihedral_angles_match_libigl():
    import igl

    V, T = shared_tet("octopus_low_tet.mesh")
    theta = tet_dihedral_angles(V, T)
    assert np.abs(theta - igl.dihedral_angles(V, T)[0]).max() < 1e-6


def test_cube_grid_and_ball_validate():
    V, T = cube_grid(4)
    info = validate_tet_mesh(V, T)
    assert info.n_tets == 6 * 64 and info.n_interior_vertices == 27
    assert info.n_boundary_faces == 6 * 16 * 2 and info.volume == pytest.approx(1.0)
    assert info.min_dihedral_deg == pytest.approx(45.0)
    U, T = ball_grid(8)
    assert np.all(tet_volumes(U, T) > 0)  # the radial map kept every orientation
    info = validate_tet_mesh(U, T)
    bv = np.unique(info.boundary_faces)
    assert np.abs(np.linalg.norm(U[bv], axis=1) - 1).max() < 1e-15
    assert info.n_interior_vertices == 7 ** 3 and info.boundary_genus == 0
    assert 0.9 * 4 / 3 * np.pi < info.volume < 4 / 3 * np.pi


# ---------------------------------------------------------------------------- defects
def test_two_disjoint_tets_are_two_components():
    V, T = single_tet()
    V2 = np.vstack([V, V + 5.0])
    T2 = np.vstack([T, T + 4])
    err = rejected(V2, T2, "components", r"2 connected components.*tets per component: 1, 1")
    assert [d for d, _ in err.defects] == ["components"]  # boundary checks skipped


def test_tets_sharing_only_a_vertex_are_two_components():
    V, T = single_tet()
    V2 = np.vstack([V, -V[1:]])
    T2 = np.array([[0, 1, 2, 3], [0, 4, 6, 5]])
    assert np.all(tet_volumes(V2, T2) > 0)
    rejected(V2, T2, "components")


def test_flipped_tet_rejected_and_fixed():
    V, T = cube_grid(2)
    T = T.copy()
    T[5] = T[5][[1, 0, 2, 3]]
    T[11] = T[11][[0, 1, 3, 2]]
    rejected(V, T, "inconsistent_orientation", r"2 of 48 tets negatively oriented.*first: tet 5")
    info = validate_tet_mesh(V, T, fix_orientation=True)
    assert info.flipped_tets == 2
    assert np.all(tet_volumes(V, info.T) > 0)
    assert np.array_equal(np.sort(info.T, axis=1), np.sort(T, axis=1))  # same tets, same rows
    assert info.n_boundary_faces == 48 and info.boundary_genus == 0


def test_all_negative_mesh_flipped_and_reported():
    V, T = cube_grid(2)
    Tn = T[:, [0, 2, 1, 3]]
    assert check_tet_mesh(V, Tn) == []
    info = validate_tet_mesh(V, Tn)
    assert info.flipped_tets == len(T)
    assert np.all(tet_volumes(V, info.T) > 0)
    assert info.volume == pytest.approx(1.0)
    # boundary outward after the flip
    P = V[info.boundary_faces]
    assert np.einsum("ij,ij->", P[:, 0], np.cross(P[:, 1], P[:, 2])) / 6 == pytest.approx(1.0)


def test_duplicate_tet():
    V, T = cube_grid(1)
    T2 = np.vstack([T, T[3][[2, 0, 1, 3]]])
    err = rejected(V, T2, "duplicate_tets", r"1 tet repeats.*tet 6 repeats tet 3")
    assert err.defects[0][0] == "duplicate_tets"


def test_nan_vertex():
    V, T = cube_grid(1)
    V = V.copy()
    V[4, 1] = np.nan
    rejected(V, T, "non_finite", r"1 vertex with non-finite coordinates \(first: vertex 4")


def test_index_out_of_range():
    V, T = cube_grid(1)
    T = T.copy()
    T[2, 3] = 99
    err = rejected(V, T, "index_out_of_range", r"tet 2 has index 99")
    assert len(err.defects) == 1


def test_zero_volume_tet():
    V, T = two_tets()
    V = V.copy()
    V[4] = [0.3, 0.3, 0.0]  # apex of tet 1 in the plane of its base
    rejected(V, T, "degenerate_tets", r"1 tet with zero volume.*first: tet 1")


def test_repeated_vertex_tet():
    V, T = two_tets()
    T = np.vstack([T, [[0, 1, 1, 3]]])
    rejected(V, T, "degenerate_tets", r"1 with a repeated vertex")


def test_degenerate_tolerance_is_relative():
    V, T = cube_grid(2)
    assert check_tet_mesh(V * 1e-6, T) == []
    assert check_tet_mesh(V * 1e6, T) == []


def test_face_shared_by_three_tets():
    V, T = two_tets()
    V = np.vstack([V, [[-0.2, 0.6, -0.5]]])
    T = np.vstack([T, [[0, 2, 1, 5]]])
    assert np.all(tet_volumes(V, T) > 0)
    err = rejected(V, T, "non_manifold_face", r"1 triangle shared by more than 2 tets \(first: face \(0, 1, 2\) in 3 tets")
    assert "boundary_genus" not in [d for d, _ in err.defects]


def test_cube_with_cavity_has_two_boundary_components():
    cells = np.ones((3, 3, 3), bool)
    cells[1, 1, 1] = False
    V, T = cube_grid(3, cells=cells)
    err = rejected(V, T, "boundary_components", r"2 boundary components \(interior cavity\?\).*108, 12")
    assert [d for d, _ in err.defects] == ["boundary_components"]


def test_ring_of_cells_has_boundary_genus_one():
    cells = np.ones((3, 3, 1), bool)
    cells[1, 1, 0] = False
    V, T = cube_grid(3, 3, 1, cells=cells)
    rejected(V, T, "boundary_genus", r"boundary genus 1, expected 0 \(Euler characteristic 0\)")


def test_cells_meeting_along_an_edge_are_not_manifold():
    cells = np.ones((3, 3, 1), bool)
    cells[1, 1, 0] = False
    cells[0, 0, 0] = False  # cells (1, 0) and (0, 1) now meet only along the edge x = y = 1
    V, T = cube_grid(3, 3, 1, cells=cells)
    err = rejected(V, T, "boundary_not_manifold", r"edges? shared by more than 2 faces \(first: edge \(\d+, \d+\) shared by 4 faces")
    assert "boundary_genus" not in [d for d, _ in err.defects]


def test_cells_meeting_at_a_vertex_pinch_the_boundary():
    # cells A = (1, 1, 1) and B = (2, 2, 2) touch only at the grid vertex (2, 2, 2); a snake of cells
    # that avoids that vertex joins them through faces, so the solid is one component
    cells = np.zeros((4, 4, 4), bool)
    for c in [(1, 1, 1), (1, 1, 0), (2, 1, 0), (3, 1, 0), (3, 2, 0), (3, 2, 1), (3, 2, 2), (2, 2, 2)]:
        cells[c] = True
    V, T = cube_grid(4, cells=cells)
    err = rejected(V, T, "boundary_not_manifold", r"^1 pinched vertex whose faces form more than one fan \(first: vertex \d+, 2 fans")
    assert [d for d, _ in err.defects] == ["boundary_not_manifold"]
    v = int(err.detail.split("first: vertex ")[1].split(",")[0])
    assert np.allclose(V[v], [0.5, 0.5, 0.5])


def test_unreferenced_vertex():
    V, T = cube_grid(2)
    V2 = np.vstack([V, [[5.0, 5.0, 5.0]]])
    rejected(V2, T, "unreferenced_vertices", r"1 vertex referenced by no tet \(first: vertex 27\)")


def test_empty_and_bad_shapes():
    rejected(np.zeros((0, 3)), np.zeros((0, 4), int), "empty")
    rejected(np.zeros((4, 3)), np.zeros((0, 4), int), "empty", r"4 vertices and 0 tets")
    with pytest.raises(MeshParamError, match=r"T must have shape \(k, 4\)"):
        validate_tet_mesh(np.zeros((4, 3)), [[0, 1, 2]])
    with pytest.raises(MeshParamError, match=r"V must have shape \(n, 3\)"):
        validate_tet_mesh(np.zeros((4, 2)), [[0, 1, 2, 3]])
    with pytest.raises(MeshParamError, match="integer vertex indices"):
        validate_tet_mesh(np.zeros((4, 3)), [[0, 1, 2, 3.5]])


def test_all_defects_listed_most_fundamental_first():
    V, T = cube_grid(2)
    V = np.vstack([V, [[9.0, 9, 9]]])
    T = T.copy()
    T[0] = T[0][[1, 0, 2, 3]]
    T = np.vstack([T, T[7]])
    err = rejected(V, T, "duplicate_tets")
    kinds = [d for d, _ in err.defects]
    assert kinds[:3] == ["duplicate_tets", "inconsistent_orientation", "unreferenced_vertices"]
    assert kinds == sorted(kinds, key=TET_DEFECTS.index)
    assert "also: inconsistent_orientation" in str(err)


def test_error_pickles_with_its_defects():
    cells = np.ones((3, 3, 3), bool)
    cells[1, 1, 1] = False
    V, T = cube_grid(3, cells=cells)
    err = rejected(V, T, "boundary_components")
    back = pickle.loads(pickle.dumps(err))
    assert back.defects == err.defects and str(back) == str(err)


def test_defect_order_is_the_documented_one():
    import meshparam.solid.validation as tv

    doc = tv.__doc__.split("most fundamental first")[1]
    names = [w.strip("`,. \n()") for w in doc.split("``")[1::2]]
    assert tuple(names[:len(TET_DEFECTS)]) == TET_DEFECTS


def test_face_owner_tets_find_the_tet_of_each_face_in_any_order():
    from meshparam.solid.validation import TET_FACES, boundary_faces, face_owner_tets

    _, T = ball_grid(4)
    Fb = boundary_faces(T)
    owner = face_owner_tets(T, Fb[:, ::-1])  # reversed: the order does not matter
    assert (owner >= 0).all()
    for f, t in zip(Fb, owner):
        assert sorted(f) in [sorted(T[t][k]) for k in TET_FACES]
    assert face_owner_tets(T, np.array([[0, 0, 0]]))[0] == -1  # not a face of any tet

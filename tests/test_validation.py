"""Tests of meshparam.surface.validation: analytic cases built here, the real meshes, libigl cross-checks."""
from __future__ import annotations

from pathlib import Path

import igl
import numpy as np
import pytest
import scipy.sparse as sp
from conftest import MESHES, icosphere, needs_meshes
from scipy.sparse.csgraph import connected_components

from meshparam.errors import MeshParamError, MeshValidationError
from meshparam.surface.io import read_surface
from meshparam.surface.validation import DEFECTS, SurfaceInfo, check_surface, graph_components, validate_surface


# ---------------------------------------------------------------------------- meshes built here
def octahedron():
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                  [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]], dtype=np.int64)
    return V, F


def icosahedron():
    return icosphere(0)


def tetrahedron(offset=(0.0, 0.0, 0.0), first=0):
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=float) + offset
    F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]], dtype=np.int64) + first
    return V, F


def torus(n=8, m=6, R=2.0, r=0.5):
    u, v = np.meshgrid(np.arange(n) * 2 * np.pi / n, np.arange(m) * 2 * np.pi / m, indexing="ij")
    V = np.c_[((R + r * np.cos(v)) * np.cos(u)).ravel(), ((R + r * np.cos(v)) * np.sin(u)).ravel(),
              (r * np.sin(v)).ravel()]
    idx = lambda i, j: (i % n) * m + (j % m)  # noqa: E731
    F = []
    for i in range(n):
        for j in range(m):
            a, b, c, d = idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)
            F += [[a, b, c], [a, c, d]]
    return V, np.array(F, dtype=np.int64)


def defects_of(V, F):
    return [d for d, _ in check_surface(V, F)]


def rejected(V, F, name="mesh"):
    with pytest.raises(MeshValidationError) as info:
        validate_surface(V, F, name=name)
    return info.value


# ---------------------------------------------------------------------------- valid surfaces
def test_octahedron_analytic_figures():
    V, F = octahedron()
    info = validate_surface(V, F)
    assert isinstance(info, SurfaceInfo)
    assert (info.n_vertices, info.n_faces, info.n_edges) == (6, 8, 12)
    assert info.euler_characteristic == 2 and info.genus == 0 and info.components == 1
    assert info.orientation == 1
    assert info.signed_volume == pytest.approx(4 / 3)
    assert info.area == pytest.approx(4 * np.sqrt(3))
    assert info.min_angle_deg == pytest.approx(60.0)
    assert check_surface(V, F) == []
    with pytest.raises(AttributeError):
        info.genus = 3  # frozen


def test_icosahedron_valid_and_inward_orientation_detected():
    V, F = icosahedron()
    out = validate_surface(V, F)
    assert out.orientation == 1 and out.n_edges == 30
    inward = validate_surface(V, F[:, ::-1])
    assert inward.orientation == -1
    assert inward.signed_volume == pytest.approx(-out.signed_volume)
    a = np.linalg.norm(V[0] - V[1])  # edge length of the icosahedron
    assert out.signed_volume == pytest.approx(5 * (3 + 5 ** 0.5) / 12 * a ** 3)


def test_sliver_is_accepted_not_degenerate():
    V = np.array([[0, 0, 0], [1, 0, 0], [0.5, 1e-5, 0], [0.5, 0.3, 1.0]])
    F = np.array([[0, 2, 1], [0, 1, 3], [1, 2, 3], [2, 0, 3]])
    info = validate_surface(V, F)
    assert info.min_angle_deg < 0.01


def test_float_integral_faces_accepted_and_non_integral_rejected():
    V, F = octahedron()
    assert validate_surface(V, F.astype(float)).n_faces == 8
    with pytest.raises(MeshParamError, match="integer"):
        validate_surface(V, F + 0.5)
    with pytest.raises(MeshParamError, match=r"\(n, 3\)"):
        validate_surface(V[:, :2], F)


# ---------------------------------------------------------------------------- one defect each
def test_removed_face_is_open_boundary():
    V, F = icosahedron()
    err = rejected(V, F[1:], name="holey")
    assert err.defect == "open_boundary" and err.mesh == "holey" and err.exit_code == 3
    assert "1 boundary loop (3 boundary edges)" in err.detail
    assert "genus" not in [d for d, _ in err.defects]  # skipped on an open mesh
    assert str(err).startswith("holey: open_boundary: 1 boundary loop")


def test_two_boundary_loops_counted():
    V, F = icosahedron()
    far = [k for k, f in enumerate(F) if not set(f) & set(F[0])]
    assert defects_of(V, np.delete(F, [0, far[0]], axis=0)) == ["open_boundary"]
    assert "2 boundary loops (6 boundary edges)" in check_surface(V, np.delete(F, [0, far[0]], axis=0))[0][1]


def test_two_disjoint_tetrahedra_are_two_components():
    V1, F1 = tetrahedron()
    V2, F2 = tetrahedron(offset=(5, 0, 0), first=4)
    err = rejected(np.vstack([V1, V2]), np.vstack([F1, F2]))
    assert err.defect == "components"
    assert "2 connected components, expected 1" in err.detail
    assert [d for d, _ in err.defects] == ["components"]


def test_flipped_face_is_inconsistent_orientation():
    V, F = octahedron()
    F[3] = F[3][::-1]
    err = rejected(V, F)
    assert err.defect == "inconsistent_orientation"
    assert err.detail.startswith("3 edges traversed in the same direction")
    assert "face" in err.detail and "3" in err.detail


def test_nan_coordinate_is_non_finite():
    V, F = octahedron()
    V[2, 1] = np.nan
    V[4, 0] = np.inf
    err = rejected(V, F)
    assert err.defect == "non_finite"
    assert err.detail == "2 vertices have non-finite coordinates (first: vertex 2)"


def test_index_99_is_out_of_range():
    V, F = octahedron()
    F[5, 1] = 99
    err = rejected(V, F)
    assert err.defect == "index_out_of_range"
    assert "face 5 has index 99" in err.detail and "[0, 5]" in err.detail
    F[5, 1] = -1
    assert "index -1" in rejected(V, F).detail


def test_repeated_face_is_duplicate():
    V, F = octahedron()
    F2 = np.vstack([F, F[4][[1, 2, 0]]])
    err = rejected(V, F2)
    assert err.defect == "duplicate_faces"
    assert "face 8 repeats face 4" in err.detail
    kinds = [d for d, _ in err.defects]
    assert "non_manifold_edge" in kinds  # the copy puts a third face on each of its edges


def test_zero_area_face_is_degenerate():
    V, F = octahedron()
    V = np.vstack([V, [[0.0, 0.0, 0.0]]])  # midpoint of vertices 0 and 1
    err = rejected(V, np.vstack([F, [[0, 6, 1]]]))
    assert err.defect == "degenerate_faces"
    assert "1 face with zero area" in err.detail and "face 8" in err.detail
    V, F = octahedron()
    err = rejected(V, np.vstack([F, [[0, 0, 1]]]))
    assert err.defect == "degenerate_faces" and "repeated vertex" in err.detail


def test_degenerate_tolerance_is_relative():
    V, F = octahedron()
    for scale in (1e-9, 1e9):  # units do not matter
        assert validate_surface(V * scale, F).n_faces == 8
    W = V.copy()
    W[4] = [0.5, 0.5, 1e-17]  # face (0, 2, 4) collapses onto its edge (0, 2)
    assert "degenerate_faces" in defects_of(W, F)


def test_extra_vertex_is_unreferenced():
    V, F = octahedron()
    err = rejected(np.vstack([V, [[3.0, 3.0, 3.0]]]), F)
    assert err.defect == "unreferenced_vertices"
    assert err.detail == "1 vertex referenced by no face (first: vertex 6)"


def test_torus_has_genus_one():
    V, F = torus()
    err = rejected(V, F)
    assert err.defect == "genus"
    assert err.detail.startswith("genus 1, expected 0")
    assert "Euler characteristic 0" in err.detail


def test_tetrahedra_sharing_a_vertex_are_a_pinch():
    V1, F1 = tetrahedron()
    V2, F2 = tetrahedron(offset=(0.0, 0.0, 1.0))  # its vertex 0 sits on vertex 3 of the first
    V = np.vstack([V1, V2[1:]])
    F = np.vstack([F1, np.array([3, 4, 5, 6])[F2]])  # weld: second tetrahedron's vertex 0 -> 3
    err = rejected(V, F)
    assert err.defect == "non_manifold_vertex"
    assert "vertex 3, 2 fans" in err.detail
    kinds = [d for d, _ in err.defects]
    assert "components" not in kinds and "genus" not in kinds and "non_manifold_edge" not in kinds
    assert np.flatnonzero(~igl.is_vertex_manifold(F).astype(bool)).tolist() == [3]


def test_three_faces_on_one_edge():
    V, F = tetrahedron()
    V = np.vstack([V, [[1.0, 1.0, -1.0]]])
    err = rejected(V, np.vstack([F, [[0, 1, 4]]]))
    assert err.defect == "non_manifold_edge"
    assert "edge (0, 1) shared by 3 faces" in err.detail
    assert err.detail.startswith("1 edge shared by more than 2 faces")


def test_bad_shapes_and_empty():
    V, F = octahedron()
    assert rejected(V, np.hstack([F, F[:, :1]])).defect == "non_triangle_faces"
    assert rejected(V, np.zeros((0, 3), dtype=int)).defect == "empty"
    assert rejected(np.zeros((0, 3)), F).defect == "empty"


# ---------------------------------------------------------------------------- reporting
def test_all_defects_listed_most_fundamental_first():
    V, F = icosahedron()
    V = np.vstack([V, [[9.0, 9.0, 9.0]], [[8.0, 8.0, 8.0]]])
    err = rejected(V, F[1:], name="bad_x.obj")
    assert err.defect == "open_boundary"
    assert [d for d, _ in err.defects] == ["open_boundary", "unreferenced_vertices"]
    assert err.defects == check_surface(V, F[1:])
    assert str(err) == ("bad_x.obj: open_boundary: 1 boundary loop (3 boundary edges); also: "
                        "unreferenced_vertices: 2 vertices referenced by no face (first: vertex 12)")


def test_error_pickles_with_its_defects():
    import pickle

    V, F = icosahedron()
    err = rejected(np.vstack([V, [[9.0, 9.0, 9.0]]]), F[1:], name="m.obj")
    copy = pickle.loads(pickle.dumps(err))
    assert type(copy) is MeshValidationError and str(copy) == str(err)
    assert copy.defects == err.defects and copy.defect == "open_boundary" and copy.mesh == "m.obj"


def test_defect_order_is_the_documented_one():
    assert DEFECTS.index("empty") == 0 and DEFECTS[-1] == "genus"
    V, F = octahedron()
    V[0, 0] = np.nan
    F = np.vstack([F, F[:1], [[1, 1, 2]]])
    kinds = defects_of(np.vstack([V, [[0, 0, 0]]]), F)
    assert kinds == sorted(kinds, key=DEFECTS.index)
    assert kinds[:3] == ["non_finite", "degenerate_faces", "duplicate_faces"]
    assert "unreferenced_vertices" in kinds


# ---------------------------------------------------------------------------- real meshes
CLEAN = {  # MANIFEST.md: #V, #F
    "knight_1k.off": (502, 1000),
    "bumpy_sphere_2k.off": (1250, 2496),
    "spot.obj": (2930, 5856),
    "bunny_7k.off": (3485, 6966),
    "fandisk.obj": (6475, 12946),
    "max_planck_18k.obj": (9002, 18000),
    "david_head_21k.obj": (10671, 21338),
    "brain_25k.obj": (12502, 25000),
    "bimba_50k.obj": (25002, 50000),
    "bulldog_100k.obj": (49797, 99590),
    "lion_100k.obj": (50002, 100000),
}


@needs_meshes
@pytest.mark.parametrize("name", sorted(CLEAN))
def test_clean_meshes_validate(name):
    V, F = read_surface(MESHES / name)
    info = validate_surface(V, F, name=name)
    assert (info.n_vertices, info.n_faces) == CLEAN[name]
    assert info.genus == 0 and info.euler_characteristic == 2 and info.components == 1
    assert info.orientation == 1 and info.signed_volume > 0
    assert info.n_edges == 3 * info.n_faces // 2
    assert 0 < info.min_angle_deg < 60


@needs_meshes
def test_fertility_genus_4():
    V, F = read_surface(MESHES / "bad_fertility_genus4.off")
    err = rejected(V, F, name="bad_fertility_genus4.off")
    assert err.defect == "genus"
    assert "genus 4, expected 0" in str(err) and "Euler characteristic -6" in err.detail
    assert len(err.defects) == 1


@needs_meshes
def test_cow_pinched_vertex_253():
    V, F = read_surface(MESHES / "bad_cow_pinched_vertex.obj")
    err = rejected(V, F, name="bad_cow_pinched_vertex.obj")
    assert err.defect == "non_manifold_vertex"
    assert "vertex 253, 2 fans" in err.detail
    assert "open_boundary" not in [d for d, _ in err.defects]  # every edge has 2 faces
    assert np.flatnonzero(~igl.is_vertex_manifold(F).astype(bool)).tolist() == [253]


@needs_meshes
def test_bunny_scan_holes():
    V, F = read_surface(MESHES / "bad_bunny_scan_holes.obj")
    err = rejected(V, F, name="bad_bunny_scan_holes.obj")
    assert err.defect == "open_boundary"
    assert err.detail.startswith("5 boundary loops")
    assert len(igl.boundary_loop_all(F)) == 5
    details = dict(err.defects)
    assert details["unreferenced_vertices"].startswith("1113 vertices referenced by no face")
    assert "also: unreferenced_vertices: 1113" in str(err)
    assert "genus" not in details


def _read_obj_fan_triangulated(path):
    V, F = [], []
    for line in Path(path).read_text().splitlines():
        tok = line.split()
        if tok and tok[0] == "v":
            V.append([float(x) for x in tok[1:4]])
        elif tok and tok[0] == "f":
            idx = [int(t.split("/")[0]) - 1 for t in tok[1:]]
            F += [[idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1)]
    return np.array(V), np.array(F)


@needs_meshes
def test_suzanne_after_fan_triangulation():
    V, F = _read_obj_fan_triangulated(MESHES / "bad_suzanne_multi_defect.obj")
    assert V.shape == (507, 3) and F.shape == (968, 3)
    found = dict(check_surface(V, F))
    for kind in ("open_boundary", "non_manifold_edge", "duplicate_faces", "components",
                 "inconsistent_orientation"):
        assert kind in found, kind
    assert found["components"].startswith("3 connected components, expected 1")
    assert found["non_manifold_edge"].startswith("1 edge")
    assert found["duplicate_faces"].startswith("1 face")
    err = rejected(V, F)
    assert err.defect == "duplicate_faces"  # the most fundamental of those


@pytest.mark.parametrize("case", ["welded_tetrahedra", "icosphere", "welded_icospheres"])
def test_fan_count_by_pointer_doubling_equals_connected_components(case):
    # the closed-manifold fast path (cycles of the corner permutation) against the general corner graph
    from meshparam.surface import validation as val

    if case == "welded_tetrahedra":
        V1, F1 = tetrahedron()
        F = np.vstack([F1, np.array([3, 4, 5, 6])[tetrahedron(offset=(0.0, 0.0, 1.0))[1]]])
    elif case == "icosphere":
        F = icosphere(3)[1]
    else:  # two icospheres sharing vertex 0 of each: a pinch of valence 10
        F1 = icosphere(2)[1]
        n1 = F1.max() + 1
        F2 = np.where(F1 == 0, 0, F1 + n1 - 1)
        F = np.vstack([F1, F2])
    F = F.astype(np.int64)
    n = int(F.max()) + 1
    tail, head = F.ravel(), F[:, [1, 2, 0]].ravel()
    key = np.minimum(tail, head) * n + np.maximum(tail, head)
    by_edge = np.argsort(key, kind="stable")
    ks = key[by_edge]
    first = np.r_[True, ks[1:] != ks[:-1]]
    fast = val._fans_of_closed_manifold(F, tail, by_edge, n)
    slow = val._fans(F, tail, tail < head, first, by_edge, n)
    assert np.array_equal(fast, slow)
    # and the general path against SciPy's connected components of the same corner graph
    corners = np.arange(3 * len(F))
    nxt = corners - corners % 3 + (corners % 3 + 1) % 3
    lo, hi = np.where(tail < head, corners, nxt), np.where(tail < head, nxt, corners)
    link = np.flatnonzero(~first[1:])
    a, b = by_edge[link], by_edge[link + 1]
    g = sp.coo_matrix((np.ones(2 * a.size), (np.r_[lo[a], hi[a]], np.r_[lo[b], hi[b]])), shape=(3 * len(F),) * 2)
    k, lab = connected_components(g, directed=False)
    assert np.array_equal(slow, np.bincount(np.unique(tail * k + lab) // k, minlength=n))
    assert (fast > 1).sum() == (0 if case == "icosphere" else 1)


def test_graph_components_partition_as_scipy_and_label_by_the_smallest_node():
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(1, 200))
        m = int(rng.integers(0, 3 * n))
        u, v = rng.integers(0, n, m), rng.integers(0, n, m)
        lab = graph_components(n, u, v)
        k, ref = connected_components(sp.coo_matrix((np.ones(m), (u, v)), shape=(n, n)), directed=False)
        # the same partition (labels map one to one), each labelled by its smallest node
        assert len(np.unique(np.c_[lab, ref], axis=0)) == k == np.unique(lab).size
        first = np.full(k, n)
        np.minimum.at(first, ref, np.arange(n))
        assert np.array_equal(lab, first[ref])
    # a long path with shuffled node numbers: one component
    perm = rng.permutation(100_000)
    assert np.all(graph_components(perm.size, perm[:-1], perm[1:]) == 0)


def test_validating_a_surface_with_a_hole_holds_a_few_times_its_arrays():
    # the open-boundary path (the general corner graph) held 13x the input arrays with SciPy's float64
    # CSR graphs; issue 15's bound is "a few times the input"
    import tracemalloc

    V, F = icosphere(6)
    F = F[1:].astype(np.int64)  # one face removed: a hole of 3 edges
    tracemalloc.start()
    try:
        found = check_surface(V, F)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert [d for d, _ in found] == ["open_boundary"]
    assert peak < 7 * (V.nbytes + F.nbytes)

"""VSEM ball maps: analytic cases, the published variant against the refined one, contracts."""
import numpy as np
import pytest
from tetmeshes import ball_grid, cube_grid, shared_tet

from meshparam.backends import get_backend
from meshparam.errors import MeshValidationError
from meshparam.geometry import face_areas
from meshparam.linalg.solvers import DirichletSolver
from meshparam.maps.ball import (
    CURVATURE_CLIP,
    GRAPH_REGULARIZATION,
    METRIC_SHIFT,
    _curvature_metric,
    ball_volume_preserving_map,
    ball_volume_preserving_map_result,
    lbfgs_iteration_cap,
    normalize_solid,
)
from meshparam.maps.untangle import polish_ball_map, untangle_ball_map
from meshparam.maps.volume_newton import refine_volume
from meshparam.solid.bijectivity import inverted_tets
from meshparam.solid.laplacian import TetLaplacianPattern, tet_cotangent_edge_weights, tet_volumes
from meshparam.solid.validation import boundary_faces
from meshparam.surface.bijectivity import face_dets, folded_faces


def _contract(V, T, U):
    b = np.unique(boundary_faces(T))
    r = np.linalg.norm(U, axis=1)
    assert U.shape == V.shape
    assert np.abs(r[b] - 1).max() < 1e-9
    assert r.max() <= 1 + 1e-9
    assert inverted_tets(U, T, V=V) == 0


def test_ball_maps_nearly_to_itself():
    V, T = ball_grid(6)
    V0 = V.copy()
    res = ball_volume_preserving_map_result(V, T)
    _contract(V, T, res.U)
    assert res.metrics["total_volume_distortion"] < 1e-3
    assert res.metrics["volume_ratio_sd"] < 5e-3
    assert np.array_equal(V, V0)


def test_ellipsoid_refined_beats_published():
    # a linear map sends the ellipsoid onto the ball preserving volume, but its boundary map is
    # not equiareal: Alg. 4.4 (fixed equiareal boundary) cannot reach it, the gliding boundary can
    V, T = ball_grid(6)
    E = V * np.array([1.0, 1.5, 2.0])
    paper = ball_volume_preserving_map_result(E, T, method="paper").metrics
    refined = ball_volume_preserving_map_result(E, T)
    _contract(E, T, refined.U)
    assert refined.metrics["total_volume_distortion"] < 0.5 * paper["total_volume_distortion"]
    assert refined.metrics["total_volume_distortion"] < 2e-3


def test_deformed_cube_no_inversion_and_half_the_distortion():
    V, T = cube_grid(8)
    V = V - 0.5
    V = V + 0.08 * np.column_stack([np.sin(3 * V[:, 1]), np.sin(3 * V[:, 2]), np.sin(3 * V[:, 0])])
    paper = ball_volume_preserving_map_result(V, T, method="paper").metrics
    refined = ball_volume_preserving_map_result(V, T)
    _contract(V, T, refined.U)
    assert refined.metrics["boundary_folded_faces"] == 0
    assert refined.metrics["total_volume_distortion"] < 0.5 * paper["total_volume_distortion"]


def test_spot_tet_published_inverts_refined_does_not():
    V, T = shared_tet("spot_tet.mesh")
    paper = ball_volume_preserving_map_result(V, T, method="paper").metrics
    refined = ball_volume_preserving_map_result(V, T)
    assert paper["inverted_tets"] > 0  # Alg. 4.4 as published leaves inverted tets here
    _contract(V, T, refined.U)
    assert refined.metrics["boundary_folded_faces"] == 0
    assert refined.metrics["total_volume_distortion"] < 0.5 * paper["total_volume_distortion"]
    assert refined.iterations > 0 and np.all(np.diff(refined.energy_history[-5:]) <= 0)
    # the boundary map inverts cap tets (four corners on the boundary) here: positive before the interior is placed
    caps = refined.info["cap_tets"]
    assert caps["cap_tets"] > 0 and caps["inverted_after"] == 0
    # the map came out of an untangling: Gauss-Newton steps before the L-BFGS, its extension shortened
    steps = refined.info["gauss_newton_iterations"]
    assert steps > 0 and refined.info["gauss_newton"] == f"{steps} steps after the untangling"


def test_cap_tets_untangled_on_the_sphere():
    from meshparam.maps.untangle import untangle_cap_tets

    V, T = ball_grid(6)
    Vn = normalize_solid(V, T)
    n = len(V)
    F = boundary_faces(T)
    boundary = np.zeros(n, dtype=bool)
    boundary[np.unique(F)] = True
    U = Vn.copy()
    U[boundary] /= np.linalg.norm(U[boundary], axis=1, keepdims=True)
    cap = np.flatnonzero(boundary[T].all(axis=1))
    assert cap.size > 0
    U0 = U.copy()
    # push one corner of a cap tet across the plane of the other three, along the sphere
    a, b, c, d = T[cap[0]]
    U[d] = U[d] + 1.5 * ((U[a] + U[b] + U[c]) / 3 - U[d])
    U[d] /= np.linalg.norm(U[d])
    assert tet_volumes(U, T[cap]).min() < 0
    vol = np.abs(tet_volumes(Vn, T))
    share = np.full(len(F), 4 * np.pi / 3 / len(F))
    X, info = untangle_cap_tets(U, T, boundary, F, vol * (4 * np.pi / 3 / vol.sum()), share)
    assert info["inverted_before"] >= 1 and info["inverted_after"] == 0
    assert tet_volumes(X, T[cap]).min() > 0
    assert (face_dets(X, F) > 0).all()
    np.testing.assert_allclose(np.linalg.norm(X[boundary], axis=1), 1.0, atol=1e-12)
    np.testing.assert_array_equal(X[~boundary], U0[~boundary])  # interior rows untouched


@pytest.mark.parametrize("seed", [28, 39])
def test_cap_tets_held_inverted_by_their_neighbours_are_freed_by_raised_weights(monkeypatch, seed):
    # the boundary of a ball grid jittered along the sphere: the rounds of the cap stage end at a local
    # minimum of the penalty with a face folded; raising the weights of what is left unfolds it
    from meshparam.maps import untangle

    V, T = ball_grid(6)
    Fb, boundary, vol, share = _boundary_setup(V, T)
    U = normalize_solid(V, T)
    U[boundary] /= np.linalg.norm(U[boundary], axis=1, keepdims=True)
    U[boundary] += 0.1 * np.random.default_rng(seed).standard_normal((boundary.sum(), 3))
    U[boundary] /= np.linalg.norm(U[boundary], axis=1, keepdims=True)
    cap = np.flatnonzero(boundary[T].all(axis=1))
    assert (tet_volumes(U, T[cap]) <= 0).sum() > 10
    X, info = untangle.untangle_cap_tets(U, T, boundary, Fb, vol, share)
    assert info["inverted_after"] == info["folded_after"] == 0 and info["escalations"] >= 1
    assert tet_volumes(X, T[cap]).min() > 0 and folded_faces(X, Fb).size == 0
    np.testing.assert_allclose(np.linalg.norm(X[boundary], axis=1), 1.0, atol=1e-12)
    monkeypatch.setattr(untangle, "ESCALATION_WEIGHT", 1.0)  # the rounds alone
    _, alone = untangle.untangle_cap_tets(U, T, boundary, Fb, vol, share)
    assert alone["escalations"] == 0 and alone["inverted_after"] + alone["folded_after"] > 0


def test_planted_inversions_are_untangled():
    V, T = ball_grid(6)
    Vn = normalize_solid(V, T)
    n = len(V)
    boundary = np.zeros(n, dtype=bool)
    boundary[np.unique(boundary_faces(T))] = True
    U = Vn / np.linalg.norm(Vn[boundary], axis=1).max()
    inner = np.flatnonzero(~boundary & (np.linalg.norm(U, axis=1) < 0.5))
    rng = np.random.default_rng(0)
    U = U.copy()
    U[inner[:5]] += 0.25 * rng.standard_normal((5, 3))  # throw five interior vertices about
    assert inverted_tets(U, T) > 0
    R, its = refine_volume(U, T, np.abs(tet_volumes(Vn, T)), TetLaplacianPattern(T, n), boundary,
                           boundary_faces=boundary_faces(T), max_iterations=30)
    assert its > 0
    assert inverted_tets(R, T) == 0


def _boundary_setup(V, T):
    Vn = normalize_solid(V, T)
    Fb = boundary_faces(T)
    boundary = np.zeros(len(V), dtype=bool)
    boundary[np.unique(Fb)] = True
    vol = np.abs(tet_volumes(Vn, T))
    area = face_areas(Vn, Fb)
    return Fb, boundary, vol * (4 * np.pi / 3 / vol.sum()), area * (4 * np.pi / 3 / area.sum())


def test_fast_and_newton_beat_the_paper_without_its_inverted_tets():
    V, T = shared_tet("spot_tet.mesh")
    paper = ball_volume_preserving_map_result(V, T, method="paper")
    assert paper.metrics["inverted_tets"] > 0
    D = {"paper": paper.metrics["total_volume_distortion"]}
    for method in ("fast", "newton"):
        res = ball_volume_preserving_map_result(V, T, method=method)
        _contract(V, T, res.U)
        assert res.metrics["boundary_folded_faces"] == 0
        D[method] = res.metrics["total_volume_distortion"]
        if method == "fast":
            assert res.info["gauss_newton"] == "not used (fast)" and res.info["gauss_newton_iterations"] == 0
            lb = res.info["lbfgs"]
            assert lb["iterations"] + lb["star"]["iterations"] == lbfgs_iteration_cap("fast", len(T)) == 100
        else:
            assert res.info["lbfgs"] is None and res.info["gauss_newton_iterations"] > 0
    assert D["fast"] < 0.5 * D["paper"] and D["newton"] < 0.5 * D["paper"]


def test_boundary_tangles_are_untangled_on_the_sphere():
    # swapping two boundary vertices' images folds boundary faces and inverts tets that the
    # interior cannot fix: the untangling moves boundary vertices along the sphere
    V, T = ball_grid(4)
    Fb, boundary, vol, share = _boundary_setup(V, T)
    U = V.copy()
    b = np.flatnonzero(boundary)
    i, j = b[3], b[4]
    assert np.linalg.norm(U[i] - U[j]) < 0.8  # neighbours
    U[[i, j]] = U[[j, i]]
    assert inverted_tets(U, T) > 0 and folded_faces(U, Fb).size > 0
    R, info = untangle_ball_map(U, T, boundary, Fb, vol, share)
    assert inverted_tets(R, T) == 0 and folded_faces(R, Fb).size == 0
    assert info["inverted_before"] > 0 and info["inverted_after"] == info["folded_after"] == 0
    np.testing.assert_allclose(np.linalg.norm(R[boundary], axis=1), 1.0, atol=1e-12)
    moved = (R != U).any(axis=1)  # only the freed rings around the defects move
    assert 0 < moved.sum() <= info["freed_vertices"] < 0.5 * len(V)


def test_untangling_stops_once_every_element_is_clear(monkeypatch):
    from meshparam.maps import untangle

    V, T = ball_grid(8)
    Fb, boundary, vol, share = _boundary_setup(V, T)
    Vn = normalize_solid(V, T)
    U = Vn / np.linalg.norm(Vn[boundary], axis=1).max()
    inner = np.flatnonzero(~boundary & (np.linalg.norm(U, axis=1) < 0.5))
    U[inner[:5]] += 0.5 * np.random.default_rng(0).standard_normal((5, 3))
    assert inverted_tets(U, T) > 0
    # a margin of 90 %: the penalty takes long to vanish, the stop at a fifth of it comes early
    R, info = untangle_ball_map(U, T, boundary, Fb, vol, share, margin=0.9, max_iterations=3000)
    assert inverted_tets(R, T) == 0 and folded_faces(R, Fb).size == 0
    monkeypatch.setattr(untangle, "CLEAR", np.inf)
    monkeypatch.setattr(untangle, "STALL_ITERATIONS", 10**9)
    monkeypatch.setattr(untangle, "POSITIVE_ITERATIONS", 10**9)
    R2, info2 = untangle_ball_map(U, T, boundary, Fb, vol, share, margin=0.9, max_iterations=3000)
    assert inverted_tets(R2, T) == 0 and folded_faces(R2, Fb).size == 0
    assert info["iterations"] < 0.8 * info2["iterations"]


def test_polish_lowers_the_energy_and_keeps_the_map_bijective():
    V, T = ball_grid(4)
    Fb, boundary, vol, share = _boundary_setup(V, T)
    r = np.linalg.norm(V, axis=1, keepdims=True)
    U = V * (0.3 + 0.7 * r)  # a radial squeeze: bijective, boundary fixed, the centre's volumes shrunk
    R, info = polish_ball_map(U, T, boundary, Fb, vol, share, iterations=300)
    assert info["energy_after"] < 0.5 * info["energy_before"]
    assert inverted_tets(R, T) == 0 and folded_faces(R, Fb).size == 0
    np.testing.assert_allclose(np.linalg.norm(R[boundary], axis=1), 1.0, atol=1e-12)


def test_octopus_with_tets_all_on_the_boundary_maps_bijectively():
    # 1132 of its 1140 tets have all four vertices on the boundary: their volumes are set by the
    # boundary map alone, and the Gauss-Newton refinement left 109 of them inverted
    V, T = shared_tet("octopus_low_tet.mesh")
    res = ball_volume_preserving_map_result(V, T)
    _contract(V, T, res.U)
    assert res.metrics["boundary_folded_faces"] == 0
    caps = res.info["cap_tets"]  # the boundary map inverts some of them; made positive on the sphere
    assert caps["inverted_before"] > 0 and caps["inverted_after"] == 0
    assert res.metrics["total_volume_distortion"] < 0.4


def test_invalid_solid_rejected():
    V1, T1 = cube_grid(1)
    V = np.vstack([V1, V1 + 5.0])
    T = np.vstack([T1, T1 + len(V1)])
    with pytest.raises(MeshValidationError) as info:
        ball_volume_preserving_map(V, T, name="two_cubes")
    assert info.value.defect == "components" and "two_cubes" in str(info.value)


def test_untangling_volume_gradients_match_finite_differences():
    from meshparam.maps.untangle import _element_gradients, _element_volumes, _gradient

    V, T = ball_grid(3)
    F = boundary_faces(T)
    rng = np.random.default_rng(0)
    X = V + 0.05 * rng.standard_normal(V.shape)
    cv, cf = rng.random(len(T)), rng.random(len(F))

    def E(X):
        vol, det = _element_volumes(X, T, F)
        return cv @ vol ** 2 + cf @ det ** 2

    vol, det = _element_volumes(X, T, F)
    tg, fg = _element_gradients(X, T, F)
    np.testing.assert_allclose(vol, tet_volumes(X, T), atol=1e-14)
    g = _gradient(len(X), T, tg, 2 * cv * vol, F, fg, 2 * cf * det)
    D = rng.standard_normal(X.shape)
    h = 1e-6
    assert abs((E(X + h * D) - E(X - h * D)) / (2 * h) - (g * D).sum()) < 1e-8
    # the penalty gathers only the elements with a nonzero weight: the same sums, to the bit
    wt, wf = np.where(rng.random(len(T)) < 0.3, cv, 0.0), np.where(rng.random(len(F)) < 0.3, cf, 0.0)
    at, af = np.flatnonzero(wt), np.flatnonzero(wf)
    tga, fga = _element_gradients(X, T[at], F[af])
    assert np.array_equal(_gradient(len(X), T, tg, wt, F, fg, wf),
                          _gradient(len(X), T[at], tga, wt[at], F[af], fga, wf[af]))


def test_curvature_metric_is_the_image_laplacian_with_each_tet_weighted_by_one_over_its_ratio():
    V, T = ball_grid(4)
    Vn = normalize_solid(V, T)
    n = len(Vn)
    vs = np.abs(tet_volumes(Vn, T))
    P = TetLaplacianPattern(T, n)
    graph = P.assemble_data(np.ones((len(T), 6)))
    captured = []

    class Recorder(DirichletSolver):
        def preconditioner(self, data):
            captured.append(np.array(data))
            return super().preconditioner(data)

    factory = _curvature_metric(P, graph, get_backend("numpy"), T, vs, Recorder(P))

    def expected(X, scale):
        data = P.assemble_data(tet_cotangent_edge_weights(X, T) * scale[:, None])
        reg = np.abs(data[P.diag_pos]).mean() / np.abs(graph[P.diag_pos]).mean()
        data = data + GRAPH_REGULARIZATION * reg * graph
        data[P.diag_pos] *= 1.0 + METRIC_SHIFT
        return data

    # at the source every ratio is 1: the source's cotangent Laplacian, and the callable inverts it
    solve = factory(Vn)
    np.testing.assert_allclose(captured[-1], expected(Vn, np.ones(len(T))), rtol=1e-12)
    x = np.random.default_rng(0).standard_normal((n, 3))
    np.testing.assert_allclose(solve(P.matrix(captured[-1]) @ x), x, atol=1e-8)
    # an interior vertex pulled towards a neighbour crushes the tets on one side of it: those become stiffer
    inner = np.flatnonzero(np.linalg.norm(Vn, axis=1) < 0.5)[0]
    X = Vn.copy()
    X[inner] += 0.6 * (Vn[T[(T == inner).any(axis=1)][0]].mean(axis=0) - Vn[inner])
    vol = tet_volumes(X, T)
    assert (vol > 0).all()
    rho = vol / vol.sum() / (vs / vs.sum())
    assert rho.min() < 0.7 and rho.max() > 1.2
    factory(X)
    np.testing.assert_allclose(captured[-1], expected(X, np.clip(1.0 / rho, *CURVATURE_CLIP)), rtol=1e-12)
    assert not np.allclose(captured[-1], expected(X, np.ones(len(T))), rtol=1e-3)

"""AMG-preconditioned Dirichlet solves (meshparam.linalg.amg) and the large-solid path of the ball map."""
import numpy as np
import pytest
from tetmeshes import ball_grid

from meshparam.errors import NumericalError
from meshparam.linalg.amg import AMGDirichletSolver, amg_available
from meshparam.linalg.solvers import DirichletSolver
from meshparam.maps import ball
from meshparam.solid.bijectivity import inverted_tets
from meshparam.solid.laplacian import TetLaplacianPattern, tet_cotangent_edge_weights
from meshparam.solid.validation import boundary_faces

pytestmark = pytest.mark.skipif(not amg_available(), reason="pyamg not installed")


def _problem(n=6):
    V, T = ball_grid(n)
    P = TetLaplacianPattern(T, len(V))
    fixed = np.zeros(len(V), dtype=bool)
    fixed[np.unique(boundary_faces(T))] = True
    w = tet_cotangent_edge_weights(V, T)
    return V, T, P, fixed, w


def test_amg_matches_the_direct_solve():
    V, T, P, fixed, w = _problem()
    rng = np.random.default_rng(0)
    X = rng.standard_normal((len(V), 3))
    data = P.assemble_data(np.maximum(w, 0.0))
    direct = DirichletSolver(P).solve(data, fixed, X)
    amg = AMGDirichletSolver(P, rtol=1e-10)
    got = amg.solve(data, fixed, np.where(fixed[:, None], X, 0.0))
    np.testing.assert_array_equal(got[fixed], X[fixed])
    assert np.abs(got - direct).max() < 1e-7 * np.abs(direct).max()
    # a second matrix (every tet's weights scaled, as in the stretch Laplacian) reuses the hierarchy
    scale = np.exp(rng.uniform(-0.5, 0.5, len(T)))[:, None]
    data2 = P.assemble_data(np.maximum(w, 0.0) * scale)
    direct2 = DirichletSolver(P).solve(data2, fixed, X)
    got2 = amg.solve(data2, fixed, got)
    assert np.abs(got2 - direct2).max() < 1e-7 * np.abs(direct2).max()
    assert amg.factorizations == 1 and amg.solves == 2 and amg.cg_iterations > 0


def test_amg_refuses_a_singular_block():
    V, T, P, fixed, w = _problem(3)
    data = P.assemble_data(np.zeros_like(w))
    with pytest.raises(NumericalError):
        AMGDirichletSolver(P).solve(data, fixed, np.ones((len(V), 3)), rhs=np.ones((len(V), 3)))


def test_ball_map_with_amg_agrees_with_cholesky():
    V, T = ball_grid(6)
    E = V * np.array([1.0, 1.4, 1.8])
    direct = ball.ball_volume_preserving_map_result(E, T, method="paper")
    amg = ball.ball_volume_preserving_map_result(E, T, method="paper", solver="amg")
    assert amg.info["volume_solver"] == "AMGDirichletSolver"
    assert np.abs(amg.U - direct.U).max() < 2e-4  # the AMG-CG tolerance
    assert amg.metrics["total_volume_distortion"] == pytest.approx(direct.metrics["total_volume_distortion"],
                                                                   rel=1e-3)


def test_large_solids_use_amg_and_skip_the_gauss_newton_stage(monkeypatch):
    # the large path, exercised on a small solid by lowering the threshold: line-searched iterations of
    # (4.20) with AMG-preconditioned CG and the untangling, for every method but the paper's
    monkeypatch.setattr(ball, "LARGE_VERTICES", 100)
    monkeypatch.setattr(ball, "LBFGS_LARGE_VERTICES", 100)
    V, T = ball_grid(6)
    E = V * np.array([1.0, 1.4, 1.8]) + 0.1 * np.sin(2 * V)
    paper = ball.ball_volume_preserving_map_result(E, T, method="paper").metrics
    for method in ("refined", "newton"):
        res = ball.ball_volume_preserving_map_result(E, T, method=method)
        assert res.info["volume_solver"] == "AMGDirichletSolver"
        assert res.info["gauss_newton"] == "skipped (large)" and res.info["gauss_newton_iterations"] == 0
        if method == "refined":  # a few vertex-star iterations after the line-searched ones
            assert res.info["lbfgs"]["iterations"] == 0 and res.info["lbfgs"]["star"]["iterations"] > 0
            # (0.0034 against the paper's 0.0173 here)
            assert res.metrics["total_volume_distortion"] < 0.5 * paper["total_volume_distortion"]
        else:
            assert res.info["lbfgs"] is None
            assert res.metrics["total_volume_distortion"] <= paper["total_volume_distortion"] * 1.05
        assert inverted_tets(res.U, T) == 0


def test_mid_size_solids_get_the_lbfgs_with_an_amg_metric(monkeypatch):
    # between AMG_METRIC_INTERIOR interior vertices and LBFGS_LARGE_VERTICES the refined map keeps its L-BFGS, with AMG
    # for the harmonic map and an AMG V-cycle as the metric (lowered thresholds on a small solid)
    monkeypatch.setattr(ball, "AMG_METRIC_INTERIOR", 50)
    V, T = ball_grid(6)
    E = V * np.array([1.0, 1.4, 1.8]) + 0.1 * np.sin(2 * V)
    paper = ball.ball_volume_preserving_map_result(E, T, method="paper").metrics
    res = ball.ball_volume_preserving_map_result(E, T)
    assert res.info["volume_solver"] == "AMGDirichletSolver"
    assert res.info["lbfgs"]["iterations"] > 0 and res.info["lbfgs"]["star"]["iterations"] > 0
    assert inverted_tets(res.U, T) == 0
    assert res.metrics["total_volume_distortion"] < 0.5 * paper["total_volume_distortion"]

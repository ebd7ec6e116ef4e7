"""DirichletSolver: one symbolic analysis reused across changing index sets; backends agree."""
import numpy as np
import pytest
import scipy.sparse.linalg as spla
from conftest import icosphere

from meshparam.errors import NumericalError
from meshparam.linalg.solvers import DirichletSolver, cholmod_available
from meshparam.surface.laplacian import LaplacianPattern, cotangent_corner_weights

BACKENDS = ["scipy"] + (["cholmod"] if cholmod_available() else [])


def _reference(L, fixed, x):
    I = np.flatnonzero(~fixed)
    B = np.flatnonzero(fixed)
    out = x.copy()
    out[I] = spla.spsolve(L[I][:, I].tocsc(), -(L[I][:, B] @ x[B]))
    return out


@pytest.mark.parametrize("backend", BACKENDS)
def test_changing_fixed_sets_match_reference(backend):
    V, F = icosphere(3)
    n = V.shape[0]
    P = LaplacianPattern(F, n)
    data = P.assemble_data(cotangent_corner_weights(V, F))
    L = P.matrix(data)
    solver = DirichletSolver(P, solver=backend)
    rng = np.random.default_rng(1)
    for z0 in (-0.5, 0.0, 0.3):  # three different index sets, same solver object
        fixed = V[:, 2] < z0
        x = rng.standard_normal((n, 2))
        got = solver.solve(data, fixed, x)
        ref = np.column_stack([_reference(L, fixed, x[:, k]) for k in range(2)])
        assert np.abs(got - ref).max() < 1e-9
        assert np.array_equal(got[fixed], x[fixed])
    assert solver.factorizations == 3


@pytest.mark.parametrize("backend", BACKENDS)
def test_kept_factorizations_are_reused_until_released(backend):
    V, F = icosphere(3)
    P = LaplacianPattern(F, V.shape[0])
    data = P.assemble_data(cotangent_corner_weights(V, F))
    solver = DirichletSolver(P, solver=backend)
    fixed = V[:, 2] < 0.2
    x = np.random.default_rng(2).standard_normal((V.shape[0], 2))
    first = solver.solve(data, fixed, x, reuse="k")
    assert np.array_equal(solver.solve(data, fixed, x, reuse="k"), first) and solver.factorizations == 1
    solver.release()
    assert np.abs(solver.solve(data, fixed, x, reuse="k") - first).max() < 1e-12 and solver.factorizations == 2


def test_cem_keeps_no_factorization_after_its_iterations():
    # the two factors of (4.4)'s frozen sets would otherwise stay alive through SEM (1.1 GB at 1.59M faces)
    from meshparam.maps.common import prepare_surface
    from meshparam.maps.conformal import conformal_core

    V, F = icosphere(3)
    V = V * np.array([1.0, 1.0, 1.6])
    V, F, Vn, orientation = prepare_surface(V, F, validate=True, name="egg")
    _, _, dsolver, _ = conformal_core(V, F, Vn, orientation, max_iterations=50, tolerance=1e-3, radius=1.5,
                                      mobius=False, solver="auto", history=[], timings={})
    assert dsolver.factorizations >= 3 and not dsolver._cache

@pytest.mark.parametrize("backend", BACKENDS)
def test_harmonic_functions_are_reproduced(backend):
    # a linear function is discrete-harmonic on a planar grid: fixing the border reproduces it
    k = 12
    xs, ys = np.meshgrid(np.linspace(0, 1, k), np.linspace(0, 1, k))
    V = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(k * k)])
    idx = np.arange(k * k).reshape(k, k)
    F = np.concatenate([np.column_stack([idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()]),
                        np.column_stack([idx[:-1, :-1].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()])])
    P = LaplacianPattern(F, k * k)
    data = P.assemble_data(cotangent_corner_weights(V, F))
    border = np.zeros(k * k, dtype=bool)
    border[idx[0]] = border[idx[-1]] = border[idx[:, 0]] = border[idx[:, -1]] = True
    u = 2 * V[:, 0] - 3 * V[:, 1] + 1
    got = DirichletSolver(P, solver=backend).solve(data, border, np.where(border, u, 0.0))
    assert np.abs(got - u).max() < 1e-10


@pytest.mark.parametrize("backend", BACKENDS)
def test_singular_system_is_an_error(backend):
    V, F = icosphere(2)
    P = LaplacianPattern(F, V.shape[0])
    data = P.assemble_data(cotangent_corner_weights(V, F))
    with pytest.raises(NumericalError):
        # nothing fixed: the closed-surface Laplacian is singular (constants in its kernel)
        DirichletSolver(P, solver=backend).solve(data, np.zeros(V.shape[0], dtype=bool), np.zeros(V.shape[0]),
                                                 rhs=np.ones(V.shape[0]))

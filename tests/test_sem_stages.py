"""SEM's stages run one at a time (meshparam.maps.equiareal): each one's contract, then their sequence equals
the whole map."""
import numpy as np
import pytest

from meshparam.backends import get_backend
from meshparam.geometry import face_areas
from meshparam.maps import equiareal as sem
from meshparam.maps.area_newton import normalized_stretch_energy
from meshparam.maps.common import prepare_surface
from meshparam.surface.bijectivity import folded_faces
from meshparam.surface.metrics import area_ratios
from meshparam.surface.resample import icosphere


def _run(V, F):
    V, F, Vn, orientation = prepare_surface(V, F, validate=True, name="egg")
    return sem._Run("egg", V, F, Vn, orientation, face_areas(Vn, F), get_backend("numpy"), "scipy",
                    timings={})


#: The refined map's defaults (sem._spherical_area_preserving_map).
_GN = dict(max_iterations=10, regularization=1e-2, area_tolerance=0.008, solver="scipy")


def _warm_up(run):
    """The fold-free start and its fold-free (4.10) warm-up, as the refined map runs them."""
    start = sem.fold_free_start(run, sem.conformal_start(run, 2), 2)
    U, n_sem = sem.sem_iterations(run.Vn, run.F, run.pattern, run.dsolver, start, source_areas=run.source_areas,
                                  orientation=run.orientation, max_iterations=3, tolerance=1e-6, radius=1.2,
                                  stop_on_fold=True, history=run.history, backend=run.be)
    return start, U, n_sem


@pytest.fixture(scope="module")
def egg():
    P, G = icosphere(3)
    z = P[:, 2:3]
    return P * np.hstack([1.0 + 0.6 * z, 1.0 + 0.6 * z, 2.0 * np.ones_like(z)]), G  # one end fat, one thin


def test_conformal_start_sets_the_solver_and_the_first_energy(egg):
    run = _run(*egg)
    U = sem.conformal_start(run, 2)
    assert run.pattern is not None and run.dsolver is not None
    assert np.abs(np.linalg.norm(U, axis=1) - 1).max() < 1e-12
    assert run.history == [pytest.approx(normalized_stretch_energy(U, run.F, run.source_areas), rel=1e-12)]
    assert run.history[0] >= 1.0 - 1e-12  # the normalised stretch energy's lower bound


def test_fold_free_start_repairs_a_folded_start(egg):
    run = _run(*egg)
    U = sem.conformal_start(run, 2)
    folded = U.copy()
    folded[0] = -folded[0]  # a vertex sent to the far side: its faces fold
    assert folded_faces(folded, run.F, orientation=run.orientation).size
    X = sem.fold_free_start(run, folded, 2)
    assert folded_faces(X, run.F, orientation=run.orientation).size == 0
    assert run.repaired > 0


def test_candidates_and_descent_lower_the_sd(egg):
    run = _run(*egg)
    start, U, n_sem = _warm_up(run)
    sd0 = float(area_ratios(run.Vn, run.F, U).std())
    gn = _GN | {"stats": run.stats}
    X, _, _, sd = sem.gauss_newton_candidates(run, U, n_sem, start, gn=gn, area_tolerance=0.008,
                                              warmup_stall=0.005, tolerance=1e-6, radius=1.2)
    assert sd == pytest.approx(float(area_ratios(run.Vn, run.F, X).std()), rel=1e-12)
    assert sd < 0.5 * sd0
    assert folded_faces(X, run.F, orientation=run.orientation).size == 0
    Y, _ = sem.area_descent(run, X, sd, tolerance=0.0)
    assert float(area_ratios(run.Vn, run.F, Y).std()) <= sd  # kept only where it is better
    assert folded_faces(Y, run.F, orientation=run.orientation).size == 0


def test_the_stages_in_sequence_are_the_map(egg):
    V, F = egg
    whole = sem.spherical_area_preserving_map_result(V, F, solver="scipy", backend="numpy")
    run = _run(V, F)
    start, U, n_sem = _warm_up(run)
    gn = _GN | {"stats": run.stats}
    U, _, _, sd = sem.gauss_newton_candidates(run, U, n_sem, start, gn=gn, area_tolerance=0.008,
                                              warmup_stall=0.005, tolerance=1e-6, radius=1.2)
    if sd > sem.DESCENT_START * 0.008:
        U, _ = sem.area_descent(run, U, sd, tolerance=sem.DESCENT_START * 0.008)
    U, _ = sem._finish(run, U, "refined", True)
    np.testing.assert_allclose(U, whole.U, atol=1e-12)

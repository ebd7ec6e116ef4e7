"""Fold check (App. B.1) and repair (App. B.2) on sphere maps with planted folds."""
import numpy as np
from conftest import icosphere

from meshparam.maps.area_newton import fold_free_step
from meshparam.surface.bijectivity import folded_faces, mean_value_weights, repair_sphere_folds


def _plant_fold(V, F, vertex):
    """Move ``vertex`` across its 1-ring on the sphere so that its faces fold."""
    U = V.copy()
    ring = np.unique(F[np.any(F == vertex, axis=1)])
    ring = ring[ring != vertex]
    # push the vertex past one of its neighbours: the faces on the far side fold
    p = U[vertex] + 2.5 * (U[ring[0]] - U[vertex])
    U[vertex] = p / np.linalg.norm(p)
    return U


def test_identity_has_no_folds_and_reflection_folds_everything():
    V, F = icosphere(2)
    assert folded_faces(V, F).size == 0
    assert folded_faces(V * [1, 1, -1], F).size == F.shape[0]
    # an inward-oriented mesh is judged with orientation -1
    assert folded_faces(V, F[:, ::-1], orientation=-1).size == 0


def test_planted_fold_detected_and_repaired():
    V, F = icosphere(3)
    U = _plant_fold(V, F, 100)
    bad = folded_faces(U, F)
    assert bad.size > 0 and np.all(np.any(F[bad] == 100, axis=1))
    R, repaired = repair_sphere_folds(V, F, U)
    assert repaired == bad.size
    assert folded_faces(R, F).size == 0
    assert np.abs(np.linalg.norm(R, axis=1) - 1).max() < 1e-12
    # vertices far from the fold are untouched
    far = np.linalg.norm(V - V[100], axis=1) > 0.8
    assert np.array_equal(R[far], U[far])


def test_several_folds_repaired():
    V, F = icosphere(3)
    U = V
    for v in (10, 200, 400):
        U = _plant_fold(U, F, v)
    assert folded_faces(U, F).size > 0
    R, _ = repair_sphere_folds(V, F, U)
    assert folded_faces(R, F).size == 0


def test_mean_value_weights_positive_rows_sum_to_one():
    V, F = icosphere(2)
    W = mean_value_weights(V, F)
    assert W.data.min() > 0
    assert np.allclose(np.asarray(W.sum(axis=1)).ravel(), 1.0)


def test_fold_free_step_damps_only_what_folds():
    V, F = icosphere(3)
    rng = np.random.default_rng(3)
    D = 0.2 * rng.standard_normal(V.shape)
    D[V[:, 2] < 0.5] = 0.0  # only a cap moves
    Dd, ok = fold_free_step(V, D, F, 1.0)
    assert ok
    U = V + Dd
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    assert folded_faces(U, F).size == 0
    assert np.array_equal(Dd[V[:, 2] < 0.5], D[V[:, 2] < 0.5])
    assert np.abs(Dd).max() > 0  # something still moves


def test_repair_handles_scattered_folds_each_in_its_own_chart():
    # two folds on opposite sides of the sphere: their common mean is near the centre, so one chart
    # for both (the old repair) was meaningless; each region gets its own
    from meshparam.surface.bijectivity import folded_faces, repair_sphere_folds

    V, F = icosphere(3)
    U = V.copy()
    for v in (0, 3):  # antipodal icosahedron vertices
        nb = [w for w in np.unique(F[(F == v).any(axis=1)]) if w != v]
        U[v] = U[v] + 1.8 * (U[nb[0]] - U[v])
        U[v] /= np.linalg.norm(U[v])
    assert folded_faces(U, F).size >= 4
    R, start = repair_sphere_folds(V, F, U)
    assert start == folded_faces(U, F).size and folded_faces(R, F).size == 0
    moved = np.abs(R - U).max(axis=1) > 0
    assert moved.sum() < 0.2 * len(V)  # only the two regions move


def test_untangle_region_unfolds_a_vertex_pushed_past_its_ring():
    # the untangling fallback of the repair: a vertex moved across its neighbours' ring (the
    # convex combination would also fix this one; here the untangler is called directly)
    from meshparam.surface.bijectivity import _rotation_to_south, _untangle_region, folded_faces

    V, F = icosphere(3)
    U = V.copy()
    v = 7
    ring = np.unique(F[(F == v).any(axis=1)])
    nb = [w for w in ring if w != v]
    U[v] = U[v] + 2.2 * (U[nb[0]] - U[v])
    U[v] /= np.linalg.norm(U[v])
    faces = F[(np.isin(F, ring)).any(axis=1)]
    assert folded_faces(U, faces).size > 0
    R = _rotation_to_south(V[v])
    I = np.array([v])
    X = U.copy()
    X[I] = _untangle_region(U, faces, I, R, 1.0) @ R
    assert folded_faces(X, faces).size == 0
    assert np.allclose(np.linalg.norm(X, axis=1), 1.0)


def test_repair_that_gives_up_leaves_the_verdict_to_its_caller(caplog):
    # every caller handles the folds left (another start, a named error, the paper method's warning): the
    # repair itself logs at INFO, so a map that ends fold-free prints no warning about an abandoned candidate
    import logging

    V, F = icosphere(2)
    U = V * [1, 1, -1]  # every face folded: the region grows to the whole mesh
    with caplog.at_level(logging.INFO, logger="meshparam.surface.bijectivity"):
        R, repaired = repair_sphere_folds(V, F, U)
    assert repaired == len(F) and folded_faces(R, F).size > 0
    assert any("stopping with" in r.getMessage() and r.levelno == logging.INFO for r in caplog.records)
    assert not any(r.levelno >= logging.WARNING for r in caplog.records)

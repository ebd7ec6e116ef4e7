"""CEM's last resort: the fold-free descent of the conformal distortion (meshparam.maps.angle_lbfgs)."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import MESHES, icosphere, load
from fuzzing import Source, mutate

import meshparam as mp
from meshparam.geometry import face_areas, normalize_surface
from meshparam.maps.angle_lbfgs import mips_energy, refine_conformal_lbfgs
from meshparam.maps.area_lbfgs import corner_incidence
from meshparam.maps.conformal import conformal_core
from meshparam.surface.bijectivity import folded_faces
from meshparam.surface.laplacian import cotangents
from meshparam.surface.metrics import angle_distortion


def _terms(V, F):
    w = face_areas(V, F) / face_areas(V, F).sum()
    return np.ascontiguousarray(F.T), cotangents(V, F), w, corner_incidence(F, len(V))


def test_a_similarity_has_the_least_energy_two():
    V, F = icosphere(2)
    Ft, cot, w, inc = _terms(V, F)
    E, _ = mips_energy(V, Ft, cot, w, 1.0, inc)  # the unit-sphere mesh mapped to itself
    # 2 for a similarity, measured with the image's area projected on its centroid's direction: a
    # little less than its area where a face's normal leans off that direction
    n = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    c = V[F].sum(axis=1)
    lean = np.linalg.norm(n, axis=1) * np.linalg.norm(c, axis=1) / (n * c).sum(axis=1)
    assert E == pytest.approx(2.0 * float(w @ lean), rel=1e-12) and 2.0 <= E < 2.001
    R = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    E2, _ = mips_energy(V @ R.T, Ft, cot, w, 1.0, inc)  # rotated: the same
    assert E2 == pytest.approx(E, rel=1e-12)
    X = V + 0.05 * np.random.default_rng(2).normal(size=V.shape)
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    assert mips_energy(X, Ft, cot, w, 1.0, inc)[0] > E + 1e-3


def test_gradient_matches_finite_differences():
    V, F = icosphere(2)
    Ft, cot, w, inc = _terms(V, F)
    rng = np.random.default_rng(3)
    X = V + 0.03 * rng.normal(size=V.shape)
    E, G = mips_energy(X, Ft, cot, w, 1.0, inc)
    D = rng.normal(size=V.shape)
    h = 1e-6
    numeric = (mips_energy(X + h * D, Ft, cot, w, 1.0, inc, gradient=False)[0]
               - mips_energy(X - h * D, Ft, cot, w, 1.0, inc, gradient=False)[0]) / (2 * h)
    assert numeric == pytest.approx(float((G * D).sum()), rel=1e-6)


def test_a_folded_map_has_infinite_energy():
    V, F = icosphere(2)
    Ft, cot, w, inc = _terms(V, F)
    X = V.copy()
    X[F[0, 0]], X[F[0, 1]] = V[F[0, 1]], V[F[0, 0]]  # two corners swapped: that face folds
    assert folded_faces(X, F).size
    assert mips_energy(X, Ft, cot, w, 1.0, inc) == (np.inf, None)


def test_the_descent_from_a_tutte_map_stays_fold_free_and_lowers_the_angles():
    V, F = load("spot.obj")
    Vn, _, _ = normalize_surface(V, F)
    T, *_ = conformal_core(V, F, Vn, 1.0, max_iterations=0, tolerance=1e-6, radius=1.5, mobius=True,
                           solver="auto", history=[], timings={}, weights="uniform")
    before = angle_distortion(Vn, F, T).mean()
    U, info = refine_conformal_lbfgs(Vn, F, T, orientation=1.0)
    assert folded_faces(U, F).size == 0
    np.testing.assert_allclose(np.linalg.norm(U, axis=1), 1.0, atol=1e-12)
    assert info["energy_after"] < info["energy_before"]
    assert angle_distortion(Vn, F, U).mean() < 0.8 * before


#: Mutants of the dev meshes (tests/fuzzing.py, seed 15) whose harmonic map kept folds that the repair
#: could not unfold: exit 1 before this fallback, found by the ``-m fuzz`` campaign.
FOLDING_MUTANTS = [("knight_1k.off", 448), ("knight_1k.off", 496), ("knight_1k.off", 802), ("knight_1k.off", 1981),
                   ("bumpy_sphere_2k.off", 1009)]


@pytest.mark.parametrize("name, index", FOLDING_MUTANTS)
def test_folding_mutants_map_fold_free_through_the_fallback(name, index, tmp_path):
    from meshparam.surface.io import read_surface

    path = MESHES / name
    if not path.exists():
        pytest.skip(f"dev mesh {name} not available")
    data, _ = mutate(Source.load(path), index, seed=15)
    src = tmp_path / f"mutant{path.suffix}"
    src.write_bytes(data)
    V, F = read_surface(src)
    res = mp.spherical_conformal_map_result(V, F)
    assert res.info["fallback"]["method"] == "tutte_conformal_descent"
    assert res.info["fallback"]["harmonic_folds_left"] > 0
    assert res.metrics["folded_faces"] == 0
    np.testing.assert_allclose(np.linalg.norm(res.U, axis=1), 1.0, atol=1e-12)
    assert res.U.shape == V.shape

"""CEM's last stage: the fold-free descent of the corner-angle differences (meshparam.maps.angle_polish)."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import icosphere, load

import meshparam as mp
from meshparam.geometry import corner_angles
from meshparam.maps.angle_polish import angle_energy, polish_angles
from meshparam.maps.area_lbfgs import corner_incidence
from meshparam.surface.bijectivity import folded_faces
from meshparam.surface.metrics import angle_distortion


def _terms(V, F):
    return np.ascontiguousarray(F.T), corner_angles(V, F), corner_incidence(F, len(V))


def _jiggle(V, F, scale, seed):
    """``V`` moved tangentially by ``scale`` edge lengths at random and put back on the sphere, fold-free."""
    rng = np.random.default_rng(seed)
    X = V + scale * np.linalg.norm(V[F[0, 0]] - V[F[0, 1]]) * rng.normal(size=V.shape)
    X /= np.linalg.norm(X, axis=1, keepdims=True)
    assert folded_faces(X, F).size == 0
    return X


def test_the_mesh_itself_has_energy_zero_and_a_rotation_changes_nothing():
    V, F = icosphere(2)
    Ft, theta, inc = _terms(V, F)
    E, G = angle_energy(V, Ft, theta, 1.0, inc)
    assert E == pytest.approx(0.0, abs=1e-28) and np.abs(G).max() < 1e-12
    R = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    X = _jiggle(V, F, 0.2, 2)
    assert angle_energy(X @ R.T, Ft, theta, 1.0, inc)[0] == pytest.approx(angle_energy(X, Ft, theta, 1.0, inc)[0],
                                                                        rel=1e-10)


def test_gradient_matches_finite_differences():
    V, F = icosphere(2)
    Ft, theta, inc = _terms(V, F)
    X = _jiggle(V, F, 0.2, 3)
    E, G = angle_energy(X, Ft, theta, 1.0, inc)
    D = np.random.default_rng(4).normal(size=V.shape)
    h = 1e-6
    numeric = (angle_energy(X + h * D, Ft, theta, 1.0, inc, gradient=False)[0]
               - angle_energy(X - h * D, Ft, theta, 1.0, inc, gradient=False)[0]) / (2 * h)
    assert E > 0 and numeric == pytest.approx(float((G * D).sum()), rel=1e-6)


def test_a_folded_map_has_infinite_energy_and_inward_faces_count_reversed():
    V, F = icosphere(2)
    Ft, theta, inc = _terms(V, F)
    X = V.copy()
    X[F[0, 0]], X[F[0, 1]] = V[F[0, 1]], V[F[0, 0]]  # two corners swapped: that face folds
    assert angle_energy(X, Ft, theta, 1.0, inc) == (np.inf, None)
    Fi = F[:, ::-1].copy()  # the same sphere with every face inward: fold-free for orientation -1 only
    Fti, thetai, inci = _terms(V, Fi)
    assert angle_energy(V, Fti, thetai, -1.0, inci)[0] == pytest.approx(0.0, abs=1e-28)
    assert angle_energy(V, Fti, thetai, 1.0, inci) == (np.inf, None)


def test_a_jiggled_icosphere_returns_to_its_own_angles_fold_free():
    V, F = icosphere(3)
    X = _jiggle(V, F, 0.15, 5)
    before = angle_distortion(V, F, X).mean()
    U, info = polish_angles(V, F, X, orientation=1.0)
    after = angle_distortion(V, F, U).mean()
    assert folded_faces(U, F).size == 0
    assert np.allclose(np.linalg.norm(U, axis=1), 1.0, atol=1e-14)
    assert info["energy_after"] < info["energy_before"] and after < 0.2 * before, (before, after)


def test_a_folded_start_is_returned_unchanged():
    V, F = icosphere(2)
    X = V.copy()
    X[F[0, 0]], X[F[0, 1]] = V[F[0, 1]], V[F[0, 0]]
    U, info = polish_angles(V, F, X, orientation=1.0)
    assert np.array_equal(U, X) and info["iterations"] == 0


@pytest.mark.parametrize("name", ["spot.obj", "bunny_7k.off"])
def test_cem_ends_with_lower_angle_distortion_fold_free(name):
    V, F = load(name)
    plain = mp.spherical_conformal_map_result(V, F, polish=False)
    polished = mp.spherical_conformal_map_result(V, F)
    assert polished.metrics["folded_faces"] == 0 and polished.metrics["radius_error_max"] < 1e-12
    assert polished.info["polish"]["iterations"] > 0
    assert plain.info["polish"] is None
    assert polished.metrics["angle_distortion_mean_deg"] < 0.99 * plain.metrics["angle_distortion_mean_deg"]


def test_faces_at_the_edge_of_folding_do_not_stop_the_descent():
    # knight_1k: the repaired harmonic map has faces at the edge of folding; without the local damping of the
    # trial steps every step folds one of them and the descent stopped after 6 iterations at 0.998x
    V, F = load("knight_1k.off")
    plain = mp.spherical_conformal_map_result(V, F, polish=False)
    res = mp.spherical_conformal_map_result(V, F)
    assert res.metrics["folded_faces"] == 0
    assert res.info["polish"]["energy_after"] <= res.info["polish"]["energy_before"]
    assert res.metrics["angle_distortion_mean_deg"] < 0.97 * plain.metrics["angle_distortion_mean_deg"]

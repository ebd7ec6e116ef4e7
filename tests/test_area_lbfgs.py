"""The barrier L-BFGS on the area ratios of a sphere map (meshparam.maps.area_lbfgs)."""
from __future__ import annotations

import numpy as np
import pytest
from conftest import MESHES, icosphere

import meshparam as mp
from meshparam.geometry import face_areas
from meshparam.maps import area_lbfgs as al
from meshparam.surface.bijectivity import folded_faces
from meshparam.surface.metrics import area_ratios


def _squeezed(V, power=3.0):
    """A fold-free, far from equiareal map of the unit sphere onto itself: the polar angle raised to a power."""
    theta = np.arccos(np.clip(V[:, 2], -1, 1))
    phi = np.arctan2(V[:, 1], V[:, 0])
    t = np.pi * (theta / np.pi) ** power
    return np.column_stack([np.sin(t) * np.cos(phi), np.sin(t) * np.sin(phi), np.cos(t)])


def test_gradient_matches_finite_differences():
    V, F = icosphere(2)
    U = _squeezed(V, 1.5)
    s = face_areas(V, F)
    w = s / s.sum()
    for orientation, faces in ((1.0, F), (-1.0, F[:, ::-1])):
        Ft = np.ascontiguousarray(faces.T)
        E, G, r = al.ratio_energy(U, Ft, w, orientation)
        assert np.isfinite(E) and E > 0 and np.isclose((r * w).sum(), 1.0)
        D = np.random.default_rng(1).normal(size=U.shape)
        h = 1e-6
        fd = (al.ratio_energy(U + h * D, Ft, w, orientation, gradient=False)[0]
              - al.ratio_energy(U - h * D, Ft, w, orientation, gradient=False)[0]) / (2 * h)
        assert np.isclose(fd, np.vdot(G, D), rtol=1e-5)


def test_a_folded_map_has_infinite_energy():
    V, F = icosphere(1)
    Ft = np.ascontiguousarray(F.T)
    w = face_areas(V, F) / face_areas(V, F).sum()
    assert np.isinf(al.ratio_energy(V, np.ascontiguousarray(F[:, ::-1].T), w, 1.0)[0])
    U = V.copy()
    U[0] = -U[0]  # one vertex through the sphere: its faces fold
    assert np.isinf(al.ratio_energy(U / np.linalg.norm(U, axis=1, keepdims=True), Ft, w, 1.0)[0])


def test_an_equiareal_map_stays_put():
    V, F = icosphere(3)
    U, its = al.refine_area_lbfgs(V, F, face_areas(V, F), orientation=1.0, tolerance=1e-12)
    assert its == 0 and np.array_equal(U, V)


@pytest.mark.parametrize("orientation", [1.0, -1.0])
def test_a_squeezed_sphere_becomes_equiareal_and_stays_fold_free(orientation):
    V, F = icosphere(3)
    F = F if orientation > 0 else F[:, ::-1]
    U0 = _squeezed(V)
    sd0 = area_ratios(V, F, U0).std()
    assert sd0 > 0.5 and folded_faces(U0, F, orientation=orientation).size == 0
    energies = []
    U, its = al.refine_area_lbfgs(U0, F, face_areas(V, F), orientation=orientation, history=energies)
    assert its > 0 and np.all(np.diff(energies) <= 0)  # a descent
    assert folded_faces(U, F, orientation=orientation).size == 0
    assert np.allclose(np.linalg.norm(U, axis=1), 1.0, atol=1e-14)
    assert area_ratios(V, F, U).std() < 0.02 * sd0


def test_sem_goes_on_to_the_descent_where_it_stays_far_from_equiareal():
    """knight_1k: the refined SEM's candidates stop at SD 0.55 (its conformal map crushes faces to 1e-7 of
    their share); the descent takes it below 0.2, fold-free. bunny_7k: 0.097 -> 2 area_tolerance."""
    from meshparam.surface.io import read_surface

    V, F = read_surface(MESHES / "knight_1k.off")
    res = mp.spherical_area_preserving_map_result(V, F)
    assert res.info["descent_iterations"] > 0
    assert res.metrics["folded_faces"] == 0 and res.metrics["area_ratio_sd"] < 0.2
    bunny = mp.spherical_area_preserving_map_result(*read_surface(MESHES / "bunny_7k.off"))
    assert bunny.info["descent_iterations"] > 0 and bunny.metrics["area_ratio_sd"] <= 2 * 0.008
    planck = mp.spherical_area_preserving_map_result(*read_surface(MESHES / "max_planck_18k.obj"))
    assert planck.info["descent_iterations"] == 0  # within 2 area_tolerance already: the stage does not run


def test_log_area_jacobian_matches_finite_differences():
    from meshparam.maps.area_newton import log_area_jacobian

    V, F = icosphere(2)
    U = _squeezed(V, 1.5)
    FT = np.ascontiguousarray(F.T)
    J, a, T1, T2 = log_area_jacobian(U, FT)
    assert np.allclose(a, face_areas(U, F))
    assert np.allclose((T1 * U).sum(1), 0) and np.allclose((T2 * U).sum(1), 0) and np.allclose((T1 * T2).sum(1), 0)
    y = np.random.default_rng(2).normal(size=(len(U), 2))
    D = T1 * y[:, :1] + T2 * y[:, 1:]  # a tangent move
    h = 1e-7
    fd = (np.log(face_areas(U + h * D, F)) - np.log(face_areas(U - h * D, F))) / (2 * h)
    assert np.allclose(fd, np.einsum("tkb,tkb->t", J, y[F]), rtol=1e-5, atol=1e-7)


def test_the_gauss_newton_metric_is_symmetric_definite_and_tangent():
    V, F = icosphere(3)
    U = _squeezed(V, 2.0)
    w = face_areas(V, F) / face_areas(V, F).sum()
    _, G, r = al.ratio_energy(U, np.ascontiguousarray(F.T), w, 1.0)
    metric = al._GaussNewtonMetric(F, len(U))
    metric.update(U, r)
    rng = np.random.default_rng(3)
    A, B = (al._tangent(rng.normal(size=U.shape), U) for _ in range(2))
    KA, KB = metric(A), metric(B)
    assert np.allclose((KA * U).sum(1), 0, atol=1e-12)  # tangent
    assert np.isclose(np.vdot(B, KA), np.vdot(A, KB), rtol=1e-8)  # symmetric
    assert np.vdot(A, KA) > 0 and np.vdot(G, metric(al._tangent(G, U))) > 0  # definite


def test_the_gauss_newton_metric_needs_fewer_iterations_than_the_laplacian_one(monkeypatch):
    """bunny_7k's descent in the Gauss-Newton metric against the scalar curvature Laplacian, which the descent
    falls back on where the former is not definite: the same start, the same stop. (Not on every map: a sphere
    squeezed towards a pole takes longer in it, docs/decisions.md D20.)"""
    from meshparam.errors import NumericalError
    from meshparam.surface.io import read_surface

    V, F = read_surface(MESHES / "bunny_7k.off")
    gn = mp.spherical_area_preserving_map_result(V, F)

    def refuse(self, U, r):
        raise NumericalError("refused (test)")

    monkeypatch.setattr(al._GaussNewtonMetric, "update", refuse)
    lap = mp.spherical_area_preserving_map_result(V, F)
    for res in (gn, lap):
        assert res.metrics["folded_faces"] == 0 and res.metrics["area_ratio_sd"] <= 2 * 0.008
    assert 0 < gn.info["descent_iterations"] < 0.5 * lap.info["descent_iterations"]


def test_a_failing_metric_solve_falls_back_and_the_descent_goes_on(monkeypatch):
    """A non-finite solve in the middle of the descent (NumericalError from the factor's solution) switches to
    the scalar Laplacian metric for that stretch instead of ending the map."""
    from meshparam.errors import NumericalError

    V, F = icosphere(3)
    U0 = _squeezed(V)
    calls = {"n": 0}
    solve = al._GaussNewtonMetric.__call__

    def flaky(self, G):
        calls["n"] += 1
        if calls["n"] >= 5:
            raise NumericalError("non-finite step (test)")
        return solve(self, G)

    monkeypatch.setattr(al._GaussNewtonMetric, "__call__", flaky)
    U, its = al.refine_area_lbfgs(U0, F, face_areas(V, F), orientation=1.0, tolerance=0.01)
    assert calls["n"] > 5 and its > 5
    assert area_ratios(V, F, U).std() <= 0.01 and folded_faces(U, F).size == 0

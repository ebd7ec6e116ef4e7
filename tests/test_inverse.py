"""Inverse ball map and the uniform ball mesh (meshparam.apps.inverse, Sec. 7 of the paper)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import ConvexHull
from tetmeshes import ball_grid, cube_grid, two_tets

from meshparam.apps.ballmesh import uniform_ball_mesh
from meshparam.apps.inverse import TetLocator, inverse_map, inverse_map_mesh
from meshparam.errors import MeshParamError, MeshValidationError
from meshparam.solid.validation import boundary_faces


def _signed_volumes(V, T):
    P = V[T]
    return np.einsum("ij,ij->i", P[:, 1] - P[:, 0], np.cross(P[:, 2] - P[:, 0], P[:, 3] - P[:, 0])) / 6.0


def radial_map(V):
    """Orientation-preserving bijection of the unit ball onto itself: ``x (1 + 0.3 |x|^2) / 1.3``."""
    r2 = (V * V).sum(axis=1, keepdims=True)
    return V * (1.0 + 0.3 * r2) / 1.3


@pytest.fixture(scope="module")
def warped_ball():
    V, T = ball_grid(6)
    U = radial_map(V)
    assert _signed_volumes(U, T).min() > 0  # precondition: the image has no inverted tet
    return V, T, U


# the box [0, 1]^3 under an axis-aligned affine map: its image is the box [B_LO, B_HI]
SCALE = np.array([2.0, 1.0, 0.5])
SHIFT = np.array([-1.0, 0.5, 3.0])
B_LO, B_HI = SHIFT, SHIFT + SCALE


@pytest.fixture(scope="module")
def box():
    V, T = cube_grid(4, 3, 5)
    return V, T, V * SCALE + SHIFT


def random_barycentric(rng, m, *, zeros=0, floor=0.0):
    """``m`` random barycentric rows with ``zeros`` random entries set to 0, the others >= ``floor``."""
    lam = floor + rng.random((m, 4))
    for _ in range(zeros):
        lam[np.arange(m), rng.integers(0, 4, m)] = 0.0
    return lam / lam.sum(axis=1, keepdims=True)


# --------------------------------------------------------------------------------------------------
def test_vertices_map_back_to_themselves(warped_ball):
    V, T, U = warped_ball
    np.testing.assert_allclose(inverse_map(V, T, U, U), V, rtol=0, atol=1e-12)


def test_interior_points_find_their_tet(warped_ball):
    V, T, U = warped_ball
    rng = np.random.default_rng(1)
    t = rng.integers(0, len(T), 3000)
    lam = random_barycentric(rng, t.size, floor=0.05)  # well inside: exactly one tet holds each point
    P = np.einsum("mj,mjd->md", lam, U[T[t]])
    locator = TetLocator(U, T)
    tet, bary = locator.locate(P)
    np.testing.assert_array_equal(tet, t)
    np.testing.assert_allclose(bary, lam, rtol=0, atol=1e-10)
    assert locator.last_outside_count == 0 and locator.last_outside_distance_max == 0.0
    X = inverse_map(V, T, U, P)
    np.testing.assert_allclose(X, np.einsum("mj,mjd->md", lam, V[T[t]]), rtol=0, atol=1e-12)


@pytest.mark.parametrize("zeros", [1, 2, 3])
def test_points_on_faces_edges_and_vertices(warped_ball, zeros):
    V, T, U = warped_ball
    rng = np.random.default_rng(2 + zeros)
    t = rng.integers(0, len(T), 2000)
    lam = random_barycentric(rng, t.size, zeros=zeros)
    P = np.einsum("mj,mjd->md", lam, U[T[t]])
    tet, bary = TetLocator(U, T).locate(P)
    assert bary.min() >= 0.0
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, rtol=0, atol=1e-14)
    # whatever tet is returned, it holds the point and the inverse is the one of the tet it came from
    np.testing.assert_allclose(np.einsum("mj,mjd->md", bary, U[T[tet]]), P, rtol=0, atol=1e-12)
    np.testing.assert_allclose(inverse_map(V, T, U, P), np.einsum("mj,mjd->md", lam, V[T[t]]),
                               rtol=0, atol=1e-12)


def test_points_just_outside_the_sphere_go_to_the_nearest_face(warped_ball):
    V, T, U = warped_ball
    F = boundary_faces(T)
    n = np.cross(U[F[:, 1]] - U[F[:, 0]], U[F[:, 2]] - U[F[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    delta = 1e-4
    P = U[F].mean(axis=1) + delta * n  # above each face's centroid, far from its edges
    locator = TetLocator(U, T)
    tet, bary = locator.locate(P)
    assert locator.last_outside_count == len(F)
    assert abs(locator.last_outside_distance_max - delta) < 1e-12
    assert bary.min() >= 0.0
    np.testing.assert_allclose(bary.sum(axis=1), 1.0, rtol=0, atol=1e-14)
    np.testing.assert_allclose(inverse_map(V, T, U, P), V[F].mean(axis=1), rtol=0, atol=1e-10)


def test_outside_points_clamp_to_the_box(box):
    V, T, U = box
    rng = np.random.default_rng(5)
    P = rng.uniform(B_LO - 0.3, B_HI + 0.3, (4000, 3))
    nearest = np.clip(P, B_LO, B_HI)  # the nearest point of the convex image
    gap = np.linalg.norm(P - nearest, axis=1)
    outside = gap > 1e-9
    locator = TetLocator(U, T)
    tet, bary = locator.locate(P)
    assert locator.last_outside_count == int(outside.sum())
    np.testing.assert_allclose(locator.last_outside_distance_max, gap.max(), rtol=1e-12)
    np.testing.assert_allclose(np.einsum("mj,mjd->md", bary, U[T[tet]]), nearest, rtol=0, atol=1e-12)
    np.testing.assert_allclose(inverse_map(V, T, U, P), (nearest - SHIFT) / SCALE, rtol=0, atol=1e-12)


def test_far_points_find_the_nearest_point_of_a_convex_image():
    B, TB = uniform_ball_mesh(3)
    rng = np.random.default_rng(6)
    P = rng.normal(size=(500, 3))
    P *= (1.0 + 3.0 * rng.random((500, 1))) / np.linalg.norm(P, axis=1, keepdims=True)
    tet, bary = TetLocator(B, TB).locate(P)
    q = np.einsum("mj,mjd->md", bary, B[TB[tet]])
    # q is the projection of P on the convex hull iff (P - q) . (y - q) <= 0 for every hull vertex y
    worst = np.einsum("md,mvd->mv", P - q, B[None] - q[:, None]).max()
    assert worst < 1e-12


def test_max_distance(box):
    V, T, U = box
    P = np.array([[0.0, 1.0, 3.2], [1.5, 1.0, 3.2], [B_HI[0] + 0.25, 1.0, 3.2], [0.0, 1.0, B_LO[2] - 0.5]])
    inverse_map(V, T, U, P, max_distance=0.6)  # the three outside points are within the limit
    with pytest.raises(MeshParamError, match=r"3 of 4 query points.*max_distance=0\.1 .*0\.5 away"):
        inverse_map(V, T, U, P, max_distance=0.1)
    with pytest.raises(MeshParamError, match=r"2 of 4 query points.*max_distance=0\.3 "):
        inverse_map(V, T, U, P, max_distance=0.3)
    with pytest.raises(MeshParamError, match="max_distance"):
        inverse_map(V, T, U, P, max_distance=-1.0)


def test_degenerate_tets_are_skipped():
    V, T = two_tets()
    Vd = np.vstack([V, [0.5, 0.5, 0.0]])  # a flat tet on the shared face's plane
    Td = np.vstack([T, [0, 1, 2, 5]])
    locator = TetLocator(Vd, Td)
    assert locator.degenerate_count == 1 and locator.inverted_count == 0
    P = np.array([[0.2, 0.2, 0.3], [0.2, 0.2, -0.3], [0.2, 0.2, 0.0]])
    tet, bary = locator.locate(P)
    assert tet[0] == 0 and tet[1] == 1 and tet[2] in (0, 1)
    np.testing.assert_allclose(np.einsum("mj,mjd->md", bary, Vd[Td[tet]]), P, rtol=0, atol=1e-14)


def test_ball_map_round_trip():
    from meshparam.maps.ball import ball_volume_preserving_map

    V, T = cube_grid(4)
    U = ball_volume_preserving_map(V, T)
    assert _signed_volumes(U, T).min() > 0
    np.testing.assert_allclose(inverse_map(V, T, U, U), V, rtol=0, atol=1e-12)
    B, TB = uniform_ball_mesh(6)
    X = inverse_map_mesh(V, T, U, B)
    assert X.shape == B.shape
    assert X.min() >= -1e-12 and X.max() <= 1.0 + 1e-12  # every ball point lands in the cube


# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("resolution", [1, 2, 8])
def test_uniform_ball_mesh(resolution):
    B, TB = uniform_ball_mesh(resolution)
    assert B.dtype == np.float64 and TB.dtype == np.int64 and TB.shape[1] == 4
    vol = _signed_volumes(B, TB)
    assert vol.min() > 0
    np.testing.assert_array_equal(np.unique(TB), np.arange(len(B)))
    np.testing.assert_allclose(vol.sum(), ConvexHull(B).volume, rtol=1e-9)
    # no hole: every boundary face lies on the sphere
    radius = np.linalg.norm(B, axis=1)
    np.testing.assert_allclose(radius[boundary_faces(TB)], 1.0, rtol=0, atol=1e-14)
    shells = np.round(radius * resolution).astype(int)
    np.testing.assert_allclose(radius, shells / resolution, rtol=0, atol=1e-14)
    assert set(shells.tolist()) == set(range(resolution + 1))
    if resolution == 8:
        assert abs(vol.sum() / (4.0 * np.pi / 3.0) - 1.0) < 0.02
        counts = np.bincount(shells)
        # about uniform density: points per shell grow like k^2
        np.testing.assert_allclose(counts[1:] / np.arange(1, 9) ** 2, 4.0 * np.pi, rtol=0.1)


@pytest.mark.parametrize("resolution", [0, -2, 2.5, True, "8"])
def test_uniform_ball_mesh_rejects_bad_resolution(resolution):
    with pytest.raises(MeshParamError, match="resolution"):
        uniform_ball_mesh(resolution)


# --------------------------------------------------------------------------------------------------
def _args(box):
    V, T, U = box
    return {"V": V, "T": T, "U": U, "P": U[:5].copy()}


@pytest.mark.parametrize("arg, value, cls, pattern", [
    ("V", lambda a: a["V"][:, :2], MeshValidationError, r"V must have shape \(n, 3\), got \(\d+, 2\)"),
    ("U", lambda a: a["U"][:-1], MeshValidationError, r"U must have shape \(\d+, 3\), got \(\d+, 3\)"),
    ("U", lambda a: np.where(np.arange(len(a["U"]))[:, None] == 3, np.nan, a["U"]), MeshValidationError,
     r"U has 1 rows with non-finite coordinates \(first: row 3\)"),
    ("T", lambda a: a["T"][:, :3], MeshValidationError, r"T must have shape \(k, 4\).*got \(\d+, 3\)"),
    ("T", lambda a: a["T"].astype(float), MeshValidationError, "T must hold integers"),
    ("T", lambda a: a["T"] + 1, MeshValidationError, r"T has vertex indices in \[1, \d+\]"),
    ("P", lambda a: a["P"].ravel(), MeshParamError, r"P must have shape \(m, 3\), got \(15,\)"),
    ("P", lambda a: np.vstack([a["P"], [np.inf, 0, 0]]), MeshParamError, "P has 1 rows with non-finite"),
])
def test_validation_errors_name_the_argument(box, arg, value, cls, pattern):
    a = _args(box)
    a[arg] = value(a)
    with pytest.raises(cls, match=pattern):
        inverse_map(a["V"], a["T"], a["U"], a["P"])


def test_bad_tolerance(box):
    V, T, U = box
    with pytest.raises(MeshParamError, match="tolerance"):
        TetLocator(U, T).locate(U, tolerance=float("nan"))

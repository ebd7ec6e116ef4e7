"""Volumetric cotangent and stretch Laplacians: analytic cases, invariants, libigl, solver plug-in;
bijectivity count and volume metrics."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp
from tetmeshes import ball_grid, cube_grid, shared_tet, single_tet, two_tets

from meshparam.linalg.solvers import DirichletSolver, cholmod_available
from meshparam.solid.bijectivity import inverted_tet_mask, inverted_tets, tet_volume_metrics
from meshparam.solid.laplacian import (
    TET_EDGES,
    TetLaplacianPattern,
    tet_cotangent_edge_weights,
    tet_dihedral_angles,
    tet_stretch_edge_weights,
    tet_volumes,
    volumetric_laplacian,
    volumetric_stretch_energy,
    volumetric_stretch_laplacian,
)
from meshparam.solid.validation import boundary_faces
from meshparam.surface.laplacian import COT_CLAMP


def meshes():
    out = {"cube3": cube_grid(3), "box": cube_grid(3, 2, 4, hi=(1.0, 0.5, 2.0)), "ball4": ball_grid(4)}
    rng = np.random.default_rng(1)
    V, T = cube_grid(3)
    interior = np.all((V > 1e-9) & (V < 1 - 1e-9), axis=1)
    V = V + 0.08 * rng.uniform(-1, 1, V.shape) * interior[:, None]  # jitter: obtuse dihedrals appear
    out["jitter"] = (V, T)
    return out


MESHES = meshes()


def smooth_map(V):
    """A smooth, orientation-preserving, non-affine deformation."""
    return V + 0.05 * np.column_stack([np.sin(2 * V[:, 1]), np.cos(3 * V[:, 2]), np.sin(V[:, 0] * V[:, 1])])


# ---------------------------------------------------------------------------- analytic
def test_reference_tet_weights_analytic():
    V, T = single_tet()
    # P1 gradients e1, e2, e3 and -(1, 1, 1), |tau| = 1/6: w_0j = 1/6, w_ij = 0 for i, j >= 1
    w = tet_cotangent_edge_weights(V, T)
    expected = {(1, 2): 0.0, (2, 0): 1 / 6, (0, 1): 1 / 6, (3, 0): 1 / 6, (3, 1): 0.0, (3, 2): 0.0}
    assert np.allclose(w[0], [expected[tuple(e)] for e in TET_EDGES.tolist()], atol=1e-15)
    L = volumetric_laplacian(V, T).toarray()
    G = np.array([[-1.0, -1, -1], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    assert np.allclose(L, G @ G.T / 6)
    # dihedral angles: 90 deg at the edges through the origin, arccos(1/sqrt 3) at the others;
    # column e is the angle at the edge opposite TET_EDGES[e] (edges 0-1, 0-2, 0-3 oppose 3,4,5 / 0,1,2)
    theta = np.degrees(tet_dihedral_angles(V, T)[0])
    right, other = 90.0, np.degrees(np.arccos(1 / np.sqrt(3)))
    assert np.allclose(theta, [right, other, other, other, right, right])


def test_regular_tet_weights():
    V = np.array([[1.0, 1, 1], [1, -1, -1], [-1, 1, -1], [-1, -1, 1]])
    T = np.array([[0, 1, 2, 3]])
    if tet_volumes(V, T)[0] < 0:
        T = T[:, [0, 1, 3, 2]]
    w = tet_cotangent_edge_weights(V, T)
    # |e| cot(theta) / 6 with |e| = 2 sqrt 2, cot(arccos 1/3) = 1 / (2 sqrt 2)
    assert np.allclose(w, 1 / 6)


@pytest.mark.parametrize("name", list(MESHES))
def test_dirichlet_energy_of_linear_functions(name):
    V, T = MESHES[name]
    L = volumetric_laplacian(V, T)
    vol = tet_volumes(V, T).sum()
    rng = np.random.default_rng(0)
    for _ in range(3):
        a, c = rng.standard_normal(3), rng.standard_normal()
        u = V @ a + c
        assert u @ (L @ u) == pytest.approx(a @ a * vol, rel=1e-11)
    # the identity: E_D = trace(V^T L V) / 2 = 3 |M| / 2
    assert 0.5 * np.einsum("ij,ij->", V, L @ V) == pytest.approx(1.5 * vol, rel=1e-11)


def test_linear_precision_at_interior_vertices():
    V, T = MESHES["jitter"]
    L = volumetric_laplacian(V, T)
    interior = np.ones(len(V), bool)
    interior[np.unique(boundary_faces(T))] = False
    assert np.abs((L @ V)[interior]).max() < 1e-13


# ---------------------------------------------------------------------------- invariants, libigl
@pytest.mark.parametrize("name", ["cube3", "box", "ball4", "jitter", "octopus_low_tet.mesh", "spot_tet.mesh"])
def test_invariants_and_libigl(name):
    import igl

    if name in MESHES:
        V, T = MESHES[name]
    else:
        V, T = shared_tet(name)
    L = volumetric_laplacian(V, T)
    n = len(V)
    scale = np.abs(L.diagonal()).max()
    assert L.shape == (n, n) and sp.isspmatrix_csc(L)
    assert np.abs(L @ np.ones(n)).max() < 1e-12 * scale
    assert abs(L - L.T).max() == 0.0
    assert np.all(L.diagonal() >= 0)
    # libigl's cotmatrix is negative semi-definite with the same weights: ours is its negative
    Li = igl.cotmatrix(V, T)
    assert abs(L + Li).max() < 1e-10 * scale
    assert np.abs(tet_cotangent_edge_weights(V, T) - igl.cotmatrix_entries(V, T)).max() < 1e-10 * scale
    assert np.allclose(tet_volumes(V, T), igl.volume(V, T).ravel(), rtol=1e-9, atol=0)


@pytest.mark.parametrize("name", ["cube3", "ball4", "jitter", "octopus_low_tet.mesh"])
def test_psd_smallest_eigenvalue(name):
    V, T = MESHES[name] if name in MESHES else shared_tet(name)
    ev = np.linalg.eigvalsh(volumetric_laplacian(V, T).toarray())
    assert ev.min() > -1e-12 * ev.max()
    assert np.sum(np.abs(ev) < 1e-10 * ev.max()) == 1  # connected: the constants are the only kernel
    U = smooth_map(V)
    ev = np.linalg.eigvalsh(volumetric_stretch_laplacian(V, T, U).toarray())
    assert ev.min() > -1e-12 * ev.max()


def test_structured_cube_weights_are_zero_or_positive():
    # the trap of DESIGN.md section 6: many exact zeros on a 6-tets-per-cell grid, no negative ones
    V, T = cube_grid(3)
    w = tet_cotangent_edge_weights(V, T)
    assert np.all(w > -1e-15)
    assert np.isclose(w, 0, atol=1e-15).sum() > w.size / 3
    theta = np.degrees(tet_dihedral_angles(V, T))
    assert np.allclose(np.sort(np.unique(np.round(theta, 9))), [45.0, 60.0, 90.0])


def test_obtuse_dihedral_gives_negative_weight_and_stays_psd():
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0.5, 0.1, 0], [0.5, 0.05, 0.1]])  # flat-ish, obtuse angles
    T = np.array([[0, 1, 2, 3]])
    if tet_volumes(V, T)[0] < 0:
        T = T[:, [0, 1, 3, 2]]
    w = tet_cotangent_edge_weights(V, T)
    assert w.min() < 0
    ev = np.linalg.eigvalsh(volumetric_laplacian(V, T).toarray())
    assert ev.min() > -1e-12 * ev.max()


def test_sliver_guard_scales_the_six_weights_together():
    V, T = two_tets()
    V = V.copy()
    V[4] = [0.3, 0.3, -1e-9]  # tet 1 becomes a sliver with dihedral angles ~ 1e-7 degrees
    raw = tet_cotangent_edge_weights(V, T, clamp=np.inf)
    w = tet_cotangent_edge_weights(V, T)
    theta = tet_dihedral_angles(V, T)
    lengths = np.linalg.norm(V[T[:, TET_EDGES[(np.arange(6) + 3) % 6, 0]]]
                             - V[T[:, TET_EDGES[(np.arange(6) + 3) % 6, 1]]], axis=2)
    cot_raw = 6 * raw / lengths
    assert np.allclose(cot_raw, 1 / np.tan(theta), rtol=1e-6)  # w_e = |e_opp| cot(theta_e) / 6
    assert np.abs(cot_raw[1]).max() > 1e6 and np.abs(cot_raw[0]).max() < COT_CLAMP
    assert np.array_equal(w[0], raw[0])  # the good tet is untouched
    ratio = w[1] / raw[1]
    assert np.allclose(ratio, ratio[0]) and 0 < ratio[0] < 1  # one factor for all six
    assert np.abs(6 * w[1] / lengths[1]).max() == pytest.approx(COT_CLAMP, rel=1e-9)
    ev = np.linalg.eigvalsh(volumetric_laplacian(V, T).toarray())
    assert np.all(np.isfinite(ev)) and ev.min() > -1e-12 * ev.max()


def test_degenerate_tet_gets_zero_weights():
    V, T = two_tets()
    V = V.copy()
    V[4] = [0.3, 0.3, 0.0]
    w = tet_cotangent_edge_weights(V, T)
    assert np.all(np.isfinite(w)) and np.all(w[1] == 0)


# ---------------------------------------------------------------------------- stretch Laplacian
@pytest.mark.parametrize("name", ["jitter", "ball4", "octopus_low_tet.mesh"])
def test_stretch_of_identity_is_the_volumetric_laplacian(name):
    V, T = MESHES[name] if name in MESHES else shared_tet(name)
    L = volumetric_laplacian(V, T)
    assert abs(volumetric_stretch_laplacian(V, T, V) - L).max() == 0.0
    # f = c V: image cotangent weights c w, stretch factor c^-3 -> L_S = c^4 L_D, E_S = c^6 E_D
    for c in (0.5, 3.0):
        assert abs(volumetric_stretch_laplacian(V, T, c * V) - c ** 4 * L).max() < 1e-12 * c ** 4 * abs(L).max()
        E = volumetric_stretch_energy(V, T, c * V)
        assert E == pytest.approx(c ** 6 * 1.5 * tet_volumes(V, T).sum(), rel=1e-11)


@pytest.mark.parametrize("name", ["jitter", "ball4", "spot_tet.mesh"])
def test_stretch_energy_closed_form(name):
    V, T = MESHES[name] if name in MESHES else shared_tet(name)
    U = smooth_map(V) * 1.3
    vs, vf = np.abs(tet_volumes(V, T)), np.abs(tet_volumes(U, T))
    closed = 1.5 * np.sum(vf ** 2 / vs)
    LS = volumetric_stretch_laplacian(V, T, U)
    E_matrix = 0.5 * np.einsum("ij,ij->", U, LS @ U)
    assert E_matrix == pytest.approx(closed, rel=1e-10)
    assert volumetric_stretch_energy(V, T, U) == pytest.approx(closed, rel=1e-10)
    # Cauchy-Schwarz bound, attained only by volume-preserving maps (up to scale)
    assert closed > 1.5 * vf.sum() ** 2 / vs.sum()


def test_stretch_energy_of_affine_maps():
    V, T = MESHES["jitter"]
    vol = tet_volumes(V, T).sum()
    A = np.array([[1.2, 0.3, 0.0], [0.1, 0.9, 0.2], [0.0, -0.4, 1.1]])
    U = V @ A.T + [1.0, -2.0, 0.5]
    assert volumetric_stretch_energy(V, T, U) == pytest.approx(1.5 * np.linalg.det(A) ** 2 * vol, rel=1e-11)
    S = np.array([[1.0, 0.7, 0.0], [0.0, 1.0, -0.3], [0.0, 0.0, 1.0]])  # volume-preserving shear
    assert volumetric_stretch_energy(V, T, V @ S.T) == pytest.approx(1.5 * vol, rel=1e-11)  # the minimum
    # the Dirichlet energy of the shear is larger: E_S measures volume, not angles
    L = volumetric_laplacian(V, T)
    W = V @ S.T
    assert 0.5 * np.einsum("ij,ij->", W, L @ W) > 1.5 * vol * 1.1


def test_stretch_weights_of_inverted_and_flat_images():
    V, T = two_tets()
    U = V.copy()
    U[4] = [0.3, 0.3, 1.0]  # tet 1 inverted in the image
    w = tet_stretch_edge_weights(V, T, U)
    wf = tet_cotangent_edge_weights(U, T)
    sigma = np.abs(tet_volumes(V, T)) / np.abs(tet_volumes(U, T))
    assert np.allclose(w, wf / sigma[:, None])  # unsigned volumes: inversion does not flip the sign
    ev = np.linalg.eigvalsh(volumetric_stretch_laplacian(V, T, U).toarray())
    assert ev.min() > -1e-12 * ev.max()
    U[4] = [0.3, 0.3, 0.0]  # flat image
    w = tet_stretch_edge_weights(V, T, U)
    assert np.all(np.isfinite(w)) and np.all(w[1] == 0)


# ---------------------------------------------------------------------------- pattern and solver
def test_pattern_structure():
    V, T = MESHES["box"]
    P = TetLaplacianPattern(T, len(V) + 1)  # one unreferenced vertex: an explicit zero diagonal
    assert P.edge_of.shape == (len(T), 6)
    assert np.array_equal(P.edges[P.edge_of].reshape(-1, 2),
                          np.sort(T[:, TET_EDGES].reshape(-1, 2), axis=1))
    assert np.array_equal(P.row[P.diag_pos], np.arange(P.n)) and np.array_equal(P.col[P.diag_pos], np.arange(P.n))
    assert np.array_equal(P.row[P.edge_pos[:, 0]], P.edges[:, 0]) and np.array_equal(P.col[P.edge_pos[:, 0]], P.edges[:, 1])
    assert np.array_equal(P.row[P.edge_pos[:, 1]], P.edges[:, 1]) and np.array_equal(P.col[P.edge_pos[:, 1]], P.edges[:, 0])
    assert P.nnz == 2 * P.n_edges + P.n == len(P.indices) == P.indptr[-1]
    A = P.matrix(np.arange(P.nnz, dtype=float))
    assert A.has_sorted_indices and A.nnz == P.nnz
    # the pattern's assembly equals a plain COO assembly of the same weights
    w = np.random.default_rng(0).standard_normal((len(T), 6))
    I, J = T[:, TET_EDGES[:, 0]].ravel(), T[:, TET_EDGES[:, 1]].ravel()
    ww = w.ravel()
    C = sp.coo_matrix((np.r_[-ww, -ww, ww, ww], (np.r_[I, J, I, J], np.r_[J, I, I, J])), shape=(P.n, P.n))
    assert abs(P.assemble(w) - C.tocsc()).max() < 1e-12
    assert P.assemble(w)[P.n - 1, P.n - 1] == 0


@pytest.mark.parametrize("solver", ["scipy", "cholmod"])
def test_pattern_plugs_into_dirichlet_solver(solver):
    if solver == "cholmod" and not cholmod_available():
        pytest.skip("scikit-sparse not installed")
    V, T = MESHES["jitter"]
    P = TetLaplacianPattern(T, len(V))
    fixed = np.zeros(len(V), bool)
    fixed[np.unique(boundary_faces(T))] = True
    A = np.array([[1.0, 2, 0], [0, 1, -1], [3, 0, 1]])
    target = V @ A.T + 0.5
    x0 = np.where(fixed[:, None], target, 0.0)
    S = DirichletSolver(P, solver=solver)
    data = P.assemble_data(tet_cotangent_edge_weights(V, T))
    x = S.solve(data, fixed, x0)
    assert np.abs(x - target).max() < 1e-10  # linear precision: the interior reproduces the affine map
    data = P.assemble_data(tet_stretch_edge_weights(V, T, smooth_map(V)))
    x = S.solve(data, fixed, x0)
    assert np.all(np.isfinite(x)) and S.factorizations == 2


# ---------------------------------------------------------------------------- bijectivity, metrics
def test_inverted_tets_planted():
    U, T = ball_grid(4)
    assert inverted_tets(U, T) == 0
    interior = np.flatnonzero(np.linalg.norm(U, axis=1) < 0.3)
    assert interior.size == 1  # the centre
    W = U.copy()
    W[interior[0]] = [0.9, 0.0, 0.0]  # drag the centre through its neighbours
    mask = inverted_tet_mask(W, T)
    vol = tet_volumes(W, T)
    assert 0 < mask.sum() < len(T)
    assert np.array_equal(mask, vol <= 1e-12 * np.abs(vol).mean())
    assert np.all(np.any(T[mask] == interior[0], axis=1))  # only tets of the moved vertex
    assert inverted_tets(W, T) == mask.sum()
    # a flat image counts, a mirrored one counts everywhere; relative to a mirrored source none does
    V, T1 = single_tet()
    assert inverted_tets(V * [1, 1, 0], T1) == 1
    assert inverted_tets(U * [1, 1, -1], T) == len(T)
    assert inverted_tets(U * [1, 1, -1], T, V=U * [1, 1, -1]) == 0


def test_metrics_of_identity_and_scaling():
    U, T = ball_grid(4)
    for W in (U, 2.0 * U):
        m = tet_volume_metrics(U, T, W)
        assert m["total_volume_distortion"] < 1e-15
        assert m["volume_ratio_mean"] == pytest.approx(1.0, abs=1e-14) and m["volume_ratio_sd"] < 1e-14
        assert m["sigma_min"] == pytest.approx(1.0, abs=1e-12) and m["sigma_max"] == pytest.approx(1.0, abs=1e-12)
        assert m["sigma_p50"] == pytest.approx(1.0, abs=1e-12)
        assert m["inverted_tets"] == 0 and m["bijective_percent"] == 100.0
        assert m["n_tets"] == len(T)
    assert tet_volume_metrics(U, T, U)["boundary_radius_error_max"] < 1e-15
    assert tet_volume_metrics(U, T, 2.0 * U)["boundary_radius_error_max"] == pytest.approx(1.0)
    import json

    json.dumps(tet_volume_metrics(U, T, U))  # plain floats and ints


def test_metrics_two_tets_analytic():
    V, T = two_tets()
    a, b = np.abs(tet_volumes(V, T))
    U = V.copy()
    U[3] = V[3] + [0, 0, 1.0]  # apex of tet 0 twice as high: |f(tau0)| = 2a
    m = tet_volume_metrics(V, T, U)
    M, fM = a + b, 2 * a + b
    # vertices 0, 1, 2 touch both tets (their terms cancel); vertex 3 only tet 0, vertex 4 only tet 1
    D = 0.25 * (abs(a / M - 2 * a / fM) + abs(b / M - b / fM))
    assert m["total_volume_distortion"] == pytest.approx(D, rel=1e-12)
    ratios = np.array([1, 1, 1, (a / M) / (2 * a / fM), (b / M) / (b / fM)])
    assert m["volume_ratio_mean"] == pytest.approx(ratios.mean(), rel=1e-12)
    assert m["volume_ratio_sd"] == pytest.approx(ratios.std(), rel=1e-12)
    assert m["sigma_min"] == pytest.approx((a / M) / (2 * a / fM), rel=1e-12)
    assert m["sigma_max"] == pytest.approx((b / M) / (b / fM), rel=1e-12)
    U[3] = [0.2, 0.2, -2.0]  # now inverted
    m = tet_volume_metrics(V, T, U)
    assert m["inverted_tets"] == 1 and m["bijective_percent"] == 50.0


def test_min_dihedral_angle_is_the_minimum_of_all_dihedral_angles():
    from meshparam.solid.laplacian import min_dihedral_angle

    rng = np.random.default_rng(11)
    V, T = cube_grid(4)
    V = V + 0.03 * rng.standard_normal(V.shape)  # every tet a different shape, still positive
    assert min_dihedral_angle(V, T, candidates=1) == pytest.approx(tet_dihedral_angles(V, T).min(), rel=1e-12)
    # a sliver whose cosines round to 1: found, and measured exactly
    V2, T2 = two_tets()
    V2 = V2.copy()
    V2[4] = [0.3, 0.3, -1e-9]
    exact = tet_dihedral_angles(V2, T2).min()
    assert exact < 1e-8 and min_dihedral_angle(V2, T2) == exact
    assert np.isnan(min_dihedral_angle(V2, T2[:0]))

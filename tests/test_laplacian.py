"""Invariants of the cotangent and stretch Laplacians; cross-check with libigl."""
import numpy as np
import pytest
import scipy.sparse as sp
from conftest import icosphere, load

from meshparam.geometry import face_areas
from meshparam.surface.laplacian import COT_CLAMP, LaplacianPattern, cotangent_laplacian, cotangents, stretch_laplacian


def test_single_right_triangle_analytic():
    # right angle at vertex 0, 45 degrees at 1 and 2: cot = 0, 1, 1
    V = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    F = np.array([[0, 1, 2]])
    assert np.allclose(cotangents(V, F), [[0.0, 1.0, 1.0]])
    L = cotangent_laplacian(V, F).toarray()
    # w_12 = cot(angle at 0)/2 = 0, w_02 = cot(angle at 1)/2 = 1/2, w_01 = cot(angle at 2)/2 = 1/2
    expected = np.array([[1.0, -0.5, -0.5], [-0.5, 0.5, 0.0], [-0.5, 0.0, 0.5]])
    assert np.allclose(L, expected)


@pytest.mark.parametrize("name", ["knight_1k.off", "spot.obj", "bunny_7k.off"])
def test_invariants_and_libigl_on_real_meshes(name):
    import igl

    V, F = load(name)
    L = cotangent_laplacian(V, F)
    n = V.shape[0]
    assert np.abs(L @ np.ones(n)).max() < 1e-10 * np.abs(L.diagonal()).max()
    assert abs(L - L.T).max() == 0.0
    assert np.all(L.diagonal() > 0)
    # libigl's cotmatrix is negative semi-definite: ours is its negative
    Li = igl.cotmatrix(V, F)
    assert abs(L + Li).max() < 1e-9 * abs(Li).max()
    # the Dirichlet energy of the coordinate functions is twice the area
    assert np.isclose(0.5 * np.einsum("ij,ij->", V, L @ V), face_areas(V, F).sum(), rtol=1e-9)


def test_psd_with_sliver():
    V, F = icosphere(1)
    V = V.copy()
    # squash one face into a sliver with an angle of about 1e-7 degrees
    i, j, k = F[0]
    V[k] = 0.5 * (V[i] + V[j]) + 1e-9 * (V[k] - 0.5 * (V[i] + V[j]))
    C = cotangents(V, F)
    assert np.abs(C).max() <= COT_CLAMP * (1 + 1e-12)
    ev = np.linalg.eigvalsh(cotangent_laplacian(V, F).toarray())
    assert ev.min() > -1e-9 * ev.max()


def test_stretch_laplacian_identity_and_scaling():
    V, F = icosphere(2)
    L = cotangent_laplacian(V, F)
    assert abs(stretch_laplacian(V, F, V) - L).max() < 1e-12
    # f = c V: stretch factor sigma = 1/c^2, cotangents unchanged -> L_S = c^2 L_D
    c = 3.0
    assert abs(stretch_laplacian(V, F, c * V) - c * c * L).max() < 1e-9


def test_stretch_energy_identity():
    # 1/2 tr(f^T L_S(f) f) = sum_t |f(t)|^2 / |t|   (eq. 4.8)
    V, F = icosphere(2)
    rng = np.random.default_rng(0)
    U = V * (1 + 0.2 * rng.random((V.shape[0], 1))) + 0.02 * rng.standard_normal(V.shape)
    Ls = stretch_laplacian(V, F, U)
    lhs = 0.5 * np.einsum("ij,ij->", U, Ls @ U)
    rhs = (face_areas(U, F) ** 2 / face_areas(V, F)).sum()
    assert np.isclose(lhs, rhs, rtol=1e-10)
    assert np.abs(Ls @ np.ones(V.shape[0])).max() < 1e-10


def test_pattern_face_pair_positions():
    V, F = icosphere(1)
    P = LaplacianPattern(F, V.shape[0])
    pos = P.face_pair_positions()
    for a in range(3):
        for b in range(3):
            assert np.array_equal(P.row[pos[:, a, b]], F[:, a])
            assert np.array_equal(P.col[pos[:, a, b]], F[:, b])
    A = P.matrix(np.arange(P.nnz, dtype=float))
    assert isinstance(A, sp.csc_matrix) and A.nnz == P.nnz


@pytest.mark.parametrize("case", ["closed", "open", "duplicate_face"])
def test_pattern_twin_path_matches_general_path(case):
    """The half-edge construction of a closed manifold mesh gives the same pattern and positions as
    sorting every entry; an open mesh or a repeated face falls back to the sort and stays exact."""
    V, F = icosphere(2)
    if case == "open":
        F = F[1:]
    elif case == "duplicate_face":
        F = np.vstack([F, F[:1]])
    n = V.shape[0]
    P = LaplacianPattern(F, n)
    I = np.concatenate([F[:, (k + 1) % 3] for k in range(3)]).astype(np.int64)
    J = np.concatenate([F[:, (k + 2) % 3] for k in range(3)]).astype(np.int64)
    twin = LaplacianPattern.__new__(LaplacianPattern)
    twin.n = n
    fast = twin._twinned(I, J)
    assert (fast is None) == (case != "closed")
    ref = LaplacianPattern.__new__(LaplacianPattern)
    ref.n = n
    general = ref._general(I, J)
    assert np.array_equal(P.indices, ref.indices) and np.array_equal(P.indptr, ref.indptr)
    if fast is not None:
        for a, b in zip(fast, general):
            assert np.array_equal(a, b)
    # either way the assembled Laplacian is the dense sum of the corner terms
    w = np.random.default_rng(0).random(F.shape)
    dense = np.zeros((n, n))
    for k in range(3):
        i, j = F[:, (k + 1) % 3], F[:, (k + 2) % 3]
        np.add.at(dense, (i, j), -w[:, k])
        np.add.at(dense, (j, i), -w[:, k])
        np.add.at(dense, (i, i), w[:, k])
        np.add.at(dense, (j, j), w[:, k])
    assert np.allclose(P.assemble(w).toarray(), dense, atol=1e-14)



def test_intrinsic_delaunay_laplacian():
    """libigl's intrinsic Delaunay triangulation: our weights from its edge lengths give its cotangent
    matrix, no edge weight is negative, L 1 = 0, and on a Delaunay mesh (an icosphere) it is (4.2)."""
    import igl

    from meshparam.surface.laplacian import intrinsic_delaunay

    V, F = load("spot.obj")
    Fi, W = intrinsic_delaunay(V, F)
    assert Fi.shape == F.shape and (Fi != F).any()  # spot has non-Delaunay edges
    L = LaplacianPattern(Fi, len(V)).assemble(W)
    ref = -igl.intrinsic_delaunay_cotmatrix(V, F)[0]
    assert abs(L - ref).max() < 1e-12 * abs(ref).max()
    off = L.tocoo()
    assert off.data[off.row != off.col].max() <= 1e-12          # edge weights >= 0
    assert np.abs(L @ np.ones(len(V))).max() < 1e-10
    assert abs(L - L.T).max() < 1e-14
    # the mesh's own cotangent Laplacian has negative edge weights here
    own = cotangent_laplacian(V, F).tocoo()
    assert own.data[own.row != own.col].max() > 0
    Vi, Fico = icosphere(2)
    Fi2, W2 = intrinsic_delaunay(Vi, Fico)
    L2 = LaplacianPattern(Fi2, len(Vi)).assemble(W2)
    assert abs(L2 - cotangent_laplacian(Vi, Fico)).max() < 1e-12

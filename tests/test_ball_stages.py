"""VSEM's stages run one at a time (meshparam.maps.ball): each one's own contract, then their sequence
equals the whole map."""
import numpy as np
import pytest
from tetmeshes import ball_grid, cube_grid

from meshparam.backends import get_backend
from meshparam.errors import MeshValidationError
from meshparam.linalg.solvers import DirichletSolver
from meshparam.maps import ball
from meshparam.solid.bijectivity import inverted_tet_mask
from meshparam.solid.laplacian import tet_volumes
from meshparam.surface.bijectivity import folded_faces


@pytest.fixture(scope="module")
def solid():
    V, T = ball_grid(5)
    V = V * [2.0, 1.0, 0.5] + [3.0, -1.0, 7.0]  # an ellipsoid off the origin
    return ball.prepare_solid(V, T[:, [0, 1, 3, 2]], name="ellipsoid")  # every tet negative: oriented


def _plan(solid, method="refined"):
    return ball._plan(method, solid.n, None)


def test_prepare_orients_normalises_and_finds_the_boundary(solid):
    assert (tet_volumes(solid.V, solid.T) > 0).all()
    assert solid.vol.sum() == pytest.approx(4 * np.pi / 3, rel=1e-12)
    centroid = (solid.Vn[solid.T].mean(axis=1) * solid.vol[:, None]).sum(axis=0) / solid.vol.sum()
    assert np.abs(centroid).max() < 1e-12
    assert np.array_equal(np.flatnonzero(solid.fixed), solid.boundary)
    assert np.array_equal(np.unique(solid.Fb), solid.boundary)
    assert solid.vol_share.sum() == pytest.approx(4 * np.pi / 3, rel=1e-12)
    assert solid.face_share.sum() == pytest.approx(4 * np.pi / 3, rel=1e-12)
    assert "prepare" in solid.timings


def test_prepare_refuses_a_solid_without_interior_vertices():
    V, T = cube_grid(1)
    with pytest.raises(MeshValidationError, match="no_interior_vertices"):
        ball.prepare_solid(V, T, name="one cube")


def test_boundary_map_puts_the_boundary_on_the_sphere_and_nothing_else(solid):
    sphere, X = ball.boundary_map(solid, _plan(solid))
    assert np.abs(np.linalg.norm(X[solid.boundary], axis=1) - 1).max() < 1e-12
    assert not X[~solid.fixed].any()
    assert folded_faces(X, solid.Fb).size == 0
    assert sphere.U.shape == (solid.boundary.size, 3)


def test_harmonic_map_keeps_the_boundary_and_stays_inside(solid):
    _, X = ball.boundary_map(solid, _plan(solid))
    X, caps = ball.cap_tets(solid, X)
    assert caps["inverted_after"] == 0
    be = get_backend("numpy")
    g = ball.harmonic_map(solid, X, be, DirichletSolver(solid.pattern, solver="scipy"))
    assert np.array_equal(g[solid.fixed], X[solid.fixed])
    assert np.linalg.norm(g[~solid.fixed], axis=1).max() < 1
    # harmonic: each interior row is the weighted mean of its neighbours', so no interior vertex is extreme
    for axis in range(3):
        assert g[~solid.fixed, axis].max() < g[solid.fixed, axis].max()


def test_stretch_iterations_lower_the_energy_at_every_accepted_step(solid):
    be = get_backend("numpy")
    dsolver = DirichletSolver(solid.pattern, solver="scipy")
    _, X = ball.boundary_map(solid, _plan(solid))
    g0 = ball.harmonic_map(solid, X, be, dsolver)
    plan = ball._plan("newton", solid.n, 6)
    history = [ball.scaled_stretch_energy(solid.vol, solid.T, g0)]
    g = ball.stretch_iterations(solid, g0, plan, be, dsolver, tolerance=0.0, history=history)
    assert len(history) >= 2
    assert (np.diff(history) < 0).all()
    assert history[-1] == pytest.approx(ball.scaled_stretch_energy(solid.vol, solid.T, g), rel=1e-12)
    assert history[-1] >= 1.0 - 1e-12  # the energy's lower bound (Cauchy-Schwarz)
    assert np.array_equal(g[solid.fixed], g0[solid.fixed])  # (4.20) moves the interior only


def test_untangle_leaves_a_bijective_map_alone_and_unfolds_a_tangled_one(solid):
    be = get_backend("numpy")
    dsolver = DirichletSolver(solid.pattern, solver="scipy")
    _, X = ball.boundary_map(solid, _plan(solid))
    g = ball.harmonic_map(solid, X, be, dsolver)
    assert not inverted_tet_mask(g, solid.T).any()
    same, info = ball.untangle(solid, g)
    assert info is None and same is g
    tangled = g.copy()
    inner = np.flatnonzero(~solid.fixed)[0]
    tangled[inner] = -tangled[inner] + 0.3 * np.sign(tangled[inner] + 1e-3)  # through its star
    assert inverted_tet_mask(tangled, solid.T).any()
    untangled, info = ball.untangle(solid, tangled)
    assert info is not None and info["freed_vertices"] >= 1
    assert not inverted_tet_mask(untangled, solid.T).any()
    assert folded_faces(untangled, solid.Fb).size == 0


def test_the_stages_in_sequence_are_the_map(solid):
    V, T = solid.V, solid.T
    whole = ball.ball_volume_preserving_map_result(V, T, solver="scipy", backend="numpy")
    s = ball.prepare_solid(V, T, name="again")
    plan = _plan(s)
    _, X = ball.boundary_map(s, plan, solver="scipy", backend="numpy")
    X, caps = ball.cap_tets(s, X)
    be = get_backend("numpy")
    dsolver = ball._volume_solver(s, plan, "scipy")
    g = ball.harmonic_map(s, X, be, dsolver)
    history = [ball.scaled_stretch_energy(s.vol, s.T, g)]
    g = ball.stretch_iterations(s, g, plan, be, dsolver, tolerance=1e-6, history=history)
    g, steps = ball.refine(s, g, plan, caps=caps, be=be, dsolver=dsolver, history=history, gn_iterations=30,
                           lbfgs_iterations=None, solver="scipy")
    np.testing.assert_allclose(g, whole.U, atol=1e-12)
    assert history == pytest.approx(whole.energy_history, rel=1e-12)
    assert steps["lbfgs"] is not None and not inverted_tet_mask(g, s.T).any()


def test_a_boundary_map_packed_into_a_cap_is_refused_with_exit_3(solid):
    from meshparam.errors import NotRepresentableError

    sphere, X = ball.boundary_map(solid, _plan(solid))  # a good one passes
    Fb_local = np.searchsorted(solid.boundary, solid.Fb)
    ball._check_boundary_image(solid, X[solid.boundary], Fb_local)
    cap = X[solid.boundary] * [0.05, 0.05, 1.0] + [0.0, 0.0, 2.0]  # every point near the north pole
    cap /= np.linalg.norm(cap, axis=1, keepdims=True)
    with pytest.raises(NotRepresentableError, match="no ball map fits its boundary map") as err:
        ball._check_boundary_image(solid, cap, Fb_local)
    assert err.value.exit_code == 3

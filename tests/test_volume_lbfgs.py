"""The preconditioned L-BFGS of the ball map and its barrier energy."""
import numpy as np
import pytest
from tetmeshes import ball_grid

from meshparam.geometry import face_areas
from meshparam.linalg.solvers import DirichletSolver
from meshparam.linalg.threads import parallel_blas, serial_blas
from meshparam.maps.ball import normalize_solid
from meshparam.maps.lbfgs import preconditioned_lbfgs
from meshparam.maps.volume_lbfgs import BarrierVolumeEnergy, refine_ball_lbfgs
from meshparam.solid.bijectivity import inverted_tets
from meshparam.solid.laplacian import TetLaplacianPattern, tet_cotangent_edge_weights, tet_volumes
from meshparam.solid.validation import boundary_faces
from meshparam.surface.bijectivity import folded_faces


def _setup(k=4):
    V, T = ball_grid(k)
    Vn = normalize_solid(V, T)
    Fb = boundary_faces(T)
    boundary = np.zeros(len(V), dtype=bool)
    boundary[np.unique(Fb)] = True
    return Vn, T, Fb, boundary, np.abs(tet_volumes(Vn, T)), face_areas(Vn, Fb)


def _cotangent_metric(Vn, T):
    """The inverse of the source's cotangent Laplacian, diagonal raised 1 %: the L-BFGS metric."""
    P = TetLaplacianPattern(T, len(Vn))
    data = P.assemble_data(tet_cotangent_edge_weights(Vn, T))
    data[P.diag_pos] *= 1.01
    return DirichletSolver(P).preconditioner(data)


def _squeezed(Vn, boundary):
    U = Vn / np.linalg.norm(Vn[boundary], axis=1).max()
    U[boundary] /= np.linalg.norm(U[boundary], axis=1, keepdims=True)
    r = np.linalg.norm(U, axis=1, keepdims=True)
    return U * (0.3 + 0.7 * r)  # a radial squeeze: bijective, the centre's volumes shrunk


def test_energy_gradient_matches_finite_differences():
    Vn, T, Fb, boundary, vol, area = _setup()
    U = _squeezed(Vn, boundary)
    energy = BarrierVolumeEnergy(T, Fb, boundary, vol, area, face_weight=0.3)
    x = U.ravel().copy()
    E, _ = energy(x)
    assert np.isfinite(E) and E > 0
    _check_gradient(energy, x, seed=1)


def _check_gradient(fun, x, *, seed, h=1e-6):
    """Directional derivatives of ``fun`` along three random directions against central differences."""
    _, g = fun(x)
    rng = np.random.default_rng(seed)
    for _ in range(3):
        d = rng.standard_normal(x.size)
        fd = (fun(x + h * d)[0] - fun(x - h * d)[0]) / (2 * h)
        assert abs(fd - g @ d) < 1e-6 * max(1.0, abs(fd))


@pytest.mark.parametrize("form", ["geometric", "ratio", "log"])
def test_star_energy_gradient_matches_finite_differences(form):
    Vn, T, Fb, boundary, vol, area = _setup()
    U = _squeezed(Vn, boundary)
    energy = BarrierVolumeEnergy(T, Fb, boundary, vol, area, star_weight=1.0, tet_weight=0.1, star_form=form)
    x = U.ravel().copy()
    star_only = BarrierVolumeEnergy(T, Fb, boundary, vol, area, star_weight=1.0, tet_weight=0.0, star_form=form)
    assert np.isfinite(energy(x)[0]) and star_only(x)[0] > 0
    _check_gradient(energy, x, seed=3)
    _check_gradient(star_only, x, seed=4)


@pytest.mark.parametrize("form", ["geometric", "ratio", "log"])
def test_star_energy_is_zero_at_the_source_volumes(form):
    Vn, T, Fb, boundary, vol, area = _setup()
    U = _squeezed(Vn, boundary)
    vU = tet_volumes(U, T)
    cone = np.einsum("ij,ij->i", U[Fb[:, 0]], np.cross(U[Fb[:, 1]], U[Fb[:, 2]])) / 6.0
    E, _ = BarrierVolumeEnergy(T, Fb, boundary, vU, cone, star_weight=1.0, star_form=form)(U.ravel())
    assert E < 1e-24
    # and it is what (6.1) measures: D = sum_v |a_v - b_v| / 4 > 0 exactly where E_star > 0
    assert BarrierVolumeEnergy(T, Fb, boundary, vol, area, star_weight=1.0, tet_weight=0.0,
                               star_form=form)(U.ravel())[0] > 1e-4


def test_star_forms_agree_to_second_order_and_are_their_documented_sums():
    Vn, T, Fb, boundary, vol, area = _setup()
    U = _squeezed(Vn, boundary)

    def star_energy(X, form):
        return BarrierVolumeEnergy(T, Fb, boundary, vol, area, star_weight=1.0, tet_weight=0.0,
                                   star_form=form)(X.ravel())[0]

    # near the source all three are sum (a - b)^2 / (4 a) to second order
    Vs = Vn.copy()
    Vs[~boundary] *= 1.0 + 1e-3 * np.sin(7.0 * Vn[~boundary, :1])
    Vs[boundary] /= np.linalg.norm(Vs[boundary], axis=1, keepdims=True)
    small = [star_energy(Vs, f) for f in ("geometric", "ratio", "log")]
    assert small[0] > 0
    np.testing.assert_allclose(small, small[0], rtol=0.02)
    # away from the source, each is its documented sum over the stars' volume shares a (source), b (image)
    a = np.bincount(T.ravel(), weights=np.repeat(vol / vol.sum(), 4), minlength=len(Vn))
    vU = tet_volumes(U, T)
    b = np.bincount(T.ravel(), weights=np.repeat(vU / vU.sum(), 4), minlength=len(Vn))
    assert (b / a).min() < 0.5 and (b / a).max() > 1.2  # the squeeze crushes the centre's stars
    expected = {"geometric": ((b - a) ** 2 / (4 * np.sqrt(a * b))).sum(), "ratio": ((b - a) ** 2 / (4 * a)).sum(),
                "log": (a / 4 * np.log(b / a) ** 2).sum()}
    for form, value in expected.items():
        assert abs(star_energy(U, form) - value) < 1e-12 * value
    assert expected["ratio"] < expected["geometric"] < expected["log"]  # compressions dominate here


def test_energy_is_zero_for_a_volume_preserving_map_and_infinite_when_inverted():
    Vn, T, Fb, boundary, vol, area = _setup()
    # the identity's own volumes and cone volumes are the shares: E = 0 (up to the boundary's
    # projection, so compare the map with itself as the source)
    U = _squeezed(Vn, boundary)
    vU = tet_volumes(U, T)
    cone = np.einsum("ij,ij->i", U[Fb[:, 0]], np.cross(U[Fb[:, 1]], U[Fb[:, 2]])) / 6.0
    E, _ = BarrierVolumeEnergy(T, Fb, boundary, vU, cone)(U.ravel())
    assert E < 1e-24
    X = U.copy()
    inner = np.flatnonzero(~boundary)[0]
    X[inner] += 5.0  # throws a vertex far outside: its tets invert
    assert inverted_tets(X, T) > 0
    assert BarrierVolumeEnergy(T, Fb, boundary, vol, area)(X.ravel()) == (np.inf, None)


def _quadratic(seed):
    """``(fun, A^-1, minimiser)`` of ``x.A.x / 2 - b.x`` with a random SPD ``A`` (30 x 30)."""
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((30, 30))
    A = M @ M.T + 30 * np.eye(30)
    b = rng.standard_normal(30)
    return (lambda x: (0.5 * x @ A @ x - b @ x, A @ x - b)), np.linalg.inv(A), np.linalg.solve(A, b)


def test_lbfgs_with_the_exact_inverse_as_metric_solves_a_quadratic_at_once():
    fun, Ainv, xmin = _quadratic(0)
    x, info = preconditioned_lbfgs(fun, np.zeros(30), lambda v: Ainv @ v, iterations=2, rel_tolerance=0.0)
    # the first step is scaled down (first_step), the second, with gamma = 1, lands on the minimum
    assert info["iterations"] == 2
    np.testing.assert_allclose(x, xmin, atol=1e-9)
    # with the identity as metric it needs many more iterations for the same accuracy
    x2, info2 = preconditioned_lbfgs(fun, np.zeros(30), lambda v: v, iterations=3, rel_tolerance=0.0)
    assert np.abs(x2 - xmin).max() > 1e-6


def test_a_refreshed_metric_replaces_the_old_one_and_its_kept_pairs():
    fun, Ainv, xmin = _quadratic(1)
    calls = []

    def refresh(it, x):
        calls.append(it)
        return (lambda v: Ainv @ v) if it == 3 else None

    # identity metric for 3 iterations, then the exact inverse: the pairs' K^-1 y are recomputed in it
    # and gamma = s.y / y.K^-1 y = 1, so the next step lands on the minimum
    x, info = preconditioned_lbfgs(fun, np.zeros(30), lambda v: v, iterations=4, rel_tolerance=0.0, refresh=refresh)
    assert calls == [1, 2, 3, 4]
    np.testing.assert_allclose(x, xmin, atol=1e-8)
    x2, _ = preconditioned_lbfgs(fun, np.zeros(30), lambda v: v, iterations=4, rel_tolerance=0.0)
    assert np.abs(x2 - xmin).max() > 1e-6


def test_a_refused_trial_is_refused_on_its_determinants_alone(monkeypatch):
    import meshparam.maps.volume_lbfgs as vl

    Vn, T, Fb, boundary, vol, area = _setup()
    U = _squeezed(Vn, boundary)
    energy = BarrierVolumeEnergy(T, Fb, boundary, vol, area)
    x = U.ravel()
    E, G = energy(x)
    assert np.isfinite(E) and G.shape == (U.size,)
    gradient_terms = []
    real = vl._tet_gradients
    monkeypatch.setattr(vl, "_tet_gradients", lambda *a: gradient_terms.append(1) or real(*a))
    X = U.copy()
    X[np.flatnonzero(~boundary)[0]] += 5.0
    assert energy(X.ravel()) == (np.inf, None)
    assert gradient_terms == [] and energy._last[0] is x  # no gradient work; the last admissible point kept
    # the admissible evaluation after it is the same as before, its gradient terms computed once
    E2, G2 = energy(U.ravel())
    assert E2 == E and np.array_equal(G2, G) and gradient_terms == [1]


def test_refinement_lowers_the_energy_keeps_the_map_bijective_and_the_boundary_on_the_sphere():
    Vn, T, Fb, boundary, vol, area = _setup()
    U = _squeezed(Vn, boundary)
    P = TetLaplacianPattern(T, len(Vn))
    data = P.assemble_data(np.ones((len(T), 6)))  # any SPD metric serves; the graph Laplacian here
    data[P.diag_pos] *= 1.01
    precond = DirichletSolver(P).preconditioner(data)
    R, info = refine_ball_lbfgs(U, T, boundary, Fb, vol, area, precond, iterations=30)
    assert info["energy_after"] < 0.05 * info["energy_before"]
    assert inverted_tets(R, T) == 0 and folded_faces(R, Fb).size == 0
    np.testing.assert_allclose(np.linalg.norm(R[boundary], axis=1), 1.0, atol=1e-12)


def test_star_phase_lowers_the_total_volume_distortion():
    from meshparam.solid.bijectivity import tet_volume_metrics

    Vn, T, Fb, boundary, vol, area = _setup()
    U = _squeezed(Vn, boundary)
    precond = _cotangent_metric(Vn, T)
    A, _ = refine_ball_lbfgs(U, T, boundary, Fb, vol, area, precond, iterations=30)
    B, info = refine_ball_lbfgs(U, T, boundary, Fb, vol, area, precond, iterations=20, star_iterations=10)
    assert info["star"]["energy_after"] < info["star"]["energy_before"]
    assert inverted_tets(B, T) == 0 and folded_faces(B, Fb).size == 0
    np.testing.assert_allclose(np.linalg.norm(B[boundary], axis=1), 1.0, atol=1e-12)
    DA = tet_volume_metrics(Vn, T, A)["total_volume_distortion"]
    DB = tet_volume_metrics(Vn, T, B)["total_volume_distortion"]
    assert DB < 0.8 * DA


def test_preconditioner_shares_the_analysis_and_inverts_the_matrix():
    Vn, T, *_ = _setup(3)
    P = TetLaplacianPattern(T, len(Vn))
    data = P.assemble_data(tet_cotangent_edge_weights(Vn, T))
    data[P.diag_pos] *= 1.01
    solver = DirichletSolver(P)
    apply = solver.preconditioner(data)
    b = np.random.default_rng(2).standard_normal((len(Vn), 3))
    x = apply(b)
    np.testing.assert_allclose(P.matrix(data) @ x, b, atol=1e-9)


def test_blas_thread_limits_nest_and_restore():
    from threadpoolctl import threadpool_info

    before = [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]
    with serial_blas():
        assert all(i["num_threads"] == 1 for i in threadpool_info() if i["user_api"] == "blas")
        with parallel_blas():
            assert [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"] == before
        assert all(i["num_threads"] == 1 for i in threadpool_info() if i["user_api"] == "blas")
    assert [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"] == before


def test_local_damping_keeps_the_map_bijective_and_the_rest_of_the_step():
    from meshparam.maps.lbfgs import retract
    from meshparam.maps.volume_lbfgs import _local_damping

    Vn, T, Fb, boundary, vol, area = _setup()
    U = _squeezed(Vn, boundary)
    rng = np.random.default_rng(4)
    step = np.zeros_like(U)
    inner = np.flatnonzero(~boundary)
    step[inner[:3]] = 0.5 * rng.standard_normal((3, 3))  # throws three interior vertices about
    step[inner[3:]] = 1e-4 * rng.standard_normal((len(inner) - 3, 3))  # and nudges the others
    X, _ = retract(U + step, boundary)
    assert inverted_tets(X, T) > 0
    damped = _local_damping(T, Fb, boundary)(U.ravel(), step.ravel()).reshape(U.shape)
    X, _ = retract(U + damped, boundary)
    assert inverted_tets(X, T) == 0 and folded_faces(X, Fb).size == 0
    # only vertices of tets that would invert are damped
    kept = (damped == step).all(axis=1)
    assert kept.sum() > 0.8 * len(U) and not kept[inner[:3]].all()


def test_distortion_is_that_of_the_metrics_and_keep_best_returns_the_lowest():
    from meshparam.solid.bijectivity import tet_volume_metrics

    Vn, T, Fb, boundary, vol, area = _setup()
    U = _squeezed(Vn, boundary)
    energy = BarrierVolumeEnergy(T, Fb, boundary, vol, area)
    assert abs(energy.distortion(U.ravel()) - tet_volume_metrics(Vn, T, U)["total_volume_distortion"]) < 1e-15
    # after an evaluation at x the volumes are reused for x itself, and only for it
    x, y = U.ravel().copy(), (1.01 * U).ravel()
    energy(x)
    assert energy.distortion(x) == energy.distortion(x.copy())
    energy(y)
    assert energy._last[0] is y and energy.distortion(x) == energy.distortion(x.copy())
    precond = _cotangent_metric(Vn, T)
    R, info = refine_ball_lbfgs(U, T, boundary, Fb, vol, area, precond, iterations=0, star_iterations=8,
                                keep_best=True)
    D = tet_volume_metrics(Vn, T, R)["total_volume_distortion"]
    assert abs(D - info["star"]["distortion"]) < 1e-15
    assert D < tet_volume_metrics(Vn, T, U)["total_volume_distortion"]
    assert 0 <= info["star"]["best_iteration"] <= info["star"]["iterations"]


def test_star_phase_falls_back_to_the_log_form_where_it_stalls(monkeypatch):
    import meshparam.maps.volume_lbfgs as vl
    from meshparam.solid.bijectivity import tet_volume_metrics

    Vn, T, Fb, boundary, vol, area = _setup()
    U = _squeezed(Vn, boundary)
    precond = _cotangent_metric(Vn, T)
    D0 = tet_volume_metrics(Vn, T, U)["total_volume_distortion"]
    _, info = refine_ball_lbfgs(U, T, boundary, Fb, vol, area, precond, iterations=0, star_iterations=12)
    assert info["star"]["form"] == vl.STAR_FORM and "probe_distortion" not in info["star"]
    # a probe that asks more than any iteration gives: after its iterations the rest runs in the log form
    monkeypatch.setattr(vl, "STAR_PROBE_GAIN", 1.0)
    R, info = refine_ball_lbfgs(U, T, boundary, Fb, vol, area, precond, iterations=0, star_iterations=12)
    star = info["star"]
    assert star["form"] == f"{vl.STAR_FORM}, then {vl.STAR_FALLBACK_FORM}"
    assert star["tet_weight"] == vl.STAR_FALLBACK_TET_WEIGHT
    assert star["probe_distortion"][0] == pytest.approx(D0, rel=1e-12)
    assert star["iterations"] == 12 and star["probe_distortion"][1] < D0
    assert inverted_tets(R, T) == 0 and folded_faces(R, Fb).size == 0
    assert tet_volume_metrics(Vn, T, R)["total_volume_distortion"] < star["probe_distortion"][1]
    # robust_star: the log form from the start, no probe
    _, info = refine_ball_lbfgs(U, T, boundary, Fb, vol, area, precond, iterations=0, star_iterations=6,
                                robust_star=True)
    assert info["star"]["form"] == vl.STAR_FALLBACK_FORM and "probe_distortion" not in info["star"]

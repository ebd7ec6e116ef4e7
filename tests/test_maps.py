"""CEM and SEM: analytic cases, invariances, contracts (radius, rows, orientation, folds)."""
import inspect

import numpy as np
import pytest
from conftest import icosphere, load

import meshparam as mp
from meshparam.geometry import signed_volume
from meshparam.surface.bijectivity import folded_faces
from meshparam.surface.metrics import angle_distortion, sphere_distortion


def _best_rotation(A, B):
    """Orthogonal R (det +1) minimising |A R - B|."""
    U, _, Vt = np.linalg.svd(A.T @ B)
    D = np.diag([1, 1, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def _ellipsoid(a=1.0, b=1.5, c=2.0, level=3):
    V, F = icosphere(level)
    return V * np.array([a, b, c]), F


def test_icosphere_maps_to_itself_conformal(ico3):
    V, F = ico3
    res = mp.spherical_conformal_map_result(V, F)
    R = _best_rotation(V, res.U)
    assert np.abs(V @ R - res.U).max() < 5e-3
    m = res.metrics
    assert m["angle_distortion_mean_deg"] < 0.1
    assert m["area_ratio_sd"] < 5e-3
    assert m["folded_faces"] == 0


def test_icosphere_maps_to_itself_equiareal(ico3):
    V, F = ico3
    res = mp.spherical_area_preserving_map_result(V, F)
    R = _best_rotation(V, res.U)
    assert np.abs(V @ R - res.U).max() < 5e-3
    assert res.metrics["area_ratio_sd"] < 1e-3
    assert res.metrics["folded_faces"] == 0


def test_ellipsoid_converges_under_refinement():
    # a smooth ellipsoid has an exact conformal and an exact equiareal sphere map: the
    # discrete distortion must shrink as the mesh is refined
    c3, c4 = (mp.spherical_conformal_map_result(*_ellipsoid(level=lv)).metrics for lv in (3, 4))
    # the Gauss-Newton refinement alone: the barrier descent after it (which area_tolerance=0 lets run)
    # goes on past the discretisation error at either level
    e3, e4 = (mp.spherical_area_preserving_map_result(*_ellipsoid(level=lv), area_tolerance=0.0, max_iterations=8,
                                               descent=False).metrics for lv in (3, 4))
    assert c4["angle_distortion_mean_deg"] < 0.6 * c3["angle_distortion_mean_deg"]
    assert c4["angle_distortion_mean_deg"] < 0.7
    assert e4["area_ratio_sd"] < 0.6 * e3["area_ratio_sd"] and e4["area_ratio_sd"] < 2e-3
    assert c4["folded_faces"] == 0 and e4["folded_faces"] == 0
    # the equiareal map trades angles for areas
    assert e4["area_ratio_sd"] < 0.05 * c4["area_ratio_sd"]
    assert e4["angle_distortion_mean_deg"] > c4["angle_distortion_mean_deg"]


@pytest.mark.parametrize("fn", [mp.spherical_conformal_map_result, mp.spherical_area_preserving_map_result])
def test_rigid_motion_and_scale_do_not_change_distortion(fn):
    V, F = load("spot.obj")
    th = 0.7
    R = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    R = R @ np.array([[1, 0, 0], [0, np.cos(1.1), -np.sin(1.1)], [0, np.sin(1.1), np.cos(1.1)]])
    V2 = 37.0 * V @ R.T + np.array([5.0, -2.0, 100.0])
    m1 = fn(V, F).metrics
    m2 = fn(V2, F).metrics
    for key in ("angle_distortion_mean_deg", "area_ratio_sd", "area_distortion"):
        assert np.isclose(m1[key], m2[key], rtol=1e-3, atol=1e-6), key


@pytest.mark.parametrize("fn", [mp.spherical_conformal_map, mp.spherical_area_preserving_map])
def test_contract_radius_rows_orientation_input_untouched(fn):
    V, F = load("knight_1k.off")
    V0, F0 = V.copy(), F.copy()
    U = fn(V, F)
    assert U.shape == V.shape
    assert np.abs(np.linalg.norm(U, axis=1) - 1).max() < 1e-9
    assert signed_volume(U, F) > 0
    assert folded_faces(U, F).size == 0
    assert np.array_equal(V, V0) and np.array_equal(F, F0)


def test_inward_oriented_input_keeps_its_orientation():
    V, F = load("spot.obj")
    Fi = F[:, ::-1].copy()  # every face flipped: a consistently inward-facing mesh
    U = mp.spherical_conformal_map(V, Fi)
    assert signed_volume(U, Fi) < 0
    assert folded_faces(U, Fi, orientation=-1.0).size == 0


def test_paper_sem_is_worse_than_refined():
    V, F = load("spot.obj")
    paper = mp.spherical_area_preserving_map_result(V, F, method="paper", max_iterations=20)
    refined = mp.spherical_area_preserving_map_result(V, F)
    assert refined.metrics["area_ratio_sd"] < 0.5 * paper.metrics["area_ratio_sd"]
    assert refined.metrics["folded_faces"] == 0
    # the energy history of the refined map decreases
    h = np.array(refined.energy_history)
    assert np.all(np.diff(h) <= 1e-12)


def test_cem_energy_decreases_and_result_report():
    V, F = load("bunny_7k.off")
    res = mp.spherical_conformal_map_result(V, F, laplacian="cotangent", mobius="none", polish=False)
    h = np.array(res.energy_history)
    # the conformal energy E_D - A of the start and the iterates: non-negative for the cotangent
    # Laplacian (E_D of a triangle is at least its area), far below the start's at the end, and the
    # map returned is the iterate of least energy (without the angle polish, which trades it for angles)
    assert np.all(h >= -1e-9) and h.min() < 0.5 * h[0]
    from meshparam.geometry import normalize_surface
    from meshparam.maps.conformal import conformal_energy
    from meshparam.surface.laplacian import LaplacianPattern, cotangent_corner_weights

    Vn = normalize_surface(V, F)[0]
    pat = LaplacianPattern(F, V.shape[0])
    E = conformal_energy(pat.matrix(pat.assemble_data(cotangent_corner_weights(Vn, F))), res.U, F)
    assert np.isclose(E, h.min(), rtol=1e-6)
    rep = res.report()
    assert rep["method"] == "conformal" and rep["metrics"]["folded_faces"] == 0
    assert "total" in rep["timings_s"]


def test_metrics_identity_is_zero():
    V, F = icosphere(2)
    m = sphere_distortion(V, F, V)
    assert m["angle_distortion_mean_deg"] == 0 and m["area_distortion"] < 1e-15
    assert np.isclose(m["area_ratio_mean"], 1) and m["area_ratio_sd"] < 1e-12


FAST = ["knight_1k.off", "bumpy_sphere_2k.off", "spot.obj", "bunny_7k.off", "fandisk.obj"]
SLOW = ["max_planck_18k.obj", "david_head_21k.obj", "brain_25k.obj", "bimba_50k.obj",
        "bulldog_100k.obj", "lion_100k.obj"]


def _check_clean(name):
    V, F = load(name)
    for fn in (mp.spherical_conformal_map, mp.spherical_area_preserving_map):
        U = fn(V, F, name=name)
        assert np.abs(np.linalg.norm(U, axis=1) - 1).max() < 1e-9
        assert folded_faces(U, F).size == 0, (name, fn.__name__)
        assert signed_volume(U, F) > 0


@pytest.mark.parametrize("name", FAST)
def test_clean_meshes_no_folds(name):
    _check_clean(name)


@pytest.mark.slow
@pytest.mark.parametrize("name", SLOW)
def test_clean_meshes_no_folds_large(name):
    _check_clean(name)


@pytest.mark.slow
def test_sem_stops_refining_candidates_once_one_is_within_the_area_tolerance(monkeypatch):
    """bulldog_100k: the published warm-up's last iterate, refined, is within ``area_tolerance`` (log-area RMS),
    so its early iterate (kept for limbs, D9) is not refined too: one refinement, the same SD (0.0101)."""
    import meshparam.maps.equiareal as eq

    calls = []
    refine = eq.refine_equiareal

    def counted(*args, **kwargs):
        calls.append(1)
        return refine(*args, **kwargs)

    monkeypatch.setattr(eq, "refine_equiareal", counted)
    res = mp.spherical_area_preserving_map_result(*load("bulldog_100k.obj"))
    assert res.metrics["folded_faces"] == 0 and res.metrics["area_ratio_sd"] < 0.0102
    assert len(calls) == 1


def test_refined_sem_is_fold_free_where_the_published_one_folds():
    # on the 7K bunny, Alg. 4.3 as published folds faces (the paper reports folds on its bunny too),
    # which only the repair removes; the refined method never folds and ends with a lower SD
    V, F = load("bunny_7k.off")
    paper = mp.spherical_area_preserving_map_result(V, F, method="paper")
    refined = mp.spherical_area_preserving_map_result(V, F)
    assert paper.repaired_faces > 0
    assert refined.metrics["folded_faces"] == 0
    assert refined.metrics["area_ratio_sd"] < paper.metrics["area_ratio_sd"]


def test_mobius_balance_centres_the_barycentre_with_the_analytic_jacobian():
    from meshparam.maps.mobius import _barycentre, ball_translation, mobius_balance

    rng = np.random.default_rng(0)
    V, F = load("spot.obj")
    U = mp.spherical_conformal_map(V, F, mobius=False)
    w = rng.random(len(F)) + 0.5
    wv = np.bincount(F.ravel(), weights=np.repeat(w / w.sum() / 3.0, 3), minlength=len(U))
    c = np.array([0.1, -0.2, 0.05])
    b, J = _barycentre(U, c, wv, jacobian=True)
    np.testing.assert_allclose(b, wv @ ball_translation(U, c), atol=1e-14)
    h = 1e-6
    Jfd = np.column_stack([(_barycentre(U, c + h * e, wv)[0] - _barycentre(U, c - h * e, wv)[0]) / (2 * h)
                           for e in np.eye(3)])
    np.testing.assert_allclose(J, Jfd, atol=1e-7)
    # the balanced map's barycentre is at the origin, and it is still a map onto the unit sphere
    X = mobius_balance(U, F, w)
    assert np.linalg.norm(wv @ X) < 1e-9 < np.linalg.norm(wv @ U)
    np.testing.assert_allclose(np.linalg.norm(X, axis=1), 1.0, atol=1e-12)


def _solves_the_dense_system(system, P, E, J, w, smoothing, blocks, scale, rng):
    """Whether ``system``'s solve with ``blocks`` solves ``sum_e w_e J_e J_e^T + scale (L kron I_b)`` built
    densely, corner by corner, from the elements ``E``."""
    n, b = P.n, J.shape[2]
    H = np.zeros((b * n, b * n))
    for e in range(len(E)):
        for a in range(E.shape[1]):
            for c in range(E.shape[1]):
                ia, ic = E[e, a], E[e, c]
                H[b * ia:b * ia + b, b * ic:b * ic + b] += w[e] * np.outer(J[e, a], J[e, c])
    H += scale * np.kron(P.matrix(smoothing).toarray(), np.eye(b)) + 1e-12 * scale * np.eye(b * n)
    rhs = rng.standard_normal((n, b))
    y = system.solve(blocks, rhs, what="test")
    return np.allclose(H @ y.ravel(), rhs.ravel(), rtol=0, atol=1e-9 * np.abs(rhs).max() * np.abs(H).max())


@pytest.mark.parametrize("chunk,ordering", [(None, "amd"), (7 * 36, "amd"), (7 * 36, "metis")])
def test_gauss_newton_block_system_matches_a_dense_assembly(monkeypatch, chunk, ordering):
    # sum_e w_e J_e J_e^T + mu' (L kron I_2) assembled on the pattern and solved, against the same matrix
    # built densely; assembled 7 faces at a time, the blocks are those of one chunk to the bit
    from meshparam.maps import gauss_newton
    from meshparam.maps.gauss_newton import BlockSystem
    from meshparam.surface.laplacian import LaplacianPattern, cotangent_corner_weights

    V, F = icosphere(1)
    m, b = len(F), 2
    P = LaplacianPattern(F, len(V))
    rng = np.random.default_rng(5)
    J = rng.standard_normal((m, 3, b))
    w = rng.uniform(0.5, 2.0, m)
    smoothing = P.assemble_data(cotangent_corner_weights(V, F))
    whole, _ = BlockSystem(P, P.face_pair_positions(), b).blocks(J, w, smoothing, 0.1)
    if chunk:
        monkeypatch.setattr(gauss_newton, "BLOCK_CHUNK", chunk)
    system = BlockSystem(P, P.face_pair_positions(), b, ordering=ordering)
    blocks, scale = system.blocks(J, w, smoothing, 0.1)
    assert np.array_equal(blocks, whole) and scale > 0
    assert _solves_the_dense_system(system, P, F, J, w, smoothing, blocks, scale, rng)


def test_gauss_newton_block_system_of_tets_matches_a_dense_assembly(monkeypatch):
    # the ball's 3 x 3 blocks (each transposed into the CSC gather), assembled 5 tets at a time
    from tetmeshes import cube_grid

    from meshparam.maps import gauss_newton
    from meshparam.maps.gauss_newton import BlockSystem
    from meshparam.solid.laplacian import TetLaplacianPattern

    V, T = cube_grid(2)
    k, b = len(T), 3
    P = TetLaplacianPattern(T, len(V))
    monkeypatch.setattr(gauss_newton, "BLOCK_CHUNK", 5 * 144)
    system = BlockSystem(P, P.tet_pair_positions(T), b, solver="scipy")
    rng = np.random.default_rng(7)
    J = rng.standard_normal((k, 4, b))
    w = rng.uniform(0.5, 2.0, k)
    smoothing = P.assemble_data(np.ones((k, 6)))  # the graph Laplacian of the tets' edges
    blocks, scale = system.blocks(J, w, smoothing, 0.1)
    assert _solves_the_dense_system(system, P, T, J, w, smoothing, blocks, scale, rng)


def test_best_angle_options_on_the_icosphere_and_spot(ico3):
    """The intrinsic Delaunay Laplacian and the angle Möbius search keep the analytic case (an
    icosphere is Delaunay: its map is still a rotation of itself) and lower Spot's angle distortion;
    the angle search never returns a map with a higher mean than its start."""
    from meshparam.maps.mobius import mobius_minimize_angles

    V, F = ico3
    res = mp.spherical_conformal_map_result(V, F, laplacian="intrinsic_delaunay", mobius="angle")
    R = _best_rotation(V, res.U)
    assert np.abs(V @ R - res.U).max() < 5e-3 and res.metrics["angle_distortion_mean_deg"] < 0.1
    assert res.info["best_angles"] is True
    V, F = load("spot.obj")
    # the options compared before the angle polish, which tests/test_angle_polish.py checks
    base = mp.spherical_conformal_map_result(V, F, laplacian="cotangent", mobius="area", polish=False)
    idt = mp.spherical_conformal_map_result(V, F, laplacian="intrinsic_delaunay", mobius="area", polish=False)
    best = mp.spherical_conformal_map_result(V, F, polish=False)  # the other defaults
    a = [r.metrics["angle_distortion_mean_deg"] for r in (base, idt, best)]
    assert a[2] < a[1] <= a[0] and a[2] < a[0] - 0.05
    for r in (idt, best):
        assert r.metrics["folded_faces"] == 0 and r.metrics["radius_error_max"] < 1e-9
        assert signed_volume(r.U, F) * signed_volume(V, F) > 0
    U = base.U
    Un = mobius_minimize_angles(V, F, U)
    assert angle_distortion(V, F, Un).mean() <= angle_distortion(V, F, U).mean()
    assert np.abs(np.linalg.norm(Un, axis=1) - 1).max() < 1e-12
    with pytest.raises(ValueError, match="laplacian"):
        mp.spherical_conformal_map(V, F, laplacian="uniform")
    with pytest.raises(ValueError, match="mobius"):
        mp.spherical_conformal_map(V, F, mobius="volume")


def test_extreme_start_damped_warm_up_knight():
    """The knight's conformal map crushes faces to 1e-7 of their share, and the first (4.10) step folds:
    from such an extreme start the warm-up is damped locally (fold-free) instead of refused. The refined
    map stays fold-free and far closer to equiareal than without warm-up (SD 2.63 before this rule)."""
    V, F = load("knight_1k.off")
    refined = mp.spherical_area_preserving_map_result(V, F)
    assert refined.info["sem_iterations"] >= 1
    assert refined.metrics["folded_faces"] == 0
    assert refined.metrics["area_ratio_sd"] < 1.0
    # the rule only acts on extreme starts: the bunny's third step still ends its warm-up
    bunny = mp.spherical_area_preserving_map_result(*load("bunny_7k.off"))
    assert bunny.info["sem_iterations"] == 2


def test_tutte_start_when_the_iterated_starts_fold(monkeypatch):
    """If the conformal and the uniform-weight starts both keep folds after the repair (seen on an fTetWild
    knight's boundary), SEM starts from the uniform-weight initial map alone (a Tutte embedding) and ends
    fold-free; if that folds too, a NumericalError names all three."""
    from meshparam.errors import NumericalError
    from meshparam.maps import equiareal

    real_core, real_repair = equiareal.conformal_core, equiareal.repair_sphere_folds
    calls = []

    def core(*args, **kw):
        calls.append((kw.get("weights", "cotangent"), kw["max_iterations"]))
        U, *rest = real_core(*args, **kw)
        if kw["max_iterations"] > 0 or FOLD_ALL:
            U = U.copy()
            U[:, 2] *= -1.0  # a mirrored map: every face folded
        return (U, *rest)

    def repair(Vn, F, U, orientation):
        return (U, 0) if folded_faces(U, F, orientation=orientation).size == F.shape[0] else real_repair(
            Vn, F, U, orientation=orientation)

    monkeypatch.setattr(equiareal, "conformal_core", core)
    monkeypatch.setattr(equiareal, "repair_sphere_folds", repair)
    V, F = load("spot.obj")
    FOLD_ALL = False
    res = mp.spherical_area_preserving_map_result(V, F)
    assert calls == [("cotangent", 2), ("uniform", 2), ("uniform", 0)]
    assert res.metrics["folded_faces"] == 0 and res.metrics["area_ratio_sd"] < 0.05
    calls.clear()
    FOLD_ALL = True
    with pytest.raises(NumericalError, match="Tutte"):
        mp.spherical_area_preserving_map(V, F)


def test_each_map_has_one_return_type(ico3):
    from meshparam.maps.result import MapResult

    V, F = ico3
    for fn in (mp.spherical_conformal_map, mp.spherical_area_preserving_map):
        U = fn(V, F)
        res = getattr(mp, fn.__name__ + "_result")(V, F)
        assert isinstance(U, np.ndarray) and isinstance(res, MapResult)
        np.testing.assert_array_equal(res.U, U)  # the same map
        assert "return_result" not in inspect.signature(fn).parameters
        assert inspect.signature(fn).return_annotation is np.ndarray
        with pytest.raises(TypeError, match=rf"{fn.__name__}\(\) takes no return_result: call {fn.__name__}_result"):
            fn(V, F, return_result=True)
    with pytest.raises(TypeError, match="unexpected keyword argument 'radious'"):
        mp.spherical_conformal_map_result(V, F, radious=1.5)

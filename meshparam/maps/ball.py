"""VSEM: volume-preserving map of a tetrahedral mesh onto the unit ball (Alg. 4.4)."""
from __future__ import annotations

import logging
import time
from typing import Literal

import numpy as np

from ..bijectivity import folded_faces
from ..geometry import face_areas
from ..errors import MeshValidationError
from ..amg import RTOL as AMG_RTOL, AMGDirichletSolver, amg_available
from ..params import check_options
from ..progress import advance, stage
from ..solvers import DirichletSolver, SolverName
from ..tetbijectivity import inverted_tet_mask, tet_volume_metrics
from ..tetlaplacian import TetLaplacianPattern, tet_volumes
from .common import check_ball_image, check_finite, pick_backend
from .equiareal import spherical_area_preserving_map_result
from .result import MapResult, public_maps
from .untangle import polish_ball_map, untangle_ball_map, untangle_cap_tets
from .volume_lbfgs import SHIFT as METRIC_SHIFT, refine_ball_lbfgs
from .volume_newton import refine_volume

log = logging.getLogger(__name__)

#: Relative weight of the combinatorial (all-ones) Laplacian added to the volumetric one for the
#: harmonic initial map: on structured grids many cotangent weights are exactly 0 and the interior
#: graph falls apart (DESIGN.md section 6); this keeps the interior block positive definite while
#: changing the map only where the cotangent weights say nothing.
GRAPH_REGULARIZATION = 1e-6

#: The refinement stops once a Gauss-Newton step gains less than this share of the energy. Measured
#: on the 105K-tet deformed cube: steps 1-4 take D from 0.038 to 0.0038, the next six (1.5 s each)
#: only to 0.0027.
GN_REL_TOLERANCE = 0.1

#: Above this many vertices ``"newton"``'s 3n x 3n Gauss-Newton factorization outgrows the memory target
#: (measured: 0.8 GB at 19.7K vertices, 1.45 GB and 33 s at 32.8K, growing like n^(4/3) in memory), and
#: above :data:`LBFGS_LARGE_VERTICES` the L-BFGS of ``"refined"`` and ``"fast"`` outgrows the time target
#: (a 384K-tet cube, 68.9K vertices: 15-23 s; at 1M tets, 175K vertices, it also stalls against its barrier:
#: D = 0.032 after 40 iterations from the harmonic map). Above them every method but the paper's runs
#: :data:`LARGE_ITERATIONS` line-searched iterations of (4.20) and the untangling (``"refined"``: fewer, and
#: a few star iterations, :data:`LARGE_STAR_ITERATIONS`), and ``solver="auto"``
#: solves them with AMG-preconditioned CG (:mod:`meshparam.amg`, pyamg) instead of a Cholesky factor that
#: would need 2.6 GB at 1M tets.
LARGE_VERTICES = 40_000
LBFGS_LARGE_VERTICES = 80_000
LARGE_ITERATIONS = 10
#: ``"refined"`` above :data:`LBFGS_LARGE_VERTICES`: fewer iterations of (4.20), then this many L-BFGS
#: iterations of the vertex-star phase alone (AMG metric). Measured on the 1M-tet cube: 10 iterations of
#: (4.20) D 0.0072 in 22 s (the paper's own); 7 + 10 star iterations 0.0034 in 23 s (the star phase 7-8 s);
#: fewer iterations of (4.20) leave a worse start (in the ratio form and the source's metric: from 5 or 3 of them
#: the star phase needed 14-16 iterations to reach 0.0053, from 7 it reached 0.0025 in 10).
LARGE_REFINED_ITERATIONS = 7
LARGE_STAR_ITERATIONS = 10
#: ... where the star phase runs in the metric of the stretch Laplacian (4.17) of the last iterate of (4.20)
#: (one AMG V-cycle), not the source's: the 1M-tet cube D 0.0034 after 10 star iterations against 0.0036-0.0037
#: (the source's metric; both plateau there), the SD of (6.2) 0.07 against 0.11; and the CG of those iterations
#: stops at this relative residual (:data:`meshparam.amg.RTOL` elsewhere): the 7 iterations 7.8-8.2 s against
#: 10.6-11.5 s at 1e-4, the same D (at 1e-3 they stop early, D 0.0057).
LARGE_STAR_RTOL = 3e-4
#: Above this many vertices (and up to :data:`LBFGS_LARGE_VERTICES`) ``solver="auto"`` gives the L-BFGS
#: methods AMG for the harmonic map and one AMG V-cycle as the L-BFGS metric: on the 105K-tet cube (19.7K
#: vertices) 2.06-2.12 s and D 0.0038-0.0039 against 2.75-2.89 s and D 0.0041 with the Cholesky factor; on
#: solids of 2-6K vertices the factor is as good and up to 2.8 s faster.
AMG_METRIC_VERTICES = 15_000

#: L-BFGS iterations of the refined and the fast method, as (least, most, work): see
#: :func:`lbfgs_iteration_cap`. Measured on the 105K-tet deformed cube from the harmonic map (D = 0.171):
#: 15 iterations D = 0.0168, 40 iterations 0.0075 (33-45 ms an iteration on 2 cores); Alg. 4.4 reaches 0.0198.
LBFGS_ITERATIONS = (40, 400, 4.2e6)
FAST_ITERATIONS = (15, 100, 1.0e6)
#: Gauss-Newton steps of the boundary's equiareal map under the L-BFGS methods, which let the boundary
#: glide afterwards anyway.
BOUNDARY_GN_ITERATIONS = 3
#: A tangle is wide when its untangling had to free more than this share of the vertices.
WIDE_TANGLE_SHARE = 0.1
#: After an untangling (of the interior or of the cap tets) ``"refined"``'s L-BFGS phases may run up to this
#: many times their iterations while their energy keeps falling
#: (:data:`meshparam.maps.volume_lbfgs.PROGRESS_GAIN`; docs/decisions.md D8): the untangled map is a rough
#: start (cheburashka_13k_tet: D 0.067 with 3x, 0.0225 with 6x).
EXTEND_ITERATIONS = 6
#: ... and this many after the Gauss-Newton steps that follow an untangling made the large moves
#: (docs/decisions.md D11: body_gca90_20k_tet D 0.017 with 1x, 0.008 with 2x, 0.0027 with 6x in 2x the time).
EXTEND_AFTER_GN = 2
#: Where the untangling freed more than this share of the vertices, the barrier descent runs before the
#: L-BFGS (as where nearly every vertex is on the boundary), and the L-BFGS damps its steps locally at the
#: tets they would invert instead of only halving them (not where nearly every vertex is on the boundary:
#: the octopus, D 0.24 without, 0.27 with). fTetWild's solid of brain_25k (93 % freed): D 0.214 with
#: neither, 0.154 with the descent, 0.086 with the damping, 0.084 with both (Alg. 4.4: 0.233); knight_1k
#: (100 %): 0.233, 0.031, -, 0.028 (Alg. 4.4: 0.444). On bunny, spot and david (10-31 % freed) the damping
#: gained nothing for 1-3 s more.
VERY_WIDE_TANGLE_SHARE = 0.5
#: Range of the per-tet scale ``1 / rho`` of the L-BFGS metric (:func:`_curvature_metric`).
CURVATURE_CLIP = (0.01, 1e4)
#: Share of the L-BFGS iterations spent on the vertex-star energy (the quantity of (6.1)) after those on
#: the tet energy (:func:`meshparam.maps.volume_lbfgs.refine_ball_lbfgs`).
STAR_SHARE = 0.25


def lbfgs_iteration_cap(method: str, n_tets: int) -> int:
    """L-BFGS iterations of ``"refined"`` or ``"fast"`` for a solid of ``n_tets`` tets.

    ``(least, most, work)`` of :data:`LBFGS_ITERATIONS` / :data:`FAST_ITERATIONS`: ``work / n_tets``
    iterations clipped to ``[least, most]``, i.e. about the same time on every solid up to 100K tets
    and more iterations where they are cheap (the 10K-tet cube: D = 0.0203 after 40, 0.0063 after 200).
    """
    least, most, work = LBFGS_ITERATIONS if method == "refined" else FAST_ITERATIONS
    return int(min(most, max(least, work / max(n_tets, 1))))


def normalize_solid(V: np.ndarray, T: np.ndarray):
    """Centre a solid at its volume centroid and scale it to the unit ball's volume 4 pi / 3."""
    vol = np.abs(tet_volumes(V, T))
    cent = (V[T].mean(axis=1) * vol[:, None]).sum(axis=0) / vol.sum()
    scale = (4.0 * np.pi / 3.0 / vol.sum()) ** (1.0 / 3.0)
    return (V - cent) * scale


def scaled_stretch_energy(vol_src: np.ndarray, T: np.ndarray, U: np.ndarray) -> float:
    """``|M| * (3/2) sum |f(tau)|^2 / |tau| / |f(M)|^2`` scaled to 1 for a volume-preserving map.

    This is the stretch energy (4.18) in closed form, ``(3/2) sum |f(tau)|^2 / |tau|``, divided by its
    lower bound ``(3/2) |f(M)|^2 / |M|`` (Cauchy-Schwarz): ``E - 1`` is the volume-weighted variance
    of the volume ratios, independent of units.
    """
    vf = np.abs(tet_volumes(U, T))
    return float(vol_src.sum() * (vf * vf / vol_src).sum() / vf.sum() ** 2)


def _curvature_metric(pattern: TetLaplacianPattern, graph: np.ndarray, be, T: np.ndarray, vol_src: np.ndarray,
                      dsolver):
    """``factory(X) -> K^-1``: the metric of the L-BFGS refinement at the map ``X``.

    ``K`` is the cotangent Laplacian (4.12) of the image ``X`` with each tet's weights scaled by ``1 / rho``
    (``rho`` its normalised volume ratio, clipped to ``[CURVATURE_CLIP[0], CURVATURE_CLIP[1]]``): the
    Gauss-Newton curvature of ``w log(rho)^2`` is ``~ 2 w |grad vol|^2 / vol^2``, the Laplacian's weight
    ``~ |grad vol|^2 / vol``, so ``1 / rho`` makes a crushed tet as stiff in the metric as in the energy.
    Regularised and shifted as the harmonic map's (:data:`GRAPH_REGULARIZATION`, :data:`METRIC_SHIFT`).
    """
    share = vol_src / vol_src.sum()

    def factory(X):
        vol = tet_volumes(X, T)
        rho = vol / vol.sum() / share
        ew = be.tet_cotangent_edge_weights(X, T) * np.clip(1.0 / rho, *CURVATURE_CLIP)[:, None]
        metric = _regularized(pattern, pattern.assemble_data(ew), graph)
        metric[pattern.diag_pos] *= 1.0 + METRIC_SHIFT
        return dsolver.preconditioner(metric)

    return factory


def _regularized(data_pattern: TetLaplacianPattern, data: np.ndarray, graph: np.ndarray) -> np.ndarray:
    """Assembled Laplacian ``data`` plus :data:`GRAPH_REGULARIZATION` times the graph Laplacian ``graph``."""
    scale = np.abs(data[data_pattern.diag_pos]).mean()
    # each edge appears in several tets: the graph term's weights are multiplicities, fine here
    return data + GRAPH_REGULARIZATION * scale / max(np.abs(graph[data_pattern.diag_pos]).mean(), 1e-300) * graph


def _ball_volume_preserving_map(V, T, *, method: Literal["refined", "fast", "newton", "paper"] = "refined",
                               max_iterations: int | None = None, tolerance: float = 1e-6,
                               boundary_method: Literal["refined", "paper"] = "refined", gn_iterations: int = 30,
                               lbfgs_iterations: int | None = None,
                               solver: SolverName = "auto", backend: str = "auto", validate: bool = True,
                               name: str = "mesh", return_result: bool = False):
    """Volume-preserving map of a tet mesh with one genus-0 boundary onto the unit ball (VSEM, Alg. 4.4).

    Parameters
    ----------
    V : (n, 3) float array
    T : (k, 4) int array
        Tetrahedra of a connected solid whose boundary is one closed genus-0 manifold surface.
    method : {"refined", "fast", "newton", "paper"}
        ``"paper"``: Alg. 4.4 as published: harmonic extension of the boundary map, then the
        iteration (4.20) until the stretch energy decreases by less than ``tolerance`` (at most 10
        iterations). ``"refined"`` (default): the harmonic map, its inverted tets untangled
        (:mod:`meshparam.maps.untangle`) and, after an untangling (up to :data:`LARGE_VERTICES`),
        Gauss-Newton steps of :mod:`meshparam.maps.volume_newton` stopped on their progress, then the
        preconditioned L-BFGS (metric: :func:`_curvature_metric`, refreshed) of
        :mod:`meshparam.maps.volume_lbfgs` on a barrier energy of the log volume ratios of the tets,
        then (the last :data:`STAR_SHARE` of the iterations) of the vertex stars that (6.1) measures,
        the boundary gliding on the sphere; no step inverts a tet or folds a boundary face. ``"fast"``:
        the same with fewer iterations. Above :data:`LBFGS_LARGE_VERTICES` vertices ``"fast"`` runs ten
        line-searched iterations of (4.20) and the untangling instead, ``"refined"``
        :data:`LARGE_REFINED_ITERATIONS` of them, the untangling and :data:`LARGE_STAR_ITERATIONS`
        iterations of the vertex-star phase, keeping the iterate with the lowest (6.1). ``"newton"``: three line-searched
        iterations of (4.20), then the
        Gauss-Newton refinement of :mod:`meshparam.maps.volume_newton` (the lowest distortion, at
        several times the cost; above :data:`LARGE_VERTICES` vertices it runs ten line-searched
        iterations of (4.20) and the untangling instead).
    max_iterations : int, optional
        Cap on the iterations of (4.20) (default 10 for ``"paper"``, 3 for ``"newton"``, none for
        ``"refined"`` and ``"fast"``).
    gn_iterations : int
        Cap on the Gauss-Newton steps of ``"newton"`` and of ``"refined"`` after an untangling (both stop
        on their progress first).
    lbfgs_iterations : int, optional
        Cap on the L-BFGS iterations of ``"refined"`` (default :data:`LBFGS_ITERATIONS`) and ``"fast"``
        (:data:`FAST_ITERATIONS`); without it ``"refined"`` goes on, after an untangling, up to
        :data:`EXTEND_ITERATIONS` times more while the energy keeps falling.
    tolerance : float
        ``epsilon`` of Alg. 4.4 on the decrease of the scaled stretch energy (see
        :func:`scaled_stretch_energy`; the solid is scaled to volume 4 pi / 3 first).
    boundary_method : {"refined", "paper"}
        Method of the boundary's equiareal sphere map (:func:`meshparam.spherical_area_preserving_map`).
    solver, backend, validate, name
        As in :func:`meshparam.spherical_conformal_map`; ``backend`` also serves the boundary map.
        ``solver`` may also be ``"amg"``: the volume solves by AMG-preconditioned conjugate
        gradients (:mod:`meshparam.amg`) and an AMG V-cycle as the L-BFGS metric, which ``"auto"``
        picks above :data:`AMG_METRIC_VERTICES` vertices for ``"refined"`` and ``"fast"`` and above
        :data:`LARGE_VERTICES` for the others.

    Returns
    -------
    U : (n, 3) float array
        Boundary vertices on the unit sphere, interior vertices inside, same rows as ``V``.

    Notes
    -----
    The stretch Laplacian (4.19) with weights (4.17) is the image's cotangent Laplacian with each
    tet's contribution scaled by ``|f(tau)| / |tau|``; its interior block is SPD, and the boundary
    set ``B`` never changes, so one symbolic factorization serves every iteration. The energy (4.18)
    is ``(3/2) sum |f(tau)|^2 / |tau|``, minimal exactly for volume-preserving maps at fixed image
    volume. Inverted tets (App. B.3) are counted in ``metrics["inverted_tets"]``.
    """
    check_options("ball_volume_preserving_map", locals())
    from ..tetvalidation import boundary_faces, validate_tet_mesh

    if method not in ("paper", "refined", "fast", "newton"):
        raise ValueError(f"method must be 'refined', 'fast', 'newton' or 'paper', got {method!r}")
    t0 = time.perf_counter()
    V = np.asarray(V, dtype=np.float64)
    T = np.asarray(T)
    if validate:
        info = validate_tet_mesh(V, T, name=name)
        T_work = np.asarray(info.T, dtype=np.int64)
        Fb = info.boundary_faces
    else:
        T_work = np.asarray(T, dtype=np.int64)
        if (tet_volumes(V, T_work) < 0).all():
            T_work = T_work[:, [0, 1, 3, 2]]
        Fb = boundary_faces(T_work)
    n = V.shape[0]
    large_limit = LBFGS_LARGE_VERTICES if method in ("refined", "fast") else LARGE_VERTICES
    large = n > large_limit
    lbfgs = method in ("refined", "fast") and not large
    Vn = normalize_solid(V, T_work)
    vs = np.abs(tet_volumes(Vn, T_work))
    timings = {"prepare": time.perf_counter() - t0}

    # boundary: its equiareal sphere map (Alg. 4.4, step 3)
    t = time.perf_counter()
    bverts, Fb_local = np.unique(Fb, return_inverse=True)
    Fb_local = Fb_local.reshape(-1, 3)
    if bverts.size == n:
        raise MeshValidationError(name, "no_interior_vertices", "every vertex is on the boundary")
    # nearly every vertex on the boundary (octopus_low_tet: 8 of 452 inside): the tets' volumes are the
    # boundary map's; the untangling's barrier descent is needed, its local damping is not
    boundary_bound = n - bverts.size < 0.05 * n
    # the L-BFGS lets the boundary glide afterwards: a rougher boundary map serves wherever vertices are
    # inside, not where the boundary map sets nearly every tet (octopus_low_tet: 3 steps leave 103
    # inverted tets whose untangling takes 16 s); 3 steps on cat_16k_tet (80 % on the boundary): the boundary
    # map 3.9 s -> 2.5 s, D 0.0057 -> 0.0052 (docs/decisions.md D11)
    boundary_kw = {"max_iterations": BOUNDARY_GN_ITERATIONS} if (
        method in ("refined", "fast") and boundary_method == "refined" and not boundary_bound) else {}
    # without the SEM's barrier L-BFGS stage: its boundaries raised D on every corpus solid (slug 0.0055 ->
    # 0.087, cat 0.0031 -> 0.0093) and left the octopus more tets inverted (docs/decisions.md D10)
    with stage("boundary map (SEM)"):
        sphere = spherical_area_preserving_map_result(Vn[bverts], Fb_local, method=boundary_method, **boundary_kw,
                                               descent=False,
                                               solver="auto" if solver == "amg" else solver,
                                               backend=backend, validate=False, name=f"{name} (boundary)")
    timings["boundary_map"] = time.perf_counter() - t
    fixed = np.zeros(n, dtype=bool)
    fixed[bverts] = True
    X = np.zeros((n, 3))
    X[bverts] = sphere.U
    caps = None
    if method != "paper":
        # each tet's and boundary face's share of the ball's volume, by source volume and area
        vol_share = vs * (4.0 * np.pi / 3.0 / vs.sum())
        share = face_areas(Vn, Fb)
        face_share = share * (4.0 * np.pi / 3.0 / share.sum())
        # tets with four boundary corners take their volume from the boundary map alone: made positive
        # on the sphere before the interior is placed (docs/decisions.md D8)
        t = time.perf_counter()
        with stage("cap tets made positive"):
            X, caps = untangle_cap_tets(X, T_work, fixed, Fb, vol_share, face_share)
        timings["cap_tets"] = time.perf_counter() - t

    # harmonic extension (step 4)
    t = time.perf_counter()
    large_star = method == "refined" and large and LARGE_STAR_ITERATIONS > 0
    cap = max_iterations if max_iterations is not None else (
        10 if method == "paper" else 0 if lbfgs else LARGE_REFINED_ITERATIONS if large_star else
        LARGE_ITERATIONS if large else 3)
    be = pick_backend(backend, T_work.shape[0] * (1 + cap))
    pattern = TetLaplacianPattern(T_work, n)
    graph = pattern.assemble_data(np.ones((T_work.shape[0], 6)))
    if solver == "amg" or (solver == "auto" and amg_available() and (large or (lbfgs and n > AMG_METRIC_VERTICES))):
        dsolver = AMGDirichletSolver(pattern, rtol=LARGE_STAR_RTOL if large_star else AMG_RTOL)
    else:
        dsolver = DirichletSolver(pattern, solver=solver, ordering="metis" if n > 20_000 else "amd")
    laplacian = _regularized(pattern, be.tet_laplacian_data(pattern, Vn, T_work), graph)
    with stage("harmonic map (Alg. 4.4, step 4)"):
        g = dsolver.solve(laplacian, fixed, X, what="VSEM harmonic map (Alg. 4.4, step 4)")
    check_finite(g, "VSEM")
    timings["harmonic"] = time.perf_counter() - t

    # the iteration (4.20)
    t = time.perf_counter()
    if lbfgs and max_iterations is None and inverted_tet_mask(g, T_work).any():
        # the L-BFGS needs a bijective start, and the untangler's map is a rough one: the iterations
        # (4.20) first (bunny_7k's fTetWild solid: D = 0.0292 with them, 0.26 without; spot_tet and
        # octopus_low_tet within 0.0002 either way)
        cap = LARGE_ITERATIONS
    Eg = scaled_stretch_energy(vs, T_work, g)
    history = [Eg]
    with stage("iterations (4.20)", total=cap):
        for _ in range(cap):
            data = _regularized(pattern, be.tet_stretch_laplacian_data(pattern, Vn, T_work, g), graph)
            f = dsolver.solve(data, fixed, g, what="VSEM iteration (4.20)")
            Ef = scaled_stretch_energy(vs, T_work, f)
            if method != "paper":
                lam = 1.0
                while not (np.isfinite(Ef) and Ef < Eg) and lam > 1e-3:
                    lam *= 0.5
                    f = g + lam * (f - g)
                    Ef = scaled_stretch_energy(vs, T_work, f)
                if not (np.isfinite(Ef) and Ef < Eg):
                    break
            elif not np.isfinite(Ef):
                break
            delta = Eg - Ef
            g, Eg = f, Ef
            history.append(Eg)
            advance()
            if delta <= tolerance:
                break
    check_finite(g, "VSEM")
    timings["vsem"] = time.perf_counter() - t
    n_gn = 0
    untangled = None
    wide = very_wide = False
    lbfgs_info = None
    gn_solver = "auto" if solver == "amg" else solver
    skip_gn = large or lbfgs
    if method != "paper":
        t = time.perf_counter()
        if large:
            log.info("%s: %d vertices: refinement skipped (above %d)", name, n, large_limit)
        if not skip_gn:
            with stage("Gauss-Newton", total=gn_iterations, unit="step"):
                g, n_gn = refine_volume(g, T_work, vs, pattern, fixed, boundary_faces=Fb, max_iterations=gn_iterations,
                                        solver=gn_solver, volume_tolerance=2e-3, rel_tolerance=GN_REL_TOLERANCE,
                                        history=history)
        timings["gauss_newton"] = time.perf_counter() - t
        tangled = bool(inverted_tet_mask(g, T_work).any() or folded_faces(g, Fb).size)
        if tangled:
            t = time.perf_counter()
            with stage("untangling"):
                g, untangled = untangle_ball_map(g, T_work, fixed, Fb, vol_share, face_share)
            wide = untangled["freed_vertices"] > WIDE_TANGLE_SHARE * n and not large
            very_wide = untangled["freed_vertices"] > VERY_WIDE_TANGLE_SHARE * n and not large
            timings["untangle"] = time.perf_counter() - t
        rough = tangled or caps["inverted_before"] > 0  # the map comes out of an untangling
        if (boundary_bound and not large and rough) or (wide and (not lbfgs or very_wide)):
            # a tangle this wide (limbs with no interior vertex) leaves near-flat tets everywhere, which
            # stall the damped Gauss-Newton steps: a barrier descent first. The L-BFGS needs it only where
            # nearly every vertex is on the boundary (octopus_low_tet, 8 of 452 inside: D = 0.38 with it,
            # 0.77 without; spot_tet, 28 % inside: 0.0100 with it, 0.0096 without), there also after
            # an untangling of the cap tets alone, or where the tangle was very wide (VERY_WIDE_TANGLE_SHARE)
            t = time.perf_counter()
            with stage("barrier descent"):
                g, polish = polish_ball_map(g, T_work, fixed, Fb, vol_share, face_share,
                                            iterations=int(min(3000, max(200, 3e6 / len(T_work)))))
            if untangled is not None:
                untangled["polish"] = polish
            timings["polish"] = time.perf_counter() - t
        if tangled and not skip_gn:
            t = time.perf_counter()
            with stage("Gauss-Newton", total=gn_iterations, unit="step"):
                g, more = refine_volume(g, T_work, vs, pattern, fixed, boundary_faces=Fb,
                                        max_iterations=gn_iterations, solver=gn_solver, volume_tolerance=2e-3,
                                        rel_tolerance=GN_REL_TOLERANCE, history=history)
            n_gn += more
            timings["gauss_newton"] += time.perf_counter() - t
        gn_after = method == "refined" and lbfgs and rough and not large
        if gn_after:
            # an untangled map is far from volume-preserving in the large (a limb's volume crushed at one end,
            # swollen in the middle), which the L-BFGS's metric moves only slowly: Gauss-Newton steps of the
            # tet energy first, stopped on their progress (arm_17k_tet: D 0.193 -> 0.014; docs/decisions.md D11)
            t = time.perf_counter()
            with stage("Gauss-Newton", total=gn_iterations, unit="step"):
                g, more = refine_volume(g, T_work, vs, pattern, fixed, boundary_faces=Fb,
                                        max_iterations=gn_iterations, solver=gn_solver, volume_tolerance=2e-3,
                                        rel_tolerance=GN_REL_TOLERANCE)  # its energy is not (4.18): not in history
            n_gn += more
            gn_after = more > 0
            timings["gauss_newton"] += time.perf_counter() - t
        if lbfgs or large_star:
            t = time.perf_counter()
            # the map's own cotangent Laplacian, curvature-weighted (its geometry, not the source's: slug_12k_tet
            # D 0.029 against 0.082 after 300 iterations, docs/decisions.md D8, D11), or above
            # LBFGS_LARGE_VERTICES the stretch Laplacian (4.17) of the last iterate of (4.20)
            if large_star:
                metric = _regularized(pattern, be.tet_stretch_laplacian_data(pattern, Vn, T_work, g), graph)
                metric[pattern.diag_pos] *= 1.0 + METRIC_SHIFT
                precond = dsolver.preconditioner(metric)
                its = star_its = lbfgs_iterations if lbfgs_iterations is not None else LARGE_STAR_ITERATIONS
            else:
                its = lbfgs_iterations if lbfgs_iterations is not None else lbfgs_iteration_cap(method, len(T_work))
                star_its = int(round(STAR_SHARE * its))
            extend = ((EXTEND_AFTER_GN if gn_after else EXTEND_ITERATIONS)
                      if method == "refined" and rough and not large_star and lbfgs_iterations is None else 1)
            factory = None
            if not large_star:
                factory = _curvature_metric(pattern, graph, be, T_work, vs, dsolver)
                precond = factory(g)
                if not rough:  # ratios near 1 and staying so: the metric barely changes (the 12^3 cube:
                    factory = None  # the same D, 0.5 s more with the rebuilds)
            with stage("L-BFGS", total=extend * its):
                g, lbfgs_info = refine_ball_lbfgs(g, T_work, fixed, Fb, vol_share, face_share, precond, metric_factory=factory,
                                                  iterations=its - star_its, star_iterations=star_its,
                                                  local_damping=very_wide and not boundary_bound,
                                                  keep_best=large_star, robust_star=very_wide, extend=extend)
            history.append(scaled_stretch_energy(vs, T_work, g))
            timings["lbfgs"] = time.perf_counter() - t
        left = int(inverted_tet_mask(g, T_work).sum())
        if left:
            log.warning("%s: %d inverted tets remain after the refinement", name, left)
        check_finite(g, "VSEM refinement")
    check_ball_image(g, T_work, f"{name}: ball map")
    timings["total"] = time.perf_counter() - t0
    U = g
    if not return_result:
        return U
    metrics = tet_volume_metrics(V, T_work, U, boundary_faces=Fb)
    metrics["boundary_folded_faces"] = int(folded_faces(U, Fb).size)
    res = MapResult(U=U, method=f"ball-{method}", energy_history=history, iterations=len(history) - 1,
                    timings=timings, metrics=metrics,
                    info={"boundary": sphere.report(), "n_boundary_vertices": int(bverts.size),
                          "gauss_newton_iterations": n_gn, "backend": be.describe(), "untangling": untangled,
                          "cap_tets": caps, "factorizations": dsolver.factorizations, "volume_solver": type(dsolver).__name__,
                          "lbfgs": lbfgs_info,
                          "gauss_newton": ("skipped (large)" if large else
                                           f"{n_gn} steps after the untangling" if method == "refined" and n_gn else
                                           f"not used ({method})" if method in ("refined", "fast") else None)})
    return res


#: U alone, and the MapResult: one return type each
ball_volume_preserving_map, ball_volume_preserving_map_result = public_maps(
    _ball_volume_preserving_map, "ball_volume_preserving_map", "the vertices in the unit ball")

"""VSEM: volume-preserving map of a tetrahedral mesh onto the unit ball (Alg. 4.4).

:func:`ball_volume_preserving_map` runs these stages, each a function of its own:

1. :func:`prepare_solid`: validate and orient, find the boundary, normalise (steps 1-2);
2. :func:`boundary_map`: the boundary's equiareal sphere map (SEM, step 3);
3. the initial map: :func:`cap_tets` (tets with four boundary corners made positive on the sphere),
   :func:`harmonic_map` (step 4) and :func:`stretch_iterations`, the iteration (4.20) (steps 5-12);
4. :func:`refine`, every method's but the paper's: the untangling (:func:`untangle`,
   :func:`barrier_descent`), the refinement (:func:`gauss_newton`) and the polish (:func:`lbfgs_polish`).
"""
from __future__ import annotations

import logging
import time
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..errors import MeshValidationError, NotRepresentableError
from ..geometry import face_areas, signed_volume
from ..linalg.amg import RTOL as AMG_RTOL
from ..linalg.amg import AMGDirichletSolver, amg_available
from ..linalg.solvers import DirichletSolver, SolverName
from ..params import check_options
from ..progress import advance, stage
from ..solid.bijectivity import inverted_tet_mask, tet_volume_metrics
from ..solid.laplacian import TetLaplacianPattern, tet_volumes
from ..surface.bijectivity import folded_faces
from .common import COLLAPSED_FRACTION, check_ball_image, check_finite, pick_backend
from .equiareal import spherical_area_preserving_map_result
from .result import MapResult, public_maps
from .untangle import polish_ball_map, untangle_ball_map, untangle_cap_tets
from .volume_lbfgs import SHIFT as METRIC_SHIFT
from .volume_lbfgs import refine_ball_lbfgs
from .volume_newton import refine_volume

log = logging.getLogger(__name__)

#: Relative weight of the combinatorial (all-ones) Laplacian added to the volumetric one for the
#: harmonic initial map: on structured grids many cotangent weights are exactly 0 and the interior
#: graph falls apart (DESIGN.md section 6); this keeps the interior block positive definite while
#: changing the map only where the cotangent weights say nothing.
GRAPH_REGULARIZATION = 1e-6

#: The refinement stops once a Gauss-Newton step gains less than this share of the energy (docs/decisions.md D14).
GN_REL_TOLERANCE = 0.1

#: Above this many vertices ``"newton"``'s 3n x 3n Gauss-Newton factorization outgrows the memory target, and above
#: :data:`LBFGS_LARGE_VERTICES` the L-BFGS of ``"refined"`` and ``"fast"`` the time target. Above them every method
#: but the paper's runs :data:`LARGE_ITERATIONS` line-searched iterations of (4.20) and the untangling
#: (``"refined"``: fewer, then :data:`LARGE_STAR_ITERATIONS` star iterations), and ``solver="auto"`` solves them
#: with AMG-preconditioned CG (:mod:`meshparam.linalg.amg`), not a Cholesky factor (docs/decisions.md D14).
LARGE_VERTICES = 40_000
LBFGS_LARGE_VERTICES = 80_000
LARGE_ITERATIONS = 10
#: ``"refined"`` above :data:`LBFGS_LARGE_VERTICES`: this many iterations of (4.20), then
#: :data:`LARGE_STAR_ITERATIONS` L-BFGS iterations of the vertex-star phase alone (docs/decisions.md D14).
LARGE_REFINED_ITERATIONS = 7
LARGE_STAR_ITERATIONS = 10
#: ... that phase in the metric of the stretch Laplacian (4.17) of the last iterate of (4.20) (one AMG V-cycle), its
#: CG stopped at this relative residual (:data:`meshparam.linalg.amg.RTOL` elsewhere; docs/decisions.md D14).
LARGE_STAR_RTOL = 3e-4
#: Above this many interior vertices (up to :data:`LBFGS_LARGE_VERTICES` vertices in all) ``solver="auto"`` gives the
#: L-BFGS methods AMG for the harmonic map and one AMG V-cycle as their metric; below it a Cholesky factor is as good
#: and faster. Interior vertices, not all: a thin boundary shell adds little fill to the factor (docs/decisions.md D14).
AMG_METRIC_INTERIOR = 12_000

#: L-BFGS iterations of the refined and the fast method, as (least, most, work): see :func:`lbfgs_iteration_cap`
#: (docs/decisions.md D14).
LBFGS_ITERATIONS = (40, 400, 4.2e6)
FAST_ITERATIONS = (15, 100, 1.0e6)
#: Gauss-Newton steps of the boundary's equiareal map under the L-BFGS methods, which let the boundary
#: glide afterwards anyway.
BOUNDARY_GN_ITERATIONS = 3
#: A tangle is wide when its untangling had to free more than this share of the vertices.
WIDE_TANGLE_SHARE = 0.1
#: After an untangling (of the interior or of the cap tets) ``"refined"``'s L-BFGS phases may run up to this many
#: times their iterations while their energy keeps falling (:data:`meshparam.maps.volume_lbfgs.PROGRESS_GAIN`): the
#: untangled map is a rough start (docs/decisions.md D8, D14).
EXTEND_ITERATIONS = 6
#: ... and this many after Gauss-Newton steps that followed an untangling made the large moves (docs/decisions.md
#: D11).
EXTEND_AFTER_GN = 2
#: Where the untangling freed more than this share of the vertices, the barrier descent runs before the L-BFGS (as
#: where nearly every vertex is on the boundary), and the L-BFGS damps its steps locally at the tets they would
#: invert instead of only halving them (not where nearly every vertex is on the boundary; docs/decisions.md D14).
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
    and more iterations where they are cheap (docs/decisions.md D14).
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
        gradients (:mod:`meshparam.linalg.amg`) and an AMG V-cycle as the L-BFGS metric, which ``"auto"``
        picks above :data:`AMG_METRIC_INTERIOR` interior vertices for ``"refined"`` and ``"fast"`` and above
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
    if method not in ("paper", "refined", "fast", "newton"):
        raise ValueError(f"method must be 'refined', 'fast', 'newton' or 'paper', got {method!r}")
    t0 = time.perf_counter()
    solid = prepare_solid(V, T, validate=validate, name=name)
    plan = _plan(method, solid.n, max_iterations)
    sphere, X = boundary_map(solid, plan, boundary_method=boundary_method, solver=solver, backend=backend)
    caps = None
    if method != "paper":
        X, caps = cap_tets(solid, X)
    be = pick_backend(backend, len(solid.T) * (1 + plan.iterations))
    dsolver = _volume_solver(solid, plan, solver)
    g = harmonic_map(solid, X, be, dsolver)
    history = [scaled_stretch_energy(solid.vol, solid.T, g)]
    g = stretch_iterations(solid, g, plan, be, dsolver, tolerance=tolerance, history=history)
    steps = {"gauss_newton_iterations": 0, "untangling": None, "lbfgs": None}
    if method != "paper":
        g, steps = refine(solid, g, plan, caps=caps, be=be, dsolver=dsolver, history=history,
                          gn_iterations=gn_iterations, lbfgs_iterations=lbfgs_iterations,
                          solver="auto" if solver == "amg" else solver)
    check_ball_image(g, solid.T, f"{name}: ball map")
    solid.timings["total"] = time.perf_counter() - t0
    if not return_result:
        return g
    metrics = tet_volume_metrics(solid.V, solid.T, g, boundary_faces=solid.Fb)
    metrics["boundary_folded_faces"] = int(folded_faces(g, solid.Fb).size)
    n_gn = steps["gauss_newton_iterations"]
    return MapResult(U=g, method=f"ball-{method}", energy_history=history, iterations=len(history) - 1,
                     timings=solid.timings, metrics=metrics,
                     info={"boundary": sphere.report(), "n_boundary_vertices": int(solid.boundary.size),
                           "gauss_newton_iterations": n_gn, "backend": be.describe(),
                           "untangling": steps["untangling"], "cap_tets": caps,
                           "factorizations": dsolver.factorizations, "volume_solver": type(dsolver).__name__,
                           "lbfgs": steps["lbfgs"],
                           "gauss_newton": ("skipped (large)" if plan.large else
                                            f"{n_gn} steps after the untangling" if method == "refined" and n_gn else
                                            f"not used ({method})" if method in ("refined", "fast") else None)})


# --------------------------------------------------------------------------------------------------
# the stages, in the order the map runs them
# --------------------------------------------------------------------------------------------------
@dataclass
class Solid:
    """A solid prepared for VSEM: what every stage reads (and the seconds each one took).

    Attributes
    ----------
    name : str
    V : (n, 3) float array
        The input vertices.
    T : (k, 4) int64 array
        The tets, positively oriented.
    Fb : (m, 3) int64 array
        The boundary faces, outward.
    Vn : (n, 3) float array
        ``V`` centred and scaled to the unit ball's volume (:func:`normalize_solid`).
    vol : (k,) float array
        The tets' volumes in ``Vn``.
    boundary : (b,) int array
        The boundary vertices, ascending; ``fixed`` is their mask.
    vol_share, face_share : float arrays
        Each tet's and each boundary face's share of the ball's volume, by source volume and area.
    pattern : TetLaplacianPattern
        The sparsity pattern of the volumetric Laplacians; ``graph`` its all-ones Laplacian.
    timings : dict
        Seconds per stage.
    """

    name: str
    V: np.ndarray
    T: np.ndarray
    Fb: np.ndarray
    Vn: np.ndarray
    vol: np.ndarray
    boundary: np.ndarray
    fixed: np.ndarray
    vol_share: np.ndarray
    face_share: np.ndarray
    pattern: TetLaplacianPattern
    graph: np.ndarray
    timings: dict = field(default_factory=dict)

    @property
    def n(self) -> int:
        return self.V.shape[0]

    @property
    def boundary_bound(self) -> bool:
        """Nearly every vertex is on the boundary, so the boundary map sets nearly every tet's volume."""
        return self.n - self.boundary.size < 0.05 * self.n


@dataclass
class _Plan:
    """What the method runs on a solid of ``n`` vertices."""

    method: str
    large: bool  # above the method's size limit: (4.20) and the untangling only (see LARGE_VERTICES)
    lbfgs: bool  # the L-BFGS polish of "refined" and "fast"
    large_star: bool  # "refined" above LBFGS_LARGE_VERTICES: its star phase after (4.20)
    iterations: int  # of (4.20)
    fixed_iterations: bool  # set by the caller


def _plan(method: str, n: int, max_iterations: int | None) -> _Plan:
    large = n > (LBFGS_LARGE_VERTICES if method in ("refined", "fast") else LARGE_VERTICES)
    lbfgs = method in ("refined", "fast") and not large
    large_star = method == "refined" and large and LARGE_STAR_ITERATIONS > 0
    iterations = max_iterations if max_iterations is not None else (
        10 if method == "paper" else 0 if lbfgs else LARGE_REFINED_ITERATIONS if large_star else
        LARGE_ITERATIONS if large else 3)
    return _Plan(method, large, lbfgs, large_star, iterations, max_iterations is not None)


@contextmanager
def _timed(solid: Solid, key: str, label: str | None = None, **progress):
    """Add the block's seconds to ``solid.timings[key]``, shown as the progress stage ``label``."""
    t = time.perf_counter()
    try:
        with stage(label, **progress) if label else nullcontext():
            yield
    finally:
        solid.timings[key] = solid.timings.get(key, 0.0) + time.perf_counter() - t


def prepare_solid(V, T, *, validate: bool = True, name: str = "mesh") -> Solid:
    """Validate (or only orient) the solid, find its boundary and normalise it (Alg. 4.4, steps 1-2).

    Raises :class:`~meshparam.errors.MeshValidationError` for an invalid solid and for one without
    interior vertices.
    """
    from ..solid.validation import boundary_faces, validate_tet_mesh

    t = time.perf_counter()
    V = np.asarray(V, dtype=np.float64)
    if validate:
        info = validate_tet_mesh(V, np.asarray(T), name=name)
        T = np.asarray(info.T, dtype=np.int64)
        Fb = info.boundary_faces
    else:
        T = np.asarray(T, dtype=np.int64)
        if (tet_volumes(V, T) < 0).all():
            T = T[:, [0, 1, 3, 2]]
        Fb = boundary_faces(T)
    n = V.shape[0]
    boundary = np.unique(Fb)
    if boundary.size == n:
        raise MeshValidationError(name, "no_interior_vertices", "every vertex is on the boundary")
    fixed = np.zeros(n, dtype=bool)
    fixed[boundary] = True
    Vn = normalize_solid(V, T)
    vol = np.abs(tet_volumes(Vn, T))
    areas = face_areas(Vn, Fb)
    pattern = TetLaplacianPattern(T, n)
    graph = pattern.assemble_data(np.ones((T.shape[0], 6)))
    solid = Solid(name, V, T, Fb, Vn, vol, boundary, fixed, vol * (4.0 * np.pi / 3.0 / vol.sum()),
                  areas * (4.0 * np.pi / 3.0 / areas.sum()), pattern, graph)
    solid.timings["prepare"] = time.perf_counter() - t
    return solid


def boundary_map(solid: Solid, plan: _Plan, *, boundary_method: str = "refined", solver: str = "auto",
                 backend: str = "auto"):
    """The boundary's equiareal sphere map (Alg. 4.4, step 3): ``(its MapResult, X)``.

    ``X`` (n, 3) holds it in the boundary rows and zeros inside. Under the L-BFGS methods the SEM takes
    :data:`BOUNDARY_GN_ITERATIONS` Gauss-Newton steps, as the boundary glides afterwards (not where the
    boundary map sets nearly every tet; docs/decisions.md D11), and never its barrier L-BFGS stage (D10).
    """
    Fb_local = np.searchsorted(solid.boundary, solid.Fb)
    options = {"max_iterations": BOUNDARY_GN_ITERATIONS} if (
        plan.method in ("refined", "fast") and boundary_method == "refined" and not solid.boundary_bound) else {}
    with _timed(solid, "boundary_map", "boundary map (SEM)"):
        sphere = spherical_area_preserving_map_result(
            solid.Vn[solid.boundary], Fb_local, method=boundary_method, **options, descent=False,
            solver="auto" if solver == "amg" else solver, backend=backend, validate=False,
            name=f"{solid.name} (boundary)")
    _check_boundary_image(solid, sphere.U, Fb_local)
    X = np.zeros((solid.n, 3))
    X[solid.boundary] = sphere.U
    return sphere, X


def _check_boundary_image(solid: Solid, Ub: np.ndarray, Fb_local: np.ndarray) -> None:
    """:class:`~meshparam.errors.NotRepresentableError` (exit 3) where the boundary map's inscribed polyhedron,
    which every ball map with that boundary fills, encloses less than ``COLLAPSED_FRACTION`` of the ball: an
    equiareal boundary map of a surface whose area a few faces hold (a spike) packs the other vertices into
    a small cap, and the interior has no room left."""
    enclosed = abs(signed_volume(Ub, Fb_local))
    if enclosed > COLLAPSED_FRACTION * 4.0 * np.pi / 3.0:
        return
    areas = face_areas(solid.Vn, solid.Fb)
    top = np.sort(areas)[::-1]
    k = max(1, int(np.ceil(0.01 * top.size)))
    raise NotRepresentableError(
        f"{solid.name}: no ball map fits its boundary map: the equiareal map of its boundary encloses {enclosed:.3g} "
        f"of the ball's {4 * np.pi / 3:.4g}, as its largest {k} faces (1 %) hold {top[:k].sum() / top.sum():.0%} of "
        "its area (a spike or a sheet far from the rest)")


def cap_tets(solid: Solid, X: np.ndarray):
    """Tets with four boundary corners, whose volume the boundary map alone sets, made positive on the
    sphere before the interior is placed (docs/decisions.md D8): ``(X, info)``."""
    with _timed(solid, "cap_tets", "cap tets made positive"):
        return untangle_cap_tets(X, solid.T, solid.fixed, solid.Fb, solid.vol_share, solid.face_share)


def _volume_solver(solid: Solid, plan: _Plan, solver: str):
    """The Dirichlet solver of the volume solves: AMG-preconditioned CG for large solids (and as the
    L-BFGS metric above :data:`AMG_METRIC_INTERIOR` interior vertices), else a Cholesky factor."""
    n = solid.n
    interior = n - solid.boundary.size
    if solver == "amg" or (solver == "auto" and amg_available() and
                           (plan.large or (plan.lbfgs and interior > AMG_METRIC_INTERIOR))):
        return AMGDirichletSolver(solid.pattern, rtol=LARGE_STAR_RTOL if plan.large_star else AMG_RTOL)
    return DirichletSolver(solid.pattern, solver=solver, ordering="metis" if n > 20_000 else "amd")


def harmonic_map(solid: Solid, X: np.ndarray, be, dsolver) -> np.ndarray:
    """The harmonic extension of the boundary rows of ``X`` (Alg. 4.4, step 4), in the source's
    cotangent Laplacian (4.12) regularised by :data:`GRAPH_REGULARIZATION`."""
    with _timed(solid, "harmonic", "harmonic map (Alg. 4.4, step 4)"):
        laplacian = _regularized(solid.pattern, be.tet_laplacian_data(solid.pattern, solid.Vn, solid.T), solid.graph)
        g = dsolver.solve(laplacian, solid.fixed, X, what="VSEM harmonic map (Alg. 4.4, step 4)")
    check_finite(g, "VSEM")
    return g


def stretch_iterations(solid: Solid, g: np.ndarray, plan: _Plan, be, dsolver, *, tolerance: float,
                       history: list) -> np.ndarray:
    """The iteration (4.20) from ``g`` until the scaled stretch energy gains at most ``tolerance``.

    Every method but the paper's halves a step until it lowers the energy and stops where none does.
    Before the L-BFGS, which needs a bijective start, a harmonic map with inverted tets gets
    :data:`LARGE_ITERATIONS` of them (the untangled map is a rougher start). ``history`` gets each
    accepted energy.
    """
    iterations = plan.iterations
    if plan.lbfgs and not plan.fixed_iterations and inverted_tet_mask(g, solid.T).any():
        iterations = LARGE_ITERATIONS
    vs, T = solid.vol, solid.T
    Eg = history[-1]
    with _timed(solid, "vsem", "iterations (4.20)", total=iterations):
        for _ in range(iterations):
            data = _regularized(solid.pattern, be.tet_stretch_laplacian_data(solid.pattern, solid.Vn, T, g),
                                solid.graph)
            f = dsolver.solve(data, solid.fixed, g, what="VSEM iteration (4.20)")
            Ef = scaled_stretch_energy(vs, T, f)
            if plan.method != "paper":
                lam = 1.0
                while not (np.isfinite(Ef) and Ef < Eg) and lam > 1e-3:
                    lam *= 0.5
                    f = g + lam * (f - g)
                    Ef = scaled_stretch_energy(vs, T, f)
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
    return g


def gauss_newton(solid: Solid, g: np.ndarray, *, max_iterations: int, solver: str, history: list | None = None):
    """Gauss-Newton steps on the log volume ratios (:func:`~meshparam.maps.volume_newton.refine_volume`),
    stopped once a step gains less than :data:`GN_REL_TOLERANCE`: ``(g, steps)``."""
    with _timed(solid, "gauss_newton", "Gauss-Newton", total=max_iterations, unit="step"):
        return refine_volume(g, solid.T, solid.vol, solid.pattern, solid.fixed, boundary_faces=solid.Fb,
                             max_iterations=max_iterations, solver=solver, volume_tolerance=2e-3,
                             rel_tolerance=GN_REL_TOLERANCE, history=history)


def untangle(solid: Solid, g: np.ndarray):
    """Inverted tets and folded boundary faces removed (:func:`~meshparam.maps.untangle.untangle_ball_map`):
    ``(g, info)``, ``info`` None where nothing was tangled."""
    if not (inverted_tet_mask(g, solid.T).any() or folded_faces(g, solid.Fb).size):
        return g, None
    with _timed(solid, "untangle", "untangling"):
        return untangle_ball_map(g, solid.T, solid.fixed, solid.Fb, solid.vol_share, solid.face_share)


def barrier_descent(solid: Solid, g: np.ndarray):
    """The barrier descent of :func:`~meshparam.maps.untangle.polish_ball_map`: ``(g, info)``."""
    with _timed(solid, "polish", "barrier descent"):
        return polish_ball_map(g, solid.T, solid.fixed, solid.Fb, solid.vol_share, solid.face_share,
                               iterations=int(min(3000, max(200, 3e6 / len(solid.T)))))


def lbfgs_polish(solid: Solid, g: np.ndarray, plan: _Plan, be, dsolver, *, iterations: int | None, rough: bool,
                 after_gn: bool, very_wide: bool):
    """The L-BFGS of :func:`~meshparam.maps.volume_lbfgs.refine_ball_lbfgs` on the tets, then the vertex
    stars: ``(g, info)``.

    Its metric is the image's cotangent Laplacian weighted by :func:`_curvature_metric`, rebuilt during
    the descent after an untangling (``rough``; docs/decisions.md D8, D11); above
    :data:`LBFGS_LARGE_VERTICES` the stretch Laplacian (4.17) of ``g`` and the star phase alone.
    Without an explicit ``iterations`` a rough start may run :data:`EXTEND_ITERATIONS` times its budget
    (:data:`EXTEND_AFTER_GN` after Gauss-Newton steps) while the energy keeps falling.
    """
    factory = None
    if plan.large_star:
        metric = _regularized(solid.pattern, be.tet_stretch_laplacian_data(solid.pattern, solid.Vn, solid.T, g),
                              solid.graph)
        metric[solid.pattern.diag_pos] *= 1.0 + METRIC_SHIFT
        precond = dsolver.preconditioner(metric)
        its = star_its = iterations if iterations is not None else LARGE_STAR_ITERATIONS
    else:
        its = iterations if iterations is not None else lbfgs_iteration_cap(plan.method, len(solid.T))
        star_its = int(round(STAR_SHARE * its))
        factory = _curvature_metric(solid.pattern, solid.graph, be, solid.T, solid.vol, dsolver)
        precond = factory(g)
        if not rough:  # ratios near 1 and staying so: the metric barely changes
            factory = None
    extend = ((EXTEND_AFTER_GN if after_gn else EXTEND_ITERATIONS)
              if plan.method == "refined" and rough and not plan.large_star and iterations is None else 1)
    with _timed(solid, "lbfgs", "L-BFGS", total=extend * its):
        return refine_ball_lbfgs(g, solid.T, solid.fixed, solid.Fb, solid.vol_share, solid.face_share, precond,
                                 metric_factory=factory, iterations=its - star_its, star_iterations=star_its,
                                 local_damping=very_wide and not solid.boundary_bound, keep_best=plan.large_star,
                                 robust_star=very_wide, extend=extend)


def refine(solid: Solid, g: np.ndarray, plan: _Plan, *, caps: dict, be, dsolver, history: list,
           gn_iterations: int, lbfgs_iterations: int | None, solver: str):
    """Every method's steps after (4.20) but the paper's: untangling, refinement, polish: ``(g, steps)``.

    ``"newton"``: Gauss-Newton steps, the untangling where tets stay inverted, Gauss-Newton again.
    ``"refined"``/``"fast"``: the untangling, Gauss-Newton steps where the map came out of one
    (``"refined"``; docs/decisions.md D11), the L-BFGS polish. A very wide tangle (more than
    :data:`WIDE_TANGLE_SHARE` of the vertices freed; :data:`VERY_WIDE_TANGLE_SHARE` under the L-BFGS) or
    a rough map of a solid whose vertices are nearly all on the boundary first gets a barrier descent.
    """
    steps = {"gauss_newton_iterations": 0, "untangling": None, "lbfgs": None}
    solid.timings.setdefault("gauss_newton", 0.0)
    skip_gn = plan.large or plan.lbfgs
    if plan.large:
        log.info("%s: %d vertices: refinement skipped (above the method's limit)", solid.name, solid.n)
    if not skip_gn:
        g, steps["gauss_newton_iterations"] = gauss_newton(solid, g, max_iterations=gn_iterations, solver=solver,
                                                           history=history)
    g, untangled = untangle(solid, g)
    tangled = untangled is not None
    freed = untangled["freed_vertices"] if tangled else 0
    wide = freed > WIDE_TANGLE_SHARE * solid.n and not plan.large
    very_wide = freed > VERY_WIDE_TANGLE_SHARE * solid.n and not plan.large
    rough = tangled or caps["inverted_before"] > 0  # the map comes out of an untangling
    if (solid.boundary_bound and not plan.large and rough) or (wide and (not plan.lbfgs or very_wide)):
        g, descent = barrier_descent(solid, g)
        if tangled:
            untangled["polish"] = descent
    if tangled and not skip_gn:
        g, more = gauss_newton(solid, g, max_iterations=gn_iterations, solver=solver, history=history)
        steps["gauss_newton_iterations"] += more
    after_gn = plan.method == "refined" and plan.lbfgs and rough
    if after_gn:
        # its energy is not (4.18): not in the history
        g, more = gauss_newton(solid, g, max_iterations=gn_iterations, solver=solver)
        steps["gauss_newton_iterations"] += more
        after_gn = more > 0
    if plan.lbfgs or plan.large_star:
        g, steps["lbfgs"] = lbfgs_polish(solid, g, plan, be, dsolver, iterations=lbfgs_iterations, rough=rough,
                                         after_gn=after_gn, very_wide=very_wide)
        history.append(scaled_stretch_energy(solid.vol, solid.T, g))
    left = int(inverted_tet_mask(g, solid.T).sum())
    if left:
        log.warning("%s: %d inverted tets remain after the refinement", solid.name, left)
    check_finite(g, "VSEM refinement")
    steps["untangling"] = untangled
    return g, steps


#: U alone, and the MapResult: one return type each
ball_volume_preserving_map, ball_volume_preserving_map_result = public_maps(
    _ball_volume_preserving_map, "ball_volume_preserving_map", "the vertices in the unit ball")

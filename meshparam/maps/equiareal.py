"""SEM: spherical equiareal (area-preserving) map, started from CEM (Alg. 4.3), refined."""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..geometry import face_areas
from ..linalg.solvers import SolverName
from ..params import check_options
from ..progress import done, stage
from ..surface.bijectivity import folded_faces, repair_sphere_folds
from ..surface.laplacian import stretch_corner_weights
from .area_lbfgs import refine_area_lbfgs
from .area_newton import fold_free_step, log_area_energy, normalized_stretch_energy, refine_equiareal
from .common import (
    check_finite,
    check_sphere_image,
    orient_like_source,
    pick_backend,
    prepare_surface,
    raise_folds_left,
)
from .conformal import conformal_core
from .gauss_newton import vertex_element_incidence
from .result import MapResult, public_maps
from .stereographic import inverse_stereographic, inversion, outer_set, stereographic

log = logging.getLogger(__name__)


#: A normalised stretch energy above this (area-ratio variance above 1) marks an extreme start for the
#: warm-up of :func:`sem_iterations`: its folding steps are damped instead of refused, and it runs past
#: its usual count, up to :data:`EXTREME_ITERATIONS`, while the energy stays above it.
EXTREME_ENERGY = 2.0
EXTREME_ITERATIONS = 12
#: The warm-up of ``"refined"`` runs (4.10) as published (folds allowed, repaired after) at most this
#: many times; its usual stop is ``warmup_stall`` (measured progress), this is a bound.
WARMUP_CAP = 100


def sem_iterations(Vn, F, pattern, dsolver, U, *, source_areas, orientation, max_iterations, tolerance, radius,
                   stop_on_fold, history, backend=None, stall: float = 0.0, checkpoint: float | None = None,
                   checkpoints=None):
    """The fixed-point iteration (4.10) of Alg. 4.3 from the sphere map ``U``.

    Each iteration builds the stretch Laplacian (4.9) of the current image, inverts the
    stereographic coordinates, and re-solves the vertices with ``|h| < r``. A step whose
    normalised stretch energy rises is undone and ends the loop; with ``stop_on_fold`` a
    step that folds a face is undone too, except from an extreme start (energy above
    :data:`EXTREME_ENERGY`, e.g. the knight's conformal map, area ratios 1e-7 to 28): the step is
    then damped locally until it folds nothing (:func:`meshparam.maps.area_newton.fold_free_step`)
    and kept if the energy falls, and the warm-up goes on past ``max_iterations`` while the energy
    stays extreme (knight_1k: SD 2.63 -> 0.74 after the refinement). With ``stall`` > 0 the loop
    also stops once an iteration lowers the excess energy ``E - 1`` by less than that fraction. With
    ``checkpoint`` (a larger fraction) the first iterate that gains less than it is appended to the list
    ``checkpoints`` as ``(map, iterations)`` (orientation of ``U``) before the loop goes on.
    Returns the map (orientation of ``U``) and the number of accepted iterations.
    """
    s = source_areas
    h = stereographic(U)
    E = normalized_stretch_energy(U, F, s)
    parity = 1.0
    accepted = 0
    incidence = None
    flip = np.array([1.0, 1.0, -1.0])
    for k in range(max(max_iterations, EXTREME_ITERATIONS if stop_on_fold else 0)):
        if k >= max_iterations and E <= EXTREME_ENERGY:
            break
        data = (backend.surface_stretch_laplacian_data(pattern, Vn, F, U) if backend is not None
                else pattern.assemble_data(stretch_corner_weights(Vn, F, U)))
        hi = inversion(h)
        fixed = outer_set(hi, radius)
        X = dsolver.solve(data, fixed, np.column_stack([hi.real, hi.imag]), what="SEM iteration (4.10)")
        hn = X[:, 0] + 1j * X[:, 1]
        Un = inverse_stereographic(hn)
        En = normalized_stretch_energy(Un, F, s)
        if not np.isfinite(En) or En > E:
            log.debug("SEM: energy rose (%.8g -> %.8g); step undone", E, En)
            break
        if stop_on_fold and folded_faces(Un, F, orientation=-parity * orientation).size:
            if E <= EXTREME_ENERGY:
                log.debug("SEM: step folds faces; step undone")
                break
            # the start is extreme: damp the step (in U's frame) until it folds nothing
            if incidence is None:
                incidence = vertex_element_incidence(F, U.shape[0])
            D, ok = fold_free_step(U, Un * flip - U, F, parity * orientation, incidence=incidence)
            if not ok:
                log.debug("SEM: the damped step still folds faces; stopping")
                break
            Xn = U + D
            Xn /= np.linalg.norm(Xn, axis=1, keepdims=True)
            En = normalized_stretch_energy(Xn, F, s)
            if not En < E:
                log.debug("SEM: damped step does not lower the energy; stopping")
                break
            Un = Xn * flip  # the frame of the next inversion
            hn = stereographic(Un)
        parity = -parity
        delta = E - En
        slow = delta < stall * (E - 1.0)
        h, U, E = hn, Un, En
        accepted += 1
        history.append(E)
        if delta <= tolerance or slow:
            break
        if checkpoint is not None and delta < checkpoint * (E + delta - 1.0):
            checkpoints.append((U * flip if parity < 0 else U, accepted))
            checkpoint = None
    if parity < 0:  # an odd number of inversions: reflect back to the input's side
        U = U * np.array([1.0, 1.0, -1.0])
    return U, accepted


def area_ratios_sd(Vn: np.ndarray, F: np.ndarray, U: np.ndarray) -> float:
    """SD of the area ratios (:func:`meshparam.surface.metrics.area_ratios`), the figure the refined map is judged by."""
    from ..surface.metrics import area_ratios

    return float(area_ratios(Vn, F, U).std())


#: The published warm-up also keeps its first iterate that gains less than this share of the excess energy: on some
#: limbs the later iterates end at a higher area-ratio SD after the repair (docs/decisions.md D9).
CHECKPOINT_STALL = 0.1

#: The refined map goes on with the barrier L-BFGS of :mod:`meshparam.maps.area_lbfgs` where its best
#: candidate's area-ratio SD stays above this many times ``area_tolerance``, until it is within it
#: (docs/decisions.md D10).
DESCENT_START = 2.0


def published_warm_up(Vn, F, pattern, dsolver, U, *, source_areas, orientation, stall, tolerance, radius, history,
                      backend):
    """(4.10) as published from the fold-free map ``U``, folds allowed, then the repair of its folds.

    The iteration stops once an iteration lowers the excess stretch energy by less than ``stall``
    (at most :data:`WARMUP_CAP` times). Returns a list of ``(map, iterations)``: the repaired last
    iterate and the repaired iterate of :data:`CHECKPOINT_STALL`, those the repair leaves fold-free.
    """
    marks = []
    Y, m = sem_iterations(Vn, F, pattern, dsolver, U, source_areas=source_areas, orientation=orientation,
                          max_iterations=WARMUP_CAP, tolerance=tolerance, radius=radius, stop_on_fold=False,
                          history=history, backend=backend, stall=stall, checkpoint=CHECKPOINT_STALL,
                          checkpoints=marks)
    out = []
    for X, k in [(Y, m)] + marks:
        X, _ = orient_like_source(X, F, orientation)
        X, repaired = repair_sphere_folds(Vn, F, X, orientation=orientation)
        left = folded_faces(X, F, orientation=orientation).size
        if left:
            log.info("%d of the published warm-up's %d folds remain after the repair (iterate %d)", left, repaired, k)
        else:
            out.append((X, k))
    return out


def _spherical_area_preserving_map(V, F, *, method: Literal["refined", "paper"] = "refined",
                                  cem_iterations: int = 2, sem_iterations_max: int = 3, max_iterations: int = 10,
                                  warmup_stall: float = 0.005,
                                  area_tolerance: float = 0.008,
                                  tolerance: float = 1e-6, radius: float = 1.2, regularization: float = 1e-2,
                                  repair: bool = True, descent: bool = True, solver: SolverName = "auto",
                                  backend: str = "auto", validate: bool = True,
                                  name: str = "mesh", return_result: bool = False):
    """Spherical equiareal map of a genus-0 closed triangle mesh (SEM, Alg. 4.3, refined).

    Parameters
    ----------
    V : (n, 3) float array
    F : (m, 3) int array
        Closed, connected, genus-0, consistently oriented manifold triangle mesh.
    method : {"refined", "paper"}
        ``"paper"``: Alg. 4.3 as published (iterate (4.10) until the stretch energy
        decreases by less than ``tolerance``, at most ``max_iterations`` times), then the
        bijectivity repair of App. B.2. ``"refined"`` (default):
        at most ``sem_iterations_max`` fold-free iterations of (4.10), then the Gauss-Newton
        refinement of :mod:`meshparam.maps.area_newton` (at most ``max_iterations`` steps), which
        measures the area ratios on the sphere itself and never folds a face. Where it stalls short of
        ``area_tolerance`` (starts far from equiareal: limbs, blades, area ratios of 1e-20, where its
        local fold-free steps cannot expand whole limbs), the same refinement again from
        :func:`published_warm_up` (the published iteration's global steps, their folds repaired), and
        the map of lower area-ratio SD is kept. Where that SD is still above
        ``DESCENT_START * area_tolerance``, the barrier L-BFGS of :mod:`meshparam.maps.area_lbfgs` on
        the area ratios themselves, until it stops making progress.
    cem_iterations : int
        Iterations of (4.4) for the conformal start of ``"refined"`` (it only has to be
        fold-free and smooth; ``"paper"`` uses 5 as in the paper).
    sem_iterations_max : int
        Fold-free warm-up iterations of (4.10) for ``"refined"``.
    warmup_stall : float
        The published warm-up of ``"refined"`` (:func:`published_warm_up`) iterates (4.10) until an
        iteration lowers the excess stretch energy ``E - 1`` by less than this fraction.
    max_iterations : int
        Gauss-Newton steps (``"refined"``) or SEM iterations (``"paper"``).
    area_tolerance : float
        ``"refined"`` stops once the root-mean-square log area ratio is below this
        (about the SD of the area ratio).
    tolerance : float
        Energy decrease that stops the SEM iteration (``epsilon`` of Alg. 4.3).
    radius : float
        ``r`` of Alg. 4.3 (1.2 in the paper).
    regularization : float
        Smoothing weight of the Gauss-Newton step.
    descent : bool
        ``"refined"`` only: whether the barrier L-BFGS stage may run (the ball map turns it off for a
        boundary that glides afterwards anyway).
    repair, solver, backend, validate, name
        As in :func:`meshparam.spherical_conformal_map`. With ``method="paper"`` folds that
        the repair cannot remove are reported (a warning, and ``metrics["folded_faces"]``)
        rather than raised: that variant exists to show the published algorithm's result.

    Returns
    -------
    U : (n, 3) float array

    Notes
    -----
    The stretch energy (4.8) of a sphere map is ``E_S(f) = sum_t |f(t)|^2 / |t|``; with
    ``|S|`` and ``|f(S)|`` it is scaled to ``E = |S| E_S / |f(S)|^2 >= 1``, with equality
    exactly for equiareal maps, so ``E - 1`` is the area-weighted variance of the area
    ratios. The paper's iteration (4.10) stalls at a biased fixed point; the refinement
    removes the bias (see :mod:`meshparam.maps.area_newton`).
    """
    check_options("spherical_area_preserving_map", locals())
    if method not in ("refined", "paper"):
        raise ValueError(f"method must be 'refined' or 'paper', got {method!r}")
    t0 = time.perf_counter()
    V, F, Vn, orientation = prepare_surface(V, F, validate=validate, name=name)
    be = pick_backend(backend, F.shape[0] * (1 + (max_iterations if method == "paper" else sem_iterations_max)))
    run = _Run(name, V, F, Vn, orientation, face_areas(Vn, F), be, solver,
               timings={"prepare": time.perf_counter() - t0})
    cem_its = 5 if method == "paper" else cem_iterations
    U = conformal_start(run, cem_its)
    counts = {"sem": 0, "gn": 0, "descent": 0}
    t = time.perf_counter()
    if method == "paper":
        U, counts["sem"] = sem_iterations(Vn, F, run.pattern, run.dsolver, U, source_areas=run.source_areas,
                                          orientation=orientation, max_iterations=max_iterations,
                                          tolerance=tolerance, radius=radius, stop_on_fold=False,
                                          history=run.history, backend=be)
        run.timings["sem"] = time.perf_counter() - t
    else:
        start = fold_free_start(run, U, cem_its)
        U, counts["sem"] = sem_iterations(Vn, F, run.pattern, run.dsolver, start, source_areas=run.source_areas,
                                          orientation=orientation, max_iterations=sem_iterations_max,
                                          tolerance=tolerance, radius=radius, stop_on_fold=True,
                                          history=run.history, backend=be)
        run.timings["sem"] = done("SEM iterations (Alg. 4.3)", time.perf_counter() - t, f"{counts['sem']} it")
        gn = dict(max_iterations=max_iterations, regularization=regularization, area_tolerance=area_tolerance,
                  solver=solver, stats=run.stats)
        U, counts["sem"], counts["gn"], sd = gauss_newton_candidates(
            run, U, counts["sem"], start, gn=gn, area_tolerance=area_tolerance, warmup_stall=warmup_stall,
            tolerance=tolerance, radius=radius)
        if descent and sd > DESCENT_START * area_tolerance:
            U, counts["descent"] = area_descent(run, U, sd, tolerance=DESCENT_START * area_tolerance)
    U, flipped = _finish(run, U, method, repair)
    run.timings["factorization"] = run.spent[1] + run.dsolver.factor_seconds + run.stats["factor_seconds"]
    run.timings["total"] = time.perf_counter() - t0
    if not return_result:
        return U
    from ..surface.metrics import sphere_distortion

    res = MapResult(U=U, method=f"equiareal-{method}", energy_history=run.history, iterations=sum(counts.values()),
                    timings=run.timings, repaired_faces=run.repaired, orientation_flipped=flipped,
                    info={"sem_iterations": counts["sem"], "gauss_newton_iterations": counts["gn"],
                          "descent_iterations": counts["descent"], "cem_iterations": len(run.cem_history) - 1,
                          "backend": be.describe(),
                          "factorizations": run.spent[0] + run.dsolver.factorizations + run.stats["factorizations"]})
    res.metrics = sphere_distortion(V, F, U)
    return res


# --------------------------------------------------------------------------------------------------
# the stages of the refined map, in the order it runs them
# --------------------------------------------------------------------------------------------------
@dataclass
class _Run:
    """What SEM's stages share: the normalised surface, its solver and the figures they record."""

    name: str
    V: np.ndarray
    F: np.ndarray
    Vn: np.ndarray
    orientation: int
    source_areas: np.ndarray
    be: object
    solver: str
    timings: dict
    history: list = field(default_factory=list)  # normalised stretch energies (4.8)
    cem_history: list = field(default_factory=list)
    pattern: object = None
    dsolver: object = None
    spent: tuple = (0, 0.0)  # factorizations and their seconds in discarded conformal starts
    stats: dict = field(default_factory=lambda: {"factorizations": 0, "factor_seconds": 0.0})  # Gauss-Newton's
    repaired: int = 0


def conformal_start(run: _Run, iterations: int) -> np.ndarray:
    """CEM with ``iterations`` of (4.4) (Alg. 4.3, step 1); sets the run's pattern and solver."""
    U, run.pattern, run.dsolver, _ = conformal_core(
        run.V, run.F, run.Vn, run.orientation, max_iterations=iterations, tolerance=1e-6, radius=1.5, mobius=True,
        solver=run.solver, history=run.cem_history, timings=run.timings, backend=run.be)
    run.history[:] = [normalized_stretch_energy(U, run.F, run.source_areas)]
    return U


def fold_free_start(run: _Run, U: np.ndarray, iterations: int) -> np.ndarray:
    """The conformal start with its folds repaired (App. B.2), or a uniform-weight start where they stay.

    Where the conformal factor underflowed (long protrusions) or negative cotangent weights folded the
    harmonic map, the convex combination map with ``iterations`` of (4.4), then with none (a Tutte
    embedding, bijective; the equiareal steps do not depend on the start's weights). Raises
    :class:`~meshparam.errors.NumericalError` where every start keeps folds.
    """
    F, Vn, orientation = run.F, run.Vn, run.orientation
    U, run.repaired = repair_sphere_folds(Vn, F, U, orientation=orientation)
    left = folded_faces(U, F, orientation=orientation).size
    for its in (iterations, 0):
        if not left:
            break
        log.info("%s: start folds %d faces; using a uniform-weight start with %d iterations of (4.4)",
                 run.name, left, its)
        run.cem_history.clear()
        run.spent = (run.spent[0] + run.dsolver.factorizations, run.spent[1] + run.dsolver.factor_seconds)
        U, run.pattern, run.dsolver, _ = conformal_core(
            run.V, F, Vn, orientation, max_iterations=its, tolerance=1e-6, radius=1.5, mobius=True,
            solver=run.solver, history=run.cem_history, timings=run.timings, weights="uniform", pattern=run.pattern)
        run.history[0] = normalized_stretch_energy(U, F, run.source_areas)
        U, rep = repair_sphere_folds(Vn, F, U, orientation=orientation)
        run.repaired += rep
        left = folded_faces(U, F, orientation=orientation).size
    if left:
        raise_folds_left(Vn, F, U, left, run.repaired, "fold-free start of the equiareal map (conformal, "
                         "uniform-weight and Tutte)", run.name)
    return U


def gauss_newton_candidates(run: _Run, U, n_sem: int, start, *, gn: dict, area_tolerance: float,
                            warmup_stall: float, tolerance: float, radius: float):
    """The Gauss-Newton refinement on two paths, and the map of least area-ratio SD: ``(U, n_sem, n_gn, sd)``.

    Paths: from the fold-free warm-up's map ``U``, and from :func:`published_warm_up` of ``start`` (global
    steps, folds repaired), which far-from-equiareal starts need (limbs, blades: the refinement's local
    fold-free steps cannot expand a limb). Where the fold-free warm-up took no step the published one goes
    first; the second runs only where the first stops short of ``area_tolerance``. The published
    warm-up's own iterates compete too: on a few limbs the refinement, which lowers the log-area energy,
    raises the SD of the ratios (docs/decisions.md D9).
    """
    F, Vn, s = run.F, run.Vn, run.source_areas
    t = time.perf_counter()
    candidates = []

    def reached(X):
        return np.sqrt(log_area_energy(X, F, s)) <= area_tolerance

    def fold_free_path():
        hist = list(run.history)
        X, n_gn = refine_equiareal(U, F, s, run.pattern, orientation=run.orientation, history=hist, **gn)
        candidates.append((X, n_sem, n_gn, hist))

    def published_path():
        hist = run.history[:1]
        warmed = published_warm_up(Vn, F, run.pattern, run.dsolver, start, source_areas=s,
                                   orientation=run.orientation, stall=warmup_stall, tolerance=tolerance,
                                   radius=radius, history=hist, backend=run.be)
        for Y, m_sem in warmed:
            h = hist[:m_sem + 1]  # the energies up to this iterate
            candidates.append((Y, m_sem, 0, list(h)))
            Y, m_gn = refine_equiareal(Y, F, s, run.pattern, orientation=run.orientation, history=h, **gn)
            candidates.append((Y, m_sem, m_gn, h))
            if reached(Y):  # the earlier iterate is for limbs the refinement leaves far from equiareal
                break

    paths = [published_path, fold_free_path] if n_sem == 0 else [fold_free_path, published_path]
    with stage("Gauss-Newton on the log area ratios", unit="step"):
        for path in paths:
            path()
            if candidates and reached(candidates[-1][0]):
                break
    sds = [area_ratios_sd(Vn, F, c[0]) for c in candidates]
    best = int(np.argmin(sds))
    (U, n_sem, n_gn, hist), sd = candidates[best], sds[best]
    run.history[:] = hist
    run.timings["gauss_newton"] = time.perf_counter() - t
    return U, n_sem, n_gn, sd


def area_descent(run: _Run, U, sd: float, *, tolerance: float):
    """The barrier L-BFGS on the area ratios (:mod:`meshparam.maps.area_lbfgs`) where the Gauss-Newton
    candidates stay far from equiareal (crushed limbs), until within ``tolerance`` (docs/decisions.md D10):
    ``(U, iterations)``, the map kept only where its SD is below ``sd``."""
    t = time.perf_counter()
    with stage("barrier L-BFGS on the area ratios"):
        X, iterations = refine_area_lbfgs(U, run.F, run.source_areas, orientation=run.orientation,
                                          tolerance=tolerance)
    if area_ratios_sd(run.Vn, run.F, X) < sd:
        U = X
        run.history.append(normalized_stretch_energy(U, run.F, run.source_areas))
    else:
        iterations = 0  # its map was not kept
    run.timings["area_descent"] = time.perf_counter() - t
    return U, iterations


def _finish(run: _Run, U, method: str, repair: bool):
    """The map oriented like the source, its folds repaired (App. B.2): ``(U, flipped)``.

    Alg. 4.3 as published is kept runnable to show what it does: folds the repair leaves there are
    reported (a warning, the metrics), not raised.
    """
    F, orientation = run.F, run.orientation
    check_finite(U, "SEM")
    U, flipped = orient_like_source(U, F, orientation)
    if repair and folded_faces(U, F, orientation=orientation).size:
        t = time.perf_counter()
        U, rep = repair_sphere_folds(run.Vn, F, U, orientation=orientation)
        run.repaired += rep
        run.timings["repair"] = time.perf_counter() - t
        left = folded_faces(U, F, orientation=orientation).size
        if left and method == "paper":
            log.warning("%s: Alg. 4.3 as published leaves %d folded faces after the repair of App. B.2",
                        run.name, left)
        elif left:
            raise_folds_left(run.Vn, F, U, left, rep, "equiareal map", run.name)
    check_sphere_image(U, F, f"{run.name}: equiareal map")
    return U, flipped


#: U alone, and the MapResult: one return type each
spherical_area_preserving_map, spherical_area_preserving_map_result = public_maps(
    _spherical_area_preserving_map, "spherical_area_preserving_map", "the vertices on the unit sphere")

"""Preconditioned L-BFGS on a barrier volume energy: the default refinement of the ball map.

The fixed-point iteration (4.20) of Alg. 4.4 stalls at a biased point, and the Gauss-Newton
refinement of :mod:`.volume_newton` factors a 3n x 3n matrix every step (docs/decisions.md D14).
Here the map minimises

    E(f) = sum_tau w_tau log(rho_tau)^2 + lambda sum_t c_t log(gamma_t)^2,

with ``rho_tau`` the normalised volume ratio of a tet (DESIGN.md section 4, ``w_tau`` its source volume
share) and ``gamma_t`` the normalised ratio of a boundary face's cone volume ``det(f(t)) / 6`` to its
area share ``c_t``: a barrier for both, infinite at a flat tet or a flat boundary face, so a step
that would invert a tet or fold a boundary face is refused by the line search and a bijective start
stays bijective. Boundary vertices glide on the sphere (parametrised radially, ``x = p / |p|``).

The metric of the L-BFGS is the source's volumetric Laplacian ``L`` (4.12)-(4.14) with its diagonal
raised by :data:`SHIFT`, over all vertices, factored once on the symbolic analysis of the harmonic
solve (or one AMG hierarchy for large solids): in that metric the iterations see the mesh as
smooth. The two-loop recursion applies the metric once per iteration: the preconditioned differences
``K^-1 y`` are kept with the pairs.

With ``metric_factory`` the metric follows the map: every :data:`REFRESH` iterations it is rebuilt at
the current iterate (the ball map's: the image's Laplacian with each tet weighted by ``1 / rho``,
:func:`meshparam.maps.ball._curvature_metric`, docs/decisions.md D11).

The total volume distortion (6.1) is measured on vertex stars (the volume share of the tets around each
vertex, a smoothed measure), which the tet term above evens out only indirectly: it spends its effort
on single badly shaped tets. A last phase therefore minimises a vertex-star energy, the squared
difference of the stars' volume shares over their geometric mean (:class:`BarrierVolumeEnergy` with
``star_weight`` and ``star_form``), the tet term kept at :data:`STAR_TET_WEIGHT` as a regulariser and the
barrier unchanged: for the same time it reaches about half the D of the tet term alone
(docs/decisions.md D14).
"""
from __future__ import annotations

import logging
import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from ..geometry import corner_edges, cross_columns, dot_columns, element_columns
from ..linalg.threads import serial_blas
from .lbfgs import preconditioned_lbfgs, pull_back, retract

log = logging.getLogger(__name__)

#: Relative raise of the Laplacian's diagonal in the metric (it makes the all-vertex Laplacian definite;
#: docs/decisions.md D14).
SHIFT = 0.01
#: Weight ``lambda`` of the boundary faces' term.
FACE_WEIGHT = 0.01
#: Iterations between refreshed metrics (``metric_factory`` of :func:`refine_ball_lbfgs`).
REFRESH = 20


def _tet_volumes(X: np.ndarray, TT: np.ndarray):
    """Signed volumes of the tets ``TT`` (4, k), with their edges from corner 0 and 6 x the volume
    gradient at corner 1 (for :func:`_tet_gradients`)."""
    d1, d2, d3 = corner_edges(element_columns(X, TT))
    g1 = cross_columns(d2, d3)
    return dot_columns(d1, g1) / 6.0, (d1, d2, d3), g1


def _tet_gradients(edges, g1):
    """6 x the volume gradients at corners 1-3 of the tets of :func:`_tet_volumes`."""
    d1, d2, d3 = edges
    return g1, cross_columns(d3, d1), cross_columns(d1, d2)


def _tet_gradient(n: int, rows: np.ndarray, grads, dv: np.ndarray) -> np.ndarray:
    """``sum_tau dv_tau * 6 dvol_tau/dx`` gathered onto ``n`` vertices (``rows`` = TT.ravel())."""
    g1, g2, g3 = grads
    G = np.empty((n, 3))
    for a in range(3):
        w = np.concatenate([-(g1[a] + g2[a] + g3[a]) * dv, g1[a] * dv, g2[a] * dv, g3[a] * dv])
        G[:, a] = np.bincount(rows, weights=w, minlength=n)
    return G


#: Tets per chunk of the threaded energy evaluation (chunks run on a thread pool: NumPy releases the GIL in its
#: loops; docs/decisions.md D14).
CHUNK_TETS = 25_000


class BarrierVolumeEnergy:
    """The energy ``E`` of the module docstring and its gradient, as a function of flat positions.

    Parameters
    ----------
    T : (k, 4) int array
        Positively oriented tets.
    faces : (m, 3) int array
        Outward boundary triangles.
    boundary : (n,) bool array
        Vertices on the sphere (parametrised radially).
    vol_share : (k,) float array
        Source tet volumes (any common scale).
    face_share : (m,) float array
        Source boundary face areas (any common scale).
    face_weight : float
        ``lambda``.
    star_weight, tet_weight : float
        With ``star_weight > 0`` the energy is ``tet_weight * E + star_weight * E_star`` with a term
        ``E_star`` over the vertex stars: ``a_v`` and ``b_v`` are the volume shares of the tets around ``v``
        in the source and in the image (each sums to 4), the quantities of the total volume distortion
        (6.1), ``D = sum_v |a_v - b_v| / 4``.
    star_form : {"geometric", "ratio", "log"}
        ``E_star`` is ``sum_v (b_v - a_v)^2 / (4 sqrt(a_v b_v))`` (``"geometric"``: squared difference over
        the geometric mean, symmetric in ``a`` and ``b``), ``sum_v (b_v - a_v)^2 / (4 a_v)`` (``"ratio"``),
        or ``sum_v (a_v / 4) log(b_v / a_v)^2`` (``"log"``). All three are ``sum_v (a_v - b_v)^2 / (4 a_v)``
        to second order; they differ on strongly compressed or expanded stars. ``"ratio"`` is bounded for
        ``b_v -> 0`` and trades a few crushed stars for the rest (the 1M-tet cube: D 0.0027, but 0.1 % of the
        stars compressed more than 20 times, SD of (6.2) 0.88); ``"log"`` grows slowly in both directions and
        spends its iterations on the extremes (D 0.0048-0.0050, SD 0.08); ``"geometric"`` lies between
        (D 0.0036, SD 0.11; the compression of a star costs ``~ 1 / sqrt(b_v)``). (8 star iterations in the
        metric of the source's Laplacian after 7 of (4.20).)
    executor : concurrent.futures.Executor, optional
        Runs the chunks of :data:`CHUNK_TETS` tets in parallel; serial without one.

    Notes
    -----
    With ``v`` the tet volumes, ``V = sum v``, ``l = log(v / V / w)``: ``dE/dv = 2 w l / v - sum(2 w l) / V``
    (the total changes with the gliding boundary), and likewise for the cone volumes. For the star term,
    with ``c_v = dE_star / db_v`` (``"log"``: ``2 (a_v / 4) log(b_v / a_v) / b_v``; ``"ratio"``:
    ``(b_v / a_v - 1) / 2``; ``"geometric"``, with ``r = b_v / a_v``: ``(3 sqrt(r) / 2 - 1 / sqrt(r) - 1 / (2 r^1.5)) / 4``)
    and ``N_v = V b_v``: ``dE_star / dv_tau = sum_{v in tau} c_v / V - sum_v c_v N_v / V^2``.
    """

    def __init__(self, T, faces, boundary, vol_share, face_share, *, face_weight: float = FACE_WEIGHT,
                 star_weight: float = 0.0, tet_weight: float = 1.0, star_form: str = "geometric", executor=None):
        if star_form not in ("geometric", "ratio", "log"):
            raise ValueError(f"star_form must be 'geometric', 'ratio' or 'log', got {star_form!r}")
        self.star_form = star_form
        TT = np.ascontiguousarray(np.asarray(T, dtype=np.int64).T)
        k = TT.shape[1]
        n_chunks = max(1, int(round(k / CHUNK_TETS))) if executor is not None else 1
        bounds = np.linspace(0, k, n_chunks + 1).astype(np.int64)
        self._chunks = [(np.ascontiguousarray(TT[:, a:b]), slice(a, b)) for a, b in zip(bounds[:-1], bounds[1:])]
        self._rows = [c.ravel() for c, _ in self._chunks]
        self.FT = np.ascontiguousarray(np.asarray(faces, dtype=np.int64).T)
        self._face_rows = self.FT.ravel()
        self.boundary = np.asarray(boundary, dtype=bool)
        self._on_sphere = np.flatnonzero(self.boundary)  # integer rows index faster than the mask
        self.w = np.asarray(vol_share, dtype=np.float64) / np.sum(vol_share)
        self.c = np.asarray(face_share, dtype=np.float64) / np.sum(face_share)
        self.face_weight = float(face_weight)
        self.star_weight = float(star_weight)
        self.tet_weight = float(tet_weight)
        # vertex-star volume shares of the source (each tet's corner-major rows of TT), for the star term
        # and the distortion (6.1)
        self._TT = TT
        self._all_rows = TT.ravel()
        self._a = np.bincount(self._all_rows, weights=np.tile(self.w, 4), minlength=self.boundary.size)
        self.executor = executor if len(self._chunks) > 1 else None
        self.evaluations = 0
        self._last = None  # (x, tet volumes) of the last admissible evaluation

    def _map(self, fn, *iterables):
        if self.executor is None:
            return list(map(fn, *iterables))
        return list(self.executor.map(fn, *iterables))

    def positions(self, x: np.ndarray):
        """The map of the flat parameters ``x`` (boundary rows put on the sphere), and those rows' lengths."""
        return retract(x.reshape(-1, 3), self._on_sphere)

    def distortion(self, x: np.ndarray) -> float:
        """The total volume distortion (6.1) of the map ``x``: ``sum_v |a_v - b_v| / 4`` over the vertex stars.

        Reuses the volumes of the last evaluation when ``x`` is the array it was evaluated at (the accepted
        iterate that :func:`preconditioned_lbfgs` hands its callback): 0.08 s saved an iteration at 1M tets.
        """
        if self._last is not None and self._last[0] is x:
            vol = self._last[1]
        else:
            X, _ = self.positions(x)
            vol = np.concatenate(self._map(lambda chunk: _tet_volumes(X, chunk[0])[0], self._chunks))
        b = np.bincount(self._all_rows, weights=np.tile(vol, 4), minlength=self.boundary.size) / vol.sum()
        return 0.25 * float(np.abs(self._a - b).sum())

    def __call__(self, x: np.ndarray):
        """``(E, gradient)`` at ``x``, or ``(inf, None)`` where a tet or a boundary face is not positive."""
        self.evaluations += 1
        X, norm = self.positions(x)
        n = X.shape[0]
        q = element_columns(X, self.FT)
        h0 = cross_columns(q[1], q[2])
        det = dot_columns(q[0], h0) / 6.0
        # a refused trial (a folded face or an inverted tet) costs only its determinants: most trials
        # the line search refuses are refused here, before the gradient terms
        if not (det > 0).all():
            return np.inf, None
        checks = self._map(lambda chunk: _tet_volumes(X, chunk[0]), self._chunks)
        if not all((v > 0).all() for v, _, _ in checks):
            return np.inf, None
        h1, h2 = cross_columns(q[2], q[0]), cross_columns(q[0], q[1])
        grads = self._map(lambda check: _tet_gradients(check[1], check[2]), checks)
        vol = np.concatenate([v for v, _, _ in checks]) if len(checks) > 1 else checks[0][0]
        del checks
        self._last = (x, vol)
        w, c, lam = self.w, self.c, self.face_weight
        total, cone = vol.sum(), det.sum()
        lr = np.log(vol / total / w)
        lf = np.log(det / cone / c)
        mu = self.tet_weight
        E = mu * float(w @ (lr * lr) + lam * (c @ (lf * lf)))
        dv = mu * (2.0 * w * lr / vol - (2.0 * w * lr).sum() / total) / 6.0
        df = mu * lam * (2.0 * c * lf / det - (2.0 * c * lf).sum() / cone) / 6.0
        if self.star_weight > 0:
            a = self._a
            Nf = np.bincount(self._all_rows, weights=np.tile(vol, 4), minlength=n)
            b = Nf / total
            if self.star_form == "ratio":
                rr = b / a - 1.0
                E += self.star_weight * float(0.25 * a @ (rr * rr))
                cs = 0.5 * rr
            elif self.star_form == "geometric":
                rr = b / a
                sr = np.sqrt(rr)
                E += self.star_weight * float(0.25 * a @ ((rr - 1.0) ** 2 / sr))
                cs = 0.25 * (1.5 * sr - 1.0 / sr - 0.5 / (rr * sr))
            else:
                ls = np.log(b / a)
                E += self.star_weight * float(0.25 * a @ (ls * ls))
                cs = 0.5 * a * ls / b
            dv += self.star_weight * (cs[self._TT].sum(axis=0) / total - (cs @ Nf) / total ** 2) / 6.0
        parts = self._map(lambda grad, chunk, rows: _tet_gradient(n, rows, grad, dv[chunk[1]]),
                          grads, self._chunks, self._rows)
        G = parts[0] if len(parts) == 1 else np.sum(parts, axis=0)
        for a in range(3):
            face = np.concatenate([h0[a] * df, h1[a] * df, h2[a] * df])
            G[:, a] += np.bincount(self._face_rows, weights=face, minlength=n)
        return E, pull_back(G, X, self._on_sphere, norm).ravel()


def _local_damping(T, faces, boundary):
    """``damp(x, step)`` for :func:`preconditioned_lbfgs`: the step shortened where it inverts tets or folds faces."""
    from ..solid.laplacian import tet_volumes
    from ..surface.bijectivity import face_dets
    from .gauss_newton import damp_until_valid, vertex_element_incidence

    T = np.asarray(T, dtype=np.int64)
    faces = np.asarray(faces, dtype=np.int64)
    n = boundary.size
    # the tests run on the positions p / |p| of the boundary rows (the fold test of a boundary face is
    # the same for p and p / |p|)
    checks = [(T, lambda P, E: tet_volumes(retract(P, boundary)[0], E), vertex_element_incidence(T, n)),
              (faces, face_dets, vertex_element_incidence(faces, n))]

    def damp(x, step):
        D, _, _ = damp_until_valid(x.reshape(n, 3), step.reshape(n, 3), checks)
        return D.ravel()

    return damp


#: The star phase of :func:`refine_ball_lbfgs`: the star term in this form, the tet term at this weight (the star
#: term has weight 1): a lower D (6.1) than the ``"log"`` form at 0.1, the per-tet stretch factors a little wider
#: (docs/decisions.md D14).
STAR_TET_WEIGHT = 0.01
STAR_FORM = "geometric"
#: ... unless it stalls: where the first :data:`STAR_PROBE_ITERATIONS` iterations lowered D by less than
#: :data:`STAR_PROBE_GAIN` of it (steps refused because a tet would invert: the weak tet term is a weak barrier),
#: the phase goes on in the ``"log"`` form with the tet term at :data:`STAR_FALLBACK_TET_WEIGHT`; after a very wide
#: untangling (``robust_star``) the whole phase runs in that form (docs/decisions.md D14).
STAR_PROBE_ITERATIONS = 5
STAR_PROBE_GAIN = 0.05
STAR_FALLBACK_FORM = "log"
STAR_FALLBACK_TET_WEIGHT = 0.1


#: A phase of :func:`refine_ball_lbfgs` given ``extend > 1`` goes on past its ``iterations`` while its energy falls
#: by at least :data:`PROGRESS_GAIN` over the last :data:`PROGRESS_WINDOW` iterations (docs/decisions.md D8).
PROGRESS_WINDOW = 20
PROGRESS_GAIN = 0.005


#: The tet phase of :func:`refine_ball_lbfgs` also stops once the total volume distortion (6.1) fell by less than
#: :data:`DISTORTION_GAIN` of it over the last :data:`DISTORTION_WINDOW` iterations (measured every
#: :data:`DISTORTION_EVERY`): the figure the map is judged by has stopped moving there, and the star phase, which
#: lowers it, comes next (docs/decisions.md D19).
DISTORTION_WINDOW = 20
DISTORTION_EVERY = 10
DISTORTION_GAIN = 0.01


def _distortion_stop(energy):
    """``stop(it, x)``: true once (6.1) at ``x`` (``energy.distortion``) is above ``1 - DISTORTION_GAIN`` times
    its value :data:`DISTORTION_WINDOW` iterations before (checked every :data:`DISTORTION_EVERY` iterations)."""
    history = []
    back = DISTORTION_WINDOW // DISTORTION_EVERY

    def stop(it, x):
        if it % DISTORTION_EVERY:
            return False
        history.append(energy.distortion(x))
        return len(history) > back and history[-1] > (1.0 - DISTORTION_GAIN) * history[-1 - back]

    return stop


def _progress_stop(minimum: int):
    """``stop(it, E)``: true from iteration ``minimum`` on once ``E`` fell by less than :data:`PROGRESS_GAIN`
    over the last :data:`PROGRESS_WINDOW` iterations."""
    history = []

    def stop(it, E):
        history.append(E)
        return bool(it >= minimum and len(history) > PROGRESS_WINDOW and
                    history[-1] > (1.0 - PROGRESS_GAIN) * history[-1 - PROGRESS_WINDOW])

    return stop


def _star_phase(x, T, faces, boundary, vol_share, face_share, metric, executor, *, iterations, memory,
                rel_tolerance, face_weight, damp, keep_best, robust, extend=1, refresh=None):
    """The vertex-star phase of :func:`refine_ball_lbfgs`, with its probe and fallback (:data:`STAR_FORM`)."""
    def energy(form, weight):
        return BarrierVolumeEnergy(T, faces, boundary, vol_share, face_share, face_weight=face_weight,
                                   star_weight=1.0, tet_weight=weight, star_form=form, executor=executor)

    form, weight = (STAR_FALLBACK_FORM, STAR_FALLBACK_TET_WEIGHT) if robust else (STAR_FORM, STAR_TET_WEIGHT)
    star = energy(form, weight)
    best = {}
    probe = {"struggles": False, "D0": star.distortion(x)}

    minimum = iterations
    iterations = extend * iterations
    progress = _progress_stop(minimum)

    def callback(it, xi, E):
        d = None
        if keep_best:
            d = star.distortion(xi)
            if not best or d < best["D"]:
                best.update(D=d, x=xi.copy(), iteration=it)
        if it == STAR_PROBE_ITERATIONS and not robust:
            d = star.distortion(xi) if d is None else d
            probe["D"] = d
            if d > (1.0 - STAR_PROBE_GAIN) * probe["D0"]:
                probe["struggles"] = True
                return True
        return it > 0 and progress(it, E)  # after the best iterate is recorded

    if keep_best:
        callback(0, x, None)
    x, info = preconditioned_lbfgs(star, x, metric, iterations=iterations, memory=memory,
                                   rel_tolerance=rel_tolerance, damp=damp, callback=callback, refresh=refresh)
    info.update(form=form, tet_weight=weight, evaluations=star.evaluations)
    if probe["struggles"] and iterations > info["iterations"]:
        done = info["iterations"]
        log.info("star phase: D %.4g -> %.4g in %d iterations; going on in the %r form", probe["D0"], probe["D"],
                 done, STAR_FALLBACK_FORM)
        star = energy(STAR_FALLBACK_FORM, STAR_FALLBACK_TET_WEIGHT)
        progress = _progress_stop(minimum)  # the callback counts from the phase's start
        x, more = preconditioned_lbfgs(star, x, metric, iterations=iterations - done, memory=memory,
                                       rel_tolerance=rel_tolerance, damp=damp, refresh=refresh,
                                       callback=lambda it, xi, E: callback(it + done, xi, E))
        info = {**more, "iterations": done + more["iterations"], "energy_before": info["energy_before"],
                "form": f"{STAR_FORM}, then {STAR_FALLBACK_FORM}", "tet_weight": STAR_FALLBACK_TET_WEIGHT,
                "probe_distortion": [probe["D0"], probe["D"]],
                "evaluations": info["evaluations"] + star.evaluations}
    if keep_best:
        x = best["x"]
        info.update(best_iteration=best["iteration"], distortion=best["D"])
    return x, info


def refine_ball_lbfgs(U: np.ndarray, T: np.ndarray, boundary: np.ndarray, faces: np.ndarray,
                      vol_share: np.ndarray, face_share: np.ndarray, precond, *, iterations: int = 40,
                      star_iterations: int = 0, memory: int = 10, rel_tolerance: float = 1e-6,
                      face_weight: float = FACE_WEIGHT, local_damping: bool = False, keep_best: bool = False,
                      robust_star: bool = False, extend: int = 1, metric_factory=None):
    """Lower the volume distortion of a bijective ball map (module docstring).

    Parameters
    ----------
    U : (n, 3) float array
        A map with no inverted tet and no folded boundary face; boundary rows on the unit sphere.
    T, boundary, faces, vol_share, face_share
        As in :class:`BarrierVolumeEnergy`.
    precond : callable
        ``K^-1`` of the metric on (n, 3) arrays (:meth:`meshparam.linalg.solvers.DirichletSolver.preconditioner`
        of the shifted Laplacian).
    iterations : int
        L-BFGS iterations on the tet energy (fewer where (6.1) stops falling: :data:`DISTORTION_GAIN`).
    star_iterations : int
        Then L-BFGS iterations on the vertex-star energy (``star_weight=1``, ``star_form=``
        :data:`STAR_FORM`, ``tet_weight=`` :data:`STAR_TET_WEIGHT` in :class:`BarrierVolumeEnergy`), in the
        same metric: the tet term evens out single tets, the star term the volume distribution that (6.1)
        measures. Where the first :data:`STAR_PROBE_ITERATIONS` of them lower D by less than
        :data:`STAR_PROBE_GAIN`, the rest run in the :data:`STAR_FALLBACK_FORM` form.
    memory, rel_tolerance
        As in :func:`preconditioned_lbfgs`.
    local_damping : bool
        Damp each trial step at the vertices of the tets it would invert (and the boundary faces it would
        fold) before the line search tests it (:func:`meshparam.maps.gauss_newton.damp_until_valid`),
        instead of only halving the whole step: for rough starts, where the barrier refuses most steps.
    keep_best : bool
        Return, of the start and the star phase's iterates, the one with the lowest total volume distortion
        (6.1), which the star energy follows only roughly where single tets are extreme (the 1M-tet cube:
        D between 0.0033 and 0.0041 from the 6th to the 14th star iteration).
    robust_star : bool
        Run the whole star phase in the :data:`STAR_FALLBACK_FORM` form (no probe): for starts with
        extreme tets, e.g. after a very wide untangling.
    extend : int
        Each phase may run up to ``extend`` times its iterations, as long as its energy keeps falling
        (:data:`PROGRESS_GAIN` over :data:`PROGRESS_WINDOW` iterations).

    Returns
    -------
    U : (n, 3) float array
        The refined map, still bijective, boundary rows on the sphere.
    info : dict
        The L-BFGS figures, ``evaluations`` of the energy and ``seconds``; with a star phase, its
        figures under ``"star"``.
    """
    t0 = time.perf_counter()
    n = U.shape[0]

    def wrap(precond):
        return lambda v: np.asarray(precond(v.reshape(n, 3)), dtype=np.float64).ravel()

    metric = wrap(precond)
    refresh = None
    if metric_factory is not None:
        def refresh(it, x):
            return wrap(metric_factory(retract(x.reshape(n, 3), boundary)[0])) if it % REFRESH == 0 else None

    workers = min(os.cpu_count() or 1, 8)
    x = np.array(U, dtype=np.float64).ravel()
    damp = _local_damping(T, faces, boundary) if local_damping else None
    # the many small BLAS calls of the loop (dot products, triangular solves) run faster on one thread;
    # the energy's chunks use the cores instead
    with serial_blas(), ThreadPoolExecutor(max_workers=workers) as pool:
        executor = pool if workers > 1 else None
        energy = BarrierVolumeEnergy(T, faces, boundary, vol_share, face_share, face_weight=face_weight,
                                     executor=executor)
        info = {"iterations": 0, "energy_before": None, "energy_after": None, "stopped": "not run"}
        if iterations > 0:
            progress, stalled = _progress_stop(iterations), _distortion_stop(energy)
            x, info = preconditioned_lbfgs(energy, x, metric, iterations=extend * iterations, memory=memory,
                                           rel_tolerance=rel_tolerance, damp=damp, refresh=refresh,
                                           callback=lambda it, xi, E: progress(it, E) | stalled(it, xi))
        info["evaluations"] = energy.evaluations
        if star_iterations > 0:
            x, info["star"] = _star_phase(x, T, faces, boundary, vol_share, face_share, metric, executor,
                                          iterations=star_iterations, memory=memory, rel_tolerance=rel_tolerance,
                                          face_weight=face_weight, damp=damp, keep_best=keep_best,
                                          robust=robust_star, extend=extend, refresh=refresh)
    X, _ = energy.positions(x)
    info["seconds"] = time.perf_counter() - t0
    log.info("L-BFGS: energy %s -> %s in %d iterations (%d evaluations), star phase %s, %.2f s",
             info["energy_before"], info["energy_after"], info["iterations"], info["evaluations"],
             info.get("star", {}).get("iterations"), info["seconds"])
    return X, info

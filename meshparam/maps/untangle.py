"""Untangling a ball map: every tet positive, every boundary face unfolded, boundary on the sphere.

The Gauss-Newton refinement (:mod:`.volume_newton`) never inverts a tet, but it cannot always
undo inversions it starts with: when (nearly) every vertex of a region lies on the boundary, as in
thin limbs tetrahedralized without interior vertices, the tets' volumes are fixed by the boundary
map alone, and its log-ratio residuals pull in directions that do not untangle. App. B.3 of the
paper counts such tets; it does not remove them.

Here the inverted tets and folded boundary faces are removed by minimising a one-sided quadratic
penalty that is zero exactly when every element has at least a ``margin`` of its volume share,

    E = sum_tau (max(0, m |tau| - |f(tau)|) / |tau|)^2 + sum_t (max(0, m c_t - det(f(t)) / 6) / c_t)^2,

over the vertices near the defects (the rest stay fixed), with boundary vertices parametrised
radially (``x = p / |p|``) so they stay on the unit sphere, by L-BFGS in the metric of the freed
vertices' graph Laplacian, each element's edges weighted by ``share^(-2/3)``
(:func:`meshparam.maps.lbfgs.preconditioned_lbfgs`). Here ``|tau|`` is a tet's share of the
ball's volume in the source, ``c_t`` a boundary face's share of it by area, and
``det(f(t)) / 6`` the signed volume of the cone from the centre over the face: positive exactly
when the face is unfolded on the sphere (App. B.1). With every tet positive and every boundary
face unfolded the map is a bijection onto the inscribed polyhedron (its degree is 1). The first
round frees only the defects' own vertices; the region grows when the penalty stops making progress
inside it. Where a wider round does not lower the count of defects, and after the last round, the penalty
weights of the elements inverted or folded are raised tenfold at a time, as a penalty method raises the
weights of the constraints it violates, and the penalty minimised again near them
(:data:`ESCALATION_FACTOR`).

:func:`untangle_cap_tets` runs the same on the boundary map alone, before the interior is placed:
a tet with all four corners on the boundary has the volume the boundary map gives it, and where that
is negative (a boundary edge that is not locally Delaunay on the sphere under a cap tet) no interior
move can fix it.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from ..geometry import corner_edges, cross_columns, dot_columns, element_columns
from ..solid.laplacian import TET_EDGES, tet_volumes
from ..surface.bijectivity import face_dets
from .lbfgs import preconditioned_lbfgs, pull_back, retract
from .volume_lbfgs import BarrierVolumeEnergy

log = logging.getLogger(__name__)

#: Share of its volume (or cone volume) that the penalty asks of every element near a defect.
MARGIN = 0.05
#: The minimisation stops once every element near the defects holds this fraction of its margin: the
#: barrier refinement that follows does the rest.
CLEAR = 0.2
#: ... or this many iterations after every element turned positive (the barrier refinement needs a
#: bijective start, not a margin) ...
POSITIVE_ITERATIONS = 20
#: ... or, in a round that is not the last, once over this many iterations neither the count of inverted
#: and folded elements has fallen nor the penalty by :data:`PROGRESS_GAIN`: the next round frees a wider
#: region around those left (docs/decisions.md D8).
PROGRESS_ITERATIONS = 60
PROGRESS_GAIN = 0.05
#: ... or, in the last round, once the penalty gains less than :data:`STALL_GAIN` over :data:`STALL_ITERATIONS`
#: iterations, positive or not (docs/decisions.md D8, D14).
STALL_ITERATIONS = 200
STALL_GAIN = 0.01
#: Where a round over a wider region leaves no fewer defects than the best map, or the last round leaves any
#: (a local minimum of the penalty: the neighbours' margins hold them at a small negative volume,
#: docs/decisions.md D25), the weights of those left are multiplied by this factor and the penalty minimised
#: again, from the best map, over its defects and :data:`ESCALATION_RINGS` rings around; each later try
#: raises the weights of what the last one left, as long as the largest weight stays at most
#: :data:`ESCALATION_WEIGHT` (the penalty then holds almost only the stuck elements) ...
ESCALATION_FACTOR = 10.0
ESCALATION_WEIGHT = 1e6
ESCALATION_RINGS = 2
#: ... and stops after this many tries in a row that leave no fewer defects than the best map.
ESCALATION_PATIENCE = 3


def untangle_ball_map(U, T, boundary, faces, vol_src, face_share, *, margin: float = MARGIN, rings: int = 1,
                      max_rounds: int = 7, max_iterations: int = 20_000, neighbours=None):
    """Remove inverted tets and folded boundary faces of a ball map (module docstring).

    Parameters
    ----------
    U : (n, 3) float array
        The map; boundary vertices on the unit sphere.
    T : (k, 4) int array
        Positively oriented source tets.
    boundary : (n,) bool array
    faces : (m, 3) int array
        Outward boundary triangles.
    vol_src : (k,) float array
        Source tet volumes, scaled so that they sum to the ball's volume.
    face_share : (m,) float array
        Each boundary face's share of the ball's volume (e.g. by source area).
    margin, rings, max_rounds, max_iterations
        Penalty margin; rings of neighbours freed around the defects in the second round (the first
        frees only the defects' own vertices; each later round doubles the rings); rounds before giving
        up; L-BFGS iterations per round.
    neighbours : sequence of int arrays, optional
        Elements (rows of vertex indices) through which the rings grow; default ``[T]``.

    Returns
    -------
    U : (n, 3) float array
        The untangled map (the input when there is nothing to do).
    info : dict
        ``inverted_before``, ``folded_before``, ``inverted_after``, ``folded_after``, ``rounds``,
        ``free_vertices`` (last round), ``freed_vertices`` (in any round), ``escalations`` (tries with
        raised weights), ``iterations`` (L-BFGS, all rounds), ``seconds``.
    """
    t0 = time.perf_counter()
    U = np.array(U, dtype=np.float64)
    T = np.asarray(T, dtype=np.int64)
    faces = np.asarray(faces, dtype=np.int64)
    n = U.shape[0]
    bad_t = tet_volumes(U, T) <= 0
    bad_f = face_dets(U, faces) <= 0
    info = {"inverted_before": int(bad_t.sum()), "folded_before": int(bad_f.sum()), "rounds": 0,
            "free_vertices": 0, "freed_vertices": 0, "escalations": 0, "iterations": 0}
    if not (bad_t.any() or bad_f.any()):
        info.update(inverted_after=0, folded_after=0, seconds=time.perf_counter() - t0)
        return U, info

    seeds = _defect_vertices(n, T, faces, bad_t, bad_f)
    freed = np.zeros(n, dtype=bool)
    grow_through = [T] if neighbours is None else list(neighbours)

    def run_round(start, start_t, start_f, free, **kw):
        trial, tets, tris, res = _penalty_round(start, T, faces, free, boundary, vol_src, face_share, margin=margin,
                                                max_iterations=max_iterations, **kw)
        info["iterations"] += int(res["iterations"])
        # only the elements touching the moved vertices can have changed sign
        trial_t, trial_f = start_t.copy(), start_f.copy()
        trial_t[tets] = tet_volumes(trial, T[tets]) <= 0
        trial_f[tris] = face_dets(trial, faces[tris]) <= 0
        return trial, trial_t, trial_f, res

    def raise_weights(U, bad_t, bad_f):
        # the penalty method's continuation, each try from the best map: the weights of what the last try
        # left inverted or folded raised; stopped when no try improves on the best or the weights get too large
        t_weight, f_weight = np.ones(len(T)), np.ones(len(faces))
        last_t, last_f, tries_since_best = bad_t, bad_f, 0
        while (bad_t.any() or bad_f.any()) and tries_since_best < ESCALATION_PATIENCE and \
                max(t_weight.max(), f_weight.max()) * ESCALATION_FACTOR <= ESCALATION_WEIGHT:
            t_weight[last_t] *= ESCALATION_FACTOR
            f_weight[last_f] *= ESCALATION_FACTOR
            free = _grow(_defect_vertices(n, T, faces, bad_t, bad_f), grow_through, ESCALATION_RINGS)
            freed[free] = True
            info["escalations"] += 1
            trial, last_t, last_f, res = run_round(U, bad_t, bad_f, free, last_chance=True, t_weight=t_weight,
                                                   f_weight=f_weight)
            left_t, left_f = int(last_t.sum()), int(last_f.sum())
            log.info("untangling, weights raised %d times: %d free vertices, %d iterations, %d inverted tets and "
                     "%d folded boundary faces left", info["escalations"], int(free.sum()), res["iterations"],
                     left_t, left_f)
            tries_since_best += 1
            if left_t + left_f < int(bad_t.sum() + bad_f.sum()):
                U, bad_t, bad_f, tries_since_best = trial, last_t, last_f, 0
        return U, bad_t, bad_f

    raised_on = None  # the best map the weights were last raised from
    for round_ in range(max_rounds):
        free = _grow(seeds, grow_through, 0 if round_ == 0 else rings * 2 ** (round_ - 1))
        freed |= free
        info.update(rounds=round_ + 1, free_vertices=int(free.sum()), freed_vertices=int(freed.sum()))
        trial, trial_t, trial_f, res = run_round(U, bad_t, bad_f, free,
                                                 last_chance=round_ == max_rounds - 1 or free.all())
        left_t, left_f = int(trial_t.sum()), int(trial_f.sum())
        log.info("untangling round %d: %d free vertices, penalty %.3g after %d iterations, %d inverted tets and "
                 "%d folded boundary faces left", round_ + 1, int(free.sum()), res["energy_after"],
                 res["iterations"], left_t, left_f)
        progress = left_t + left_f < int(bad_t.sum() + bad_f.sum())
        if progress:
            U, bad_t, bad_f = trial, trial_t, trial_f
        if (left_t == 0 and left_f == 0) or free.all():
            break
        if 0 < round_ < max_rounds - 1 and not progress and raised_on is not U:
            # a wider region did not help: try the raised weights now, kept only where they clear every defect
            # (a partial result would change the start of the wider rounds, which often do better); after the
            # last round their best is kept
            raised_on = U
            R, R_t, R_f = raise_weights(U, bad_t, bad_f)
            if not (R_t.any() or R_f.any()):
                U, bad_t, bad_f = R, R_t, R_f
                break
        seeds = _defect_vertices(n, T, faces, bad_t, bad_f)
    if (bad_t.any() or bad_f.any()) and raised_on is not U:
        U, bad_t, bad_f = raise_weights(U, bad_t, bad_f)
    info["freed_vertices"] = int(freed.sum())
    info["inverted_after"] = int(bad_t.sum())
    info["folded_after"] = int(bad_f.sum())
    info["seconds"] = time.perf_counter() - t0
    return U, info


def _defect_vertices(n: int, T, faces, bad_t, bad_f) -> np.ndarray:
    """Mask of the vertices of the inverted tets and folded boundary faces."""
    seeds = np.zeros(n, dtype=bool)
    seeds[T[bad_t].ravel()] = True
    seeds[faces[bad_f].ravel()] = True
    return seeds


def _penalty_round(U, T, faces, free, boundary, vol_src, face_share, *, margin: float, last_chance: bool,
                   max_iterations: int, t_weight=None, f_weight=None):
    """One round of the module docstring's penalty over the ``free`` vertices: ``(trial map, tets, tris, res)``.

    ``t_weight``, ``f_weight`` (per tet and per boundary face, default 1) multiply the elements' relative
    deficits (their squares are the terms) and their edges' weights in the metric.

    ``tets`` and ``tris`` are the elements that touch a free vertex (the only ones whose sign can change),
    ``res`` the L-BFGS's record. The round stops as :data:`CLEAR`, :data:`POSITIVE_ITERATIONS`,
    :data:`PROGRESS_ITERATIONS` (not the last round) and :data:`STALL_ITERATIONS` (the last) say.
    """
    n = U.shape[0]
    tets = np.flatnonzero(free[T].any(axis=1))
    tris = np.flatnonzero(free[faces].any(axis=1))
    # local numbering of the vertices the penalty sees; the fixed ones are constants
    support = np.unique(np.concatenate([T[tets].ravel(), faces[tris].ravel()]))
    local = np.full(n, -1, dtype=np.int64)
    local[support] = np.arange(support.size)
    Tl, Fl = local[T[tets]], local[faces[tris]]
    t_target = margin * vol_src[tets]
    f_target = margin * face_share[tris]
    # each element's deficit relative to its own share: a tiny tet of a crushed limb weighs as much as any
    # other (docs/decisions.md D8)
    t_sc, f_sc = vol_src[tets], face_share[tris]
    # each term is (weight * deficit / share)^2
    tw = np.ones(tets.size) if t_weight is None else t_weight[tets]
    fw = np.ones(tris.size) if f_weight is None else f_weight[tris]
    idx = np.flatnonzero(free)
    free_local = local[idx]
    on_sphere = np.flatnonzero(boundary[idx])  # rows of the free vertices on the sphere
    if on_sphere.size == idx.size:  # all of them (the cap tets' rounds): views instead of gathers
        on_sphere = slice(None)
    base = U[support]
    m = support.size
    state = {"clear": False, "best": np.inf, "best_it": 0, "best_E": np.inf}

    def energy(x):
        Q, norm = retract(x.reshape(-1, 3), on_sphere)
        X = base.copy()
        X[free_local] = Q
        vol, det = _element_volumes(X, Tl, Fl)
        state["clear"] = bool((vol >= CLEAR * t_target).all() and (det >= CLEAR * f_target).all())
        state["bad"] = int((vol <= 0).sum() + (det <= 0).sum())
        state["positive"] = state["bad"] == 0
        s = np.maximum(0.0, t_target - vol) / t_sc * tw
        sf = np.maximum(0.0, f_target - det) / f_sc * fw
        # only the elements below their margin have a gradient (the others add zeros)
        at, af = np.flatnonzero(s), np.flatnonzero(sf)
        tet_grads, face_grads = _element_gradients(X, Tl[at], Fl[af])
        g = _gradient(m, Tl[at], tet_grads, -2.0 * s[at] / t_sc[at] * tw[at], Fl[af], face_grads,
                      -2.0 * sf[af] / f_sc[af] * fw[af])
        return float(s @ s + sf @ sf), pull_back(g[free_local], Q, on_sphere, norm).ravel()

    history = []

    def stop(it, x, E):
        # the flags are those of the last evaluation: the accepted iterate
        if state["clear"]:
            return True
        if state["positive"]:
            state["since_positive"] = state.get("since_positive", 0) + 1
            if state["since_positive"] > POSITIVE_ITERATIONS:
                return True
        if state["bad"] < state["best"] or E < (1.0 - PROGRESS_GAIN) * state["best_E"]:
            state["best"], state["best_it"], state["best_E"] = min(state["bad"], state["best"]), it, E
        if not last_chance:
            return it - state["best_it"] > PROGRESS_ITERATIONS  # a wider region is next
        history.append(E)
        return bool(len(history) > STALL_ITERATIONS and history[-1] > (1.0 - STALL_GAIN) *
                    history[-1 - STALL_ITERATIONS])

    # edges weighted by w share^(-2/3), not by the terms' curvature w^2 share^(-2/3) (with it knight's cap
    # stage took 9 tries against 6, docs/decisions.md D25)
    metric = _free_metric(Tl, Fl, free_local, m, t_sc / tw ** 1.5, f_sc / fw ** 1.5)
    x, res = preconditioned_lbfgs(energy, U[idx].ravel(), metric, iterations=max_iterations, rel_tolerance=1e-12,
                                  callback=stop)
    P = x.reshape(-1, 3)
    P[on_sphere] /= np.linalg.norm(P[on_sphere], axis=1, keepdims=True)
    trial = U.copy()
    trial[idx] = P
    return trial, tets, tris, res


def untangle_cap_tets(X, T, boundary, faces, vol_src, face_share):
    """Make every tet whose four corners are on the boundary positive by moving boundary vertices on the sphere.

    ``X`` holds the boundary map in its ``boundary`` rows (the other rows are ignored and returned as
    they are); the rest as in :func:`untangle_ball_map`, whose penalty runs on those cap tets and the
    boundary faces, the rings growing through both. Returns ``(X, info)`` (``info`` as there, with
    ``cap_tets``); tets it leaves inverted are left to :func:`untangle_ball_map` on the whole map.
    """
    cap = np.flatnonzero(boundary[T].all(axis=1))
    if cap.size == 0:
        return X, {"cap_tets": 0, "inverted_before": 0, "inverted_after": 0}
    Tc = T[cap]
    X, info = untangle_ball_map(X, Tc, boundary, faces, vol_src[cap], face_share, neighbours=[Tc, faces])
    info["cap_tets"] = int(cap.size)
    log.info("cap tets: %d, %d inverted by the boundary map, %d after %.2f s", cap.size, info["inverted_before"],
             info["inverted_after"], info["seconds"])
    return X, info


def _free_metric(Tl, Fl, free_local, m, t_share, f_share):
    """``v -> K^-1 v`` on the free vertices' flat (3 f,) vectors: ``K`` their block of the graph Laplacian
    of the tets' and the faces' edges, each element's edges weighted by ``share^(-2/3)`` (its shares
    ``t_share``, ``f_share``), the diagonal raised by 1 % (definite also where no vertex is fixed)."""
    import scipy.sparse as sp

    from ..linalg.solvers import cholmod_analyze, resolve_solver

    E = np.concatenate([Tl[:, TET_EDGES].reshape(-1, 2), Fl[:, [0, 1]], Fl[:, [1, 2]], Fl[:, [2, 0]]])
    # each element's edges weighted like its relative penalty's curvature, ~ 1 / h^2 with h = share^(1/3)
    w = np.concatenate([np.repeat(t_share ** (-2.0 / 3.0), 6), np.tile(f_share ** (-2.0 / 3.0), 3)])
    A = sp.coo_matrix((w, (E[:, 0], E[:, 1])), shape=(m, m)).tocsr()
    A = A + A.T
    L = (sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A).tocsr()
    K = L[free_local][:, free_local].tocsc()
    K = (K + sp.diags(0.01 * K.diagonal())).tocsc()
    f = len(free_local)
    if resolve_solver("auto") == "cholmod":
        factor = cholmod_analyze(K)
        factor.cholesky_inplace(K)
        solve = factor
    else:
        import scipy.sparse.linalg as spla

        solve = spla.splu(K).solve
    return lambda v: np.asarray(solve(v.reshape(f, 3)), dtype=np.float64).ravel()


def _element_volumes(X, T, F):
    """Signed tet volumes and boundary cone volumes ``det(a, b, c) / 6``."""
    d1, d2, d3 = corner_edges(element_columns(X, np.ascontiguousarray(T.T)))
    vol = -dot_columns(d1, cross_columns(d3, d2)) / 6.0
    q = element_columns(X, np.ascontiguousarray(F.T))
    det = dot_columns(q[0], cross_columns(q[1], q[2])) / 6.0
    return vol, det


def _element_gradients(X, T, F):
    """The corner gradients of :func:`_element_volumes`: triples of (k,) columns (:mod:`meshparam.geometry`),
    one triple per corner, for the tets and for the faces."""
    d1, d2, d3 = corner_edges(element_columns(X, np.ascontiguousarray(T.T)))
    N1, N2, N3 = cross_columns(d3, d2), cross_columns(d1, d3), cross_columns(d2, d1)
    g0 = [(N1[a] + N2[a] + N3[a]) / 6.0 for a in range(3)]
    tet_grads = (g0, [-v / 6.0 for v in N1], [-v / 6.0 for v in N2], [-v / 6.0 for v in N3])
    q = element_columns(X, np.ascontiguousarray(F.T))
    bc, ca, ab = cross_columns(q[1], q[2]), cross_columns(q[2], q[0]), cross_columns(q[0], q[1])
    face_grads = tuple([v / 6.0 for v in h] for h in (bc, ca, ab))
    return tet_grads, face_grads


def _gradient(m, T, tet_grads, d_vol, F, face_grads, d_det):
    """``sum d_vol * dvol/dx + sum d_det * ddet/dx`` gathered onto the ``m`` vertices."""
    g = np.empty((m, 3))
    rows = np.concatenate([T.T.ravel(), F.T.ravel()])
    for a in range(3):
        w = np.concatenate([grad[a] * d_vol for grad in tet_grads] + [grad[a] * d_det for grad in face_grads])
        g[:, a] = np.bincount(rows, weights=w, minlength=m)
    return g


def _grow(seeds, elements, rings):
    """``seeds`` grown by ``rings`` rings of neighbours through each array of ``elements`` (vertex masks)."""
    free = seeds.copy()
    for _ in range(rings):
        grown = free.copy()
        for E in elements:
            grown[E[free[E].any(axis=1)].ravel()] = True
        free = grown
    return free


def polish_ball_map(U, T, boundary, faces, vol_src, face_share, *, iterations: int = 3000, face_weight: float = 0.01,
                    memory: int = 20):
    """Lower the volume distortion of an untangled ball map without inverting or folding anything.

    Minimises ``sum w_tau log(rho_tau)^2 + face_weight * sum c_t log(gamma_t)^2`` (``rho`` the
    normalised volume ratios, ``gamma`` the boundary faces' normalised cone-volume ratios against
    their area shares ``c_t``), a barrier for both: it is infinite at a flat tet or face
    (:class:`meshparam.maps.volume_lbfgs.BarrierVolumeEnergy`), by
    :func:`~meshparam.maps.lbfgs.preconditioned_lbfgs` in the plain (identity) metric, whose line
    search refuses any inverting or folding step; boundary vertices parametrised radially stay on the
    sphere. Used after :func:`untangle_ball_map`, where the
    Gauss-Newton steps, damped by the near-flat tets the untangling leaves, stall.

    Returns
    -------
    U : (n, 3) float array
    info : dict
        ``iterations``, ``energy_before``, ``energy_after``, ``seconds``.
    """
    t0 = time.perf_counter()
    energy = BarrierVolumeEnergy(T, faces, boundary, vol_src, face_share, face_weight=face_weight)
    x, info = preconditioned_lbfgs(energy, np.array(U, dtype=np.float64).ravel(), lambda v: v,
                                   iterations=iterations, memory=memory, rel_tolerance=1e-10, first_step=1e-3)
    P, _ = energy.positions(x)
    info = {"iterations": info["iterations"], "energy_before": info["energy_before"],
            "energy_after": info["energy_after"], "seconds": time.perf_counter() - t0}
    log.info("polish: energy %.4g -> %.4g in %d L-BFGS iterations, %.2f s", info["energy_before"],
             info["energy_after"], info["iterations"], info["seconds"])
    return P, info

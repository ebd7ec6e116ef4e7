"""Untangling a ball map: every tet positive, every boundary face unfolded, boundary on the sphere.

The Gauss-Newton refinement (:mod:`.volume_newton`) never inverts a tet, but it cannot always
undo inversions it starts with: when (nearly) every vertex of a region lies on the boundary, as in
thin limbs tetrahedralized without interior vertices, the tets' volumes are fixed by the boundary
map alone, and its log-ratio residuals pull in directions that do not untangle. App. B.3 of the
paper counts such tets; it does not remove them.

Here the inverted tets and folded boundary faces are removed by minimising a one-sided quadratic
penalty that is zero exactly when every element has at least a ``margin`` of its volume share,

    E = sum_tau (max(0, m |tau| - |f(tau)|) / s)^2 + sum_t (max(0, m c_t - det(f(t)) / 6) / s_c)^2,

over the vertices near the defects (the rest stay fixed), with boundary vertices parametrised
radially (``x = p / |p|``) so they stay on the unit sphere, by L-BFGS. Here ``|tau|`` is a tet's
share of the ball's volume in the source, ``c_t`` a boundary face's share of it by area, and
``det(f(t)) / 6`` the signed volume of the cone from the centre over the face: positive exactly
when the face is unfolded on the sphere (App. B.1). With every tet positive and every boundary
face unfolded the map is a bijection onto the inscribed polyhedron (its degree is 1). The region
grows when the penalty cannot reach zero inside it.
"""
from __future__ import annotations

import logging
import time

import numpy as np

from ..tetlaplacian import tet_volumes
from .volume_lbfgs import BarrierVolumeEnergy, preconditioned_lbfgs, pull_back, retract

log = logging.getLogger(__name__)

#: Share of its volume (or cone volume) that the penalty asks of every element near a defect.
MARGIN = 0.05
#: The minimisation stops once every element near the defects holds this fraction of its margin: the
#: barrier refinement that follows does the rest. (Driving the penalty to exactly zero took 8670 L-BFGS
#: iterations and 33 s on fTetWild's solid of spot.obj, ending at 2e-9.)
CLEAR = 0.2
#: ... or once the penalty gains less than :data:`STALL_GAIN` over :data:`STALL_ITERATIONS` iterations, when
#: every element is positive (or when a wider region is still to come): the knight_1k solid's last round
#: took 7172 iterations (29 s) to go from positive to a penalty of 4e-9.
STALL_ITERATIONS = 200
STALL_GAIN = 0.01


def _cone_dets(U, F):
    a, b, c = U[F[:, 0]], U[F[:, 1]], U[F[:, 2]]
    return np.einsum("ij,ij->i", a, np.cross(b, c)) / 6.0


def untangle_ball_map(U, T, boundary, faces, vol_src, face_share, *, margin: float = MARGIN, rings: int = 2,
                      max_rounds: int = 5, max_iterations: int = 20_000):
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
        Penalty margin; initial rings of neighbours freed around the defects (doubled each round
        that does not untangle); rounds before giving up; L-BFGS iterations per round.

    Returns
    -------
    U : (n, 3) float array
        The untangled map (the input when there is nothing to do).
    info : dict
        ``inverted_before``, ``folded_before``, ``inverted_after``, ``folded_after``, ``rounds``,
        ``free_vertices`` (last round), ``iterations`` (L-BFGS, all rounds), ``seconds``.
    """
    from scipy.optimize import minimize

    t0 = time.perf_counter()
    U = np.array(U, dtype=np.float64)
    T = np.asarray(T, dtype=np.int64)
    faces = np.asarray(faces, dtype=np.int64)
    n = U.shape[0]
    bad_t = tet_volumes(U, T) <= 0
    bad_f = _cone_dets(U, faces) <= 0
    info = {"inverted_before": int(bad_t.sum()), "folded_before": int(bad_f.sum()), "rounds": 0,
            "free_vertices": 0, "iterations": 0}
    if not (bad_t.any() or bad_f.any()):
        info.update(inverted_after=0, folded_after=0, seconds=time.perf_counter() - t0)
        return U, info

    seeds = np.zeros(n, dtype=bool)
    seeds[T[bad_t].ravel()] = True
    seeds[faces[bad_f].ravel()] = True
    t_scale = float(vol_src.mean())
    f_scale = float(face_share.mean())
    for round_ in range(max_rounds):
        free = _grow(seeds, T, rings * 2 ** round_)
        info["rounds"] = round_ + 1
        info["free_vertices"] = int(free.sum())
        tets = np.flatnonzero(free[T].any(axis=1))
        tris = np.flatnonzero(free[faces].any(axis=1))
        # local numbering of the vertices the penalty sees; the fixed ones are constants
        support = np.unique(np.concatenate([T[tets].ravel(), faces[tris].ravel()]))
        local = np.full(n, -1, dtype=np.int64)
        local[support] = np.arange(support.size)
        Tl, Fl = local[T[tets]], local[faces[tris]]
        t_target = margin * vol_src[tets]
        f_target = margin * face_share[tris]
        idx = np.flatnonzero(free)
        free_local = local[idx]
        on_sphere = boundary[idx]
        base = U[support]
        m = support.size

        state = {"clear": False}

        def energy(x):
            Q, norm = retract(x.reshape(-1, 3), on_sphere)
            X = base.copy()
            X[free_local] = Q
            vol, tet_grads, det, face_grads = _element_volumes(X, Tl, Fl)
            state["clear"] = bool((vol >= CLEAR * t_target).all() and (det >= CLEAR * f_target).all())
            state["positive"] = bool((vol > 0).all() and (det > 0).all())
            s = np.maximum(0.0, t_target - vol) / t_scale
            sf = np.maximum(0.0, f_target - det) / f_scale
            g = _gradient(m, Tl, tet_grads, -2.0 * s / t_scale, Fl, face_grads, -2.0 * sf / f_scale)
            return float(s @ s + sf @ sf), pull_back(g[free_local], Q, on_sphere, norm).ravel()

        history = []
        last_chance = round_ == max_rounds - 1 or free.all()

        def stop_when_clear(intermediate_result):
            # the flags are those of the last evaluation, usually the accepted iterate: confirm on it
            if state["clear"]:
                energy(intermediate_result.x)
                if state["clear"]:
                    raise StopIteration
            history.append(intermediate_result.fun)
            if len(history) > STALL_ITERATIONS and \
                    history[-1] > (1.0 - STALL_GAIN) * history[-1 - STALL_ITERATIONS]:
                energy(intermediate_result.x)
                if state["positive"] or not last_chance:
                    raise StopIteration

        res = minimize(energy, U[idx].ravel(), jac=True, method="L-BFGS-B", callback=stop_when_clear,
                       options={"maxiter": max_iterations, "maxfun": 2 * max_iterations, "gtol": 1e-16,
                                "ftol": 1e-18})
        info["iterations"] += int(res.nit)
        P = res.x.reshape(-1, 3)
        P[on_sphere] /= np.linalg.norm(P[on_sphere], axis=1, keepdims=True)
        trial = U.copy()
        trial[idx] = P
        # only the elements touching the moved vertices can have changed sign
        trial_t, trial_f = bad_t.copy(), bad_f.copy()
        trial_t[tets] = tet_volumes(trial, T[tets]) <= 0
        trial_f[tris] = _cone_dets(trial, faces[tris]) <= 0
        left_t, left_f = int(trial_t.sum()), int(trial_f.sum())
        log.info("untangling round %d: %d free vertices, penalty %.3g after %d iterations, %d inverted tets and "
                 "%d folded boundary faces left", round_ + 1, idx.size, res.fun, res.nit, left_t, left_f)
        if left_t + left_f < int(bad_t.sum() + bad_f.sum()):
            U, bad_t, bad_f = trial, trial_t, trial_f
        if left_t == 0 and left_f == 0:
            break
        if free.all():
            break
        seeds = np.zeros(n, dtype=bool)
        seeds[T[bad_t].ravel()] = True
        seeds[faces[bad_f].ravel()] = True
    info["inverted_after"] = int(bad_t.sum())
    info["folded_after"] = int(bad_f.sum())
    info["seconds"] = time.perf_counter() - t0
    return U, info


def _element_volumes(X, T, F):
    """Signed tet volumes and boundary cone volumes ``det(a, b, c) / 6``, with their corner gradients."""
    p = [X[T[:, a]] for a in range(4)]
    d1, d2, d3 = p[1] - p[0], p[2] - p[0], p[3] - p[0]
    N1, N2, N3 = np.cross(d3, d2), np.cross(d1, d3), np.cross(d2, d1)
    vol = -np.einsum("ij,ij->i", d1, N1) / 6.0
    a, b, c = X[F[:, 0]], X[F[:, 1]], X[F[:, 2]]
    bc, ca, ab = np.cross(b, c), np.cross(c, a), np.cross(a, b)
    det = np.einsum("ij,ij->i", a, bc) / 6.0
    return vol, ((N1 + N2 + N3) / 6.0, -N1 / 6.0, -N2 / 6.0, -N3 / 6.0), det, (bc / 6.0, ca / 6.0, ab / 6.0)


def _gradient(m, T, tet_grads, d_vol, F, face_grads, d_det):
    """``sum d_vol * dvol/dx + sum d_det * ddet/dx`` gathered onto the ``m`` vertices."""
    g = np.zeros((m, 3))
    for corner, grad in enumerate(tet_grads):
        _scatter(g, T[:, corner], grad * d_vol[:, None])
    for corner, grad in enumerate(face_grads):
        _scatter(g, F[:, corner], grad * d_det[:, None])
    return g


def _scatter(g, rows, values):
    for axis in range(3):
        g[:, axis] += np.bincount(rows, weights=values[:, axis], minlength=g.shape[0])


def _grow(seeds, T, rings):
    """``seeds`` grown by ``rings`` rings of tet neighbours (vertex masks; one pass over the tets a ring)."""
    free = seeds.copy()
    for _ in range(rings):
        touched = free[T].any(axis=1)
        free[T[touched].ravel()] = True
    return free


def polish_ball_map(U, T, boundary, faces, vol_src, face_share, *, iterations: int = 3000, face_weight: float = 0.01,
                    memory: int = 20):
    """Lower the volume distortion of an untangled ball map without inverting or folding anything.

    Minimises ``sum w_tau log(rho_tau)^2 + face_weight * sum c_t log(gamma_t)^2`` (``rho`` the
    normalised volume ratios, ``gamma`` the boundary faces' normalised cone-volume ratios against
    their area shares ``c_t``), a barrier for both: it is infinite at a flat tet or face
    (:class:`meshparam.maps.volume_lbfgs.BarrierVolumeEnergy`), by
    :func:`~meshparam.maps.volume_lbfgs.preconditioned_lbfgs` in the plain (identity) metric, whose line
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

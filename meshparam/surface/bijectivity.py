"""Bijectivity check (App. B.1) and repair (App. B.2, with growing regions) of sphere maps."""
from __future__ import annotations

import hashlib
import logging

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..geometry import corner_angles, corner_edges, cross_columns, dot_columns, element_columns
from ..maps.stereographic import inverse_stereographic, stereographic

log = logging.getLogger(__name__)


def face_dets(U: np.ndarray, F: np.ndarray) -> np.ndarray:
    """``n(t) . c(t)`` per face, shape (m,), App. B.1: ``n = (p1 - p0) x (p2 - p0)``, ``c`` the centroid.

    Mathematically this is ``det(p0, p1, p2)``, but computed from the edge vectors it keeps its sign
    for triangles far smaller than the sphere: ``p0 . (p1 x p2)`` of three nearly equal unit vectors
    cancels to rounding noise (about 1e-16 absolute) once the edges are below ~1e-8, and reported
    thousands of folds on maps whose limbs are compressed that far (human_man_14k: 1378 against 78).
    Its sign does not change when the vertices are rescaled onto the sphere.
    """
    p = element_columns(U, np.ascontiguousarray(F.T))
    n = cross_columns(*corner_edges(p))
    return dot_columns(n, [(p[0][i] + p[1][i] + p[2][i]) / 3.0 for i in range(3)])


def folded_faces(U: np.ndarray, F: np.ndarray, *, orientation: float = 1.0) -> np.ndarray:
    """Indices of the folded faces of a sphere map (App. B.1): ``orientation * n(t) . c(t) <= 0``.

    Parameters
    ----------
    U : (n, 3) float array
        Image vertices on the unit sphere.
    F : (m, 3) int array
    orientation : float
        +1 if the faces of the source mesh point outward, -1 if inward: the map keeps the
        source's orientation, so its folds are counted relative to it.

    Returns
    -------
    (k,) int array
    """
    return np.flatnonzero(orientation * face_dets(U, F) <= 0)


def mean_value_weights(V: np.ndarray, F: np.ndarray) -> sp.csr_matrix:
    """Row-stochastic matrix of mean value weights (eq. B.2) of the mesh ``(V, F)``.

    ``W[i, j] = (tan(phi1 / 2) + tan(phi2 / 2)) / |v_j - v_i|`` normalised per row; all
    weights are positive, so solving with them gives a convex combination map.
    """
    n = V.shape[0]
    ang = corner_angles(V, F)
    t = np.tan(0.5 * np.clip(ang, 1e-12, np.pi - 1e-12))
    rows, cols, vals = [], [], []
    for k in range(3):
        i, j, l = F[:, k], F[:, (k + 1) % 3], F[:, (k + 2) % 3]
        for other in (j, l):
            d = np.linalg.norm(V[other] - V[i], axis=1)
            rows.append(i)
            cols.append(other)
            vals.append(t[:, k] / np.maximum(d, 1e-300))
    W = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n))
    rs = np.asarray(W.sum(axis=1)).ravel()
    return sp.diags(1.0 / np.maximum(rs, 1e-300)) @ W


def _rotation_to_south(d: np.ndarray) -> np.ndarray:
    """Rotation matrix taking the unit vector ``d`` to (0, 0, -1)."""
    target = np.array([0.0, 0.0, -1.0])
    v = np.cross(d, target)
    c = float(np.dot(d, target))
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1.0 + c)


#: The repair stops after this many rounds in a row that lower no region's folds (each frees one ring
#: more); and it untangles (L-BFGS) only regions of at most :data:`UNTANGLE_VERTICES` vertices.
STALL_ROUNDS = 12
UNTANGLE_VERTICES = 5000


def _untangle_region(U: np.ndarray, faces: np.ndarray, I: np.ndarray, R: np.ndarray, orientation: float):
    """New positions (rotated frame) of the free vertices ``I`` that unfold the faces ``faces``.

    In the stereographic chart of the rotation ``R`` (the region near the origin) L-BFGS minimises
    ``sum_t max(0, eps - a_t)^2`` over the free vertices, ``a_t`` the chart area of face ``t`` signed
    so that unfolded faces are positive and ``eps`` a fifth of the faces' median area, and stops once
    every face is positive.
    """
    from scipy.optimize import minimize

    h = stereographic(U @ R.T)
    # the chart (projection from the north pole) reverses the sphere's orientation
    sign = -orientation
    x0 = np.column_stack([h[I].real, h[I].imag]).ravel()
    P = np.column_stack([h.real, h.imag])

    def areas_of(x):
        Q = P.copy()
        Q[I] = x.reshape(-1, 2)
        a, b, c = Q[faces[:, 0]], Q[faces[:, 1]], Q[faces[:, 2]]
        return Q, sign * 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))

    _, a0 = areas_of(x0)
    eps = 0.2 * float(np.median(np.abs(a0)))
    if not eps > 0:
        return U[I] @ R.T

    def fun(x):
        Q, a = areas_of(x)
        viol = np.minimum(a - eps, 0.0)
        g = np.zeros_like(Q)
        # d a / d corner k = sign/2 * J (q_{k+2} - q_{k+1}), J = rotation by +90 degrees
        coef = 2.0 * viol * sign * 0.5
        for k in range(3):
            q1, q2 = Q[faces[:, (k + 1) % 3]], Q[faces[:, (k + 2) % 3]]
            d = np.column_stack([q1[:, 1] - q2[:, 1], q2[:, 0] - q1[:, 0]])
            np.add.at(g, faces[:, k], coef[:, None] * d)
        return float((viol * viol).sum()) / eps**2, g[I].ravel() / eps**2

    unfolded = []

    def stop(x):
        if np.all(areas_of(x)[1] > 0):
            unfolded.append(x.copy())
            raise StopIteration  # scipy >= 1.11 ends the minimisation here

    res = minimize(fun, x0, jac=True, method="L-BFGS-B", callback=stop, options={"maxiter": 500})
    x = unfolded[0] if unfolded else res.x
    return inverse_stereographic(x[0::2] + 1j * x[1::2])


def repair_sphere_folds(V: np.ndarray, F: np.ndarray, U: np.ndarray, *, orientation: float = 1.0,
                        max_rounds: int = 60) -> tuple[np.ndarray, int]:
    """Unfold the folded faces of a sphere map (App. B.2, made robust).

    Each round frees the vertices of the folded faces plus ``k`` rings around them and splits them
    into connected regions. Each region is re-solved in its own chart: its centre rotated to the
    south pole and projected stereographically (conformal, the region near the origin), its vertices
    a convex combination of their neighbours with the mean value weights (B.2) of the source mesh.
    (One chart for all the regions, centred at their common mean, left scattered folds folded:
    arm_17k's 17 after Alg. 4.3.) A region whose folds do not decrease is left as it was, and the
    next round frees one ring more. All other vertices are untouched.

    Returns
    -------
    U : (n, 3) float array
        The repaired map (a copy).
    repaired : int
        Number of faces that were folded at the start.
    """
    from scipy.sparse.csgraph import connected_components

    U = np.array(U, dtype=float, copy=True)
    folded = folded_faces(U, F, orientation=orientation)
    start = folded.size
    if start == 0:
        return U, 0
    n = V.shape[0]
    W = mean_value_weights(V, F)
    A = (sp.identity(n, format="csr") - W).tocsr()
    adj = (W + W.T).tocsr()
    adj.data[:] = 1.0
    vf = sp.csr_matrix((np.ones(F.size), (F.ravel(), np.repeat(np.arange(len(F)), 3))), shape=(n, len(F)))
    rings, stalled = 1, 0
    failed = set()  # regions whose re-solve did not help, with the positions it started from
    for rnd in range(max_rounds):
        free = np.zeros(n, dtype=bool)
        free[F[folded].ravel()] = True
        for _ in range(rings):
            free |= (adj @ free.astype(float)) > 0
        if free.sum() > 0.5 * n:
            # the caller decides what the folds left mean (another start, an error, a warning): not a warning here
            log.info("bijectivity repair: region grew to half the mesh; stopping with %d folds", folded.size)
            break
        I_all = np.flatnonzero(free)
        ncomp, label = connected_components(adj[I_all][:, I_all], directed=False)
        is_folded = np.zeros(len(F), dtype=bool)
        is_folded[folded] = True
        improved = False
        for c in range(ncomp):
            I = I_all[label == c]
            faces = np.unique(vf[I].indices)
            before = int(is_folded[faces].sum())
            if before == 0:
                continue
            rows = A[I]
            B = np.setdiff1d(rows.indices, I)
            # the same region from the same positions gives the same result: a failure is not repeated
            key = hashlib.blake2b(b"".join(a.tobytes() for a in (I, B, U[I], U[B])), digest_size=16).digest()
            if key in failed:
                continue
            centre = U[I].mean(axis=0)
            norm = np.linalg.norm(centre)
            R = _rotation_to_south(centre / norm) if norm > 1e-12 else np.eye(3)
            hB = stereographic(U[B] @ R.T)
            rhs = -(rows[:, B] @ np.column_stack([hB.real, hB.imag]))
            sol = spla.splu(rows[:, I].tocsc()).solve(rhs)
            trial = U.copy()
            trial[I] = inverse_stereographic(sol[:, 0] + 1j * sol[:, 1]) @ R
            after = folded_faces(trial, F[faces], orientation=orientation).size
            if after >= before and I.size <= UNTANGLE_VERTICES:
                # a convex combination is bijective only inside a convex boundary; around the folds
                # of a far-from-conformal map (Alg. 4.3's) it folds more: untangle the region instead
                trial[I] = _untangle_region(U, F[faces], I, R, orientation) @ R
                after = folded_faces(trial, F[faces], orientation=orientation).size
            log.debug("repair round %d region %d: %d vertices, folds %d -> %d", rnd, c, I.size, before, after)
            if after < before:
                U[I] = trial[I]
                improved = True
            else:
                failed.add(key)
        new_folded = folded_faces(U, F, orientation=orientation)
        log.debug("repair round %d: %d regions, %d free vertices, %d -> %d folds", rnd, ncomp, I_all.size,
                  folded.size, new_folded.size)
        if not improved or new_folded.size >= folded.size:
            rings += 1
            stalled += 1
            if stalled >= STALL_ROUNDS:
                log.info("bijectivity repair: %d rounds without progress; stopping with %d folds", stalled,
                            new_folded.size)
                folded = new_folded
                break
        else:
            stalled = 0
        folded = new_folded
        if folded.size == 0:
            log.info("bijectivity repair: %d folded faces fixed in %d rounds", start, rnd + 1)
            break
    return U, start

"""L-BFGS on the area ratios of a sphere map, kept fold-free by a barrier and its line search.

The refined SEM (:mod:`meshparam.maps.equiareal`) ends here where its candidates stay far from equal
areas (long limbs, blades: the fixed point of (4.10) and the locally damped Gauss-Newton steps cannot
expand a crushed limb). The energy is the variance of the area ratios, the figure the map is judged
by, plus a small barrier:

    E(U) = 1/m sum_t (r_t - mean r)^2 + BARRIER/m sum_t log(s_t / (S_s w_t))^2,
    r_t = a_t / (A w_t),  w_t = |t| / |S|,

with ``a_t`` the chordal image areas (``A`` their sum) and ``s_t = n_t . c_t / (2 |c_t|)`` their signed
counterpart, which vanishes exactly where a face folds (App. B.1: its corners on one great circle).
The barrier grows without bound there and the line search refuses any step that folds a face, so a
fold-free start stays fold-free whatever the step. The vertices move in R^3 and are projected back
onto the sphere; the directions are preconditioned by a graph Laplacian carrying the Gauss-Newton
curvature of each face (global moves: a crushed limb expands as a whole). The iteration stops on
measured progress (:data:`PROGRESS_GAIN` over :data:`PROGRESS_WINDOW` iterations) or at ``tolerance``.
docs/decisions.md D10 has the figures.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..geometry import corner_edges, cross_columns, dot_columns, element_columns
from ..progress import advance

__all__ = ["refine_area_lbfgs", "ratio_energy"]

#: Weight of the log barrier on the signed areas, relative to the variance of the ratios.
BARRIER = 0.01
PROGRESS_WINDOW = 100
PROGRESS_GAIN = 0.01
MEMORY = 8
#: Iterations between refreshed preconditioners (the curvature follows the map).
REFRESH = 10
#: A bound for safety only: the progress stop ends every map seen long before it.
MAX_ITERATIONS = 20_000


def _faces(U, Ft, orientation):
    """Corner columns, ``n = (p1 - p0) x (p2 - p0)``, chordal areas, and the signed-area terms."""
    p = element_columns(U, Ft)
    n = cross_columns(*corner_edges(p))
    c = [p[0][i] + p[1][i] + p[2][i] for i in range(3)]
    m = np.sqrt(dot_columns(c, c))
    q = orientation * dot_columns(n, c)
    return p, n, np.sqrt(dot_columns(n, n)), c, m, q


def _ratio_gradient(a, g_r, r):
    """dE/da from dE/dr for ``r_t = a_t / (A w_t)``, ``A = sum a``."""
    return g_r * r / a - float((g_r * r).sum()) / a.sum()


def corner_incidence(F, n):
    """(n, 3m) sparse matrix summing per-corner values (corner ``i`` of face ``t`` at ``i m + t``) at vertices."""
    m = len(F)
    return sp.csr_matrix((np.ones(3 * m), (np.asarray(F).T.ravel(), np.arange(3 * m))), shape=(n, 3 * m))


def ratio_energy(U, Ft, w, orientation, *, gradient=True, incidence=None):
    """``(E, grad E (n, 3), r)`` of the module docstring; ``(inf, None, None)`` if a face folds.

    ``incidence``: :func:`corner_incidence` of the faces (built when not given)."""
    p, n, norm, c, m, q = _faces(U, Ft, orientation)
    if not np.all(q > 0):
        return np.inf, None, None
    a = 0.5 * norm
    s = 0.5 * q / m
    r = a / (a.sum() * w)
    rs = s / (s.sum() * w)
    ls = np.log(rs)
    k = 1.0 / len(a)  # every face counts the same, as in the SD of the ratios
    d = r - r.mean()
    E = float(k * (d @ d) + BARRIER * k * (ls @ ls))
    if not gradient:
        return E, None, r
    dE_da = 0.5 * _ratio_gradient(a, 2.0 * k * d, r) / norm  # times n x (p_{i+2} - p_{i+1}) below
    dE_ds = 0.5 * _ratio_gradient(s, 2.0 * BARRIER * k * ls / rs, rs)
    coef_q = orientation * dE_ds / m  # d s / d p_i = (orientation dq_i / m - q c / m^3) / 2
    coef_c = dE_ds * q / m**3
    mf = len(a)
    corner = np.empty((3 * mf, 3))
    for i in range(3):
        j, l = (i + 1) % 3, (i + 2) % 3
        e = [p[l][x] - p[j][x] for x in range(3)]  # d|n| / d p_i = (n / |n|) x e
        cross_ne = cross_columns(n, e)
        cross_ec = cross_columns([-v for v in e], c)  # (p_j - p_l) x c
        for x in range(3):
            corner[i * mf:(i + 1) * mf, x] = dE_da * cross_ne[x] + coef_q * (cross_ec[x] + n[x]) - coef_c * c[x]
    if incidence is None:
        incidence = corner_incidence(Ft.T, len(U))
    return E, incidence @ corner, r


def _laplacian(F, n, face_weight):
    """Graph Laplacian whose edge weights sum ``face_weight`` over the edge's two faces (PSD)."""
    i = np.concatenate([F[:, 0], F[:, 1], F[:, 2]])
    j = np.concatenate([F[:, 1], F[:, 2], F[:, 0]])
    W = sp.coo_matrix((np.tile(face_weight, 3), (i, j)), shape=(n, n)).tocsr()
    W = W + W.T
    return (sp.diags(np.asarray(W.sum(axis=1)).ravel()) - W).tocsc()


class _Preconditioner:
    """``(L + delta I)^-1`` for the curvature Laplacian ``L``: CHOLMOD when installed, else SuperLU.

    ``mode``: CHOLMOD's simplicial factor (the faster solves, for a factor refreshed every few solves) or its
    supernodal one (5x faster to factor at 200K vertices, 1.6x slower to solve).
    """

    def __init__(self, mode: str = "simplicial"):
        self._symbolic = None
        self._mode = mode

    def update(self, L):
        A = L + (1e-3 * float(L.diagonal().mean())) * sp.identity(L.shape[0], format="csc")
        try:
            from sksparse.cholmod import analyze

            if self._symbolic is None:
                self._symbolic = analyze(A, mode=self._mode, ordering_method="amd")  # 2-D: AMD suffices
            self.solve = self._symbolic.cholesky(A)
        except ImportError:
            from scipy.sparse.linalg import splu

            self.solve = splu(A).solve

    def __call__(self, G):
        return self.solve(G)


def _tangent(D, U):
    return D - np.einsum("ij,ij->i", D, U)[:, None] * U


def refine_area_lbfgs(U, F, source_areas, *, orientation, tolerance=0.0, history=None,
                      max_iterations=MAX_ITERATIONS, callback=None):
    """The fold-free sphere map ``U`` refined by L-BFGS on ``E`` (module docstring).

    Parameters
    ----------
    U : (n, 3) float array
        Fold-free map on the unit sphere (relative to ``orientation``).
    F : (m, 3) int array
    source_areas : (m,) float array
        ``|t|`` of the source faces.
    orientation : float
        +1 where the source faces point outward, -1 inward.
    tolerance : float
        Stop once the SD of the area ratios is at most this.
    history : list, optional
        Receives ``E`` after every iteration.
    callback : callable, optional
        ``callback(iteration, U, E)`` after every iteration.

    Returns
    -------
    (U, iterations)
        The refined map (fold-free, on the unit sphere) and the iterations taken.
    """
    U = np.array(U, dtype=np.float64)
    F = np.asarray(F)
    Ft = np.ascontiguousarray(F.T)
    w = source_areas / source_areas.sum()
    nv = len(U)
    incidence = corner_incidence(F, nv)
    E, G, r = ratio_energy(U, Ft, w, orientation, incidence=incidence)
    if not np.isfinite(E) or r.std() <= tolerance:
        return U, 0
    G = _tangent(G, U)
    precondition = _Preconditioner()

    def refresh(r):
        # Gauss-Newton curvature of face t: (r_t + BARRIER / r_t) / (m w_t), up to a common factor
        precondition.update(_laplacian(F, nv, (r + BARRIER / r) / w))

    refresh(r)
    S, Y = [], []
    energies = [E]
    edge = float(np.mean(np.linalg.norm(U[F[:, 0]] - U[F[:, 1]], axis=1)))
    it, last = 0, 1.0
    while it < max_iterations:
        q = G.copy()  # two-loop recursion, the preconditioner as the initial inverse Hessian
        alphas = []
        for s, y in zip(reversed(S), reversed(Y)):
            rho = 1.0 / float(np.vdot(y, s))
            a = rho * float(np.vdot(s, q))
            alphas.append((a, rho, s, y))
            q -= a * y
        z = precondition(q)
        if S:
            z *= float(np.vdot(S[-1], Y[-1])) / float(np.vdot(Y[-1], precondition(Y[-1])))
        for a, rho, s, y in reversed(alphas):
            z += (a - rho * float(np.vdot(y, z))) * s
        D = _tangent(-z, U)
        slope = float(np.vdot(G, D))
        if not slope < 0:  # not a descent direction: restart from the preconditioned gradient
            S.clear(), Y.clear()
            D = _tangent(-precondition(G), U)
            slope = float(np.vdot(G, D))
            if not slope < 0:
                break
        # the same stiff faces tend to bound consecutive steps: start from 4x the last one
        step = min(1.0, 4.0 * last) if S else min(1.0, edge / max(float(np.abs(D).max()), 1e-300))
        for _ in range(60):  # Armijo backtracking; a folding step has E = inf
            X = U + step * D
            X /= np.linalg.norm(X, axis=1, keepdims=True)
            E1 = ratio_energy(X, Ft, w, orientation, gradient=False)[0]
            if E1 <= E + 1e-4 * step * slope:
                break
            if np.isfinite(E1):  # the minimiser of the quadratic through E, slope and E1, within [0.1, 0.5]
                step *= min(0.5, max(0.1, -0.5 * step * slope / (E1 - E - step * slope)))
            else:
                step *= 0.25
        else:
            break
        last = step
        E1, G1, r = ratio_energy(X, Ft, w, orientation, incidence=incidence)
        G1 = _tangent(G1, X)
        s, y = X - U, G1 - G
        if float(np.vdot(s, y)) > 1e-16 * float(np.vdot(s, s)):
            S.append(s), Y.append(y)
            if len(S) > MEMORY:
                S.pop(0), Y.pop(0)
        U, E, G = X, E1, G1
        it += 1
        advance()
        energies.append(E)
        if history is not None:
            history.append(E)
        if callback is not None:
            callback(it, U, E)
        if r.std() <= tolerance:
            break
        if it >= PROGRESS_WINDOW and E > (1.0 - PROGRESS_GAIN) * energies[-1 - PROGRESS_WINDOW]:
            break
        if it % REFRESH == 0:
            refresh(r)
    return U, it

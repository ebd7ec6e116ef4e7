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
onto the sphere; the directions are preconditioned by the energy's Gauss-Newton matrix in the tangent
planes, regularised by the image's cotangent Laplacian and refreshed every :data:`REFRESH` iterations
(global moves: a crushed limb expands as a whole; :class:`_GaussNewtonMetric`). The iteration stops on
measured progress (:data:`PROGRESS_GAIN` over :data:`PROGRESS_WINDOW` iterations) or at ``tolerance``.
docs/decisions.md D10 and D20 have the figures.
"""
from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from ..errors import NumericalError
from ..geometry import corner_edges, cross_columns, dot_columns, element_columns
from ..linalg.threads import serial_blas
from ..progress import advance
from ..surface.laplacian import LaplacianPattern, cotangent_corner_weights
from .area_newton import log_area_jacobian
from .gauss_newton import BlockSystem, surface_block_ordering
from .lbfgs import two_loop

__all__ = ["refine_area_lbfgs", "ratio_energy"]

#: Weight of the log barrier on the signed areas, relative to the variance of the ratios.
BARRIER = 0.01
PROGRESS_WINDOW = 100
PROGRESS_GAIN = 0.01
MEMORY = 8
#: Iterations between refreshed metrics (the curvature follows the map).
REFRESH = 40
#: Weight of the cotangent smoothing in the Gauss-Newton metric, relative to its area terms (the
#: area-preserving moves, which the area terms do not see, need some stiffness).
METRIC_REGULARIZATION = 0.1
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
    E, terms = _ratio_terms(U, Ft, w, orientation)
    if terms is None:
        return np.inf, None, None
    if not gradient:
        return E, None, terms["r"]
    if incidence is None:
        incidence = corner_incidence(Ft.T, len(U))
    return E, _ratio_gradient_at(terms, orientation, incidence), terms["r"]


def _ratio_terms(U, Ft, w, orientation):
    """``E`` and the per-face terms its gradient needs (``None`` if a face folds)."""
    p, n, norm, c, m, q = _faces(U, Ft, orientation)
    if not np.all(q > 0):
        return np.inf, None
    a = 0.5 * norm
    s = 0.5 * q / m
    r = a / (a.sum() * w)
    rs = s / (s.sum() * w)
    ls = np.log(rs)
    k = 1.0 / len(a)  # every face counts the same, as in the SD of the ratios
    d = r - r.mean()
    E = float(k * (d @ d) + BARRIER * k * (ls @ ls))
    return E, dict(p=p, n=n, norm=norm, c=c, m=m, q=q, a=a, s=s, r=r, rs=rs, ls=ls, k=k, d=d)


def _ratio_gradient_at(t, orientation, incidence):
    """``grad E`` (n, 3) from :func:`_ratio_terms`."""
    p, n, c, m, q, k = t["p"], t["n"], t["c"], t["m"], t["q"], t["k"]
    dE_da = 0.5 * _ratio_gradient(t["a"], 2.0 * k * t["d"], t["r"]) / t["norm"]  # times n x (p_{i+2} - p_{i+1})
    dE_ds = 0.5 * _ratio_gradient(t["s"], 2.0 * BARRIER * k * t["ls"] / t["rs"], t["rs"])
    coef_q = orientation * dE_ds / m  # d s / d p_i = (orientation dq_i / m - q c / m^3) / 2
    coef_c = dE_ds * q / m**3
    # corner i: dE_da (n x e_i) + coef_q ((p_j - p_l) x c + n) - coef_c c = A x e_i + B, e_i = p_l - p_j
    A = [dE_da * n[x] + coef_q * c[x] for x in range(3)]
    B = [coef_q * n[x] - coef_c * c[x] for x in range(3)]
    mf = len(m)
    corner = np.empty((3 * mf, 3))
    for i in range(3):
        j, l = (i + 1) % 3, (i + 2) % 3
        ae = cross_columns(A, [p[l][x] - p[j][x] for x in range(3)])
        for x in range(3):
            corner[i * mf:(i + 1) * mf, x] = ae[x] + B[x]
    return incidence @ corner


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


class _GaussNewtonMetric:
    """``v -> K^-1 v`` on tangent vectors, ``K`` the Gauss-Newton matrix of ``E`` in the tangent planes,

        K = sum_t 2 (r_t^2 + BARRIER) / m  J_t J_t^T + mu' L (x) I_2,

    ``J_t`` the gradient of ``log a_t`` (:func:`~meshparam.maps.area_newton.log_area_jacobian`), ``L`` the
    image's cotangent Laplacian (clipped to PSD) and ``mu'`` :data:`METRIC_REGULARIZATION` relative to the
    area terms (:class:`~meshparam.maps.gauss_newton.BlockSystem`): the coupled 2 x 2 blocks see which way
    a move changes a face's area, which a scalar Laplacian cannot (docs/decisions.md D20).
    """

    def __init__(self, F: np.ndarray, n: int):
        self.F = np.asarray(F)
        self.FT = np.ascontiguousarray(self.F.T)
        self.pattern = LaplacianPattern(self.F, n)
        self.system = BlockSystem(self.pattern, self.pattern.face_pair_positions(), 2,
                                  ordering=surface_block_ordering(n))

    def update(self, U, r):
        J, a, self.T1, self.T2 = log_area_jacobian(U, self.FT)
        smoothing = self.pattern.assemble_data(np.maximum(cotangent_corner_weights(U, self.F), 0.0))
        blocks, _ = self.system.blocks(J, 2.0 * (r * r + BARRIER) / len(a), smoothing, METRIC_REGULARIZATION)
        self.solve = self.system.factor(blocks, what="area L-BFGS metric")

    def __call__(self, G):
        y = self.solve(np.column_stack([dot_columns(G.T, self.T1.T), dot_columns(G.T, self.T2.T)]))
        return self.T1 * y[:, :1] + self.T2 * y[:, 1:]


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
    with serial_blas():  # the loop's many small BLAS calls; the metric's factorizations go parallel
        return _descend(U, F, source_areas, orientation, tolerance, history, max_iterations, callback)


def _descend(U, F, source_areas, orientation, tolerance, history, max_iterations, callback):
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
    metric = _GaussNewtonMetric(F, nv)
    fallback = _Preconditioner()

    def refresh(U, r, vectors):
        """The metric at ``U`` and its ``K^-1`` of ``vectors``."""
        try:
            metric.update(U, r)
            return metric, [metric(v) for v in vectors]
        except NumericalError:  # not definite in floating point: the scalar Laplacian of the same curvature
            fallback.update(_laplacian(F, nv, (r + BARRIER / r) / w))
            return fallback, [fallback(v) for v in vectors]

    # the two-loop recursion of maps.lbfgs (K^-1 y kept with each pair, recomputed when the metric is refreshed):
    # one metric solve per iteration
    S, Y, KY = [], [], []
    precondition, (Kg,) = refresh(U, r, [G])
    energies = [E]
    edge = float(np.mean(np.linalg.norm(U[F[:, 0]] - U[F[:, 1]], axis=1)))
    it, last = 0, 1.0
    while it < max_iterations:
        gamma = float(np.vdot(S[-1], Y[-1]) / np.vdot(Y[-1], KY[-1])) if S else 1.0
        D = _tangent(-two_loop(G, Kg, S, Y, KY, gamma), U)
        slope = float(np.vdot(G, D))
        if not slope < 0:  # not a descent direction: restart from the preconditioned gradient
            S.clear(), Y.clear(), KY.clear()
            D = _tangent(-Kg, U)
            slope = float(np.vdot(G, D))
            if not slope < 0:
                break
        # the same stiff faces tend to bound consecutive steps: start from 4x the last one
        step = min(1.0, 4.0 * last) if S else min(1.0, edge / max(float(np.abs(D).max()), 1e-300))
        for _ in range(60):  # Armijo backtracking; a folding step has E = inf
            X = U + step * D
            X /= np.linalg.norm(X, axis=1, keepdims=True)
            E1, terms = _ratio_terms(X, Ft, w, orientation)
            if E1 <= E + 1e-4 * step * slope:
                break
            if np.isfinite(E1):  # the minimiser of the quadratic through E, slope and E1, within [0.1, 0.5]
                step *= min(0.5, max(0.1, -0.5 * step * slope / (E1 - E - step * slope)))
            else:
                step *= 0.25
        else:
            break
        last = step
        r = terms["r"]
        G1 = _tangent(_ratio_gradient_at(terms, orientation, incidence), X)
        try:
            Kg1 = precondition(G1)
        except NumericalError:  # a non-finite solve: the metric refreshed here (or the scalar one)
            precondition, (Kg1, Kg, *KY) = refresh(X, r, [G1, G, *Y])
        s, y = X - U, G1 - G
        if float(np.vdot(s, y)) > 1e-16 * float(np.vdot(s, s)):
            S.append(s), Y.append(y), KY.append(Kg1 - Kg)
            if len(S) > MEMORY:
                S.pop(0), Y.pop(0), KY.pop(0)
        U, E, G, Kg = X, E1, G1, Kg1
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
            precondition, (Kg, *KY) = refresh(U, r, [G, *Y])
    return U, it

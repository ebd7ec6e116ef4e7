"""Gauss-Newton refinement of a spherical map towards equal area ratios.

The paper's SEM fixed point (Alg. 4.3) is not a minimiser of the stretch energy on the
sphere: its weights are measured on the sphere but the solve happens in the
stereographic plane, so the conformal factor of the projection biases it and it stalls
(DESIGN.md section 6: SD 0.0375 on lion_100k after 50 or 200 iterations). Here the
residual is measured on the sphere itself,

    r_t(f) = |f(t)| - |t| |f(S)| / |S|      (chordal image area against its fair share),

and each step solves the regularised Gauss-Newton system in the tangent planes,

    (B^T W B + mu L (x) I_2) y = -B^T W r,   W = diag(1 / |t|),

where ``B`` is the Jacobian of the image areas with respect to tangent displacements
``d_i = T_i y_i`` of the vertices and ``L`` the cotangent Laplacian of the image (a small
smoothing term fixing the area-preserving null directions). The step is retracted to
the sphere and accepted only if the normalised stretch energy
``E = |S| E_S(f) / |f(S)|^2`` (1 exactly for an equiareal map, eq. 4.8) decreases and
no face folds (App. B.1), so a fold-free start stays fold-free.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

from ..errors import NumericalError
from ..laplacian import LaplacianPattern, cotangent_corner_weights
from ..solvers import SolverName, resolve_solver

log = logging.getLogger(__name__)


def normalized_stretch_energy(U: np.ndarray, F: np.ndarray, source_areas: np.ndarray) -> float:
    """``|S| * sum_t |f(t)|^2 / |t| / |f(S)|^2`` (eq. 4.8 made scale-free); >= 1, = 1 iff equiareal."""
    N = np.cross(U[F[:, 1]] - U[F[:, 0]], U[F[:, 2]] - U[F[:, 0]])
    a = 0.5 * np.sqrt(np.einsum("ij,ij->i", N, N))
    A = a.sum()
    return float(source_areas.sum() * (a * a / source_areas).sum() / (A * A))


def log_area_energy(U: np.ndarray, F: np.ndarray, source_areas: np.ndarray) -> float:
    """``sum_t |t| log(r_t)^2 / |S|`` with the area ratios ``r_t`` of DESIGN.md section 4; 0 iff equiareal."""
    N = np.cross(U[F[:, 1]] - U[F[:, 0]], U[F[:, 2]] - U[F[:, 0]])
    a = 0.5 * np.sqrt(np.einsum("ij,ij->i", N, N))
    with np.errstate(divide="ignore"):
        lr = np.log((a / a.sum()) / (source_areas / source_areas.sum()))
    return float((source_areas * lr * lr).sum() / source_areas.sum())


def fold_count(U: np.ndarray, F: np.ndarray, orientation: float) -> int:
    """Number of faces with ``orientation * n . c <= 0`` (App. B.1)."""
    N = np.cross(U[F[:, 1]] - U[F[:, 0]], U[F[:, 2]] - U[F[:, 0]])
    C = U[F[:, 0]] + U[F[:, 1]] + U[F[:, 2]]
    return int(np.count_nonzero(orientation * np.einsum("ij,ij->i", N, C) <= 0))


def tangent_frames(U: np.ndarray):
    """Two orthonormal tangent vectors per point of the unit sphere, shapes (n, 3) each."""
    helper = np.where(np.abs(U[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    T1 = np.cross(U, helper)
    T1 /= np.linalg.norm(T1, axis=1, keepdims=True)
    T2 = np.cross(U, T1)
    return T1, T2


class SphereAreaGaussNewton:
    """Fixed-pattern Gauss-Newton solver for :mod:`area_newton` (factor structure reused).

    Parameters
    ----------
    F : (m, 3) int array
    pattern : LaplacianPattern
        Scalar vertex pattern of ``F``; the 2n x 2n system uses its 2 x 2 block version.
    source_areas : (m,) float array
        ``|t|`` of the source faces (any common scale).
    regularization : float
        ``mu``, weight of the smoothing term relative to the area terms.
    """

    def __init__(self, F: np.ndarray, pattern: LaplacianPattern, source_areas: np.ndarray, *,
                 regularization: float = 1e-2, solver: SolverName = "auto"):
        self.F = F
        self.P = pattern
        self.s = source_areas
        self.mu = regularization
        self.clip = 0.5
        n = pattern.n
        self._pairs = pattern.face_pair_positions().reshape(len(F), 9)
        # pattern is symmetric, so its CSC arrays are also the CSR arrays of the BSR matrix
        probe = sp.bsr_matrix((np.arange(pattern.nnz * 4, dtype=float).reshape(-1, 2, 2) + 1.0,
                               pattern.indices, pattern.indptr), shape=(2 * n, 2 * n)).tocsc()
        probe.sort_indices()
        self._perm = (probe.data - 1.0).astype(np.int64)
        self._indices = probe.indices
        self._indptr = probe.indptr
        self.backend = resolve_solver(solver)
        self._symbolic = None
        self._factor = None

    def direction(self, U: np.ndarray) -> np.ndarray:
        """Gauss-Newton displacement (n, 3), tangent to the sphere at each vertex.

        The numeric factorization is redone every call on the fixed symbolic analysis.
        (Reusing an old factorization, as a frozen-Hessian step or as a CG preconditioner,
        was measured: it cost more iterations than it saved.)
        """
        F, s, P = self.F, self.s, self.P
        n = P.n
        p = [U[F[:, k]] for k in range(3)]
        N = np.cross(p[1] - p[0], p[2] - p[0])
        nn = np.sqrt(np.einsum("ij,ij->i", N, N))
        a = 0.5 * nn
        nh = N / nn[:, None]
        grads = [0.5 * np.cross(nh, p[2] - p[1]), 0.5 * np.cross(nh, p[0] - p[2]), 0.5 * np.cross(nh, p[1] - p[0])]
        T1, T2 = tangent_frames(U)
        b = np.empty((len(F), 3, 2))
        for k in range(3):
            b[:, k, 0] = np.einsum("ij,ij->i", grads[k], T1[F[:, k]])
            b[:, k, 1] = np.einsum("ij,ij->i", grads[k], T2[F[:, k]])
        # weighted log-ratio residuals sqrt(|t|) log(r_t): Jacobian rows sqrt(|t|) grad(a_t) / a_t
        # Gauss-Newton on the log area ratios l_t = log(r_t), weights |t|: J_t = grad(a_t) / a_t
        a = np.maximum(a, 1e-300)
        logr = np.log((a / a.sum()) / (s / s.sum()))
        b = b / a[:, None, None]
        w = s / s.sum()
        # 2x2 blocks b_a b_b^T / s for the 9 vertex pairs of every face
        # clipped residual: far from the optimum the linear model of log(a) is poor, so no
        # step aims at more than a factor e^0.5 change of a face area (a trust region)
        rhs2 = b * (w * np.clip(logr, -self.clip, self.clip))[:, None, None]
        rhs = np.empty(2 * n)
        rhs[0::2] = -np.bincount(F.ravel(), weights=rhs2[:, :, 0].ravel(), minlength=n)
        rhs[1::2] = -np.bincount(F.ravel(), weights=rhs2[:, :, 1].ravel(), minlength=n)
        # the BSR view reads the CSC pattern transposed, so each 2x2 block is stored transposed
        blocks = np.einsum("fap,fbq->fabqp", b, b * w[:, None, None]).reshape(len(F), 9, 4)
        data = np.empty((P.nnz, 4))
        idx = self._pairs.ravel()
        for c in range(4):
            data[:, c] = np.bincount(idx, weights=blocks[:, :, c].ravel(), minlength=P.nnz)
        lap = P.assemble_data(np.maximum(cotangent_corner_weights(U, F), 0.0))  # PSD for any image
        scale = self.mu * np.abs(data[P.diag_pos, 0]).mean() / max(np.abs(lap[P.diag_pos]).mean(), 1e-300)
        data[:, 0] += scale * lap
        data[:, 3] += scale * lap
        data[P.diag_pos, 0] += 1e-12 * scale
        data[P.diag_pos, 3] += 1e-12 * scale
        H = sp.csc_matrix((data.ravel()[self._perm], self._indices, self._indptr), shape=(2 * n, 2 * n))
        y = self._solve(H, rhs)
        D = T1 * y[0::2, None] + T2 * y[1::2, None]
        return D - np.einsum("ij,ij->i", D, U)[:, None] * U

    def _solve(self, H, rhs):
        if self.backend == "cholmod":
            from sksparse.cholmod import CholmodError, analyze

            try:
                if self._symbolic is None:
                    self._symbolic = analyze(H, mode="supernodal", ordering_method="amd")
                self._symbolic.cholesky_inplace(H)
            except CholmodError as exc:
                raise NumericalError(f"area Gauss-Newton: system not positive definite ({exc})") from exc
            self._factor = self._symbolic
        else:
            import scipy.sparse.linalg as spla

            self._factor = spla.splu(H.tocsc()).solve
        y = self._factor(rhs)
        if not np.all(np.isfinite(y)):
            raise NumericalError("area Gauss-Newton: non-finite step")
        return y


def _dets(U: np.ndarray, F: np.ndarray) -> np.ndarray:
    """``det(p0, p1, p2)`` per face; equals ``n . c`` of App. B.1 up to the factor 3."""
    return np.einsum("ij,ij->i", U[F[:, 0]], np.cross(U[F[:, 1]], U[F[:, 2]]))


def vertex_face_incidence(F: np.ndarray, n: int) -> sp.csr_matrix:
    """Sparse (n, m) incidence of vertices in faces."""
    m = F.shape[0]
    return sp.csr_matrix((np.ones(3 * m), (F.ravel(), np.repeat(np.arange(m), 3))), shape=(n, m))


def fold_free_step(U: np.ndarray, D: np.ndarray, F: np.ndarray, orientation: float, *, halvings: int = 10,
                   max_rounds: int = 400, incidence: sp.csr_matrix | None = None):
    """Damp the displacement ``D`` locally until ``U + D`` folds no face that ``U`` did not fold.

    The fold test of App. B.1 is ``det(p0, p1, p2) <= 0`` (``n . c = det``), and it does not
    change when each vertex is rescaled onto the sphere, so only the end point matters.
    Vertices of faces that would fold get their displacement halved, ``halvings`` times,
    then set to zero; zeroing spreads until nothing folds (at worst ``D = 0``, which is
    fold-free when ``U`` is). After the first full test only the faces around changed
    vertices are re-tested.

    Returns
    -------
    D : (n, 3) float array
        The damped displacement.
    ok : bool
        Whether it folds nothing new.
    """
    if incidence is None:
        incidence = vertex_face_incidence(F, U.shape[0])
    ok0 = orientation * _dets(U, F) > 0
    D = D.copy()
    X = U + D
    bad = np.flatnonzero(ok0 & ~(orientation * _dets(X, F) > 0))
    for rnd in range(max_rounds):
        if bad.size == 0:
            return D, True
        vb = np.unique(F[bad].ravel())
        if rnd < halvings:
            D[vb] *= 0.5
        else:
            D[vb] = 0.0
        X[vb] = U[vb] + D[vb]
        cand = np.unique(incidence[vb].indices)
        Fc = F[cand]
        dc = np.einsum("ij,ij->i", X[Fc[:, 0]], np.cross(X[Fc[:, 1]], X[Fc[:, 2]]))
        bad = cand[ok0[cand] & ~(orientation * dc > 0)]
    return D, bad.size == 0


def refine_equiareal(U: np.ndarray, F: np.ndarray, source_areas: np.ndarray, pattern: LaplacianPattern, *,
                     orientation: float, max_iterations: int = 8, rel_tolerance: float = 0.02,
                     area_tolerance: float = 0.0, adapt_regularization: bool = False,
                     regularization: float = 1e-2, solver: SolverName = "auto",
                     history: list | None = None, progress=None):
    """Gauss-Newton refinement (module docstring); returns the refined map and the iterations done.

    Each step is first damped locally so that it folds no face (:func:`fold_free_step`),
    then shortened globally until the log-area energy (:func:`log_area_energy`) decreases.
    A fold-free start therefore stays fold-free. Stops after ``max_iterations`` steps, when
    a step gains less than ``rel_tolerance`` of the energy, or when the root-mean-square
    log area ratio ``sqrt(E)`` falls below ``area_tolerance``.
    """
    gn = SphereAreaGaussNewton(F, pattern, source_areas, regularization=regularization, solver=solver)
    E = log_area_energy(U, F, source_areas)
    incidence = vertex_face_incidence(F, U.shape[0])
    folds0 = fold_count(U, F, orientation)
    done = 0
    for _ in range(max_iterations):
        D = gn.direction(U)
        accepted = None
        for lam in (1.0, 0.5, 0.25, 0.125, 0.0625):
            Dl, _ = fold_free_step(U, lam * D, F, orientation, incidence=incidence)
            Un = U + Dl
            Un /= np.linalg.norm(Un, axis=1, keepdims=True)
            En = log_area_energy(Un, F, source_areas)
            if np.isfinite(En) and En < E and fold_count(Un, F, orientation) <= folds0:
                accepted = (Un, En, lam)
                break
        if accepted is None:
            log.debug("area Gauss-Newton: no acceptable step; stopping")
            break
        Un, En, lam_ok = accepted
        # Levenberg-Marquardt-style adaptation of the smoothing weight: full steps that
        # work earn a weaker regularisation (faster local convergence), short ones a stronger
        # trust region on the residual: full steps widen it (extreme compressions, log
        # ratios of -20 on coarse models, then need few steps), short ones narrow it
        widened = lam_ok == 1.0 and gn.clip < 8.0
        if lam_ok == 1.0:
            gn.clip = min(gn.clip * 2.0, 8.0)
        elif lam_ok < 0.5:
            gn.clip = max(gn.clip * 0.5, 0.125)
        if adapt_regularization and lam_ok == 1.0:
            gn.mu = max(gn.mu * 0.25, 1e-5)
        elif adapt_regularization and lam_ok < 0.5:
            gn.mu = min(gn.mu * 4.0, 1.0)
        gain = (E - En) / max(E, 1e-300)
        U, E = Un, En
        done += 1
        if history is not None:
            history.append(normalized_stretch_energy(U, F, source_areas))
        if np.sqrt(E) <= area_tolerance:
            break
        if progress is not None:
            progress(E)
        if gain < rel_tolerance and not widened:  # a step cut by the trust region does not count
            break
    return U, done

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

from ..laplacian import LaplacianPattern, cotangent_corner_weights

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
                 regularization: float = 1e-2):
        self.F = F
        self.P = pattern
        self.s = source_areas
        self.mu = regularization
        n = pattern.n
        self._pairs = pattern.face_pair_positions().reshape(len(F), 9)
        # pattern is symmetric, so its CSC arrays are also the CSR arrays of the BSR matrix
        probe = sp.bsr_matrix((np.arange(pattern.nnz * 4, dtype=float).reshape(-1, 2, 2) + 1.0,
                               pattern.indices, pattern.indptr), shape=(2 * n, 2 * n)).tocsc()
        probe.sort_indices()
        self._perm = (probe.data - 1.0).astype(np.int64)
        self._indices = probe.indices
        self._indptr = probe.indptr
        self._factor = None
        self._eye = np.eye(2)

    def direction(self, U: np.ndarray) -> np.ndarray:
        """Gauss-Newton displacement (n, 3), tangent to the sphere at each vertex."""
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
        rhs2 = b * (w * logr)[:, None, None]
        rhs = np.empty(2 * n)
        rhs[0::2] = -np.bincount(F.ravel(), weights=rhs2[:, :, 0].ravel(), minlength=n)
        rhs[1::2] = -np.bincount(F.ravel(), weights=rhs2[:, :, 1].ravel(), minlength=n)
        y = self._solve(H, rhs)
        return T1 * y[0::2, None] + T2 * y[1::2, None]

    def _solve(self, H, rhs):
        try:
            from sksparse.cholmod import analyze
        except Exception:  # pragma: no cover - SciPy fallback
            import scipy.sparse.linalg as spla
            return spla.spsolve(H, rhs)
        if self._factor is None:
            self._factor = analyze(H, mode="supernodal", ordering_method="amd")
        self._factor.cholesky_inplace(H)
        return self._factor(rhs)


def _dets(U: np.ndarray, F: np.ndarray) -> np.ndarray:
    """``det(p0, p1, p2)`` per face; equals ``n . c`` of App. B.1 up to the factor 3."""
    return np.einsum("ij,ij->i", U[F[:, 0]], np.cross(U[F[:, 1]], U[F[:, 2]]))


def fold_free_step(U: np.ndarray, D: np.ndarray, F: np.ndarray, orientation: float, *, halvings: int = 10,
                   max_rounds: int = 200):
    """Damp the displacement ``D`` locally until ``U + D`` folds no face that ``U`` did not fold.

    The fold test of App. B.1 is ``det(p0, p1, p2) <= 0`` (``n . c = det``), and it does not
    change when each vertex is rescaled onto the sphere, so only the end point matters.
    Vertices of faces that would fold get their displacement halved, ``halvings`` times,
    then set to zero; zeroing spreads until nothing folds (at worst ``D = 0``, which is
    fold-free when ``U`` is).

    Returns
    -------
    D : (n, 3) float array
        The damped displacement.
    ok : bool
        Whether it folds nothing new.
    """
    ok0 = orientation * _dets(U, F) > 0
    D = D.copy()
    for rnd in range(max_rounds):
        bad = ok0 & ~(orientation * _dets(U + D, F) > 0)
        if not bad.any():
            return D, True
        vb = np.unique(F[bad].ravel())
        if rnd < halvings:
            D[vb] *= 0.5
        else:
            D[vb] = 0.0
    return D, False


def refine_equiareal(U: np.ndarray, F: np.ndarray, source_areas: np.ndarray, pattern: LaplacianPattern, *,
                     orientation: float, max_iterations: int = 8, rel_tolerance: float = 0.02,
                     regularization: float = 1e-2, history: list | None = None, progress=None):
    """Gauss-Newton refinement (module docstring); returns the refined map and the iterations done.

    Each step is first damped locally so that it folds no face (:func:`fold_free_step`),
    then shortened globally until the normalised stretch energy decreases. A fold-free
    start therefore stays fold-free.
    """
    gn = SphereAreaGaussNewton(F, pattern, source_areas, regularization=regularization)
    E = log_area_energy(U, F, source_areas)
    folds0 = fold_count(U, F, orientation)
    done = 0
    for _ in range(max_iterations):
        D = gn.direction(U)
        accepted = None
        for lam in (1.0, 0.5, 0.25, 0.125, 0.0625):
            Dl, _ = fold_free_step(U, lam * D, F, orientation)
            Un = U + Dl
            Un /= np.linalg.norm(Un, axis=1, keepdims=True)
            En = log_area_energy(Un, F, source_areas)
            if np.isfinite(En) and En < E and fold_count(Un, F, orientation) <= folds0:
                accepted = (Un, En)
                break
        if accepted is None:
            log.debug("area Gauss-Newton: no acceptable step; stopping")
            break
        Un, En = accepted
        gain = (E - En) / max(E, 1e-300)
        U, E = Un, En
        done += 1
        if history is not None:
            history.append(normalized_stretch_energy(U, F, source_areas))
        if progress is not None:
            progress(E)
        if gain < rel_tolerance:
            break
    return U, done

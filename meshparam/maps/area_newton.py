"""Gauss-Newton refinement of a spherical map towards equal area ratios.

The paper's SEM fixed point (Alg. 4.3) is not a minimiser of the stretch energy on the
sphere: its weights are measured on the sphere but the solve happens in the
stereographic plane, so the conformal factor of the projection biases it and it stalls
(DESIGN.md section 6: SD 0.0375 on lion_100k after 50 or 200 iterations). Here the
residuals are measured on the sphere itself, on the chordal image triangles,

    l_t = log(r_t),   r_t = (|f(t)| / |f(S)|) / (|t| / |S|),   weights |t| / |S|,

with the vertices moving in their tangent planes (2 unknowns each, retracted onto the sphere)
and a small cotangent smoothing term for the area-preserving null directions
(:mod:`meshparam.maps.gauss_newton`). A step is damped locally so that it folds no face
(:func:`fold_free_step`) and kept only if ``sum_t w_t l_t^2`` (:func:`log_area_energy`)
decreases: a fold-free start stays fold-free.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

from ..geometry import corner_edges, cross_columns, dot_columns, element_columns, face_areas
from ..linalg.solvers import SolverName
from ..surface.bijectivity import face_dets, folded_faces
from ..surface.laplacian import LaplacianPattern, cotangent_corner_weights
from .gauss_newton import (
    CLIP_START,
    BlockSystem,
    damp_until_valid,
    descend,
    element_gradient,
    surface_block_ordering,
    vertex_element_incidence,
)

log = logging.getLogger(__name__)


def normalized_stretch_energy(U: np.ndarray, F: np.ndarray, source_areas: np.ndarray) -> float:
    """``|S| * sum_t |f(t)|^2 / |t| / |f(S)|^2`` (eq. 4.8 made scale-free); >= 1, = 1 iff equiareal."""
    a = face_areas(U, F)
    A = a.sum()
    return float(source_areas.sum() * (a * a / source_areas).sum() / (A * A))


def log_area_energy(U: np.ndarray, F: np.ndarray, source_areas: np.ndarray) -> float:
    """``sum_t |t| log(r_t)^2 / |S|`` with the area ratios ``r_t`` of DESIGN.md section 4; 0 iff equiareal."""
    a = face_areas(U, F)
    with np.errstate(divide="ignore"):
        lr = np.log((a / a.sum()) / (source_areas / source_areas.sum()))
    return float((source_areas * lr * lr).sum() / source_areas.sum())


def tangent_frames(U: np.ndarray):
    """Two orthonormal tangent vectors per point of the unit sphere, shapes (n, 3) each."""
    helper = np.where(np.abs(U[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    T1 = np.cross(U, helper)
    T1 /= np.linalg.norm(T1, axis=1, keepdims=True)
    T2 = np.cross(U, T1)
    return T1, T2


def log_area_jacobian(U: np.ndarray, FT: np.ndarray):
    """``J_t = grad(a_t) / a_t`` of the chordal face areas in the tangent frames of the corners.

    ``FT`` is the (3, m) transposed face array. Returns ``J`` (m, 3, 2), the areas ``a`` (m,) and the
    frames ``T1, T2`` (:func:`tangent_frames`, (n, 3) each), with ``grad_k(a_t) = (n_t x (p_{k+2} - p_{k+1})) / 2``.
    """
    # per-face columns (geometry.element_columns): 4x faster than np.cross on (m, 3) rows
    p = element_columns(U, FT)
    e1, e2 = corner_edges(p)
    N = cross_columns(e1, e2)
    a = np.maximum(0.5 * np.sqrt(dot_columns(N, N)), 1e-300)
    nh = [c / (2.0 * a) for c in N]
    T1, T2 = tangent_frames(U)
    t1, t2 = element_columns(T1, FT), element_columns(T2, FT)
    J = np.empty((FT.shape[1], 3, 2))
    for k in range(3):
        q, r = p[(k + 1) % 3], p[(k + 2) % 3]
        g = cross_columns(nh, [r[i] - q[i] for i in range(3)])
        J[:, k, 0] = dot_columns(g, t1[k])
        J[:, k, 1] = dot_columns(g, t2[k])
    J *= (0.5 / a)[:, None, None]
    return J, a, T1, T2


class SphereAreaGaussNewton:
    """The Gauss-Newton model of :mod:`area_newton` on a fixed pattern (2 x 2 blocks per vertex pair).

    Parameters
    ----------
    F : (m, 3) int array
    pattern : LaplacianPattern
        Scalar vertex pattern of ``F``.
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
        self.clip = CLIP_START
        self.system = BlockSystem(pattern, pattern.face_pair_positions(), 2, solver=solver,
                                  ordering=surface_block_ordering(pattern.n))
        self._FT = np.ascontiguousarray(np.asarray(F).T)

    def direction(self, U: np.ndarray) -> np.ndarray:
        """Gauss-Newton displacement (n, 3), tangent to the sphere at each vertex.

        The numeric factorization is redone every call on the fixed symbolic analysis.
        (Reusing an old factorization, as a frozen-Hessian step or as a CG preconditioner,
        was measured: it cost more iterations than it saved.)
        """
        F, s = self.F, self.s
        J, a, T1, T2 = log_area_jacobian(U, self._FT)
        logr = np.log((a / a.sum()) / (s / s.sum()))
        w = s / s.sum()
        rhs = -element_gradient(F, J, w * np.clip(logr, -self.clip, self.clip), self.P.n)
        smoothing = self.P.assemble_data(np.maximum(cotangent_corner_weights(U, F), 0.0))  # PSD for any image
        blocks, _ = self.system.blocks(J, w, smoothing, self.mu)
        y = self.system.solve(blocks, rhs, what="area Gauss-Newton")
        D = T1 * y[:, :1] + T2 * y[:, 1:]
        return D - np.einsum("ij,ij->i", D, U)[:, None] * U


def fold_free_step(U: np.ndarray, D: np.ndarray, F: np.ndarray, orientation: float, *,
                   incidence: sp.csr_matrix | None = None):
    """Damp the displacement ``D`` locally until ``U + D`` folds no face that ``U`` did not fold.

    The fold test of App. B.1 is ``det(p0, p1, p2) <= 0`` (``n . c = det``), and it does not
    change when each vertex is rescaled onto the sphere, so only the end point matters; see
    :func:`meshparam.maps.gauss_newton.damp_until_valid` for the damping.

    Returns
    -------
    D : (n, 3) float array
        The damped displacement.
    ok : bool
        Whether it folds nothing new.
    """
    if incidence is None:
        incidence = vertex_element_incidence(F, U.shape[0])
    D, _, ok = damp_until_valid(U, D, [(F, lambda X, E: orientation * face_dets(X, E), incidence)])
    return D, ok


def refine_equiareal(U: np.ndarray, F: np.ndarray, source_areas: np.ndarray, pattern: LaplacianPattern, *,
                     orientation: float, max_iterations: int = 8, rel_tolerance: float = 0.02,
                     area_tolerance: float = 0.0, regularization: float = 1e-2, solver: SolverName = "auto",
                     history: list | None = None, stats: dict | None = None):
    """Gauss-Newton refinement (module docstring); returns the refined map and the steps taken.

    Each step is first damped locally so that it folds no face (:func:`fold_free_step`),
    then shortened until the log-area energy (:func:`log_area_energy`) decreases
    (:func:`meshparam.maps.gauss_newton.descend`). Stops after ``max_iterations`` steps, when a
    step gains less than ``rel_tolerance`` of the energy, or when the root-mean-square log area
    ratio falls below ``area_tolerance``. ``history`` receives the normalised stretch energy
    after each step; ``stats`` (a dict), the numeric factorizations done (``"factorizations"``) and
    the seconds spent in them and the symbolic analysis (``"factor_seconds"``), added to its entries.
    """
    model = SphereAreaGaussNewton(F, pattern, source_areas, regularization=regularization, solver=solver)
    incidence = vertex_element_incidence(F, U.shape[0])
    folds0 = folded_faces(U, F, orientation=orientation).size

    def trial(U, D):
        Dl, _ = fold_free_step(U, D, F, orientation, incidence=incidence)
        X = U + Dl
        X /= np.linalg.norm(X, axis=1, keepdims=True)
        if folded_faces(X, F, orientation=orientation).size > folds0:
            return None
        return X, log_area_energy(X, F, source_areas)

    def on_step(U, E):
        if history is not None:
            history.append(normalized_stretch_energy(U, F, source_areas))

    U, _, steps = descend(U, log_area_energy(U, F, source_areas), model, trial, max_iterations=max_iterations,
                          rel_tolerance=rel_tolerance, rms_tolerance=area_tolerance, on_step=on_step,
                          what="area Gauss-Newton")
    if stats is not None:
        stats["factorizations"] = stats.get("factorizations", 0) + model.system.factorizations
        stats["factor_seconds"] = stats.get("factor_seconds", 0.0) + model.system.factor_seconds
    return U, steps

"""Gauss-Newton refinement of a ball map towards equal volume ratios, boundary gliding on the sphere.

The iteration (4.20) of Alg. 4.4 keeps the boundary fixed at the equiareal sphere map, but an
equiareal boundary is not the boundary of a volume-preserving map (a linear map of an ellipsoid
onto the ball preserves volume and distorts boundary areas). Here every vertex moves: interior
vertices freely, boundary vertices in the tangent plane of the sphere (retracted onto it), and each
step solves the regularised Gauss-Newton system of the residuals

    r_tau = log(rho_tau),  rho_tau = (|f(tau)| / |f(M)|) / (|tau| / |M|),   weights |tau| / |M|,

continued linearly below ``rho = RHO0`` so that flat and inverted tets have a finite residual
(untangling). A step is damped locally so that no tet whose image is positively oriented inverts
(:func:`inversion_free_step`) and shortened until the energy ``sum w r^2`` decreases; an
inversion-free start therefore stays inversion-free.
"""
from __future__ import annotations

import logging

import numpy as np

from ..linalg.solvers import SolverName
from ..solid.laplacian import TetLaplacianPattern, tet_cotangent_edge_weights, tet_volumes
from ..surface.bijectivity import face_dets
from .area_newton import tangent_frames
from .gauss_newton import CLIP_START, BlockSystem, damp_until_valid, descend, element_gradient, vertex_element_incidence

log = logging.getLogger(__name__)

#: Below this volume ratio the log residual is continued linearly (C^1), see the module docstring.
RHO0 = 0.1


def _residuals(vol_img: np.ndarray, vol_src: np.ndarray):
    """Residuals r, derivative factors dr/dvol, and ratios rho per tet."""
    rho = (vol_img / np.abs(vol_img).sum()) / (vol_src / vol_src.sum())
    scale = vol_src.sum() / np.abs(vol_img).sum() / vol_src  # d rho / d vol_img (global sum frozen)
    good = rho > RHO0
    r = np.where(good, np.log(np.where(good, rho, 1.0)), np.log(RHO0) + (rho - RHO0) / RHO0)
    dr = np.where(good, 1.0 / np.where(good, rho, 1.0), 1.0 / RHO0) * scale
    return r, dr, rho


def volume_energy(U: np.ndarray, T: np.ndarray, vol_src: np.ndarray) -> float:
    """``sum_tau w_tau r_tau^2`` with the residuals of the module docstring; 0 iff volume-preserving."""
    r, _, _ = _residuals(tet_volumes(U, T), vol_src)
    return float((vol_src * r * r).sum() / vol_src.sum())


def inversion_free_step(U, D, T, boundary, *, incidence, faces, face_incidence):
    """Damp ``D`` locally until ``retract(U + D)`` inverts no tet and folds no boundary face.

    Boundary vertices are retracted onto the unit sphere. A tet counts if its image was
    positively oriented before; a boundary face ``faces`` (outward) if it was unfolded on the
    sphere before (App. B.1). See :func:`meshparam.maps.gauss_newton.damp_until_valid`.
    Returns the damped displacement and the new positions.
    """

    def retract(X, idx):
        b = idx[boundary[idx]]
        X[b] /= np.linalg.norm(X[b], axis=1, keepdims=True)

    D, X, _ = damp_until_valid(U, D, [(T, tet_volumes, incidence), (faces, face_dets, face_incidence)],
                               retract=retract)
    return D, X


class BallVolumeGaussNewton:
    """The Gauss-Newton model of :mod:`volume_newton` on a fixed pattern (3 x 3 blocks per vertex pair)."""

    def __init__(self, T: np.ndarray, pattern: TetLaplacianPattern, vol_src: np.ndarray, boundary: np.ndarray,
                 *, regularization: float = 1e-2, solver: SolverName = "auto"):
        self.T = T
        self.P = pattern
        self.vs = vol_src
        self.boundary = boundary
        self.mu = regularization
        self.clip = CLIP_START
        self.system = BlockSystem(pattern, pattern.tet_pair_positions(T), 3, solver=solver, ordering="metis")

    def direction(self, U: np.ndarray) -> np.ndarray:
        """Gauss-Newton displacement (n, 3); boundary vertices move in their tangent planes.

        Unknowns are the ambient coordinates inside and (t1, t2, normal) coordinates on the
        boundary, where the normal one is fixed (identity row and column).
        """
        T, P, n = self.T, self.P, self.P.n
        p = [U[T[:, a]] for a in range(4)]
        d1, d2, d3 = p[1] - p[0], p[2] - p[0], p[3] - p[0]
        N1, N2, N3 = np.cross(d3, d2), np.cross(d1, d3), np.cross(d2, d1)
        N0 = -(N1 + N2 + N3)
        vol = -np.einsum("ij,ij->i", d1, N1) / 6.0
        grads = np.stack([-N0, -N1, -N2, -N3], axis=1) / 6.0  # d vol / d p_a, (k, 4, 3)
        r, dr, _ = _residuals(vol, self.vs)
        w = self.vs / self.vs.sum()
        J = grads * dr[:, None, None]  # (k, 4, 3)
        g = element_gradient(T, J, w * np.clip(r, -self.clip, self.clip), n)
        smoothing = P.assemble_data(np.maximum(tet_cotangent_edge_weights(U, T), 0.0))
        blocks, scale = self.system.blocks(J, w, smoothing, self.mu)
        # local frames: identity inside, (t1, t2, normal) on the boundary; blocks -> Q_i^T B Q_j
        Q = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        bidx = np.flatnonzero(self.boundary)
        T1, T2 = tangent_frames(U[bidx])
        Q[bidx] = np.stack([T1, T2, U[bidx]], axis=2)
        # only the blocks in a boundary vertex's row or column change (Q is the identity inside)
        Bl = blocks
        touch = np.flatnonzero(self.boundary[P.row] | self.boundary[P.col])
        Bl[touch] = np.matmul(np.matmul(Q[P.row[touch]].transpose(0, 2, 1), blocks[touch]), Q[P.col[touch]])
        gl = g.copy()
        gl[bidx] = np.einsum("kpi,kp->ki", Q[bidx], g[bidx])
        # the radial coordinate of boundary vertices is fixed: identity row and column
        rad = np.zeros((n, 3), dtype=bool)
        rad[bidx, 2] = True
        Bl[rad[P.row][:, :, None] | rad[P.col][:, None, :]] = 0.0
        Bl[P.diag_pos[bidx], 2, 2] = 1.0
        gl[rad] = 0.0
        y = self.system.solve(Bl, -gl, what="ball Gauss-Newton")
        y[rad] = 0.0
        y[bidx] = np.einsum("kpi,ki->kp", Q[bidx], y[bidx])
        return y


def refine_volume(U: np.ndarray, T: np.ndarray, vol_src: np.ndarray, pattern: TetLaplacianPattern,
                  boundary: np.ndarray, *, boundary_faces: np.ndarray, max_iterations: int = 10,
                  rel_tolerance: float = 0.01, volume_tolerance: float = 0.0, regularization: float = 1e-2,
                  solver: SolverName = "auto", history: list | None = None):
    """Gauss-Newton refinement of the module docstring; returns (U, steps).

    ``boundary_faces`` are the outward boundary triangles (kept unfolded on the sphere). While
    inverted tets remain, the stopping rules do not stop the untangling (up to ``max_iterations``).
    """
    model = BallVolumeGaussNewton(T, pattern, vol_src, boundary, regularization=regularization, solver=solver)
    incidence = vertex_element_incidence(T, pattern.n)
    face_incidence = vertex_element_incidence(boundary_faces, pattern.n)

    def trial(U, D):
        _, X = inversion_free_step(U, D, T, boundary, incidence=incidence, faces=boundary_faces,
                                   face_incidence=face_incidence)
        return X, volume_energy(X, T, vol_src)

    def on_step(U, E):
        if history is not None:
            history.append(E)

    U, _, steps = descend(U, volume_energy(U, T, vol_src), model, trial, max_iterations=max_iterations,
                          rel_tolerance=rel_tolerance, rms_tolerance=volume_tolerance,
                          keep_going=lambda X: bool((tet_volumes(X, T) <= 0).any()), on_step=on_step,
                          what="ball Gauss-Newton")
    return U, steps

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
import scipy.sparse as sp

from ..errors import NumericalError
from ..solvers import SolverName, resolve_solver
from ..tetlaplacian import TET_EDGES, TetLaplacianPattern, tet_cotangent_edge_weights, tet_volumes
from .area_newton import tangent_frames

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


def _face_dets(X, F):
    return np.einsum("ij,ij->i", X[F[:, 0]], np.cross(X[F[:, 1]], X[F[:, 2]]))


def inversion_free_step(U, D, T, boundary, *, incidence, faces=None, face_incidence=None, halvings: int = 10,
                        max_rounds: int = 400):
    """Damp ``D`` locally until ``retract(U + D)`` inverts no tet and folds no boundary face.

    Boundary vertices are retracted onto the unit sphere. A tet counts if its image was
    positively oriented before; a boundary face ``faces`` (outward) if it was unfolded on the
    sphere before (App. B.1: ``det(p0, p1, p2) > 0``). Vertices of offending elements get their
    displacement halved ``halvings`` times, then zeroed; zeroing spreads until nothing breaks
    (at worst ``D = 0``). Returns the damped displacement and the new positions.
    """
    ok0 = tet_volumes(U, T) > 0
    okf = _face_dets(U, faces) > 0 if faces is not None else None
    D = D.copy()

    def place(idx):
        X[idx] = U[idx] + D[idx]
        b = idx[boundary[idx]]
        X[b] /= np.linalg.norm(X[b], axis=1, keepdims=True)

    def offenders(cand_t, cand_f):
        vt = T[cand_t[ok0[cand_t] & ~(tet_volumes(X, T[cand_t]) > 0)]].ravel()
        if faces is None or cand_f.size == 0:
            return np.unique(vt)
        vf = faces[cand_f[okf[cand_f] & ~(_face_dets(X, faces[cand_f]) > 0)]].ravel()
        return np.unique(np.concatenate([vt, vf]))

    X = np.empty_like(U)
    place(np.arange(U.shape[0]))
    vb = offenders(np.arange(len(T)), np.arange(len(faces)) if faces is not None else np.zeros(0, int))
    for rnd in range(max_rounds):
        if vb.size == 0:
            break
        if rnd < halvings:
            D[vb] *= 0.5
        else:
            D[vb] = 0.0
        place(vb)
        cand_t = np.unique(incidence[vb].indices)
        cand_f = np.unique(face_incidence[vb].indices) if faces is not None else np.zeros(0, int)
        vb = offenders(cand_t, cand_f)
    return D, X


class BallVolumeGaussNewton:
    """Fixed-pattern Gauss-Newton system (3 x 3 blocks per vertex pair) for the ball refinement."""

    def __init__(self, T: np.ndarray, pattern: TetLaplacianPattern, vol_src: np.ndarray, boundary: np.ndarray,
                 *, regularization: float = 1e-2, solver: SolverName = "auto"):
        self.T = T
        self.P = pattern
        self.vs = vol_src
        self.boundary = boundary
        self.mu = regularization
        self.clip = 0.5
        self.backend = resolve_solver(solver)
        self._symbolic = None
        n = pattern.n
        k = len(T)
        pos = np.empty((k, 4, 4), dtype=np.int64)
        for a in range(4):
            pos[:, a, a] = pattern.diag_pos[T[:, a]]
        for e, (a, b) in enumerate(TET_EDGES):
            ue = pattern.edge_of[:, e]
            lo_first = T[:, a] < T[:, b]
            pos[:, a, b] = np.where(lo_first, pattern.edge_pos[ue, 0], pattern.edge_pos[ue, 1])
            pos[:, b, a] = np.where(lo_first, pattern.edge_pos[ue, 1], pattern.edge_pos[ue, 0])
        self._pairs = pos.reshape(k, 16)
        probe = sp.bsr_matrix((np.arange(pattern.nnz * 9, dtype=float).reshape(-1, 3, 3) + 1.0,
                               pattern.indices, pattern.indptr), shape=(3 * n, 3 * n)).tocsc()
        probe.sort_indices()
        self._perm = (probe.data - 1.0).astype(np.int64)
        self._indices, self._indptr = probe.indices, probe.indptr

    def direction(self, U: np.ndarray) -> np.ndarray:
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
        rc = np.clip(r, -self.clip, self.clip)
        g = np.zeros((n, 3))
        for a in range(4):
            g += np.stack([np.bincount(T[:, a], weights=J[:, a, c] * w * rc, minlength=n) for c in range(3)], 1)
        # ambient 3x3 blocks J_a J_b^T w, stored transposed for the BSR view of the CSC pattern
        blocks = np.einsum("kap,kbq->kabqp", J, J * w[:, None, None]).reshape(len(T), 16, 9)
        data = np.empty((P.nnz, 9))
        idx = self._pairs.ravel()
        for c in range(9):
            data[:, c] = np.bincount(idx, weights=blocks[:, :, c].ravel(), minlength=P.nnz)
        lap = P.assemble_data(np.maximum(tet_cotangent_edge_weights(U, T), 0.0))
        scale = self.mu * np.abs(data[P.diag_pos][:, [0, 4, 8]]).mean() / max(np.abs(lap[P.diag_pos]).mean(), 1e-300)
        for c in (0, 4, 8):
            data[:, c] += scale * lap
        # local frames: identity inside, (t1, t2, normal) on the boundary; blocks -> Q_i^T B Q_j
        Q = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        bidx = np.flatnonzero(self.boundary)
        T1, T2 = tangent_frames(U[bidx])
        Q[bidx] = np.stack([T1, T2, U[bidx]], axis=2)
        Bm = data.reshape(-1, 3, 3).transpose(0, 2, 1)  # untransposed ambient block (row P.row, col P.col)
        Bl = np.einsum("kpi,kpq,kqj->kij", Q[P.row], Bm, Q[P.col])
        gl = np.einsum("kpi,kp->ki", Q, g)
        # the radial coordinate of boundary vertices is fixed: identity row and column
        rad = np.zeros((n, 3), dtype=bool)
        rad[bidx, 2] = True
        Bl[rad[P.row][:, :, None] | rad[P.col][:, None, :]] = 0.0
        dpos = P.diag_pos[bidx]
        Bl[dpos, 2, 2] = 1.0
        gl[rad] = 0.0
        for c in range(3):
            Bl[P.diag_pos, c, c] += 1e-12 * scale
        H = sp.csc_matrix((Bl.transpose(0, 2, 1).reshape(-1)[self._perm], self._indices, self._indptr),
                          shape=(3 * n, 3 * n))
        y = self._solve(H, -gl.reshape(-1)).reshape(n, 3)
        y[rad] = 0.0
        return np.einsum("kpi,ki->kp", Q, y)

    def _solve(self, H, rhs):
        if self.backend == "cholmod":
            from sksparse.cholmod import CholmodError, analyze

            try:
                if self._symbolic is None:
                    self._symbolic = analyze(H, mode="supernodal", ordering_method="amd")
                self._symbolic.cholesky_inplace(H)
            except CholmodError as exc:
                raise NumericalError(f"ball Gauss-Newton: system not positive definite ({exc})") from exc
            y = self._symbolic(rhs)
        else:
            import scipy.sparse.linalg as spla

            y = spla.splu(H.tocsc()).solve(rhs)
        if not np.all(np.isfinite(y)):
            raise NumericalError("ball Gauss-Newton: non-finite step")
        return y


def refine_volume(U: np.ndarray, T: np.ndarray, vol_src: np.ndarray, pattern: TetLaplacianPattern,
                  boundary: np.ndarray, *, max_iterations: int = 10, rel_tolerance: float = 0.01,
                  volume_tolerance: float = 0.0, regularization: float = 1e-2, solver: SolverName = "auto",
                  history: list | None = None):
    """Gauss-Newton refinement of the module docstring; returns (U, iterations)."""
    gn = BallVolumeGaussNewton(T, pattern, vol_src, boundary, regularization=regularization, solver=solver)
    incidence = sp.csr_matrix((np.ones(4 * len(T)), (T.ravel(), np.repeat(np.arange(len(T)), 4))),
                              shape=(pattern.n, len(T)))
    from ..tetvalidation import boundary_faces

    faces = boundary_faces(T)
    face_incidence = sp.csr_matrix((np.ones(faces.size), (faces.ravel(), np.repeat(np.arange(len(faces)), 3))),
                                   shape=(pattern.n, len(faces)))
    E = volume_energy(U, T, vol_src)
    done = 0
    for _ in range(max_iterations):
        D = gn.direction(U)
        accepted = None
        for lam in (1.0, 0.5, 0.25, 0.125, 0.0625):
            _, X = inversion_free_step(U, lam * D, T, boundary, incidence=incidence, faces=faces,
                                       face_incidence=face_incidence)
            En = volume_energy(X, T, vol_src)
            if np.isfinite(En) and En < E:
                accepted = (X, En, lam)
                break
        if accepted is None:
            log.debug("ball Gauss-Newton: no acceptable step; stopping")
            break
        X, En, lam = accepted
        widened = lam == 1.0 and gn.clip < 8.0
        if lam == 1.0:
            gn.clip = min(gn.clip * 2.0, 8.0)
        elif lam < 0.5:
            gn.clip = max(gn.clip * 0.5, 0.125)
        gain = (E - En) / max(E, 1e-300)
        U, E = X, En
        done += 1
        if history is not None:
            history.append(E)
        if np.sqrt(E) <= volume_tolerance or (gain < rel_tolerance and not widened):
            if not (tet_volumes(U, T) <= 0).any():
                break
            # inverted tets remain: keep untangling (up to max_iterations) instead of stopping
    return U, done

"""Shared machinery of the two Gauss-Newton refinements (sphere areas, ball volumes).

Both minimise ``sum_e w_e r_e^2`` over per-element log-ratio residuals ``r_e`` with Jacobian rows
``J_e`` (one ``b``-vector per element corner), regularised by a cotangent smoothing term:

    (sum_e w_e J_e J_e^T + mu' L (x) I_b) y = -sum_e w_e r_e J_e .

:class:`BlockSystem` assembles that matrix on the fixed vertex pattern expanded to ``b x b`` blocks
and factors it on one symbolic analysis; :func:`descend` runs the line search, the trust region on
the residual and the stopping rules that both refinements share.
"""
from __future__ import annotations

import logging
import time

import numpy as np
import scipy.sparse as sp

from ..errors import NumericalError
from ..linalg.solvers import SolverName, resolve_solver
from ..linalg.threads import parallel_blas
from ..progress import advance

log = logging.getLogger(__name__)

#: Step lengths tried, longest first.
STEP_LENGTHS = (1.0, 0.5, 0.25, 0.125, 0.0625)
#: Bounds of the trust region on the residual (no step aims at more than a factor e^clip).
CLIP_START, CLIP_MIN, CLIP_MAX = 0.5, 0.125, 8.0
#: Surface block systems (2 x 2) of more vertices than this are ordered by METIS instead of AMD (less fill and
#: time from here on; docs/decisions.md D26).
METIS_SURFACE_VERTICES = 150_000
#: Values of the per-element outer products that :meth:`BlockSystem.blocks` holds at once (32 MiB; D26).
BLOCK_CHUNK = 1 << 22


def surface_block_ordering(n: int) -> str:
    """The fill-reducing ordering of a surface's 2 x 2 block system on ``n`` vertices
    (:data:`METIS_SURFACE_VERTICES`)."""
    return "metis" if n > METIS_SURFACE_VERTICES else "amd"


def vertex_element_incidence(E: np.ndarray, n: int) -> sp.csr_matrix:
    """Sparse (n, m) incidence of vertices in the elements ``E`` (m, c): faces or tets."""
    m, c = E.shape
    return sp.csr_matrix((np.ones(m * c), (E.ravel(), np.repeat(np.arange(m), c))), shape=(n, m))


def element_gradient(E: np.ndarray, J: np.ndarray, coeff: np.ndarray, n: int) -> np.ndarray:
    """``sum_e coeff_e J_e`` gathered at the vertices, shape (n, b); ``J`` is (m, c, b)."""
    return np.stack([np.bincount(E.ravel(), weights=(J[:, :, q] * coeff[:, None]).ravel(), minlength=n)
                     for q in range(J.shape[2])], axis=1)


def damp_until_valid(U: np.ndarray, D: np.ndarray, checks, *, retract=None, halvings: int = 10,
                     max_rounds: int = 400):
    """Damp the displacement ``D`` locally until no element that was valid at ``U`` turns invalid.

    Parameters
    ----------
    U, D : (n, 3) float arrays
        Positions and displacement.
    checks : list of (E, measure, incidence)
        Elements ``E`` (m, c), a signed measure ``measure(X, E) -> (m,)`` that is positive for a
        valid element (orientation of a face on the sphere, volume of a tet), and the vertex-element
        incidence (:func:`vertex_element_incidence`).
    retract : callable, optional
        ``retract(X, idx)`` moves the rows ``idx`` of the new positions back onto the constraint
        (boundary vertices onto the sphere) in place.
    halvings, max_rounds : int
        Vertices of elements that would turn invalid get their displacement halved ``halvings``
        times, then set to zero; zeroing spreads until nothing breaks (at worst ``D = 0``, which
        is valid where ``U`` is). After the first full test only elements around changed
        vertices are tested again.

    Returns
    -------
    D : (n, 3) float array
        The damped displacement.
    X : (n, 3) float array
        The new positions (retracted).
    ok : bool
        Whether nothing turns invalid.
    """
    D = D.copy()
    X = U + D
    if retract is not None:
        retract(X, np.arange(len(X)))
    ok0 = [measure(U, E) > 0 for E, measure, _ in checks]

    def offenders(candidates):
        found = []
        for (E, measure, _), ok, cand in zip(checks, ok0, candidates):
            if cand.size:
                found.append(E[cand[ok[cand] & ~(measure(X, E[cand]) > 0)]].ravel())
        return np.unique(np.concatenate(found)) if found else np.zeros(0, dtype=np.int64)

    bad = offenders([np.arange(len(E)) for E, _, _ in checks])
    for rnd in range(max_rounds):
        if bad.size == 0:
            return D, X, True
        if rnd < halvings:
            D[bad] *= 0.5
        else:
            D[bad] = 0.0
        X[bad] = U[bad] + D[bad]
        if retract is not None:
            retract(X, bad)
        bad = offenders([np.unique(inc[bad].indices) for _, _, inc in checks])
    return D, X, bad.size == 0


class BlockSystem:
    """Gauss-Newton matrices on a scalar vertex pattern expanded to ``b x b`` blocks.

    Parameters
    ----------
    pattern : LaplacianPattern or TetLaplacianPattern
        The scalar vertex pattern (symmetric, CSC).
    pairs : (m, c, c) int array
        Data position of the entry ``(E[e, a], E[e, b])`` for every element corner pair
        (``pattern.face_pair_positions()`` / ``pattern.tet_pair_positions()``).
    block : int
        ``b``: unknowns per vertex (2 tangent coordinates on the sphere, 3 in the ball).
    solver : {"auto", "cholmod", "scipy"}
    ordering : {"amd", "metis"}
        Fill-reducing ordering of the Cholesky factorization (:func:`meshparam.linalg.solvers.cholmod_analyze`).
    """

    def __init__(self, pattern, pairs: np.ndarray, block: int, *, solver: SolverName = "auto",
                 ordering: str = "amd"):
        self.P = pattern
        self.b = block
        self.ordering = ordering
        m = pairs.shape[0]
        index = np.int32 if pattern.nnz * block * block < 2**31 else np.int64
        # element-corner-pair -> pattern position; blocks() adds each chunk of elements' b * b components
        # into the pattern in element order (the sums of a 0/1 product, without its matrix)
        self._pairs = np.ascontiguousarray(pairs.reshape(m, -1), dtype=index)
        n, b = pattern.n, block
        # the pattern is symmetric, so its CSC arrays are also the CSR arrays of a BSR matrix; the
        # probe gives, once, where each BSR value lands in CSC order
        probe = sp.bsr_matrix((np.arange(pattern.nnz * b * b, dtype=float).reshape(-1, b, b) + 1.0,
                               pattern.indices, pattern.indptr), shape=(b * n, b * n)).tocsc()
        probe.sort_indices()
        # the BSR view reads the CSC pattern transposed, so each block goes in transposed: that transpose
        # is composed into the gather, one index array over the blocks' flat values
        k, r = np.divmod((probe.data - 1.0).astype(np.int64), b * b)
        self._perm = (k * (b * b) + (r % b) * b + r // b).astype(index)
        self._indices, self._indptr = probe.indices, probe.indptr
        self.backend = resolve_solver(solver)
        self._symbolic = None
        #: numeric factorizations done and the seconds spent in them and in the symbolic analysis
        self.factorizations = 0
        self.factor_seconds = 0.0

    def blocks(self, J: np.ndarray, w: np.ndarray, smoothing: np.ndarray, mu: float):
        """Ambient blocks ``sum_e w_e J_e J_e^T + mu' L (x) I_b``, shape (nnz, b, b) (row, col).

        ``smoothing`` is the data of a PSD scalar Laplacian on the pattern; ``mu'`` is ``mu``
        times the mean Gauss-Newton diagonal over the mean Laplacian diagonal, so that ``mu`` is
        unit-free. Returns the blocks and ``mu'``.
        """
        P, b = self.P, self.b
        m, c, _ = J.shape
        data = np.zeros((b * b, P.nnz))
        step = max(1, BLOCK_CHUNK // (c * c * b * b))
        for lo in range(0, m, step):
            Jc = J[lo:lo + step]
            outer = np.einsum("kap,kbq->kabpq", Jc, Jc * w[lo:lo + step, None, None]).reshape(-1, b * b)
            rows = self._pairs[lo:lo + step].ravel()
            for q in range(b * b):  # in place, one term after another: the sums of the 0/1 product, to the bit
                np.add.at(data[q], rows, outer[:, q])
        data = np.ascontiguousarray(data.T).reshape(P.nnz, b, b)
        diag_gn = np.abs(np.einsum("kii->ki", data[P.diag_pos])).mean()
        scale = mu * diag_gn / max(np.abs(smoothing[P.diag_pos]).mean(), 1e-300)
        for q in range(b):
            data[:, q, q] += scale * smoothing
            data[P.diag_pos, q, q] += 1e-12 * scale
        return data, scale

    def factor(self, blocks: np.ndarray, *, what: str):
        """Factor the block system ``blocks`` (nnz, b, b): a function ``rhs (n, b) -> solution (n, b)``,
        valid until the next factorization."""
        n, b = self.P.n, self.b
        H = sp.csc_matrix((blocks.reshape(-1)[self._perm], self._indices, self._indptr), shape=(b * n, b * n))
        t0 = time.perf_counter()
        if self.backend == "cholmod":
            from sksparse.cholmod import CholmodError

            from ..linalg.solvers import cholmod_analyze

            try:
                if self._symbolic is None:
                    self._symbolic = cholmod_analyze(H, self.ordering)
                with parallel_blas():
                    self._symbolic.cholesky_inplace(H)
            except CholmodError as exc:
                raise NumericalError(f"{what}: system not positive definite ({exc})") from exc
            solve = self._symbolic
        else:
            import scipy.sparse.linalg as spla

            solve = spla.splu(H.tocsc()).solve
        self.factor_seconds += time.perf_counter() - t0
        self.factorizations += 1

        def solution(rhs: np.ndarray) -> np.ndarray:
            y = solve(rhs.reshape(-1))
            if not np.all(np.isfinite(y)):
                raise NumericalError(f"{what}: non-finite step")
            return y.reshape(n, b)

        return solution

    def solve(self, blocks: np.ndarray, rhs: np.ndarray, *, what: str) -> np.ndarray:
        """Solve the block system ``blocks`` (nnz, b, b) for ``rhs`` (n, b); returns (n, b)."""
        return self.factor(blocks, what=what)(rhs)


def descend(U: np.ndarray, E: float, model, trial, *, max_iterations: int, rel_tolerance: float,
            rms_tolerance: float, keep_going=None, on_step=None, what: str):
    """Line-searched Gauss-Newton descent with a trust region on the residual.

    Parameters
    ----------
    U : array
        Start.
    E : float
        Its energy.
    model : object
        ``model.direction(U)`` gives the step; ``model.clip`` is the trust region on the residual.
    trial : callable
        ``trial(U, D) -> (X, E_X)`` or ``None`` when ``U + D`` is not admissible (after any
        local damping and retraction the caller does).
    max_iterations, rel_tolerance, rms_tolerance : int, float, float
        Stop after ``max_iterations`` steps, or once ``sqrt(E) <= rms_tolerance``, or when a step
        gains less than ``rel_tolerance`` of the energy without being cut by the trust region.
    keep_going : callable, optional
        ``keep_going(U) -> bool``: go on past a stopping rule while it holds (e.g. inverted tets).
    on_step : callable, optional
        ``on_step(U, E)`` after each accepted step.

    Returns
    -------
    (U, E, steps)
    """
    steps = 0
    for _ in range(max_iterations):
        D = model.direction(U)
        for lam in STEP_LENGTHS:
            res = trial(U, lam * D)
            if res is not None and np.isfinite(res[1]) and res[1] < E:
                break
        else:
            log.debug("%s: no acceptable step; stopping", what)
            break
        X, En = res
        # full steps that work widen the trust region (extreme compressions, log ratios of -20 on
        # coarse models, then need few steps); short ones narrow it
        widened = lam == 1.0 and model.clip < CLIP_MAX
        if lam == 1.0:
            model.clip = min(model.clip * 2.0, CLIP_MAX)
        elif lam < 0.5:
            model.clip = max(model.clip * 0.5, CLIP_MIN)
        gain = (E - En) / max(E, 1e-300)
        U, E = X, En
        steps += 1
        advance()
        if on_step is not None:
            on_step(U, E)
        converged = np.sqrt(E) <= rms_tolerance or (gain < rel_tolerance and not widened)
        if converged and not (keep_going is not None and keep_going(U)):
            break
    return U, E, steps

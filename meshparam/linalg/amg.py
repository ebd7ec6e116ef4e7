"""Dirichlet solves by conjugate gradients with an algebraic multigrid preconditioner (pyamg).

For solids of a million tets the sparse Cholesky factor of the volumetric Laplacian no longer fits
the memory target (DESIGN.md section 6: 2.6 GB of fill at 1M tets), while smoothed-aggregation AMG
needs about as much memory as the matrix and converges in 15-20 CG iterations. The interior block
``A[I, I]`` of every solve is cut out of the fixed pattern through a position list computed once
per index set ``B``, the hierarchy is built once and reused as the preconditioner of later solves
(the stretch Laplacians of consecutive VSEM iterations are spectrally close), and rebuilt only when
CG needs more than :data:`REBUILD_ITERATIONS` iterations.

pyamg is optional (``pip install pyamg``, part of the ``full`` extra); :func:`amg_available` says
whether it imports.
"""
from __future__ import annotations

import logging

import numpy as np
import scipy.sparse as sp

from ..errors import BackendUnavailableError, NumericalError

log = logging.getLogger(__name__)

#: CG iterations after which the AMG hierarchy is rebuilt on the current matrix.
REBUILD_ITERATIONS = 40
#: Relative residual of each CG solve: the VSEM fixed point needs no more (docs/decisions.md D14).
RTOL = 1e-4


def amg_available() -> bool:
    """True when pyamg imports."""
    import importlib

    try:
        importlib.import_module("pyamg")
    except ImportError:
        return False
    return True


class AMGDirichletSolver:
    """Drop-in for :class:`meshparam.linalg.solvers.DirichletSolver` on large volumetric patterns.

    Parameters
    ----------
    pattern : TetLaplacianPattern or LaplacianPattern
    rtol : float
        Relative residual at which CG stops.

    Attributes
    ----------
    factorizations : int
        AMG hierarchies built (the counterpart of numeric factorizations).
    solves, cg_iterations : int
    """

    def __init__(self, pattern, *, rtol: float = RTOL):
        if not amg_available():
            raise BackendUnavailableError("solver 'amg' needs pyamg: pip install pyamg")
        self.pattern = pattern
        self.rtol = rtol
        self.factorizations = 0
        self.solves = 0
        self.cg_iterations = 0
        self._fixed = None
        self._hierarchy = None

    def preconditioner(self, data: np.ndarray):
        """One AMG V-cycle ``b -> ~A^-1 b`` for the SPD matrix with values ``data`` on all rows.

        The counterpart of :meth:`meshparam.linalg.solvers.DirichletSolver.preconditioner` (a metric for the
        preconditioned L-BFGS, where an approximate inverse serves). Returns a callable on (n,) or
        (n, k) arrays.
        """
        import pyamg

        A = self.pattern.matrix(np.asarray(data, dtype=np.float64)).tocsr()
        try:
            M = pyamg.smoothed_aggregation_solver(A, symmetry="symmetric", max_coarse=500).aspreconditioner(cycle="V")
        except (ValueError, ArithmeticError, RuntimeError) as exc:
            raise NumericalError(f"preconditioner: AMG setup failed ({exc})") from exc
        self.factorizations += 1

        def apply(b):
            b = np.asarray(b, dtype=np.float64)
            if b.ndim == 1:
                return M @ b
            return np.column_stack([M @ b[:, c] for c in range(b.shape[1])])

        return apply

    def _structure(self, fixed: np.ndarray) -> None:
        P = self.pattern
        free = ~fixed
        keep = np.flatnonzero(free[P.row] & free[P.col])
        local = np.cumsum(free) - 1
        m = int(free.sum())
        probe = sp.csr_matrix((np.arange(1, keep.size + 1, dtype=np.float64), (local[P.row[keep]], local[P.col[keep]])),
                              shape=(m, m))
        probe.sort_indices()
        self._select = keep[(probe.data - 1).astype(np.int64)]
        self._indices, self._indptr, self._m = probe.indices, probe.indptr, m
        self._fixed = fixed.copy()
        self._free = np.flatnonzero(free)
        self._hierarchy = None

    def solve(self, data: np.ndarray, fixed: np.ndarray, x: np.ndarray, *, rhs: np.ndarray | None = None,
              reuse=None, what: str = "Laplacian") -> np.ndarray:
        """As :meth:`meshparam.linalg.solvers.DirichletSolver.solve`; ``x`` on the free rows is the CG start."""
        import pyamg
        from scipy.sparse.linalg import cg

        fixed = np.asarray(fixed, dtype=bool)
        x = np.array(x, dtype=float, copy=True)
        squeeze = x.ndim == 1
        if squeeze:
            x = x[:, None]
        if not (~fixed).any():
            return x[:, 0] if squeeze else x
        if self._fixed is None or not np.array_equal(self._fixed, fixed):
            self._structure(fixed)
        A = self.pattern.matrix(data)
        b = -(A @ np.where(fixed[:, None], x, 0.0))
        if rhs is not None:
            b = b + (rhs[:, None] if rhs.ndim == 1 else rhs)
        idx = self._free
        A_II = sp.csr_matrix((np.asarray(data, dtype=np.float64)[self._select], self._indices, self._indptr),
                             shape=(self._m, self._m))
        out = x.copy()
        for attempt in range(2):
            if self._hierarchy is None:
                try:
                    self._hierarchy = pyamg.smoothed_aggregation_solver(A_II, symmetry="symmetric",
                                                                        max_coarse=500)
                except (ValueError, ArithmeticError, RuntimeError) as exc:
                    raise NumericalError(f"{what}: AMG setup failed on the interior block ({exc})") from exc
                self.factorizations += 1
            M = self._hierarchy.aspreconditioner(cycle="V")
            worst, failed = 0, False
            for c in range(x.shape[1]):
                count = [0]

                def tick(_):
                    count[0] += 1

                with np.errstate(invalid="ignore", divide="ignore"):  # a breakdown shows as NaN, caught below
                    sol, info = cg(A_II, b[idx, c], x0=x[idx, c], rtol=self.rtol, M=M,
                                   maxiter=4 * REBUILD_ITERATIONS, callback=tick)
                self.cg_iterations += count[0]
                worst = max(worst, count[0])
                failed = failed or info != 0 or not np.all(np.isfinite(sol))
                out[idx, c] = sol
            if not failed and worst <= REBUILD_ITERATIONS:
                break
            if attempt == 0:
                log.debug("%s: CG took %d iterations; rebuilding the AMG hierarchy", what, worst)
                self._hierarchy = None
        if failed:
            raise NumericalError(f"{what}: conjugate gradients did not converge (AMG-preconditioned, "
                                 f"{worst} iterations): the interior block is singular or indefinite")
        self.solves += 1
        return out[:, 0] if squeeze else out

"""Sparse SPD solves with a reused symbolic analysis.

Every solve in CEM, SEM and VSEM has the form ``A[I, I] x_I = -A[I, B] x_B`` for a
Laplacian ``A`` on a *fixed* sparsity pattern and an index set ``B`` that may change
between iterations. Instead of slicing (a new pattern each time), we keep the full
pattern and overwrite the rows and columns of ``B`` with those of the identity, so that
one symbolic analysis (fill-reducing ordering) serves every iteration and only the
numeric factorization is redone.

Backends: CHOLMOD through scikit-sparse (``"cholmod"``, the default when installed) and
SciPy's SuperLU on the sliced interior block (``"scipy"``, always available, slower).
"""
from __future__ import annotations

import logging
import time
from typing import Literal

import numpy as np
import scipy.sparse.linalg as spla

from ..errors import BackendUnavailableError, NumericalError
from .threads import parallel_blas

log = logging.getLogger(__name__)

SolverName = Literal["auto", "cholmod", "scipy"]


def cholmod_available() -> bool:
    """True when scikit-sparse's CHOLMOD binding imports."""
    try:
        import sksparse.cholmod  # noqa: F401
    except Exception:  # pragma: no cover - depends on the install
        return False
    return True


def resolve_solver(solver: SolverName) -> str:
    """Map ``"auto"`` to the best installed backend; reject an unavailable explicit choice."""
    if solver == "auto":
        return "cholmod" if cholmod_available() else "scipy"
    if solver == "cholmod" and not cholmod_available():
        raise BackendUnavailableError(
            "solver 'cholmod' requested but scikit-sparse is not installed: "
            "apt-get install libsuitesparse-dev && pip install scikit-sparse==0.4.16")
    if solver not in ("cholmod", "scipy"):
        raise ValueError(f"solver must be 'auto', 'cholmod' or 'scipy', got {solver!r}")
    return solver


class DirichletSolver:
    """Solve ``A[I, I] x_I = -A[I, B] x_B`` repeatedly on one sparsity pattern.

    Parameters
    ----------
    pattern : LaplacianPattern
        The pattern the matrices live on (rows, cols, diagonal positions).
    solver : {"auto", "cholmod", "scipy"}
        Backend, see module docstring.
    """

    def __init__(self, pattern, *, solver: SolverName = "auto", ordering: str = "amd"):
        self.pattern = pattern
        self.backend = resolve_solver(solver)
        self.ordering = ordering
        self._symbolic = None
        self._cache = {}
        self.factorizations = 0
        #: seconds spent in symbolic analyses and numeric factorizations (the part of a map that the
        #: sparse Cholesky sets; the benchmarks report it)
        self.factor_seconds = 0.0
        self.solves = 0

    def solve(self, data: np.ndarray, fixed: np.ndarray, x: np.ndarray, *, rhs: np.ndarray | None = None,
              reuse=None, what: str = "Laplacian") -> np.ndarray:
        """Return ``x`` with its free rows (``~fixed``) replaced by the Dirichlet solution.

        Parameters
        ----------
        data : (nnz,) float array
            Values of ``A`` on ``pattern``.
        fixed : (n,) bool array
            The set ``B``; rows where ``fixed`` is False are solved for.
        x : (n,) or (n, k) float array
            Values on ``B`` (other rows ignored).
        rhs : (n,) or (n, k) float array, optional
            Extra right-hand side ``b`` on the free rows: solves ``A_II x_I = b_I - A_IB x_B``.
        reuse : hashable, optional
            Keep the numeric factorization under this key, and reuse it when the key comes
            again. The caller guarantees that ``data`` and ``fixed`` are then the same.

        Raises
        ------
        NumericalError
            The interior block is singular or the solution is not finite.
        """
        P = self.pattern
        fixed = np.asarray(fixed, dtype=bool)
        x = np.array(x, dtype=float, copy=True)
        squeeze = x.ndim == 1
        if squeeze:
            x = x[:, None]
        free = ~fixed
        if not free.any():
            return x[:, 0] if squeeze else x
        xb = np.where(fixed[:, None], x, 0.0)
        A_full = P.matrix(data)
        rhs_full = -(A_full @ xb)
        if rhs is not None:
            rhs_full = rhs_full + (rhs[:, None] if rhs.ndim == 1 else rhs)
        rhs = rhs_full
        if self.backend == "cholmod":
            from sksparse.cholmod import CholmodError

            if reuse is not None and reuse in self._cache:
                factor, idx = self._cache[reuse]
            else:
                t0 = time.perf_counter()
                try:
                    factor, idx = self._factor(data, fixed, free, A_full)
                except CholmodError as exc:
                    raise NumericalError(f"{what}: interior block is not positive definite ({exc})") from exc
                self.factor_seconds += time.perf_counter() - t0
                self.factorizations += 1
                if reuse is not None:
                    self._cache[reuse] = (factor, idx)
            if idx is None:
                rhs[fixed] = x[fixed]
                sol = factor(rhs)
            else:
                sol = np.array(x, copy=True)
                sol[idx] = factor(rhs[idx])
        else:
            idx = np.flatnonzero(free)
            if reuse is not None and reuse in self._cache:
                lu = self._cache[reuse]
            else:
                A_II = A_full[idx][:, idx].tocsc()
                t0 = time.perf_counter()
                try:
                    lu = spla.splu(A_II)
                except RuntimeError as exc:
                    raise NumericalError(f"{what}: interior block is singular ({exc})") from exc
                self.factor_seconds += time.perf_counter() - t0
                self.factorizations += 1
                if reuse is not None:
                    self._cache[reuse] = lu
            sol = np.array(x, copy=True)
            sol[idx] = lu.solve(rhs[idx])
        self.solves += 1
        if not np.all(np.isfinite(sol)):
            raise NumericalError(f"{what}: solve returned non-finite values")
        # a (near-)singular interior block can pass the factorization with tiny pivots:
        # the residual of the solve is the reliable test
        sol0 = np.where(fixed[:, None], 0.0, sol)
        b_free = rhs_full[free]
        resid = np.abs((A_full @ sol0)[free] - b_free).max()
        scale = np.abs(b_free).max() + 1e-12 * np.abs(A_full.diagonal()).max() * np.abs(sol0).max()
        if resid > 1e-6 * max(scale, 1e-300):
            raise NumericalError(f"{what}: interior block is singular or ill-conditioned "
                                 f"(relative residual {resid / max(scale, 1e-300):.1e})")
        out = np.where(fixed[:, None], x, sol)
        return out[:, 0] if squeeze else out

    def release(self) -> None:
        """Drop the factorizations kept under ``reuse`` keys (the symbolic analysis stays), once no later solve
        needs them: CEM's two would otherwise stay alive through the polish and SEM (docs/decisions.md D26)."""
        self._cache.clear()

    def _factor(self, data, fixed, free, A_full):
        """Numeric factorization for the set ``fixed``: (factor, None) on the full pattern with the rows and
        columns of B replaced by the identity, or (factor, free indices) of the sliced block ``A_II``.

        The full pattern shares one symbolic analysis among all sets; a small interior block (under
        :data:`SLICE_FRACTION` of the rows) is cheaper sliced and analysed on its own (measured on a
        50K-vertex surface: 14 ms against 77 ms for an 8.7K-vertex interior). The shared analysis is kept
        symbolic and copied for each factorization (0.3 ms; copying a numeric factor takes 11 ms).
        """
        P = self.pattern
        n_free = int(free.sum())
        if n_free < SLICE_FRACTION * P.n:
            idx = np.flatnonzero(free)
            A_II = A_full[idx][:, idx].tocsc()
            factor = cholmod_analyze(A_II, self.ordering)
            with parallel_blas():
                factor.cholesky_inplace(A_II)
            return factor, idx
        d = np.array(data, dtype=float, copy=True)
        d[fixed[P.row] | fixed[P.col]] = 0.0
        d[P.diag_pos[fixed]] = 1.0
        return self._numeric(P.matrix(d)), None

    def _numeric(self, A):
        """Numeric CHOLMOD factor of ``A`` (on the full pattern) on the shared symbolic analysis."""
        if self._symbolic is None:
            self._symbolic = cholmod_analyze(A, self.ordering)
        factor = self._symbolic.copy()
        with parallel_blas():
            factor.cholesky_inplace(A)
        return factor

    def preconditioner(self, data: np.ndarray):
        """A solver ``b -> A^-1 b`` of the SPD matrix with values ``data`` on all rows of the pattern.

        Shares the symbolic analysis of the Dirichlet solves (same pattern); used as the metric of the
        preconditioned L-BFGS of :mod:`meshparam.maps.volume_lbfgs`. Returns a callable on (n,) or
        (n, k) arrays.
        """
        A = self.pattern.matrix(np.asarray(data, dtype=float))
        self.factorizations += 1
        t0 = time.perf_counter()
        if self.backend == "cholmod":
            from sksparse.cholmod import CholmodError

            try:
                factor = self._numeric(A)
            except CholmodError as exc:
                raise NumericalError(f"preconditioner: matrix not positive definite ({exc})") from exc
            self.factor_seconds += time.perf_counter() - t0
            return factor
        lu = spla.splu(A.tocsc())
        self.factor_seconds += time.perf_counter() - t0
        return lu.solve


#: A Dirichlet block with fewer free rows than this fraction is sliced and analysed on its own.
SLICE_FRACTION = 0.5


def cholmod_analyze(A, ordering: str = "amd"):
    """CHOLMOD's supernodal symbolic analysis of ``A`` with a fill-reducing ``ordering``.

    ``"amd"`` suits surface (2-D) patterns up to about 150K vertices (above, METIS for the 2 x 2 block systems:
    :data:`meshparam.maps.gauss_newton.METIS_SURFACE_VERTICES`); ``"metis"`` (nested dissection) halves the fill and the
    factorization time of volumetric 3 x 3 block systems (measured: 2.3 s -> 1.15 s on a 59K-unknown
    Gauss-Newton matrix of a 105K-tet solid). Falls back to AMD where CHOLMOD was built without METIS.
    """
    from sksparse.cholmod import CholmodError, analyze

    if ordering != "amd":
        try:
            return analyze(A, mode="supernodal", ordering_method=ordering)
        except (CholmodError, ValueError):
            pass
    return analyze(A, mode="supernodal", ordering_method="amd")

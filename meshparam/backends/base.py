"""The interface both backends implement, and the input checks they share (done before any launch)."""
from __future__ import annotations

import numpy as np

from ..errors import MeshParamError
from ..surface.laplacian import COT_CLAMP
from .gather import pattern_info

__all__ = ["Backend", "as_points", "check_elements", "check_pattern", "check_weights"]


def as_points(X, name: str, *, n: int | None = None, pad: bool = False) -> np.ndarray:
    """``X`` as a C-contiguous (n, 3) float64 array; with ``pad``, an (n, 2) array gets z = 0."""
    X = np.asarray(X, dtype=np.float64)
    if pad and X.ndim == 2 and X.shape[1] == 2:
        X = np.column_stack([X, np.zeros(X.shape[0])])
    if X.ndim != 2 or X.shape[1] != 3:
        raise MeshParamError(f"{name} must have shape (n, 3), got {X.shape}")
    if n is not None and X.shape[0] != n:
        raise MeshParamError(f"{name} must have {n} rows (one per vertex of V), got {X.shape[0]}")
    return np.ascontiguousarray(X)


def check_elements(E, arity: int, n: int, name: str) -> np.ndarray:
    """``E`` as a C-contiguous (m, arity) int64 array of vertex indices in ``[0, n)``.

    The kernels index vertex arrays with these: an index out of range would read outside the buffer,
    so it is rejected here.
    """
    E = np.ascontiguousarray(E, dtype=np.int64)
    if E.ndim != 2 or E.shape[1] != arity:
        raise MeshParamError(f"{name} must have shape (m, {arity}), got {E.shape}")
    if E.size:
        lo, hi = int(E.min()), int(E.max())
        if lo < 0 or hi >= n:
            raise MeshParamError(f"{name} has vertex index {lo if lo < 0 else hi} out of range for "
                                 f"{n} vertices")
    return E


def check_pattern(pattern, kind: str, n: int, n_elements: int) -> None:
    """Reject a pattern of the other kind or of another mesh size (before anything is built)."""
    pkind, pn, pm, _, _ = pattern_info(pattern)
    if pkind != kind:
        raise MeshParamError(f"pattern is a {pkind} pattern, expected a {kind} pattern")
    if pn != n or pm != n_elements:
        what = "faces" if kind == "surface" else "tets"
        raise MeshParamError(f"pattern was built for {pn} vertices and {pm} {what}, got {n} and "
                             f"{n_elements}")


def check_weights(pattern, weights) -> np.ndarray:
    """Per-element weights as a C-contiguous float64 array of the shape ``pattern`` expects."""
    _, _, m, width, _ = pattern_info(pattern)
    w = np.ascontiguousarray(weights, dtype=np.float64)
    if w.shape != (m, width):
        raise MeshParamError(f"weights must have shape {(m, width)}, got {w.shape}")
    return w


class Backend:
    """Per-element work (one method per kernel) and assembly on a fixed pattern.

    Arrays in, NumPy arrays out, libigl vocabulary: ``V``, ``U`` (n, 3) float, ``F`` (m, 3) and
    ``T`` (k, 4) int. Every method returns exactly what the library function of the same name
    computes (see :mod:`meshparam.backends.numpy_backend`); the ``*_laplacian_data`` methods return
    the CSC data array, ready for ``pattern.matrix(data)``.

    ``pattern`` is a :class:`meshparam.surface.laplacian.LaplacianPattern` (surface) or
    :class:`meshparam.solid.laplacian.TetLaplacianPattern` (tets) of the same connectivity; its gather
    lists are built once per pattern object and cached (:func:`meshparam.backends.gather.prepare_pattern`).
    """

    name = "abstract"

    def describe(self) -> dict:  # pragma: no cover - overridden
        raise NotImplementedError

    def __repr__(self) -> str:
        d = self.describe()
        return f"<{type(self).__name__} {d['backend']}: {d['device']} ({d['platform']})>"

    # per-element kernels -------------------------------------------------------------------
    def face_areas(self, V, F):
        """Area of each face, (m,)."""
        raise NotImplementedError

    def face_cotangent_weights(self, V, F, *, clamp=COT_CLAMP):
        """Half-cotangent corner weights, (m, 3): ``cotangent_corner_weights``."""
        raise NotImplementedError

    def face_stretch_weights(self, V, F, U, *, clamp=COT_CLAMP):
        """Stretch corner weights, (m, 3): ``stretch_corner_weights`` (``U`` may be (n, 2))."""
        raise NotImplementedError

    def tet_volumes(self, V, T):
        """Signed tet volumes, (k,)."""
        raise NotImplementedError

    def tet_cotangent_edge_weights(self, V, T, *, clamp=COT_CLAMP):
        """Guarded cotangent edge weights, (k, 6), TET_EDGES order."""
        raise NotImplementedError

    def tet_stretch_edge_weights(self, V, T, U, *, clamp=COT_CLAMP):
        """Guarded stretch edge weights, (k, 6), TET_EDGES order."""
        raise NotImplementedError

    def tet_stretch_factors(self, V, T, U, *, normalize=True):
        """Stretch factors ``sigma = |tau| / |f(tau)|`` (4.16), (k,); ``inf`` for a flat image.

        With ``normalize`` (the default) both volumes are divided by their totals, as
        :func:`meshparam.solid.bijectivity.tet_volume_metrics` does.
        """
        raise NotImplementedError

    # assembly -------------------------------------------------------------------------------
    def assemble_data(self, pattern, weights):
        """CSC data of ``pattern`` for per-element weights ((m, 3) or (k, 6)): ``pattern.assemble_data``."""
        raise NotImplementedError

    def surface_laplacian_data(self, pattern, V, F, *, clamp=COT_CLAMP):
        """CSC data of the cotangent Laplacian (4.2) on ``pattern``."""
        V = as_points(V, "V")
        check_pattern(pattern, "surface", len(V), len(F))
        return self.assemble_data(pattern, self.face_cotangent_weights(V, F, clamp=clamp))

    def surface_stretch_laplacian_data(self, pattern, V, F, U, *, clamp=COT_CLAMP):
        """CSC data of the stretch Laplacian (4.9) on ``pattern``, as ``stretch_laplacian``."""
        V = as_points(V, "V")
        check_pattern(pattern, "surface", len(V), len(F))
        return self.assemble_data(pattern, self.face_stretch_weights(V, F, U, clamp=clamp))

    def tet_laplacian_data(self, pattern, V, T, *, clamp=COT_CLAMP):
        """CSC data of the volumetric cotangent Laplacian (4.12) on ``pattern``."""
        V = as_points(V, "V")
        check_pattern(pattern, "tet", len(V), len(T))
        return self.assemble_data(pattern, self.tet_cotangent_edge_weights(V, T, clamp=clamp))

    def tet_stretch_laplacian_data(self, pattern, V, T, U, *, clamp=COT_CLAMP):
        """CSC data of the volumetric stretch Laplacian (4.17) on ``pattern`` (one VSEM iteration's
        element work and assembly)."""
        V = as_points(V, "V")
        check_pattern(pattern, "tet", len(V), len(T))
        return self.assemble_data(pattern, self.tet_stretch_edge_weights(V, T, U, clamp=clamp))

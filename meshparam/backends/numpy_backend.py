"""NumPy twins of the OpenCL kernels, and the NumPy backend.

Every ``__kernel`` in ``kernels/*.cl`` has a function here of the same name and arguments (STYLE.md
rule 3): the element count first, then the input arrays in the order of the kernel, then the output
array, which may be ``None`` (allocated) and is returned. The twins call the library functions, so
they are exactly the library's numbers; the parity tests compare each kernel with its twin.

=============================  =================================================================
twin / kernel                  equal to
=============================  =================================================================
``face_areas``                 :func:`meshparam.geometry.face_areas`
``face_cotangent_weights``     :func:`meshparam.surface.laplacian.cotangent_corner_weights` (any clamp)
``face_stretch_weights``       :func:`meshparam.surface.laplacian.stretch_corner_weights` (any clamp)
``tet_volumes``                :func:`meshparam.solid.laplacian.tet_volumes`
``tet_cotangent_edge_weights`` :func:`meshparam.solid.laplacian.tet_cotangent_edge_weights`
``tet_stretch_edge_weights``   :func:`meshparam.solid.laplacian.tet_stretch_edge_weights`
``tet_stretch_factors``        the ``sigma`` of :func:`meshparam.solid.bijectivity.tet_volume_metrics`
``gather_signed_sums``         ``np.bincount`` of the pattern's ``assemble_data``
=============================  =================================================================
"""
from __future__ import annotations

import numpy as np

from .. import geometry
from ..solid import laplacian as tetlaplacian
from ..surface import laplacian
from ..surface.laplacian import COT_CLAMP
from .base import Backend, as_points, check_elements, check_weights
from .gather import prepare_pattern

__all__ = [
    "NumPyBackend",
    "face_areas",
    "face_cotangent_weights",
    "face_stretch_weights",
    "tet_volumes",
    "tet_cotangent_edge_weights",
    "tet_stretch_edge_weights",
    "tet_stretch_factors",
    "gather_signed_sums",
]


def _out(out, shape):
    return np.empty(shape, dtype=np.float64) if out is None else out


# ---------------------------------------------------------------------------------- triangles
def face_areas(m, V, F, A=None):
    """Area of each of the first ``m`` faces: ``A[f] = |t_f|``, shape (m,)."""
    A = _out(A, (m,))
    A[:m] = geometry.face_areas(V, F[:m])
    return A


def face_cotangent_weights(m, V, F, clamp, W=None):
    """``W[f, k] = cot(angle at F[f, k]) / 2`` with the sliver guard ``clamp``, shape (m, 3)."""
    W = _out(W, (m, 3))
    W[:m] = 0.5 * laplacian.cotangents(V, F[:m], clamp=clamp)
    return W


def face_stretch_weights(m, V, F, U, clamp, W=None):
    """Image cotangent weights over ``sigma = |t| / max(|f(t)|, 1e-300)``, shape (m, 3).

    The same arithmetic as :func:`meshparam.surface.laplacian.stretch_corner_weights`, with the guard's
    ``clamp`` as an argument. ``U`` is (n, 3).
    """
    W = _out(W, (m, 3))
    F = F[:m]
    sigma = geometry.face_areas(V, F) / np.maximum(geometry.face_areas(U, F), 1e-300)
    W[:m] = 0.5 * laplacian.cotangents(U, F, clamp=clamp) / sigma[:, None]
    return W


# ---------------------------------------------------------------------------------- tetrahedra
def tet_volumes(k, V, T, vol=None):
    """Signed volume of each of the first ``k`` tets, shape (k,)."""
    vol = _out(vol, (k,))
    vol[:k] = tetlaplacian.tet_volumes(V, T[:k])
    return vol


def tet_cotangent_edge_weights(k, V, T, clamp, W=None):
    """Guarded cotangent weights of the six edges (TET_EDGES order), shape (k, 6)."""
    W = _out(W, (k, 6))
    W[:k] = tetlaplacian.tet_cotangent_edge_weights(V, T[:k], clamp=clamp)
    return W


def tet_stretch_edge_weights(k, V, T, U, clamp, W=None):
    """Guarded stretch weights of the six edges (TET_EDGES order), shape (k, 6)."""
    W = _out(W, (k, 6))
    W[:k] = tetlaplacian.tet_stretch_edge_weights(V, T[:k], U, clamp=clamp)
    return W


def tet_stretch_factors(k, V, T, U, volume, image_volume, sigma=None):
    """``sigma = (|tau| / volume) / (|f(tau)| / image_volume)``, ``inf`` where NaN, shape (k,)."""
    sigma = _out(sigma, (k,))
    T = T[:k]
    vs = np.abs(tetlaplacian.tet_volumes(V, T))
    vf = np.abs(tetlaplacian.tet_volumes(U, T))
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (vs / volume) / (vf / image_volume)
    sigma[:k] = np.where(np.isnan(s), np.inf, s)
    return sigma


# ---------------------------------------------------------------------------------- assembly
def gather_signed_sums(n, offsets, sources, values, sums=None):
    """``sums[i] = sum of ±values[s]`` over ``sources[offsets[i]:offsets[i+1]]``, ``~s`` for minus."""
    sums = _out(sums, (n,))
    counts = np.diff(offsets[:n + 1])
    seg = np.repeat(np.arange(n), counts)
    src = np.asarray(sources[:int(offsets[n])], dtype=np.int64)
    neg = src < 0
    v = values[np.where(neg, ~src, src)]
    v = np.where(neg, -v, v)
    sums[:n] = np.bincount(seg, weights=v, minlength=n)
    return sums


# ---------------------------------------------------------------------------------- backend
class NumPyBackend(Backend):
    """Per-element work and assembly with vectorised NumPy: the library functions themselves.

    Always available; the reference the OpenCL backend is tested against.
    """

    name = "numpy"

    def describe(self) -> dict:
        return {"backend": "numpy", "device": "host CPU", "platform": f"NumPy {np.__version__}",
                "float64": True}

    def face_areas(self, V, F):
        V, F = as_points(V, "V"), check_elements(F, 3, len(V), "F")
        return face_areas(len(F), V, F)

    def face_cotangent_weights(self, V, F, *, clamp=COT_CLAMP):
        V, F = as_points(V, "V"), check_elements(F, 3, len(V), "F")
        return face_cotangent_weights(len(F), V, F, float(clamp))

    def face_stretch_weights(self, V, F, U, *, clamp=COT_CLAMP):
        V, F = as_points(V, "V"), check_elements(F, 3, len(V), "F")
        U = as_points(U, "U", n=len(V), pad=True)
        return face_stretch_weights(len(F), V, F, U, float(clamp))

    def tet_volumes(self, V, T):
        V, T = as_points(V, "V"), check_elements(T, 4, len(V), "T")
        return tet_volumes(len(T), V, T)

    def tet_cotangent_edge_weights(self, V, T, *, clamp=COT_CLAMP):
        V, T = as_points(V, "V"), check_elements(T, 4, len(V), "T")
        return tet_cotangent_edge_weights(len(T), V, T, float(clamp))

    def tet_stretch_edge_weights(self, V, T, U, *, clamp=COT_CLAMP):
        V, T = as_points(V, "V"), check_elements(T, 4, len(V), "T")
        U = as_points(U, "U", n=len(V))
        return tet_stretch_edge_weights(len(T), V, T, U, float(clamp))

    def tet_stretch_factors(self, V, T, U, *, normalize=True):
        V, T = as_points(V, "V"), check_elements(T, 4, len(V), "T")
        U = as_points(U, "U", n=len(V))
        volume, image_volume = 1.0, 1.0
        if normalize:
            volume = float(np.abs(tet_volumes(len(T), V, T)).sum())
            image_volume = float(np.abs(tet_volumes(len(T), U, T)).sum())
        return tet_stretch_factors(len(T), V, T, U, volume, image_volume)

    def assemble_data(self, pattern, weights):
        w = check_weights(pattern, weights)
        if not hasattr(pattern, "assemble_data"):  # a PreparedPattern: run its gather stages
            values = w.reshape(-1)
            for stage in prepare_pattern(pattern).stages:
                values = gather_signed_sums(stage.n_out, stage.offsets, stage.sources, values)
            return values
        return pattern.assemble_data(w)

"""Tetrahedralization of a closed surface with fTetWild (the optional ``pytetwild`` wheel).

:func:`tetrahedralize` fills a closed genus-0 triangle surface with tetrahedra, ready for
:func:`meshparam.maps.ball.ball_volume_preserving_map`. fTetWild remeshes inside an envelope
(DESIGN.md section 6): the boundary of the solid is *not* the input surface (its vertices are new, it
lies within ``epsilon`` of the input), and it differs from run to run.

``pytetwild`` is imported on first use only. Its versions 0.3.0 to 0.4.2 import PyVista (and VTK)
when the package is imported, for an accessor this module does not use; when PyVista is missing the
package is imported with a placeholder for it (see :func:`import_pytetwild`), so only the compiled
fTetWild wrapper and NumPy are needed.
"""
from __future__ import annotations

import importlib
import importlib.util
import logging
import sys
import threading
import time
import types

import numpy as np

from .errors import BackendUnavailableError, MeshParamError, MeshValidationError

__all__ = ["DEFAULT_EDGE_LENGTH_FRACTION", "DEFAULT_EPSILON", "import_pytetwild", "tetrahedralize"]

log = logging.getLogger(__name__)

#: Default target edge length as a fraction of the bounding-box diagonal (PyMeshLab's convention).
#: Chosen by timing on 2 cores (README, "Measured"): 0.05 finishes in ~20-40 s on 7K-21K-face models
#: and gives 20K-50K tets.
DEFAULT_EDGE_LENGTH_FRACTION = 0.05

#: Default envelope size, relative to the bounding-box diagonal (fTetWild's default).
DEFAULT_EPSILON = 1e-3

INSTALL_HINT = "pip install pytetwild"

_import_lock = threading.Lock()


def import_pytetwild():
    """The ``pytetwild`` module, imported now; raises :class:`BackendUnavailableError` if unusable.

    Returns
    -------
    module

    Raises
    ------
    BackendUnavailableError
        ``pytetwild`` is not installed or does not import (exit code 4 on the command line); the
        message says what to install.

    Notes
    -----
    pytetwild 0.3.0-0.4.2 run ``import pyvista`` in ``pytetwild/__init__.py`` only to register a
    ``.tetwild`` accessor on ``pyvista.PolyData`` (a no-op when PyVista lacks the accessor registry).
    When PyVista is not installed, an empty placeholder module stands in for it during that one import
    and is removed right after, so a later ``import pyvista`` is unaffected.
    """
    if "pytetwild" in sys.modules:
        return sys.modules["pytetwild"]
    if importlib.util.find_spec("pytetwild") is None:
        raise BackendUnavailableError(f"tetrahedralization needs pytetwild (fTetWild): {INSTALL_HINT}")
    with _import_lock:
        placeholder = None
        if "pyvista" not in sys.modules and importlib.util.find_spec("pyvista") is None:
            placeholder = types.ModuleType("pyvista")
            placeholder.__doc__ = "meshparam placeholder: PyVista is not installed"
            sys.modules["pyvista"] = placeholder
        try:
            return importlib.import_module("pytetwild")
        except Exception as exc:  # ImportError, or an AttributeError on the placeholder in other versions
            raise BackendUnavailableError(
                f"tetrahedralization needs pytetwild (fTetWild), which did not import "
                f"({type(exc).__name__}: {exc}): {INSTALL_HINT} (versions that need PyVista at import: "
                f"pip install pyvista)") from exc
        finally:
            if placeholder is not None and sys.modules.get("pyvista") is placeholder:
                del sys.modules["pyvista"]


def tetrahedralize(V, F, *, edge_length: float | None = None,
                   edge_length_fraction: float = DEFAULT_EDGE_LENGTH_FRACTION,
                   epsilon: float = DEFAULT_EPSILON, name: str = "mesh"):
    """Fill a closed genus-0 triangle surface with positively oriented tetrahedra (fTetWild).

    Parameters
    ----------
    V : (n, 3) float array
    F : (m, 3) int array
        A closed, genus-0, manifold surface (validate it first, e.g. with
        :func:`meshparam.validation.validate_surface`); inward-facing faces are fine.
    edge_length : float, optional
        Target edge length of the tets, in the units of ``V``. Overrides ``edge_length_fraction``.
    edge_length_fraction : float
        Target edge length as a fraction of the bounding-box diagonal, in ``(0, 1]`` (default
        :data:`DEFAULT_EDGE_LENGTH_FRACTION`). Smaller is finer and slower.
    epsilon : float
        Envelope size: how far the solid's boundary may lie from the surface, as a fraction of the
        bounding-box diagonal, in ``(0, 1)`` (default 1e-3). Smaller is closer and slower.
    name : str
        Name of the mesh in messages.

    Returns
    -------
    Vt : (nt, 3) float64 array
        Vertices of the solid, every one used by a tet (fTetWild's unreferenced ones are dropped).
    Tt : (kt, 4) int64 array
        Tetrahedra, positively oriented (``det[p1 - p0, p2 - p0, p3 - p0] > 0``).

    Raises
    ------
    BackendUnavailableError
        pytetwild is not installed (``pip install pytetwild``).
    MeshParamError
        Arrays of the wrong shape, or an option out of range (the message names it and its value).
    MeshValidationError
        The solid fTetWild returned is not one solid with one closed genus-0 boundary (e.g. a part
        thinner than the edge length vanished or split off); the message names the defect and
        suggests a smaller edge length.

    Notes
    -----
    The solid's boundary is fTetWild's remeshed envelope surface, not the input: its vertices do not
    correspond to the input's, and the result differs from run to run (fTetWild is multi-threaded).
    fTetWild's tets come out negatively oriented unless ``vtk_ordering=True``; this function asks
    for VTK ordering and also orients every tet by its signed volume, whatever the version does.

    Examples
    --------
    >>> Vt, Tt = tetrahedralize(V, F, edge_length_fraction=0.05)  # doctest: +SKIP
    """
    from .tetlaplacian import tet_volumes
    from .tetvalidation import validate_tet_mesh

    V, F = _coerce_surface(V, F)
    diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    if edge_length is not None:
        edge_length = float(edge_length)
        if not (np.isfinite(edge_length) and 0.0 < edge_length):
            raise MeshParamError(f"tetrahedralize: edge_length must be a positive length, got {edge_length!r}")
        if diag > 0 and edge_length / diag > 1.0:
            raise MeshParamError(f"tetrahedralize: edge_length {edge_length:g} exceeds the bounding-box diagonal "
                                 f"{diag:g}")
    fraction = float(edge_length_fraction)
    if not (np.isfinite(fraction) and 0.0 < fraction <= 1.0):
        raise MeshParamError(f"tetrahedralize: edge_length_fraction must lie in (0, 1], got {edge_length_fraction!r}")
    epsilon = float(epsilon)
    if not (np.isfinite(epsilon) and 0.0 < epsilon < 1.0):
        raise MeshParamError(f"tetrahedralize: epsilon must lie in (0, 1), got {epsilon!r}")
    if not diag > 0:
        raise MeshParamError(f"{name}: the surface has an empty bounding box (diagonal {diag!r})")

    pytetwild = import_pytetwild()
    target = edge_length if edge_length is not None else fraction * diag
    log.info("tetrahedralizing %s (%d vertices, %d faces) with fTetWild: edge length %.4g (%.3g of the "
             "bounding-box diagonal), envelope %.3g ...", name, len(V), len(F), target, target / diag, epsilon)
    t = time.perf_counter()
    Vt, Tt = pytetwild.tetrahedralize(V, F.astype(np.int32), edge_length_fac=min(fraction, 1.0),
                                      edge_length_abs=edge_length, epsilon=epsilon, vtk_ordering=True,
                                      quiet=True)
    seconds = time.perf_counter() - t
    Vt = np.ascontiguousarray(Vt, dtype=np.float64).reshape(-1, 3)
    Tt = np.ascontiguousarray(Tt, dtype=np.int64).reshape(-1, 4)
    if len(Tt) == 0:
        raise MeshValidationError(f"{name} (tetrahedralized)", "empty",
                                  "fTetWild returned no tetrahedra; is the surface closed and of non-zero "
                                  "volume?")

    negative = tet_volumes(Vt, Tt) < 0
    if negative.any():
        Tt[negative] = Tt[negative][:, [0, 1, 3, 2]]
    used = np.unique(Tt)
    if used.size < len(Vt):
        remap = np.full(len(Vt), -1, dtype=np.int64)
        remap[used] = np.arange(used.size)
        Vt, Tt = Vt[used], remap[Tt]

    try:
        info = validate_tet_mesh(Vt, Tt, name=f"{name} (tetrahedralized)")
    except MeshValidationError as err:
        hint = (f" (fTetWild's solid at edge length {target:.4g}, envelope {epsilon:g}; a smaller edge length "
                "or envelope may keep thin parts)")
        defects = [(d, t + hint if i == 0 else t) for i, (d, t) in enumerate(err.defects)]
        raise MeshValidationError(err.mesh, err.defect, err.detail + hint, defects=defects) from None
    log.info("tetrahedralized %s: %d vertices (%d on the boundary), %d tets in %.2f s", name, len(Vt),
             info.n_boundary_vertices, len(Tt), seconds)
    return Vt, np.ascontiguousarray(info.T, dtype=np.int64)


def _coerce_surface(V, F):
    V = np.asarray(V)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3 or V.shape[0] == 0 or V.dtype.kind not in "fiu":
        raise MeshParamError(f"tetrahedralize: V must be a non-empty numeric (n, 3) array, got {V.shape} {V.dtype}")
    if F.ndim != 2 or F.shape[1] != 3 or F.shape[0] == 0 or F.dtype.kind not in "iu":
        raise MeshParamError(f"tetrahedralize: F must be a non-empty integer (m, 3) array, got {F.shape} {F.dtype}")
    V = np.ascontiguousarray(V, dtype=np.float64)
    F = np.ascontiguousarray(F, dtype=np.int64)
    if not np.isfinite(V).all():
        raise MeshParamError("tetrahedralize: V has non-finite coordinates")
    if F.min() < 0 or F.max() >= len(V):
        raise MeshParamError(f"tetrahedralize: F indices must lie in [0, {len(V) - 1}], got "
                             f"[{F.min()}, {F.max()}]")
    return V, F

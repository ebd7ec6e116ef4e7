"""Compute backends for the per-element work and assembly of the Laplacians (issue 4).

Two interchangeable backends with the same methods (:class:`meshparam.backends.base.Backend`):

- ``"numpy"``: vectorised NumPy, the library functions themselves; always available.
- ``"opencl"``: the kernels of ``kernels/*.cl`` on an OpenCL device with float64 (PoCL's CPU
  device on a machine without a GPU); requires ``pyopencl`` and an OpenCL runtime.

:func:`get_backend` picks one; :func:`describe` names it and its device for reports.

Examples
--------
>>> import numpy as np
>>> from meshparam.backends import get_backend
>>> from meshparam.surface.laplacian import LaplacianPattern
>>> V = np.array([[0., 0, 0], [1, 0, 0], [0, 1, 0]]); F = np.array([[0, 1, 2]])
>>> pattern = LaplacianPattern(F, 3)
>>> backend = get_backend("numpy")
>>> L = pattern.matrix(backend.surface_stretch_laplacian_data(pattern, V, F, V))
>>> bool(np.allclose(L @ np.ones(3), 0))
True
"""
from __future__ import annotations

import logging
import os

from ..errors import BackendUnavailableError, MeshParamError
from .base import Backend
from .numpy_backend import NumPyBackend

__all__ = ["AUTO_MIN_ELEMENTS", "BACKEND_ENV", "Backend", "get_backend", "describe",
           "available_backends", "opencl_available"]

log = logging.getLogger(__name__)

#: Environment variable that replaces ``"auto"`` (the default) by ``"numpy"``, ``"opencl"`` or ``"auto"``.
BACKEND_ENV = "MESHPARAM_BACKEND"

#: ``"auto"`` uses OpenCL only for meshes with at least this many elements (faces or tets), when the caller says how
#: many: the kernels are faster per element, but starting OpenCL costs a process more than they save on smaller
#: meshes (docs/decisions.md D14).
AUTO_MIN_ELEMENTS = 50_000

_NAMES = ("auto", "opencl", "numpy")
_NUMPY = NumPyBackend()
_OPENCL: dict = {}  # device -> OpenCLBackend
_AUTO_FAILED: list = []  # the reason "auto" fell back to NumPy, once per process


def _opencl(device=None):
    from . import opencl_backend

    if device is None or isinstance(device, str):
        device = opencl_backend.select_device(device)
    backend = _OPENCL.get(device)
    if backend is None:
        backend = _OPENCL[device] = opencl_backend.OpenCLBackend(device)
    return backend


def opencl_available() -> bool:
    """Whether an OpenCL device with float64 exists (pyopencl importable, a runtime installed)."""
    try:
        from . import opencl_backend

        return bool(opencl_backend.opencl_devices())
    except BackendUnavailableError:
        return False


def get_backend(name: str | None = "auto", *, device=None, n_elements: int | None = None) -> Backend:
    """The backend called ``name``.

    Parameters
    ----------
    name : {"auto", "opencl", "numpy"} or None
        ``"auto"`` (default; ``None`` is the same) is replaced by ``$MESHPARAM_BACKEND`` when that is
        set, so the variable forces a backend on code that did not choose one; an explicit
        ``"opencl"`` or ``"numpy"`` wins over it. ``"auto"`` then means OpenCL when a float64 device
        exists, its programs build, and (when ``n_elements`` is given) the mesh has at least
        :data:`AUTO_MIN_ELEMENTS` elements; NumPy otherwise.
    device : pyopencl.Device or str, optional
        OpenCL device or selection string (``"P:D"`` or part of the name); default
        ``$MESHPARAM_OPENCL_DEVICE``, else the first float64 CPU device, else any float64 device.
    n_elements : int, optional
        Faces or tets of the mesh the backend is for (only used by ``"auto"``).

    Returns
    -------
    Backend
        One instance per device (programs, kernels and uploaded patterns are kept in it).

    Raises
    ------
    BackendUnavailableError
        ``"opencl"`` without pyopencl, without a device, or without float64; the message says how
        to install PoCL. (``"auto"`` never raises: it falls back to NumPy and logs why.)
    MeshParamError
        Unknown name (in the argument or in ``$MESHPARAM_BACKEND``).
    """
    source = "name"
    if name is None or name == "auto":
        env = os.environ.get(BACKEND_ENV, "").strip().lower()
        if env:
            name, source = env, BACKEND_ENV
        else:
            name = "auto"
    if name not in _NAMES:
        where = f"${BACKEND_ENV}" if source == BACKEND_ENV else "backend"
        raise MeshParamError(f"{where} must be one of {', '.join(_NAMES)}; got {name!r}")
    if name == "numpy":
        return _NUMPY
    if name == "opencl":
        return _opencl(device)
    # auto
    if n_elements is not None and n_elements < AUTO_MIN_ELEMENTS:
        return _NUMPY
    try:
        backend = _opencl(device)
        backend.build()  # a runtime that cannot compile is found out here, not mid-solve
    except Exception as exc:  # noqa: BLE001 - any failure of the optional path means NumPy
        if not _AUTO_FAILED:
            log.info("backend auto: using NumPy (%s)", exc)
        _AUTO_FAILED[:] = [str(exc)]
        return _NUMPY
    return backend


def available_backends() -> list[str]:
    """Names of the backends that work here: ``["numpy"]`` or ``["numpy", "opencl"]``."""
    return ["numpy", "opencl"] if opencl_available() else ["numpy"]


def describe(backend: Backend | str | None = "auto", **kwargs) -> dict:
    """JSON-ready description of a backend and its device, for reports.

    Parameters
    ----------
    backend : Backend or str
        A backend, or a name for :func:`get_backend` (``kwargs`` go with it).

    Returns
    -------
    dict
        ``backend`` ("numpy" or "opencl"), ``device``, ``platform``, ``float64``; for OpenCL also
        ``device_type``, ``compute_units``, ``driver``.
    """
    if not isinstance(backend, Backend):
        backend = get_backend(backend, **kwargs)
    return backend.describe()

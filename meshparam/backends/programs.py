"""The OpenCL programs of meshparam: sources from the ``meshparam.kernels`` package data, builds
memoized per context.

The sources are read with :mod:`importlib.resources` and their ``#include "common.h"`` lines inlined,
so nothing depends on where (or whether as files) the package data is installed. pyopencl is only
imported by :func:`build_program`.
"""
from __future__ import annotations

import functools
import re
import threading
import warnings
from importlib import resources

from ..errors import BackendUnavailableError

__all__ = ["KERNEL_FILES", "kernel_source", "build_program"]

#: The program file of every kernel.
KERNEL_FILES = {
    "face_areas": "triangle.cl",
    "face_cotangent_weights": "triangle.cl",
    "face_stretch_weights": "triangle.cl",
    "tet_volumes": "tetrahedron.cl",
    "tet_cotangent_edge_weights": "tetrahedron.cl",
    "tet_stretch_edge_weights": "tetrahedron.cl",
    "tet_stretch_factors": "tetrahedron.cl",
    "gather_signed_sums": "gather.cl",
}


@functools.lru_cache(maxsize=None)
def kernel_source(filename: str) -> str:
    """The OpenCL C source of ``kernels/filename`` with its ``#include "x.h"`` lines inlined.

    Inlining (rather than ``-I dir``) works wherever the package data lives, zip files included.
    """
    root = resources.files("meshparam.kernels")
    text = (root / filename).read_text(encoding="utf-8")

    def include(m):
        return kernel_source(m.group(1))

    return re.sub(r'^\s*#\s*include\s+"([\w.]+)"\s*$', include, text, flags=re.MULTILINE)


_PROGRAMS: dict = {}
_PROGRAMS_LOCK = threading.Lock()


def build_program(context, filename: str, options: tuple = ()):
    """The built program of ``kernels/filename`` for ``context``, memoized per (context, options)."""
    key = (context, filename, tuple(options))
    with _PROGRAMS_LOCK:
        program = _PROGRAMS.get(key)
        if program is None:
            import pyopencl as cl

            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore", cl.CompilerWarning)  # notes on a clean build
                    program = cl.Program(context, kernel_source(filename)).build(options=list(options))
            except cl.Error as exc:
                devices = ", ".join(d.name.strip() for d in context.devices)
                raise BackendUnavailableError(f"OpenCL backend unavailable: building {filename} for "
                                              f"{devices} failed: {exc}") from exc
            _PROGRAMS[key] = program
        return program

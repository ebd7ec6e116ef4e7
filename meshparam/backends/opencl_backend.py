"""OpenCL backend: the kernels of ``kernels/*.cl`` on an OpenCL device with float64.

On a machine without a GPU the device is PoCL's CPU device (``pip install pocl-binary-distribution``,
DESIGN.md section 6). pyopencl is imported on first use; programs are built from the
``meshparam.kernels`` package data on the first launch of one of their kernels and memoized per
context (PoCL also caches the binaries on disk, ``POCL_CACHE_DIR``: a cold build takes ~1 s, a
warm one a few hundredths).

Device selection: ``MESHPARAM_OPENCL_DEVICE`` (``"P:D"``, platform and device indices as
``PYOPENCL_CTX`` takes them, or a case-insensitive part of ``"platform name device name"``), else the
first CPU device with float64, else the first device with float64. A device without ``cl_khr_fp64``
is never used: every kernel is double precision.
"""
from __future__ import annotations

import functools
import logging
import os
import re
import threading
import weakref

import numpy as np

from ..errors import BackendUnavailableError
from ..surface.laplacian import COT_CLAMP
from .base import Backend, as_points, check_elements, check_pattern, check_weights
from .gather import prepare_pattern
from .programs import KERNEL_FILES, build_program, kernel_source

__all__ = ["OpenCLBackend", "INSTALL_HINT", "DEVICE_ENV", "opencl_devices", "select_device",
           "has_fp64", "KERNEL_FILES", "kernel_source", "build_program"]

log = logging.getLogger(__name__)

DEVICE_ENV = "MESHPARAM_OPENCL_DEVICE"
INSTALL_HINT = ("install PoCL, the CPU OpenCL runtime: `pip install pocl-binary-distribution` into this "
                "environment (no root; it plugs into the PyPI pyopencl wheel), or as root "
                "`apt-get install pocl-opencl-icd`; or choose backend='numpy'")

#: Work-group size of every launch (the global size is rounded up to it; kernels test the count).
LOCAL_SIZE = 256


def _cl():
    try:
        import pyopencl
    except ImportError as exc:
        raise BackendUnavailableError(
            f"OpenCL backend unavailable: pyopencl is not installed (`pip install pyopencl`); then "
            f"{INSTALL_HINT}") from exc
    return pyopencl


def has_fp64(device) -> bool:
    """Whether ``device`` computes in double precision (``cl_khr_fp64`` or a double FP config)."""
    if "cl_khr_fp64" in device.extensions.split():
        return True
    try:
        return bool(device.double_fp_config)
    except Exception:  # noqa: BLE001 - not reported by every runtime
        return False


def _device_type(cl, device) -> str:
    for kind in ("GPU", "CPU", "ACCELERATOR"):
        if device.type & getattr(cl.device_type, kind):
            return kind
    return "OTHER"


def _device_label(platform, device) -> str:
    return f"{platform.name.strip()} {device.name.strip()}"


def opencl_devices(*, fp64: bool = True) -> list:
    """Every OpenCL device of every platform (only those with float64 by default); [] without any."""
    cl = _cl()
    try:
        platforms = cl.get_platforms()
    except cl.Error:  # PLATFORM_NOT_FOUND_KHR: no ICD installed
        return []
    out = []
    for p in platforms:
        try:
            devices = p.get_devices()
        except cl.Error:
            continue
        out.extend(d for d in devices if not fp64 or has_fp64(d))
    return out


def select_device(spec: str | None = None):
    """The device to use: ``spec`` or ``$MESHPARAM_OPENCL_DEVICE``, else a CPU, else any (all float64).

    Raises
    ------
    BackendUnavailableError
        No device with float64, or none matching ``spec``; the message says how to install PoCL.
    """
    cl = _cl()
    spec = spec if spec is not None else os.environ.get(DEVICE_ENV) or None
    devices = opencl_devices(fp64=False)
    if not devices:
        raise BackendUnavailableError(f"OpenCL backend unavailable: no OpenCL platform or device found; "
                                      f"{INSTALL_HINT}")
    usable = [d for d in devices if has_fp64(d)]
    if spec is not None:
        m = re.fullmatch(r"\s*(\d+)\s*:\s*(\d+)\s*", spec)
        if m:
            p, d = int(m.group(1)), int(m.group(2))
            try:
                chosen = cl.get_platforms()[p].get_devices()[d]
            except (IndexError, cl.Error):
                chosen = None
        else:
            chosen = next((d for d in devices if spec.lower() in _device_label(d.platform, d).lower()),
                          None)
        if chosen is None:
            names = "; ".join(_device_label(d.platform, d) for d in devices)
            raise BackendUnavailableError(f"OpenCL backend unavailable: no device matches "
                                          f"{DEVICE_ENV}={spec!r} (found: {names})")
        if not has_fp64(chosen):
            raise BackendUnavailableError(f"OpenCL backend unavailable: device "
                                          f"{_device_label(chosen.platform, chosen)!r} has no float64 "
                                          f"(cl_khr_fp64); {INSTALL_HINT}")
        return chosen
    if not usable:
        names = "; ".join(_device_label(d.platform, d) for d in devices)
        raise BackendUnavailableError(f"OpenCL backend unavailable: no device with float64 "
                                      f"(cl_khr_fp64) among: {names}; {INSTALL_HINT}")
    cpus = [d for d in usable if d.type & cl.device_type.CPU]
    return (cpus or usable)[0]


def _locked(method):
    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)
    return wrapper


class OpenCLBackend(Backend):
    """The per-element kernels and the gather assembly on one OpenCL device (float64).

    Parameters
    ----------
    device : pyopencl.Device or str, optional
        A device, or a selection string (see :func:`select_device`). Default: the selection rule.

    Raises
    ------
    BackendUnavailableError
        pyopencl missing, no device, or no float64 on the chosen device.

    Notes
    -----
    Inputs are handed over without copies on a CPU device (``USE_HOST_PTR``) and copied to other
    devices. The gather lists of a pattern are uploaded once per pattern and kept while the
    pattern lives. The methods are serialised by a lock (a kernel's arguments are shared state).
    """

    name = "opencl"

    def __init__(self, device=None):
        cl = self._cl = _cl()
        if device is None or isinstance(device, str):
            device = select_device(device)
        if not has_fp64(device):
            raise BackendUnavailableError(f"OpenCL backend unavailable: device {device.name.strip()!r} "
                                          f"has no float64 (cl_khr_fp64); {INSTALL_HINT}")
        from pyopencl import tools

        self.device = device
        try:
            self.context = cl.Context([device])
            self.queue = cl.CommandQueue(self.context)
        except cl.Error as exc:
            raise BackendUnavailableError(f"OpenCL backend unavailable: no context on "
                                          f"{device.name.strip()!r}: {exc}") from exc
        self._host_memory = bool(device.type & cl.device_type.CPU)
        log.debug("OpenCL backend on %s", _device_label(device.platform, device))
        self._pool = tools.MemoryPool(tools.ImmediateAllocator(self.queue))
        self._kernels: dict = {}
        self._patterns: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
        self._lock = threading.RLock()

    def describe(self) -> dict:
        d, p, cl = self.device, self.device.platform, self._cl
        return {"backend": "opencl", "device": d.name.strip(), "platform": f"{p.name.strip()} ({p.version.strip()})",
                "device_type": _device_type(cl, d), "compute_units": int(d.max_compute_units),
                "driver": d.driver_version.strip(), "float64": has_fp64(d)}

    # plumbing ---------------------------------------------------------------------------------
    def build(self) -> None:
        """Build every program now (they are otherwise built on first use)."""
        with self._lock:
            for name in KERNEL_FILES:
                self._kernel(name)

    def release_memory(self) -> None:
        """Free the scratch buffers held for reuse and the uploaded gather lists."""
        with self._lock:
            self._pool.free_held()
            self._patterns.clear()

    def _kernel(self, name: str, index_dtype=np.int32):
        key = (name, np.dtype(index_dtype))
        entry = self._kernels.get(key)
        if entry is None:
            options = ("-DGATHER_INDEX=long",) if key[1] == np.int64 else ()
            kernel = self._cl.Kernel(build_program(self.context, KERNEL_FILES[name], options), name)
            wg = kernel.get_work_group_info(self._cl.kernel_work_group_info.WORK_GROUP_SIZE,
                                            self.device)
            entry = self._kernels[key] = (kernel, max(1, min(LOCAL_SIZE, int(wg))))
        return entry

    def _launch(self, name: str, count: int, *args, index_dtype=np.int32):
        if count == 0:
            return
        kernel, local = self._kernel(name, index_dtype)
        kernel(self.queue, (-(-count // local) * local,), (local,), np.int64(count), *args)

    def _input(self, array: np.ndarray):
        """A read-only buffer of ``array``: the host memory itself on a CPU device, else a copy."""
        cl = self._cl
        mf = cl.mem_flags
        if array.size == 0:
            return self._scratch(1)
        flags = mf.READ_ONLY | (mf.USE_HOST_PTR if self._host_memory else mf.COPY_HOST_PTR)
        return cl.Buffer(self.context, flags, hostbuf=array)

    def _scratch(self, count: int):
        """A device buffer of ``count`` doubles from the pool (reused: no page faults per call)."""
        return self._pool.allocate(8 * max(int(count), 1))

    def _output(self, shape):
        """(host array, buffer the kernel writes): on a CPU device the buffer is the host array."""
        host = np.empty(shape, dtype=np.float64)
        if self._host_memory and host.size:
            mf = self._cl.mem_flags
            return host, self._cl.Buffer(self.context, mf.READ_WRITE | mf.USE_HOST_PTR, hostbuf=host)
        return host, self._scratch(host.size)

    def _result(self, host: np.ndarray, buf) -> np.ndarray:
        """Wait for the kernels writing ``buf`` and return ``host`` holding their output."""
        cl = self._cl
        if host.size == 0:
            return host
        if self._host_memory:  # map (a no-op copy for PoCL) so that the host memory is valid
            mapped, _ = cl.enqueue_map_buffer(self.queue, buf, cl.map_flags.READ, 0, host.shape,
                                              host.dtype, is_blocking=True)
            if mapped.ctypes.data != host.ctypes.data:
                host[...] = mapped
            mapped.base.release(self.queue)
            self.queue.finish()
        else:
            cl.enqueue_copy(self.queue, host, buf)
        return host

    def _stages(self, prepared):
        """Device copies of the gather lists of a prepared pattern, uploaded once."""
        bufs = self._patterns.get(prepared)
        if bufs is None:
            bufs = [(self._input(s.offsets), self._input(s.sources), s.offsets, s.sources)
                    for s in prepared.stages]
            self._patterns[prepared] = bufs
        return bufs

    def _gather(self, prepared, values_buf):
        """CSC data (host array) of the element values in ``values_buf``, through every stage."""
        buf = values_buf
        stages = list(zip(prepared.stages, self._stages(prepared)))
        for i, (stage, (offsets, sources, *_keep)) in enumerate(stages):
            if i == len(stages) - 1:
                host, out = self._output((stage.n_out,))
            else:
                out = self._scratch(stage.n_out)
            self._launch("gather_signed_sums", stage.n_out, offsets, sources, buf, out,
                         index_dtype=stage.index_dtype)
            buf = out
        return self._result(host, buf)

    def _elements(self, name, count, out, *args):
        """Launch a per-element kernel on ``args`` (arrays become buffers), writing to ``out``."""
        dev = [self._input(a) if isinstance(a, np.ndarray) else a for a in args]
        self._launch(name, count, *dev, out)
        return out

    def _element_array(self, name, shape, *args) -> np.ndarray:
        host, out = self._output(shape)
        self._elements(name, shape[0], out, *args)
        return self._result(host, out)

    @_locked
    def call(self, name: str, *args):
        """Run kernel ``name`` with exactly the arguments of its NumPy twin; returns the output.

        ``args`` are the twin's: the element count, the input arrays and scalars, and last the
        output array (C-contiguous float64), which is filled. No other checks are made: this is the
        kernel-level entry of the parity tests and benchmarks, the methods above are the API.
        """
        if name not in KERNEL_FILES:
            raise KeyError(f"no kernel {name!r}; kernels: {', '.join(KERNEL_FILES)}")
        count, *inputs, out = args
        if not (isinstance(out, np.ndarray) and out.dtype == np.float64 and out.flags.c_contiguous):
            raise TypeError("the last argument must be a C-contiguous float64 output array")
        dev, index_dtype = [], np.int32
        for a in inputs:
            if isinstance(a, np.ndarray):
                a = np.ascontiguousarray(a)
                if name == "gather_signed_sums" and a.dtype.kind == "i":
                    index_dtype = a.dtype
                dev.append((self._input(a), a))
            elif isinstance(a, (int, np.integer)):
                dev.append((np.int64(a), None))
            else:
                dev.append((np.float64(a), None))
        host, buf = self._output(out.shape)
        self._launch(name, int(count), *[d for d, _ in dev], buf, index_dtype=index_dtype)
        out[...] = self._result(host, buf)
        return out

    # per-element kernels ---------------------------------------------------------------------
    @_locked
    def face_areas(self, V, F):
        V, F = as_points(V, "V"), check_elements(F, 3, len(V), "F")
        return self._element_array("face_areas", (len(F),), V, F)

    @_locked
    def face_cotangent_weights(self, V, F, *, clamp=COT_CLAMP):
        V, F = as_points(V, "V"), check_elements(F, 3, len(V), "F")
        return self._element_array("face_cotangent_weights", (len(F), 3), V, F, np.float64(clamp))

    @_locked
    def face_stretch_weights(self, V, F, U, *, clamp=COT_CLAMP):
        V, F = as_points(V, "V"), check_elements(F, 3, len(V), "F")
        U = as_points(U, "U", n=len(V), pad=True)
        return self._element_array("face_stretch_weights", (len(F), 3), V, F, U, np.float64(clamp))

    @_locked
    def tet_volumes(self, V, T):
        V, T = as_points(V, "V"), check_elements(T, 4, len(V), "T")
        return self._element_array("tet_volumes", (len(T),), V, T)

    @_locked
    def tet_cotangent_edge_weights(self, V, T, *, clamp=COT_CLAMP):
        V, T = as_points(V, "V"), check_elements(T, 4, len(V), "T")
        return self._element_array("tet_cotangent_edge_weights", (len(T), 6), V, T,
                                   np.float64(clamp))

    @_locked
    def tet_stretch_edge_weights(self, V, T, U, *, clamp=COT_CLAMP):
        V, T = as_points(V, "V"), check_elements(T, 4, len(V), "T")
        U = as_points(U, "U", n=len(V))
        return self._element_array("tet_stretch_edge_weights", (len(T), 6), V, T, U,
                                   np.float64(clamp))

    @_locked
    def tet_stretch_factors(self, V, T, U, *, normalize=True):
        V, T = as_points(V, "V"), check_elements(T, 4, len(V), "T")
        U = as_points(U, "U", n=len(V))
        volume = image_volume = 1.0
        if normalize:
            volume = float(np.abs(self._element_array("tet_volumes", (len(T),), V, T)).sum())
            image_volume = float(np.abs(self._element_array("tet_volumes", (len(T),), U, T)).sum())
        return self._element_array("tet_stretch_factors", (len(T),), V, T, U, np.float64(volume),
                                   np.float64(image_volume))

    # assembly ---------------------------------------------------------------------------------
    @_locked
    def assemble_data(self, pattern, weights):
        w = check_weights(pattern, weights)
        prepared = prepare_pattern(pattern)
        return self._gather(prepared, self._input(w))

    def _element_data(self, kind, pattern, V, E, name, width, *args):
        V = as_points(V, "V")
        E = check_elements(E, 4 if kind == "tet" else 3, len(V), "T" if kind == "tet" else "F")
        check_pattern(pattern, kind, len(V), len(E))
        prepared = prepare_pattern(pattern)
        values = self._elements(name, len(E), self._scratch(len(E) * width), V, E, *args)
        return self._gather(prepared, values)

    @_locked
    def surface_laplacian_data(self, pattern, V, F, *, clamp=COT_CLAMP):
        return self._element_data("surface", pattern, V, F, "face_cotangent_weights", 3,
                                  np.float64(clamp))

    @_locked
    def surface_stretch_laplacian_data(self, pattern, V, F, U, *, clamp=COT_CLAMP):
        U = as_points(U, "U", n=np.shape(V)[0], pad=True)
        return self._element_data("surface", pattern, V, F, "face_stretch_weights", 3, U,
                                  np.float64(clamp))

    @_locked
    def tet_laplacian_data(self, pattern, V, T, *, clamp=COT_CLAMP):
        return self._element_data("tet", pattern, V, T, "tet_cotangent_edge_weights", 6,
                                  np.float64(clamp))

    @_locked
    def tet_stretch_laplacian_data(self, pattern, V, T, U, *, clamp=COT_CLAMP):
        U = as_points(U, "U", n=np.shape(V)[0])
        return self._element_data("tet", pattern, V, T, "tet_stretch_edge_weights", 6, U,
                                  np.float64(clamp))

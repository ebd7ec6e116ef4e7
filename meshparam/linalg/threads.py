"""BLAS thread control: many small operations run serially, large factorizations in parallel.

Two OpenBLAS thread pools are loaded in one process (NumPy's own and the system one that CHOLMOD
links), each with a thread per core that busy-waits after its work. Their spinning threads compete
with each other and with the main thread, so the many small BLAS calls of an iterative loop (dot
products of 60K-vectors, triangular solves of a sparse factor) run several times slower with 2
threads than with 1. Numeric factorizations, on the other hand, gain from the threads
(docs/decisions.md D14). :func:`serial_blas` limits every BLAS library to one thread for the
duration of a block; :func:`parallel_blas` restores the default inside it (around a factorization).

Uses threadpoolctl; without it both are no-ops.
"""
from __future__ import annotations

import contextlib
import functools


@functools.lru_cache(maxsize=1)
def _controller():
    try:
        from threadpoolctl import ThreadpoolController
    except ImportError:  # pragma: no cover - threadpoolctl is a dependency
        return None
    try:  # the controller sees only the libraries loaded when it is made: load CHOLMOD's BLAS first
        import sksparse.cholmod  # noqa: F401
    except Exception:  # pragma: no cover - depends on the install
        pass
    ctl = ThreadpoolController()
    defaults = {lib.filepath: lib.num_threads for lib in ctl.lib_controllers}
    return ctl, defaults


@contextlib.contextmanager
def serial_blas():
    """Run the block with one BLAS thread in every loaded BLAS library."""
    state = _controller()
    if state is None or not state[0].lib_controllers:
        yield
        return
    ctl, _ = state
    with ctl.limit(limits=1, user_api="blas"):
        yield


@contextlib.contextmanager
def parallel_blas():
    """Run the block with the BLAS libraries' default thread counts (inside :func:`serial_blas`)."""
    state = _controller()
    if state is None or not state[0].lib_controllers:
        yield
        return
    ctl, defaults = state
    saved = [(lib, lib.num_threads) for lib in ctl.lib_controllers if lib.user_api == "blas"]
    try:
        for lib, _ in saved:
            lib.set_num_threads(defaults.get(lib.filepath, lib.num_threads))
        yield
    finally:
        for lib, n in saved:
            lib.set_num_threads(n)

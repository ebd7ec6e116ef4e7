"""Runs fTetWild in a process of its own (``python -m meshparam.solid._ftetwild_child FOLDER``).

fTetWild can crash (a segmentation fault on some self-intersecting or spiked surfaces) where a Python
exception cannot catch it; run apart, such a crash ends this process only, and
:func:`meshparam.solid.tetrahedralize.tetrahedralize` reports it as a rejected input. FOLDER holds
``input.npz`` (V, F, the options) and receives ``output.npz`` (V, T); it is also the working directory,
where fTetWild writes its ``__tracked_surface.stl``.
"""
from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np


def main(folder: str) -> int:
    from meshparam.solid.tetrahedralize import import_pytetwild

    folder = Path(folder)
    with np.load(folder / "input.npz") as data:
        V, F = data["V"], data["F"]
        fraction, epsilon = float(data["fraction"]), float(data["epsilon"])
        edge_length = float(data["edge_length"][0]) if data["edge_length"].size else None
    pytetwild = import_pytetwild()
    Vt, Tt = pytetwild.tetrahedralize(V, F.astype(np.int32), edge_length_fac=fraction, edge_length_abs=edge_length,
                                      epsilon=epsilon, vtk_ordering=True, quiet=False)  # its log (stdout) ticks the parent's bar
    np.savez(folder / "output.partial.npz", V=np.asarray(Vt, dtype=np.float64), T=np.asarray(Tt, dtype=np.int64))
    (folder / "output.partial.npz").replace(folder / "output.npz")
    return 0


def _die_with_parent() -> None:
    """Linux: this process is killed when the process that started it dies (a killed batch worker or
    ``meshparam`` process leaves no fTetWild running)."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the parent's timeout still bounds it
        return
    if os.getppid() == 1:  # the parent died before the line above
        os._exit(137)


if __name__ == "__main__":
    _die_with_parent()
    sys.exit(main(sys.argv[1]))

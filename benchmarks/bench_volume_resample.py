"""The volume round trip of a solid's field: onto an N^3 grid of the ball through the ball map, and back.

The solid is an ellipsoid tetrahedralized from ``tests/tetmeshes.ball_grid(cells)``, whose ball map is
that unit ball itself (no map to compute), so the figures are those of the resampling alone. Prints the
tets, the grid, the seconds of each way, peak memory (tracemalloc) and the round-trip RMS error.

    .venv/bin/python benchmarks/bench_volume_resample.py                    # ~1M tets, 128^3
    .venv/bin/python benchmarks/bench_volume_resample.py --cells 30 --grid 64
"""
from __future__ import annotations

import argparse
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from tetmeshes import ball_grid  # noqa: E402

from meshparam.solid.resample import field_on_grid, grid_to_solid  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=55, help="cells a side of the ball grid (6 tets a cell)")
    ap.add_argument("--grid", type=int, default=128)
    args = ap.parse_args(argv)
    U, T = ball_grid(args.cells)
    V = U * np.array([1.0, 1.5, 0.7])
    f = np.sin(2 * V[:, 0]) * np.cos(V[:, 1]) + V[:, 2] ** 2
    tracemalloc.start()
    t = time.perf_counter()
    grid, share = field_on_grid(V, T, U, f, args.grid)
    t_grid = time.perf_counter() - t
    t = time.perf_counter()
    back = grid_to_solid(grid, U)
    t_back = time.perf_counter() - t
    peak = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()
    rms = float(np.sqrt(np.mean((back - f) ** 2)))
    print(f"{len(V)} vertices, {len(T)} tets -> {args.grid}^3 grid ({share:.1%} of the ball's cells held): "
          f"{t_grid:.2f} s; back to the vertices {t_back:.2f} s; total {t_grid + t_back:.2f} s; peak {peak:.0f} MB; "
          f"round-trip RMS {rms:.4g} (field range {np.ptp(f):.3g})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

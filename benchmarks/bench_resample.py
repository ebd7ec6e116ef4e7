"""Resampling through the inverse sphere map: a dev surface's map, then its samples at a level-K icosphere.

Prints the surface's size, the map's seconds, the resampling's seconds and peak memory (tracemalloc, above
what was held before), the samples' count, and the spherical-harmonic fit's seconds and RMS error.

    .venv/bin/python benchmarks/bench_resample.py                       # bulldog_100k, level 6, degree 15
    .venv/bin/python benchmarks/bench_resample.py --mesh spot.obj --level 7 --degree 20
"""
from __future__ import annotations

import argparse
import sys
import time
import tracemalloc
from pathlib import Path

from meshparam import spherical_area_preserving_map, spherical_conformal_map
from meshparam.surface.io import read_surface
from meshparam.surface.resample import icosphere, resample_surface, spharm_fit

MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mesh", default="bulldog_100k.obj")
    ap.add_argument("--level", type=int, default=6)
    ap.add_argument("--degree", type=int, default=15)
    ap.add_argument("--method", choices=("conformal", "equiareal"), default="conformal")
    args = ap.parse_args(argv)
    V, F = read_surface(MESHES / args.mesh)
    t = time.perf_counter()
    U = (spherical_conformal_map if args.method == "conformal" else spherical_area_preserving_map)(V, F)
    t_map = time.perf_counter() - t
    P, _ = icosphere(args.level)
    tracemalloc.start()
    t = time.perf_counter()
    X, face, bary = resample_surface(V, F, U, P)
    t_res = time.perf_counter() - t
    peak = tracemalloc.get_traced_memory()[1] / 1e6
    tracemalloc.stop()
    t = time.perf_counter()
    fit = spharm_fit(P, X, args.degree)
    t_fit = time.perf_counter() - t
    print(f"{args.mesh}: {len(V)} vertices, {len(F)} faces; {args.method} map {t_map:.2f} s")
    print(f"resample at level {args.level} ({len(P)} points): {t_res:.3f} s, peak {peak:.0f} MB above the arrays")
    print(f"spherical harmonics to degree {args.degree} ({(args.degree + 1) ** 2} per coordinate): {t_fit:.2f} s, "
          f"RMS error {fit['rms_error']:.4g} (mesh units)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

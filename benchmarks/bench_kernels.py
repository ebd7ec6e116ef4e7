"""Benchmark of the per-element kernels: NumPy twins vs OpenCL (issue 4).

A subdivided icosphere (level 8: 1.31M triangles) and a structured cube grid (55 cells a side: 998K
tets, 6 per cell). For each kernel: seconds of the NumPy backend and of the OpenCL backend (the
backend methods, input checks and the hand-over of the result included), best of ``--repeat``; then
the element work + assembly of one iteration (stretch weights + gather into the CSC data of the
fixed pattern), the step VSEM repeats. The program build is shown separately and not counted: cold
(fresh ``POCL_CACHE_DIR``, pyopencl's cache off), warm (PoCL's cache hit) and the first launch of
each kernel (PoCL specialises it for the work-group size then). ``--sweep`` adds the sizes at which
OpenCL starts to pay off (the ``"auto"`` rule, :data:`meshparam.backends.AUTO_MIN_ELEMENTS`).

    .venv/bin/python benchmarks/bench_kernels.py                # 1.31M faces, 998K tets
    .venv/bin/python benchmarks/bench_kernels.py --level 6 --cube 25 --sweep
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def best(f, repeat):
    f()  # warm: first launch, page faults, pools
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return min(times)


def row(name, n, t_np, t_cl):
    print(f"{name:<34} {n:>10,} {t_np:>10.4f} {t_cl:>10.4f} {t_np / t_cl:>8.1f}x")


def header(title):
    print(f"\n{title}")
    print(f"{'kernel':<34} {'elements':>10} {'NumPy s':>10} {'OpenCL s':>10} {'speed-up':>9}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--level", type=int, default=8, help="icosphere subdivision level (8: 1.31M faces)")
    ap.add_argument("--cube", type=int, default=55, help="cube grid cells a side (55: 998K tets)")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--sweep", action="store_true", help="also time small meshes (the auto rule)")
    ap.add_argument("--device", default=None, help="OpenCL device (P:D or part of the name)")
    args = ap.parse_args(argv)

    # a cold build: nothing cached by PoCL or pyopencl (set before pyopencl is imported)
    cache = tempfile.TemporaryDirectory(prefix="meshparam-pocl-")
    os.environ["POCL_CACHE_DIR"] = cache.name
    os.environ["PYOPENCL_NO_CACHE"] = "1"
    try:
        run(args)
    finally:
        cache.cleanup()


def run(args):
    sys.path.insert(0, str(ROOT / "tests"))
    import numpy as np
    from conftest import icosphere
    from tetmeshes import cube_grid

    from meshparam.backends import describe, get_backend
    from meshparam.backends.gather import prepare_pattern
    from meshparam.backends.opencl_backend import KERNEL_FILES, OpenCLBackend
    from meshparam.solid.laplacian import TetLaplacianPattern
    from meshparam.surface.laplacian import LaplacianPattern

    np_b = get_backend("numpy")
    t = time.perf_counter()
    cl_b = OpenCLBackend(args.device)
    t_ctx = time.perf_counter() - t
    d = describe(cl_b)
    print(f"OpenCL device: {d['device']} ({d['device_type']}, {d['compute_units']} compute units), "
          f"{d['platform']}; float64 {d['float64']}")
    print(f"host: {os.cpu_count()} CPUs, NumPy {np.__version__}")

    t = time.perf_counter()
    cl_b.build()
    t_cold = time.perf_counter() - t
    t = time.perf_counter()
    OpenCLBackend(cl_b.device).build()  # new context: PoCL's on-disk cache
    t_warm = time.perf_counter() - t
    print(f"\nbuild (not counted below): context {t_ctx:.3f} s; all {len(set(KERNEL_FILES.values()))} "
          f"programs cold {t_cold:.3f} s, warm (PoCL cache) {t_warm:.3f} s")

    # ------------------------------------------------------------------ meshes
    V, F = icosphere(args.level)
    X = V + 0.2 * np.column_stack([np.sin(2 * V[:, 1]), np.cos(V[:, 2]), np.sin(V[:, 0])])
    Us = X / np.linalg.norm(X, axis=1, keepdims=True)
    Vt, T = cube_grid(args.cube)
    Ut = Vt + 0.05 * np.column_stack([np.sin(2 * Vt[:, 1]), np.cos(3 * Vt[:, 2]), np.sin(Vt[:, 0] * Vt[:, 1])])
    m, k = len(F), len(T)

    t = time.perf_counter()
    sp = LaplacianPattern(F, len(V))
    t_sp = time.perf_counter() - t
    t = time.perf_counter()
    tp = TetLaplacianPattern(T, len(Vt))
    t_tp = time.perf_counter() - t
    t = time.perf_counter()
    sprep = prepare_pattern(sp)
    t_sg = time.perf_counter() - t
    t = time.perf_counter()
    tprep = prepare_pattern(tp)
    t_tg = time.perf_counter() - t
    print(f"patterns (once per mesh, not counted): surface {t_sp:.2f} s + gather lists {t_sg:.2f} s "
          f"({sprep.nbytes / 2**20:.0f} MiB); tets {t_tp:.2f} s + gather lists {t_tg:.2f} s "
          f"({tprep.nbytes / 2**20:.0f} MiB)")

    first = {}
    for name, call in [
        ("face_areas", lambda: cl_b.face_areas(V, F)),
        ("face_cotangent_weights", lambda: cl_b.face_cotangent_weights(V, F)),
        ("face_stretch_weights", lambda: cl_b.face_stretch_weights(V, F, Us)),
        ("tet_volumes", lambda: cl_b.tet_volumes(Vt, T)),
        ("tet_cotangent_edge_weights", lambda: cl_b.tet_cotangent_edge_weights(Vt, T)),
        ("tet_stretch_edge_weights", lambda: cl_b.tet_stretch_edge_weights(Vt, T, Ut)),
        ("tet_stretch_factors", lambda: cl_b.tet_stretch_factors(Vt, T, Ut)),
        ("gather_signed_sums", lambda: cl_b.tet_stretch_laplacian_data(tp, Vt, T, Ut)),
    ]:
        t = time.perf_counter()
        call()
        first[name] = time.perf_counter() - t
    print("first call (PoCL specialises the kernel; gather lists uploaded): "
          + ", ".join(f"{n} {s:.3f} s" for n, s in first.items()))

    r = args.repeat
    ws = np_b.face_stretch_weights(V, F, Us)
    wt = np_b.tet_stretch_edge_weights(Vt, T, Ut)
    header(f"per kernel (icosphere level {args.level}: {m:,} faces; cube {args.cube}: {k:,} tets)")
    cases = [
        ("face_areas", m, "face_areas", (V, F)),
        ("face_cotangent_weights", m, "face_cotangent_weights", (V, F)),
        ("face_stretch_weights", m, "face_stretch_weights", (V, F, Us)),
        ("tet_volumes", k, "tet_volumes", (Vt, T)),
        ("tet_cotangent_edge_weights", k, "tet_cotangent_edge_weights", (Vt, T)),
        ("tet_stretch_edge_weights", k, "tet_stretch_edge_weights", (Vt, T, Ut)),
        ("tet_stretch_factors", k, "tet_stretch_factors", (Vt, T, Ut)),
        ("gather_signed_sums (surface)", m, "assemble_data", (sp, ws)),
        ("gather_signed_sums (tets, 2 stages)", k, "assemble_data", (tp, wt)),
    ]
    for label, n, method, a in cases:
        row(label, n, best(lambda: getattr(np_b, method)(*a), r), best(lambda: getattr(cl_b, method)(*a), r))

    header("one iteration: stretch weights + assembly into the CSC data")
    row("surface_stretch_laplacian_data", m, best(lambda: np_b.surface_stretch_laplacian_data(sp, V, F, Us), r),
        best(lambda: cl_b.surface_stretch_laplacian_data(sp, V, F, Us), r))
    row("tet_stretch_laplacian_data (VSEM)", k, best(lambda: np_b.tet_stretch_laplacian_data(tp, Vt, T, Ut), r),
        best(lambda: cl_b.tet_stretch_laplacian_data(tp, Vt, T, Ut), r))

    if args.sweep:
        header("sweep: one iteration (weights + assembly) by size")
        for level in (2, 3, 4, 5, 6):
            Vs, Fs = icosphere(level)
            Xs = Vs * (1.0 + 0.1 * Vs[:, [1]])
            p = LaplacianPattern(Fs, len(Vs))
            cl_b.surface_stretch_laplacian_data(p, Vs, Fs, Xs)
            row(f"surface, icosphere {level}", len(Fs),
                best(lambda: np_b.surface_stretch_laplacian_data(p, Vs, Fs, Xs), 3 * r),
                best(lambda: cl_b.surface_stretch_laplacian_data(p, Vs, Fs, Xs), 3 * r))
        for n in (3, 6, 12, 20, 30):
            Vc, Tc = cube_grid(n)
            Uc = Vc * (1.0 + 0.1 * Vc[:, [1]])
            p = TetLaplacianPattern(Tc, len(Vc))
            cl_b.tet_stretch_laplacian_data(p, Vc, Tc, Uc)
            row(f"tets, cube {n}", len(Tc), best(lambda: np_b.tet_stretch_laplacian_data(p, Vc, Tc, Uc), 3 * r),
                best(lambda: cl_b.tet_stretch_laplacian_data(p, Vc, Tc, Uc), 3 * r))


if __name__ == "__main__":
    main()

"""Benchmark of the ball maps (VSEM) on the shared tet meshes and structured cubes.

Each case runs in its own subprocess (peak RSS is its own). Prints tets, seconds of the map
(boundary map included), peak RSS, total volume distortion D (6.1), volume-ratio SD (6.2),
inverted tets and folded boundary faces.

    .venv/bin/python benchmarks/bench_ball.py                  # shared tet meshes + 10K-tet cubes
    .venv/bin/python benchmarks/bench_ball.py --cube 26        # add a 105K-tet deformed cube
    .venv/bin/python benchmarks/bench_ball.py --surfaces --methods paper,refined
                                                # + the dev surfaces, tetrahedralized once (fTetWild defaults)
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TET = ROOT.parent / "shared" / "meshes" / "tet"

CHILD = r"""
import json, resource, sys, time
import numpy as np
sys.path.insert(0, sys.argv[3])
from meshparam.maps.ball import ball_volume_preserving_map_result
from meshparam.solid.io import read_tet_mesh
src, method = sys.argv[1], sys.argv[2]
if src.startswith("cube:") or src.startswith("deformed:"):
    import tetmeshes
    kind, n = src.split(":")
    V, T = tetmeshes.cube_grid(int(n))
    V = V - 0.5
    if kind == "deformed":
        V = V + 0.08 * np.column_stack([np.sin(3 * V[:, 1]), np.sin(3 * V[:, 2]), np.sin(3 * V[:, 0])])
else:
    V, T = read_tet_mesh(src)
t = time.perf_counter()
res = ball_volume_preserving_map_result(V, T, method=method)
t_map = time.perf_counter() - t
m = res.metrics
print(json.dumps({"tets": int(len(T)), "vertices": int(len(V)), "map_s": t_map,
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "iterations": res.iterations, "timings": res.timings, **m}))
"""


#: Dev surfaces of ``--surfaces``.
SURFACES = ["knight_1k.off", "bumpy_sphere_2k.off", "spot.obj", "bunny_7k.off", "fandisk.obj", "max_planck_18k.obj",
            "david_head_21k.obj", "brain_25k.obj", "bimba_50k.obj"]


TETRAHEDRALIZE = r"""
import sys, time
from meshparam.surface.io import read_surface
from meshparam.solid.io import write_tet_mesh
from meshparam.solid.tetrahedralize import tetrahedralize
t = time.perf_counter()
V, T = tetrahedralize(*read_surface(sys.argv[1]))
write_tet_mesh(sys.argv[2], V, T)
print(f"# {sys.argv[1]}: fTetWild {len(T)} tets in {time.perf_counter() - t:.1f} s")
"""


def _tetrahedralized(names):
    """Tetrahedralize each surface once into a temporary .mesh file; return their paths.

    (In a subprocess of its own: a child forked from a parent that had grown would report the parent's
    peak RSS as its own.)
    """
    import tempfile

    folder = Path(tempfile.mkdtemp(prefix="bench_ball_"))
    paths = []
    for name in names:
        path = folder / (Path(name).stem + "_solid.mesh")
        out = subprocess.run([sys.executable, "-c", TETRAHEDRALIZE, str(TET.parent / name), str(path)],
                             capture_output=True, text=True, check=True)
        print(out.stdout.strip(), flush=True)
        paths.append(str(path))
    return paths


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cube", type=int, action="append", default=[], help="add cube grids of N^3 cells")
    ap.add_argument("--methods", default="paper,fast,refined,newton")
    ap.add_argument("--surfaces", nargs="*", default=None, metavar="NAME",
                    help="also the dev surfaces of ../shared/meshes (all of SURFACES when no NAME is given), each "
                         "tetrahedralized once with the defaults of 'meshparam tetrahedralize'")
    ap.add_argument("--only-surfaces", action="store_true", help="leave out the tet meshes and the cubes")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    cases = [] if args.only_surfaces else [str(TET / "spot_tet.mesh"), str(TET / "octopus_low_tet.mesh"),
                                           "cube:12", "deformed:12"]
    cases += [f"deformed:{n}" for n in args.cube]
    if args.surfaces is not None:
        cases += _tetrahedralized(args.surfaces or SURFACES)
    rows = []
    print(f"{'case':24s} {'method':8s} {'tets':>8s} {'map s':>7s} {'peak MB':>8s} {'D':>8s} "
          f"{'ratio SD':>9s} {'inv':>5s} {'bfold':>5s}")
    for case in cases:
        for method in args.methods.split(","):
            out = subprocess.run([sys.executable, "-c", CHILD, case, method, str(ROOT / "tests")],
                                 capture_output=True, text=True, check=True)
            row = json.loads(out.stdout.strip().splitlines()[-1])
            row.update(case=Path(case).name, method=method)
            rows.append(row)
            print(f"{row['case']:24s} {method:8s} {row['tets']:8d} {row['map_s']:7.2f} {row['peak_rss_mb']:8.0f} "
                  f"{row['total_volume_distortion']:8.4f} {row['volume_ratio_sd']:9.3g} {row['inverted_tets']:5d} "
                  f"{row['boundary_folded_faces']:5d}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()

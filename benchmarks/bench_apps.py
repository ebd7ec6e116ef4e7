"""Benchmark of the applications of Sec. 7: equal-volume octants and a hollow shell at capacity 0.63.

For each solid (the shared tet meshes, and dev surfaces tetrahedralized with fTetWild at the
defaults of ``meshparam tetrahedralize``), in its own subprocess (peak RSS is its own): the VSEM
map (refined), the balanced and the paper's plain octants (normalised volumes' SD, parts that are
closed surfaces), the shell (achieved capacity, thinnest wall, pymeshlab's self-intersection check)
and the seconds of each stage.

    .venv/bin/python benchmarks/bench_apps.py                     # spot_tet, octopus_low_tet
    .venv/bin/python benchmarks/bench_apps.py --surfaces          # + david_head_21k, max_planck_18k
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared" / "meshes"

CHILD = r"""
import json, resource, sys, time
import numpy as np
import pymeshlab
from meshparam.apps.hollow import hollow_shell
from meshparam.apps.partition import equal_volume_partition
from meshparam.cli.apps import surface_topology
from meshparam.maps.ball import ball_volume_preserving_map_result
from meshparam.solid.validation import validate_tet_mesh
src = sys.argv[1]
out = {}
t = time.perf_counter()
if src.endswith(".mesh"):
    from meshparam.solid.io import read_tet_mesh
    V, T = read_tet_mesh(src)
else:
    from meshparam.surface.io import read_surface
    from meshparam.solid.tetrahedralize import tetrahedralize
    V, T = tetrahedralize(*read_surface(src))
out["tetrahedralize_s"] = time.perf_counter() - t
T = validate_tet_mesh(V, T).T
t = time.perf_counter()
res = ball_volume_preserving_map_result(V, T)
out.update(tets=int(len(T)), map_s=time.perf_counter() - t, D=res.metrics["total_volume_distortion"],
           inverted=res.metrics["inverted_tets"])
U = res.U
for balance in (True, False):
    t = time.perf_counter()
    p = equal_volume_partition(V, T, U, balance=balance)
    key = "balanced" if balance else "plain"
    out[key] = {"s": time.perf_counter() - t, "sd": p.volume_sd, "sum": p.volume_total,
                "closed": sum(surface_topology(*s)["closed"] for s in p.surfaces),
                "min": float(p.volumes.min()), "max": float(p.volumes.max())}
t = time.perf_counter()
h = hollow_shell(V, T, U, capacity=0.63)
hs = time.perf_counter() - t
ms = pymeshlab.MeshSet()
ms.add_mesh(pymeshlab.Mesh(*h.shell))
ms.compute_selection_by_self_intersections_per_face()
top = surface_topology(*h.shell)
out["hollow"] = {"s": hs, "capacity": h.capacity, "min_thickness": h.min_thickness,
                 "median_thickness": h.thickness["median"], "self_intersecting": ms.current_mesh().selected_face_number(),
                 "closed": top["closed"], "components": top["components"]}
out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(out))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--surfaces", action="store_true", help="add tetrahedralized david_head_21k and max_planck_18k")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    cases = [SHARED / "tet" / "spot_tet.mesh", SHARED / "tet" / "octopus_low_tet.mesh"]
    if args.surfaces:
        cases += [SHARED / "david_head_21k.obj", SHARED / "max_planck_18k.obj"]
    rows = []
    print(f"{'solid':22s} {'tets':>7s} {'map s':>6s} {'D':>7s} {'inv':>4s} | {'octants s':>9s} {'SD bal':>8s} "
          f"{'SD plain':>8s} {'closed':>6s} | {'hollow s':>8s} {'capacity':>9s} {'min wall':>8s} {'self-x':>6s} "
          f"{'closed':>6s} | {'peak MB':>7s}")
    for case in cases:
        proc = subprocess.run([sys.executable, "-c", CHILD, str(case)], capture_output=True, text=True)
        if proc.returncode != 0:
            print(f"{case.name}: failed\n{proc.stderr[-2000:]}")
            continue
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        r["solid"] = case.name
        rows.append(r)
        b, p, h = r["balanced"], r["plain"], r["hollow"]
        print(f"{case.stem:22s} {r['tets']:7d} {r['map_s']:6.2f} {r['D']:7.4f} {r['inverted']:4d} | {b['s']:9.2f} "
              f"{b['sd']:8.1e} {p['sd']:8.1e} {b['closed']:4d}/8 | {h['s']:8.2f} {h['capacity']:9.6f} "
              f"{h['min_thickness']:8.3g} {h['self_intersecting']:6d} {str(h['closed']):>6s} | {r['peak_rss_mb']:7.0f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()

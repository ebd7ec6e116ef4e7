"""Benchmark of the sphere maps at 1x, 4x and 16x the faces of the same shape (issue 14, "resolution").

A dev mesh is subdivided by splitting every edge at its midpoint (libigl's ``upsample``: each level makes
every triangle four, the surface itself unchanged), and each level is mapped in its own subprocess
(so that the peak resident memory is its own). Prints per case: faces, the seconds of validation and
of the map (``MapResult.timings["total"]``) and the map's largest stages, peak RSS, angle distortion,
area-ratio SD and folds. The quality should not depend on the level; time and memory should grow about
linearly (the targets: a 1M-face surface in 5 s for CEM and 20 s for SEM, 4 GB).

    .venv/bin/python benchmarks/bench_resolution.py                       # bulldog_100k, levels 0 1 2
    .venv/bin/python benchmarks/bench_resolution.py lion_100k.obj --levels 0 1 --methods conformal
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"

CHILD = r"""
import json, resource, sys, time
import igl
import numpy as np
import meshparam as mp
from meshparam.surface.io import read_surface
from meshparam.surface.validation import validate_surface
path, level, method = sys.argv[1], int(sys.argv[2]), sys.argv[3]
V, F = read_surface(path)
if level:
    V, F = igl.upsample(V, F, number_of_subdivs=level)
    V, F = np.ascontiguousarray(V, dtype=np.float64), np.ascontiguousarray(F, dtype=np.int64)
t = time.perf_counter(); validate_surface(V, F, name=path); t_val = time.perf_counter() - t
fn = mp.spherical_conformal_map_result if method == "conformal" else mp.spherical_area_preserving_map_result
res = fn(V, F, validate=False)
stages = {k: round(v, 3) for k, v in sorted(res.timings.items(), key=lambda kv: -kv[1]) if k != "total"}
print(json.dumps({"faces": int(F.shape[0]), "vertices": int(V.shape[0]), "validate_s": t_val,
                  "map_s": res.timings["total"], "stages": dict(list(stages.items())[:4]),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, **res.metrics}))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mesh", nargs="?", default="bulldog_100k.obj")
    ap.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2], help="midpoint subdivisions")
    ap.add_argument("--methods", default="conformal,equiareal", help="comma list of conformal, equiareal")
    ap.add_argument("--json", help="also write all rows to this file")
    args = ap.parse_args(argv)
    rows = []
    print(f"{'mesh':18s} {'method':10s} {'level':>5s} {'faces':>8s} {'valid s':>7s} {'map s':>6s} {'peak MB':>8s} "
          f"{'angle°':>7s} {'areaSD':>8s} {'folds':>5s}  largest stages (s)")
    for method in args.methods.split(","):
        for level in args.levels:
            out = subprocess.run([sys.executable, "-c", CHILD, str(MESHES / args.mesh), str(level), method],
                                 capture_output=True, text=True)
            if out.returncode:
                print(f"{args.mesh:18s} {method:10s} {level:5d} failed: {out.stderr.strip().splitlines()[-1:]}")
                continue
            row = json.loads(out.stdout.strip().splitlines()[-1])
            row.update(mesh=args.mesh, method=method, level=level)
            rows.append(row)
            print(f"{args.mesh:18s} {method:10s} {level:5d} {row['faces']:8d} {row['validate_s']:7.2f} "
                  f"{row['map_s']:6.2f} {row['peak_rss_mb']:8.0f} {row['angle_distortion_mean_deg']:7.3f} "
                  f"{row['area_ratio_sd']:8.4f} {row['folded_faces']:5d}  {row['stages']}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()

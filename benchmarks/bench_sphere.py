"""Benchmark of the sphere maps on the shared dev meshes.

Each (mesh, method) runs in its own subprocess so that the peak resident memory is its own.
Prints one row per case: faces, seconds of the map (reading, validation and the distortion
measures excluded: ``MapResult.timings["total"]``) as the minimum and the median of ``--repeat``
runs after one warm-up run, the seconds of that fastest run spent in sparse Cholesky analyses and
factorizations and their number, peak RSS, angle distortion, area-ratio SD, folds.

This machine's speed varies between runs (the same 50K-vertex factorization takes 58-320 ms in a
tight loop), hence the minimum and the median.

    .venv/bin/python benchmarks/bench_sphere.py                 # all clean dev meshes
    .venv/bin/python benchmarks/bench_sphere.py lion_100k.obj --repeat 7 --json out.json
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"
CLEAN = ["knight_1k.off", "bumpy_sphere_2k.off", "spot.obj", "bunny_7k.off", "fandisk.obj",
         "max_planck_18k.obj", "david_head_21k.obj", "brain_25k.obj", "bimba_50k.obj",
         "bulldog_100k.obj", "lion_100k.obj"]

CHILD = r"""
import json, resource, sys, time
import meshparam as mp
from meshparam.surface.io import read_surface
from meshparam.surface.validation import validate_surface
path, method, repeat = sys.argv[1], sys.argv[2], int(sys.argv[3])
t = time.perf_counter(); V, F = read_surface(path); t_read = time.perf_counter() - t
t = time.perf_counter(); validate_surface(V, F, name=path); t_val = time.perf_counter() - t
fn = mp.spherical_conformal_map if method.startswith("conformal") else mp.spherical_area_preserving_map
from meshparam.maps.conformal import BEST_ANGLES
kw = ({} if method == "conformal" else BEST_ANGLES if method == "conformal-best"
      else {"method": method.split("-", 1)[1]})
fn(V, F, validate=False, **kw)  # warm-up run (imports, first-touch page faults)
result_fn = mp.spherical_conformal_map_result if method.startswith("conformal") else mp.spherical_area_preserving_map_result
runs = [result_fn(V, F, validate=False, **kw) for _ in range(repeat)]
times = sorted(r.timings["total"] for r in runs)
res = min(runs, key=lambda r: r.timings["total"])
print(json.dumps({"faces": int(F.shape[0]), "vertices": int(V.shape[0]), "read_s": t_read, "validate_s": t_val,
                  "map_s": times[0], "map_s_median": times[len(times) // 2], "map_s_all": times,
                  "factor_s": res.timings["factorization"], "factorizations": res.info["factorizations"],
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "iterations": res.iterations, "timings": res.timings, **res.metrics}))
"""


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("meshes", nargs="*", default=CLEAN)
    ap.add_argument("--methods", default="conformal,equiareal-refined",
                    help="comma list of conformal, conformal-best (--best-angles: intrinsic Delaunay "
                         "Laplacian, angle Möbius), equiareal-refined, equiareal-paper")
    ap.add_argument("--repeat", type=int, default=3, help="timed runs per case (after one warm-up run)")
    ap.add_argument("--json", help="also write all rows to this file")
    args = ap.parse_args(argv)
    rows = []
    print(f"{'mesh':22s} {'method':18s} {'faces':>7s} {'min s':>6s} {'med s':>6s} {'chol s':>6s} {'#f':>3s} "
          f"{'peak MB':>8s} {'angle°':>7s} {'areaSD':>8s} {'folds':>5s} {'its':>4s}")
    for name in args.meshes:
        for method in args.methods.split(","):
            out = subprocess.run([sys.executable, "-c", CHILD, str(MESHES / name), method, str(args.repeat)],
                                 capture_output=True, text=True, check=True)
            row = json.loads(out.stdout.strip().splitlines()[-1])
            row.update(mesh=name, method=method)
            rows.append(row)
            print(f"{name:22s} {method:18s} {row['faces']:7d} {row['map_s']:6.2f} {row['map_s_median']:6.2f} "
                  f"{row['factor_s']:6.2f} {row['factorizations']:3d} {row['peak_rss_mb']:8.0f} "
                  f"{row['angle_distortion_mean_deg']:7.3f} {row['area_ratio_sd']:8.4f} "
                  f"{row['folded_faces']:5d} {row['iterations']:4d}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()

"""Ball maps of TetGen solids of the surfaces that have no solid in ``corpus/tet``: solids of the kind the
corpus holds (and the hold-out sets are said to hold), on shapes nobody tuned the ball map for.

Each surface of ``../shared/meshes`` and ``corpus/`` (not ``bad_*``) whose ``<stem>_tet.mesh`` is not in
``corpus/tet`` is filled as the corpus MANIFEST says its solids were: Debian ``tetgen`` 1.5.0
``-pq1.5YQ`` (``-Y`` keeps the surface as the boundary), from an ``.off`` written at ``%.17g``. The
solids are cached in ``--cache`` (TetGen refuses self-intersecting surfaces: listed, not run). Each
solid then runs ``meshparam ball IN OUT --report R.json`` in its own process (``bench_corpus.run_case``:
exit code, wall seconds, peak RSS), and the table lists the worst rows first (exit code, then seconds)
with the cap tets (all four corners on the boundary), how many of them the boundary map inverts, and
the seconds of the stages that dominate (cap tets, untangling, barrier descent, Gauss-Newton, L-BFGS).

There are no peer figures for these solids: the columns show what a user meets (exit, time, D (6.1),
inverted tets), not a pass or fail against the authors.

    apt-get install -y tetgen
    .venv/bin/python benchmarks/bench_tetgen_solids.py --cache /tmp/tetgen_solids            # ~25 min
    .venv/bin/python benchmarks/bench_tetgen_solids.py --cache /tmp/tetgen_solids --only knight,homer
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_corpus import CORPUS, run_case, surfaces  # noqa: E402

STAGES = ("boundary_map", "cap_tets", "untangle", "polish", "gauss_newton", "lbfgs")


def tetgen_solid(surface: Path, cache: Path, tetgen: str) -> tuple[Path | None, str]:
    """``(<cache>/<stem>_tet.mesh, "")``, made once; ``(None, why)`` where TetGen fails."""
    import meshio

    from meshparam.solid.io import write_tet_mesh
    from meshparam.surface.io import read_surface, write_surface

    out = cache / f"{surface.stem}_tet.mesh"
    if out.exists():
        return out, ""
    work = cache / f"{surface.stem}_tetgen"
    work.mkdir(parents=True, exist_ok=True)
    off = work / f"{surface.stem}.off"
    write_surface(off, *read_surface(surface))  # OFF at %.17g, as the MANIFEST's conversion
    proc = subprocess.run([tetgen, "-pq1.5YQ", str(off)], cwd=work, capture_output=True, text=True, timeout=600)
    node, ele = work / f"{surface.stem}.1.node", work / f"{surface.stem}.1.ele"
    if proc.returncode != 0 or not (node.exists() and ele.exists()):
        shutil.rmtree(work, ignore_errors=True)
        why = (proc.stderr or proc.stdout).strip().splitlines()
        return None, f"tetgen exit {proc.returncode}: {why[-1] if why else ''}"
    solid = meshio.read(node, file_format="tetgen")  # reads the .ele beside it
    write_tet_mesh(out, solid.points, solid.cells_dict["tetra"])
    shutil.rmtree(work, ignore_errors=True)
    return out, ""


def row(name: str, solid: Path | None, why: str, res: dict | None) -> dict:
    r = {"solid": name, "exit": None, "tets": None, "wall_s": None, "peak_mb": None, "D": None, "inverted": None,
         "caps": None, "caps_inverted": None, "note": why}
    if res is None:
        return r
    rep = res["report"] or {}
    m = rep.get("metrics") or {}
    mp = rep.get("map") or {}
    caps = mp.get("cap_tets") or {}
    r.update(exit=res["exit"], tets=rep.get("n_tets"), wall_s=res["wall_s"], peak_mb=res["peak_mb"],
             D=m.get("total_volume_distortion"), inverted=m.get("inverted_tets"), caps=caps.get("cap_tets"),
             caps_inverted=caps.get("inverted_before"), note=" ".join(res["stderr"])[:160])
    for k in STAGES:
        r[k] = (mp.get("timings_s") or {}).get(k)  # seconds of the stage
    return r


def _f(v, spec):
    return "-" if v is None else format(v, spec)


def print_table(rows: list[dict]) -> None:
    def worst(r):
        return (r["exit"] == 0, -(r["wall_s"] or 0.0))

    print("| solid | tets | exit | wall s | peak MB | D (6.1) | inverted | cap tets (inverted by the boundary map) | "
          + " | ".join(f"{k} s" for k in STAGES) + " | note |")
    print("|" + "---|" * (9 + len(STAGES)))
    for r in sorted(rows, key=worst):
        caps = "-" if r["caps"] is None else f"{r['caps']} ({r['caps_inverted']})"
        stages = " | ".join(_f(r.get(k), ".1f") for k in STAGES)
        print(f"| {r['solid']} | {_f(r['tets'], 'd')} | {_f(r['exit'], 'd')} | {_f(r['wall_s'], '.1f')} | "
              f"{_f(r['peak_mb'], '.0f')} | {_f(r['D'], '.4f')} | {_f(r['inverted'], 'd')} | {caps} | {stages} | "
              f"{r['note']} |")
    ran = [r for r in rows if r["exit"] is not None]
    ok = [r for r in ran if r["exit"] == 0]
    print(f"\n{len(rows)} surfaces, {len(ran)} solids run, {len(ok)} exit 0, "
          f"{sum(1 for r in ran if r['exit'] == 3)} exit 3, {sum(1 for r in ran if r['exit'] not in (0, 3))} other; "
          f"wall seconds of the exit-0 runs: median {np.median([r['wall_s'] for r in ok]) if ok else 0:.1f}, "
          f"total {sum(r['wall_s'] for r in ran):.0f}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, required=True, help="folder for the TetGen solids (made once)")
    ap.add_argument("--only", help="comma-separated substrings of the surface names")
    ap.add_argument("--timeout", type=float, default=400.0, help="seconds per ball map")
    ap.add_argument("--json", type=Path, help="write the rows here")
    args = ap.parse_args(argv)
    tetgen = shutil.which("tetgen")
    if tetgen is None:
        print("bench_tetgen_solids: no 'tetgen' on PATH (Debian: apt-get install -y tetgen)", file=sys.stderr)
        return 2
    have = {p.name for p in (CORPUS / "tet").glob("*.mesh")}
    todo = [s for s in surfaces() if f"{s.stem}_tet.mesh" not in have]
    if args.only:
        keys = args.only.split(",")
        todo = [s for s in todo if any(k in s.name for k in keys)]
    args.cache.mkdir(parents=True, exist_ok=True)
    rows = []
    for s in todo:
        solid, why = tetgen_solid(s, args.cache, tetgen)
        res = run_case("ball", solid, "refined", args.timeout) if solid is not None else None
        r = row(f"{s.stem}_tet", solid, why, res)
        if res is not None and res["wall_s"] >= args.timeout:
            r["note"] = f"killed after {args.timeout:.0f} s"
        rows.append(r)
        print(f"{r['solid']}: exit {r['exit']}, {_f(r['wall_s'], '.1f')} s, D {_f(r['D'], '.4f')}, "
              f"inverted {_f(r['inverted'], 'd')} {r['note']}", flush=True)
    print()
    print_table(rows)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

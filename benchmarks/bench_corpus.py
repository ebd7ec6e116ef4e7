"""Every surface and solid of ``../shared/meshes`` and its ``corpus/`` through the ``meshparam`` CLI,
against the peers' figures in ``corpus/anchors.jsonl`` (FLASH, the authors' CEM, SEM and VSEM).

Each case runs ``meshparam sphere|ball IN OUT --report R.json`` in its own process (exit code, wall
time and peak RSS of that process alone, read with ``os.wait4``), and is judged by the criteria of
the robustness issue:

- conformal: exit 0, 0 folds, mean angle distortion <= 1.02 x the better of FLASH and the authors'
  CEM among those that are (nearly) fold-free (at most 0.5 % of the faces folded);
- equiareal: exit 0, 0 folds, area-ratio SD <= the authors' SEM, and the angle distortion within
  10 % of theirs unless our SD is at most half of theirs; SD <= 0.05 where the peer folds more than
  5 % of the faces (octopus, small intestines);
- ball: exit 0, 0 inverted tets, 0 folded boundary faces, D (6.1) <= 1/2 of the authors' VSEM.
  Their seconds were taken on a shared machine (the corpus MANIFEST): shown, not judged.

The table lists the worst rows first (the largest ratio of ours to the peer's figure), then the
totals. Dev meshes without anchors are run and checked for exit 0 and 0 folds only.

    .venv/bin/python benchmarks/bench_corpus.py                       # everything (about 10 min)
    .venv/bin/python benchmarks/bench_corpus.py --methods conformal --only human
    .venv/bin/python benchmarks/bench_corpus.py --no-solids --json corpus.json
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MESHES = ROOT.parent / "shared" / "meshes"
CORPUS = MESHES / "corpus"
SURFACE_EXT = (".obj", ".off", ".ply", ".stl")
#: a conformal peer whose map folds at most this fraction of the faces counts as (nearly) fold-free
NEARLY_FOLD_FREE = 0.005
#: the authors' SEM is the reference where it folds at most this fraction of the faces (it folds 0.5-1 %
#: of limbs and fins); where it folds more (octopus, small intestines) an SD of 0.05 is asked
SEM_USABLE = 0.05


def meshparam_command() -> list[str]:
    exe = Path(sys.executable).with_name("meshparam")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "meshparam"]


def load_anchors(path: Path = CORPUS / "anchors.jsonl") -> dict:
    anchors = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                rec = json.loads(line)
                anchors[(rec["mesh"], rec["peer"])] = rec
    return anchors


def surfaces() -> list[Path]:
    found = [p for p in sorted(CORPUS.iterdir()) if p.suffix in SURFACE_EXT]
    found += [p for p in sorted(MESHES.iterdir()) if p.suffix in SURFACE_EXT and not p.name.startswith("bad_")]
    return found


def solids() -> list[Path]:
    return sorted((CORPUS / "tet").glob("*.mesh")) + sorted((MESHES / "tet").glob("*.mesh"))


def run_case(kind: str, path: Path, method: str, timeout: float) -> dict:
    """Run one CLI call in its own process; return its exit code, seconds, peak RSS and report."""
    with tempfile.TemporaryDirectory(prefix="bench_corpus_") as tmp:
        out = Path(tmp) / ("map.ply" if kind == "sphere" else "map.mesh")
        report = Path(tmp) / "report.json"
        cmd = meshparam_command() + [kind, str(path), str(out), "--report", str(report), "--quiet"]
        if kind == "sphere":
            cmd += ["--method", method]
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        deadline = t + timeout
        while True:
            pid, status, usage = os.wait4(proc.pid, os.WNOHANG)
            if pid:
                break
            if time.perf_counter() > deadline:
                proc.kill()
                pid, status, usage = os.wait4(proc.pid, 0)
                break
            time.sleep(0.02)
        seconds = time.perf_counter() - t
        stderr = proc.stderr.read() if proc.stderr else ""
        proc.returncode = os.waitstatus_to_exitcode(status)
        rep = json.loads(report.read_text()) if report.exists() else None
    return {"exit": proc.returncode, "wall_s": seconds, "peak_mb": usage.ru_maxrss / 1024,
            "report": rep, "stderr": stderr.strip().splitlines()[-1:] if stderr.strip() else []}


def _peer(anchors, mesh, name, faces, figure, share=NEARLY_FOLD_FREE):
    """The peer's record where it is usable: its ``figure`` is finite and it folds at most ``share`` of the faces."""
    import math

    rec = anchors.get((mesh, name))
    if rec is None or not isinstance(rec.get(figure), (int, float)) or not math.isfinite(rec[figure]):
        return None
    return rec if rec.get("flips", 0) <= share * faces else None


def judge(kind: str, method: str, path: Path, res: dict, anchors: dict) -> dict:
    """The row of one case: our figures, the peer's, the ratio and pass/fail (see the module docstring)."""
    mesh = path.name
    rep = res["report"] or {}
    m = rep.get("metrics", {})
    row = {"mesh": mesh, "kind": kind, "method": method, "exit": res["exit"], "wall_s": round(res["wall_s"], 2),
           "peak_mb": round(res["peak_mb"]), "error": "" if res["exit"] == 0 else " ".join(res["stderr"])[:160]}
    if res["exit"] != 0:
        row.update(ok=False, ratio=float("inf"))
        return row
    if kind == "sphere":
        faces = rep["n_faces"]
        folds = m["folded_faces"]
        row.update(size=faces, folds=folds, ours_angle=m["angle_distortion_mean_deg"], ours_sd=m["area_ratio_sd"],
                   note=rep.get("map", {}).get("info", {}).get("note", ""))
        if method == "conformal":
            peers = [p for p in (_peer(anchors, mesh, "flash", faces, "angle_mean_deg"),
                                 _peer(anchors, mesh, "yueh_cem", faces, "angle_mean_deg")) if p]
            best = min((p["angle_mean_deg"] for p in peers), default=None)
            row.update(peer=best, ratio=(m["angle_distortion_mean_deg"] / best) if best else 0.0)
            row["ok"] = folds == 0 and (best is None or m["angle_distortion_mean_deg"] <= 1.02 * best)
        else:
            sem = anchors.get((mesh, "yueh_sem"))
            usable = _peer(anchors, mesh, "yueh_sem", faces, "area_ratio_sd", SEM_USABLE)
            if usable:
                sd_ok = m["area_ratio_sd"] <= usable["area_ratio_sd"]
                angle_ok = (m["angle_distortion_mean_deg"] <= 1.10 * usable["angle_mean_deg"]
                            or m["area_ratio_sd"] <= 0.5 * usable["area_ratio_sd"])
                row.update(peer=usable["area_ratio_sd"], peer_angle=usable["angle_mean_deg"],
                           ratio=m["area_ratio_sd"] / usable["area_ratio_sd"])
                row["ok"] = folds == 0 and sd_ok and angle_ok
            else:
                row.update(peer=None if sem is None else f"folds {sem['flips']}", ratio=m["area_ratio_sd"] / 0.05)
                row["ok"] = folds == 0 and (sem is None or m["area_ratio_sd"] <= 0.05)
    else:
        vsem = anchors.get((mesh, "yueh_vsem"))
        inv = m.get("inverted_tets", 0)
        folds = m.get("boundary_folded_faces", m.get("folded_boundary_faces", 0))
        D = m.get("total_volume_distortion")
        row.update(size=m.get("n_tets"), folds=folds, inverted=inv, ours_D=D)
        if vsem:
            row.update(peer=vsem["volume_distortion"], peer_s=vsem["seconds"],
                       ratio=D / (0.5 * vsem["volume_distortion"]))
            row["ok"] = inv == 0 and folds == 0 and D <= 0.5 * vsem["volume_distortion"]
        else:
            row.update(peer=None, ratio=0.0)
            row["ok"] = inv == 0 and folds == 0
    return row


def _fmt(v, spec=".4g"):
    if v is None or v == "":
        return "–"
    return format(v, spec) if isinstance(v, float) else str(v)


def print_table(rows: list[dict]):
    rows = sorted(rows, key=lambda r: (r["ok"], -r["ratio"]))
    print("| mesh | map | size | exit | s | peak MB | ours | peer | ours/peer | folds | inverted | pass |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if r["kind"] == "sphere":
            ours = r.get("ours_angle") if r["method"] == "conformal" else r.get("ours_sd")
            ours = None if ours is None else (f"{ours:.3f}°" if r["method"] == "conformal" else f"{ours:.4f}")
        else:
            ours = None if r.get("ours_D") is None else f"D {r['ours_D']:.4f}"
        peer = r.get("peer")
        peer = f"{peer:.4g}" if isinstance(peer, float) else peer
        print(f"| {r['mesh']} | {r['method']} | {_fmt(r.get('size'))} | {r['exit']} | {r['wall_s']:.2f} | "
              f"{r['peak_mb']} | {_fmt(ours)} | {_fmt(peer)} | {_fmt(r['ratio'], '.3f')} | {_fmt(r.get('folds'))} | "
              f"{_fmt(r.get('inverted'))} | {'pass' if r['ok'] else 'FAIL ' + r['error']} |")
    by = {}
    for r in rows:
        by.setdefault(r["method"], []).append(r)
    for method, rs in by.items():
        print(f"{method}: {sum(r['ok'] for r in rs)}/{len(rs)} pass, {sum(r['exit'] != 0 for r in rs)} non-zero exits, "
              f"{sum(r['wall_s'] for r in rs):.1f} s in all")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="conformal,equiareal,ball",
                    help="comma-separated: conformal, equiareal, ball")
    ap.add_argument("--only", default="", help="run only meshes whose file name contains this")
    ap.add_argument("--no-solids", action="store_true")
    ap.add_argument("--corpus-only", action="store_true", help="skip the dev meshes outside corpus/")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per case")
    ap.add_argument("--json", help="write the rows to this file")
    args = ap.parse_args(argv)
    if not CORPUS.exists():
        print(f"no corpus at {CORPUS}", file=sys.stderr)
        return 2
    anchors = load_anchors()
    methods = [m for m in args.methods.split(",") if m]
    cases = []
    for path in surfaces():
        if args.corpus_only and path.parent != CORPUS:
            continue
        cases += [("sphere", path, m) for m in methods if m in ("conformal", "equiareal")]
    if "ball" in methods and not args.no_solids:
        cases += [("ball", p, "ball") for p in solids() if not args.corpus_only or CORPUS in p.parents]
    cases = [c for c in cases if args.only in c[1].name]
    rows = []
    for kind, path, method in cases:
        res = run_case(kind, path, method, args.timeout)
        row = judge(kind, method, path, res, anchors)
        rows.append(row)
        print(f"{path.name:28s} {method:10s} exit {row['exit']} {row['wall_s']:7.2f} s {row['peak_mb']:6d} MB "
              f"ratio {_fmt(row['ratio'], '.3f'):>6s} {'pass' if row['ok'] else 'FAIL'} {row['error']}",
              file=sys.stderr, flush=True)
    print_table(rows)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())

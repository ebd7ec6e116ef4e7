"""``meshparam batch`` on the dev surfaces and ``corpus/``: 1 and 2 local workers, then a scheduler.

Prints, per run: workers, meshes, how many finished, wall seconds, meshes a minute, the speed-up over
one worker, the largest peak memory of one mesh's process (what a worker must hold), and the sum of the
per-mesh seconds. The ``--scheduler`` run starts ``dask scheduler`` and ``dask worker --nworkers 2`` as
separate processes on this machine and sends the same batch to them.

    .venv/bin/python benchmarks/bench_batch.py                  # sphere job, dev + corpus surfaces
    .venv/bin/python benchmarks/bench_batch.py --method equiareal --only dev
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from meshparam import batch
from meshparam.surface.io import SURFACE_FORMATS

MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


def surfaces(which: str) -> list[Path]:
    dev = sorted(p for p in MESHES.iterdir() if p.suffix in SURFACE_FORMATS)
    corpus = sorted(p for p in (MESHES / "corpus").iterdir() if p.suffix in SURFACE_FORMATS)
    return {"dev": dev, "corpus": corpus, "all": dev + corpus}[which]


def _dask(what: str) -> list[str]:
    exe = Path(sys.executable).with_name("dask")
    return [str(exe), what] if exe.exists() else [sys.executable, "-m", f"distributed.cli.dask_{what}"]


def one_run(label, inputs, options, *, workers=None, scheduler=None, timeout=None):
    out = Path(tempfile.mkdtemp(prefix="bench_batch_"))
    try:
        t = time.perf_counter()
        df = batch.run("sphere", inputs, out, workers=workers, scheduler=scheduler, timeout=timeout, options=options)
        wall = time.perf_counter() - t
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return {"run": label, "meshes": len(df), "ok": int((df["status"] == "ok").sum()),
            "failed": int((df["status"] != "ok").sum()), "wall_s": wall, "per_minute": 60 * len(df) / wall,
            "peak_mb": float(df["peak_mb"].max()), "mesh_seconds": float(df["seconds"].sum()),
            "statuses": df["status"].value_counts().to_dict()}


def with_scheduler(inputs, options, *, workers: int, timeout=None):
    folder = Path(tempfile.mkdtemp(prefix="bench_sched_"))
    sched_file = folder / "scheduler.json"
    procs = [subprocess.Popen(_dask("scheduler") + ["--scheduler-file", str(sched_file), "--port", "0", "--no-dashboard"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        while not sched_file.exists():
            time.sleep(0.1)
        address = json.loads(sched_file.read_text())["address"]
        procs.append(subprocess.Popen(_dask("worker") + ["--scheduler-file", str(sched_file), "--nworkers", str(workers),
                                                         "--nthreads", "1", "--no-dashboard"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        from distributed import Client

        with Client(address) as c:
            c.wait_for_workers(workers, timeout=120)
        return one_run(f"--scheduler ({workers} workers)", inputs, options, scheduler=address, timeout=timeout)
    finally:
        for p in reversed(procs):
            p.terminate()
            p.wait(timeout=30)
        shutil.rmtree(folder, ignore_errors=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=("dev", "corpus", "all"), default="all")
    ap.add_argument("--method", default="conformal")
    ap.add_argument("--workers", default="1,2", help="comma-separated local worker counts")
    ap.add_argument("--no-scheduler", action="store_true")
    ap.add_argument("--timeout", type=float, default=600.0)
    ap.add_argument("--json", help="write the rows here")
    args = ap.parse_args(argv)
    inputs = surfaces(args.only)
    options = ["--method", args.method]
    print(f"sphere --method {args.method}: {len(inputs)} surfaces ({args.only}), "
          f"{sum(p.stat().st_size for p in inputs) / 1e6:.0f} MB", flush=True)
    rows = []
    for w in [int(x) for x in args.workers.split(",")]:
        rows.append(one_run(f"LocalCluster {w} worker(s)", inputs, options, workers=w, timeout=args.timeout))
        print(rows[-1], flush=True)
    if not args.no_scheduler:
        rows.append(with_scheduler(inputs, options, workers=2, timeout=args.timeout))
        print(rows[-1], flush=True)
    base = rows[0]["wall_s"]
    print(f"\n{'run':28s} {'meshes':>6s} {'ok':>4s} {'failed':>6s} {'wall s':>8s} {'/min':>6s} {'speed-up':>8s} "
          f"{'peak MB':>8s} {'sum of mesh s':>13s}")
    for r in rows:
        print(f"{r['run']:28s} {r['meshes']:6d} {r['ok']:4d} {r['failed']:6d} {r['wall_s']:8.1f} {r['per_minute']:6.1f} "
              f"{base / r['wall_s']:8.2f} {r['peak_mb']:8.0f} {r['mesh_seconds']:13.1f}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

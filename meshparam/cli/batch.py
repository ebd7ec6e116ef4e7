"""``meshparam batch``: one job on many meshes, on Dask distributed (:mod:`meshparam.batch`)."""
from __future__ import annotations

from .common import UsageError

__all__ = ["add_subcommands"]


def add_subcommands(sub, *, parents) -> None:
    """Add ``batch`` to the ``meshparam`` subparsers."""
    from ..batch import JOBS, MANIFEST_FORMATS

    p = sub.add_parser(
        "batch", parents=parents, help="run one job on many meshes (Dask distributed), with a summary table",
        description="Run JOB on every mesh of IN... on Dask distributed: a LocalCluster of worker processes on "
                    "this machine, or the cluster of --scheduler. Outputs mirror the input tree under OUTDIR, "
                    "each with its JSON report; OUTDIR/summary.csv and summary.parquet hold one row per mesh "
                    "(status, exit code, error, sizes, seconds, peak memory, distortion measures). A bad mesh "
                    "is recorded and the batch goes on. Job options (e.g. --method equiareal) follow the "
                    "inputs.",
        epilog="exit codes: 0 every mesh mapped, 3 some meshes rejected or failed (see the summary), 1 a mesh "
               "met a bug, 2 usage error, 4 Dask unavailable or its scheduler unreachable")
    p.add_argument("job", metavar="JOB",
                   help=f"{', '.join(JOBS)}, or a pipeline file (.json, .toml) or shipped pipeline name")
    p.add_argument("inputs", metavar="IN", nargs="+",
                   help="mesh files, folders (searched recursively by extension), globs (quote them; ** "
                        f"allowed), or manifests ({', '.join(MANIFEST_FORMATS)}: one path a line, or a CSV "
                        "with a 'path' column)")
    p.add_argument("--out", required=True, metavar="OUTDIR", help="output folder (created if missing)")
    p.add_argument("--workers", type=int, metavar="N",
                   help="worker processes of the local cluster (default: the cores), one thread each")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="run on an existing Dask cluster, e.g. tcp://host:8786 (its workers must see IN and "
                        "OUTDIR at the same paths)")
    p.add_argument("--resume", action="store_true",
                   help="skip meshes whose input sha256 and job options match a finished row of "
                        "OUTDIR/summary")
    p.add_argument("--timeout", type=float, metavar="S",
                   help="seconds a mesh may run; past it it is killed and retried once, then recorded as failed")
    p.add_argument("--memory-limit", metavar="SIZE",
                   help="memory a mesh's processes may hold (e.g. 4GB); past it they are killed and the mesh "
                        "recorded as failed")
    p.set_defaults(handler=run_batch, command="batch", job_options=[])


def run_batch(args, console) -> int:
    """``meshparam batch``: plan, run, summarise; the exit code of :func:`meshparam.batch.exit_code`."""
    from .. import batch

    try:
        df = batch.run(args.job, args.inputs, args.out, workers=args.workers, scheduler=args.scheduler,
                       resume=args.resume, timeout=args.timeout, memory_limit=args.memory_limit,
                       progress=not console.quiet, options=args.job_options)
    except batch.BatchUsageError as exc:
        raise UsageError(str(exc)) from None
    except batch.BatchEngineError as exc:
        console.error(str(exc))
        return exc.exit_code
    except KeyboardInterrupt:
        console.error(f"interrupted: the meshes still running were stopped; {args.out}/summary.csv holds the "
                      "ones that finished (--resume goes on from there)")
        return 130
    counts = df["status"].value_counts().to_dict()
    summary = ", ".join(f"{n} {status}" for status, n in sorted(counts.items()))
    resumed = int(df["resumed"].fillna(False).astype(bool).sum()) if "resumed" in df else 0
    console.progress(f"batch: {len(df)} meshes: {summary}" + (f" ({resumed} from before)" if resumed else "") +
                     f"; summary in {args.out}/summary.csv and summary.parquet")
    return batch.exit_code(df)

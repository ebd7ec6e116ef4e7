"""Many meshes: one ``meshparam`` job per mesh on Dask distributed, one summary table.

:func:`run` maps every input (files, folders, globs, manifests) with one job (``sphere``, ``ball``,
``partition``, ``hollow`` or a pipeline file) on a Dask cluster: a :class:`distributed.LocalCluster`
of worker processes on this machine, or the cluster of a running scheduler. Each mesh is one task;
the task runs the ``meshparam`` command in a child process (BLAS and OpenCL at one thread), so a
mesh past its time or memory bound is killed without taking the worker with it, and its exit code is
the command line's (0 ok, 2 usage, 3 rejected, 4 backend unavailable, 1 a bug). Only paths and the
small per-mesh rows pass through the scheduler; inputs and outputs are on storage every worker sees.

Outputs mirror the input tree under ``OUTDIR``; ``OUTDIR/summary.csv`` and ``summary.parquet`` hold one
row per mesh (:data:`CORE_COLUMNS`, then the distortion measures of the mesh's report) and are
rewritten atomically as results arrive.
"""
from __future__ import annotations

import contextlib
import logging
import os
import sys
import threading
import time
from pathlib import Path

from .child import RUNNING_DIR, _remove_empty_folders, run_mesh
from .errors import BatchEngineError, BatchUsageError
from .inputs import MANIFEST_FORMATS, collect_inputs, file_sha256, inside, parse_size
from .jobs import JOBS, Job, make_job, option_flags
from .summary import CORE_COLUMNS, _finished_rows, exit_code, summary_frame, write_summary

__all__ = ["run", "BatchUsageError", "BatchEngineError", "CORE_COLUMNS", "collect_inputs", "exit_code",
           "parse_size", "JOBS", "make_job", "option_flags", "file_sha256", "run_mesh", "summary_frame",
           "write_summary", "RUNNING_DIR", "MANIFEST_FORMATS"]


#: How long a client waits for ``--scheduler`` to answer.
SCHEDULER_TIMEOUT = "10s"
#: Seconds between two rewrites of the summary while results arrive.
SUMMARY_INTERVAL = 1.0


def default_workers() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


@contextlib.contextmanager
def _client(client, scheduler, workers):
    """(client, dashboard link or None): the client given, one of ``scheduler``'s cluster, or of a new
    LocalCluster."""
    if client is not None:
        yield client, None
        return
    try:
        import dask
        from distributed import Client, LocalCluster
    except ImportError as exc:
        raise BatchEngineError(f"Dask distributed is not installed ({exc}); pip install 'dask[distributed]'") from None
    if scheduler is not None:
        try:
            c = Client(scheduler, timeout=SCHEDULER_TIMEOUT)
        except (OSError, TimeoutError, AssertionError) as exc:
            # distributed's handshake can fail on a bare assertion when the connection drops mid-way
            # (dask/distributed#3412): the scheduler is as unreachable as on a timeout
            raise BatchEngineError(f"--scheduler {scheduler!r}: cannot reach it ({exc!r})") from None
        except (ValueError, TypeError) as exc:
            raise BatchUsageError(f"--scheduler {scheduler!r}: not a scheduler address such as "
                                  f"tcp://host:8786 ({exc})") from None
        try:
            yield c, getattr(c, "dashboard_link", None)
        finally:
            c.close()
        return
    dashboard = None
    with contextlib.suppress(ImportError):
        import bokeh  # noqa: F401 - the dashboard needs it

        dashboard = True
    # a mesh whose worker dies is retried once (DESIGN.md section 7)
    with dask.config.set({"distributed.scheduler.allowed-failures": 1}):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, memory_limit=0,
                               dashboard_address=":0", silence_logs=logging.ERROR)
        try:
            c = Client(cluster)
            try:
                yield c, (c.dashboard_link if dashboard else None)
            finally:
                c.close()
        finally:
            cluster.close()


def _plan(job: Job, inputs, outdir: Path, *, timeout, memory_limit):
    files = collect_inputs(inputs, job.extensions, skip=outdir)
    if not files:
        raise BatchUsageError("no input meshes")
    tasks, owners = [], {}
    root = outdir.resolve()
    for i, (src, rel) in enumerate(files):
        out_rel, report_rel = job.targets(rel)
        for target in [out_rel, report_rel] + job.extra_targets(rel) if not job.folder_output else [out_rel]:
            key = str(target).lower()
            if key in owners:
                raise BatchUsageError(f"{str(src)!r} and {str(owners[key])!r} would both write "
                                      f"{str(outdir / target)!r}; rename one or batch them separately")
            owners[key] = src
        out, report = outdir / out_rel, outdir / report_rel
        if not inside(out, root) or not inside(report, root):
            raise BatchUsageError(f"{str(src)!r}: its output {str(out)!r} resolves outside --out {str(outdir)!r}")
        tasks.append({"index": i, "input": str(src.resolve()), "relative": str(rel), "output": str(out),
                      "report": str(report), "job": job.name, "signature": job.signature(),
                      "folder_output": job.folder_output, "argv": job.argv(src.resolve(), out, report),
                      "timeout": timeout, "memory_limit": memory_limit, "outdir": str(outdir)})
    return tasks


def run(job, inputs, out, client=None, *, workers: int | None = None, scheduler: str | None = None,
        resume: bool = False, timeout: float | None = None, memory_limit=None, progress: bool = False,
        options=(), **job_options):
    """Run ``job`` on every mesh of ``inputs``; write the outputs and the summary under ``out``.

    Parameters
    ----------
    job : str
        ``"sphere"``, ``"ball"``, ``"partition"``, ``"hollow"``, a pipeline file (``.json``, ``.toml``)
        or the name of a shipped pipeline.
    inputs : list of str or Path
        Files, folders (searched recursively by extension), globs, or manifests (see
        :func:`collect_inputs`).
    out : str or Path
        OUTDIR (created): the outputs mirror the input tree below it; ``summary.csv``,
        ``summary.parquet``.
    client : distributed.Client, optional
        Run on this client's cluster; else on ``scheduler``'s, else on a new LocalCluster of ``workers``
        worker processes (default: the cores), one thread each.
    resume : bool
        Skip meshes whose input sha256 and job options match a finished (``ok``) row of the summary
        already in ``out``.
    timeout : float, optional
        Seconds a mesh may run; past it its process is killed, and the mesh retried once.
    memory_limit : int or str, optional
        Bytes (or ``"2GB"``) a mesh's processes may hold; past it they are killed (not retried).
    progress : bool
        A tqdm bar on stderr (a terminal), else one line per mesh.
    options : sequence of str
        The job's command-line options (``["--method", "equiareal"]``); or give them as keywords
        (``method="equiareal"``).

    Returns
    -------
    pandas.DataFrame
        The summary, one row per mesh, in input order (:data:`CORE_COLUMNS`, then the measures).

    Examples
    --------
    >>> df = run("sphere", ["meshes/"], "maps/", method="equiareal")  # doctest: +SKIP
    >>> df[["relative", "status", "area_ratio_sd"]]                   # doctest: +SKIP
    """
    spec = make_job(job, list(options) + option_flags(job_options))
    # absolute: the workers (of another machine's scheduler, too) start in folders of their own
    outdir = Path(out).expanduser().resolve()
    if outdir.exists() and not outdir.is_dir():
        raise BatchUsageError(f"--out {str(out)!r} is a file, expected a folder")
    limit = parse_size(memory_limit) if memory_limit is not None else None
    if timeout is not None and not timeout > 0:
        raise BatchUsageError(f"--timeout {timeout!r}: must be positive")
    if workers is not None and workers < 1:
        raise BatchUsageError(f"--workers {workers}: must be at least 1")
    tasks = _plan(spec, inputs, outdir, timeout=timeout, memory_limit=limit)
    created = _make_outdir(outdir, out)
    rows: list = [None] * len(tasks)
    todo = _resume(tasks, rows, outdir) if resume else tasks
    running_dir = outdir / RUNNING_DIR
    running_dir.mkdir(exist_ok=True)
    cancel = running_dir / "cancel"
    with contextlib.suppress(OSError):
        cancel.unlink()
    for task in todo:
        task["running_dir"] = str(running_dir)
        task["cancel"] = str(cancel)
        task["retried_by_us"] = client is None and scheduler is None
    reporter = _Progress(len(tasks), len(tasks) - len(todo), enabled=progress)
    last_write = [0.0]

    def record(task, row):
        row.setdefault("resumed", False)
        rows[task["index"]] = row
        reporter.update(task, row)
        if time.perf_counter() - last_write[0] > SUMMARY_INTERVAL:
            write_summary(summary_frame([r for r in rows if r is not None]), outdir)
            last_write[0] = time.perf_counter()

    try:
        if todo:
            with _client(client, scheduler, workers or default_workers()) as (c, link):
                reporter.dashboard(link)
                try:
                    _submit_all(c, todo, record)
                except BaseException:
                    # interrupted: tasks not started are cancelled, running ones see the cancel file (on the
                    # storage every worker sees) and kill their mesh's processes
                    with contextlib.suppress(OSError):
                        cancel.touch()
                    _wait_for_running(running_dir)
                    raise
    finally:
        reporter.close()
        _finish(tasks, rows, outdir, running_dir, created)
    return summary_frame(rows)


def _make_outdir(outdir: Path, out) -> bool:
    """Create OUTDIR (usage errors where it cannot be written); whether it was created."""
    from ..atomic import writable_folder_error

    why = writable_folder_error(outdir)
    if why is not None:
        raise BatchUsageError(f"--out {str(out)!r} cannot be written: {why}")
    created = not outdir.exists()
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BatchUsageError(f"--out {str(out)!r} cannot be created: {exc.strerror or exc}") from None
    return created


def _resume(tasks, rows: list, outdir: Path) -> list:
    """The tasks still to run: a finished row of the summary in OUTDIR with the same input sha256, job
    options and output is kept in ``rows`` (marked ``resumed``) instead."""
    done = _finished_rows(outdir)
    todo = []
    for task in tasks:
        old = done.get(task["input"])
        if (old is not None and old.get("options") == task["signature"] and
                old.get("output") == task["output"] and Path(task["output"]).exists() and
                old.get("sha256") == file_sha256(task["input"])):
            rows[task["index"]] = dict(old, resumed=True)
        else:
            todo.append(task)
    return todo


def _finish(tasks, rows: list, outdir: Path, running_dir: Path, created: bool) -> None:
    """The summary written; the folders of meshes that wrote nothing, the cancel file, the running
    marks' folder and an OUTDIR where nothing ran removed."""
    done_rows = [r for r in rows if r is not None]
    for task, row in zip(tasks, rows):  # every task is done here
        if row is not None and row.get("status") != "ok":
            out = Path(task["output"])
            _remove_empty_folders(out if task["folder_output"] else out.parent, outdir)
    if done_rows:
        write_summary(summary_frame(done_rows), outdir)
    with contextlib.suppress(OSError):
        (running_dir / "cancel").unlink()
    with contextlib.suppress(OSError):
        running_dir.rmdir()
    if created and not done_rows:  # nothing ran (the scheduler unreachable): leave no empty OUTDIR
        with contextlib.suppress(OSError):
            outdir.rmdir()


def _wait_for_running(running_dir: Path, seconds: float = 10.0) -> None:
    """Wait (at most ``seconds``) until no mesh is marked running in ``running_dir``."""
    deadline = time.perf_counter() + seconds
    while time.perf_counter() < deadline:
        if not any(p.suffix == ".json" for p in running_dir.iterdir()) if running_dir.is_dir() else True:
            return
        time.sleep(0.1)


def _submit_all(client, tasks, record) -> None:
    from distributed import as_completed

    token = f"{os.getpid()}-{time.time_ns()}"
    # the largest inputs first (their own priority): a big mesh started last would leave the other workers idle
    futures = {client.submit(run_mesh, task, key=f"meshparam-{task['job']}-{task['index']}-{token}", pure=False,
                             priority=_size(task["input"])): task
               for task in tasks}
    for future in as_completed(futures):
        task = futures[future]
        if future.status == "finished":
            row = future.result()
        else:
            exc = future.exception()
            name = type(exc).__name__
            status = "worker_died" if name == "KilledWorker" else "bug"
            ours = task.get("retried_by_us")
            row = {"input": task["input"], "relative": task["relative"], "output": task["output"],
                   "report": task["report"], "job": task["job"], "options": task["signature"], "status": status,
                   "attempts": (2 if ours else None) if status == "worker_died" else 1,
                   "error": (("its worker died twice (retried once)" if ours else
                              "its worker died as often as the scheduler's allowed-failures allow")
                             if status == "worker_died" else f"task failed: {name}: {exc}")}
            with contextlib.suppress(OSError):
                row["sha256"] = file_sha256(task["input"])
        record(task, row)
        future.release()


def _size(path) -> int:
    try:
        return os.path.getsize(path)
    except OSError:
        return 0


class _Progress:
    """A tqdm bar on a terminal, one line per mesh otherwise, nothing when disabled."""

    def __init__(self, total: int, skipped: int, *, enabled: bool):
        self.enabled = enabled
        self.failed = 0
        self.done = skipped
        self.total = total
        self.bar = None
        self._lock = threading.Lock()
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, initial=skipped, unit="mesh", file=sys.stderr, dynamic_ncols=True)
        elif enabled and skipped:
            print(f"meshparam: batch: {skipped} of {total} meshes finished before (--resume)", file=sys.stderr)

    def dashboard(self, link) -> None:
        if self.enabled and link:
            print(f"meshparam: batch: Dask dashboard at {link}", file=sys.stderr, flush=True)

    def update(self, task, row) -> None:
        with self._lock:
            self.done += 1
            self.failed += row.get("status") != "ok"
            if self.bar is not None:
                self.bar.set_postfix(failed=self.failed, refresh=False)
                self.bar.update(1)
            elif self.enabled:
                what = row.get("status")
                if what != "ok" and row.get("error"):
                    what += f": {row['error']}"
                seconds = row.get("seconds")
                took = f" {seconds:.1f} s" if isinstance(seconds, float) else ""
                print(f"meshparam: batch: [{self.done}/{self.total}] {task['relative']}{took} {what}",
                      file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()

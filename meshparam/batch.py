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
import csv
import glob
import hashlib
import io
import json
import logging
import math
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

from .atomic import write_atomic
from .io import SURFACE_FORMATS
from .tetio import TET_FORMATS

__all__ = ["run", "BatchUsageError", "BatchEngineError", "CORE_COLUMNS", "collect_inputs", "exit_code",
           "parse_size", "JOBS"]

log = logging.getLogger(__name__)

#: The jobs besides a pipeline file, and the input extensions each takes.
JOBS = {
    "sphere": SURFACE_FORMATS,
    "ball": TET_FORMATS + SURFACE_FORMATS,
    "partition": TET_FORMATS + SURFACE_FORMATS,
    "hollow": TET_FORMATS + SURFACE_FORMATS,
}
#: Extensions of a manifest: one path a line (``.txt``, ``.lst``) or a CSV with a ``path`` column.
MANIFEST_FORMATS = (".txt", ".lst", ".csv")
#: Job options that name files: the batch names every output itself, inside OUTDIR.
PATH_OPTIONS = {"report": "--report", "picture": "--picture", "histogram": "--histogram",
                "cavity": "--cavity", "shell_tets": "--shell-tets", "map": "--map"}
#: Columns every summary has, in this order (the report's measures follow, sorted).
CORE_COLUMNS = {
    "input": "string", "relative": "string", "output": "string", "report": "string", "sha256": "string",
    "job": "string", "options": "string", "status": "string", "exit_code": "Int64", "error": "string",
    "attempts": "Int64", "n_vertices": "Int64", "n_faces": "Int64", "n_tets": "Int64",
    "seconds": "float64", "map_seconds": "float64", "peak_mb": "float64", "worker": "string",
}
#: Statuses of a row, by the child's exit code (others: timeout, memory_limit, crashed, worker_died).
EXIT_STATUS = {0: "ok", 1: "bug", 2: "usage_error", 3: "rejected", 4: "backend_unavailable", 130: "interrupted"}
#: Statuses that are retried once (a second attempt may finish: a busy machine, a worker killed).
RETRIED = ("timeout", "crashed")
#: How long a client waits for ``--scheduler`` to answer.
SCHEDULER_TIMEOUT = "10s"
#: Seconds between two rewrites of the summary while results arrive.
SUMMARY_INTERVAL = 1.0
#: Hidden folder of OUTDIR holding one file per mesh in progress (its worker's and child's PIDs).
RUNNING_DIR = ".meshparam-batch"
#: Environment of the child processes: one BLAS / OpenMP / PoCL thread each (DESIGN.md section 7).
CHILD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
             "POCL_MAX_PTHREAD_COUNT": "1", "POCL_CPU_MAX_CU_COUNT": "1"}


class BatchUsageError(ValueError):
    """A batch that cannot start: no inputs, an unknown job, a bad option, colliding outputs (exit 2)."""

    exit_code = 2


class BatchEngineError(RuntimeError):
    """The Dask engine is missing or its scheduler cannot be reached (exit 4)."""

    exit_code = 4


# --------------------------------------------------------------------------------------------------
# the job
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Job:
    """One job: the ``meshparam`` subcommand, its options, and how outputs are named."""

    name: str  # sphere, ball, partition, hollow, or run (a pipeline)
    options: tuple = ()
    pipeline: str | None = None

    @property
    def extensions(self) -> tuple:
        return JOBS.get(self.name, TET_FORMATS + SURFACE_FORMATS)

    @property
    def folder_output(self) -> bool:
        return self.name in ("partition", "run")

    pipeline_sha256: str | None = None

    def signature(self) -> str:
        """The job as one string: what ``--resume`` compares besides the input's hash (a pipeline by its
        path and its content's sha256)."""
        head = [self.name] + ([self.pipeline] if self.pipeline else [])
        if self.pipeline_sha256:
            head.append(f"sha256:{self.pipeline_sha256}")
        return shlex.join(head + list(self.options))

    def extra_targets(self, rel: PurePosixPath) -> list[PurePosixPath]:
        """Files besides output and report: ``ball`` on a surface writes its solid beside the map."""
        if self.name == "ball" and rel.suffix.lower() in SURFACE_FORMATS:
            out = self.targets(rel)[0]
            return [out.with_name(f"{out.stem}_solid{out.suffix}")]
        return []

    def targets(self, rel: PurePosixPath) -> tuple[PurePosixPath, PurePosixPath]:
        """(output, report) of the input ``rel``, relative to OUTDIR."""
        stem = rel.with_suffix("")
        if self.folder_output:
            return stem, stem / ("pipeline_report.json" if self.name == "run" else "report.json")
        if self.name == "sphere":
            # STL keeps no vertex rows and stores float32: the map goes to PLY (exact, same rows)
            out = rel.with_suffix(".ply") if rel.suffix.lower() == ".stl" else rel
        elif self.name == "ball":
            out = rel.with_suffix(".vtu")
        else:
            out = rel.with_suffix(".stl")
        return out, stem.with_name(stem.name + ".json")

    def argv(self, src: Path, out: Path, report: Path) -> list[str]:
        """The ``meshparam`` arguments that run this job on one mesh."""
        if self.name == "run":
            return ["run", self.pipeline, str(src), str(out), "-q", *self.options]
        argv = [self.name, str(src), str(out), "-q", *self.options]
        if self.name != "partition":  # partition writes OUTDIR/report.json itself
            argv += ["--report", str(report)]
        return argv


def make_job(job: str, options=()) -> Job:
    """The :class:`Job` of ``job`` (a job name, a pipeline file, or a shipped pipeline's name) and its
    command-line ``options``, checked by the job's own parser; :class:`BatchUsageError` otherwise."""
    options = tuple(str(o) for o in options)
    if job in JOBS:
        spec = Job(job, options)
    else:
        from .filters.pipeline import shipped_pipelines

        path = Path(job)
        if path.suffix.lower() in (".json", ".toml") and path.is_file():
            spec = Job("run", options, str(path.resolve()), file_sha256(path))
        elif job in shipped_pipelines():
            spec = Job("run", options, job, file_sha256(shipped_pipelines()[job]))
        else:
            raise BatchUsageError(f"JOB {job!r}: not one of {', '.join(JOBS)}, a pipeline file (.json, .toml) "
                                  "or a shipped pipeline")
    _check_options(spec)
    return spec


def _check_options(spec: Job) -> None:
    from .cli import build_parser

    probe = ["in.obj", "out.obj"] if spec.name != "run" else [spec.pipeline, "in.obj", "out"]
    err = io.StringIO()
    with contextlib.redirect_stderr(err):
        try:
            args = build_parser().parse_args([spec.name, *probe, *spec.options])
        except SystemExit:
            lines = [ln for ln in err.getvalue().splitlines() if "error:" in ln]
            why = lines[-1].split("error:", 1)[1].strip() if lines else "invalid"
            raise BatchUsageError(f"job options {shlex.join(spec.options)!r}: {why}") from None
    for dest, flag in PATH_OPTIONS.items():
        if isinstance(getattr(args, dest, None), str):  # (partition's ``picture`` is a switch)
            raise BatchUsageError(f"job option {flag} names a file: a batch names every output itself "
                                  "(outputs and reports under --out)")


def option_flags(options: dict) -> list[str]:
    """Job options given as keywords (``method="equiareal"``, ``best_angles=True``) as command-line flags."""
    flags = []
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        if value is None or value is False:
            if value is False:
                flags.append("--no-" + key.replace("_", "-"))
            continue
        if value is True:
            flags.append(flag)
        elif isinstance(value, (list, tuple)):
            for v in value:
                flags += [flag, str(v)]
        else:
            flags += [flag, str(value)]
    return flags


# --------------------------------------------------------------------------------------------------
# inputs
# --------------------------------------------------------------------------------------------------
def _inside(path: Path, folder: Path) -> bool:
    try:
        path.resolve().relative_to(folder.resolve())
        return True
    except ValueError:
        return False


def _walk(folder: Path, extensions, skip: Path | None):
    """Files under ``folder`` with one of ``extensions`` (hidden files and ``skip`` left out), sorted."""
    found = []
    for root, dirs, files in os.walk(folder):
        rootp = Path(root)
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and not (skip and _inside(rootp / d, skip)))
        found += [rootp / f for f in sorted(files) if not f.startswith(".") and Path(f).suffix.lower() in extensions]
    return found


def _manifest_entries(path: Path) -> list[tuple[str, int]]:
    """(path as written, line number) of a manifest: one path a line, or a CSV's ``path`` column."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise BatchUsageError(f"manifest {str(path)!r}: unreadable ({exc})") from None
    if path.suffix.lower() == ".csv":
        reader = csv.DictReader(io.StringIO(text))
        if not reader.fieldnames or "path" not in [f.strip() for f in reader.fieldnames]:
            raise BatchUsageError(f"manifest {str(path)!r}: no 'path' column (columns: {reader.fieldnames})")
        key = [f for f in reader.fieldnames if f.strip() == "path"][0]
        return [((row.get(key) or "").strip(), i + 2) for i, row in enumerate(reader) if (row.get(key) or "").strip()]
    return [(ln.strip(), i + 1) for i, ln in enumerate(text.splitlines())
            if ln.strip() and not ln.strip().startswith("#")]


def _safe_relative(text: str) -> PurePosixPath | None:
    p = PurePosixPath(text.replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts or not p.parts:
        return None
    return p


def _glob_root(pattern: str) -> Path:
    parts = Path(pattern).parts
    lead = []
    for part in parts:
        if glob.has_magic(part):
            break
        lead.append(part)
    return Path(*lead) if lead else Path(".")


def collect_inputs(inputs, extensions, *, skip: Path | None = None) -> list[tuple[Path, PurePosixPath]]:
    """Every mesh named by ``inputs``: (path, path relative to its root) pairs, in the order given.

    An input is a file, a folder (searched recursively for ``extensions``), a glob (``**`` allowed), or
    a manifest (:data:`MANIFEST_FORMATS`; relative entries are relative to the manifest's folder). A
    folder's or a glob's files keep their path below it; a file or a manifest entry its name (or the
    entry's relative path). ``skip`` (OUTDIR) is never searched. :class:`BatchUsageError` for an input
    that names nothing, a manifest entry that does not exist, or two meshes that would share an output.
    """
    found: list[tuple[Path, PurePosixPath]] = []
    for arg in inputs:
        arg = str(arg)
        path = Path(arg)
        if path.is_dir():
            files = _walk(path, extensions, skip)
            if not files:
                raise BatchUsageError(f"IN {arg!r}: a folder with no {', '.join(extensions)} file")
            found += [(f, PurePosixPath(f.relative_to(path).as_posix())) for f in files]
        elif path.is_file() and path.suffix.lower() in MANIFEST_FORMATS:
            for entry, line in _manifest_entries(path):
                p = Path(entry) if Path(entry).is_absolute() else path.parent / entry
                if not p.is_file():
                    raise BatchUsageError(f"manifest {arg!r} line {line}: {entry!r} is not a file")
                found.append((p, _safe_relative(entry) or PurePosixPath(p.name)))
        elif path.is_file():
            if path.suffix.lower() not in extensions:
                raise BatchUsageError(f"IN {arg!r}: extension {path.suffix!r} is not one of {', '.join(extensions)}")
            found.append((path, PurePosixPath(path.name)))
        elif glob.has_magic(arg):
            root = _glob_root(arg)
            files = []
            for match in sorted(glob.glob(arg, recursive=True)):
                m = Path(match)
                if skip is not None and _inside(m, skip):
                    continue
                if m.is_dir():
                    files += _walk(m, extensions, skip)
                elif m.suffix.lower() in extensions and not m.name.startswith("."):
                    files.append(m)
            if not files:
                raise BatchUsageError(f"IN {arg!r}: the pattern matches no {', '.join(extensions)} file")
            found += [(f, PurePosixPath(f.relative_to(root).as_posix())) for f in files]
        else:
            raise BatchUsageError(f"IN {arg!r}: no such file, folder or matching pattern")
    unique, seen = [], set()
    for p, rel in found:
        key = p.resolve()
        if key not in seen:
            seen.add(key)
            unique.append((p, rel))
    return unique


def parse_size(text) -> int:
    """Bytes of a size such as ``2GB``, ``500MB``, ``1.5GiB`` or ``1000000`` (bytes)."""
    if isinstance(text, (int, float)):
        return int(text)
    s = str(text).strip().upper().replace(" ", "")
    units = {"KIB": 2**10, "MIB": 2**20, "GIB": 2**30, "TIB": 2**40, "KB": 10**3, "MB": 10**6, "GB": 10**9,
             "TB": 10**12, "K": 2**10, "M": 2**20, "G": 2**30, "B": 1}
    for unit, factor in units.items():
        if s.endswith(unit):
            number = s[: -len(unit)]
            break
    else:
        number, factor = s, 1
    try:
        value = float(number)
    except ValueError:
        raise BatchUsageError(f"--memory-limit {text!r}: not a size (e.g. 2GB, 500MB)") from None
    if not value > 0 or not math.isfinite(value * factor):
        raise BatchUsageError(f"--memory-limit {text!r}: must be a positive, finite size")
    return int(value * factor)


# --------------------------------------------------------------------------------------------------
# one mesh (runs on a worker)
# --------------------------------------------------------------------------------------------------
def file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


_CHILD = ("import ctypes, os, signal, sys\n"
          "try:\n"
          "    ctypes.CDLL('libc.so.6', use_errno=True).prctl(1, signal.SIGKILL)  # die with the task\n"
          "except OSError:\n"
          "    pass\n"
          "if os.getppid() != int(sys.argv[1]):\n"
          "    os._exit(137)\n"
          "from meshparam.cli import main\n"
          "sys.exit(main(sys.argv[2:]))\n")


def _tree_rss(pid: int) -> int:
    """Resident bytes of process ``pid`` and its descendants (0 when it is gone)."""
    try:
        import psutil
    except ImportError:  # pragma: no cover - psutil comes with distributed
        return 0
    try:
        proc = psutil.Process(pid)
        procs = [proc] + proc.children(recursive=True)
    except psutil.Error:
        return 0
    total = 0
    for p in procs:
        with contextlib.suppress(psutil.Error):
            total += p.memory_info().rss
    return total


def _kill_group(pid: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, signal.SIGKILL)


def _launch(argv, *, timeout, memory_limit, running: Path | None, cancel: Path | None = None,
            tmpdir: Path | None = None):
    """Run ``meshparam argv`` in a child process; (exit code or None, status or None, stderr, wall s, peak MB).

    ``tmpdir``: the child's TMPDIR (what a killed child left there is removed with it by the caller).
    """
    env = dict(os.environ, **CHILD_ENV)
    if tmpdir is not None:
        env["TMPDIR"] = str(tmpdir)
    t0 = time.perf_counter()
    with open(os.devnull, "rb") as stdin, tempfile.TemporaryFile() as errfile:
        proc = subprocess.Popen([sys.executable, "-c", _CHILD, str(os.getpid()), *argv], stdin=stdin,
                                stdout=subprocess.DEVNULL, stderr=errfile, env=env, start_new_session=True)
        if running is not None:
            with contextlib.suppress(OSError):
                running.write_text(json.dumps({"worker_pid": os.getpid(), "child_pid": proc.pid}))
        status, peak, code = None, 0, None
        rusage = None
        try:
            while True:
                pid, wstatus, rusage = os.wait4(proc.pid, os.WNOHANG)
                if pid:
                    code = os.waitstatus_to_exitcode(wstatus)
                    proc.returncode = code
                    break
                elapsed = time.perf_counter() - t0
                if timeout is not None and elapsed > timeout:
                    status = "timeout"
                elif cancel is not None and cancel.exists():
                    status = "interrupted"
                elif memory_limit is not None:
                    rss = _tree_rss(proc.pid)
                    peak = max(peak, rss)
                    if rss > memory_limit:
                        status = "memory_limit"
                if status is not None:
                    _kill_group(proc.pid)  # the child and what it started (fTetWild's child)
                    proc.wait()
                    code = None
                    break
                time.sleep(0.02 if elapsed < 1.0 else 0.1)
        finally:
            if proc.returncode is None:  # interrupted from outside (the task cancelled)
                _kill_group(proc.pid)
                proc.wait()
        errfile.seek(0)
        stderr = errfile.read().decode("utf-8", "replace")
    if rusage is not None:
        peak = max(peak, rusage.ru_maxrss * 1024)
    if code is not None and code < 0:
        status = "crashed"
    return code, status, stderr, time.perf_counter() - t0, peak / 1e6


def _error_line(stderr: str) -> str:
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    errors = [ln for ln in lines if ln.startswith("meshparam: error:") or ": error:" in ln]
    line = errors[-1] if errors else (lines[-1] if lines else "")
    return line.split("error:", 1)[1].strip() if "error:" in line else line


def _clean_partial(targets) -> None:
    """Remove the hidden temporary files a killed child left beside ``targets`` (and empty folders)."""
    for target, is_folder in targets:
        target = Path(target)
        if is_folder:
            if target.is_dir():
                for tmp in target.glob(".*.*.tmp*"):
                    with contextlib.suppress(OSError):
                        tmp.unlink()
                with contextlib.suppress(OSError):
                    target.rmdir()  # only when empty
            continue
        # exactly meshparam.atomic.temporary_path's names for this target (not another mesh's: a.b.obj)
        pattern = re.compile(rf"\.{re.escape(target.stem)}\.[0-9a-f]{{12}}\.tmp{re.escape(target.suffix)}")
        for tmp in target.parent.glob(f".{glob.escape(target.stem)}.*.tmp*"):
            if pattern.fullmatch(tmp.name):
                with contextlib.suppress(OSError):
                    tmp.unlink()


def _remove_empty_folders(folder: Path, outdir: Path) -> None:
    """Remove ``folder`` and its parents up to (not including) ``outdir`` while they are empty."""
    folder, outdir = folder.resolve(), outdir.resolve()
    while folder != outdir and _inside(folder, outdir):
        try:
            folder.rmdir()
        except OSError:
            return
        folder = folder.parent


def _metrics(report: dict) -> dict:
    """The scalar figures of a report: its top-level numbers (sizes, partition volumes, hollow capacity, ...)
    and its measures (``metrics``, or the ball map's ``map.metrics`` of partition and hollow)."""
    def scalar(value):
        return isinstance(value, (int, float)) and not isinstance(value, bool)

    out = {key: value for key, value in report.items() if scalar(value)}
    for key in ("n_vertices", "n_faces", "n_tets"):
        if key in out:
            out[key] = int(out[key])
    metrics = report.get("metrics")
    if not isinstance(metrics, dict) and isinstance(report.get("map"), dict):
        metrics = report["map"].get("metrics")
    if isinstance(metrics, dict):
        out.update({key: float(value) for key, value in metrics.items() if scalar(value) and key not in out})
    seconds = report.get("seconds")
    if isinstance(seconds, dict) and scalar(seconds.get("total")):
        out["map_seconds"] = float(seconds["total"])
    return out


def _read_report(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def _pipeline_report(path: Path) -> dict:
    """A pipeline's report in the shape of a command's: the input's sizes (its first step's mesh), the
    measures of the last step that has some, the steps' seconds."""
    data = _read_report(path)
    steps = [s for s in data.get("steps", []) if isinstance(s, dict)] if isinstance(data.get("steps"), list) else []
    out: dict = {}
    if steps and isinstance(steps[0].get("mesh"), dict):
        mesh = steps[0]["mesh"]
        out.update({"n_vertices": mesh.get("vertices"), "n_faces": mesh.get("faces"), "n_tets": mesh.get("tets")})
    for step in reversed(steps):
        outputs = step.get("outputs")
        if isinstance(outputs, dict) and isinstance(outputs.get("metrics"), dict):
            out["metrics"] = outputs["metrics"]
            break
    seconds = [s.get("seconds") for s in steps if isinstance(s.get("seconds"), (int, float))]
    if seconds:
        out["seconds"] = {"total": float(sum(seconds))}
    return out


def run_mesh(task: dict) -> dict:
    """Run one mesh of a batch (on a Dask worker); returns its summary row."""
    src, out, report = Path(task["input"]), Path(task["output"]), Path(task["report"])
    row = {"input": task["input"], "relative": task["relative"], "output": task["output"],
           "report": task["report"], "job": task["job"], "options": task["signature"],
           "worker": f"{os.uname().nodename}:{os.getpid()}"}
    try:
        row["sha256"] = file_sha256(src)
    except OSError as exc:
        row.update(status="unreadable", error=f"{src}: {exc.strerror or exc}", attempts=0)
        return row
    folder_output = task["folder_output"]
    (out if folder_output else out.parent).mkdir(parents=True, exist_ok=True)
    report.parent.mkdir(parents=True, exist_ok=True)
    targets = [(out, folder_output), (report, False)]
    if task["job"] == "ball":
        targets.append((out.with_name(f"{out.stem}_solid{out.suffix}"), False))
    running = Path(task["running_dir"]) / f"{task['index']}.json" if task.get("running_dir") else None
    cancel = Path(task["cancel"]) if task.get("cancel") else None
    attempts = 0
    while True:
        attempts += 1
        # a TMPDIR of the mesh's own (fTetWild's folders): removed whatever the child left
        tmpdir = Path(tempfile.mkdtemp(prefix=f"meshparam-batch-{task['index']}-"))
        try:
            code, status, stderr, wall, peak = _launch(task["argv"], timeout=task["timeout"],
                                                       memory_limit=task["memory_limit"], running=running,
                                                       cancel=cancel, tmpdir=tmpdir)
        finally:
            shutil.rmtree(tmpdir, ignore_errors=True)
        if status is not None:
            _clean_partial(targets)
        if status is None:
            status = EXIT_STATUS.get(code, "bug")
        if status not in RETRIED or attempts >= 2:
            break
    if running is not None:
        with contextlib.suppress(OSError):
            running.unlink()
    row.update(status=status, exit_code=code, attempts=attempts, seconds=wall, peak_mb=peak)
    if status == "timeout":
        row["error"] = f"ran past --timeout {task['timeout']:g} s ({attempts} attempts)"
    elif status == "memory_limit":
        row["error"] = f"held more than --memory-limit {task['memory_limit'] / 1e6:.0f} MB (killed)"
    elif status == "crashed":
        row["error"] = f"killed by signal {-code} ({attempts} attempts)"
    elif status == "interrupted" and code is None:
        row["error"] = "the batch was interrupted (its processes killed)"
    elif status != "ok":
        row["error"] = _error_line(stderr) or f"exit {code}"
    if status == "ok":
        data = _pipeline_report(report) if task["job"] == "run" else _read_report(report)
        row.update(_metrics(data))
    return row


# --------------------------------------------------------------------------------------------------
# the summary
# --------------------------------------------------------------------------------------------------
def summary_frame(rows):
    """The summary as a pandas DataFrame: :data:`CORE_COLUMNS` (typed), then the measures, sorted."""
    import pandas as pd

    df = pd.DataFrame(list(rows))
    for col in CORE_COLUMNS:
        if col not in df:
            df[col] = None
    extra = sorted(c for c in df.columns if c not in CORE_COLUMNS)
    df = df[list(CORE_COLUMNS) + extra]
    for col, dtype in CORE_COLUMNS.items():
        df[col] = df[col].astype(dtype)
    for col in extra:
        if col != "resumed":
            df[col] = pd.to_numeric(df[col], errors="coerce").astype("float64")
    return df


def write_summary(df, outdir: Path) -> None:
    """``summary.csv`` and ``summary.parquet`` in ``outdir``, each written to a temporary name and renamed."""
    write_atomic(outdir / "summary.csv", lambda fh: fh.write(df.to_csv(index=False).encode("utf-8")))
    buf = io.BytesIO()
    df.to_parquet(buf, index=False)
    write_atomic(outdir / "summary.parquet", lambda fh: fh.write(buf.getvalue()))


def _finished_rows(outdir: Path) -> dict:
    """``{input path: row}`` of the rows of an earlier summary that finished (status ok)."""
    import pandas as pd

    path = outdir / "summary.parquet"
    try:
        df = pd.read_parquet(path) if path.is_file() else pd.read_csv(outdir / "summary.csv")
    except (OSError, ValueError, ImportError):
        return {}
    done = {}
    for row in df.to_dict("records"):
        if row.get("status") == "ok":
            done[str(row.get("input"))] = {k: v for k, v in row.items() if not _is_missing(v)}
    return done


def _is_missing(value) -> bool:
    try:
        import pandas as pd

        return bool(pd.isna(value))
    except (TypeError, ValueError):
        return False


def exit_code(df) -> int:
    """The batch's exit code: 0 all finished, 1 a mesh met a bug, 4 a mesh's requested backend is missing,
    3 some meshes rejected or failed."""
    status = set(df["status"].astype(str)) if len(df) else set()
    if status & {"bug", "crashed"}:
        return 1
    if "backend_unavailable" in status:
        return 4
    return 0 if status <= {"ok"} else 3


# --------------------------------------------------------------------------------------------------
# the engine
# --------------------------------------------------------------------------------------------------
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
        except (OSError, TimeoutError) as exc:
            raise BatchEngineError(f"--scheduler {scheduler!r}: cannot reach it ({exc})") from None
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
        if not _inside(out, root) or not _inside(report, root):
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
    from .atomic import writable_folder_error

    why = writable_folder_error(outdir)
    if why is not None:
        raise BatchUsageError(f"--out {str(out)!r} cannot be written: {why}")
    created = not outdir.exists()
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise BatchUsageError(f"--out {str(out)!r} cannot be created: {exc.strerror or exc}") from None
    rows: list = [None] * len(tasks)
    todo = tasks
    if resume:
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
        done_rows = [r for r in rows if r is not None]
        for task, row in zip(tasks, rows):  # folders made for meshes that wrote nothing (all tasks are done)
            if row is not None and row.get("status") != "ok":
                out = Path(task["output"])
                _remove_empty_folders(out if task["folder_output"] else out.parent, outdir)
        if done_rows:
            write_summary(summary_frame(done_rows), outdir)
        with contextlib.suppress(OSError):
            cancel.unlink()
        with contextlib.suppress(OSError):
            running_dir.rmdir()
        if created and not done_rows:  # nothing ran (the scheduler unreachable): leave no empty OUTDIR
            with contextlib.suppress(OSError):
                outdir.rmdir()
    return summary_frame(rows)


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

"""One mesh of a batch, on a worker: the ``meshparam`` command in a child process, bounded in time and memory."""
from __future__ import annotations

import contextlib
import glob
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from .inputs import file_sha256, inside

#: Statuses of a row, by the child's exit code (others: timeout, memory_limit, crashed, worker_died).
EXIT_STATUS = {0: "ok", 1: "bug", 2: "usage_error", 3: "rejected", 4: "backend_unavailable", 130: "interrupted"}
#: Statuses that are retried once (a second attempt may finish: a busy machine, a worker killed).
RETRIED = ("timeout", "crashed")
#: Hidden folder of OUTDIR holding one file per mesh in progress (its worker's and child's PIDs).
RUNNING_DIR = ".meshparam-batch"
#: Environment of the child processes: one BLAS / OpenMP / PoCL thread each (DESIGN.md section 7).
CHILD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
             "POCL_MAX_PTHREAD_COUNT": "1", "POCL_CPU_MAX_CU_COUNT": "1"}
#: Prefix of a mesh's TMPDIR, followed by the worker's PID: ``meshparam-batch-<pid>-<index>-``.
TMP_PREFIX = "meshparam-batch-"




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
    while folder != outdir and inside(folder, outdir):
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


def _pid_dead(pid: int) -> bool:
    """Whether no process ``pid`` runs on this machine: none exists, or a zombie (killed, not yet reaped).
    One of another user counts as alive."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except (PermissionError, OverflowError):
        return False
    try:  # Linux: the state follows the parenthesised command name
        return Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()[0] == "Z"
    except (OSError, IndexError):
        return False


def remove_orphaned_tmpdirs(root: str | None = None) -> list[str]:
    """Remove the mesh TMPDIRs under ``root`` (the temp folder) whose worker process is gone; their names.

    A worker killed outright (SIGKILL, the OOM killer) cannot remove its mesh's TMPDIR; the next mesh on the
    same machine does. Only folders named ``meshparam-batch-<pid>-<index>-*`` whose PID no longer runs.
    """
    root = root or tempfile.gettempdir()
    removed = []
    pattern = re.compile(re.escape(TMP_PREFIX) + r"(\d+)-\d+-")
    with contextlib.suppress(OSError):
        for entry in os.scandir(root):
            match = pattern.match(entry.name)
            if (match and int(match.group(1)) != os.getpid() and entry.is_dir(follow_symlinks=False)
                    and _pid_dead(int(match.group(1)))):
                shutil.rmtree(entry.path, ignore_errors=True)
                removed.append(entry.name)
    return removed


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
        remove_orphaned_tmpdirs()
        tmpdir = Path(tempfile.mkdtemp(prefix=f"{TMP_PREFIX}{os.getpid()}-{task['index']}-"))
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

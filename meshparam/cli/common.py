"""What the ``meshparam`` subcommands share: the console, usage errors, option groups, the report,
the validation stage and the checks of output targets. Every subcommand module imports this one;
it imports none of them.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from ..atomic import StagedOutputs
from ..errors import BackendUnavailableError, MeshReadError
from ..solid.io import TET_FORMATS
from ..solid.tetrahedralize import DEFAULT_EDGE_LENGTH_FRACTION, DEFAULT_EPSILON, DEFAULT_MAX_FACES
from ..surface.io import SURFACE_FORMATS

__all__ = ["PROG", "METHODS", "ALGORITHMS", "BALL_METHODS", "SOLVERS", "BACKENDS", "DEFAULT_DEMO_DIR",
           "UsageError", "Console", "add_solver_options", "add_tetrahedralize_options", "write_report",
           "rounded", "validate_stage", "resolve_solver", "require_matplotlib", "check_mesh_target",
           "check_tet_target", "check_targets", "check_folder", "check_writable", "same_file", "solid_input_kind"]

PROG = "meshparam"
METHODS = ("conformal", "equiareal")
ALGORITHMS = ("refined", "paper")
BALL_METHODS = ("refined", "fast", "newton", "paper")
SOLVERS = ("auto", "cholmod", "scipy")
DEFAULT_DEMO_DIR = "meshparam-demo"



class UsageError(Exception):
    """Arguments that cannot work together (exit code 2)."""


# --------------------------------------------------------------------------------------------------
# console output: the only place that writes to the terminal
# --------------------------------------------------------------------------------------------------
class Console:
    """Progress and error lines on stderr, results on stdout.

    Parameters
    ----------
    quiet : bool
        Suppress progress lines (errors are always shown).
    debug : bool
        Debug logging is on (log records reach stderr through it; see :func:`_progress_from_log`).
    """

    def __init__(self, *, quiet: bool = False, debug: bool = False):
        self.quiet = quiet
        self.debug = debug

    def progress(self, message: str) -> None:
        """One progress line on stderr (unless quiet)."""
        if not self.quiet:
            print(message, file=sys.stderr, flush=True)

    def warning(self, message: str) -> None:
        """``meshparam: warning: <message>`` on stderr (shown even when quiet)."""
        print(f"{PROG}: warning: {message}", file=sys.stderr, flush=True)

    def error(self, message: str) -> None:
        """``meshparam: error: <message>`` on stderr, on one line."""
        print(f"{PROG}: error: {' '.join(str(message).split())}", file=sys.stderr, flush=True)

    def result(self, text: str) -> None:
        """Machine-readable output on stdout."""
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
        sys.stdout.flush()


#: Backends of the per-element work (``meshparam.backends``), for ``--backend``.
BACKENDS = ("auto", "numpy", "opencl")


def add_solver_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--solver", choices=SOLVERS, default="auto",
                        help="sparse solver (auto: CHOLMOD when installed, else SciPy)")
    parser.add_argument("--backend", choices=BACKENDS, default="auto",
                        help="per-element work: numpy, opencl (PoCL or a GPU; exit 4 without a float64 device) "
                             "or auto (OpenCL only for large work; env MESHPARAM_BACKEND overrides)")


def add_tetrahedralize_options(parser: argparse.ArgumentParser, *, surface_only: bool = False) -> None:
    only = "surface IN only: " if surface_only else ""
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--edge-length", type=float, metavar="L",
                      help=f"{only}target tet edge length in IN's units")
    size.add_argument("--edge-length-fraction", type=float, metavar="F",
                      help=f"{only}target tet edge length as a fraction of the bounding-box diagonal "
                           f"(default {DEFAULT_EDGE_LENGTH_FRACTION:g})")
    parser.add_argument("--epsilon", type=float, metavar="E",
                        help=f"{only}envelope: how far the solid's boundary may lie from IN, as a fraction of "
                             f"the bounding-box diagonal (default {DEFAULT_EPSILON:g})")
    parser.add_argument("--max-faces", type=int, metavar="N",
                        help=f"{only}decimate a larger IN to N faces first (libigl), as fTetWild takes minutes "
                             f"on large inputs; 0 keeps every face (default {DEFAULT_MAX_FACES})")


# --------------------------------------------------------------------------------------------------
# report and checks shared by the commands
# --------------------------------------------------------------------------------------------------
def write_report(staged: StagedOutputs, report_path: Path | None, report: dict) -> str:
    """The report as JSON text, also staged to ``report_path`` when given."""
    text = json.dumps(report, indent=2, default=_json_default)
    if report_path is not None:
        with open(staged.path_for(report_path), "x", encoding="utf-8") as fh:
            fh.write(text + "\n")
            fh.flush()
            os.fsync(fh.fileno())
    return text


def _json_default(value):
    """numpy scalars and arrays in reports (the maps' figures may carry them)."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"cannot write {type(value).__name__} to a JSON report")


def rounded(seconds: dict) -> dict:
    return {k: round(float(v), 6) for k, v in seconds.items()}


# --------------------------------------------------------------------------------------------------
# stages shared by the commands
# --------------------------------------------------------------------------------------------------
def validate_stage(V, F, name: str, console: Console):
    from ..surface.validation import validate_surface

    t = time.perf_counter()
    console.progress("validating")
    info = validate_surface(V, F, name=name)
    seconds = time.perf_counter() - t
    facing = "outward" if info.orientation > 0 else "inward"
    console.progress(f"  closed genus-0 manifold, faces {facing}, smallest angle {info.min_angle_deg:.3g}° "
                     f"{seconds:.2f} s")
    return info, seconds


def resolve_solver(solver: str) -> str:
    from ..linalg.solvers import resolve_solver as resolve

    return resolve(solver)  # BackendUnavailableError (exit 4) for a missing CHOLMOD


def require_matplotlib(flag: str) -> None:
    from ..render import matplotlib_available

    if not matplotlib_available():
        raise BackendUnavailableError(f"{flag} needs matplotlib: pip install matplotlib")


def check_mesh_target(path: Path, flag: str) -> None:
    if path.suffix.lower() not in SURFACE_FORMATS:
        raise UsageError(f"{flag} {str(path)!r}: unknown extension {path.suffix!r}; "
                         f"supported: {', '.join(SURFACE_FORMATS)}")


def check_tet_target(path: Path, flag: str) -> None:
    if path.suffix.lower() not in TET_FORMATS:
        raise UsageError(f"{flag} {str(path)!r}: unknown extension {path.suffix!r} for a tet mesh; "
                         f"supported: {', '.join(TET_FORMATS)}")


def check_targets(src: Path, targets) -> None:
    """Usage errors for outputs in missing folders, over the input, or naming the same file twice.

    ``targets`` is a list of ``(flag, path or None)``; ``None`` entries are skipped.
    """
    targets = [(flag, p) for flag, p in targets if p is not None]
    for flag, p in targets:
        check_folder(p, flag)
        if same_file(p, src):
            raise UsageError(f"{flag} {str(p)!r} is the input file {str(src)!r}; refusing to overwrite it")
    for i, (flag_a, a) in enumerate(targets):
        for flag_b, b in targets[i + 1:]:
            if same_file(a, b):
                raise UsageError(f"{flag_a} and {flag_b} both name {str(a)!r}")


def check_folder(path: Path, flag: str) -> None:
    folder = path.parent
    if not folder.is_dir():
        raise UsageError(f"{flag} {str(path)!r}: folder {str(folder)!r} does not exist")
    if path.is_dir():
        raise UsageError(f"{flag} {str(path)!r} is a folder, expected a file name")
    check_writable(path, flag, folder)


def check_writable(path: Path, flag: str, folder: Path | None = None) -> None:
    """Usage error (exit 2, before any work) when no file can be created in ``folder`` (default ``path``)."""
    from ..atomic import writable_folder_error

    why = writable_folder_error(path if folder is None else folder)
    if why is not None:
        raise UsageError(f"{flag} {str(path)!r} cannot be written: {why}")


def same_file(a: Path, b: Path) -> bool:
    """True when ``a`` and ``b`` name the same file (same resolved path, or hard/sym links to it)."""
    try:
        if a.resolve() == b.resolve():
            return True
    except OSError:
        pass
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist
        return False


def solid_input_kind(src: Path) -> str:
    """``"tet"`` or ``"surface"``: what kind of input the solid commands were given, by its extension."""
    ext = src.suffix.lower()
    if ext in TET_FORMATS:
        return "tet"
    if ext in SURFACE_FORMATS:
        return "surface"
    raise MeshReadError(src.name, f"unknown extension {src.suffix!r}; supported: tet meshes "
                                  f"{', '.join(TET_FORMATS)} or closed surfaces {', '.join(SURFACE_FORMATS)}")

"""The ``meshparam`` command line (DESIGN.md section 1).

Commands::

    meshparam sphere IN OUT [--method conformal|equiareal] [--algorithm refined|paper]
                            [--solver auto|cholmod|scipy] [--report R.json|-] [--picture P.png]
                            [--quiet] [--debug]
    meshparam tetrahedralize IN OUT [--edge-length L | --edge-length-fraction F] [--epsilon E]
                            [--max-faces N] [--report R.json|-] [--quiet] [--debug]
    meshparam ball IN OUT [--method refined|paper] [--solver auto|cholmod|scipy] [--report R.json|-]
                            [--histogram H.png] [--allow-inverted]
                            [--edge-length L | --edge-length-fraction F]
                            [--epsilon E] [--max-faces N] [--quiet] [--debug]
    meshparam demo [--out DIR] [--method conformal|equiareal|both] [--quiet] [--debug]
    meshparam partition IN OUTDIR [--parts N] [--scheme octants|slabs|sectors] ...
    meshparam hollow IN OUT [--capacity C | --thickness L] ...
    meshparam list | describe NAME | apply NAME IN OUT | run PIPELINE IN OUTDIR
    meshparam --version

This module parses the arguments, runs one command and turns errors into exit codes; the commands
live in one module each: :mod:`meshparam.cli_sphere` (sphere), :mod:`meshparam.cli_solid`
(tetrahedralize, ball), :mod:`meshparam.cli_demo`, :mod:`meshparam.cli_apps` (partition, hollow) and
:mod:`meshparam.filters.cli` (the filter layer); the stages and checks they share stay here.

``sphere`` maps a closed genus-0 surface onto the unit sphere (same vertex and face rows).
``tetrahedralize`` fills a closed genus-0 surface with tets (fTetWild, ``pip install pytetwild``;
a surface of more than ``--max-faces`` faces is decimated first): the solid's boundary is fTetWild's
remeshed envelope of the surface, not the surface itself.
``ball`` maps a tet mesh with one genus-0 boundary onto the unit ball (VSEM, Alg. 4.4); OUT has IN's
vertex rows (mapped) and IN's tets, row for row. Given a closed surface instead, ``ball``
tetrahedralizes it first and writes that solid beside OUT as ``<OUT stem>_solid<OUT suffix>``, so
that the map can be compared with its source row by row.

Streams: progress (one line per stage) and errors go to stderr; stdout stays empty, except that
``--report -`` writes the JSON report there (and nothing else).

Exit codes: 0 success; 2 usage error (bad or conflicting arguments, an OUT that is IN, an unknown
output extension, a missing output folder); 3 input rejected (unreadable file or invalid mesh: the
message names the file, the defect and the measured value; also a surface whose tetrahedralization
is not one solid with one genus-0 boundary); 4 a requested backend is unavailable (``--solver
cholmod`` without scikit-sparse, ``--picture``/``--histogram`` without matplotlib, tetrahedralizing
without pytetwild); 1 anything else (a bug: a one-line message, the traceback with ``--debug`` or
``MESHPARAM_DEBUG=1``).

Outputs (meshes, report, picture) are first written to temporary files beside their targets and
renamed into place only once all of them are complete, so a failed run leaves no output behind and
never touches IN.
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import sys
import time
import traceback
import warnings
from pathlib import Path

from . import __version__
from .atomic import StagedOutputs
from .errors import BackendUnavailableError, MeshParamError, MeshValidationError
from .io import SURFACE_FORMATS
from .tetio import TET_FORMATS
from .tetrahedralize import DEFAULT_EDGE_LENGTH_FRACTION, DEFAULT_EPSILON, DEFAULT_MAX_FACES

__all__ = ["main"]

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


# --------------------------------------------------------------------------------------------------
# argument parsing
# --------------------------------------------------------------------------------------------------
#: Backends of the per-element work (``meshparam.backends``), for ``--backend``.
BACKENDS = ("auto", "numpy", "opencl")


def _add_solver_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--solver", choices=SOLVERS, default="auto",
                        help="sparse solver (auto: CHOLMOD when installed, else SciPy)")
    parser.add_argument("--backend", choices=BACKENDS, default="auto",
                        help="per-element work: numpy, opencl (PoCL or a GPU; exit 4 without a float64 device) "
                             "or auto (OpenCL only for large work; env MESHPARAM_BACKEND overrides)")


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of the ``meshparam`` command.

    Returns
    -------
    argparse.ArgumentParser
    """
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="no progress lines on stderr (errors are still shown)")
    common.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show tracebacks and debug logging (also: MESHPARAM_DEBUG=1)")

    parser = argparse.ArgumentParser(
        prog=PROG, parents=[common],
        description="Spherical and ball parameterizations of closed genus-0 triangle meshes and of "
                    "tetrahedral solids with one genus-0 boundary.",
        epilog="exit codes: 0 ok, 1 unexpected error (a bug), 2 usage error, 3 input rejected, "
               "4 backend unavailable")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    formats = ", ".join(SURFACE_FORMATS)
    sphere = sub.add_parser(
        "sphere", parents=[common], help="map a closed genus-0 surface onto the unit sphere",
        description=f"Map a closed genus-0 triangle mesh ({formats}) onto the unit sphere. OUT keeps "
                    "IN's vertices and faces row for row; its format follows its extension.")
    sphere.add_argument("input", metavar="IN", help=f"input surface ({formats})")
    sphere.add_argument("output", metavar="OUT", help=f"output surface ({formats}); must not be IN")
    sphere.add_argument("--method", choices=METHODS, default="conformal",
                        help="conformal (CEM, Alg. 4.2; default) or equiareal (SEM, Alg. 4.3)")
    sphere.add_argument("--algorithm", choices=ALGORITHMS, default=None,
                        help="equiareal only: refined (default; SEM then Gauss-Newton, fold-free) or "
                             "paper (Alg. 4.3 as published)")
    sphere.add_argument("--best-angles", action="store_true",
                        help="conformal only: the intrinsic Delaunay cotangent Laplacian and the Möbius "
                             "normalisation of least angle distortion; the default since 0.2, the flag "
                             "is kept so that existing scripts run")
    sphere.add_argument("--uv", choices=("equirectangular", "octahedral"), default=None,
                        help="write IN's own surface with the map as per-corner texture coordinates (OBJ vt or "
                             "PLY texcoord; a seam cuts corners, not vertices) instead of the sphere; "
                             "equirectangular: longitude/latitude, for panoramas and globe textures")
    _add_solver_options(sphere)
    sphere.add_argument("--report", metavar="R.json",
                        help="write a JSON report (sizes, seconds, iterations, distortion); '-' for stdout")
    sphere.add_argument("--picture", metavar="P.png",
                        help="write a PNG of the surface and its sphere image (needs matplotlib)")

    tet_formats = ", ".join(TET_FORMATS)
    tetra = sub.add_parser(
        "tetrahedralize", parents=[common], help="fill a closed genus-0 surface with tetrahedra (fTetWild)",
        description=f"Fill a closed genus-0 triangle mesh ({formats}) with positively oriented tetrahedra "
                    "using fTetWild (pip install pytetwild). The solid's boundary is fTetWild's remeshed "
                    "envelope of IN (within --epsilon of it), not IN itself, and differs from run to run.")
    tetra.add_argument("input", metavar="IN", help=f"input surface ({formats})")
    tetra.add_argument("output", metavar="OUT", help=f"output tet mesh ({tet_formats})")
    _add_tetrahedralize_options(tetra)
    tetra.add_argument("--report", metavar="R.json",
                       help="write a JSON report (sizes, seconds, smallest dihedral angle, the solid's volume "
                            "against the surface's); '-' for stdout")

    ball = sub.add_parser(
        "ball", parents=[common], help="map a tet mesh (or a closed surface) onto the unit ball (VSEM)",
        description=f"Map a tet mesh ({tet_formats}) whose boundary is one closed genus-0 surface onto the "
                    "unit ball with the volume-preserving VSEM (Alg. 4.4): boundary vertices on the unit "
                    "sphere, interior vertices inside. OUT keeps IN's vertex rows (mapped) and IN's tets row "
                    f"for row. IN may also be a closed genus-0 surface ({formats}): it is tetrahedralized "
                    "first (fTetWild, as in 'meshparam tetrahedralize') and that solid is written beside OUT "
                    "as <OUT stem>_solid<OUT suffix>, with the rows of OUT.")
    ball.add_argument("input", metavar="IN", help=f"input tet mesh ({tet_formats}) or closed surface ({formats})")
    ball.add_argument("output", metavar="OUT", help=f"output tet mesh ({tet_formats}); must not be IN")
    ball.add_argument("--method", choices=BALL_METHODS, default="refined",
                      help="refined (default; the harmonic map untangled, then a Laplacian-preconditioned "
                           "L-BFGS on the log volume ratios of the tets, then of the vertex stars that (6.1) "
                           "measures, with the boundary gliding on the sphere: no inverted tet, no folded boundary "
                           "face), fast (the same, fewer iterations), newton (Gauss-Newton steps instead, several "
                           "times slower) or paper (Alg. 4.4 as published)")
    _add_solver_options(ball)
    ball.add_argument("--report", metavar="R.json",
                      help="write a JSON report (sizes, seconds per stage, iterations, volume distortion, "
                           "stretch factors, inverted tets); '-' for stdout")
    ball.add_argument("--histogram", metavar="H.png",
                      help="write a PNG histogram of the stretch factors sigma (like Fig. 6.4; needs matplotlib)")
    ball.add_argument("--allow-inverted", action="store_true",
                      help="write the map even where tets stay inverted (or boundary faces folded) after the "
                           "untangling, with a warning; without it such a map is exit 3 (map_not_bijective) and "
                           "nothing is written")
    _add_tetrahedralize_options(ball, surface_only=True)

    demo = sub.add_parser(
        "demo", parents=[common], help="map the bundled Spot model and write a picture",
        description="Map the bundled Spot cow (2930 vertices) with both methods and write "
                    "DIR/spot_conformal.obj, DIR/spot_equiareal.obj, DIR/report.json and DIR/spot.png.")
    demo.add_argument("--out", metavar="DIR", default=DEFAULT_DEMO_DIR,
                      help=f"output folder, created if missing (default ./{DEFAULT_DEMO_DIR})")
    demo.add_argument("--method", choices=METHODS + ("both",), default="both",
                      help="which maps to compute (default both)")

    # the filter layer: list, describe, apply, run (meshparam.filters)
    from .filters.cli import add_subcommands as add_filter_subcommands

    add_filter_subcommands(sub, parents=[common])

    # the applications of Sec. 7: partition, hollow (meshparam.cli_apps)
    from .cli_apps import add_subcommands as add_app_subcommands

    add_app_subcommands(sub, parents=[common])

    # a surface on an icosphere through its sphere map (meshparam.cli_resample)
    from .cli_resample import add_subcommands as add_resample_subcommands

    add_resample_subcommands(sub, parents=[common])
    from .cli_correspond import add_subcommands as add_correspond_subcommands

    add_correspond_subcommands(sub, parents=[common])
    from .cli_volume import add_subcommands as add_volume_subcommands

    add_volume_subcommands(sub, parents=[common])

    # many meshes on Dask distributed (meshparam.cli_batch)
    from .cli_batch import add_subcommands as add_batch_subcommands

    add_batch_subcommands(sub, parents=[common])
    return parser


def _add_tetrahedralize_options(parser: argparse.ArgumentParser, *, surface_only: bool = False) -> None:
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
# entry point
# --------------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    """Run the ``meshparam`` command line.

    Parameters
    ----------
    argv : list of str, optional
        Arguments without the program name; default ``sys.argv[1:]``.

    Returns
    -------
    int
        Exit code: 0 success, 1 unexpected error, 2 usage error, 3 input rejected, 4 backend
        unavailable.

    Examples
    --------
    >>> main(["sphere", "spot.obj", "spot_sphere.obj", "--report", "spot.json"])  # doctest: +SKIP
    0
    """
    from .filters.cli import apply_help

    shown = apply_help(sys.argv[1:] if argv is None else argv)
    if shown is not None:
        return shown
    parser = build_parser()
    try:
        # unknown options are the job options of ``batch``; anywhere else they are an error
        args, extra = parser.parse_known_args(argv)
        if extra and getattr(args, "command", None) != "batch":
            parser.error(f"unrecognized arguments: {' '.join(extra)}")
        if extra:
            args.job_options = extra
    except SystemExit as exc:  # argparse: --help/--version give 0, errors give 2
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    debug = getattr(args, "debug", False) or os.environ.get("MESHPARAM_DEBUG", "") not in ("", "0")
    console = Console(quiet=getattr(args, "quiet", False), debug=debug)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    handler = _debug_logging() if debug else _warning_logging(console)
    try:
        with warnings.catch_warnings():
            if not debug:
                # numpy's floating-point warnings on degenerate input (squares of 1e308 overflow) are not
                # messages of the contract: the input is judged by the error line that follows
                warnings.simplefilter("ignore", RuntimeWarning)
            # the long stages' progress on stderr: tqdm bars on a terminal, one line per stage otherwise
            from .progress import reporting

            with reporting(sys.stderr) if not console.quiet else contextlib.nullcontext():
                return _run_command(args, console, debug)
    finally:
        logging.getLogger("meshparam").removeHandler(handler)


def _run_command(args, console: Console, debug: bool) -> int:
    """Run the parsed command; errors become one line on stderr and the contract's exit code."""
    try:
        if hasattr(args, "filters_handler"):
            return args.filters_handler(args, console)
        if hasattr(args, "handler"):
            return args.handler(args, console)
        if args.command == "sphere":
            from .cli_sphere import run_sphere

            return run_sphere(args, console)
        if args.command == "tetrahedralize":
            from .cli_solid import run_tetrahedralize

            return run_tetrahedralize(args, console)
        if args.command == "ball":
            from .cli_solid import run_ball

            return run_ball(args, console)
        from .cli_demo import run_demo

        return run_demo(args, console)
    except UsageError as exc:
        console.error(str(exc))
        return 2
    except (MeshValidationError, BackendUnavailableError) as exc:
        console.error(str(exc))
        if debug:
            traceback.print_exc()
        return exc.exit_code
    except MeshParamError as exc:
        hint = " -- this is a bug; rerun with --debug for the traceback and report it" if exc.exit_code == 1 else ""
        console.error(f"{exc}{hint}")
        if debug:
            traceback.print_exc()
        return exc.exit_code
    except OSError as exc:
        where = f" {exc.filename!r}" if exc.filename else ""
        console.error(f"cannot write{where}: {exc.strerror or exc}")
        if debug:
            traceback.print_exc()
        return 1
    except KeyboardInterrupt:
        console.error("interrupted; no output written")
        return 130
    except Exception as exc:  # noqa: BLE001 - the last line of defence: one line, exit code 1
        console.error(f"unexpected {type(exc).__name__}: {exc} -- this is a bug; rerun with --debug "
                      "(or MESHPARAM_DEBUG=1) for the traceback and report it")
        if debug:
            traceback.print_exc()
        return 1


class _WarningLogHandler(logging.Handler):
    """Warnings logged by the library, shown as ``meshparam: warning: ...`` lines (not Python's bare lines)."""

    def __init__(self, console: Console):
        super().__init__(logging.WARNING)
        self.console = console

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.console.warning(" ".join(record.getMessage().split()))
        except Exception:  # noqa: BLE001 - logging must never break the command
            self.handleError(record)


def _warning_logging(console: Console) -> logging.Handler:
    handler = _WarningLogHandler(console)
    logging.getLogger("meshparam").addHandler(handler)
    return handler


def _debug_logging() -> logging.Handler:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(name)s: %(levelname)s: %(message)s"))
    logger = logging.getLogger("meshparam")
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    return handler


# --------------------------------------------------------------------------------------------------
# report and checks shared by the commands
# --------------------------------------------------------------------------------------------------
def _write_report(staged: StagedOutputs, report_path: Path | None, report: dict) -> str:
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


def _rounded(seconds: dict) -> dict:
    return {k: round(float(v), 6) for k, v in seconds.items()}


# --------------------------------------------------------------------------------------------------
# stages shared by the commands
# --------------------------------------------------------------------------------------------------
def _validate(V, F, name: str, console: Console):
    from .validation import validate_surface

    t = time.perf_counter()
    console.progress("validating")
    info = validate_surface(V, F, name=name)
    seconds = time.perf_counter() - t
    facing = "outward" if info.orientation > 0 else "inward"
    console.progress(f"  closed genus-0 manifold, faces {facing}, smallest angle {info.min_angle_deg:.3g}° "
                     f"{seconds:.2f} s")
    return info, seconds


def _resolve_solver(solver: str) -> str:
    from .solvers import resolve_solver

    return resolve_solver(solver)  # BackendUnavailableError (exit 4) for a missing CHOLMOD


def _require_matplotlib(flag: str) -> None:
    from .render import matplotlib_available

    if not matplotlib_available():
        raise BackendUnavailableError(f"{flag} needs matplotlib: pip install matplotlib")


def _check_mesh_target(path: Path, flag: str) -> None:
    if path.suffix.lower() not in SURFACE_FORMATS:
        raise UsageError(f"{flag} {str(path)!r}: unknown extension {path.suffix!r}; "
                         f"supported: {', '.join(SURFACE_FORMATS)}")


def _check_tet_target(path: Path, flag: str) -> None:
    if path.suffix.lower() not in TET_FORMATS:
        raise UsageError(f"{flag} {str(path)!r}: unknown extension {path.suffix!r} for a tet mesh; "
                         f"supported: {', '.join(TET_FORMATS)}")


def _check_targets(src: Path, targets) -> None:
    """Usage errors for outputs in missing folders, over the input, or naming the same file twice.

    ``targets`` is a list of ``(flag, path or None)``; ``None`` entries are skipped.
    """
    targets = [(flag, p) for flag, p in targets if p is not None]
    for flag, p in targets:
        _check_folder(p, flag)
        if _same_file(p, src):
            raise UsageError(f"{flag} {str(p)!r} is the input file {str(src)!r}; refusing to overwrite it")
    for i, (flag_a, a) in enumerate(targets):
        for flag_b, b in targets[i + 1:]:
            if _same_file(a, b):
                raise UsageError(f"{flag_a} and {flag_b} both name {str(a)!r}")


def _check_folder(path: Path, flag: str) -> None:
    folder = path.parent
    if not folder.is_dir():
        raise UsageError(f"{flag} {str(path)!r}: folder {str(folder)!r} does not exist")
    if path.is_dir():
        raise UsageError(f"{flag} {str(path)!r} is a folder, expected a file name")
    _check_writable(path, flag, folder)


def _check_writable(path: Path, flag: str, folder: Path | None = None) -> None:
    """Usage error (exit 2, before any work) when no file can be created in ``folder`` (default ``path``)."""
    from .atomic import writable_folder_error

    why = writable_folder_error(path if folder is None else folder)
    if why is not None:
        raise UsageError(f"{flag} {str(path)!r} cannot be written: {why}")


def _same_file(a: Path, b: Path) -> bool:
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

"""The ``meshparam`` command line (DESIGN.md section 1).

Commands::

    meshparam sphere IN OUT [--method conformal|equiareal] [--algorithm refined|paper]
                            [--solver auto|cholmod|scipy] [--report R.json|-] [--picture P.png]
                            [--quiet] [--debug]
    meshparam tetrahedralize IN OUT [--edge-length L | --edge-length-fraction F] [--epsilon E]
                            [--max-faces N] [--report R.json|-] [--quiet] [--debug]
    meshparam ball IN OUT [--method refined|paper] [--solver auto|cholmod|scipy] [--report R.json|-]
                            [--histogram H.png] [--edge-length L | --edge-length-fraction F]
                            [--epsilon E] [--max-faces N] [--quiet] [--debug]
    meshparam demo [--out DIR] [--method conformal|equiareal|both] [--quiet] [--debug]
    meshparam --version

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
import json
import logging
import math
import os
import sys
import time
import traceback
from contextlib import contextmanager
from importlib.resources import as_file, files
from pathlib import Path

from . import __version__
from .atomic import StagedOutputs
from .errors import BackendUnavailableError, MeshParamError, MeshReadError, MeshValidationError
from .io import SURFACE_FORMATS, read_surface, write_surface
from .tetio import TET_FORMATS, read_tet_mesh, write_tet_mesh
from .tetrahedralize import DEFAULT_EDGE_LENGTH_FRACTION, DEFAULT_EPSILON, DEFAULT_MAX_FACES

__all__ = ["main"]

PROG = "meshparam"
METHODS = ("conformal", "equiareal")
ALGORITHMS = ("refined", "paper")
BALL_METHODS = ("refined", "paper")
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
        """``meshparam: error: <message>`` on stderr."""
        print(f"{PROG}: error: {message}", file=sys.stderr, flush=True)

    def result(self, text: str) -> None:
        """Machine-readable output on stdout."""
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
        sys.stdout.flush()


# --------------------------------------------------------------------------------------------------
# staged outputs: nothing appears at its final path until every output is complete
# --------------------------------------------------------------------------------------------------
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
                      help="refined (default; Gauss-Newton with the boundary gliding on the sphere, no "
                           "inverted tet, no folded boundary face) or paper (Alg. 4.4 as published)")
    _add_solver_options(ball)
    ball.add_argument("--report", metavar="R.json",
                      help="write a JSON report (sizes, seconds per stage, iterations, volume distortion, "
                           "stretch factors, inverted tets); '-' for stdout")
    ball.add_argument("--histogram", metavar="H.png",
                      help="write a PNG histogram of the stretch factors sigma (like Fig. 6.4; needs matplotlib)")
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

    add_app_subcommands(sub, parents=[common], cli=sys.modules[__name__])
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
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse: --help/--version give 0, errors give 2
        return exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 2)
    debug = getattr(args, "debug", False) or os.environ.get("MESHPARAM_DEBUG", "") not in ("", "0")
    console = Console(quiet=getattr(args, "quiet", False), debug=debug)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    handler = _debug_logging() if debug else None
    try:
        if hasattr(args, "filters_handler"):
            return args.filters_handler(args, console)
        if hasattr(args, "handler"):
            return args.handler(args, console)
        if args.command == "sphere":
            return run_sphere(args, console)
        if args.command == "tetrahedralize":
            return run_tetrahedralize(args, console)
        if args.command == "ball":
            return run_ball(args, console)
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
    finally:
        if handler is not None:
            logging.getLogger("meshparam").removeHandler(handler)


def _debug_logging() -> logging.Handler:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(name)s: %(levelname)s: %(message)s"))
    logger = logging.getLogger("meshparam")
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG)
    return handler


# --------------------------------------------------------------------------------------------------
# meshparam sphere
# --------------------------------------------------------------------------------------------------
def run_sphere(args, console: Console) -> int:
    """``meshparam sphere IN OUT``: read, validate, map, write (see the module docstring)."""
    t_start = time.perf_counter()
    src = Path(args.input)
    out = Path(args.output)
    report_path = None if args.report in (None, "-") else Path(args.report)
    picture = None if args.picture is None else Path(args.picture)

    if args.algorithm is not None and args.method != "equiareal":
        raise UsageError(f"--algorithm {args.algorithm} applies only to --method equiareal "
                         f"(got --method {args.method})")
    _check_mesh_target(out, "OUT")
    if picture is not None and picture.suffix.lower() != ".png":
        raise UsageError(f"--picture {str(picture)!r}: the picture must be a .png file, "
                         f"got extension {picture.suffix!r}")
    _check_targets(src, [("OUT", out), ("--report", report_path), ("--picture", picture)])
    solver = _resolve_solver(args.solver)
    if picture is not None:
        _require_matplotlib("--picture")

    seconds = {}
    t = time.perf_counter()
    V, F = read_surface(src)
    seconds["read"] = time.perf_counter() - t
    console.progress(f"reading {src} ({len(V)} vertices, {len(F)} faces) {seconds['read']:.2f} s")

    info, seconds["validate"] = _validate(V, F, src.name, console)
    result, seconds["map"] = _map(V, F, method=args.method, algorithm=args.algorithm or "refined",
                                  solver=solver, backend=args.backend, name=src.name, console=console)

    with StagedOutputs() as staged:
        t = time.perf_counter()
        console.progress(f"writing {out}")
        if out.suffix.lower() == ".stl":
            console.progress("  note: STL stores float32 corners per facet and no vertex rows: radii are exact "
                             "to about 1e-7, and the rows read back follow IN's only if IN is STL too")
        write_surface(staged.path_for(out), result.U, F)
        seconds["write"] = time.perf_counter() - t
        if picture is not None:
            t = time.perf_counter()
            console.progress(f"drawing {picture}")
            from .render import render_sphere_map

            render_sphere_map(V, F, result.U, staged.path_for(picture),
                              title=f"{src.name}: {_method_label(args.method, args.algorithm)} map")
            seconds["picture"] = time.perf_counter() - t
        seconds["total"] = time.perf_counter() - t_start
        report = sphere_report(src, out, V, F, info, result, method=args.method,
                               algorithm=args.algorithm, solver=solver, seconds=seconds)
        text = json.dumps(report, indent=2)
        if report_path is not None:
            with open(staged.path_for(report_path), "x", encoding="utf-8") as fh:
                fh.write(text + "\n")
                fh.flush()
                os.fsync(fh.fileno())
    console.progress(_summary(seconds["total"], result.metrics))
    if args.report == "-":
        console.result(text)
    return 0


def sphere_report(src: Path, out: Path | None, V, F, info, result, *, method: str, algorithm, solver: str,
                  seconds: dict) -> dict:
    """JSON-ready report of one sphere map.

    Keys: ``meshparam_version``, ``input``, ``output``, ``n_vertices``, ``n_faces``, ``input_orientation``
    (+1 outward, -1 inward), ``input_min_angle_deg``, ``method`` (``conformal``/``equiareal``),
    ``algorithm`` (``refined``/``paper`` for equiareal, else null), ``solver`` (the backend used),
    ``seconds`` (per stage: read, validate, map, write, picture when drawn, total), ``iterations``,
    ``repaired_faces``, ``metrics`` (:func:`meshparam.metrics.sphere_distortion`) and ``map`` (the
    map's own :meth:`MapResult.report` without the metrics: energy history, timings of its stages,
    ...).
    """
    details = result.report()
    details.pop("metrics", None)  # reported once, at the top level
    return {
        "meshparam_version": __version__,
        "input": str(src),
        "output": None if out is None else str(out),
        "n_vertices": int(len(V)),
        "n_faces": int(len(F)),
        "input_orientation": int(info.orientation),
        "input_min_angle_deg": float(info.min_angle_deg),
        "method": method,
        "algorithm": (algorithm or "refined") if method == "equiareal" else None,
        "solver": solver,
        "seconds": {k: round(float(v), 6) for k, v in seconds.items()},
        "iterations": int(result.iterations),
        "repaired_faces": int(result.repaired_faces),
        "metrics": dict(result.metrics),
        "map": details,
    }


# --------------------------------------------------------------------------------------------------
# meshparam tetrahedralize
# --------------------------------------------------------------------------------------------------
def run_tetrahedralize(args, console: Console) -> int:
    """``meshparam tetrahedralize IN OUT``: read, validate, tetrahedralize, write."""
    t_start = time.perf_counter()
    src = Path(args.input)
    out = Path(args.output)
    report_path = None if args.report in (None, "-") else Path(args.report)
    _check_tet_target(out, "OUT")
    _check_targets(src, [("OUT", out), ("--report", report_path)])
    options = _tetrahedralize_options(args)
    _require_pytetwild()

    seconds = {}
    V, F, seconds["read"] = _read_surface_stage(src, console)
    sinfo, seconds["validate"] = _validate(V, F, src.name, console)
    Vt, Tt, tinfo, seconds["tetrahedralize"] = _tetrahedralize(V, F, options, name=src.name, console=console)

    with StagedOutputs() as staged:
        t = time.perf_counter()
        console.progress(f"writing {out}")
        write_tet_mesh(staged.path_for(out), Vt, Tt)
        seconds["write"] = time.perf_counter() - t
        seconds["total"] = time.perf_counter() - t_start
        report = {"meshparam_version": __version__, "command": "tetrahedralize", "input": str(src),
                  "output": str(out)}
        report.update(tetrahedralize_report(V, F, sinfo, Vt, tinfo, options))
        report["seconds"] = _rounded(seconds)
        text = _write_report(staged, report_path, report)
    console.progress(f"done in {seconds['total']:.2f} s: {len(Vt)} vertices, {len(Tt)} tets, volume "
                     f"{report['volume_ratio']:.4g} of the surface's, smallest dihedral angle "
                     f"{tinfo.min_dihedral_deg:.3g}°")
    if args.report == "-":
        console.result(text)
    return 0


def tetrahedralize_report(V, F, sinfo, Vt, tinfo, options: dict) -> dict:
    """JSON-ready figures of one tetrahedralization (the solid's sizes first, then the surface's).

    Keys: ``n_vertices``, ``n_tets``, ``n_boundary_vertices``, ``n_boundary_faces``,
    ``n_interior_vertices``, ``volume`` and ``min_dihedral_deg`` of the solid; ``surface`` (its
    ``n_vertices``, ``n_faces``, ``orientation`` (+1 outward, -1 inward), ``volume`` (enclosed) and
    ``min_angle_deg``); ``volume_ratio`` (the solid's volume over the surface's); ``edge_length``
    (absolute, as used), ``edge_length_fraction`` (of the bounding-box diagonal), ``epsilon``,
    ``max_faces`` (null: no decimation), ``decimated`` (whether the surface was decimated first),
    ``bbox_diagonal``; ``backend`` (``pytetwild`` and its version).
    """
    import numpy as np

    from .tetrahedralize import import_pytetwild

    diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    length = options["edge_length"] if options["edge_length"] is not None else options["edge_length_fraction"] * diag
    surface_volume = abs(float(sinfo.signed_volume))
    return {
        **_solid_sizes(tinfo),
        "surface": {"n_vertices": int(len(V)), "n_faces": int(len(F)), "orientation": int(sinfo.orientation),
                    "volume": surface_volume, "min_angle_deg": float(sinfo.min_angle_deg)},
        "volume_ratio": float(tinfo.volume / surface_volume) if surface_volume > 0 else None,
        "edge_length": float(length),
        "edge_length_fraction": float(length / diag),
        "epsilon": float(options["epsilon"]),
        "max_faces": options["max_faces"],
        "decimated": bool(options["max_faces"] is not None and len(F) > options["max_faces"]),
        "bbox_diagonal": diag,
        "backend": {"name": "pytetwild", "version": str(getattr(import_pytetwild(), "__version__", "unknown"))},
    }


def _tetrahedralize_options(args) -> dict:
    """The tetrahedralization options of ``args`` (defaults filled in), checked (UsageError)."""
    length, fraction, epsilon, max_faces = args.edge_length, args.edge_length_fraction, args.epsilon, args.max_faces
    if length is not None and not (math.isfinite(length) and length > 0):
        raise UsageError(f"--edge-length must be a positive length, got {length!r}")
    if fraction is not None and not (math.isfinite(fraction) and 0 < fraction <= 1):
        raise UsageError(f"--edge-length-fraction must lie in (0, 1], got {fraction!r}")
    if epsilon is not None and not (math.isfinite(epsilon) and 0 < epsilon < 1):
        raise UsageError(f"--epsilon must lie in (0, 1), got {epsilon!r}")
    if max_faces is not None and max_faces != 0 and max_faces < 4:
        raise UsageError(f"--max-faces must be 0 (keep every face) or at least 4, got {max_faces}")
    return {"edge_length": length,
            "edge_length_fraction": DEFAULT_EDGE_LENGTH_FRACTION if fraction is None else fraction,
            "epsilon": DEFAULT_EPSILON if epsilon is None else epsilon,
            "max_faces": DEFAULT_MAX_FACES if max_faces is None else (max_faces or None)}


def _require_pytetwild() -> None:
    from .tetrahedralize import import_pytetwild

    import_pytetwild()  # BackendUnavailableError (exit 4) before any work


def _read_surface_stage(src: Path, console: Console):
    t = time.perf_counter()
    V, F = read_surface(src)
    seconds = time.perf_counter() - t
    console.progress(f"reading {src} ({len(V)} vertices, {len(F)} faces) {seconds:.2f} s")
    return V, F, seconds


def _tetrahedralize(V, F, options: dict, *, name: str, console: Console):
    """Tetrahedralize (progress from the module's log records); returns Vt, Tt, TetMeshInfo, seconds."""
    from . import tetrahedralize as tetrahedralize_module
    from .tetvalidation import validate_tet_mesh

    t = time.perf_counter()
    with _progress_from_log(console, tetrahedralize_module.log):
        Vt, Tt = tetrahedralize_module.tetrahedralize(V, F, edge_length=options["edge_length"],
                                                      edge_length_fraction=options["edge_length_fraction"],
                                                      epsilon=options["epsilon"], max_faces=options["max_faces"],
                                                      name=name)
    seconds = time.perf_counter() - t
    tinfo = validate_tet_mesh(Vt, Tt, name=f"{name} (tetrahedralized)")
    console.progress(f"  one solid, boundary genus 0 ({tinfo.n_boundary_vertices} vertices, "
                     f"{tinfo.n_boundary_faces} faces), smallest dihedral angle {tinfo.min_dihedral_deg:.3g}°")
    return Vt, Tt, tinfo, seconds


class _ConsoleLogHandler(logging.Handler):
    """Log records as console lines: INFO as progress, WARNING and above as warnings."""

    def __init__(self, console: Console):
        super().__init__(logging.INFO)
        self.console = console

    def emit(self, record: logging.LogRecord) -> None:
        try:
            if record.levelno >= logging.WARNING:
                self.console.warning(record.getMessage())
            else:
                self.console.progress(record.getMessage())
        except Exception:  # noqa: BLE001 - logging must never break the command
            self.handleError(record)


@contextmanager
def _progress_from_log(console: Console, logger: logging.Logger):
    """Show ``logger``'s INFO records as progress lines, its warnings as warnings, while the block runs.

    Not with debug logging on, which shows them already.
    """
    if console.debug:
        yield
        return
    handler = _ConsoleLogHandler(console)
    level, propagate = logger.level, logger.propagate
    logger.addHandler(handler)
    logger.propagate = False  # shown once, here (not again by logging's last-resort handler)
    if logger.getEffectiveLevel() > logging.INFO:
        logger.setLevel(logging.INFO)
    try:
        yield
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
        logger.propagate = propagate


# --------------------------------------------------------------------------------------------------
# meshparam ball
# --------------------------------------------------------------------------------------------------
def run_ball(args, console: Console) -> int:
    """``meshparam ball IN OUT``: read (tetrahedralize a surface), validate, map onto the unit ball, write."""
    t_start = time.perf_counter()
    src = Path(args.input)
    out = Path(args.output)
    report_path = None if args.report in (None, "-") else Path(args.report)
    histogram = None if args.histogram is None else Path(args.histogram)
    kind = _ball_input_kind(src)

    _check_tet_target(out, "OUT")
    solid_path = out.with_name(f"{out.stem}_solid{out.suffix}") if kind == "surface" else None
    if histogram is not None and histogram.suffix.lower() != ".png":
        raise UsageError(f"--histogram {str(histogram)!r}: the histogram must be a .png file, "
                         f"got extension {histogram.suffix!r}")
    _check_targets(src, [("OUT", out), ("the solid beside OUT", solid_path), ("--report", report_path),
                         ("--histogram", histogram)])
    if kind == "tet":
        _reject_surface_options(args, src)
    options = _tetrahedralize_options(args)
    solver = _resolve_solver(args.solver)
    if histogram is not None:
        _require_matplotlib("--histogram")
    if kind == "surface":
        _require_pytetwild()

    from .tetvalidation import validate_tet_mesh

    seconds = {}
    tet_report = None
    if kind == "surface":
        Vs, Fs, seconds["read"] = _read_surface_stage(src, console)
        sinfo, seconds["validate"] = _validate(Vs, Fs, src.name, console)
        V, T, info, seconds["tetrahedralize"] = _tetrahedralize(Vs, Fs, options, name=src.name, console=console)
        tet_report = tetrahedralize_report(Vs, Fs, sinfo, V, info, options)
        console.progress(f"  the solid's rows are OUT's: it is written beside OUT as {solid_path}")
        name = f"{src.name} (tetrahedralized)"
    else:
        t = time.perf_counter()
        V, T = read_tet_mesh(src)
        seconds["read"] = time.perf_counter() - t
        console.progress(f"reading {src} ({len(V)} vertices, {len(T)} tets) {seconds['read']:.2f} s")
        t = time.perf_counter()
        console.progress("validating")
        info = validate_tet_mesh(V, T, name=src.name)
        seconds["validate"] = time.perf_counter() - t
        inward = ", every tet negatively oriented (kept so in OUT)" if info.flipped_tets else ""
        console.progress(f"  one solid, boundary genus 0 ({info.n_boundary_vertices} vertices, "
                         f"{info.n_boundary_faces} faces){inward}, smallest dihedral angle "
                         f"{info.min_dihedral_deg:.3g}° {seconds['validate']:.2f} s")
        name = src.name

    result, seconds["map"] = _ball_map(V, info, method=args.method, solver=solver, backend=args.backend, name=name,
                                       console=console)

    with StagedOutputs() as staged:
        if solid_path is not None:
            t = time.perf_counter()
            console.progress(f"writing {solid_path}")
            write_tet_mesh(staged.path_for(solid_path), V, T)
            seconds["write_solid"] = time.perf_counter() - t
        t = time.perf_counter()
        console.progress(f"writing {out}")
        write_tet_mesh(staged.path_for(out), result.U, T)  # IN's tets, row for row, orientation as in IN
        seconds["write"] = time.perf_counter() - t
        if histogram is not None:
            t = time.perf_counter()
            console.progress(f"drawing {histogram}")
            draw_stretch_histogram(V, info.T, result.U, staged.path_for(histogram),
                                   title=f"{src.name}: {len(T)} tets, VSEM {args.method}")
            seconds["histogram"] = time.perf_counter() - t
        seconds["total"] = time.perf_counter() - t_start
        report = ball_report(src, out, solid_path, V, info, result, method=args.method, solver=solver,
                             seconds=seconds, tetrahedralization=tet_report)
        text = _write_report(staged, report_path, report)
    console.progress(_ball_summary(seconds["total"], result.metrics))
    if args.report == "-":
        console.result(text)
    return 0


def ball_report(src: Path, out: Path, solid: Path | None, V, info, result, *, method: str, solver: str,
                seconds: dict, tetrahedralization: dict | None) -> dict:
    """JSON-ready report of one ball map.

    Keys: ``meshparam_version``, ``command`` (``ball``), ``input``, ``input_kind`` (``tet`` or
    ``surface``), ``output``, ``solid`` (the tetrahedralized solid written beside OUT, or null),
    ``note`` (how OUT's rows relate to a file), ``n_vertices``, ``n_tets``, ``n_boundary_vertices``,
    ``n_boundary_faces``, ``n_interior_vertices``, ``volume``, ``min_dihedral_deg``, ``flipped_tets``
    (tets of IN that were negatively oriented), ``method``, ``solver``, ``seconds`` (read, validate,
    tetrahedralize for a surface, map, write_solid, write, histogram when drawn, total), ``iterations``,
    ``metrics`` (:func:`meshparam.tetbijectivity.tet_volume_metrics` and the map's own figures),
    ``map`` (:meth:`MapResult.report` without the metrics: energy history, timings, the boundary's
    sphere map) and ``tetrahedralization`` (:func:`tetrahedralize_report`, or null for a tet IN).
    """
    details = result.report()
    details.pop("metrics", None)  # reported once, at the top level
    if solid is None:
        note = "OUT has IN's vertex rows (mapped) and IN's tets, row for row"
    else:
        note = (f"IN is a surface: it was tetrahedralized and the solid written to {solid}; OUT has the solid's "
                "vertex rows (mapped) and its tets, row for row")
    return {
        "meshparam_version": __version__,
        "command": "ball",
        "input": str(src),
        "input_kind": "tet" if solid is None else "surface",
        "output": str(out),
        "solid": None if solid is None else str(solid),
        "note": note,
        **_solid_sizes(info),
        "flipped_tets": int(info.flipped_tets) if solid is None else 0,
        "method": method,
        "solver": solver,
        "seconds": _rounded(seconds),
        "iterations": int(result.iterations),
        "metrics": dict(result.metrics),
        "map": details,
        "tetrahedralization": tetrahedralization,
    }


def _reject_surface_options(args, src: Path) -> None:
    """Usage error for tetrahedralization options given with a tet-mesh IN."""
    given = [flag for flag, value in (("--edge-length", args.edge_length),
                                      ("--edge-length-fraction", args.edge_length_fraction),
                                      ("--epsilon", args.epsilon), ("--max-faces", args.max_faces))
             if value is not None]
    if given:
        raise UsageError(f"{', '.join(given)} {'applies' if len(given) == 1 else 'apply'} only to a surface IN "
                         f"(tetrahedralized first); {str(src)!r} is a tet mesh")


def _ball_input_kind(src: Path) -> str:
    ext = src.suffix.lower()
    if ext in TET_FORMATS:
        return "tet"
    if ext in SURFACE_FORMATS:
        return "surface"
    raise MeshReadError(src.name, f"unknown extension {src.suffix!r}; supported: tet meshes "
                                  f"{', '.join(TET_FORMATS)} or closed surfaces {', '.join(SURFACE_FORMATS)}")


def _ball_map(V, info, *, method: str, solver: str, backend: str, name: str, console: Console):
    from .maps import ball

    console.progress(f"mapping: volume-preserving (VSEM {method}, solver {solver}) ...")
    t = time.perf_counter()
    result = ball.ball_volume_preserving_map(V, info.T, method=method, solver=solver, backend=backend,
                                             validate=False, name=name, return_result=True)
    seconds = time.perf_counter() - t
    console.progress(f"  {result.iterations} iterations, {seconds:.2f} s")
    inverted = int(result.metrics.get("inverted_tets", 0))
    if inverted:
        console.warning(f"{name}: {inverted} of {len(info.T)} tets are inverted in the ball map; the map is "
                        "not bijective")
    folds = int(result.metrics.get("boundary_folded_faces", 0))
    if folds:
        console.warning(f"{name}: {folds} boundary faces fold on the sphere")
    return result, seconds


def _solid_sizes(info) -> dict:
    return {"n_vertices": int(info.n_vertices), "n_tets": int(info.n_tets),
            "n_boundary_vertices": int(info.n_boundary_vertices), "n_boundary_faces": int(info.n_boundary_faces),
            "n_interior_vertices": int(info.n_interior_vertices), "volume": float(info.volume),
            "min_dihedral_deg": float(info.min_dihedral_deg)}


def _ball_summary(total, metrics: dict) -> str:
    def fmt(key):
        value = metrics.get(key)
        return "n/a" if value is None else f"{value:.3g}"

    return (f"done in {total:.2f} s: total volume distortion {fmt('total_volume_distortion')}, volume ratio "
            f"SD {fmt('volume_ratio_sd')}, stretch factor sigma p5-p95 {fmt('sigma_p5')}-{fmt('sigma_p95')}, "
            f"{metrics.get('inverted_tets', 'n/a')} inverted tets, boundary radius error "
            f"{fmt('boundary_radius_error_max')}")


def draw_stretch_histogram(V, T, U, path, *, title: str, bins: int = 100, dpi: int = 110) -> Path:
    """Write a PNG histogram of the normalised stretch factors of a ball map (like the paper's Fig. 6.4).

    ``sigma(tau) = (|tau| / |M|) / (|f(tau)| / |f(M)|)`` (4.16, normalised by the total volumes; 1 for
    a volume-preserving map), on a log-scale x axis symmetric about 1 (out-of-range values are counted
    in the end bins; flat images, sigma = inf, in the last). matplotlib's Agg canvas is used directly
    (no pyplot state); the file is written to ``path`` as is (stage it for atomicity).
    """
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.ticker import FixedLocator, FuncFormatter, NullFormatter

    from .tetlaplacian import tet_volumes

    T = np.asarray(T, dtype=np.int64)
    vs = np.abs(tet_volumes(V, T))
    vf = np.abs(tet_volumes(U, T))
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = (vs / vs.sum()) / (vf / vf.sum())
    sigma = np.where(np.isnan(sigma), np.inf, sigma)
    finite = np.isfinite(sigma) & (sigma > 0)
    logs = np.log10(sigma[finite])
    half = float(np.clip(np.percentile(np.abs(logs), 99.5) if logs.size else 1.0, np.log10(1.25), 3.0))
    edges = np.logspace(-half, half, bins + 1)
    clipped = np.clip(np.where(np.isfinite(sigma), sigma, edges[-1]), edges[0], edges[-1])
    outside = int((~finite).sum() + (np.abs(logs) > half).sum())

    fig = Figure(figsize=(7.5, 4.5), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.hist(clipped, bins=edges, color="#4878a8", edgecolor="#2c4a66", linewidth=0.3)
    ax.set_xscale("log")
    ax.axvline(1.0, color="#c0392b", linewidth=1.0, linestyle="--", label=r"$\sigma = 1$ (volume preserved)")
    ax.set_xlim(edges[0], edges[-1])
    candidates = ((0.7, 0.8, 0.9, 1.0, 1.1, 1.25, 1.4) if half < np.log10(1.6) else
                  (1e-3, 1e-2, 0.1, 0.25, 0.5, 0.8, 1.0, 1.25, 2.0, 4.0, 10.0, 100.0, 1e3))
    ticks = [t for t in candidates if edges[0] <= t <= edges[-1]]
    ax.xaxis.set_major_locator(FixedLocator(ticks))
    ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x:g}"))
    ax.xaxis.set_minor_formatter(NullFormatter())
    ax.set_xlabel(r"normalised stretch factor $\sigma(\tau) = (|\tau|\,/\,|M|)\ /\ (|f(\tau)|\,/\,|f(M)|)$"
                  "  (log scale)")
    ax.set_ylabel("tets")
    p5, p50, p95 = np.percentile(sigma, [5, 50, 95])
    near = 100.0 * float(np.mean((sigma > 0.9) & (sigma < 1.1)))
    text = (f"{len(T)} tets\nmedian {p50:.3g}, 5-95 %: {p5:.3g}-{p95:.3g}\n{near:.1f} % within 1 $\\pm$ 0.1"
            + (f"\n{outside} outside the axis (in the end bins)" if outside else ""))
    ax.text(0.02, 0.97, text, transform=ax.transAxes, va="top", ha="left", fontsize=9,
            bbox={"boxstyle": "round", "facecolor": "white", "alpha": 0.85, "edgecolor": "#999999"})
    ax.legend(loc="upper right", fontsize=9)
    ax.set_title(title, fontsize=11)
    fig.tight_layout()
    path = Path(path)
    with open(path, "xb") as fh:
        fig.savefig(fh, format="png", dpi=dpi)
        fh.flush()
        os.fsync(fh.fileno())
    return path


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
# meshparam demo
# --------------------------------------------------------------------------------------------------
def run_demo(args, console: Console) -> int:
    """``meshparam demo``: map the bundled Spot model, write the maps, a report and a picture."""
    t_start = time.perf_counter()
    folder = Path(args.out)
    if folder.exists() and not folder.is_dir():
        raise UsageError(f"--out {str(folder)!r} exists and is not a folder")
    methods = METHODS if args.method == "both" else (args.method,)
    solver = _resolve_solver("auto")
    from .render import matplotlib_available

    draw = matplotlib_available()

    resource = files("meshparam.data") / "spot.obj"
    with as_file(resource) as spot:
        t = time.perf_counter()
        V, F = read_surface(spot)
        t_read = time.perf_counter() - t
        console.progress(f"reading bundled spot.obj ({len(V)} vertices, {len(F)} faces) {t_read:.2f} s")
        info, t_validate = _validate(V, F, "spot.obj", console)
        results = {}
        for method in methods:
            results[method] = _map(V, F, method=method, algorithm="refined", solver=solver, name="spot.obj",
                                   console=console)

        folder.mkdir(parents=True, exist_ok=True)
        reports = {}
        with StagedOutputs() as staged:
            for method, (result, t_map) in results.items():
                target = folder / f"spot_{method}.obj"
                console.progress(f"writing {target}")
                t = time.perf_counter()
                write_surface(staged.path_for(target), result.U, F)
                seconds = {"read": t_read, "validate": t_validate, "map": t_map,
                           "write": time.perf_counter() - t}
                seconds["total"] = sum(seconds.values())
                reports[method] = sphere_report(Path("meshparam.data/spot.obj"), target, V, F, info, result,
                                                method=method, algorithm="refined" if method == "equiareal"
                                                else None, solver=solver, seconds=seconds)
            picture = folder / "spot.png"
            if draw:
                console.progress(f"drawing {picture}")
                from .render import render_sphere_map

                render_sphere_map(V, F, {m: r.U for m, (r, _) in results.items()}, staged.path_for(picture),
                                  title="Spot (2930 vertices, 5856 faces): faces coloured by log2 area ratio")
            else:
                console.progress(f"skipping {picture}: drawing needs matplotlib (pip install matplotlib)")
            report_file = folder / "report.json"
            with open(staged.path_for(report_file), "x", encoding="utf-8") as fh:
                json.dump({"meshparam_version": __version__, "maps": reports}, fh, indent=2)
                fh.write("\n")
    for method, (result, _) in results.items():
        console.progress(f"{method}: " + _summary(None, result.metrics))
    console.progress(f"done in {time.perf_counter() - t_start:.2f} s; wrote {folder}{os.sep}")
    return 0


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


def _map(V, F, *, method: str, algorithm: str, solver: str, name: str, console: Console, backend: str = "auto"):
    from . import spherical_area_preserving_map, spherical_conformal_map

    console.progress(f"mapping: {_method_label(method, algorithm, solver)} ...")
    t = time.perf_counter()
    if method == "conformal":
        result = spherical_conformal_map(V, F, solver=solver, backend=backend, validate=False, name=name,
                                         return_result=True)
    else:
        result = spherical_area_preserving_map(V, F, method=algorithm, solver=solver, backend=backend,
                                               validate=False, name=name, return_result=True)
    seconds = time.perf_counter() - t
    console.progress(f"  {result.iterations} iterations, {seconds:.2f} s")
    folds = result.metrics.get("folded_faces", 0)
    if folds:
        console.warning(f"{name}: {folds} folded faces remain in the {method} map "
                        f"(repaired {result.repaired_faces}); the map is not bijective")
    return result, seconds


def _method_label(method: str, algorithm, solver: str | None = None) -> str:
    extra = "" if solver is None else f", solver {solver}"
    if method == "conformal":
        return f"conformal (CEM{extra})"
    return f"equiareal (SEM {algorithm or 'refined'}{extra})"


def _summary(total, metrics: dict) -> str:
    head = "" if total is None else f"done in {total:.2f} s: "
    return (f"{head}angle distortion {metrics['angle_distortion_mean_deg']:.3g}° mean "
            f"(SD {metrics['angle_distortion_sd_deg']:.3g}°), area distortion {metrics['area_distortion']:.3g} "
            f"(ratio SD {metrics['area_ratio_sd']:.3g}), {metrics['folded_faces']} folded faces")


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

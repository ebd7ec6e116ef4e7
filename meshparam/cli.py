"""The ``meshparam`` command line (DESIGN.md section 1).

Commands::

    meshparam sphere IN OUT [--method conformal|equiareal] [--algorithm refined|paper]
                            [--solver auto|cholmod|scipy] [--report R.json|-] [--picture P.png]
                            [--quiet] [--debug]
    meshparam demo [--out DIR] [--method conformal|equiareal|both] [--quiet] [--debug]
    meshparam --version

Streams: progress (one line per stage) and errors go to stderr; stdout stays empty, except that
``--report -`` writes the JSON report there (and nothing else).

Exit codes: 0 success; 2 usage error (bad or conflicting arguments, an OUT that is IN, an unknown
output extension, a missing output folder); 3 input rejected (unreadable file or invalid mesh: the
message names the file, the defect and the measured value); 4 a requested backend is unavailable
(``--solver cholmod`` without scikit-sparse, ``--picture`` without matplotlib); 1 anything else (a
bug: a one-line message, the traceback with ``--debug`` or ``MESHPARAM_DEBUG=1``).

Outputs (mesh, report, picture) are first written to temporary files beside their targets and
renamed into place only once all of them are complete, so a failed run leaves no output behind and
never touches IN.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import secrets
import sys
import time
import traceback
from importlib.resources import as_file, files
from pathlib import Path

from . import __version__
from .errors import BackendUnavailableError, MeshParamError, MeshValidationError
from .io import SURFACE_FORMATS, read_surface, write_surface

__all__ = ["main"]

PROG = "meshparam"
METHODS = ("conformal", "equiareal")
ALGORITHMS = ("refined", "paper")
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
    """

    def __init__(self, *, quiet: bool = False):
        self.quiet = quiet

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
class StagedOutputs:
    """Temporary files beside their targets, renamed into place together by :meth:`commit`.

    Each temporary name keeps the target's extension (the writers choose the format by it) and is
    hidden (``.name.<random>.tmp.ext``). On an exception inside the ``with`` block every temporary
    file is removed and no target is touched.
    """

    def __init__(self):
        self._staged: list[tuple[Path, Path]] = []

    def path_for(self, target: Path) -> Path:
        """A fresh temporary path in ``target``'s folder, to be renamed to ``target`` on commit."""
        tmp = target.parent / f".{target.stem}.{secrets.token_hex(6)}.tmp{target.suffix}"
        self._staged.append((tmp, target))
        return tmp

    def commit(self) -> None:
        """Rename every staged file into place (each rename is atomic)."""
        for tmp, target in self._staged:
            os.replace(tmp, target)
        self._staged.clear()

    def discard(self) -> None:
        """Remove the temporary files that exist."""
        for tmp, _ in self._staged:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
        self._staged.clear()

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None:
            self.discard()
        else:
            self.commit()
        return False


# --------------------------------------------------------------------------------------------------
# argument parsing
# --------------------------------------------------------------------------------------------------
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
        description="Spherical parameterizations of closed genus-0 triangle meshes.",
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
    sphere.add_argument("--solver", choices=SOLVERS, default="auto",
                        help="sparse solver (auto: CHOLMOD when installed, else SciPy)")
    sphere.add_argument("--report", metavar="R.json",
                        help="write a JSON report (sizes, seconds, iterations, distortion); '-' for stdout")
    sphere.add_argument("--picture", metavar="P.png",
                        help="write a PNG of the surface and its sphere image (needs matplotlib)")

    demo = sub.add_parser(
        "demo", parents=[common], help="map the bundled Spot model and write a picture",
        description="Map the bundled Spot cow (2930 vertices) with both methods and write "
                    "DIR/spot_conformal.obj, DIR/spot_equiareal.obj, DIR/report.json and DIR/spot.png.")
    demo.add_argument("--out", metavar="DIR", default=DEFAULT_DEMO_DIR,
                      help=f"output folder, created if missing (default ./{DEFAULT_DEMO_DIR})")
    demo.add_argument("--method", choices=METHODS + ("both",), default="both",
                      help="which maps to compute (default both)")
    return parser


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
    console = Console(quiet=getattr(args, "quiet", False))
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    handler = _debug_logging() if debug else None
    try:
        if args.command == "sphere":
            return run_sphere(args, console)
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
    targets = [("OUT", out)] + [(flag, p) for flag, p in (("--report", report_path), ("--picture", picture))
                                if p is not None]
    for flag, p in targets:
        _check_folder(p, flag)
        if _same_file(p, src):
            raise UsageError(f"{flag} {str(p)!r} is the input file {str(src)!r}; refusing to overwrite it")
    for i, (flag_a, a) in enumerate(targets):
        for flag_b, b in targets[i + 1:]:
            if _same_file(a, b):
                raise UsageError(f"{flag_a} and {flag_b} both name {str(a)!r}")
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
                                  solver=solver, name=src.name, console=console)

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


def _map(V, F, *, method: str, algorithm: str, solver: str, name: str, console: Console):
    from . import spherical_area_preserving_map, spherical_conformal_map

    console.progress(f"mapping: {_method_label(method, algorithm, solver)} ...")
    t = time.perf_counter()
    if method == "conformal":
        result = spherical_conformal_map(V, F, solver=solver, validate=False, name=name, return_result=True)
    else:
        result = spherical_area_preserving_map(V, F, method=algorithm, solver=solver, validate=False,
                                               name=name, return_result=True)
    seconds = time.perf_counter() - t
    _check_map(result, F, name=name, method=method)
    console.progress(f"  {result.iterations} iterations, {seconds:.2f} s")
    folds = result.metrics.get("folded_faces", 0)
    if folds:
        console.warning(f"{name}: {folds} folded faces remain in the {method} map "
                        f"(repaired {result.repaired_faces}); the map is not bijective")
    return result, seconds


def _check_map(result, F, *, name: str, method: str) -> None:
    """Refuse a map with non-finite coordinates or one that collapsed (before anything is written)."""
    import numpy as np

    from .errors import NumericalError
    from .geometry import face_areas

    U = np.asarray(result.U)
    if not np.all(np.isfinite(U)):
        raise NumericalError(f"{name}: the {method} map has {int((~np.isfinite(U)).any(axis=1).sum())} "
                             "vertices with non-finite coordinates")
    area = float(face_areas(U, F).sum())
    # a bijective map onto the unit sphere covers it: an inscribed polyhedron has area well above 1% of 4 pi
    if not area > 0.01 * 4.0 * np.pi:
        raise NumericalError(f"{name}: the {method} map collapsed (its image has area {area:.3g}, "
                             f"the sphere {4 * np.pi:.4g})")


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

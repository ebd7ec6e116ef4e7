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
live in one module each: :mod:`meshparam.cli.sphere` (sphere), :mod:`meshparam.cli.solid`
(tetrahedralize, ball), :mod:`meshparam.cli.demo`, :mod:`meshparam.cli.apps` (partition, hollow) and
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
import logging
import os
import sys
import traceback
import warnings

from .. import __version__
from ..errors import BackendUnavailableError, MeshParamError, MeshValidationError
from .common import PROG, Console, UsageError

__all__ = ["main", "build_parser"]


def build_parser() -> argparse.ArgumentParser:
    """The argparse parser of the ``meshparam`` command.

    Returns
    -------
    argparse.ArgumentParser
    """
    shared = argparse.ArgumentParser(add_help=False)
    shared.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                        help="no progress lines on stderr (errors are still shown)")
    shared.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                        help="show tracebacks and debug logging (also: MESHPARAM_DEBUG=1)")

    parser = argparse.ArgumentParser(
        prog=PROG, parents=[shared],
        description="Spherical and ball parameterizations of closed genus-0 triangle meshes and of "
                    "tetrahedral solids with one genus-0 boundary.",
        epilog="exit codes: 0 ok, 1 unexpected error (a bug), 2 usage error, 3 input rejected, "
               "4 backend unavailable")
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    from ..filters.cli import add_subcommands as add_filter_subcommands
    from . import apps, batch, correspond, demo, resample, solid, sphere, volume

    for add in (sphere.add_subcommands, solid.add_subcommands, demo.add_subcommands,
                add_filter_subcommands,  # list, describe, apply, run (meshparam.filters)
                apps.add_subcommands,  # the applications of Sec. 7: partition, hollow
                resample.add_subcommands, correspond.add_subcommands, volume.add_subcommands,
                batch.add_subcommands):  # many meshes on Dask distributed
        add(sub, parents=[shared])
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
    from ..filters.cli import apply_help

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
            from ..progress import reporting

            with reporting(sys.stderr) if not console.quiet else contextlib.nullcontext():
                return _run_command(args, console, debug)
    finally:
        logging.getLogger("meshparam").removeHandler(handler)


def _run_command(args, console: Console, debug: bool) -> int:
    """Run the parsed command; errors become one line on stderr and the contract's exit code."""
    try:
        if hasattr(args, "filters_handler"):
            return args.filters_handler(args, console)
        return args.handler(args, console)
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



"""Command-line glue of the filter layer: ``list``, ``describe``, ``apply`` and ``run``.

``meshparam/cli/dispatch.py`` wires these in with :func:`add_subcommands`; each subcommand stores its handler
as ``args.filters_handler``, to be called as ``args.filters_handler(args, console)``, and the handler
returns the exit code of the contract (DESIGN.md section 1): 0 success; 2 usage error (unknown filter
or parameter, a value of the wrong type or out of range, a malformed pipeline, OUT that is IN); 3 input
rejected (unreadable or invalid mesh, an unmet precondition, a mesh repair cannot fix); 4 a backend is
unavailable (pymeshlab, pytetwild, CHOLMOD, OpenCL); 1 anything else (a bug).

::

    meshparam list [--format table|json|md]
    meshparam describe NAME
    meshparam apply NAME IN OUT [--PARAMETER VALUE ...] [--report R.json|-]
    meshparam run PIPELINE IN OUTDIR [--set FILTER.PARAMETER=VALUE ...]

In ``apply``, each filter parameter is an option named after it (``--max-hole-size 100`` or
``--max_hole_size=100``), parsed with its declared type (booleans ``true``/``false``; lengths ``5%`` or
an absolute number). OUT's extension decides what is written: a surface format writes the current
mesh after the filter (rows as in the MeshSet), a tet format (``.mesh``, ``.msh``, ``.vtu``, ``.vtk``)
its tet mesh (e.g. the solid of ``generate_tetrahedral_mesh``, the ball of the ball map).

Nothing here imports pymeshlab until a subcommand runs, so building the parser stays cheap.
"""
from __future__ import annotations

import argparse
import json
import sys
import traceback
from pathlib import Path

__all__ = ["add_subcommands", "run_apply", "run_describe", "run_list", "run_pipeline_command"]

FORMATS = ("table", "json", "md")


class _Console:
    """Stand-in for ``meshparam.cli.Console`` when called without one."""

    def __init__(self, *, quiet: bool = False):
        self.quiet = quiet

    def progress(self, message: str) -> None:
        if not self.quiet:
            print(message, file=sys.stderr, flush=True)

    def warning(self, message: str) -> None:
        print(f"meshparam: warning: {message}", file=sys.stderr, flush=True)

    def error(self, message: str) -> None:
        print(f"meshparam: error: {' '.join(str(message).split())}", file=sys.stderr, flush=True)

    def result(self, text: str) -> None:
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
        sys.stdout.flush()


class _Usage(Exception):
    """A usage error found here (exit code 2)."""


def add_subcommands(subparsers, *, parents=()):
    """Add ``list``, ``describe``, ``apply`` and ``run`` to an argparse ``subparsers`` object.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        What ``parser.add_subparsers(...)`` returned.
    parents : sequence of argparse.ArgumentParser
        Parent parsers for shared options (e.g. ``--quiet``, ``--debug``).

    Returns
    -------
    dict
        ``{command: subparser}``.

    Notes
    -----
    Each subparser sets ``filters_handler`` (call it as ``args.filters_handler(args, console)``; it
    returns the exit code) and ``command``.
    """
    parents = list(parents)
    made = {}
    p = subparsers.add_parser("list", parents=parents, help="list the filters of the filter layer",
                              description="List meshparam's pymeshlab-style filters with their parameters.")
    p.add_argument("--format", choices=FORMATS, default="table",
                   help="table (default; plain text), json (machine-readable) or md (the README table)")
    p.set_defaults(filters_handler=run_list, command="list")
    made["list"] = p

    p = subparsers.add_parser("describe", parents=parents, help="describe one filter",
                              description="Print a filter's documentation: parameters with types, defaults and "
                                          "ranges, preconditions, outputs.")
    p.add_argument("name", metavar="NAME", help="filter name (see 'meshparam list')")
    p.add_argument("--format", choices=("text", "json"), default="text", help="text (default) or json")
    p.set_defaults(filters_handler=run_describe, command="describe")
    made["describe"] = p

    p = subparsers.add_parser(
        "apply", parents=parents, help="apply one filter to a mesh file",
        description="Load IN into a pymeshlab MeshSet, apply the filter NAME and write the current mesh (a surface "
                    "format) or its tet mesh (.mesh, .msh, .vtu, .vtk) to OUT. Filter parameters follow OUT as "
                    "--PARAMETER VALUE (see 'meshparam describe NAME').",
        epilog="example: meshparam apply meshing_repair_for_parametrization scan.obj fixed.obj --max-hole-size 200")
    p.add_argument("name", metavar="NAME", help="filter name")
    p.add_argument("input", metavar="IN", help="input surface or tet mesh")
    p.add_argument("output", metavar="OUT", help="output surface or tet mesh; must not be IN")
    p.add_argument("--report", metavar="R.json", help="write the filter's outputs as JSON; '-' for stdout")
    p.add_argument("params", nargs=argparse.REMAINDER, metavar="--PARAMETER VALUE",
                   help="filter parameters, parsed by their declared types")
    p.set_defaults(filters_handler=run_apply, command="apply")
    made["apply"] = p

    from .pipeline import shipped_pipelines

    p = subparsers.add_parser(
        "run", parents=parents, help="run a pipeline of native and meshparam filters",
        description="Run a JSON or TOML pipeline (a file, or the name of a shipped one: "
                    f"{', '.join(shipped_pipelines())}) on IN; write the outputs and one JSON report per step "
                    "into OUTDIR (created if missing).")
    p.add_argument("pipeline", metavar="PIPELINE", help="pipeline file (.json, .toml) or shipped pipeline name")
    p.add_argument("input", metavar="IN", help="input surface or tet mesh")
    p.add_argument("outdir", metavar="OUTDIR", help="output folder")
    p.add_argument("--set", action="append", default=[], metavar="FILTER.PARAMETER=VALUE", dest="overrides",
                   help="override a parameter of every step running FILTER (repeatable), e.g. "
                        "--set generate_tetrahedral_mesh.edge_length=10%%")
    p.set_defaults(filters_handler=run_pipeline_command, command="run")
    made["run"] = p
    return made


# --------------------------------------------------------------------------------------------------
def _guarded(body):
    """Run ``body(args, console)`` and map errors to the exit codes of the contract."""
    def handler(args, console=None) -> int:
        console = console or _Console(quiet=getattr(args, "quiet", False))
        debug = bool(getattr(args, "debug", False) or getattr(console, "debug", False))
        try:
            return _run(body, args, console)
        except _Usage as exc:
            console.error(str(exc))
            return 2
        except SystemExit as exc:  # a per-filter argparse parser printed its own message
            return exc.code if isinstance(exc.code, int) else 2
        except OSError as exc:  # cannot write an output (as meshparam.cli: exit code 1, no "bug" hint)
            where = f" {exc.filename!r}" if getattr(exc, "filename", None) else ""
            console.error(f"cannot write{where}: {exc.strerror or exc}")
            if debug:
                traceback.print_exc()
            return 1
        except Exception as exc:  # noqa: BLE001 - mapped to the contract's exit codes
            code = _exit_code(exc)
            if code == 1:
                console.error(f"unexpected {type(exc).__name__}: {exc} -- this is a bug; rerun with --debug for the "
                              "traceback and report it")
            else:
                console.error(str(exc))
            if debug:
                traceback.print_exc()
            return code

    handler.__name__ = body.__name__
    handler.__doc__ = body.__doc__
    return handler


def _run(body, args, console):
    try:
        import pymeshlab  # noqa: F401
    except ImportError as exc:
        from meshparam.errors import BackendUnavailableError

        raise BackendUnavailableError(f"the filter layer needs pymeshlab ({exc}): pip install pymeshlab") from None
    return body(args, console)


def _exit_code(exc) -> int:
    from meshparam.errors import MeshParamError

    if isinstance(exc, MeshParamError):
        return int(exc.exit_code)
    return 1


def _list(args, console) -> int:
    """``meshparam list``: the filters as a table, JSON or the README's markdown table."""
    from . import docs

    if args.format == "json":
        console.result(json.dumps(docs.filters_as_json(), indent=2))
    elif args.format == "md":
        console.result(docs.filter_table_markdown())
    else:
        console.result(docs.filter_table_text())
    return 0


def apply_help(argv) -> int | None:
    """``meshparam apply NAME --help``: NAME's parameters (types, ranges, defaults) instead of the generic
    help; ``None`` when ``argv`` is not such a call."""
    argv = list(argv)
    if len(argv) < 2 or argv[0] != "apply" or argv[1].startswith("-") or not {"-h", "--help"} & set(argv[2:]):
        return None
    from . import docs
    from .registry import get_filter

    try:
        spec = get_filter(argv[1])
    except Exception as exc:  # an unknown name: the registry's message names the close matches
        print(f"meshparam: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    try:
        print(f"usage: meshparam apply {spec.name} IN OUT [--report R.json] [--PARAMETER VALUE ...]\n")
        print(docs.describe_text(spec), flush=True)
    except BrokenPipeError:  # a reader such as 'head' that stopped early
        sys.stdout = None
    return 0


def _describe(args, console) -> int:
    """``meshparam describe NAME``: one filter's documentation."""
    from . import docs
    from .registry import get_filter

    spec = get_filter(args.name)
    if getattr(args, "format", "text") == "json":
        console.result(json.dumps(docs.filter_as_json(spec), indent=2))
    else:
        console.result(docs.describe_text(spec))
    return 0


class _ParamParser(argparse.ArgumentParser):
    """The parser of one filter's parameters; errors become :class:`FilterParameterError`."""

    def __init__(self, *args, filter_name: str, **kwargs):
        super().__init__(*args, **kwargs)
        self.filter_name = filter_name

    def error(self, message):
        from .errors import FilterParameterError

        raise FilterParameterError(self.filter_name, "(command line)", message)


def _looks_like_option(token: str) -> bool:
    if not token.startswith("-") or token == "-":
        return False
    try:
        float(token.rstrip("%"))
        return False  # a negative number is a value
    except ValueError:
        return True


def parse_filter_params(spec, tokens) -> tuple[dict, argparse.Namespace]:
    """``--PARAMETER VALUE`` tokens -> ``(params, extra)``: the filter's parameters (only those given,
    typed) and the general options found among them (``--report``, ``--quiet``, ``--debug``)."""
    from .errors import FilterParameterError

    parser = _ParamParser(prog=f"meshparam apply {spec.name}", add_help=False, filter_name=spec.name,
                          allow_abbrev=False)
    for name, param in spec.parameters.items():
        flags = sorted({f"--{name}", f"--{name.replace('_', '-')}"})
        parser.add_argument(*flags, dest=f"p_{name}", default=argparse.SUPPRESS, metavar=param.type_text)
    parser.add_argument("--report", dest="x_report", default=argparse.SUPPRESS)
    parser.add_argument("-q", "--quiet", dest="x_quiet", action="store_true", default=argparse.SUPPRESS)
    parser.add_argument("--debug", dest="x_debug", action="store_true", default=argparse.SUPPRESS)
    unknown = [t for t in tokens if _looks_like_option(t) and t.split("=", 1)[0] not in parser._option_string_actions]
    if unknown:
        wrong = unknown[0].split("=", 1)[0].lstrip("-")
        raise FilterParameterError(spec.name, wrong,
                                   spec.unknown_detail(wrong, prefix="--", spell=lambda n: n.replace("_", "-")))
    ns = parser.parse_args(tokens)
    # parsed here, not by argparse (which would turn a FilterParameterError into "invalid value")
    params = {k[2:]: spec.parameters[k[2:]].parse(spec.name, v) for k, v in vars(ns).items() if k.startswith("p_")}
    extra = argparse.Namespace(**{k[2:]: v for k, v in vars(ns).items() if k.startswith("x_")})
    return params, extra


def _apply(args, console) -> int:
    """``meshparam apply NAME IN OUT [--PARAMETER VALUE ...]``."""
    import pymeshlab

    from .pipeline import _jsonable, write_json
    from .registry import apply, get_filter
    from .store import TET_EXTENSIONS, load_mesh, save_current_mesh, tet_mesh

    spec = get_filter(args.name)
    params, extra = parse_filter_params(spec, list(args.params or []))
    report_to = getattr(extra, "report", None) or args.report
    if getattr(extra, "quiet", False) and hasattr(console, "quiet"):
        console.quiet = True
    src, out = Path(args.input), Path(args.output)
    if out.resolve() == src.resolve():
        raise _Usage(f"OUT {str(out)!r} is IN; choose another file")
    if report_to not in (None, "-") and Path(report_to).resolve() in (src.resolve(), out.resolve()):
        raise _Usage(f"--report {report_to!r} would overwrite IN or OUT")
    if not out.parent.is_dir():
        raise _Usage(f"OUT {str(out)!r}: folder {str(out.parent)!r} does not exist")
    _writable(out.parent, f"OUT {str(out)!r}")
    if report_to not in (None, "-"):
        _writable(Path(report_to).parent, f"--report {report_to!r}")
    from meshparam.surface.io import SURFACE_FORMATS

    if out.suffix.lower() not in TET_EXTENSIONS and out.suffix.lower() not in SURFACE_FORMATS:
        raise _Usage(f"OUT {str(out)!r}: unknown extension {out.suffix!r}; surfaces: {', '.join(SURFACE_FORMATS)}; "
                     f"tet meshes: {', '.join(TET_EXTENSIONS)}")
    ms = pymeshlab.MeshSet()
    console.progress(f"reading {src}")
    load_mesh(ms, src)
    console.progress(f"applying {spec.name}")
    outputs = apply(ms, spec.name, **params)
    if out.suffix.lower() in TET_EXTENSIONS:
        tets = tet_mesh(ms)
        if tets is None:
            raise _Usage(f"OUT {str(out)!r} is a tet mesh, but {spec.name} left no tet mesh on the current mesh; "
                         "write a surface format instead")
        from meshparam.solid.io import write_tet_mesh

        write_tet_mesh(out, tets[0], tets[1])
    else:
        save_current_mesh(ms, out)
    console.progress(f"wrote {out}")
    if report_to is not None:
        if report_to == "-":
            console.result(json.dumps(_arrays_described(outputs), indent=2, default=str))
        else:
            path = Path(report_to)
            write_json(path, _jsonable(outputs, path.parent, path.stem))
    return 0


def _arrays_described(outputs):
    import numpy as np

    out = {}
    for key, value in outputs.items():
        if isinstance(value, np.ndarray):
            out[key] = {"shape": list(value.shape), "dtype": str(value.dtype)}
        elif isinstance(value, dict):
            out[key] = _arrays_described(value)
        else:
            out[key] = value
    return out


def _run_pipeline(args, console) -> int:
    """``meshparam run PIPELINE IN OUTDIR``."""
    from .pipeline import run_pipeline

    overrides = {}
    for item in args.overrides or []:
        key, sep, value = item.partition("=")
        if not sep or "." not in key:
            raise _Usage(f"--set {item!r}: expected FILTER.PARAMETER=VALUE")
        overrides[key] = value
    outdir = Path(args.outdir)
    if outdir.exists() and not outdir.is_dir():
        raise _Usage(f"OUTDIR {str(outdir)!r} exists and is not a folder")
    _writable(outdir, f"OUTDIR {str(outdir)!r}")
    run_pipeline(args.pipeline, args.input, outdir, progress=console.progress, overrides=overrides or None)
    return 0


def _writable(folder: Path, what: str) -> None:
    """Usage error (exit 2, before any work) when no file can be created in ``folder``."""
    from meshparam.atomic import writable_folder_error

    why = writable_folder_error(folder)
    if why is not None:
        raise _Usage(f"{what} cannot be written: {why}")


run_list = _guarded(_list)
run_describe = _guarded(_describe)
run_apply = _guarded(_apply)
run_pipeline_command = _guarded(_run_pipeline)

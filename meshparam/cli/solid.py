"""``meshparam tetrahedralize IN OUT`` and ``meshparam ball IN OUT``: solids and their ball maps."""
from __future__ import annotations

import logging
import os
import time
from contextlib import contextmanager
from pathlib import Path

from .. import __version__
from ..atomic import StagedOutputs
from ..errors import MeshValidationError
from ..fields import BALL_CELL_FIELDS, BALL_POINT_FIELDS, ball_fields
from ..params import check_options
from ..solid.io import TET_FORMATS, read_tet_mesh, write_tet_mesh
from ..solid.tetrahedralize import DEFAULT_EDGE_LENGTH_FRACTION, DEFAULT_EPSILON, DEFAULT_MAX_FACES
from ..surface.io import SURFACE_FORMATS, read_surface, surface_attributes
from .common import (
    BALL_METHODS,
    Console,
    UsageError,
    add_solver_options,
    add_tetrahedralize_options,
    check_targets,
    check_tet_target,
    require_matplotlib,
    resolve_solver,
    rounded,
    solid_input_kind,
    validate_stage,
    write_report,
)

__all__ = ["run_tetrahedralize", "run_ball", "tetrahedralize_report", "ball_report", "draw_stretch_histogram"]


def add_subcommands(sub, *, parents) -> None:
    """Add ``tetrahedralize`` and ``ball`` to the ``meshparam`` subparsers."""
    formats = ", ".join(SURFACE_FORMATS)
    tet_formats = ", ".join(TET_FORMATS)
    tetra = sub.add_parser(
        "tetrahedralize", parents=parents, help="fill a closed genus-0 surface with tetrahedra (fTetWild)",
        description=f"Fill a closed genus-0 triangle mesh ({formats}) with positively oriented tetrahedra "
                    "using fTetWild (pip install pytetwild). The solid's boundary is fTetWild's remeshed "
                    "envelope of IN (within --epsilon of it), not IN itself, and differs from run to run.")
    tetra.add_argument("input", metavar="IN", help=f"input surface ({formats})")
    tetra.add_argument("output", metavar="OUT", help=f"output tet mesh ({tet_formats})")
    add_tetrahedralize_options(tetra)
    tetra.add_argument("--report", metavar="R.json",
                       help="write a JSON report (sizes, seconds, smallest dihedral angle, the solid's volume "
                            "against the surface's); '-' for stdout")

    ball = sub.add_parser(
        "ball", parents=parents, help="map a tet mesh (or a closed surface) onto the unit ball (VSEM)",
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
    add_solver_options(ball)
    ball.add_argument("--report", metavar="R.json",
                      help="write a JSON report (sizes, seconds per stage, iterations, volume distortion, "
                           "stretch factors, inverted tets); '-' for stdout")
    ball.add_argument("--histogram", metavar="H.png",
                      help="write a PNG histogram of the stretch factors sigma (like Fig. 6.4; needs matplotlib)")
    ball.add_argument("--allow-inverted", action="store_true",
                      help="write the map even where tets stay inverted (or boundary faces folded) after the "
                           "untangling, with a warning; without it such a map is exit 3 (map_not_bijective) and "
                           "nothing is written")
    add_tetrahedralize_options(ball, surface_only=True)
    tetra.set_defaults(handler=run_tetrahedralize)
    ball.set_defaults(handler=run_ball)


def run_tetrahedralize(args, console: Console) -> int:
    """``meshparam tetrahedralize IN OUT``: read, validate, tetrahedralize, write."""
    t_start = time.perf_counter()
    src = Path(args.input)
    out = Path(args.output)
    report_path = None if args.report in (None, "-") else Path(args.report)
    check_tet_target(out, "OUT")
    check_targets(src, [("OUT", out), ("--report", report_path)])
    options = tetrahedralize_options(args)
    require_pytetwild()

    seconds = {}
    V, F, seconds["read"] = read_surface_stage(src, console)
    sinfo, seconds["validate"] = validate_stage(V, F, src.name, console)
    Vt, Tt, tinfo, seconds["tetrahedralize"] = tetrahedralize_stage(V, F, options, name=src.name, console=console)

    with StagedOutputs() as staged:
        t = time.perf_counter()
        console.progress(f"writing {out}")
        write_tet_mesh(staged.path_for(out), Vt, Tt, atomic=False)
        seconds["write"] = time.perf_counter() - t
        seconds["total"] = time.perf_counter() - t_start
        report = {"meshparam_version": __version__, "command": "tetrahedralize", "input": str(src),
                  "output": str(out)}
        report.update(tetrahedralize_report(V, F, sinfo, Vt, tinfo, options))
        report["seconds"] = rounded(seconds)
        text = write_report(staged, report_path, report)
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

    from ..solid.tetrahedralize import import_pytetwild

    diag = float(np.linalg.norm(V.max(axis=0) - V.min(axis=0)))
    length = options["edge_length"] if options["edge_length"] is not None else options["edge_length_fraction"] * diag
    surface_volume = abs(float(sinfo.signed_volume))
    return {
        **solid_sizes(tinfo),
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


def tetrahedralize_options(args) -> dict:
    """The tetrahedralization options of ``args`` (defaults filled in), checked (ParameterError, exit 2)."""
    length, fraction, epsilon, max_faces = args.edge_length, args.edge_length_fraction, args.epsilon, args.max_faces
    given = {"edge_length": length, "edge_length_fraction": fraction, "epsilon": epsilon, "max_faces": max_faces or None}
    check_options("tetrahedralize", {k: v for k, v in given.items() if v is not None or k == "max_faces"}, flags=True)
    return {"edge_length": length,
            "edge_length_fraction": DEFAULT_EDGE_LENGTH_FRACTION if fraction is None else fraction,
            "epsilon": DEFAULT_EPSILON if epsilon is None else epsilon,
            "max_faces": DEFAULT_MAX_FACES if max_faces is None else (max_faces or None)}


def require_pytetwild() -> None:
    from ..solid.tetrahedralize import import_pytetwild

    import_pytetwild()  # BackendUnavailableError (exit 4) before any work


def read_surface_stage(src: Path, console: Console):
    t = time.perf_counter()
    V, F = read_surface(src)
    seconds = time.perf_counter() - t
    console.progress(f"reading {src} ({len(V)} vertices, {len(F)} faces) {seconds:.2f} s")
    dropped = surface_attributes(src)
    if dropped:
        console.warning(f"{src.name} carries {'; '.join(dropped)}: not kept (the solid is made from the geometry)")
    return V, F, seconds


def tetrahedralize_stage(V, F, options: dict, *, name: str, console: Console):
    """Tetrahedralize (progress from the module's log records); returns Vt, Tt, TetMeshInfo, seconds."""
    from ..solid import tetrahedralize as tetrahedralize_module
    from ..solid.validation import validate_tet_mesh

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


def run_ball(args, console: Console) -> int:
    """``meshparam ball IN OUT``: read (tetrahedralize a surface), validate, map onto the unit ball, write."""
    t_start = time.perf_counter()
    src = Path(args.input)
    out = Path(args.output)
    report_path = None if args.report in (None, "-") else Path(args.report)
    histogram = None if args.histogram is None else Path(args.histogram)
    kind = solid_input_kind(src)

    check_tet_target(out, "OUT")
    solid_path = out.with_name(f"{out.stem}_solid{out.suffix}") if kind == "surface" else None
    if histogram is not None and histogram.suffix.lower() != ".png":
        raise UsageError(f"--histogram {str(histogram)!r}: the histogram must be a .png file, "
                         f"got extension {histogram.suffix!r}")
    check_targets(src, [("OUT", out), ("the solid beside OUT", solid_path), ("--report", report_path),
                         ("--histogram", histogram)])
    if kind == "tet":
        reject_surface_options(args, src)
    options = tetrahedralize_options(args)
    solver = resolve_solver(args.solver)
    if histogram is not None:
        require_matplotlib("--histogram")
    if kind == "surface":
        require_pytetwild()

    from ..solid.validation import validate_tet_mesh

    seconds = {}
    tet_report = None
    if kind == "surface":
        Vs, Fs, seconds["read"] = read_surface_stage(src, console)
        sinfo, seconds["validate"] = validate_stage(Vs, Fs, src.name, console)
        V, T, info, seconds["tetrahedralize"] = tetrahedralize_stage(Vs, Fs, options, name=src.name, console=console)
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

    result, seconds["map"] = ball_map_stage(V, info, method=args.method, solver=solver, backend=args.backend, name=name,
                                       console=console, allow_inverted=args.allow_inverted)

    with StagedOutputs() as staged:
        if solid_path is not None:
            t = time.perf_counter()
            console.progress(f"writing {solid_path}")
            write_tet_mesh(staged.path_for(solid_path), V, T, atomic=False)
            seconds["write_solid"] = time.perf_counter() - t
        t = time.perf_counter()
        console.progress(f"writing {out}")
        fields = {}
        if out.suffix.lower() in (".vtu", ".vtk"):  # ParaView colours by these (meshparam.fields)
            point_data, cell_data = ball_fields(V, info.T, result.U)
            fields = {"point_data": point_data, "cell_data": cell_data}
        write_tet_mesh(staged.path_for(out), result.U, T, atomic=False, **fields)  # IN's tets, row for row, orientation as in IN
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
        report["output_fields"] = {"point_data": list(BALL_POINT_FIELDS) if fields else [],
                                   "cell_data": list(BALL_CELL_FIELDS) if fields else []}
        text = write_report(staged, report_path, report)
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
    ``metrics`` (:func:`meshparam.solid.bijectivity.tet_volume_metrics` and the map's own figures),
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
        **solid_sizes(info),
        "flipped_tets": int(info.flipped_tets) if solid is None else 0,
        "method": method,
        "solver": solver,
        "seconds": rounded(seconds),
        "iterations": int(result.iterations),
        "metrics": dict(result.metrics),
        "map": details,
        "tetrahedralization": tetrahedralization,
    }


def reject_surface_options(args, src: Path) -> None:
    """Usage error for tetrahedralization options given with a tet-mesh IN."""
    given = [flag for flag, value in (("--edge-length", args.edge_length),
                                      ("--edge-length-fraction", args.edge_length_fraction),
                                      ("--epsilon", args.epsilon), ("--max-faces", args.max_faces))
             if value is not None]
    if given:
        raise UsageError(f"{', '.join(given)} {'applies' if len(given) == 1 else 'apply'} only to a surface IN "
                         f"(tetrahedralized first); {str(src)!r} is a tet mesh")




def ball_map_stage(V, info, *, method: str, solver: str, backend: str, name: str, console: Console,
              allow_inverted: bool = True):
    """The ball map; a map with inverted tets or folded boundary faces is ``map_not_bijective`` (exit 3)
    unless ``allow_inverted``, which writes it with a warning."""
    from ..maps import ball

    console.progress(f"mapping: volume-preserving (VSEM {method}, solver {solver}) ...")
    t = time.perf_counter()
    result = ball.ball_volume_preserving_map_result(V, info.T, method=method, solver=solver, backend=backend,
                                             validate=False, name=name)
    seconds = time.perf_counter() - t
    console.progress(f"  {result.iterations} iterations, {seconds:.2f} s")
    inverted = int(result.metrics.get("inverted_tets", 0))
    folds = int(result.metrics.get("boundary_folded_faces", 0))
    if (inverted or folds) and not allow_inverted:
        raise MeshValidationError(
            name, "map_not_bijective",
            f"{inverted} of {len(info.T)} tets are inverted and {folds} boundary faces fold in the ball map after "
            f"the untangling ({seconds:.1f} s); nothing written (--allow-inverted writes it with a warning)")
    if inverted:
        console.warning(f"{name}: {inverted} of {len(info.T)} tets are inverted in the ball map; the map is "
                        "not bijective")
    if folds:
        console.warning(f"{name}: {folds} boundary faces fold on the sphere")
    return result, seconds


def solid_sizes(info) -> dict:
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

    from ..solid.laplacian import tet_volumes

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

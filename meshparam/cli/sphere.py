"""``meshparam sphere IN OUT``: a closed genus-0 surface onto the unit sphere (CEM or SEM)."""
from __future__ import annotations

import time
from pathlib import Path

from .. import __version__
from ..atomic import StagedOutputs
from ..fields import SPHERE_FACE_FIELDS, sphere_fields
from ..surface.io import SURFACE_FORMATS, read_surface, surface_attributes, write_surface
from .common import (
    ALGORITHMS,
    METHODS,
    Console,
    UsageError,
    add_solver_options,
    check_mesh_target,
    check_targets,
    require_matplotlib,
    resolve_solver,
    validate_stage,
    write_report,
)

__all__ = ["add_subcommands", "run_sphere", "sphere_report", "written_radius_error"]


def add_subcommands(sub, *, parents) -> None:
    """Add ``sphere`` to the ``meshparam`` subparsers."""
    formats = ", ".join(SURFACE_FORMATS)
    sphere = sub.add_parser(
        "sphere", parents=parents, help="map a closed genus-0 surface onto the unit sphere",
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
    add_solver_options(sphere)
    sphere.add_argument("--report", metavar="R.json",
                        help="write a JSON report (sizes, seconds, iterations, distortion); '-' for stdout")
    sphere.add_argument("--picture", metavar="P.png",
                        help="write a PNG of the surface and its sphere image (needs matplotlib)")
    sphere.set_defaults(handler=run_sphere)


def run_sphere(args, console: Console) -> int:
    """``meshparam sphere IN OUT``: read, validate, map, write (see the module docstring)."""
    t_start = time.perf_counter()
    src = Path(args.input)
    out = Path(args.output)
    report_path = None if args.report in (None, "-") else Path(args.report)
    picture = None if args.picture is None else Path(args.picture)
    uv = getattr(args, "uv", None)

    _check_arguments(args, src, out, report_path, picture)
    solver = resolve_solver(args.solver)
    if picture is not None:
        require_matplotlib("--picture")

    seconds = {}
    t = time.perf_counter()
    V, F = read_surface(src)
    seconds["read"] = time.perf_counter() - t
    console.progress(f"reading {src} ({len(V)} vertices, {len(F)} faces) {seconds['read']:.2f} s")
    dropped = surface_attributes(src)
    if dropped:
        console.warning(f"{src.name} carries {'; '.join(dropped)}: OUT does not keep them (it holds the "
                        f"{'geometry and the texture coordinates of --uv' if uv else 'map'}"
                        f"{', and PLY the fields of the report' if out.suffix.lower() == '.ply' else ''})")

    info, seconds["validate"] = validate_stage(V, F, src.name, console)
    result, seconds["map"] = map_stage(V, F, method=args.method, algorithm=args.algorithm or "refined",
                                  solver=solver, backend=args.backend, name=src.name, console=console,
                                  best_angles=args.best_angles)

    with StagedOutputs() as staged:
        t = time.perf_counter()
        console.progress(f"writing {out}")
        written, fields = _write_map(staged.path_for(out), out, V, F, result.U, uv, console)
        seconds["write"] = time.perf_counter() - t
        if picture is not None:
            t = time.perf_counter()
            console.progress(f"drawing {picture}")
            from ..render import render_sphere_map

            render_sphere_map(V, F, result.U, staged.path_for(picture),
                              title=f"{src.name}: {_method_label(args.method, args.algorithm)} map")
            seconds["picture"] = time.perf_counter() - t
        seconds["total"] = time.perf_counter() - t_start
        report = sphere_report(src, out, V, F, info, result, method=args.method,
                               algorithm=args.algorithm, solver=solver, seconds=seconds)
        report.update(written)
        report["dropped_attributes"] = dropped
        report["output_fields"] = {"vertex": list(fields["vertex_data"]) if fields else [],
                                   "face": list(SPHERE_FACE_FIELDS) if fields else [],
                                   "wedge_uv": uv is not None}
        if uv is not None:
            report["note"] = "OUT is IN's surface (same rows) with the map as per-corner texture coordinates"
        text = write_report(staged, report_path, report)
    console.progress(summary_line(seconds["total"], result.metrics))
    if args.report == "-":
        console.result(text)
    return 0


def _check_arguments(args, src: Path, out: Path, report_path, picture) -> None:
    """Usage errors of ``sphere`` (exit 2) before anything is read."""
    if args.best_angles and args.method != "conformal":
        raise UsageError(f"--best-angles applies only to --method conformal (got --method {args.method})")
    if args.algorithm is not None and args.method != "equiareal":
        raise UsageError(f"--algorithm {args.algorithm} applies only to --method equiareal "
                         f"(got --method {args.method})")
    check_mesh_target(out, "OUT")
    uv = getattr(args, "uv", None)
    if uv is not None and out.suffix.lower() not in (".obj", ".ply"):
        raise UsageError(f"--uv writes texture coordinates, which OBJ and PLY hold; OUT {str(out)!r} is "
                         f"{out.suffix!r}")
    if picture is not None and picture.suffix.lower() != ".png":
        raise UsageError(f"--picture {str(picture)!r}: the picture must be a .png file, "
                         f"got extension {picture.suffix!r}")
    check_targets(src, [("OUT", out), ("--report", report_path), ("--picture", picture)])


def _write_map(path: Path, out: Path, V, F, U, uv, console: Console):
    """Write the sphere map (or, with ``uv``, IN's surface with the map as texture coordinates) to ``path``
    in OUT's format: ``(figures for the report, the fields written)``."""
    written = written_radius_error(U, out) if uv is None else {}
    if out.suffix.lower() == ".stl":
        console.warning(f"{out}: STL stores float32 corners per facet and no vertex rows: the radii written are "
                        f"off 1 by up to {written['output_radius_error_max']:.2g} (not 1e-15), and the rows read "
                        "back follow IN's only if IN is STL too; write PLY (or OBJ, OFF) for exact coordinates")
    fields = {}
    if out.suffix.lower() == ".ply":  # MeshLab shows 'quality'; the source position beside it
        vertex_data, face_data = sphere_fields(V, F, U)
        if uv is not None:  # OUT is IN's surface: the sphere position goes beside it instead
            for k, axis in enumerate("xyz"):
                vertex_data.pop(f"source_{axis}")
                vertex_data[f"sphere_{axis}"] = U[:, k].copy()
        fields = {"vertex_data": vertex_data, "face_data": face_data}
    if uv is None:
        write_surface(path, U, F, atomic=False, **fields)
    else:
        from ..surface.uv import sphere_uv, uv_signed_areas

        UV, seam = sphere_uv(U, F, uv)
        area = uv_signed_areas(UV)
        write_surface(path, V, F, atomic=False, wedge_uv=UV, **fields)
        written = {"uv": {"projection": uv, "seam_faces": int(seam.sum()),
                          "uv_faces_not_positive": int((area <= 0).sum())}}
    return written, fields


def written_radius_error(U, out: Path) -> dict:
    """``output_precision`` (``float32`` for STL, else ``float64``) and ``output_radius_error_max``: the
    largest | |u| - 1 | of the coordinates as OUT stores them (STL rounds them to float32: about 4e-8)."""
    import numpy as np

    stl = out.suffix.lower() == ".stl"
    stored = np.asarray(U, dtype=np.float32).astype(np.float64) if stl else np.asarray(U, dtype=np.float64)
    error = float(np.abs(np.linalg.norm(stored, axis=1) - 1.0).max()) if len(stored) else 0.0
    return {"output_precision": "float32" if stl else "float64", "output_radius_error_max": error}


def sphere_report(src: Path, out: Path | None, V, F, info, result, *, method: str, algorithm, solver: str,
                  seconds: dict) -> dict:
    """JSON-ready report of one sphere map.

    Keys: ``meshparam_version``, ``input``, ``output``, ``n_vertices``, ``n_faces``, ``input_orientation``
    (+1 outward, -1 inward), ``input_min_angle_deg``, ``method`` (``conformal``/``equiareal``),
    ``algorithm`` (``refined``/``paper`` for equiareal, else null), ``best_angles`` (``--best-angles``),
    ``solver`` (the backend used),
    ``seconds`` (per stage: read, validate, map, write, picture when drawn, total), ``iterations``,
    ``repaired_faces``, ``metrics`` (:func:`meshparam.surface.metrics.sphere_distortion`) and ``map`` (the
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
        "best_angles": bool(result.info.get("best_angles", False)),
        "solver": solver,
        "seconds": {k: round(float(v), 6) for k, v in seconds.items()},
        "iterations": int(result.iterations),
        "repaired_faces": int(result.repaired_faces),
        "metrics": dict(result.metrics),
        "map": details,
    }


def map_stage(V, F, *, method: str, algorithm: str, solver: str, name: str, console: Console, backend: str = "auto",
         best_angles: bool = False):
    from .. import spherical_area_preserving_map_result, spherical_conformal_map_result
    from ..maps.conformal import BEST_ANGLES

    console.progress(f"mapping: {_method_label(method, algorithm, solver)}{', best angles' if best_angles else ''} ...")
    t = time.perf_counter()
    if method == "conformal":
        quality = BEST_ANGLES if best_angles else {}
        result = spherical_conformal_map_result(V, F, solver=solver, backend=backend, validate=False, name=name, **quality)
    else:
        result = spherical_area_preserving_map_result(V, F, method=algorithm, solver=solver, backend=backend,
                                               validate=False, name=name)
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


def summary_line(total, metrics: dict) -> str:
    head = "" if total is None else f"done in {total:.2f} s: "
    return (f"{head}angle distortion {metrics['angle_distortion_mean_deg']:.3g}° mean "
            f"(SD {metrics['angle_distortion_sd_deg']:.3g}°), area distortion {metrics['area_distortion']:.3g} "
            f"(ratio SD {metrics['area_ratio_sd']:.3g}), {metrics['folded_faces']} folded faces")

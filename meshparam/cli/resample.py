"""``meshparam resample``: a surface on a level-K icosphere through its sphere map (:mod:`meshparam.surface.resample`)."""
from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..atomic import StagedOutputs
from ..surface.io import SURFACE_FORMATS, read_surface, write_surface
from ..surface.resample import MAX_ICOSPHERE_LEVEL
from .common import (
    METHODS,
    UsageError,
    check_mesh_target,
    check_targets,
    resolve_solver,
    rounded,
    validate_stage,
    write_report,
)

__all__ = ["add_subcommands"]


def add_subcommands(sub, *, parents) -> None:
    """Add ``resample`` to the ``meshparam`` subparsers."""
    formats = ", ".join(SURFACE_FORMATS)
    p = sub.add_parser(
        "resample", parents=parents, help="sample a surface at the vertices of an icosphere through its sphere map",
        description="Map IN onto the unit sphere (or read its map, --map) and sample the surface at the vertices "
                    "of a level-K icosphere through the inverse map: OUT has the icosphere's vertices and faces "
                    "and IN's shape, so every surface resampled at the same K is in one-to-one correspondence. "
                    "A PLY OUT also carries, per vertex, the face of IN it lies in (source_face) and its "
                    "barycentric coordinates there (bary0-2), to carry any per-vertex attribute of IN over.")
    p.add_argument("input", metavar="IN", help=f"closed genus-0 surface ({formats})")
    p.add_argument("output", metavar="OUT", help=f"resampled surface ({formats}); must not be IN")
    p.add_argument("--icosphere", type=int, required=True, metavar="K",
                   help=f"icosphere level, 0 to {MAX_ICOSPHERE_LEVEL} (10 * 4^K + 2 vertices: 6 -> 40,962)")
    p.add_argument("--method", choices=METHODS, default="equiareal",
                   help="sphere map: equiareal (default: samples spread by area, as cortical resampling does) "
                        "or conformal")
    p.add_argument("--map", metavar="MAP", help="a sphere map of IN (its rows, e.g. written by 'meshparam sphere') "
                                                 "instead of computing one")
    p.add_argument("--spharm", type=int, metavar="L",
                   help="also fit real spherical harmonics to degree L (least squares) to the samples' positions: "
                        "OUT_spharm.npz (coefficients ((L+1)^2, 3), degree), its RMS error in the report")
    p.add_argument("--report", metavar="R.json", help="write a JSON report; '-' for stdout")
    p.set_defaults(handler=run_resample, command="resample")


def run_resample(args, console) -> int:
    """``meshparam resample IN OUT --icosphere K``: read, map (or read the map), locate, write."""
    from ..surface.resample import icosphere, resample_surface, spharm_fit

    t_start = time.perf_counter()
    src, out = Path(args.input), Path(args.output)
    report_path = None if args.report in (None, "-") else Path(args.report)
    if not 0 <= args.icosphere <= MAX_ICOSPHERE_LEVEL:
        raise UsageError(f"--icosphere {args.icosphere}: expected an integer in [0, {MAX_ICOSPHERE_LEVEL}]")
    if args.spharm is not None and not 0 <= args.spharm <= 60:
        raise UsageError(f"--spharm {args.spharm}: expected an integer in [0, 60]")
    if args.spharm is not None and (args.spharm + 1) ** 2 > 10 * 4 ** args.icosphere + 2:
        raise UsageError(f"--spharm {args.spharm} needs {(args.spharm + 1) ** 2} samples at least; level "
                              f"{args.icosphere} has {10 * 4 ** args.icosphere + 2}: raise --icosphere")
    check_mesh_target(out, "OUT")
    coeffs = out.with_name(f"{out.stem}_spharm.npz") if args.spharm is not None else None
    for source in (src,) + ((Path(args.map),) if args.map else ()):  # no output over any input
        check_targets(source, [("OUT", out), ("--report", report_path), ("--spharm file", coeffs)])
    seconds = {}
    t = time.perf_counter()
    V, F = read_surface(src)
    seconds["read"] = time.perf_counter() - t
    console.progress(f"reading {src} ({len(V)} vertices, {len(F)} faces) {seconds['read']:.2f} s")
    info, seconds["validate"] = validate_stage(V, F, src.name, console)
    from .sphere import map_stage

    if args.map is not None:
        t = time.perf_counter()
        U, G = read_surface(args.map)
        if U.shape != V.shape or not np.array_equal(G, F):
            raise UsageError(f"--map {args.map!r}: not a map of {src.name} ({len(U)} vertices, {len(G)} faces "
                                  f"against {len(V)}, {len(F)}, or other faces)")
        radius = float(np.abs(np.linalg.norm(U, axis=1) - 1.0).max()) if np.isfinite(U).all() else np.inf
        if not radius <= 1e-6:
            raise UsageError(f"--map {args.map!r}: not on the unit sphere (a radius off 1 by {radius:.3g})")
        seconds["map"] = time.perf_counter() - t
        metrics = None
    else:
        result, seconds["map"] = map_stage(V, F, method=args.method, algorithm="refined", solver=resolve_solver("auto"),
                                      name=src.name, console=console)
        U, metrics = result.U, result.metrics
    t = time.perf_counter()
    P, G = icosphere(args.icosphere)
    console.progress(f"resampling at the {len(P)} vertices of the level-{args.icosphere} icosphere")
    X, face, bary = resample_surface(V, F, U, P, name=f"{args.map or src.name} (sphere map)")
    seconds["resample"] = time.perf_counter() - t
    spharm = None
    if args.spharm is not None:
        t = time.perf_counter()
        spharm = spharm_fit(P, X, args.spharm)
        seconds["spharm"] = time.perf_counter() - t
    with StagedOutputs() as staged:
        t = time.perf_counter()
        fields = {}
        if out.suffix.lower() == ".ply":
            fields = {"vertex_data": {"source_face": face.astype(np.int32), "bary0": bary[:, 0],
                                      "bary1": bary[:, 1], "bary2": bary[:, 2]}}
        write_surface(staged.path_for(out), X, G, atomic=False, **fields)
        if spharm is not None:
            buf = io.BytesIO()
            np.savez(buf, coefficients=spharm["coefficients"], degree=spharm["degree"],
                     basis="real orthonormal Y_lm, column l^2 + l + m; m > 0: sqrt(2) Re, m < 0: sqrt(2) Im")
            with open(staged.path_for(coeffs), "xb") as fh:
                fh.write(buf.getvalue())
        seconds["write"] = time.perf_counter() - t
        seconds["total"] = time.perf_counter() - t_start
        report = {
            "meshparam_version": __version__, "command": "resample", "input": str(src), "output": str(out),
            "n_vertices": int(len(V)), "n_faces": int(len(F)), "icosphere_level": args.icosphere,
            "n_samples": int(len(P)), "n_output_faces": int(len(G)),
            "map": {"method": args.method, "metrics": metrics} if args.map is None else {"file": args.map},
            "spharm": None if spharm is None else {"degree": spharm["degree"], "rms_error": spharm["rms_error"],
                                                   "file": str(coeffs)},
            "output_fields": list(fields.get("vertex_data", {})),
            "seconds": rounded(seconds),
        }
        text = write_report(staged, report_path, report)
    console.progress(f"done in {seconds['total']:.2f} s: {len(P)} samples ({seconds['resample']:.2f} s)"
                     + (f", spherical harmonics to degree {spharm['degree']}: RMS error {spharm['rms_error']:.4g}"
                        if spharm else ""))
    if args.report == "-":
        console.result(text)
    return 0

"""``meshparam partition`` and ``meshparam hollow``: the applications of Sec. 7 from the shell.

Both read a tet mesh (or a closed surface, tetrahedralized first), compute its VSEM ball map (or
read one with ``--map``), and cut the solid through the map (:mod:`meshparam.apps`). Every output
is staged and renamed into place together: a failure leaves nothing half-written.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..atomic import StagedOutputs
from ..fields import ball_fields
from ..params import MAX_PARTS, check_options
from ..progress import stage
from ..solid.io import TET_FORMATS, read_tet_mesh, write_tet_mesh
from ..surface.io import SURFACE_FORMATS, write_surface
from . import solid as solid_command
from .common import (
    BALL_METHODS,
    UsageError,
    add_solver_options,
    add_tetrahedralize_options,
    check_mesh_target,
    check_targets,
    check_tet_target,
    check_writable,
    require_matplotlib,
    resolve_solver,
    rounded,
    solid_input_kind,
    validate_stage,
    write_report,
)

__all__ = ["add_subcommands"]


def add_subcommands(sub, *, parents) -> None:
    """Add ``partition`` and ``hollow`` to the ``meshparam`` subparsers."""
    from ..apps.partition import SCHEMES

    formats = ", ".join(SURFACE_FORMATS)
    tet_formats = ", ".join(TET_FORMATS)
    part = sub.add_parser(
        "partition", parents=parents, help="cut a solid into parts of equal volume (Sec. 7.1)",
        description="Cut a solid into N parts of equal volume by cutting its volume-preserving ball map "
                    "(the paper's Sec. 7.1, Fig. 7.1) and carrying the cuts back. Writes OUTDIR/part_<k><ext> "
                    "(closed, outward-oriented surfaces), OUTDIR/part_<k><tet ext> (their tets), "
                    "OUTDIR/ball<tet ext> (the ball map), OUTDIR/report.json and OUTDIR/parts.png. "
                    f"IN: a tet mesh ({tet_formats}) or a closed genus-0 surface ({formats}), tetrahedralized "
                    "first (then OUTDIR/solid<tet ext> holds the solid).")
    part.add_argument("input", metavar="IN", help=f"tet mesh ({tet_formats}) or closed surface ({formats})")
    part.add_argument("output", metavar="OUTDIR", help="output folder (created if missing)")
    part.add_argument("--parts", type=int, default=8, metavar="N",
                      help=f"number of parts, at most {MAX_PARTS} and at most the tets (default 8; octants: 8)")
    part.add_argument("--scheme", choices=SCHEMES, default="octants",
                      help="octants: the planes x, y, z = 0 of the ball (default); slabs: N - 1 parallel planes "
                           "across --axis; sectors: N half-planes around --axis")
    part.add_argument("--axis", choices=("x", "y", "z"), default="z", help="axis of slabs and sectors (default z)")
    part.add_argument("--no-balance", dest="balance", action="store_false",
                      help="cut the ball at its own equal-volume planes, as the paper does, instead of moving each "
                           "plane until the solid's volume splits exactly; the parts' volumes then show the map's "
                           "volume distortion")
    part.add_argument("--format", dest="surface_format", choices=[f[1:] for f in SURFACE_FORMATS], default="obj",
                      help="format of the part surfaces (default obj)")
    part.add_argument("--tet-format", choices=[f[1:] for f in TET_FORMATS], default="vtu",
                      help="format of the part tet meshes and of the ball map (default vtu)")
    part.add_argument("--no-tets", dest="tets", action="store_false", help="write no tet mesh per part")
    _add_map_options(part)
    part.add_argument("--no-picture", dest="picture", action="store_false", help="draw no parts.png")
    part.set_defaults(handler=run_partition, command="partition")

    hollow = sub.add_parser(
        "hollow", parents=parents, help="hollow a solid to a printable shell (Sec. 7.2)",
        description="Hollow a solid for 3D printing (the paper's Sec. 7.2, Fig. 7.2): the inner wall is the "
                    "preimage, under the volume-preserving ball map, of a concentric sphere, so the cavity holds "
                    "the requested share of the volume and the wall's thickness follows the shape. OUT is the "
                    "shell's surface (outer surface plus inner wall, reversed): watertight, consistently "
                    f"oriented ({formats}; STL or PLY for a slicer). IN: a tet mesh ({tet_formats}) or a closed "
                    "genus-0 surface, tetrahedralized first.")
    hollow.add_argument("input", metavar="IN", help=f"tet mesh ({tet_formats}) or closed surface ({formats})")
    hollow.add_argument("output", metavar="OUT", help=f"shell surface ({formats}); must not be IN")
    size = hollow.add_mutually_exclusive_group()
    size.add_argument("--capacity", type=float, metavar="C",
                      help="cavity volume / solid volume, in (0, 1) (default 0.63, the paper's figure)")
    size.add_argument("--thickness", type=float, metavar="L",
                      help="instead: the thinnest wall wanted, in IN's units (the largest cavity that keeps it)")
    hollow.add_argument("--no-balance", dest="balance", action="store_false",
                        help="use the sphere of radius C^(1/3), as the paper does, instead of the radius at which "
                             "the cavity's volume in the solid is exactly C")
    hollow.add_argument("--cavity", metavar="CAV", help=f"also write the inner wall alone ({formats})")
    hollow.add_argument("--shell-tets", metavar="S", help=f"also write the shell's tets ({tet_formats})")
    hollow.add_argument("--report", metavar="R.json", help="write a JSON report; '-' for stdout")
    hollow.add_argument("--picture", metavar="P.png", help="write a PNG of three cuts through the shell")
    _add_map_options(hollow)
    hollow.set_defaults(handler=run_hollow, command="hollow")


def _add_map_options(parser) -> None:
    parser.add_argument("--map", metavar="MAP", help="ball map of IN (a tet mesh with IN's rows, e.g. written by "
                                                     "'meshparam ball'); computed with VSEM when omitted")
    parser.add_argument("--method", choices=BALL_METHODS, default="refined",
                        help="VSEM variant when the map is computed (default refined)")
    add_solver_options(parser)
    add_tetrahedralize_options(parser, surface_only=True)


# --------------------------------------------------------------------------------------------------
def _load_solid(args, src: Path, console):
    """(V, T, info, name, seconds, tetrahedralization report or None) of IN."""
    from ..solid.validation import validate_tet_mesh

    kind = solid_input_kind(src)
    seconds = {}
    if kind == "tet":
        solid_command.reject_surface_options(args, src)
        t = time.perf_counter()
        V, T = read_tet_mesh(src)
        seconds["read"] = time.perf_counter() - t
        console.progress(f"reading {src} ({len(V)} vertices, {len(T)} tets) {seconds['read']:.2f} s")
        t = time.perf_counter()
        info = validate_tet_mesh(V, T, name=src.name)
        seconds["validate"] = time.perf_counter() - t
        return V, T, info, src.name, seconds, None
    if args.map is not None:
        raise UsageError(f"--map needs a tet mesh IN with the map's rows; {str(src)!r} is a surface")
    options = solid_command.tetrahedralize_options(args)
    solid_command.require_pytetwild()
    Vs, Fs, seconds["read"] = solid_command.read_surface_stage(src, console)
    sinfo, seconds["validate"] = validate_stage(Vs, Fs, src.name, console)
    V, T, info, seconds["tetrahedralize"] = solid_command.tetrahedralize_stage(Vs, Fs, options, name=src.name, console=console)
    return V, info.T, info, f"{src.name} (tetrahedralized)", seconds, solid_command.tetrahedralize_report(Vs, Fs, sinfo, V,
                                                                                                  info, options)


def _ball(args, V, T, info, name, seconds, console):
    """The ball map: read from ``--map`` (its rows checked against IN's ``V`` and ``T``) or computed."""
    from ..errors import MeshValidationError

    if args.map is not None:
        t = time.perf_counter()
        U, TU = read_tet_mesh(Path(args.map))
        seconds["read_map"] = time.perf_counter() - t
        if U.shape != V.shape or not np.array_equal(TU, T):
            raise MeshValidationError(Path(args.map).name, "map_rows",
                                      f"{U.shape[0]} vertices and {TU.shape[0]} tets do not match IN's "
                                      f"{V.shape[0]} vertices and {len(info.T)} tets row for row")
        console.progress(f"read the ball map {args.map}")
        return U, None
    solver = resolve_solver(args.solver)
    result, seconds["map"] = solid_command.ball_map_stage(V, info, method=args.method, solver=solver, backend=args.backend,
                                           name=name, console=console)
    return result.U, result


def run_partition(args, console) -> int:
    """``meshparam partition IN OUTDIR``."""
    from ..apps.partition import equal_volume_partition

    t_start = time.perf_counter()
    src = Path(args.input)
    folder = Path(args.output)
    if folder.exists() and not folder.is_dir():
        raise UsageError(f"OUTDIR {str(folder)!r} exists and is not a folder")
    check_writable(folder, "OUTDIR")
    check_options("equal_volume_partition", {"parts": args.parts, "scheme": args.scheme}, flags=True)
    picture = args.picture and _matplotlib(console)
    V, T, info, name, seconds, tet_report = _load_solid(args, src, console)
    check_options("equal_volume_partition", {"parts": args.parts, "T": info.T}, flags=True)  # before the map
    U, result = _ball(args, V, T, info, name, seconds, console)

    console.progress(f"cutting into {args.parts} parts ({args.scheme}, {'balanced' if args.balance else 'plain'})")
    t = time.perf_counter()
    with stage("cutting the solid through the ball map"):
        part = equal_volume_partition(V, info.T, U, parts=args.parts, scheme=args.scheme, axis=args.axis,
                                      balance=args.balance, name=name, validate=False)
    seconds["partition"] = time.perf_counter() - t
    folder.mkdir(parents=True, exist_ok=True)
    sext, text = "." + args.surface_format, "." + args.tet_format
    digits = len(str(args.parts - 1))
    entries = []
    with StagedOutputs() as staged:
        t = time.perf_counter()
        if tet_report is not None:
            write_tet_mesh(staged.path_for(folder / f"solid{text}"), V, info.T, atomic=False)
        point_data, cell_data = ball_fields(V, info.T, U)  # kept by .vtu / .vtk (meshparam.fields)
        write_tet_mesh(staged.path_for(folder / f"ball{text}"), U, T, atomic=False,  # IN's tet rows, as 'meshparam ball' writes them
                       point_data=point_data, cell_data=cell_data)
        for k, ((Vs, Fs), (Vt, Tt)) in enumerate(zip(part.surfaces, part.solids)):
            stem = f"part_{k:0{digits}d}"
            # each part's index on its faces (PLY) and tets (.vtu / .vtk), for colouring the parts
            write_surface(staged.path_for(folder / f"{stem}{sext}"), Vs, Fs, atomic=False,
                          face_data={"part": np.full(len(Fs), k, dtype=np.int32)})
            if args.tets:
                write_tet_mesh(staged.path_for(folder / f"{stem}{text}"), Vt, Tt, atomic=False,
                               cell_data={"part": np.full(len(Tt), k, dtype=np.int32)})
            entries.append({"index": k, "surface": str(folder / f"{stem}{sext}"),
                            "tets": str(folder / f"{stem}{text}") if args.tets else None,
                            "volume": float(part.volumes[k] * part.volume), "volume_normalized": float(part.volumes[k]),
                            "n_vertices": int(len(Vs)), "n_faces": int(len(Fs)), "n_tets": int(len(Tt)),
                            **surface_topology(Vs, Fs)})
        seconds["write"] = time.perf_counter() - t
        if picture:
            t = time.perf_counter()
            from ..apps.pictures import render_partition

            console.progress(f"drawing {folder / 'parts.png'}")
            render_partition(part.surfaces, staged.path_for(folder / "parts.png"), shares=part.volumes,
                             title=f"{src.name}: {args.parts} parts of equal volume ({args.scheme}), "
                                   f"volume SD {part.volume_sd:.2g}")
            seconds["picture"] = time.perf_counter() - t
        seconds["total"] = time.perf_counter() - t_start
        report = {
            "meshparam_version": __version__, "command": "partition", "input": str(src),
            "input_kind": "surface" if tet_report is not None else "tet", "output": str(folder),
            **solid_command.solid_sizes(info), "scheme": args.scheme, "axis": args.axis, "parts": args.parts,
            "balanced": bool(args.balance), "volumes_normalized": [float(v) for v in part.volumes],
            "volume_sd": part.volume_sd, "volume_max_deviation": float(np.abs(part.volumes - 1 / args.parts).max()),
            "volume_total_normalized": part.volume_total, "cuts": part.levels, "cut_tets": part.cut_tets,
            "part_files": entries, "seconds": rounded(seconds),
            "map": None if result is None else {"method": args.method, "metrics": dict(result.metrics)},
            "tetrahedralization": tet_report,
        }
        write_report(staged, folder / "report.json", report)
    closed = sum(e["closed"] for e in entries)
    console.progress(f"done in {seconds['total']:.2f} s: {args.parts} parts, normalized volumes "
                     f"{min(part.volumes):.6f}-{max(part.volumes):.6f} (SD {part.volume_sd:.3g}, sum "
                     f"{part.volume_total:.9f}), {closed} of {args.parts} closed manifold surfaces; {folder}")
    if closed < args.parts:
        console.warning(f"{args.parts - closed} parts are not closed manifold surfaces (see report.json)")
    return 0


def run_hollow(args, console) -> int:
    """``meshparam hollow IN OUT``."""
    from ..apps.hollow import hollow_shell

    t_start = time.perf_counter()
    src = Path(args.input)
    out = Path(args.output)
    check_mesh_target(out, "OUT")
    cavity_path = None if args.cavity is None else Path(args.cavity)
    tets_path = None if args.shell_tets is None else Path(args.shell_tets)
    report_path = None if args.report in (None, "-") else Path(args.report)
    picture = None if args.picture is None else Path(args.picture)
    if cavity_path is not None:
        check_mesh_target(cavity_path, "--cavity")
    if tets_path is not None:
        check_tet_target(tets_path, "--shell-tets")
    if picture is not None and picture.suffix.lower() != ".png":
        raise UsageError(f"--picture {str(picture)!r}: must be a .png file")
    check_targets(src, [("OUT", out), ("--cavity", cavity_path), ("--shell-tets", tets_path),
                             ("--report", report_path), ("--picture", picture)])
    if picture is not None:
        require_matplotlib("--picture")
    check_options("hollow_shell", {"capacity": args.capacity, "thickness": args.thickness}, flags=True)
    V, T, info, name, seconds, tet_report = _load_solid(args, src, console)
    U, result = _ball(args, V, T, info, name, seconds, console)

    what = f"thinnest wall {args.thickness:g}" if args.thickness is not None else \
        f"capacity {0.63 if args.capacity is None else args.capacity:g}"
    console.progress(f"hollowing ({what}, {'balanced' if args.balance else 'plain'} radius)")
    t = time.perf_counter()
    with stage("cutting the cavity through the ball map"):
        h = hollow_shell(V, info.T, U, capacity=args.capacity, thickness=args.thickness, balance=args.balance, name=name,
                         validate=False)
    seconds["hollow"] = time.perf_counter() - t
    topology = surface_topology(*h.shell)
    with StagedOutputs() as staged:
        t = time.perf_counter()
        write_surface(staged.path_for(out), *h.shell, atomic=False)
        if cavity_path is not None:
            write_surface(staged.path_for(cavity_path), *h.cavity, atomic=False)
        if tets_path is not None:
            write_tet_mesh(staged.path_for(tets_path), *h.shell_solid, atomic=False)
        seconds["write"] = time.perf_counter() - t
        if picture is not None:
            from ..apps.pictures import render_shell_section

            render_shell_section(*h.shell_solid, staged.path_for(picture),
                                 title=f"{src.name}: shell at capacity {h.capacity:.3f}, thinnest wall "
                                       f"{h.min_thickness:.3g}")
        seconds["total"] = time.perf_counter() - t_start
        report = {
            "meshparam_version": __version__, "command": "hollow", "input": str(src),
            "input_kind": "surface" if tet_report is not None else "tet", "output": str(out),
            **solid_command.solid_sizes(info), "balanced": bool(args.balance),
            "requested_capacity": h.requested_capacity, "requested_thickness": h.requested_thickness,
            "capacity": h.capacity, "radius": h.radius, "min_thickness": h.min_thickness, "thickness": h.thickness,
            "shell": {"n_vertices": int(len(h.shell[0])), "n_faces": int(len(h.shell[1])),
                      "n_tets": int(len(h.shell_solid[1])), **topology},
            "cut_tets": h.cut_tets, "thickness_search": h.searches, "seconds": rounded(seconds),
            "map": None if result is None else {"method": args.method, "metrics": dict(result.metrics)},
            "tetrahedralization": tet_report,
        }
        text = write_report(staged, report_path, report)
    console.progress(f"done in {seconds['total']:.2f} s: capacity {h.capacity:.6f}, thinnest wall "
                     f"{h.min_thickness:.4g} (median {h.thickness['median']:.4g}), shell "
                     f"{'watertight' if topology['closed'] else 'NOT closed'}, {topology['components']} "
                     f"surface components; {out}")
    if args.report == "-":
        console.result(text)
    return 0


def surface_topology(V, F) -> dict:
    """``closed`` (every edge in exactly two faces, used once each way), ``components``, ``euler``."""
    from ..surface.validation import _component_sizes

    F = np.asarray(F, dtype=np.int64)
    directed = F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    n = int(F.max()) + 1 if F.size else 0
    key = directed[:, 0] * n + directed[:, 1]
    rev = directed[:, 1] * n + directed[:, 0]
    unique_directed = len(np.unique(key)) == len(key)
    closed = bool(F.size) and unique_directed and bool(np.isin(rev, key).all())
    edges = len(np.unique(np.minimum(key, rev)))
    used = len(np.unique(F))
    components = len(_component_sizes(F, n)) if F.size else 0
    return {"closed": bool(closed), "components": int(components), "euler": int(used - edges + len(F))}


def _matplotlib(console) -> bool:
    from ..render import matplotlib_available

    if matplotlib_available():
        return True
    console.warning("matplotlib is not installed: no picture (pip install matplotlib)")
    return False

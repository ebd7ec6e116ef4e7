"""``meshparam demo``: both sphere maps of the bundled Spot model, a report and a picture."""
from __future__ import annotations

import json
import os
import time
from importlib.resources import as_file, files
from pathlib import Path

from .. import __version__
from ..atomic import StagedOutputs
from ..surface.io import read_surface, write_surface
from .common import DEFAULT_DEMO_DIR, METHODS, Console, UsageError, check_writable, resolve_solver, validate_stage
from .sphere import map_stage, sphere_report, summary_line

__all__ = ["run_demo"]


def add_subcommands(sub, *, parents) -> None:
    """Add ``demo`` to the ``meshparam`` subparsers."""
    demo = sub.add_parser(
        "demo", parents=parents, help="map the bundled Spot model and write a picture",
        description="Map the bundled Spot cow (2930 vertices) with both methods and write "
                    "DIR/spot_conformal.obj, DIR/spot_equiareal.obj, DIR/report.json and DIR/spot.png.")
    demo.add_argument("--out", metavar="DIR", default=DEFAULT_DEMO_DIR,
                      help=f"output folder, created if missing (default ./{DEFAULT_DEMO_DIR})")
    demo.add_argument("--method", choices=METHODS + ("both",), default="both",
                      help="which maps to compute (default both)")
    demo.set_defaults(handler=run_demo)


def run_demo(args, console: Console) -> int:
    """``meshparam demo``: map the bundled Spot model, write the maps, a report and a picture."""
    t_start = time.perf_counter()
    folder = Path(args.out)
    if folder.exists() and not folder.is_dir():
        raise UsageError(f"--out {str(folder)!r} exists and is not a folder")
    check_writable(folder, "--out")
    methods = METHODS if args.method == "both" else (args.method,)
    solver = resolve_solver("auto")
    from ..render import matplotlib_available

    draw = matplotlib_available()

    resource = files("meshparam.data") / "spot.obj"
    with as_file(resource) as spot:
        t = time.perf_counter()
        V, F = read_surface(spot)
        t_read = time.perf_counter() - t
        console.progress(f"reading bundled spot.obj ({len(V)} vertices, {len(F)} faces) {t_read:.2f} s")
        info, t_validate = validate_stage(V, F, "spot.obj", console)
        results = {}
        for method in methods:
            results[method] = map_stage(V, F, method=method, algorithm="refined", solver=solver, name="spot.obj",
                                   console=console)

        folder.mkdir(parents=True, exist_ok=True)
        reports = {}
        with StagedOutputs() as staged:
            for method, (result, t_map) in results.items():
                target = folder / f"spot_{method}.obj"
                console.progress(f"writing {target}")
                t = time.perf_counter()
                write_surface(staged.path_for(target), result.U, F, atomic=False)
                seconds = {"read": t_read, "validate": t_validate, "map": t_map,
                           "write": time.perf_counter() - t}
                seconds["total"] = sum(seconds.values())
                reports[method] = sphere_report(Path("meshparam.data/spot.obj"), target, V, F, info, result,
                                                method=method, algorithm="refined" if method == "equiareal"
                                                else None, solver=solver, seconds=seconds)
            picture = folder / "spot.png"
            if draw:
                console.progress(f"drawing {picture}")
                from ..render import render_sphere_map

                render_sphere_map(V, F, {m: r.U for m, (r, _) in results.items()}, staged.path_for(picture),
                                  title="Spot (2930 vertices, 5856 faces): faces coloured by log2 area ratio")
            else:
                console.progress(f"skipping {picture}: drawing needs matplotlib (pip install matplotlib)")
            report_file = folder / "report.json"
            with open(staged.path_for(report_file), "x", encoding="utf-8") as fh:
                json.dump({"meshparam_version": __version__, "maps": reports}, fh, indent=2)
                fh.write("\n")
    for method, (result, _) in results.items():
        console.progress(f"{method}: " + summary_line(None, result.metrics))
    console.progress(f"done in {time.perf_counter() - t_start:.2f} s; wrote {folder}{os.sep}")
    return 0

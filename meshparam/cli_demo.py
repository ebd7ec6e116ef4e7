"""``meshparam demo``: both sphere maps of the bundled Spot model, a report and a picture."""
from __future__ import annotations

import json
import os
import time
from importlib.resources import as_file, files
from pathlib import Path

from . import __version__
from .atomic import StagedOutputs
from .cli import METHODS, Console, UsageError, _check_writable, _resolve_solver, _validate
from .cli_sphere import _map, _summary, sphere_report
from .io import read_surface, write_surface

__all__ = ["run_demo"]


def run_demo(args, console: Console) -> int:
    """``meshparam demo``: map the bundled Spot model, write the maps, a report and a picture."""
    t_start = time.perf_counter()
    folder = Path(args.out)
    if folder.exists() and not folder.is_dir():
        raise UsageError(f"--out {str(folder)!r} exists and is not a folder")
    _check_writable(folder, "--out")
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

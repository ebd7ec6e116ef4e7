"""``meshparam correspond A B OUT``: every vertex of A to a point of B through both sphere maps."""
from __future__ import annotations

import csv
import io
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..atomic import StagedOutputs
from ..surface.io import SURFACE_FORMATS, read_surface
from .common import METHODS, UsageError, check_targets, resolve_solver, rounded, validate_stage, write_report

__all__ = ["add_subcommands"]


def add_subcommands(sub, *, parents) -> None:
    """Add ``correspond`` to the ``meshparam`` subparsers."""
    formats = ", ".join(SURFACE_FORMATS)
    p = sub.add_parser(
        "correspond", parents=parents, help="map every vertex of one surface to a point of another (sphere maps)",
        description="Map A and B onto the sphere (equiareal by default), align B's map to A's by the rotation that "
                    "best matches the two shapes (or, with --landmarks, by the Möbius transformation taking A's "
                    "landmarks to B's), and write for every vertex of A the face of B it lands in, its "
                    "barycentric coordinates there and its position on B. A bijection when both maps are.")
    p.add_argument("a", metavar="A", help=f"closed genus-0 surface ({formats})")
    p.add_argument("b", metavar="B", help=f"closed genus-0 surface ({formats})")
    p.add_argument("output", metavar="OUT", help="correspondence: .csv (vertex, face, b0, b1, b2, x, y, z) or .npz")
    p.add_argument("--method", choices=METHODS, default="equiareal", help="sphere maps (default equiareal)")
    p.add_argument("--landmarks", metavar="PAIRS.csv",
                   help="vertex pairs 'a,b' (0-based rows of A and B), one a line, at least 3 (a header line is "
                        "allowed)")
    p.add_argument("--report", metavar="R.json", help="write a JSON report; '-' for stdout")
    p.set_defaults(handler=run_correspond, command="correspond")


def _read_pairs(path: Path, na: int, nb: int) -> np.ndarray:
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise UsageError(f"--landmarks {str(path)!r}: unreadable ({exc})") from None
    pairs = []
    for i, row in enumerate(csv.reader(io.StringIO(text)), 1):
        if not row or not "".join(row).strip() or row[0].strip().startswith("#"):
            continue
        try:
            a, b = (int(x) for x in row[:2])
        except ValueError:
            if not pairs and i == 1:
                continue  # a header
            raise UsageError(f"--landmarks {str(path)!r} line {i}: expected two vertex indices, got {row!r}") from None
        if not (0 <= a < na and 0 <= b < nb):
            raise UsageError(f"--landmarks {str(path)!r} line {i}: ({a}, {b}) outside A's {na} or B's {nb} vertices")
        pairs.append((a, b))
    if len(pairs) < 3:
        raise UsageError(f"--landmarks {str(path)!r}: {len(pairs)} pairs; a Möbius alignment needs at least 3")
    pairs = np.array(pairs, dtype=np.int64)
    for col, side in ((0, "A"), (1, "B")):
        values, counts = np.unique(pairs[:, col], return_counts=True)
        if (counts > 1).any():
            raise UsageError(f"--landmarks {str(path)!r}: vertex {int(values[counts > 1][0])} of {side} is a "
                                  "landmark twice (each landmark needs a vertex of its own)")
    return pairs


def run_correspond(args, console) -> int:
    """Read and map both, align, locate, write (one staged output and the report)."""
    from ..surface.correspond import correspond
    from .sphere import map_stage

    t_start = time.perf_counter()
    a, b, out = Path(args.a), Path(args.b), Path(args.output)
    report_path = None if args.report in (None, "-") else Path(args.report)
    if out.suffix.lower() not in (".csv", ".npz"):
        raise UsageError(f"OUT {str(out)!r}: expected a .csv or .npz file")
    landmarks = Path(args.landmarks) if args.landmarks else None
    for src in (a, b) + ((landmarks,) if landmarks else ()):  # no output over any input
        check_targets(src, [("OUT", out), ("--report", report_path)])
    seconds = {}
    surfaces = []
    sizes = []
    for path in (a, b):
        t = time.perf_counter()
        V, F = read_surface(path)
        seconds[f"read_{'a' if path is a else 'b'}"] = time.perf_counter() - t
        sizes.append(len(V))
        surfaces.append((V, F))
    # the landmarks checked before any map is computed
    pairs = _read_pairs(landmarks, *sizes) if landmarks else None
    mapped = []
    for path, (V, F) in zip((a, b), surfaces):
        console.progress(f"{path}: {len(V)} vertices, {len(F)} faces")
        validate_stage(V, F, path.name, console)
        result, s = map_stage(V, F, method=args.method, algorithm="refined", solver=resolve_solver("auto"),
                         name=path.name, console=console)
        seconds[f"map_{'a' if path is a else 'b'}"] = s
        mapped.append((V, F, result))
    (VA, FA, ra), (VB, FB, rb) = mapped
    t = time.perf_counter()
    console.progress("aligning the maps " + ("(Möbius through the landmarks)" if pairs is not None else "(rotation)"))
    res = correspond(VA, FA, ra.U, VB, FB, rb.U, landmarks=pairs)
    seconds["correspond"] = time.perf_counter() - t
    with StagedOutputs() as staged:
        target = staged.path_for(out)
        if out.suffix.lower() == ".npz":
            buf = io.BytesIO()
            np.savez(buf, face=res["face"], bary=res["bary"], points=res["points"])
            with open(target, "xb") as fh:
                fh.write(buf.getvalue())
        else:
            with open(target, "x", encoding="utf-8", newline="") as fh:
                w = csv.writer(fh)
                w.writerow(["vertex", "face", "b0", "b1", "b2", "x", "y", "z"])
                for i, (f, bb, p) in enumerate(zip(res["face"], res["bary"], res["points"])):
                    w.writerow([i, int(f), *(repr(float(x)) for x in bb), *(repr(float(x)) for x in p)])
        seconds["total"] = time.perf_counter() - t_start
        report = {"meshparam_version": __version__, "command": "correspond", "a": str(a), "b": str(b),
                  "output": str(out), "n_vertices_a": int(len(VA)), "n_vertices_b": int(len(VB)),
                  "method": args.method, "alignment": res["alignment"],
                  "rotation": None if res["rotation"] is None else np.asarray(res["rotation"]).tolist(),
                  "shape_rms": res["rms"], "landmarks": None if pairs is None else int(len(pairs)),
                  "landmark_error": res["landmark_error"],
                  "maps": {"a": ra.metrics, "b": rb.metrics}, "seconds": rounded(seconds)}
        text = write_report(staged, report_path, report)
    extra = (f"landmark error {res['landmark_error']['sphere_angle_max_rad']:.2g} rad on the sphere"
             if pairs is not None else f"normalised shape RMS distance {res['rms']:.4g}")
    console.progress(f"done in {seconds['total']:.2f} s: {len(VA)} vertices of {a.name} on {b.name}, {extra}")
    if args.report == "-":
        console.result(text)
    return 0

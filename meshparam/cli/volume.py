"""``meshparam resample-volume``: a field of a solid on an N^3 grid of the unit ball and back
(:mod:`meshparam.solid.resample`)."""
from __future__ import annotations

import io
import time
from pathlib import Path

import numpy as np

from .. import __version__
from ..atomic import StagedOutputs
from ..errors import MeshReadError, MeshValidationError
from ..solid.io import TET_FORMATS, read_tet_mesh
from .common import UsageError, check_targets, rounded, write_report

__all__ = ["add_subcommands"]


def add_subcommands(sub, *, parents) -> None:
    """Add ``resample-volume`` to the ``meshparam`` subparsers."""
    from ..solid.resample import MAX_GRID

    tets = ", ".join(TET_FORMATS)
    p = sub.add_parser(
        "resample-volume", parents=parents, help="a field of a solid on a grid of the unit ball through its ball map",
        description="Sample FIELD, given on SOLID, on the N^3 cell centres of [-1, 1]^3 through the inverse of the "
                    "ball map BALLMAP (NaN outside the ball), then read the grid back at the map's vertices; OUT "
                    "(.npz) holds 'grid', 'back' (the field read back per vertex) and 'axis', the report the "
                    "round-trip error.")
    p.add_argument("solid", metavar="SOLID", help=f"tet mesh ({tets})")
    p.add_argument("ballmap", metavar="BALLMAP", help="its ball map: a tet mesh with SOLID's rows (meshparam ball's OUT)")
    p.add_argument("field", metavar="FIELD",
                   help="a .npy of one value (or row) per vertex or per tet, or a voxel image in SOLID's space: "
                        "a NIfTI .nii / .nii.gz (its affine from the header) or a .npz with 'image' (3-D) and "
                        "'affine' (4 x 4, voxel indices -> coordinates)")
    p.add_argument("output", metavar="OUT", help="output .npz")
    p.add_argument("--grid", type=int, default=64, metavar="N", help=f"cells a side, 2 to {MAX_GRID} (default 64)")
    p.add_argument("--report", metavar="R.json", help="write a JSON report; '-' for stdout")
    p.set_defaults(handler=run_resample_volume, command="resample-volume")


def _load_field(path: Path, n: int, k: int):
    if path.name.lower().endswith((".nii", ".nii.gz")):  # a NIfTI image: its voxels and its affine (nibabel)
        try:
            import nibabel
        except ImportError:
            raise UsageError(f"FIELD {str(path)!r}: reading NIfTI needs nibabel (pip install nibabel)") from None
        try:
            img = nibabel.load(str(path))
            image = np.asarray(img.get_fdata(), dtype=np.float64)
            affine = np.asarray(img.affine, dtype=np.float64)
        except Exception as exc:  # nibabel raises many types for a bad file
            raise MeshReadError(path.name, f"not a readable NIfTI image ({type(exc).__name__}: {exc})") from None
        if image.ndim == 4 and image.shape[3] == 1:
            image = image[..., 0]
        if image.ndim != 3:
            raise MeshReadError(path.name, f"a NIfTI field must be a 3-D image, got shape {image.shape}")
        return "image", image, affine
    try:
        data = np.load(path, allow_pickle=False)
    except (OSError, ValueError) as exc:
        raise UsageError(f"FIELD {str(path)!r}: not a .npy or .npz array file ({exc})") from None
    if isinstance(data, np.lib.npyio.NpzFile):
        with data:
            if "image" not in data or "affine" not in data:
                raise UsageError(f"FIELD {str(path)!r}: a .npz field holds 'image' and 'affine'")
            try:
                image = np.asarray(data["image"], dtype=np.float64)
                affine = np.asarray(data["affine"], dtype=np.float64)
            except (ValueError, TypeError) as exc:
                raise UsageError(f"FIELD {str(path)!r}: 'image' and 'affine' must be numbers ({exc})") from None
        if image.ndim != 3 or affine.shape != (4, 4) or not np.isfinite(affine).all():
            raise UsageError(f"FIELD {str(path)!r}: 'image' must be 3-D and 'affine' a finite 4 x 4 matrix")
        return "image", image, affine
    if data.dtype.kind not in "fiub":
        raise UsageError(f"FIELD {str(path)!r}: expected numbers, got dtype {data.dtype}")
    field = np.asarray(data, dtype=np.float64)
    if field.ndim not in (1, 2) or len(field) not in (n, k) or not np.isfinite(field).all():
        raise UsageError(f"FIELD {str(path)!r}: expected finite values, one per vertex ({n}) or per tet ({k}), "
                              f"got shape {field.shape}")
    return ("vertex" if len(field) == n else "tet"), field, None


def run_resample_volume(args, console) -> int:
    from ..solid.resample import MAX_GRID, field_on_grid, grid_to_solid

    t_start = time.perf_counter()
    solid, ballmap, fpath, out = Path(args.solid), Path(args.ballmap), Path(args.field), Path(args.output)
    report_path = None if args.report in (None, "-") else Path(args.report)
    if not 2 <= args.grid <= MAX_GRID:
        raise UsageError(f"--grid {args.grid}: expected an integer in [2, {MAX_GRID}]")
    if out.suffix.lower() != ".npz":
        raise UsageError(f"OUT {str(out)!r}: expected a .npz file")
    for source in (solid, ballmap, fpath):  # no output over any input
        check_targets(source, [("OUT", out), ("--report", report_path)])
    V, T = read_tet_mesh(solid)
    U, T2 = read_tet_mesh(ballmap)
    if U.shape != V.shape or not np.array_equal(T, T2):
        raise UsageError(f"BALLMAP {str(ballmap)!r} does not have SOLID's rows ({len(U)} vertices, {len(T2)} "
                              f"tets against {len(V)}, {len(T)}, or other tets)")
    if not np.isfinite(U).all():
        raise MeshReadError(ballmap.name, "the ball map's coordinates are not all finite")
    from ..solid.bijectivity import inverted_tet_mask

    inverted = int(inverted_tet_mask(U, T, V=V).sum())
    if inverted:
        raise MeshValidationError(ballmap.name, "map_not_bijective", f"{inverted} tets of the ball map are inverted "
                                  "(App. B.3): it has no inverse")
    kind, field, affine = _load_field(fpath, len(V), len(T))
    if affine is not None and not (np.isfinite(affine).all() and abs(np.linalg.det(affine[:3, :3])) > 1e-300
                                   and np.array_equal(affine[3], [0.0, 0.0, 0.0, 1.0])):
        raise UsageError(f"FIELD {str(fpath)!r}: its affine must be finite, invertible and end in the row "
                              "0 0 0 1")
    if kind == "image" and min(field.shape) < 1:
        raise UsageError(f"FIELD {str(fpath)!r}: the image is empty (shape {field.shape})")
    if kind != "image" and field.ndim == 2 and field.shape[1] < 1:
        raise UsageError(f"FIELD {str(fpath)!r}: rows of no value (shape {field.shape})")
    if not np.isfinite(field).all():
        raise MeshReadError(fpath.name, f"the field holds {int((~np.isfinite(field)).sum())} values that are not finite")
    what = "an image" if kind == "image" else f"a per-{kind}"
    console.progress(f"sampling {what} field of {solid.name} ({len(V)} vertices, {len(T)} tets) on a "
                     f"{args.grid}^3 grid of the ball")
    t = time.perf_counter()
    grid, share = field_on_grid(V, T, U, field, args.grid, kind=kind, affine=affine)
    seconds = {"grid": time.perf_counter() - t}
    t = time.perf_counter()
    back = grid_to_solid(grid, U)
    seconds["back"] = time.perf_counter() - t
    # the round trip against the field at the vertices (a per-tet field: the mean of its tets)
    if kind == "vertex":
        truth = field
    elif kind == "tet":
        count = np.bincount(T.ravel(), minlength=len(V)).astype(float)
        truth = np.stack([np.bincount(T.ravel(), weights=np.repeat(col, 4), minlength=len(V)) / np.maximum(count, 1)
                          for col in field.reshape(len(T), -1).T], axis=1).reshape((len(V),) + field.shape[1:])
    else:
        from scipy.ndimage import map_coordinates

        ijk = (np.linalg.inv(affine) @ np.column_stack([V, np.ones(len(V))]).T)[:3]
        truth = map_coordinates(field, ijk, order=1, mode="nearest")
    diff = back - truth
    span = float(np.ptp(truth)) or 1.0
    error = {"rms": float(np.sqrt(np.mean(diff ** 2))), "max": float(np.abs(diff).max()), "field_range": span,
             "rms_relative": float(np.sqrt(np.mean(diff ** 2)) / span)}
    with StagedOutputs() as staged:
        buf = io.BytesIO()
        axis = (np.arange(args.grid) + 0.5) * (2.0 / args.grid) - 1.0
        np.savez_compressed(buf, grid=grid, back=back, axis=axis)
        with open(staged.path_for(out), "xb") as fh:
            fh.write(buf.getvalue())
        seconds["total"] = time.perf_counter() - t_start
        report = {"meshparam_version": __version__, "command": "resample-volume", "solid": str(solid),
                  "ballmap": str(ballmap), "field": str(fpath), "field_kind": kind, "output": str(out),
                  "grid": args.grid, "cells_held_share": share, "round_trip_error": error,
                  "seconds": rounded(seconds)}
        text = write_report(staged, report_path, report)
    console.progress(f"done in {seconds['total']:.2f} s: {share:.1%} of the ball's cells held; round trip RMS error "
                     f"{error['rms']:.3g} ({error['rms_relative']:.2%} of the field's range)")
    if args.report == "-":
        console.result(text)
    return 0

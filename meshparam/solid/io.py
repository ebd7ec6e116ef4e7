"""Reading and writing tetrahedral meshes (MEDIT, Gmsh, VTU, VTK) with the row order kept.

The contract of DESIGN.md section 1 ("same row order") holds for tets too: :func:`read_tet_mesh`
returns exactly the file's points in the file's order and its tetrahedra in the file's order
(several tetra blocks, as Gmsh or VTU may store, are concatenated in file order). Nothing is merged,
reordered or dropped; unreferenced points are kept.

Other cells (decision, see :func:`read_tet_mesh`): lower-dimensional cells (vertices, edges,
triangles, quads, polygons) are boundary or feature annotations and are ignored; other *volume*
cells (hexahedra, prisms, pyramids, quadratic tets, ...) are rejected with ``non_tetrahedral_cells``,
because ignoring them would silently cut holes into the solid.

:func:`write_tet_mesh` writes to a temporary file in the target's folder and renames it into place,
so an output is never half-written.
"""
from __future__ import annotations

import contextlib
import io
import logging
import os
import re
import warnings
from pathlib import Path

import numpy as np

from ..atomic import atomic_path
from ..errors import MeshParamError, MeshReadError, MeshValidationError
from ..surface.io import refuse_other_format
from .counts import check_declared_counts, check_vtu_inflation

__all__ = ["TET_FORMATS", "read_tet_mesh", "write_tet_mesh"]

log = logging.getLogger(__name__)

TET_FORMATS = (".mesh", ".msh", ".vtu", ".vtk")

# meshio format names. ``.msh`` is written as Gmsh 2.2 (binary): meshio's Gmsh 4.1 writer cannot
# store tets and boundary triangles together without entity tags, and 2.2 is what TetWild & co read.
_READ_FORMAT = {".mesh": "medit", ".msh": "gmsh", ".vtu": "vtu", ".vtk": "vtk"}
_WRITE_FORMAT = {".mesh": "medit", ".msh": "gmsh22", ".vtu": "vtu", ".vtk": "vtk"}

#: Cell types that are ignored on reading (annotations of the boundary, of features or of points).
_IGNORED_CELLS = ("vertex", "line", "line3", "triangle", "triangle6", "quad", "quad8", "quad9", "polygon")


# --------------------------------------------------------------------------------------------------
def read_tet_mesh(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a tetrahedral mesh, keeping the file's rows.

    Parameters
    ----------
    path : str or os.PathLike
        File ending in one of :data:`TET_FORMATS` (case-insensitive): MEDIT ``.mesh`` (ascii),
        Gmsh ``.msh`` (2.2 or 4.1, ascii or binary), VTK XML ``.vtu`` and legacy ``.vtk``.

    Returns
    -------
    V : (n, 3) float64 array
        Points in file order, unreferenced ones included.
    T : (k, 4) int64 array
        Tetrahedra as 0-based point indices, in file order.

    Raises
    ------
    MeshReadError
        Missing or unreadable file, unknown extension, or a file meshio cannot parse (the message
        names the file and meshio's reason).
    MeshValidationError
        ``empty`` (no points), ``no_tetrahedra`` (no tetra cells; the other cell types found are
        listed), ``non_tetrahedral_cells`` (volume cells other than linear tets: type and count),
        ``index_out_of_range`` (count and first offending value), ``not_3d`` (points of dimension
        other than 3). The mesh is named by the file name.

    Notes
    -----
    Vertex, edge, triangle, quad and polygon cells are ignored (a MEDIT file from TetGen or libigl
    carries its boundary triangles; :func:`meshparam.solid.validation.boundary_faces` recomputes them
    from the tets). MEDIT ``MeshVersionFormatted 1`` means single precision, and meshio parses it as
    float32; the ascii digits are then read again in double precision, so nothing the file holds is
    lost.

    Examples
    --------
    >>> V, T = read_tet_mesh("spot_tet.mesh")  # doctest: +SKIP
    >>> V.shape, T.shape  # doctest: +SKIP
    ((2304, 3), (8103, 4))
    """
    import meshio

    path = Path(path)
    name = path.name
    ext = path.suffix.lower()
    if ext not in _READ_FORMAT:
        raise MeshReadError(name, f"unknown extension {path.suffix!r}; supported: {', '.join(TET_FORMATS)}")
    if not path.exists():
        raise MeshReadError(name, f"no such file: {str(path)!r}")
    if not path.is_file() or not os.access(path, os.R_OK):
        raise MeshReadError(name, f"cannot read {str(path)!r}: not a readable file")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise MeshReadError(name, f"cannot read {str(path)!r}: {exc.strerror or exc}") from None
    refuse_other_format(data, ext, name)
    check_declared_counts(data, ext, name)
    if ext == ".vtu":
        check_vtu_inflation(data, name)
    said = io.StringIO()
    try:
        # meshio warns about skipped MEDIT keywords, and prints its own "Warning: ..." lines (rich, on
        # stderr: cells it cannot handle, unclosed sections): kept off the terminal, logged at debug level
        with warnings.catch_warnings(), contextlib.redirect_stderr(said), contextlib.redirect_stdout(said):
            warnings.simplefilter("ignore")
            # the format module's reader: meshio.read() prints and calls sys.exit(1) on a ReadError
            mesh = getattr(meshio, _READ_FORMAT[ext]).read(str(path))
    except Exception as exc:  # meshio raises ReadError, ValueError, IndexError, ... on bad input
        text = " ".join(str(exc).split())  # one line
        reason = f"{type(exc).__name__}: {text}" if text else f"meshio {type(exc).__name__}"
        raise MeshReadError(name, f"cannot parse {str(path)!r} as {_READ_FORMAT[ext]}: {reason}") from None

    if said.getvalue().strip():
        log.debug("%s: meshio said: %s", name, " ".join(said.getvalue().split()))
    points = np.asarray(mesh.points)
    if points.ndim != 2 or points.shape[0] == 0:
        raise MeshValidationError(name, "empty", f"the file has no points (points shape {points.shape})")
    if points.shape[1] != 3:
        raise MeshValidationError(name, "not_3d", f"points have dimension {points.shape[1]}, expected 3")
    V = np.ascontiguousarray(points, dtype=np.float64)
    if ext == ".mesh" and points.dtype == np.float32:
        V = _medit_points_float64(path, V)

    tets, others, volume_cells = [], {}, {}
    for block in mesh.cells:
        if block.type == "tetra":
            tets.append(np.asarray(block.data).reshape(-1, 4))
        elif block.type in _IGNORED_CELLS:
            others[block.type] = others.get(block.type, 0) + len(block.data)
        else:
            volume_cells[block.type] = volume_cells.get(block.type, 0) + len(block.data)
    if volume_cells:
        found = ", ".join(f"{c} {t}" for t, c in volume_cells.items())
        raise MeshValidationError(name, "non_tetrahedral_cells",
                                  f"the file holds volume cells other than linear tetrahedra ({found}); "
                                  "only tetra cells are supported")
    if not tets or sum(len(t) for t in tets) == 0:
        found = ", ".join(f"{c} {t}" for t, c in others.items()) or "no cells"
        raise MeshValidationError(name, "no_tetrahedra", f"the file has no tetrahedra ({found})")
    if others:
        log.debug("%s: ignored cells %s", name, others)
    T = np.ascontiguousarray(np.concatenate(tets), dtype=np.int64)
    bad = (T < 0) | (T >= len(V))
    if bad.any():
        rows = np.flatnonzero(bad.any(axis=1))
        t0 = int(rows[0])
        raise MeshValidationError(
            name, "index_out_of_range",
            f"{rows.size} {'tet refers' if rows.size == 1 else 'tets refer'} to missing points (tet {t0} has "
            f"0-based index {int(T[t0][bad[t0]][0])}; the file has {len(V)} points)")
    return V, T


def write_tet_mesh(path, V, T, *, boundary_faces=None, atomic: bool = True, point_data=None,
                   cell_data=None) -> None:
    """Write a tetrahedral mesh atomically, the format chosen by the extension.

    Parameters
    ----------
    path : str or os.PathLike
        Output file ending in one of :data:`TET_FORMATS`. Coordinates are stored exactly in every
        format: MEDIT as ascii ``MeshVersionFormatted 2`` with 17 significant digits, Gmsh as binary
        2.2, VTU (zlib-compressed binary) and VTK (binary legacy) as float64.
    V : (n, 3) float array
    T : (k, 4) int array
        0-based tetrahedra, written in this order.
    boundary_faces : (m, 3) int array, optional
        Triangles written as a second cell block after the tets (e.g. the outward boundary from
        :func:`meshparam.solid.validation.boundary_faces`). Readers that expect them (TetGen-style MEDIT
        files) get them; :func:`read_tet_mesh` ignores them.
    atomic : bool
        Write to a temporary file beside ``path`` and rename it into place (default). ``False`` writes
        ``path`` itself, for a path that is already a temporary one (:class:`meshparam.atomic.StagedOutputs`).
    point_data, cell_data : dict of str to array, optional
        Per-vertex arrays ((n,) or (n, c)) and per-tet arrays ((k,) or (k, c)), written by VTU and VTK
        only (ParaView colours by them; the boundary faces' block gets NaN or 0); MEDIT and Gmsh files
        have no place for them and ignore them.

    Raises
    ------
    MeshParamError
        Unknown extension, arrays of the wrong shape, or indices outside ``[0, n)``; nothing is
        written then.
    OSError
        The folder does not exist or is not writable; nothing is left behind.

    Notes
    -----
    The data go to a temporary file in the same folder (its name ends in the same extension, and the
    format is passed to meshio explicitly), renamed over ``path`` with :func:`os.replace` once
    complete. On any failure the temporary file is removed and ``path`` is left as it was.
    """
    import meshio

    path = Path(path)
    ext = path.suffix.lower()
    if ext not in _WRITE_FORMAT:
        raise MeshParamError(
            f"{path.name}: cannot write extension {path.suffix!r}; supported: {', '.join(TET_FORMATS)}")
    V = np.asarray(V)
    if V.ndim != 2 or V.shape[1] != 3 or V.dtype.kind not in "fiu":
        raise MeshParamError(f"{path.name}: V must be a numeric (n, 3) array, got {V.shape} {V.dtype}")
    V = np.ascontiguousarray(V, dtype=np.float64)
    T = _index_array(T, 4, "T", path.name, len(V))
    cell_data_in = cell_data
    cells = [("tetra", T)]
    cell_data = {"gmsh:physical": [np.ones(len(T), dtype=np.int64)],
                 "gmsh:geometrical": [np.ones(len(T), dtype=np.int64)]}
    if boundary_faces is not None:
        F = _index_array(boundary_faces, 3, "boundary_faces", path.name, len(V))
        cells.append(("triangle", F))
        cell_data["gmsh:physical"].append(np.full(len(F), 2, dtype=np.int64))
        cell_data["gmsh:geometrical"].append(np.full(len(F), 2, dtype=np.int64))
    fmt = _WRITE_FORMAT[ext]
    points = {}
    if fmt != "gmsh22":
        cell_data = {}
    if fmt in ("vtu", "vtk"):
        points, cell_data = _vtk_data(point_data, cell_data_in, len(V), len(T), cells, path.name)
    mesh = meshio.Mesh(V, cells, point_data=points, cell_data=cell_data)
    if not atomic:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            meshio.write(path, mesh, file_format=fmt)
        return
    with atomic_path(path) as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        meshio.write(tmp, mesh, file_format=fmt)


def _vtk_data(point_data, cell_data, n: int, k: int, cells, name: str):
    """meshio's ``point_data`` and ``cell_data`` (one array per cell block) of VTU/VTK outputs."""
    points, per_cell = {}, {}
    for key, values in (point_data or {}).items():
        values = np.asarray(values)
        if values.shape[:1] != (n,):
            raise MeshParamError(f"{name}: point data {key!r} has {values.shape[:1]} rows, expected {n}")
        points[str(key)] = values
    for key, values in (cell_data or {}).items():
        values = np.asarray(values)
        if values.shape[:1] != (k,):
            raise MeshParamError(f"{name}: cell data {key!r} has {values.shape[:1]} rows, expected {k} (one per tet)")
        blocks = [values]
        for _, block in cells[1:]:  # the boundary faces carry no value of a tet
            fill = np.nan if values.dtype.kind == "f" else 0
            blocks.append(np.full((len(block),) + values.shape[1:], fill, dtype=values.dtype))
        per_cell[str(key)] = blocks
    return points, per_cell


# --------------------------------------------------------------------------------------------------
def _index_array(A, width: int, what: str, name: str, n: int) -> np.ndarray:
    A = np.asarray(A)
    if A.ndim != 2 or A.shape[1] != width or (A.size and A.dtype.kind not in "iu"):
        raise MeshParamError(f"{name}: {what} must be an (m, {width}) integer array, got {A.shape} {A.dtype}")
    A = np.ascontiguousarray(A, dtype=np.int64)
    if A.size and (A.min() < 0 or A.max() >= n):
        raise MeshParamError(f"{name}: {what} indices must lie in [0, {n - 1}], got [{A.min()}, {A.max()}]")
    return A


_MEDIT_VERTICES = re.compile(rb"^[ \t]*Vertices[ \t]*\r?$", re.MULTILINE)


def _medit_points_float64(path: Path, V32: np.ndarray) -> np.ndarray:
    """The ``Vertices`` block of an ascii MEDIT file parsed in double precision.

    Falls back to meshio's float32 values if the block cannot be found or does not agree with them
    (e.g. a layout this small parser does not know).
    """
    try:
        data = path.read_bytes()
    except OSError:
        return V32
    match = _MEDIT_VERTICES.search(data)
    if match is None:
        return V32
    n = len(V32)
    tokens = data[match.end():].split(maxsplit=1 + 4 * n)
    try:
        if int(tokens[0]) != n:
            return V32
        V = np.array(tokens[1:1 + 4 * n], dtype=np.float64).reshape(n, 4)[:, :3]
    except (ValueError, IndexError):
        return V32
    if not np.allclose(V, V32, rtol=1e-6, atol=1e-30 + 1e-6 * np.abs(V32).max()):
        return V32
    return np.ascontiguousarray(V)


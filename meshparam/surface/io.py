"""Reading and writing triangle surfaces (OBJ, OFF, PLY, STL) with the row order kept.

The contract of DESIGN.md section 1 ("same row order") starts here: for OBJ, OFF and PLY,
:func:`read_surface` returns exactly the file's vertices in the file's order and its faces in the
file's order. Nothing is merged, reordered, dropped or triangulated; a polygon with more than three
corners is an error. STL is the one exception: it stores every facet with its own three corners and
no shared vertices, so exactly coincident corners are merged (in order of first appearance) to rebuild
the vertex rows.

Each format has its module in :mod:`meshparam.surface.formats`. The text formats are first parsed by
:mod:`meshparam.surface.textscan` (NumPy on the file's bytes, about four
times the file's size); a file it does not parse exactly goes through the token-by-token path,
whose messages name the offending value.

:func:`write_surface` writes to a temporary file in the target's folder and renames it into place, so
an output is never half-written.
"""
from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np

from ..atomic import write_atomic
from ..errors import MeshParamError, MeshReadError, MeshValidationError
from .formats import obj, off, ply, stl

__all__ = ["SURFACE_FORMATS", "read_surface", "write_surface", "surface_attributes", "sniff_format",
           "refuse_other_format"]

SURFACE_FORMATS = (".obj", ".off", ".ply", ".stl")


# --------------------------------------------------------------------------------------------------
# public API
# --------------------------------------------------------------------------------------------------
def read_surface(path) -> tuple[np.ndarray, np.ndarray]:
    """Read a triangle surface, keeping the file's rows.

    Parameters
    ----------
    path : str or os.PathLike
        File ending in one of :data:`SURFACE_FORMATS` (case-insensitive). OBJ (``f`` entries ``i``,
        ``i/j``, ``i//k``, ``i/j/k``, negative relative indices), OFF (also ``COFF``/``NOFF``/``STOFF``
        headers and ``#`` comments), PLY (ascii, binary little and big endian) and STL (ascii, binary).

    Returns
    -------
    V : (n, 3) float64 array
        Vertex positions, in file order (for STL: coincident corners merged, first appearance first).
    F : (m, 3) int64 array
        Triangles as 0-based vertex indices, in file order.

    Raises
    ------
    MeshReadError
        Missing or unreadable file, unknown extension, parse failure (the message names the file and
        the line or byte offset).
    MeshValidationError
        ``empty`` (no vertices or no faces), ``non_triangle_faces`` (a face with other than three
        corners: count, first face and its size), ``index_out_of_range`` (count and first offending
        value). The mesh is named by the file name.

    Examples
    --------
    >>> V, F = read_surface("spot.obj")  # doctest: +SKIP
    >>> V.shape, F.shape  # doctest: +SKIP
    ((2930, 3), (5856, 3))
    """
    path = Path(path)
    name = path.name
    ext = path.suffix.lower()
    if ext not in _READERS:
        raise MeshReadError(name, f"unknown extension {path.suffix!r}; supported: {', '.join(SURFACE_FORMATS)}")
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise MeshReadError(name, f"no such file: {str(path)!r}") from None
    except OSError as exc:
        raise MeshReadError(name, f"cannot read {str(path)!r}: {exc.strerror or exc}") from None
    refuse_other_format(data, ext, name)
    V, F = _READERS[ext](data, name)
    V = np.ascontiguousarray(V, dtype=np.float64).reshape(-1, 3)
    F = np.ascontiguousarray(F, dtype=np.int64).reshape(-1, 3)
    if len(V) == 0 or len(F) == 0:
        raise MeshValidationError(name, "empty", f"the file has {len(V)} vertices and {len(F)} faces")
    return V, F


def write_surface(path, V, F, *, atomic: bool = True, vertex_data=None, face_data=None, wedge_uv=None) -> None:
    """Write a triangle surface atomically, the format chosen by the extension.

    Parameters
    ----------
    path : str or os.PathLike
        Output file ending in one of :data:`SURFACE_FORMATS`. OBJ and OFF are text with full precision
        (``%.17g``, so they read back bit for bit); PLY is binary little-endian with double coordinates
        (exact); STL is binary with float32 coordinates (the format's only precision).
    V : (n, 3) float array
    F : (m, 3) int array
        0-based triangles.
    atomic : bool
        Write to a temporary file beside ``path`` and rename it into place (default). ``False`` writes
        ``path`` itself, for a path that is already a temporary one (:class:`meshparam.atomic.StagedOutputs`).
    vertex_data, face_data : dict of str to (n,) / (m,) array, optional
        Extra per-vertex / per-face properties, written by PLY only (``double`` for floats, ``uchar``
        for uint8 such as ``red``, ``green``, ``blue``, ``alpha``; MeshLab reads ``quality`` as the
        vertex or face quality); the other formats have no place for them and ignore them.
    wedge_uv : (m, 3, 2) float array, optional
        Texture coordinates of every face corner (:func:`meshparam.surface.uv.sphere_uv`): OBJ writes them as
        ``vt`` lines and ``f v/vt`` faces, PLY as MeshLab's per-face ``texcoord`` list (float32); OFF
        and STL cannot hold them (an error).

    Raises
    ------
    MeshParamError
        Unknown extension (names it and the supported ones), arrays of the wrong shape, or indices
        outside ``[0, n)``; nothing is written then.
    OSError
        The folder does not exist or is not writable; nothing is left behind.

    Notes
    -----
    The data go to a temporary file in the same folder, renamed over ``path`` with :func:`os.replace`
    once complete. On any failure the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    ext = path.suffix.lower()
    if ext not in _WRITERS:
        raise MeshParamError(
            f"{path.name}: cannot write extension {path.suffix!r}; supported: {', '.join(SURFACE_FORMATS)}"
        )
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3:
        raise MeshParamError(f"{path.name}: V must have shape (n, 3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3 or (F.size and F.dtype.kind not in "iu"):
        raise MeshParamError(f"{path.name}: F must be an (m, 3) integer array, got {F.shape} {F.dtype}")
    F = F.astype(np.int64, copy=False)
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        raise MeshParamError(
            f"{path.name}: F indices must lie in [0, {len(V) - 1}], got [{F.min()}, {F.max()}]"
        )
    if wedge_uv is not None:
        wedge_uv = np.asarray(wedge_uv, dtype=np.float64)
        if wedge_uv.shape != (len(F), 3, 2) or not np.isfinite(wedge_uv).all():
            raise MeshParamError(f"{path.name}: wedge_uv must be a finite ({len(F)}, 3, 2) array, got {wedge_uv.shape}")
        if ext not in (".obj", ".ply"):
            raise MeshParamError(f"{path.name}: {_EXT_NAMES[ext]} cannot hold texture coordinates; write OBJ or PLY")
    if ext == ".ply" and (vertex_data or face_data or wedge_uv is not None):
        def writer(fh, V, F):
            ply.write_ply(fh, V, F, vertex_data, face_data, wedge_uv)
    elif ext == ".obj" and wedge_uv is not None:
        def writer(fh, V, F):
            obj.write_obj(fh, V, F, wedge_uv)
    else:
        writer = _WRITERS[ext]
    if atomic:
        write_atomic(path, lambda fh: writer(fh, V, F))
    else:
        with open(path, "xb") as fh:
            writer(fh, V, F)


#: PLY properties that are the geometry (everything else a PLY carries is an attribute).
_PLY_GEOMETRY = {"vertex": {"x", "y", "z"}, "face": {"vertex_indices", "vertex_index"}}


def surface_attributes(path) -> list[str]:
    """What the surface file ``path`` carries besides vertices and faces, as readable phrases (empty when
    nothing): OBJ ``vt`` / ``vn`` lines and materials, PLY properties beyond the coordinates and the
    corner lists (normals, colours, UVs, quality, ...), OFF's colours, normals and texture coordinates
    (``C``/``N``/``ST`` headers). :func:`read_surface` reads only the geometry; the commands name these
    as dropped.
    """
    path = Path(path)
    ext = path.suffix.lower()
    try:
        with open(path, "rb") as fh:
            head = fh.read(1 << 16)
            data = head + fh.read() if ext == ".obj" else head
    except OSError:
        return []
    found = []
    if ext == ".obj":
        for key, what in ((b"vt", "texture coordinates (vt)"), (b"vn", "normals (vn)")):
            count = data.count(b"\n" + key + b" ") + data.startswith(key + b" ")
            if count:
                found.append(f"{count} {what}")
        if b"\nmtllib " in data or data.startswith(b"mtllib ") or b"\nusemtl " in data:
            found.append("materials (mtllib/usemtl)")
    elif ext == ".ply" and b"end_header" in head:
        element = None
        extra = {}
        for line in head[:head.index(b"end_header")].decode("ascii", "replace").splitlines():
            tok = line.split()
            if tok[:1] == ["element"] and len(tok) >= 2:
                element = tok[1]
            elif tok[:1] == ["property"] and element is not None and len(tok) >= 3:
                name = tok[-1]
                if name not in _PLY_GEOMETRY.get(element, set()):
                    extra.setdefault(element, []).append(name)
        for element, names in extra.items():
            found.append(f"{element} properties {', '.join(names)}")
    elif ext == ".off":
        m = re.match(rb"[ \t\r\n]*(ST)?(C)?(N)?(4)?(n)?OFF", head)
        if m:
            found += [what for flag, what in ((m.group(1), "texture coordinates (ST)"), (m.group(2), "colours (C)"),
                                              (m.group(3), "normals (N)")) if flag]
    return found


# --------------------------------------------------------------------------------------------------
# the format that a file's first bytes announce
# --------------------------------------------------------------------------------------------------
#: What a file's first bytes say it is (checked in this order), for the message of a misnamed file.
_MAGIC = (
    (re.compile(rb"ply[ \t]*\r?\n"), "PLY", ".ply"),
    (re.compile(rb"[ \t\r\n]*(ST)?C?N?4?n?OFF(?![A-Za-z])"), "OFF", ".off"),
    (re.compile(rb"[ \t\r\n]*solid(?![A-Za-z])", re.IGNORECASE), "STL", ".stl"),
    (re.compile(rb"[ \t\r\n]*MeshVersionFormatted"), "MEDIT tet mesh", ".mesh"),
    (re.compile(rb"[ \t\r\n]*\$MeshFormat"), "Gmsh", ".msh"),
    (re.compile(rb"[ \t\r\n]*(<\?xml|<VTKFile)"), "VTK XML", ".vtu"),
    (re.compile(rb"[ \t\r\n]*# vtk DataFile"), "legacy VTK", ".vtk"),
)
_EXT_NAMES = {".obj": "OBJ", ".off": "OFF", ".ply": "PLY", ".stl": "STL", ".mesh": "MEDIT", ".msh": "Gmsh",
              ".vtu": "VTK XML", ".vtk": "legacy VTK"}


def sniff_format(data: bytes) -> tuple[str, str] | None:
    """``(format name, usual extension)`` that the first bytes of ``data`` announce, or None.

    Only formats with a signature are recognised (OBJ and header-less OFF have none); a binary STL is
    recognised by its size (84 bytes plus 50 per facet, the count at byte 80).
    """
    head = data[:256]
    for pattern, fmt, ext in _MAGIC:
        if pattern.match(head):
            return fmt, ext
    if len(data) >= 84 and len(data) == 84 + 50 * struct.unpack_from("<I", data, 80)[0]:
        return "STL", ".stl"
    return None


def refuse_other_format(data: bytes, ext: str, name: str) -> None:
    """A MeshReadError when the content announces another format than the extension does."""
    if ext == ".stl" and len(data) >= 84 and len(data) == 84 + 50 * struct.unpack_from("<I", data, 80)[0]:
        return  # a binary STL: its 80-byte header is free text, whatever it starts with
    found = sniff_format(data)
    if found is None or found[1] == ext:
        return
    start = data[:12].split(b"\n")[0].decode("ascii", "replace").strip()
    raise MeshReadError(name, f"not {_a(_EXT_NAMES.get(ext, ext))} file: it starts with {start!r}, as "
                              f"{_a(found[0])} file does; rename it to {found[1]}")


def _a(fmt: str) -> str:
    return ("an " if fmt[:1] in "AEIOSU" else "a ") + fmt  # S: 'an STL'



_READERS = {".obj": obj.read_obj, ".off": off.read_off, ".ply": ply.read_ply, ".stl": stl.read_stl}
_WRITERS = {".obj": obj.write_obj, ".off": off.write_off, ".ply": ply.write_ply, ".stl": stl.write_stl}

"""Reading and writing triangle surfaces (OBJ, OFF, PLY, STL) with the row order kept.

The contract of DESIGN.md section 1 ("same row order") starts here: for OBJ, OFF and PLY,
:func:`read_surface` returns exactly the file's vertices in the file's order and its faces in the
file's order. Nothing is merged, reordered, dropped or triangulated; a polygon with more than three
corners is an error. STL is the one exception: it stores every facet with its own three corners and
no shared vertices, so exactly coincident corners are merged (in order of first appearance) to rebuild
the vertex rows.

The text formats are first parsed by :mod:`meshparam.textscan` (NumPy on the file's bytes, about four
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

from . import textscan
from .atomic import write_atomic
from .errors import MeshParamError, MeshReadError, MeshValidationError

__all__ = ["SURFACE_FORMATS", "read_surface", "write_surface"]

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
    _refuse_other_format(data, ext, name)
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
        Texture coordinates of every face corner (:func:`meshparam.uv.sphere_uv`): OBJ writes them as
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
            _write_ply(fh, V, F, vertex_data, face_data, wedge_uv)
    elif ext == ".obj" and wedge_uv is not None:
        def writer(fh, V, F):
            _write_obj(fh, V, F, wedge_uv)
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
# shared helpers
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


def _refuse_other_format(data: bytes, ext: str, name: str) -> None:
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


def _decode(data: bytes) -> str:
    return data.decode("utf-8", errors="replace")


def _check_polygon_sizes(sizes: np.ndarray, name: str) -> None:
    """Raise ``non_triangle_faces`` if any face has other than 3 corners (sizes in file order)."""
    bad = np.flatnonzero(sizes != 3)
    if bad.size:
        first = int(bad[0])
        raise MeshValidationError(
            name,
            "non_triangle_faces",
            f"{bad.size} {'face is not a triangle' if bad.size == 1 else 'faces are not triangles'} "
            f"(face {first} has {int(sizes[first])} vertices); "
            "triangulate first",
        )


def _check_range(F: np.ndarray, raw: np.ndarray, n_vertices: int, name: str, *, base: int) -> None:
    """Raise ``index_out_of_range`` for indices outside ``[0, n_vertices)``; ``raw`` are the file's values."""
    bad = (F < 0) | (F >= n_vertices)
    if bad.any():
        rows = np.flatnonzero(bad.any(axis=1))
        f0 = int(rows[0])
        value = int(raw.reshape(-1, 3)[f0][bad[f0]][0])
        lo, hi = base, n_vertices - 1 + base
        raise MeshValidationError(
            name,
            "index_out_of_range",
            f"{rows.size} {'face refers' if rows.size == 1 else 'faces refer'} to missing vertices (face {f0} has index {value}; "
            f"the file has {n_vertices} vertices, valid indices {lo}..{hi})",
        )


def _floats(tokens, name: str, what: str) -> np.ndarray:
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        for t in tokens if not tokens or isinstance(tokens[0], str) else (x for r in tokens for x in r):
            try:
                float(t)
            except ValueError:
                raise MeshReadError(name, f"cannot parse {what} value {t!r} as a number") from None
        raise MeshReadError(name, f"cannot parse {what} values") from None


def _ints(tokens, name: str, what: str) -> np.ndarray:
    try:
        return np.fromiter(map(int, tokens), dtype=np.int64, count=len(tokens))
    except ValueError:
        for t in tokens:
            try:
                int(t)
            except ValueError:
                raise MeshReadError(name, f"cannot parse {what} {t!r} as an integer") from None
        raise
    except OverflowError:  # beyond int64: no file can hold that many vertices
        big = next(t for t in tokens if not _INT64_MIN <= int(t) <= _INT64_MAX)
        defect = "index_out_of_range" if "index" in what else "non_triangle_faces"
        raise MeshValidationError(name, defect, f"{what} {big} is beyond the 64-bit integer range") from None


_INT64_MIN, _INT64_MAX = int(np.iinfo(np.int64).min), int(np.iinfo(np.int64).max)


# --------------------------------------------------------------------------------------------------
# OBJ
# --------------------------------------------------------------------------------------------------
_OBJ_V = re.compile(r"^[ \t]*v(?=[ \t]|$)([^\n]*)", re.MULTILINE)
_OBJ_F = re.compile(r"^[ \t]*f(?=[ \t]|$)([^\n]*)", re.MULTILINE)


def _read_obj(data: bytes, name: str):
    fast = _read_obj_fast(data, name)
    if fast is not None:
        return fast
    text = _decode(data)
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    if "\\\n" in text:  # line continuation
        text = text.replace("\\\n", " ")
    vbodies, fbodies = _OBJ_V.findall(text), _OBJ_F.findall(text)
    if "#" in text:  # trailing comments
        vbodies = [b.partition("#")[0] for b in vbodies]
        fbodies = [b.partition("#")[0] for b in fbodies]
    vrows = [b.split() for b in vbodies]
    short = [k for k, r in enumerate(vrows) if len(r) < 3]
    if short:
        raise MeshReadError(name, f"vertex {short[0]} has fewer than 3 coordinates: {' '.join(vrows[short[0]])!r}")
    if all(len(r) == 3 for r in vrows):
        V = _floats([t for r in vrows for t in r], name, "vertex").reshape(-1, 3)
    else:  # 'v x y z w' or 'v x y z r g b': the position is the first three
        V = _floats([t for r in vrows for t in r[:3]], name, "vertex").reshape(-1, 3)
    frows = [b.split() for b in fbodies]
    sizes = np.fromiter(map(len, frows), dtype=np.int64, count=len(frows))
    _check_polygon_sizes(sizes, name)
    tokens = [t for r in frows for t in r]
    if any("/" in t for t in tokens):
        tokens = [t.partition("/")[0] for t in tokens]
    raw = _ints(tokens, name, "face index").reshape(-1, 3)
    F = raw - 1
    if (raw < 0).any():  # relative indices count back from the last vertex defined before the face
        vpos = [m.start() for m in _OBJ_V.finditer(text)]
        fpos = [m.start() for m in _OBJ_F.finditer(text)]
        base = np.searchsorted(np.asarray(vpos), np.asarray(fpos))[:, None]
        F = np.where(raw < 0, base + raw, F)
    _check_range(F, raw, len(V), name, base=1)  # index 0 maps to -1: out of range
    return V, F


def _read_obj_fast(data: bytes, name: str):
    """The OBJ reader on NumPy (:mod:`meshparam.textscan`); None where the exact path must decide."""
    if b"\\\n" in data or b"\\\r\n" in data or data.count(b"\r") != data.count(b"\r\n"):
        return None  # line continuations, old Mac line ends
    buf = np.frombuffer(data, dtype=np.uint8)
    starts = textscan.line_starts(buf)
    head, nxt = starts[:-1], starts[1:]
    if not len(head):
        return None
    c0 = buf[head]
    if np.isin(c0, (9, 32)).any():  # indented lines
        return None
    c1 = buf[np.minimum(head + 1, len(buf) - 1)]
    keyword = (head + 1 >= nxt) | np.isin(c1, (9, 10, 11, 12, 13, 32))
    vlines = np.flatnonzero(keyword & (c0 == ord("v")))
    flines = np.flatnonzero(keyword & (c0 == ord("f")))
    got = textscan.numbers(buf, head[vlines] + 1, nxt[vlines], np.float64, comment=True, per_span=3)
    if got is None:
        return None
    counts, values = got
    short = np.flatnonzero(counts < 3)
    if short.size:
        k = int(short[0])
        row = _decode(data[head[vlines[k]] + 1:nxt[vlines[k]]]).partition("#")[0].split()
        raise MeshReadError(name, f"vertex {k} has fewer than 3 coordinates: {' '.join(row)!r}")
    if (counts == 3).all():
        V = values.reshape(-1, 3)
    else:  # 'v x y z w' or 'v x y z r g b': the position is the first three
        V = values[(np.cumsum(counts) - counts)[:, None] + np.arange(3)]
    got = textscan.numbers(buf, head[flines] + 1, nxt[flines], np.int64, comment=True, slash=True, per_span=3)
    if got is None:
        return None
    sizes, F = got
    _check_polygon_sizes(sizes, name)
    F = F.reshape(-1, 3)
    if (F < 0).any():  # relative indices count back from the last vertex defined before the face
        raw = F.copy()
        F = np.where(raw < 0, np.searchsorted(vlines, flines)[:, None] + raw, raw - 1)
        _check_range(F, raw, len(V), name, base=1)
        return V, F
    F -= 1  # in place: the file's values are F + 1
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        _check_range(F, F + 1, len(V), name, base=1)
    return V, F


def _write_obj(fh, V, F, wedge_uv=None):
    fh.write(b"# written by meshparam\n")
    if len(V):
        fh.write((("v %.17g %.17g %.17g\n" * len(V)) % tuple(V.ravel().tolist())).encode("ascii"))
    if wedge_uv is not None and len(F):
        # one vt per distinct (u, v) (wedges of a vertex share it away from a seam), faces 'f v/vt ...'
        uv, index = np.unique(wedge_uv.reshape(-1, 2), axis=0, return_inverse=True)
        fh.write((("vt %.17g %.17g\n" * len(uv)) % tuple(uv.ravel().tolist())).encode("ascii"))
        pairs = np.stack([F + 1, index.reshape(-1, 3) + 1], axis=2).ravel().tolist()
        fh.write((("f %d/%d %d/%d %d/%d\n" * len(F)) % tuple(pairs)).encode("ascii"))
    elif len(F):
        fh.write((("f %d %d %d\n" * len(F)) % tuple((F + 1).ravel().tolist())).encode("ascii"))


# --------------------------------------------------------------------------------------------------
# OFF
# --------------------------------------------------------------------------------------------------
_OFF_HEADER = re.compile(r"^(ST)?(C)?(N)?(4)?(n)?OFF$")


def _off_header(lines, name: str):
    """Counts ``(nv, nf)`` and how many of ``lines`` (stripped, comments gone) the header takes.

    ``lines`` may be a lazy sequence; a header spread over more than a few lines is read all the same.
    """
    head_at = next((k for k, ln in enumerate(lines) if ln), None)
    if head_at is None:
        raise MeshValidationError(name, "empty", "the file has no content")
    first = lines[head_at]
    head = first.split()
    match = _OFF_HEADER.match(head[0])
    if match:
        if match.group(4) or match.group(5) or "BINARY" in head[1:]:
            raise MeshReadError(name, f"unsupported OFF variant {first!r} (only 3-D ascii OFF)")
        counts, pos = head[1:], head_at + 1
    elif head[0].lstrip("+-").isdigit():
        counts, pos = [], head_at
    else:
        raise MeshReadError(name, f"not an OFF file: first line {first!r}")
    while len(counts) < 2 and pos < len(lines):
        counts += lines[pos].split()
        pos += 1
    try:
        nv, nf = int(counts[0]), int(counts[1])
    except (ValueError, IndexError):
        raise MeshReadError(name, f"cannot read the vertex and face counts from {' '.join(counts)!r}") from None
    if nv < 0 or nf < 0:
        raise MeshReadError(name, f"the header declares {nv} vertices and {nf} faces: counts cannot be negative")
    return nv, nf, pos


def _off_short(name, nv, nf, found_v, found_f):
    return MeshReadError(
        name, f"the header declares {nv} vertices and {nf} faces, but the file ends after "
        f"{found_v} vertex lines and {found_f} face lines"
    )


def _read_off(data: bytes, name: str):
    fast = _read_off_fast(data, name)
    if fast is not None:
        return fast
    text = _decode(data)
    raw_lines = text.splitlines()
    if "#" in text:
        raw_lines = [ln.partition("#")[0] for ln in raw_lines]
    lines = [s for s in (ln.strip() for ln in raw_lines) if s]
    nv, nf, pos = _off_header(lines, name)
    vlines = lines[pos:pos + nv]
    flines = lines[pos + nv:pos + nv + nf]
    if len(vlines) < nv or len(flines) < nf:
        raise _off_short(name, nv, nf, len(vlines), len(flines))
    vrows = [ln.split() for ln in vlines]
    short = [k for k, r in enumerate(vrows) if len(r) < 3]
    if short:
        raise MeshReadError(name, f"vertex {short[0]} ({vlines[short[0]]!r}) has fewer than 3 coordinates")
    V = _floats([r[:3] for r in vrows], name, "vertex").reshape(-1, 3)
    frows = [ln.split() for ln in flines]
    sizes = _ints([r[0] for r in frows], name, "face size")
    _check_polygon_sizes(sizes, name)
    short = [k for k, r in enumerate(frows) if len(r) < 4]
    if short:
        raise MeshReadError(name, f"face {short[0]} ({flines[short[0]]!r}) lists fewer than 3 indices")
    raw = _ints([t for r in frows for t in r[1:4]], name, "face index").reshape(-1, 3)
    _check_range(raw, raw, len(V), name, base=0)
    return V, raw


class _LazyLines:
    """The stripped, comment-free text of a file's lines, decoded one at a time (for the OFF header)."""

    def __init__(self, data: bytes, starts: np.ndarray):
        self.data, self.starts = data, starts

    def __len__(self):
        return len(self.starts) - 1

    def __getitem__(self, k):
        return _decode(self.data[self.starts[k]:self.starts[k + 1]]).partition("#")[0].strip()

    def __iter__(self):
        return (self[k] for k in range(len(self)))


def _integral(values: np.ndarray):
    """``values`` as int64 when all are integers below 2**53 (exact in float64), else None."""
    if values.size and not (np.all(np.abs(values) < 2.0 ** 53) and np.all(values == np.floor(values))):
        return None
    return values.astype(np.int64)


def _read_off_fast(data: bytes, name: str):
    """The OFF reader on NumPy (:mod:`meshparam.textscan`); None where the exact path must decide."""
    if data.count(b"\r") != data.count(b"\r\n"):
        return None
    buf = np.frombuffer(data, dtype=np.uint8)
    starts = textscan.line_starts(buf)
    lines = _LazyLines(data, starts)
    nv, nf, pos = _off_header(lines, name)  # a missing or bad header is the same error on both paths
    got = textscan.numbers(buf, starts[pos:-1], starts[pos + 1:], np.float64, comment=True)
    if got is None:
        return None
    counts, values = got
    offset = np.cumsum(counts) - counts
    content = np.flatnonzero(counts > 0)
    if len(content) < nv + nf:
        raise _off_short(name, nv, nf, min(nv, len(content)), max(0, len(content) - nv))
    vl, fl = content[:nv], content[nv:nv + nf]
    short = np.flatnonzero(counts[vl] < 3)
    if short.size:
        k = int(short[0])
        raise MeshReadError(name, f"vertex {k} ({lines[pos + vl[k]]!r}) has fewer than 3 coordinates")
    V = values[offset[vl][:, None] + np.arange(3)]
    sizes = _integral(values[offset[fl]])
    if sizes is None:
        return None
    _check_polygon_sizes(sizes, name)
    short = np.flatnonzero(counts[fl] < 4)
    if short.size:
        k = int(short[0])
        raise MeshReadError(name, f"face {k} ({lines[pos + fl[k]]!r}) lists fewer than 3 indices")
    raw = _integral(values[offset[fl][:, None] + np.arange(1, 4)])
    if raw is None:
        return None
    _check_range(raw, raw, len(V), name, base=0)
    return V, raw


def _write_off(fh, V, F):
    fh.write(f"OFF\n{len(V)} {len(F)} 0\n".encode("ascii"))
    if len(V):
        fh.write((("%.17g %.17g %.17g\n" * len(V)) % tuple(V.ravel().tolist())).encode("ascii"))
    if len(F):
        fh.write((("3 %d %d %d\n" * len(F)) % tuple(F.ravel().tolist())).encode("ascii"))


# --------------------------------------------------------------------------------------------------
# PLY (own reader: meshio groups mixed polygon sizes, which would lose the face order)
# --------------------------------------------------------------------------------------------------
_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
    "int64": "i8", "uint64": "u8",
}

_STRUCT_CODES = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I",
                 "i8": "q", "u8": "Q", "f4": "f", "f8": "d"}


def _ply_header(data: bytes, name: str):
    end = re.search(rb"end_header[ \t]*\r?\n", data)
    if not data.startswith(b"ply") or end is None:
        raise MeshReadError(name, "not a PLY file (no 'ply' magic or no 'end_header')")
    fmt, elements = None, []
    for line in _decode(data[:end.start()]).splitlines()[1:]:
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info"):
            continue
        try:
            if tok[0] == "format":
                fmt = tok[1]
            elif tok[0] == "element":
                elements.append((tok[1], int(tok[2]), []))
                if elements[-1][1] < 0:
                    raise ValueError
            elif tok[0] == "property" and tok[1] == "list":
                elements[-1][2].append((tok[4], _PLY_TYPES[tok[2]], _PLY_TYPES[tok[3]]))
            elif tok[0] == "property":
                elements[-1][2].append((tok[2], _PLY_TYPES[tok[1]], None))
            else:
                raise ValueError
        except (IndexError, KeyError, ValueError):
            raise MeshReadError(name, f"cannot parse PLY header line {line!r}") from None
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise MeshReadError(name, f"unknown PLY format {fmt!r}")
    for elem, _, props in elements:
        names = [p[0] for p in props]
        twice = sorted({n for n in names if names.count(n) > 1})
        if twice:
            raise MeshReadError(name, f"PLY element {elem!r} declares property {twice[0]!r} more than once")
    return fmt, elements, end.end()


def _ply_ascii_element(tokens, pos, count, props, name, elem):
    """Values of one element from the token stream: dict name -> (count, k) array or list of lists."""
    _check_ply_count(count, len(props), len(tokens) - pos, "values", name, elem)
    if all(p[2] is None for p in props):
        k = len(props)
        block = tokens[pos:pos + count * k]
        if len(block) < count * k:
            raise MeshReadError(name, f"PLY data ends inside element {elem!r}")
        arr = _floats(block, name, elem).reshape(count, k)
        return {p[0]: arr[:, j] for j, p in enumerate(props)}, pos + count * k
    # a single list of constant length 3 is the common face layout: check, then slice
    if len(props) == 1 and _all_three(tokens[pos:pos + 4 * count:4], count):
        block = tokens[pos:pos + 4 * count]
        if len(block) == 4 * count:
            arr = _floats(block, name, elem).reshape(count, 4)
            return {props[0][0]: arr[:, 1:]}, pos + 4 * count
    out = {p[0]: [] for p in props}
    try:
        for _ in range(count):
            for pname, _, item in props:
                if item is None:
                    out[pname].append(float(tokens[pos]))
                    pos += 1
                else:
                    n = int(float(tokens[pos]))
                    out[pname].append([float(t) for t in tokens[pos + 1:pos + 1 + n]])
                    if len(out[pname][-1]) != n:
                        raise IndexError
                    pos += 1 + n
    except (IndexError, ValueError, OverflowError):
        raise MeshReadError(name, f"cannot parse PLY element {elem!r} near token {pos}") from None
    return out, pos


def _all_three(sizes, count: int) -> bool:
    """Whether ``count`` list sizes (strings of the token path, or parsed numbers) are all 3."""
    if isinstance(sizes, np.ndarray):
        return len(sizes) == count and bool(np.all(sizes == 3))
    return sizes == ["3"] * count


def _ply_ascii_numbers(data: bytes, pos: int):
    """The numbers of an ascii PLY body, parsed line by line on NumPy; None where tokens must decide."""
    buf = np.frombuffer(data, dtype=np.uint8)[pos:]
    if not len(buf):
        return None
    starts = textscan.line_starts(buf)
    got = textscan.numbers(buf, starts[:-1], starts[1:], np.float64)
    return None if got is None else got[1]


def _check_ply_count(count: int, least: int, available: int, unit: str, name: str, elem: str) -> None:
    """Refuse an element count the rest of the file cannot hold (``least`` ``unit`` per element)."""
    if count * least > available:
        raise MeshReadError(name, f"the PLY header declares {count} {elem} elements, but the file holds only "
                                  f"{available} {unit} after it (at least {least} per element)")


def _ply_binary_element(data, pos, count, props, name, elem, endian):
    least = sum(np.dtype(t).itemsize for _, t, _ in props)  # a list takes at least its count
    _check_ply_count(count, least, len(data) - pos, "bytes", name, elem)
    fields = []
    for pname, t, item in props:
        if item is None:
            fields.append((pname, endian + t))
        else:  # first guess: every list has 3 entries (triangles)
            fields += [(pname + "#count", endian + t), (pname, endian + item, (3,))]
    dtype = np.dtype(fields)
    if pos + count * dtype.itemsize <= len(data):
        arr = np.frombuffer(data, dtype=dtype, count=count, offset=pos)
        if all(item is None or np.all(arr[pname + "#count"] == 3) for pname, _, item in props):
            return {p[0]: arr[p[0]] for p in props}, pos + count * dtype.itemsize
    if all(item is None for _, _, item in props):
        raise MeshReadError(name, f"PLY data ends inside element {elem!r}")
    out = {p[0]: [] for p in props}
    try:
        for _ in range(count):
            for pname, t, item in props:
                code = endian + _STRUCT_CODES[t]
                if item is None:
                    out[pname].append(struct.unpack_from(code, data, pos)[0])
                    pos += struct.calcsize(code)
                else:
                    n = int(struct.unpack_from(code, data, pos)[0])
                    pos += struct.calcsize(code)
                    fmt = f"{endian}{n}{_STRUCT_CODES[item]}"
                    out[pname].append(list(struct.unpack_from(fmt, data, pos)))
                    pos += struct.calcsize(fmt)
    except struct.error:
        raise MeshReadError(name, f"PLY data ends inside element {elem!r} (byte {pos})") from None
    return out, pos


def _read_ply(data: bytes, name: str):
    fmt, elements, pos = _ply_header(data, name)
    endian = "<" if fmt == "binary_little_endian" else ">"
    tokens = None
    if fmt == "ascii":
        tokens = _ply_ascii_numbers(data, pos)
        if tokens is None:
            tokens = _decode(data[pos:]).split()
    if tokens is not None:
        pos = 0
    found = {}
    for elem, count, props in elements:
        if tokens is not None:
            values, pos = _ply_ascii_element(tokens, pos, count, props, name, elem)
        else:
            values, pos = _ply_binary_element(data, pos, count, props, name, elem, endian)
        found[elem] = values
        if "vertex" in found and "face" in found:
            break
    vert, face = found.get("vertex", {}), found.get("face", {})
    if not all(c in vert for c in "xyz"):
        raise MeshReadError(name, "PLY file has no vertex element with x, y, z")
    V = np.column_stack([np.asarray(vert[c], dtype=np.float64) for c in "xyz"])
    lists = [face[k] for k in ("vertex_indices", "vertex_index") if k in face]
    if not lists:
        if not face:
            return V, np.zeros((0, 3), dtype=np.int64)
        raise MeshReadError(name, "PLY face element has no vertex_indices list")
    faces = lists[0]
    if isinstance(faces, list):
        _check_polygon_sizes(np.array([len(f) for f in faces], dtype=np.int64), name)
        faces = np.array(faces, dtype=np.float64).reshape(-1, 3)
    raw = np.asarray(faces)
    F = raw.astype(np.int64)
    if raw.dtype.kind == "f" and np.any(F != raw):
        raise MeshReadError(name, "PLY face indices are not integers")
    _check_range(F, F, len(V), name, base=0)
    return V, F


#: PLY scalar types of the extra properties written, by NumPy kind and size.
_PLY_WRITE_TYPES = {("f", 8): ("double", "<f8"), ("f", 4): ("float", "<f4"), ("u", 1): ("uchar", "u1"),
              ("i", 4): ("int", "<i4"), ("i", 1): ("char", "i1")}


def _ply_extras(data, count: int, what: str):
    """[(name, PLY type, NumPy type, values)] of the extra per-element properties ``data``."""
    extras = []
    for name, values in (data or {}).items():
        values = np.asarray(values)
        if values.shape != (count,):
            raise MeshParamError(f"PLY {what} property {name!r}: expected shape ({count},), got {values.shape}")
        if (not str(name).isidentifier() or str(name).startswith("__") or
                name in ("x", "y", "z", "vertex_indices", "vertex_index", "texcoord")):
            raise MeshParamError(f"PLY {what} property name {name!r} is not allowed")
        kind = ("f", 8) if values.dtype.kind == "f" and values.dtype.itemsize == 8 else (values.dtype.kind, values.dtype.itemsize)
        if kind not in _PLY_WRITE_TYPES:
            values, kind = values.astype(np.float64), ("f", 8)
        extras.append((str(name), *_PLY_WRITE_TYPES[kind], values))
    return extras


def _write_ply(fh, V, F, vertex_data=None, face_data=None, wedge_uv=None):
    vx, fx = _ply_extras(vertex_data, len(V), "vertex"), _ply_extras(face_data, len(F), "face")
    uv = "property list uchar float texcoord\n" if wedge_uv is not None else ""  # MeshLab's wedge UVs
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment written by meshparam\n"
        f"element vertex {len(V)}\nproperty double x\nproperty double y\nproperty double z\n"
        + "".join(f"property {t} {name}\n" for name, t, _, _ in vx)
        + f"element face {len(F)}\nproperty list uchar int vertex_indices\n" + uv
        + "".join(f"property {t} {name}\n" for name, t, _, _ in fx)
        + "end_header\n"
    )
    fh.write(header.encode("ascii"))
    if vx:
        vrec = np.empty(len(V), dtype=[("__p", "<f8", (3,))] + [(name, npt) for name, _, npt, _ in vx])
        vrec["__p"] = V
        for name, _, _, values in vx:
            vrec[name] = values
        fh.write(vrec.tobytes())
    else:
        fh.write(np.ascontiguousarray(V, dtype="<f8").tobytes())
    if F.size and F.max() > np.iinfo(np.int32).max:
        raise MeshParamError(f"PLY output holds int32 indices; got index {F.max()}")
    uv_fields = [("__m", "u1"), ("__uv", "<f4", (6,))] if wedge_uv is not None else []
    rec = np.empty(len(F), dtype=[("__n", "u1"), ("__i", "<i4", (3,))] + uv_fields +
                   [(name, npt) for name, _, npt, _ in fx])
    rec["__n"] = 3
    rec["__i"] = F
    if wedge_uv is not None:
        rec["__m"] = 6
        rec["__uv"] = wedge_uv.reshape(len(F), 6)
    for name, _, _, values in fx:
        rec[name] = values
    fh.write(rec.tobytes())


# --------------------------------------------------------------------------------------------------
# STL (facets carry their own corners: rows are rebuilt by merging exactly coincident corners)
# --------------------------------------------------------------------------------------------------
_STL_FACET = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
_STL_VERTEX = re.compile(rb"^[ \t]*vertex[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)", re.IGNORECASE | re.MULTILINE)
_STL_FACETS = re.compile(rb"^[ \t]*facet\b", re.IGNORECASE | re.MULTILINE)


def _read_stl(data: bytes, name: str):
    if len(data) >= 84:
        (count,) = struct.unpack_from("<I", data, 80)
        binary = len(data) == 84 + count * _STL_FACET.itemsize
    else:
        binary = False
    if binary:
        corners = np.frombuffer(data, dtype=_STL_FACET, count=count, offset=84)["corners"]
        P = corners.reshape(-1, 3)  # float32: merged before the unique rows become float64
    elif data.lstrip()[:5].lower() == b"solid":
        P = _stl_ascii_fast(data, name)
        if P is None:
            vertices = _STL_VERTEX.findall(data)
            _check_stl_facets(len(_STL_FACETS.findall(data)), len(vertices), name)
            P = _floats([[t.decode("ascii", "replace") for t in v] for v in vertices], name, "vertex")
        P = P.reshape(-1, 3)
    else:
        raise MeshReadError(name, f"not an STL file: {len(data)} bytes, neither ascii 'solid' nor binary")
    return _merge_coincident(P)


def _check_stl_facets(n_facets: int, n_vertices: int, name: str) -> None:
    if n_vertices != 3 * n_facets:
        raise MeshValidationError(
            name, "non_triangle_faces", f"{n_facets} facets hold {n_vertices} vertices, expected 3 per facet",
        )


def _stl_ascii_fast(data: bytes, name: str):
    """The corners of an ascii STL on NumPy (:mod:`meshparam.textscan`); None where regexes must decide."""
    buf = np.frombuffer(data, dtype=np.uint8)
    starts = textscan.line_starts(buf)
    at = textscan.keyword_at(buf, starts, b"vertex")
    _check_stl_facets(len(textscan.keyword_at(buf, starts, b"facet")), len(at), name)
    ends = starts[np.searchsorted(starts, at, side="right")]
    got = textscan.numbers(buf, at + 6, ends, np.float64)
    if got is None or np.any(got[0] != 3):
        return None
    return got[1]


def _merge_coincident(P: np.ndarray):
    """Merge exactly equal rows of ``P`` (corners of consecutive triangles), first appearance first."""
    if len(P) == 0:
        return P.reshape(0, 3), np.zeros((0, 3), dtype=np.int64)
    P = P + 0.0  # -0.0 -> 0.0, so both signs of zero merge
    order = np.lexsort((P[:, 2], P[:, 1], P[:, 0]))  # stable: equal rows keep their file order
    S = P[order]
    new = np.ones(len(P), dtype=bool)
    new[1:] = np.any(S[1:] != S[:-1], axis=1)
    group = np.cumsum(new) - 1  # index of each sorted row's group
    first = order[new]  # first appearance of every group
    rank = np.empty(len(first), dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(len(first))
    inverse = np.empty(len(P), dtype=np.int64)
    inverse[order] = rank[group]
    return P[np.sort(first)].astype(np.float64), inverse.reshape(-1, 3)


def _write_stl(fh, V, F):
    rec = np.zeros(len(F), dtype=_STL_FACET)
    corners = V[F]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    rec["normal"] = np.divide(normals, norm, out=np.zeros_like(normals), where=norm > 0)
    rec["corners"] = corners
    fh.write(b"binary STL written by meshparam".ljust(80, b" "))
    fh.write(struct.pack("<I", len(F)))
    fh.write(rec.tobytes())


_READERS = {".obj": _read_obj, ".off": _read_off, ".ply": _read_ply, ".stl": _read_stl}
_WRITERS = {".obj": _write_obj, ".off": _write_off, ".ply": _write_ply, ".stl": _write_stl}

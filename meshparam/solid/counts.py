"""Counts a tet-mesh file declares, checked against its size before meshio allocates arrays of that size.

meshio preallocates from the headers: 37 GB for a MEDIT ``Tetrahedra 1000000000``, 7 TiB for a Gmsh
block or a VTK ``POINT_DATA`` of 10^12. :func:`check_declared_counts` finds every count meshio reads
(MEDIT blocks and ``Dimension``; Gmsh ``$Nodes``/``$Elements`` and their 4.1 blocks, ``$NodeData`` and
the like; legacy-VTK ``POINTS``, ``CELLS``, ``CELL_TYPES``, data sections and FIELD arrays) and refuses
one that is negative or more than the file's bytes can hold. VTU sizes its arrays from the decoded data,
not from ``NumberOfPoints``: :func:`check_vtu_inflation` measures what its compressed arrays inflate to.
"""
from __future__ import annotations

import lzma
import re
import struct
import zlib

from ..errors import MeshReadError

__all__ = ["check_declared_counts", "check_vtu_inflation"]

# --------------------------------------------------------------------------------------------------
#: Numbers per item of a MEDIT block (each number takes at least 2 bytes: a digit and a separator).
_MEDIT_NUMBERS = {"Vertices": 4, "Tetrahedra": 5, "Triangles": 4, "Edges": 3, "Quadrilaterals": 5, "Hexahedra": 9,
                  "Prisms": 7, "Pyramids": 6}
_MEDIT_COUNT = re.compile(rb"^[ \t]*([A-Za-z]+)[ \t]*(?:\r?\n[ \t]*|[ \t]+)([+-]?\d+)[ \t]*\r?$", re.MULTILINE)
_GMSH_COUNT = re.compile(rb"^\$(Nodes|Elements)[ \t]*\r?\n[ \t]*([+-]?\d+)(?:[ \t]+([+-]?\d+))?", re.MULTILINE)
_VTK_COUNT = re.compile(rb"^[ \t]*(POINTS|CELLS|CELL_TYPES|POLYGONS|LINES|VERTICES|POINT_DATA|CELL_DATA)[ \t]+"
                        rb"([+-]?\d+)(?:[ \t]+([+-]?\d+))?", re.MULTILINE | re.IGNORECASE)
#: A FIELD array's header line: name, components, tuples, type.
_VTK_FIELD_ARRAY = re.compile(rb"^[ \t]*\S+[ \t]+([+-]?\d+)[ \t]+([+-]?\d+)[ \t]+(?:bit|unsigned_char|char|"
                              rb"unsigned_short|short|unsigned_int|int|unsigned_long|long|float|double|vtktypeint64|"
                              rb"vtktypeuint64)[ \t]*\r?$", re.MULTILINE | re.IGNORECASE)


def _declared_counts(data: bytes, ext: str):
    """``(keyword, count, bytes per item at least)`` of the counts a file's headers declare."""
    if ext == ".mesh":
        dimension = 3
        for m in _MEDIT_COUNT.finditer(data):
            key = m.group(1).decode("ascii")
            if key == "Dimension":  # numbers per vertex: dimension + 1
                dimension = int(m.group(2))
                yield key, dimension, None
            elif key == "Vertices":
                yield key, int(m.group(2)), 2 * (max(dimension, 0) + 1)
            elif key != "MeshVersionFormatted":
                yield key, int(m.group(2)), 2 * _MEDIT_NUMBERS.get(key, 1)
    elif ext == ".msh":  # 2.2: "$Nodes\n count"; 4.1: "$Nodes\n blocks count min max"
        for m in _GMSH_COUNT.finditer(data):
            key = m.group(1).decode("ascii")
            for value in (m.group(2), m.group(3)):
                if value is not None:
                    yield f"${key}", int(value), 8 if key == "Nodes" else 6
        yield from _gmsh_data_counts(data)
        version = re.search(rb"\$MeshFormat[ \t]*\r?\n[ \t]*4\.\d+[ \t]+(\d)[ \t]+(\d+)", data)
        if version is not None:
            yield from _gmsh41_block_counts(data, binary=version.group(1) == b"1", size_t=int(version.group(2)))
    elif ext == ".vtk":
        for m in _VTK_COUNT.finditer(data):
            key = m.group(1).decode("ascii").upper()
            for value in (m.group(2), m.group(3)):
                if value is not None:
                    yield key, int(value), 6 if key == "POINTS" else 1
        for m in _VTK_FIELD_ARRAY.finditer(data):
            components, tuples = int(m.group(1)), int(m.group(2))
            yield "a FIELD array", components * tuples if min(components, tuples) >= 0 else -1, 1


_GMSH_DATA = re.compile(rb"^\$(NodeData|ElementData|ElementNodeData)[ \t]*\r?\n", re.MULTILINE)


def _gmsh_data_counts(data: bytes):
    """Components x entities of Gmsh's $NodeData-like sections (their integer tags are text in every mode)."""
    for m in _GMSH_DATA.finditer(data):
        lines = data[m.end():m.end() + 4096].splitlines()
        try:
            k = int(lines[0])
            k += 1 + int(lines[k + 1]) + 1  # skip the string tags, then the real tags
            ints = [int(lines[k + 1 + j]) for j in range(int(lines[k]))]
        except (ValueError, IndexError):
            continue  # meshio's own parse error will say what is wrong
        if len(ints) >= 3:
            yield f"${m.group(1).decode()}", ints[1] * ints[2] if min(ints[1], ints[2]) >= 0 else -1, 1


def _gmsh41_block_counts(data: bytes, *, binary: bool, size_t: int):
    """The per-block counts inside Gmsh 4.1 $Nodes and $Elements (what meshio allocates for), walked
    block by block; a layout the walk does not follow is left to meshio's parse."""
    from meshio._common import num_nodes_per_cell
    from meshio.gmsh.common import _gmsh_to_meshio_type

    size_code = {4: "i", 8: "q"}.get(size_t)
    if binary and size_code is None:
        return
    for key in ("Nodes", "Elements"):
        start = data.find(f"${key}\n".encode())
        if start < 0:
            continue
        start += len(key) + 2
        fields = _BinaryFields(data, start, size_code) if binary else _TextFields(data, start, key)
        try:
            blocks = fields.sizes(4)[0]
            for _ in range(min(blocks, len(data))):
                dim, _, kind = fields.ints(3)
                (n,) = fields.sizes(1)
                if n < 0 or 4 * n > len(data):
                    yield f"a ${key} block", n, 4
                    return
                if key == "Nodes":  # tags, then 3 coordinates (and dim parametric ones) per node
                    fields.skip_sizes(n)
                    fields.skip_doubles(n * (3 + (dim if kind else 0)))
                else:  # per element: its tag and its nodes
                    fields.skip_sizes(n * (1 + num_nodes_per_cell[_gmsh_to_meshio_type[kind]]))
        except (struct.error, ValueError, KeyError, IndexError, OverflowError):
            continue


class _TextFields:
    """Whitespace-separated numbers of an ascii Gmsh section, read in order."""

    def __init__(self, data: bytes, start: int, key: str):
        end = data.find(f"$End{key}".encode(), start)
        self.tokens = data[start:end if end >= 0 else len(data)].split()
        self.pos = 0

    def ints(self, k: int) -> tuple:
        if self.pos + k > len(self.tokens):
            raise IndexError
        self.pos += k
        return tuple(int(t) for t in self.tokens[self.pos - k:self.pos])

    sizes = ints

    def skip_sizes(self, k: int) -> None:
        self.pos += k

    skip_doubles = skip_sizes


class _BinaryFields:
    """Little-endian int32, size_t and double fields of a binary Gmsh section, read in order."""

    def __init__(self, data: bytes, start: int, size_code: str):
        self.data, self.pos, self.size_code = data, start, size_code

    def _read(self, code: str, k: int) -> tuple:
        values = struct.unpack_from(f"<{k}{code}", self.data, self.pos)
        self.pos += struct.calcsize(f"<{k}{code}")
        return values

    def ints(self, k: int) -> tuple:
        return self._read("i", k)

    def sizes(self, k: int) -> tuple:
        return self._read(self.size_code, k)

    def skip_sizes(self, k: int) -> None:
        self.pos += k * struct.calcsize(f"<{self.size_code}")

    def skip_doubles(self, k: int) -> None:
        self.pos += 8 * k


def check_declared_counts(data: bytes, ext: str, name: str) -> None:
    """Refuse a count that is negative or more than the file's size can hold (MeshReadError, exit 3)."""
    for key, count, least in _declared_counts(data, ext):
        if least is None:  # MEDIT's Dimension
            if not 2 <= count <= 3:
                raise MeshReadError(name, f"the file declares Dimension {count}; expected 2 or 3")
        elif count < 0 or count * least > len(data):
            raise MeshReadError(name, f"the file declares {count} items in {key}, more than its {len(data)} bytes "
                                      f"can hold (at least {least} bytes per item)")


# --------------------------------------------------------------------------------------------------
#: A compressed VTU may inflate to at most this many times its file size (or :data:`VTU_INFLATE_FLOOR` bytes,
#: whichever is more): ten times what mesh arrays compress by, far below zlib's own limit (docs/decisions.md D14).
VTU_INFLATE_RATIO = 64
VTU_INFLATE_FLOOR = 64 << 20
_VTK_FILE = re.compile(rb"<VTKFile\b([^>]*)>")
_ATTRIBUTE = re.compile(rb"""([A-Za-z_]+)\s*=\s*["']([^"']*)["']""")
_DATA_ARRAY = re.compile(rb"<DataArray\b([^>]*)>([^<]*)</DataArray>")
_DATA_ARRAY_TAG = re.compile(rb"<DataArray\b([^>]*?)/?>")
_APPENDED_DATA = re.compile(rb"<AppendedData\b([^>]*)>")
_HEADER_TYPES = {b"UInt32": 4, b"UInt64": 8}
_HEADER_TYPES_CODE = {4: "I", 8: "Q"}
_INFLATE_CHUNK = 1 << 22


def _attributes(text: bytes) -> dict:
    return {k: v for k, v in _ATTRIBUTE.findall(text)}


def _inflated_chunks(compressor: bytes, block: bytes):
    """The inflated bytes of one compressed ``block``, in chunks of at most :data:`_INFLATE_CHUNK`."""
    if compressor == b"vtkZLibDataCompressor":
        d = zlib.decompressobj()
        yield d.decompress(block, _INFLATE_CHUNK)
        while d.unconsumed_tail:
            yield d.decompress(d.unconsumed_tail, _INFLATE_CHUNK)
    else:  # vtkLZMADataCompressor
        d = lzma.LZMADecompressor()
        yield d.decompress(block, _INFLATE_CHUNK)
        while not (d.eof or d.needs_input):
            yield d.decompress(b"", _INFLATE_CHUNK)


def _block_count(header: bytes, size: int, order: str) -> int:
    """The first field of a VTK compressed-array header: its number of blocks."""
    return struct.unpack_from(f"{order}{_HEADER_TYPES_CODE[size]}", header, 0)[0]


def _block_sizes(header: bytes, size: int, order: str):
    """Compressed block sizes of a VTK compressed-array header (``[blocks, block size, last size, sizes...]``)."""
    blocks = _block_count(header, size, order)
    return struct.unpack_from(f"{order}{blocks}{_HEADER_TYPES_CODE[size]}", header, 3 * size), 3 + blocks


def _base64_array_blocks(text: bytes, size: int, order: str):
    """The compressed blocks of one base64 array (its header encoded on its own, as VTK and meshio write it)."""
    import base64

    text = b"".join(text.split())
    blocks = _block_count(base64.b64decode(text[:4 * -(-size // 3)]), size, order)
    if blocks > len(text):
        raise ValueError("more blocks than bytes")
    header_chars = 4 * -(-((3 + blocks) * size) // 3)
    sizes, _ = _block_sizes(base64.b64decode(text[:header_chars]), size, order)
    data = base64.b64decode(text[header_chars:])
    pos = 0
    for s in sizes:
        yield data[pos:pos + s]
        pos += s


def check_vtu_inflation(data: bytes, name: str) -> None:
    """Refuse a compressed VTU whose arrays inflate past :data:`VTU_INFLATE_RATIO` x its size.

    meshio inflates every block at once, with no bound (a 10 MB file of zlib-compressed zeros is 10 GB).
    Here each block is inflated in 4 MB chunks whose output is discarded, so what the file really holds
    is measured, whatever its headers declare. Files this walk cannot follow are left to meshio's parse.
    """
    top = _VTK_FILE.search(data)
    if top is None:
        return
    attrs = _attributes(top.group(1))
    compressor = attrs.get(b"compressor")
    if compressor not in (b"vtkZLibDataCompressor", b"vtkLZMADataCompressor"):
        return  # uncompressed arrays are bounded by the file; other compressors meshio does not read
    size = _HEADER_TYPES.get(attrs.get(b"header_type", b"UInt32"))
    if size is None:
        return
    order = ">" if attrs.get(b"byte_order") == b"BigEndian" else "<"
    limit = max(VTU_INFLATE_RATIO * len(data), VTU_INFLATE_FLOOR)
    appended = _APPENDED_DATA.search(data)

    def blocks():
        for m in _DATA_ARRAY.finditer(data, 0, appended.start() if appended else len(data)):
            if _attributes(m.group(1)).get(b"format") == b"binary":
                yield from _base64_array_blocks(m.group(2), size, order)
        if appended is None:
            return
        start = data.index(b"_", appended.end()) + 1
        raw = _attributes(appended.group(1)).get(b"encoding", b"raw") == b"raw"
        end = data.rfind(b"</AppendedData>")
        body = data[start:end if end > start else len(data)]
        for m in _DATA_ARRAY_TAG.finditer(data, 0, appended.start()):
            a = _attributes(m.group(1))
            if a.get(b"format") != b"appended":
                continue
            offset = int(a.get(b"offset", b"0"))
            if not raw:
                yield from _base64_array_blocks(body[offset:], size, order)
                continue
            sizes, items = _block_sizes(body[offset:], size, order)
            pos = offset + items * size
            for s in sizes:
                yield body[pos:pos + s]
                pos += s

    left = limit
    try:
        for block in blocks():
            for chunk in _inflated_chunks(compressor, block):
                left -= len(chunk)
                if left < 0:
                    break
            if left < 0:
                break
    except (ValueError, struct.error, KeyError, IndexError, OverflowError, EOFError, zlib.error, lzma.LZMAError):
        return  # corrupt or unexpected layout: meshio's own parse says what is wrong
    if left < 0:
        raise MeshReadError(name, f"its compressed arrays inflate to more than {limit / 1e6:.0f} MB "
                                  f"({VTU_INFLATE_RATIO}x the file's {len(data) / 1e6:.2f} MB; a 750K-tet "
                                  f"solid's compress 6.7x): refused before decoding")

"""Counts a tet-mesh file declares, checked against its size before meshio allocates arrays of that size.

meshio preallocates from the headers: 37 GB for a MEDIT ``Tetrahedra 1000000000``, 7 TiB for a Gmsh
block or a VTK ``POINT_DATA`` of 10^12. :func:`check_declared_counts` finds every count meshio reads
(MEDIT blocks and ``Dimension``; Gmsh ``$Nodes``/``$Elements`` and their 4.1 blocks, ``$NodeData`` and
the like; legacy-VTK ``POINTS``, ``CELLS``, ``CELL_TYPES``, data sections and FIELD arrays) and refuses
one that is negative or more than the file's bytes can hold. VTU is not checked: meshio sizes its
arrays from the decoded data, not from ``NumberOfPoints``.
"""
from __future__ import annotations

import re
import struct

from .errors import MeshReadError

__all__ = ["check_declared_counts"]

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

"""PLY, ASCII and binary: an own reader, as meshio groups mixed polygon sizes (losing the face order)."""
from __future__ import annotations

import re
import struct

import numpy as np

from ...errors import MeshParamError, MeshReadError
from .. import textscan
from .common import check_polygon_sizes, check_range, decode, floats

__all__ = ["read_ply", "write_ply"]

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
    for line in decode(data[:end.start()]).splitlines()[1:]:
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
        arr = floats(block, name, elem).reshape(count, k)
        return {p[0]: arr[:, j] for j, p in enumerate(props)}, pos + count * k
    # a single list of constant length 3 is the common face layout: check, then slice
    if len(props) == 1 and _all_three(tokens[pos:pos + 4 * count:4], count):
        block = tokens[pos:pos + 4 * count]
        if len(block) == 4 * count:
            arr = floats(block, name, elem).reshape(count, 4)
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


def read_ply(data: bytes, name: str):
    fmt, elements, pos = _ply_header(data, name)
    endian = "<" if fmt == "binary_little_endian" else ">"
    tokens = None
    if fmt == "ascii":
        tokens = _ply_ascii_numbers(data, pos)
        if tokens is None:
            tokens = decode(data[pos:]).split()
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
        check_polygon_sizes(np.array([len(f) for f in faces], dtype=np.int64), name)
        faces = np.array(faces, dtype=np.float64).reshape(-1, 3)
    raw = np.asarray(faces)
    F = raw.astype(np.int64)
    if raw.dtype.kind == "f" and np.any(F != raw):
        raise MeshReadError(name, "PLY face indices are not integers")
    check_range(F, F, len(V), name, base=0)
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


def write_ply(fh, V, F, vertex_data=None, face_data=None, wedge_uv=None):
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

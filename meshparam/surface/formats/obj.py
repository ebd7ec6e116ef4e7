"""Wavefront OBJ: ``v`` and ``f`` lines (every other line kind ignored), faces in file order."""
from __future__ import annotations

import re

import numpy as np

from ...errors import MeshReadError
from .. import textscan
from .common import check_polygon_sizes, check_range, decode, floats, ints

__all__ = ["read_obj", "write_obj"]

_OBJ_V = re.compile(r"^[ \t]*v(?=[ \t]|$)([^\n]*)", re.MULTILINE)
_OBJ_F = re.compile(r"^[ \t]*f(?=[ \t]|$)([^\n]*)", re.MULTILINE)


def read_obj(data: bytes, name: str):
    fast = _read_obj_fast(data, name)
    if fast is not None:
        return fast
    text = decode(data)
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
        V = floats([t for r in vrows for t in r], name, "vertex").reshape(-1, 3)
    else:  # 'v x y z w' or 'v x y z r g b': the position is the first three
        V = floats([t for r in vrows for t in r[:3]], name, "vertex").reshape(-1, 3)
    frows = [b.split() for b in fbodies]
    sizes = np.fromiter(map(len, frows), dtype=np.int64, count=len(frows))
    check_polygon_sizes(sizes, name)
    tokens = [t for r in frows for t in r]
    if any("/" in t for t in tokens):
        tokens = [t.partition("/")[0] for t in tokens]
    raw = ints(tokens, name, "face index").reshape(-1, 3)
    F = raw - 1
    if (raw < 0).any():  # relative indices count back from the last vertex defined before the face
        vpos = [m.start() for m in _OBJ_V.finditer(text)]
        fpos = [m.start() for m in _OBJ_F.finditer(text)]
        base = np.searchsorted(np.asarray(vpos), np.asarray(fpos))[:, None]
        F = np.where(raw < 0, base + raw, F)
    check_range(F, raw, len(V), name, base=1)  # index 0 maps to -1: out of range
    return V, F


def _read_obj_fast(data: bytes, name: str):
    """The OBJ reader on NumPy (:mod:`meshparam.surface.textscan`); None where the exact path must decide."""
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
        row = decode(data[head[vlines[k]] + 1:nxt[vlines[k]]]).partition("#")[0].split()
        raise MeshReadError(name, f"vertex {k} has fewer than 3 coordinates: {' '.join(row)!r}")
    if (counts == 3).all():
        V = values.reshape(-1, 3)
    else:  # 'v x y z w' or 'v x y z r g b': the position is the first three
        V = values[(np.cumsum(counts) - counts)[:, None] + np.arange(3)]
    got = textscan.numbers(buf, head[flines] + 1, nxt[flines], np.int64, comment=True, slash=True, per_span=3)
    if got is None:
        return None
    sizes, F = got
    check_polygon_sizes(sizes, name)
    F = F.reshape(-1, 3)
    if (F < 0).any():  # relative indices count back from the last vertex defined before the face
        raw = F.copy()
        F = np.where(raw < 0, np.searchsorted(vlines, flines)[:, None] + raw, raw - 1)
        check_range(F, raw, len(V), name, base=1)
        return V, F
    F -= 1  # in place: the file's values are F + 1
    if F.size and (F.min() < 0 or F.max() >= len(V)):
        check_range(F, F + 1, len(V), name, base=1)
    return V, F


def write_obj(fh, V, F, wedge_uv=None):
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

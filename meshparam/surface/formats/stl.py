"""STL, ASCII and binary: facets carry their own corners, so rows are rebuilt by merging exactly
coincident corners."""
from __future__ import annotations

import re
import struct

import numpy as np

from ...errors import MeshReadError, MeshValidationError
from .. import textscan
from .common import floats

__all__ = ["read_stl", "write_stl"]

_STL_FACET = np.dtype([("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
_STL_VERTEX = re.compile(rb"^[ \t]*vertex[ \t]+(\S+)[ \t]+(\S+)[ \t]+(\S+)", re.IGNORECASE | re.MULTILINE)
_STL_FACETS = re.compile(rb"^[ \t]*facet\b", re.IGNORECASE | re.MULTILINE)


def read_stl(data: bytes, name: str):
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
            P = floats([[t.decode("ascii", "replace") for t in v] for v in vertices], name, "vertex")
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
    """The corners of an ascii STL on NumPy (:mod:`meshparam.surface.textscan`); None where regexes must decide."""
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


def write_stl(fh, V, F):
    rec = np.zeros(len(F), dtype=_STL_FACET)
    corners = V[F]
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    norm = np.linalg.norm(normals, axis=1, keepdims=True)
    rec["normal"] = np.divide(normals, norm, out=np.zeros_like(normals), where=norm > 0)
    rec["corners"] = corners
    fh.write(b"binary STL written by meshparam".ljust(80, b" "))
    fh.write(struct.pack("<I", len(F)))
    fh.write(rec.tobytes())

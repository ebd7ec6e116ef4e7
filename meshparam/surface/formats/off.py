"""OFF (with the ``ST``/``C``/``N``/``4``/``n`` header variants), vertices and faces in file order."""
from __future__ import annotations

import re

import numpy as np

from ...errors import MeshReadError, MeshValidationError
from .. import textscan
from .common import check_polygon_sizes, check_range, decode, floats, ints

__all__ = ["read_off", "write_off"]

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


def read_off(data: bytes, name: str):
    fast = _read_off_fast(data, name)
    if fast is not None:
        return fast
    text = decode(data)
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
    V = floats([r[:3] for r in vrows], name, "vertex").reshape(-1, 3)
    frows = [ln.split() for ln in flines]
    sizes = ints([r[0] for r in frows], name, "face size")
    check_polygon_sizes(sizes, name)
    short = [k for k, r in enumerate(frows) if len(r) < 4]
    if short:
        raise MeshReadError(name, f"face {short[0]} ({flines[short[0]]!r}) lists fewer than 3 indices")
    raw = ints([t for r in frows for t in r[1:4]], name, "face index").reshape(-1, 3)
    check_range(raw, raw, len(V), name, base=0)
    return V, raw


class _LazyLines:
    """The stripped, comment-free text of a file's lines, decoded one at a time (for the OFF header)."""

    def __init__(self, data: bytes, starts: np.ndarray):
        self.data, self.starts = data, starts

    def __len__(self):
        return len(self.starts) - 1

    def __getitem__(self, k):
        return decode(self.data[self.starts[k]:self.starts[k + 1]]).partition("#")[0].strip()

    def __iter__(self):
        return (self[k] for k in range(len(self)))


def _integral(values: np.ndarray):
    """``values`` as int64 when all are integers below 2**53 (exact in float64), else None."""
    if values.size and not (np.all(np.abs(values) < 2.0 ** 53) and np.all(values == np.floor(values))):
        return None
    return values.astype(np.int64)


def _read_off_fast(data: bytes, name: str):
    """The OFF reader on NumPy (:mod:`meshparam.surface.textscan`); None where the exact path must decide."""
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
    check_polygon_sizes(sizes, name)
    short = np.flatnonzero(counts[fl] < 4)
    if short.size:
        k = int(short[0])
        raise MeshReadError(name, f"face {k} ({lines[pos + fl[k]]!r}) lists fewer than 3 indices")
    raw = _integral(values[offset[fl][:, None] + np.arange(1, 4)])
    if raw is None:
        return None
    check_range(raw, raw, len(V), name, base=0)
    return V, raw


def write_off(fh, V, F):
    fh.write(f"OFF\n{len(V)} {len(F)} 0\n".encode("ascii"))
    if len(V):
        fh.write((("%.17g %.17g %.17g\n" * len(V)) % tuple(V.ravel().tolist())).encode("ascii"))
    if len(F):
        fh.write((("3 %d %d %d\n" * len(F)) % tuple(F.ravel().tolist())).encode("ascii"))

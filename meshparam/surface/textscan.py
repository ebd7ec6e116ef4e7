"""Numbers of a text mesh file parsed by NumPy in blocks, without a Python object per token.

The readers of :mod:`meshparam.surface.io` first try these scanners: they hold the file's bytes, one offset per
line and the parsed numbers (about three times the file at most), where lists of Python strings held
eighteen times the file. A scanner returns ``None`` for anything it does not parse exactly (a character
that cannot be part of a number, an integer token that is not one); the reader then takes its
token-by-token path, whose error message names the offending value.
"""
from __future__ import annotations

import warnings

import numpy as np

__all__ = ["keyword_at", "line_starts", "numbers"]

BLOCK_BYTES = 1 << 18  # bytes parsed at once: the temporaries take ~20x a block (5 MB)
LINE_BLOCK_BYTES = 1 << 23  # bytes searched for line ends at once

_WS = np.zeros(256, dtype=bool)
_WS[[9, 10, 11, 12, 13, 32]] = True  # what C's isspace (and so np.fromstring) skips
_NUMERIC = _WS.copy()
_NUMERIC[np.frombuffer(b"0123456789+-.eEnNaAiIfFtTyY", dtype=np.uint8)] = True  # digits, nan, inf(inity)
_INT_NUMERIC = _WS.copy()
_INT_NUMERIC[np.frombuffer(b"0123456789+-", dtype=np.uint8)] = True
_INT_LIMIT = 1 << 62  # np.fromstring clamps int64 overflow: larger values take the exact path


def line_starts(buf: np.ndarray) -> np.ndarray:
    """Offset of every line's first byte, then ``len(buf)``: line ``i`` is ``buf[s[i]:s[i+1]]``."""
    # in blocks: a whole-file boolean mask would take as much memory as the file
    nl = np.concatenate([np.flatnonzero(buf[i:i + LINE_BLOCK_BYTES] == 10) + i
                         for i in range(0, len(buf), LINE_BLOCK_BYTES)] or [np.zeros(0, dtype=np.int64)])
    out = np.empty(len(nl) + 2, dtype=np.int64)
    out[0] = 0
    out[1:-1] = nl + 1
    out[-1] = len(buf)
    if out[-2] == len(buf):  # the file ends with a newline: no empty last line
        out = out[:-1]
    return out


def numbers(buf: np.ndarray, begin: np.ndarray, end: np.ndarray, dtype, *, comment: bool = False,
            slash: bool = False, per_span: int | None = None):
    """Whitespace-separated numbers in the byte spans ``buf[begin[k]:end[k]]``.

    Parameters
    ----------
    buf : (n,) uint8 array
        The file's bytes.
    begin, end : (k,) int64 arrays
        Sorted, non-overlapping spans (a span never holds a token of the next one).
    dtype : np.float64 or np.int64
    comment : bool
        A ``#`` and the rest of its span are not data.
    slash : bool
        A ``/`` and the rest of its token are not data (OBJ's ``v/vt/vn`` corners keep ``v``).
    per_span : int, optional
        The numbers a span usually holds (3 for a triangle): ``values`` is then filled in place, without
        the copy that joins the blocks' numbers (any other count is still read, through that copy).

    Returns
    -------
    (counts, values) or None
        ``counts[k]`` numbers in span ``k``, ``values`` all of them in order; ``None`` when a span
        holds anything but numbers of ``dtype`` (or an integer beyond 2**62).
    """
    dtype = np.dtype(dtype)
    allowed = _INT_NUMERIC if dtype.kind == "i" else _NUMERIC
    counts = np.zeros(len(begin), dtype=np.int64)
    parts = []
    filled = np.empty(len(begin) * per_span, dtype=dtype) if per_span else None
    used = 0
    a = 0
    while a < len(begin):
        b = int(np.searchsorted(begin, begin[a] + BLOCK_BYTES, side="left"))
        b = max(b, a + 1)
        got = _block(buf, begin[a:b], end[a:b], dtype, allowed, comment, slash)
        if got is None:
            return None
        counts[a:b], vals = got
        if filled is not None and used + len(vals) <= len(filled):
            filled[used:used + len(vals)] = vals
            used += len(vals)
        else:
            if filled is not None:  # more numbers than expected: join the blocks after all
                parts, filled = [filled[:used]], None
            parts.append(vals)
        a = b
    if filled is not None:
        values = filled if used == len(filled) else filled[:used].copy()
    else:
        values = np.concatenate(parts) if parts else np.zeros(0, dtype=dtype)
    if dtype.kind == "i" and values.size and np.abs(values).max() >= _INT_LIMIT:
        return None
    return counts, values


def _block(buf, begin, end, dtype, allowed, comment, slash):
    s0, s1 = int(begin[0]), int(end[-1])
    seg = buf[s0:s1].copy()
    lo, hi = begin - s0, end - s0
    mark = np.zeros(len(seg) + 1, dtype=np.int8)
    mark[lo] += 1  # begins are distinct, and so are ends
    mark[hi] -= 1
    inside = np.cumsum(mark[:-1], dtype=np.int8) > 0
    ar = None
    if comment:
        hashes = (seg == 35) & inside
        if hashes.any():
            ar = np.arange(len(seg))
            starts = np.zeros(len(seg), dtype=bool)
            starts[lo[lo < len(seg)]] = True
            last_hash = np.maximum.accumulate(np.where(hashes, ar, -1))
            last_start = np.maximum.accumulate(np.where(starts, ar, -1))
            inside &= ~(last_hash >= last_start)
    if slash:
        slashes = (seg == 47) & inside
        if slashes.any():
            after_space = np.ones(len(seg), dtype=bool)
            after_space[1:] = _WS[seg[:-1]] | ~inside[:-1]
            if (slashes & after_space).any():  # a corner without its vertex index ('/2')
                return None
            ar = np.arange(len(seg)) if ar is None else ar
            last_slash = np.maximum.accumulate(np.where(slashes, ar, -1))
            last_ws = np.maximum.accumulate(np.where(_WS[seg] | ~inside, ar, -1))
            inside &= ~(last_slash > last_ws)
    seg[~inside] = 32
    if not allowed[seg].all():
        return None
    data = ~_WS[seg]
    tstart = data.copy()
    tstart[1:] &= ~data[:-1]
    where = np.flatnonzero(tstart)
    span = np.searchsorted(lo, where, side="right") - 1
    counts = np.bincount(span, minlength=len(begin))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            vals = np.fromstring(seg.tobytes(), dtype=dtype, sep=" ")
    except (ValueError, DeprecationWarning):
        return None
    if len(vals) != len(where):
        return None
    return counts, vals


def keyword_at(buf: np.ndarray, starts: np.ndarray, word: bytes) -> np.ndarray:
    """Offsets where ``word`` (any case) is a line's first token, after nothing but spaces or tabs."""
    low = buf | 0x20  # ASCII letters to lower case; only 'V' and 'v' give 'v'
    n = len(buf)
    cand = np.flatnonzero(low == word[0])
    for k, c in enumerate(word[1:], start=1):
        cand = cand[cand + k < n]
        cand = cand[low[cand + k] == c]
    after = cand + len(word)
    cand = cand[(after >= n) | _WS[buf[np.minimum(after, n - 1)]]]
    lead = cand - starts[np.searchsorted(starts, cand, side="right") - 1]
    ok = np.ones(len(cand), dtype=bool)
    d = 1
    while True:
        sel = np.flatnonzero(ok & (lead >= d))
        if not sel.size:
            return cand[ok]
        ok[sel] = np.isin(buf[cand[sel] - d], (9, 32))
        d += 1

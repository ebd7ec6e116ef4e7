"""What the surface format readers share: decoding, number parsing and the checks of face lists."""
from __future__ import annotations

import numpy as np

from ...errors import MeshReadError, MeshValidationError

__all__ = ["decode", "check_polygon_sizes", "check_range", "floats", "ints"]


def decode(data: bytes) -> str:
    return data.decode("utf-8", errors="replace")


def check_polygon_sizes(sizes: np.ndarray, name: str) -> None:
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


def check_range(F: np.ndarray, raw: np.ndarray, n_vertices: int, name: str, *, base: int) -> None:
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


def floats(tokens, name: str, what: str) -> np.ndarray:
    try:
        return np.array(tokens, dtype=np.float64)
    except ValueError:
        for t in tokens if not tokens or isinstance(tokens[0], str) else (x for r in tokens for x in r):
            try:
                float(t)
            except ValueError:
                raise MeshReadError(name, f"cannot parse {what} value {t!r} as a number") from None
        raise MeshReadError(name, f"cannot parse {what} values") from None


def ints(tokens, name: str, what: str) -> np.ndarray:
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

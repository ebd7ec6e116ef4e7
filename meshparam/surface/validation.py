"""Validation of the input of the sphere maps: a closed, connected, genus-0 triangle manifold.

:func:`validate_surface` runs before any numerics (STYLE.md rule 2). It checks every defect at once,
with vectorised NumPy and :mod:`scipy.sparse.csgraph`, and raises a single
:class:`~meshparam.errors.MeshValidationError` that leads with the most fundamental defect and lists
the others. :func:`check_surface` returns the same list without raising (for repair filters).

Defect names, most fundamental first (:data:`DEFECTS`): ``empty``, ``non_finite``,
``index_out_of_range``, ``non_triangle_faces``, ``degenerate_faces``, ``duplicate_faces``,
``non_manifold_edge``, ``open_boundary``, ``non_manifold_vertex``, ``inconsistent_orientation``,
``components``, ``unreferenced_vertices``, ``genus``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import MeshParamError, MeshValidationError
from ..geometry import corner_angles, face_areas, longest_edge_squared, signed_volume

__all__ = ["DEFECTS", "SurfaceInfo", "check_surface", "validate_surface"]

DEFECTS = (
    "empty",
    "non_finite",
    "index_out_of_range",
    "non_triangle_faces",
    "degenerate_faces",
    "duplicate_faces",
    "non_manifold_edge",
    "open_boundary",
    "non_manifold_vertex",
    "inconsistent_orientation",
    "components",
    "unreferenced_vertices",
    "genus",
)

#: A face is degenerate when its area is at most this fraction of the mean face area, or when twice
#: its area is at most this fraction of its longest edge squared (numerically collinear corners).
DEGENERATE_AREA_RTOL = 1e-14
#: Faces per block of the degenerate-face test (bounds its temporaries to a few MB).
BLOCK_FACES = 1 << 18


@dataclass(frozen=True)
class SurfaceInfo:
    """Figures of a valid surface, as measured by :func:`validate_surface`.

    Attributes
    ----------
    n_vertices, n_faces, n_edges : int
    euler_characteristic : int
        ``V - E + F``.
    genus : int
        ``(2 - chi) / 2`` (always 0 for an accepted surface).
    components : int
        Connected components (always 1 for an accepted surface).
    orientation : int
        +1 when the faces point outward (positive signed volume), -1 when inward.
    signed_volume : float
        Enclosed volume, positive for outward faces.
    min_angle_deg : float
        Smallest corner angle in degrees (slivers make cotangent weights explode).
    area : float
        Total surface area.
    """

    n_vertices: int
    n_faces: int
    n_edges: int
    euler_characteristic: int
    genus: int
    components: int
    orientation: int
    signed_volume: float
    min_angle_deg: float
    area: float


def validate_surface(V, F, *, name: str = "mesh") -> SurfaceInfo:
    """Accept a closed, connected, genus-0 triangle manifold, or raise naming every defect.

    Parameters
    ----------
    V : (n, 3) float array
        Vertex positions.
    F : (m, 3) int array
        Triangles, 0-based. Every vertex must be used by a face (a free vertex has no image).
    name : str
        Name of the mesh in messages (e.g. the file name).

    Returns
    -------
    SurfaceInfo
        Sizes, Euler characteristic, orientation (+1 outward, -1 inward), signed volume, minimum
        corner angle and area.

    Raises
    ------
    MeshValidationError
        When any defect of :data:`DEFECTS` is found. ``err.defect`` and ``err.detail`` describe the
        most fundamental one, ``err.defects`` lists every ``(defect, detail)`` pair, and the message
        reads like ``"bad.obj: open_boundary: 5 boundary loops (312 boundary edges); also:
        unreferenced_vertices: 1113 vertices referenced by no face (first: vertex 12)"``.
    MeshParamError
        When ``V`` is not a numeric ``(n, 3)`` array or ``F`` does not hold integers.

    Notes
    -----
    An edge is inconsistently oriented when two of its faces traverse it in the same direction (for
    an interior edge: both faces; the same test flags duplicated faces on non-manifold edges).
    Checks that a defect makes meaningless are skipped: nothing past ``index_out_of_range`` or a
    malformed ``F``; the genus only on a closed, connected, edge- and vertex-manifold, consistently
    oriented mesh without degenerate or duplicate faces, where ``genus = (2 - chi) / 2``.
    The orientation comes from the sign of the signed volume; inward orientation is not a defect.

    Examples
    --------
    >>> V = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
    >>> F = [[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]]
    >>> info = validate_surface(V, F)
    >>> info.genus, info.orientation, info.n_edges
    (0, 1, 12)
    """
    defects, topology = _inspect(V, F)
    if defects:
        raise MeshValidationError(name, defects[0][0], defects[0][1], defects=defects)
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F).astype(np.int64, copy=False)
    volume = signed_volume(V, F)
    return SurfaceInfo(
        n_vertices=len(V),
        n_faces=len(F),
        n_edges=topology["n_edges"],
        euler_characteristic=topology["chi"],
        genus=topology["genus"],
        components=1,
        orientation=1 if volume >= 0 else -1,
        signed_volume=volume,
        min_angle_deg=float(np.degrees(corner_angles(V, F).min())),
        area=float(face_areas(V, F).sum()),
    )


def check_surface(V, F, *, name: str = "mesh") -> list[tuple[str, str]]:
    """Every defect of the surface as ``(defect, detail)`` pairs, most fundamental first; no raise.

    Parameters
    ----------
    V : (n, 3) float array
    F : (m, 3) int array
    name : str
        Unused in the details (kept for symmetry with :func:`validate_surface`).

    Returns
    -------
    list of (str, str)
        Empty for a valid surface. Defect names are those of :data:`DEFECTS`.

    Raises
    ------
    MeshParamError
        When ``V`` is not a numeric ``(n, 3)`` array or ``F`` does not hold integers.
    """
    return _inspect(V, F)[0]


# --------------------------------------------------------------------------------------------------
def _plural(k: int, one: str, many: str | None = None) -> str:
    return f"{k} {one if k == 1 else (many or one + 's')}"


def _verb(k: int, one: str, many: str) -> str:
    return one if k == 1 else many


def _coerce(V, F):
    V = np.asarray(V)
    F = np.asarray(F)
    if V.dtype.kind not in "fiub":
        raise MeshParamError(f"V must be a numeric (n, 3) array, got dtype {V.dtype}")
    V = V.astype(np.float64, copy=False)
    if V.size and (V.ndim != 2 or V.shape[1] != 3):
        raise MeshParamError(f"V must have shape (n, 3), got {V.shape}")
    if F.size and F.dtype.kind not in "iu":
        if F.dtype.kind != "f" or not np.all(np.isfinite(F)) or np.any(F != np.round(F)):
            raise MeshParamError(f"F must hold integer vertex indices, got dtype {F.dtype}")
    return V.reshape(-1, 3), F


def _inspect(V, F):
    """(sorted defect list, topology figures) of a surface."""
    V, F = _coerce(V, F)
    n = len(V)
    if n == 0 or F.size == 0:
        return [("empty", f"{n} vertices and {F.shape[0] if F.ndim else 0} faces")], None
    defects = []
    finite = np.isfinite(V).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        defects.append(("non_finite", f"{_plural(bad.size, 'vertex', 'vertices')} "
                        f"{_verb(bad.size, 'has', 'have')} non-finite coordinates (first: vertex {bad[0]})"))
    if F.ndim != 2 or F.shape[1] != 3:
        defects.append(("non_triangle_faces", f"F has shape {F.shape}, expected (m, 3) triangles"))
        return _sorted(defects), None
    F = F.astype(np.int64, copy=False)
    out = (F < 0) | (F >= n)
    if out.any():
        rows = np.flatnonzero(out.any(axis=1))
        f0 = int(rows[0])
        defects.append(("index_out_of_range",
                        f"{_plural(rows.size, 'face')} {_verb(rows.size, 'refers', 'refer')} to vertices outside [0, {n - 1}] (first: face {f0} "
                        f"has index {int(F[f0][out[f0]][0])}; indices span [{F.min()}, {F.max()}])"))
        return _sorted(defects), None

    repeated = (F[:, 0] == F[:, 1]) | (F[:, 1] == F[:, 2]) | (F[:, 2] == F[:, 0])
    defects += _degenerate(V, F, finite, repeated)
    face_id = np.flatnonzero(~repeated)  # repeated-index faces have no edge structure: leave them out
    Ft = F[face_id] if face_id.size < len(F) else F
    defects += _duplicates(Ft, face_id)
    topo = _edge_topology(Ft, face_id, n)
    defects += topo.pop("defects")

    sizes = _component_sizes(F, n)
    if sizes.size > 1:
        defects.append(("components", f"{sizes.size} connected components, expected 1 (faces per component: "
                        f"{_size_list(sizes)})"))
    used = np.bincount(F.ravel(), minlength=n) > 0
    if not used.all():
        free = np.flatnonzero(~used)
        defects.append(("unreferenced_vertices", f"{_plural(free.size, 'vertex', 'vertices')} referenced by "
                        f"no face (first: vertex {free[0]})"))

    chi = int(used.sum()) - topo["n_edges"] + len(Ft)
    topo["chi"] = chi
    topo["genus"] = None
    blockers = {"degenerate_faces", "duplicate_faces", "non_manifold_edge", "open_boundary",
                "non_manifold_vertex", "inconsistent_orientation", "components"}
    if not blockers & {d for d, _ in defects} and not repeated.any():
        genus = (2 - chi) // 2
        topo["genus"] = genus
        if genus != 0:
            defects.append(("genus", f"genus {genus}, expected 0 (Euler characteristic {chi})"))
    return _sorted(defects), topo


def _sorted(defects):
    return sorted(defects, key=lambda d: DEFECTS.index(d[0]))


def _degenerate(V, F, finite, repeated):
    zero = np.zeros(len(F), dtype=bool)
    ok = finite[F].all(axis=1) & ~repeated
    if ok.any():
        Fo = F[ok] if not ok.all() else F
        # in blocks: the corner coordinates of all faces at once are 10x the size of F
        twice_area, longest2 = np.empty(len(Fo)), np.empty(len(Fo))
        for a in range(0, len(Fo), BLOCK_FACES):
            block = Fo[a:a + BLOCK_FACES]
            twice_area[a:a + len(block)] = 2.0 * face_areas(V, block)
            longest2[a:a + len(block)] = longest_edge_squared(V, block)
        zero[ok] = (twice_area <= DEGENERATE_AREA_RTOL * twice_area.mean()) | (
            twice_area <= DEGENERATE_AREA_RTOL * longest2)
    bad = np.flatnonzero(zero | repeated)
    if not bad.size:
        return []
    f0 = int(bad[0])
    why = "a repeated vertex" if repeated[f0] else "zero area"
    return [("degenerate_faces", f"{_plural(bad.size, 'face')} with zero area or a repeated vertex "
             f"({int(repeated.sum())} with a repeated vertex; first: face {f0} {tuple(F[f0].tolist())}, {why})")]


def _repeated_rows(A):
    """Rows of ``A`` whose vertex set repeats an earlier row's: (later rows, their first copy, sorted A)."""
    top = int(A.max()) + 1 if A.size else 1
    S = A.astype(np.int32 if top < 2**31 else np.int64)  # a copy (int32: half the memory), sorted in place
    S.sort(axis=1)
    if top ** S.shape[1] < 2 ** 62:  # one int64 key per row: a 1-D sort instead of a lexsort
        key = S[:, 0].astype(np.int64)
        for c in range(1, S.shape[1]):
            key = key * top + S[:, c]
        order = np.argsort(key, kind="stable")
        ks = key[order]
        same = np.r_[False, ks[1:] == ks[:-1]]
    else:
        order = np.lexsort(S.T[::-1])
        Ss = S[order]
        same = np.r_[False, (Ss[1:] == Ss[:-1]).all(axis=1)]
    group_first = order[~same][np.cumsum(~same) - 1]  # first row (smallest index) of each sorted row's group
    return order[same], group_first[same], S


def _duplicates(Ft, face_id, *, what="face", defect="duplicate_faces"):
    """The duplicate-element defect of the elements ``Ft`` (rows ``face_id`` of the input)."""
    later, earlier, S = _repeated_rows(Ft)
    if not later.size:
        return []
    k = int(np.argmin(later))
    return [(defect, f"{_plural(later.size, what)} {_verb(later.size, 'repeats', 'repeat')} the vertex set of an "
             f"earlier {what} (first: {what} {face_id[later[k]]} repeats {what} {face_id[earlier[k]]}, vertices "
             f"{tuple(S[later[k]].tolist())})")]


def _edge_topology(Ft, face_id, n):
    """Edge counts and the defects that follow from them (half-edge h = 3 f + k: F[f, k] -> F[f, k+1])."""
    tail = Ft.ravel()
    head = Ft[:, [1, 2, 0]].ravel()
    forward = tail < head
    key = np.minimum(tail, head) * n + np.maximum(tail, head)
    del head  # the half-edge arrays dominate the memory of a large mesh: each goes once it is used
    by_edge = np.argsort(key, kind="stable")  # half-edges grouped by edge, in half-edge order
    if by_edge.size < 2**31:
        by_edge = by_edge.astype(np.int32)
    ks = key[by_edge]
    del key
    first = np.r_[True, ks[1:] != ks[:-1]]
    starts = np.flatnonzero(first)
    keys = ks[starts]
    counts = np.diff(np.r_[starts, ks.size])
    del ks
    elo, ehi = keys // n, keys % n
    defects = []

    over = np.flatnonzero(counts > 2)
    if over.size:
        e = over[0]
        most = f"; at most {counts.max()} faces on an edge" if over.size > 1 else ""
        defects.append(("non_manifold_edge", f"{_plural(over.size, 'edge')} shared by more than 2 faces (first: "
                        f"edge ({elo[e]}, {ehi[e]}) shared by {counts[e]} faces{most})"))
    border = np.flatnonzero(counts == 1)
    if border.size:
        lab = graph_components(n, elo[border], ehi[border])
        loops = np.unique(lab[np.r_[elo[border], ehi[border]]]).size
        defects.append(("open_boundary", f"{_plural(loops, 'boundary loop')} ({_plural(border.size, 'boundary edge')})"))

    n_forward = np.add.reduceat(forward[by_edge], starts, dtype=np.int64)
    twisted = np.flatnonzero((n_forward > 1) | (counts - n_forward > 1))
    if twisted.size:
        e = twisted[0]
        start = int(starts[e])
        group = by_edge[start:start + counts[e]]
        same = group[forward[group] == (n_forward[e] > 1)][:2]
        f1, f2 = face_id[same // 3]
        defects.append(("inconsistent_orientation", f"{_plural(twisted.size, 'edge')} traversed in the same "
                        f"direction by two faces (first: edge ({elo[e]}, {ehi[e]}), faces {f1} and {f2})"))

    n_edges = int(keys.size)
    closed = not (over.size or border.size or twisted.size)
    del keys, elo, ehi, counts, n_forward, starts
    if closed:
        del first, forward
        fans = _fans_of_closed_manifold(Ft, tail, by_edge, n)
    else:
        fans = _fans(Ft, tail, forward, first, by_edge, n)
    pinched = np.flatnonzero(fans > 1)
    if pinched.size:
        v = pinched[0]
        defects.append(("non_manifold_vertex", f"{_plural(pinched.size, 'pinched vertex', 'pinched vertices')} "
                        f"whose faces form more than one fan (first: vertex {v}, {fans[v]} fans)"))
    return {"defects": defects, "n_edges": n_edges}


def _fans_of_closed_manifold(Ft, tail, by_edge, n):
    """Fans per vertex where every edge has two faces traversing it in opposite directions.

    Then each corner has exactly one successor around its vertex: the corner, at the same vertex, of the
    face across the corner's outgoing half-edge. The fans are the cycles of this permutation; pointer
    doubling labels every corner by the smallest corner of its cycle in log2(valence) rounds (measured
    on 100K faces: 8 ms, against 42 ms for the connected components below).
    """
    m = len(Ft)
    index = np.int32 if 3 * m < 2**31 else np.int64  # half the memory of the corner arrays
    twin = np.empty(3 * m, dtype=index)
    pairs = by_edge.reshape(-1, 2)  # each edge's two half-edges are adjacent in by_edge
    twin[pairs[:, 0]], twin[pairs[:, 1]] = pairs[:, 1], pairs[:, 0]
    # half-edge h = 3 f + k runs F[f, k] -> F[f, k+1] and is also corner h; prev(h) ends at F[f, k], so
    # its twin starts there, in the neighbouring face: the successor of corner h is twin(prev(h))
    h = np.arange(3 * m, dtype=index)
    succ = twin[h - h % 3 + (h % 3 + 2) % 3]
    del twin
    label = h.copy()
    steps = int(np.bincount(tail, minlength=n).max())
    jump = succ
    while steps > 0:
        np.minimum(label, label[jump], out=label)
        jump = jump[jump]
        steps //= 2
    return np.bincount(tail[label == h], minlength=n)


def _fans(Ft, tail, forward, first, by_edge, n):
    """Fans per vertex of any edge structure (connected components of the corner graph).

    ``forward``: half-edge h runs from its lower to its higher vertex; ``first``: ``by_edge[i]`` starts a
    new edge (``by_edge[i - 1]`` is of another)."""
    m = len(Ft)
    index = np.int32 if 3 * m < 2**31 else np.int64
    # Fans: corners (3 f + k, at vertex F[f, k]) are linked across every edge they share with the next
    # face of the same edge; a vertex whose corners fall into several components is pinched.
    h = np.arange(3 * m, dtype=index)
    corner_next = h - h % 3 + (h % 3 + 1) % 3
    at_lo = np.where(forward, h, corner_next)
    at_hi = np.where(forward, corner_next, h)
    del corner_next
    link = np.flatnonzero(~first[1:])  # by_edge[i] and by_edge[i + 1] are half-edges of one edge
    a, b = by_edge[link], by_edge[link + 1]
    del link
    fan = graph_components(3 * m, np.concatenate([at_lo[a], at_hi[a]]), np.concatenate([at_lo[b], at_hi[b]]))
    del a, b, at_lo, at_hi
    # each fan is labelled by its smallest corner, which lies at the fan's vertex
    return np.bincount(tail[fan == h], minlength=n)


def _component_sizes(F, n):
    """Faces per vertex-connected component of ``F`` (triangles or tets), largest first."""
    # the corners of an element are connected through the chain F[:, 0] - F[:, 1] - ... - F[:, c-1]
    c, m = F.shape[1], len(F)
    u = np.empty((c - 1) * m, dtype=np.int32 if n < 2**31 else np.int64)
    v = np.empty_like(u)
    for a in range(c - 1):
        u[a * m:(a + 1) * m], v[a * m:(a + 1) * m] = F[:, a], F[:, a + 1]
    lab = graph_components(n, u, v)
    del u, v
    sizes = np.bincount(lab[F[:, 0]], minlength=n)
    return np.sort(sizes[sizes > 0])[::-1]


def graph_components(n: int, u, v) -> np.ndarray:
    """Component labels of the undirected graph on ``n`` nodes with the edges ``(u[i], v[i])``.

    Every node is labelled by the smallest node of its component. Each round the roots hook onto the
    smallest root across their edges (``np.minimum.at``) and pointer jumping compresses the labels; a
    component with an edge to another merges every round, so there are O(log n) rounds. Unlike
    ``scipy.sparse.csgraph.connected_components`` it builds no float64 CSR matrix and transpose: int32
    arrays of the edges' size (the corner graph of a 1.6M-face surface: 480 MB -> about 130 MB).
    """
    index = np.int32 if n < 2**31 else np.int64
    label = np.arange(n, dtype=index)
    u = np.asarray(u, dtype=index)
    v = np.asarray(v, dtype=index)
    while u.size:
        lu, lv = label[u], label[v]
        keep = lu != lv
        if not keep.any():
            break
        lo, hi = np.minimum(lu[keep], lv[keep]), np.maximum(lu[keep], lv[keep])
        del lu, lv
        np.minimum.at(label, hi, lo)
        del lo, hi
        while True:
            nxt = label[label]
            if np.array_equal(nxt, label):
                break
            label = nxt
        u, v = u[keep], v[keep]  # an edge inside one component stays there
    return label


def _size_list(sizes):
    top = [int(x) for x in sizes[:5]]
    return ", ".join(map(str, top)) + (", ..." if len(sizes) > 5 else "")

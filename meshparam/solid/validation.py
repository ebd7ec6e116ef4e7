"""Validation of the input of the ball maps: one solid, face-connected, with one genus-0 boundary.

:func:`validate_tet_mesh` runs before any numerics (STYLE.md rule 2). It checks every defect at once,
with vectorised NumPy and :mod:`scipy.sparse.csgraph`, and raises a single
:class:`~meshparam.errors.MeshValidationError` that leads with the most fundamental defect and lists
the others. :func:`check_tet_mesh` returns the same list without raising (for repair filters).

Defect names, most fundamental first (:data:`TET_DEFECTS`): ``empty``, ``non_finite``,
``index_out_of_range``, ``degenerate_tets``, ``duplicate_tets``, ``inconsistent_orientation``,
``unreferenced_vertices``, ``non_manifold_face``, ``components``, ``boundary_components``,
``boundary_not_manifold``, ``boundary_genus``.

Orientation: a tet is positive when ``det[p1 - p0, p2 - p0, p3 - p0] > 0``. The boundary is the set
of triangles used by exactly one tet, oriented outward (:func:`boundary_faces`).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import MeshParamError, MeshValidationError
from ..geometry import longest_edge_squared
from ..surface.validation import _component_sizes, _duplicates, _plural, _size_list, graph_components
from ..surface.validation import _inspect as _inspect_surface
from .laplacian import min_dihedral_angle, tet_volumes

__all__ = ["TET_DEFECTS", "TET_FACES", "TetMeshInfo", "boundary_faces", "check_tet_mesh", "face_adjacent_tets",
           "face_owner_tets",
           "validate_tet_mesh"]

TET_DEFECTS = (
    "empty",
    "non_finite",
    "index_out_of_range",
    "degenerate_tets",
    "duplicate_tets",
    "inconsistent_orientation",
    "unreferenced_vertices",
    "non_manifold_face",
    "components",
    "boundary_components",
    "boundary_not_manifold",
    "boundary_genus",
)

#: Local corners of the four faces, face ``j`` opposite corner ``j``, each oriented outward for a
#: positively oriented tet (the faces of App. B.3: ``[v2,v3,v4], [v1,v4,v3], [v1,v2,v4], [v1,v3,v2]``).
TET_FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]], dtype=np.int64)

#: A tet is degenerate when ``|volume|`` is at most this fraction of the mean ``|volume|``, or when
#: ``6 |volume|`` is at most this fraction of its longest edge cubed (numerically coplanar corners).
DEGENERATE_VOLUME_RTOL = 1e-12


@dataclass(frozen=True)
class TetMeshInfo:
    """Figures of a valid tet mesh, as measured by :func:`validate_tet_mesh`.

    Attributes
    ----------
    n_vertices, n_tets, n_boundary_faces, n_boundary_vertices, n_interior_vertices : int
    boundary_genus : int
        Genus of the boundary surface (0 for an accepted mesh).
    boundary_components : int
        Connected components of the boundary surface (1 for an accepted mesh).
    volume : float
        Total (positive) volume.
    min_dihedral_deg : float
        Smallest dihedral angle in degrees (slivers make cotangent weights explode).
    flipped_tets : int
        Negatively oriented tets found, and flipped in ``T``: all of them when every tet was negative
        (always), the minority otherwise (only with ``fix_orientation=True``).
    T : (k, 4) int64 array
        The tets, positively oriented (a copy when flipped; same row order).
    boundary_faces : (kb, 3) int64 array
        Outward boundary triangles of ``T`` (see :func:`boundary_faces`).
    """

    n_vertices: int
    n_tets: int
    n_boundary_faces: int
    n_boundary_vertices: int
    n_interior_vertices: int
    boundary_genus: int
    boundary_components: int
    volume: float
    min_dihedral_deg: float
    flipped_tets: int
    T: np.ndarray = field(repr=False, compare=False)
    boundary_faces: np.ndarray = field(repr=False, compare=False)


def validate_tet_mesh(V, T, *, name: str = "mesh", fix_orientation: bool = False) -> TetMeshInfo:
    """Accept a face-connected tet mesh with one closed, manifold, genus-0 boundary, or raise.

    Parameters
    ----------
    V : (n, 3) float array
    T : (k, 4) int array
        Tetrahedra, 0-based. Every vertex must be used by a tet.
    name : str
        Name of the mesh in messages (e.g. the file name).
    fix_orientation : bool
        Flip (swap columns 2 and 3 of) the negatively oriented tets of a mixed mesh instead of
        rejecting it with ``inconsistent_orientation``. A mesh whose tets are *all* negative is
        flipped whatever this says (consistent, only inward: not a defect).

    Returns
    -------
    TetMeshInfo
        Sizes, boundary figures, volume, minimum dihedral angle, the count of flipped tets and the
        positively oriented ``T``.

    Raises
    ------
    MeshValidationError
        When any defect of :data:`TET_DEFECTS` is found; ``err.defects`` lists every
        ``(defect, detail)`` pair, the most fundamental first, e.g. ``"cube: boundary_components:
        2 boundary components (interior cavity?) (boundary faces per component: 108, 12)"``.
    MeshParamError
        When ``V`` is not a numeric ``(n, 3)`` array or ``T`` not an integer ``(k, 4)`` array.

    Notes
    -----
    Checks that a defect makes meaningless are skipped: nothing past ``index_out_of_range``; the
    boundary checks not on a mesh with repeated-vertex or duplicate tets, a face in more than two
    tets, or several components; the genus only on a single, manifold boundary, where
    ``genus = (2 - chi) / 2``, ``chi = V_b - E_b + F_b``. Tets with a repeated vertex are left out of
    the face topology.

    Examples
    --------
    >>> V = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    >>> info = validate_tet_mesh(V, [[0, 1, 2, 3]])
    >>> info.n_boundary_faces, info.boundary_genus, info.n_interior_vertices
    (4, 0, 0)
    """
    defects, topo, T_out = _inspect(V, T, fix_orientation)
    if defects:
        raise MeshValidationError(name, defects[0][0], defects[0][1], defects=defects)
    V = np.asarray(V, dtype=np.float64)
    n_bv = int(topo["n_boundary_vertices"])
    return TetMeshInfo(
        n_vertices=len(V),
        n_tets=len(T_out),
        n_boundary_faces=len(topo["boundary_faces"]),
        n_boundary_vertices=n_bv,
        n_interior_vertices=len(V) - n_bv,
        boundary_genus=int(topo["boundary_genus"]),
        boundary_components=int(topo["boundary_components"]),
        volume=float(tet_volumes(V, T_out).sum()),
        min_dihedral_deg=float(np.degrees(min_dihedral_angle(V, T_out))),
        flipped_tets=int(topo["flipped"]),
        T=T_out,
        boundary_faces=topo["boundary_faces"],
    )


def check_tet_mesh(V, T, *, name: str = "mesh", fix_orientation: bool = False) -> list[tuple[str, str]]:
    """Every defect of the tet mesh as ``(defect, detail)`` pairs, most fundamental first; no raise.

    Same checks and arguments as :func:`validate_tet_mesh` (``name`` is unused in the details).
    Returns an empty list for a valid mesh.
    """
    return _inspect(V, T, fix_orientation)[0]


def boundary_faces(T) -> np.ndarray:
    """Triangles used by exactly one tet, shape (kb, 3) int64, in order of (tet, local face).

    Each is oriented as in its tet (:data:`TET_FACES`), i.e. outward for positively oriented tets;
    libigl's ``igl.boundary_facets`` returns the same triangles with the same orientation.
    Tets with a repeated vertex are left out.
    """
    T = np.asarray(T, dtype=np.int64).reshape(-1, 4)
    keep = _no_repeat(T)
    idx = np.flatnonzero(keep)
    Fall = T[idx][:, TET_FACES].reshape(-1, 3)
    n = int(T.max()) + 1 if T.size else 0
    _, group, counts = _group_faces(Fall, n)
    once = counts[group] == 1
    return np.ascontiguousarray(Fall[once])


# --------------------------------------------------------------------------------------------------
def _no_repeat(T):
    return ((T[:, 0] != T[:, 1]) & (T[:, 0] != T[:, 2]) & (T[:, 0] != T[:, 3])
            & (T[:, 1] != T[:, 2]) & (T[:, 1] != T[:, 3]) & (T[:, 2] != T[:, 3]))


def _group_faces(F, n):
    """(sorted-row order, group id per face, face count per group) of the triangles ``F`` (m, 3)."""
    a, b, c = F[:, 0], F[:, 1], F[:, 2]
    lo = np.minimum(np.minimum(a, b), c)
    hi = np.maximum(np.maximum(a, b), c)
    S = np.column_stack([lo, a + b + c - lo - hi, hi])  # each row sorted (a third of np.sort's time)
    if n < 2_000_000:  # n**3 fits into int64: one key, one sort
        key = (S[:, 0] * n + S[:, 1]) * n + S[:, 2]
        order = np.argsort(key, kind="stable")
        ks = key[order]
        new = np.r_[True, ks[1:] != ks[:-1]] if len(S) else np.zeros(0, bool)
    else:
        order = np.lexsort((S[:, 2], S[:, 1], S[:, 0]))
        Ss = S[order]
        new = np.r_[True, np.any(Ss[1:] != Ss[:-1], axis=1)] if len(S) else np.zeros(0, bool)
    gid_sorted = np.cumsum(new) - 1
    group = np.empty(len(S), dtype=np.int64)
    group[order] = gid_sorted
    counts = np.bincount(gid_sorted, minlength=int(new.sum()))
    return order, group, counts


def _coerce(V, T):
    V = np.asarray(V)
    T = np.asarray(T)
    if V.dtype.kind not in "fiub":
        raise MeshParamError(f"V must be a numeric (n, 3) array, got dtype {V.dtype}")
    V = V.astype(np.float64, copy=False)
    if V.size and (V.ndim != 2 or V.shape[1] != 3):
        raise MeshParamError(f"V must have shape (n, 3), got {V.shape}")
    if T.size and (T.ndim != 2 or T.shape[1] != 4):
        raise MeshParamError(f"T must have shape (k, 4), got {T.shape}")
    if T.size and T.dtype.kind not in "iu":
        if T.dtype.kind != "f" or not np.all(np.isfinite(T)) or np.any(T != np.round(T)):
            raise MeshParamError(f"T must hold integer vertex indices, got dtype {T.dtype}")
    return V.reshape(-1, 3), T.reshape(-1, 4)


def _inspect(V, T, fix_orientation):
    """(sorted defect list, topology figures, positively oriented T) of a tet mesh."""
    V, T = _coerce(V, T)
    n, k = len(V), len(T)
    if n == 0 or k == 0:
        return [("empty", f"{n} vertices and {k} tets")], None, None
    defects = []
    finite = np.isfinite(V).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        defects.append(("non_finite", f"{_plural(bad.size, 'vertex', 'vertices')} with non-finite "
                        f"coordinates (first: vertex {bad[0]}, {tuple(V[bad[0]].tolist())})"))
    T = T.astype(np.int64, copy=False)
    out = (T < 0) | (T >= n)
    if out.any():
        rows = np.flatnonzero(out.any(axis=1))
        t0 = int(rows[0])
        defects.append(("index_out_of_range",
                        f"{_plural(rows.size, 'tet')} {'refers' if rows.size == 1 else 'refer'} to vertices "
                        f"outside [0, {n - 1}] (first: tet {t0} has index {int(T[t0][out[t0]][0])})"))
        return _sorted(defects), None, None

    distinct = _no_repeat(T)
    ok = distinct & finite[T].all(axis=1)
    vol = np.zeros(k)
    vol[ok] = tet_volumes(V, T[ok])
    zero = _degenerate_mask(V, T, vol, ok)
    defects += _degenerate(T, vol, ok, distinct, zero)
    nondeg = ok & ~zero & (vol != 0)

    # orientation: flip the negative ones (all of them always, a minority only when asked)
    neg = nondeg & (vol < 0)
    n_pos, n_neg = int((nondeg & (vol > 0)).sum()), int(neg.sum())
    flipped = 0
    T_or = T.copy() if n_neg else T
    if n_neg:
        T_or[neg] = T_or[neg][:, [0, 1, 3, 2]]
    if n_neg and n_pos:
        if fix_orientation:
            flipped = n_neg
        else:
            minority = "negatively" if n_neg <= n_pos else "positively"
            first = int(np.flatnonzero(neg if n_neg <= n_pos else (nondeg & (vol > 0)))[0])
            defects.append(("inconsistent_orientation",
                            f"{min(n_neg, n_pos)} of {n_pos + n_neg} tets {minority} oriented, the rest the other "
                            f"way (first: tet {first}); pass fix_orientation=True to flip the negative ones"))
    elif n_neg:
        flipped = n_neg
    T_out = T_or if flipped else T

    used = np.bincount(T.ravel(), minlength=n) > 0
    if not used.all():
        free = np.flatnonzero(~used)
        defects.append(("unreferenced_vertices", f"{_plural(free.size, 'vertex', 'vertices')} referenced by "
                        f"no tet (first: vertex {free[0]})"))

    tet_id = np.flatnonzero(distinct)
    Tt = T_or[tet_id] if tet_id.size < k else T_or
    Fall = np.stack([Tt[:, list(face)] for face in TET_FACES], axis=1).reshape(-1, 3)
    order, group, counts = _group_faces(Fall, n)
    defects += _duplicates(T[tet_id], tet_id, what="tet", defect="duplicate_tets")
    over = np.flatnonzero(counts > 2)
    if over.size:
        g = over[0]
        f = np.flatnonzero(group == g)[0]
        most = f"; at most {counts.max()} tets on a face" if over.size > 1 else ""
        defects.append(("non_manifold_face", f"{_plural(over.size, 'triangle')} shared by more than 2 tets "
                        f"(first: face {tuple(np.sort(Fall[f]).tolist())} in {counts[g]} tets{most})"))
    n_comp, comp_detail = _components(group, order, tet_id.size)
    if n_comp > 1:
        defects.append(("components", comp_detail))

    bfaces = Fall[counts[group] == 1]
    topo = {"boundary_faces": np.ascontiguousarray(bfaces), "flipped": flipped,
            "n_boundary_vertices": int(np.unique(bfaces).size), "boundary_genus": None,
            "boundary_components": None}
    blockers = {"duplicate_tets", "non_manifold_face", "components"}
    if not (blockers & {d for d, _ in defects}) and distinct.all():
        defects += _boundary(V, bfaces, n, topo)
    return _sorted(defects), topo, T_out


def _sorted(defects):
    return sorted(defects, key=lambda d: TET_DEFECTS.index(d[0]))


def _degenerate_mask(V, T, vol, ok):
    zero = np.zeros(len(T), dtype=bool)
    if ok.any():
        longest2 = longest_edge_squared(V, T[ok] if not ok.all() else T)
        a = np.abs(vol[ok])
        zero[ok] = (a <= DEGENERATE_VOLUME_RTOL * a.mean()) | (6.0 * a <= DEGENERATE_VOLUME_RTOL * longest2 ** 1.5)
    return zero


def _degenerate(T, vol, ok, distinct, zero):
    bad = np.flatnonzero(zero | ~distinct)
    if not bad.size:
        return []
    t0 = int(bad[0])
    why = "a repeated vertex" if not distinct[t0] else f"volume {vol[t0]:.3g}"
    mean = np.abs(vol[ok]).mean() if ok.any() else 0.0
    return [("degenerate_tets", f"{_plural(bad.size, 'tet')} with zero volume or a repeated vertex "
             f"({int((~distinct).sum())} with a repeated vertex; first: tet {t0} {tuple(T[t0].tolist())}, {why}; "
             f"mean tet volume {mean:.3g})")]


def _face_links(group, order):
    """Pairs ``(a, b)`` of tets that share a face, from :func:`_group_faces` of their faces (4 rows a tet)."""
    gs = group[order]
    link = gs[:-1] == gs[1:]
    return order[:-1][link] // 4, order[1:][link] // 4


def face_owner_tets(T, faces) -> np.ndarray:
    """For each triangle of ``faces`` (any vertex order), a row of ``T`` that has it as a face, or -1."""
    T = np.asarray(T, dtype=np.int64).reshape(-1, 4)
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    own = T[:, TET_FACES].reshape(-1, 3)
    n = int(max(T.max(initial=-1), faces.max(initial=-1))) + 1
    _, group, counts = _group_faces(np.concatenate([own, faces]), n)
    owner = np.full(len(counts), -1, dtype=np.int64)
    owner[group[:len(own)]] = np.arange(len(own)) // 4
    return owner[group[len(own):]]


def face_adjacent_tets(T) -> tuple[np.ndarray, np.ndarray]:
    """Pairs ``(a, b)`` of rows of ``T`` (k, 4) whose tets share a face (each interior face once)."""
    T = np.asarray(T, dtype=np.int64).reshape(-1, 4)
    n = int(T.max()) + 1 if T.size else 0
    order, group, _ = _group_faces(T[:, TET_FACES].reshape(-1, 3), n)
    return _face_links(group, order)


def _components(group, order, m):
    """Components of the tets (rows of the face list are 4 per tet) linked through shared faces."""
    a, b = _face_links(group, order)
    lab = graph_components(m, a, b)
    del a, b
    sizes = np.bincount(lab, minlength=m)
    sizes = np.sort(sizes[sizes > 0])[::-1]
    n_comp = int(sizes.size)
    if n_comp <= 1:
        return n_comp, ""
    return n_comp, (f"{n_comp} connected components (tets joined through faces), expected 1 "
                    f"(tets per component: {_size_list(sizes)})")


#: Surface defects (meshparam.surface.validation) that make a boundary non-manifold.
_NON_MANIFOLD = ("non_manifold_edge", "open_boundary", "non_manifold_vertex", "inconsistent_orientation")


def _boundary(V, F, n, topo):
    """Defects of the boundary surface ``F`` (outward triangles); fills the boundary figures of ``topo``.

    The surface checks are those of :mod:`meshparam.surface.validation` (the interior vertices, referenced by
    no boundary face, are not a boundary defect).
    """
    found, surface = _inspect_surface(V, F)
    found = dict(found)
    defects = []
    sizes = _component_sizes(F, n)
    topo["boundary_components"] = int(sizes.size)
    if sizes.size > 1:
        defects.append(("boundary_components", f"{sizes.size} boundary components (interior cavity?), expected 1 "
                        f"(boundary faces per component: {_size_list(sizes)})"))
    problems = [found[d] for d in _NON_MANIFOLD if d in found]
    if problems:
        defects.append(("boundary_not_manifold", "; ".join(problems)))
    if surface is not None and surface["genus"] is not None:
        topo["boundary_genus"] = surface["genus"]
    if "genus" in found:
        defects.append(("boundary_genus", f"boundary {found['genus']}"))
    return defects

"""Hollowing a solid for 3D printing through its volume-preserving ball map (Sec. 7.2)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..errors import ParameterError
from ..params import check_options
from ..solid.validation import boundary_faces, face_adjacent_tets
from .common import mapped_solid
from .cutting import LevelCutMesh

__all__ = ["hollow_shell", "Hollow"]


@dataclass
class Hollow:
    """A shell: the solid minus the preimage of a concentric ball.

    Attributes
    ----------
    shell : (V, F)
        The printable surface: the solid's boundary, exactly as given (outward), and the inner wall
        facing the cavity; closed and consistently oriented.
    cavity : (V, F)
        The inner wall alone, oriented outward from the cavity.
    shell_solid : (V, T)
        The shell's tets.
    capacity : float
        Cavity volume / solid volume, as built.
    requested_capacity : float or None
    requested_thickness : float or None
    radius : float
        Radius of the concentric sphere in the ball whose preimage is the inner wall.
    thickness : dict
        Distance from each inner-wall vertex to the outer surface: ``min``, ``p5``, ``median``,
        ``mean``, ``max``; and ``min_outer_to_inner`` (outer vertices to the inner wall).
    refinements : int
        Times every tet was split into 8 before cutting (see :data:`MAX_IMAGE_EDGE`).
    """

    shell: tuple
    cavity: tuple
    shell_solid: tuple
    capacity: float
    radius: float
    thickness: dict
    requested_capacity: float | None = None
    requested_thickness: float | None = None
    balanced: bool = True
    volume: float = 0.0
    cut_tets: int = 0
    map_seconds: float = 0.0
    map_metrics: dict | None = None
    searches: list = field(default_factory=list)
    refinements: int = 0

    @property
    def min_thickness(self) -> float:
        """Thinnest wall found: the smaller of the two vertex-to-surface distances."""
        return float(min(self.thickness["min"], self.thickness["min_outer_to_inner"]))


def hollow_shell(V, T, U=None, *, capacity: float | None = None, thickness: float | None = None,
                 balance: bool = True, name: str = "mesh", method: str = "refined", solver: str = "auto",
                 backend: str = "auto", validate: bool = True) -> Hollow:
    """Hollow a solid to a shell whose cavity holds ``capacity`` of its volume (Sec. 7.2, Fig. 7.2).

    Parameters
    ----------
    V : (n, 3) float array
    T : (k, 4) int array
        A solid with one genus-0 boundary.
    U : (n, 3) float array, optional
        Its ball map, bijective; computed with VSEM when omitted.
    capacity : float, optional
        Cavity volume over solid volume, in (0, 1). The default when neither this nor
        ``thickness`` is given: 0.63, the paper's figure.
    thickness : float, optional
        Instead of ``capacity``: the thinnest wall wanted, in the solid's units; the largest
        cavity whose wall is nowhere thinner is built (bisection on the sphere's radius).
    balance : bool
        True (default): the sphere's radius is set so that the cavity's volume *in the solid* is
        exactly ``capacity`` (to round-off); False: radius ``capacity ** (1/3)``, as the paper
        does, so the achieved capacity shows the map's volume distortion.
    name, method, solver, backend, validate
        As in :func:`meshparam.apps.common.mapped_solid`.

    Returns
    -------
    Hollow

    Raises
    ------
    ParameterError
        Both or an out-of-range ``capacity``/``thickness``, or a ``thickness`` no cavity allows.
    MeshValidationError
        Invalid solid, or a map that inverts tets.

    Notes
    -----
    A volume-preserving map sends the ball of radius ``r`` to a region holding ``r^3`` of the
    solid, so the inner wall is the preimage of the sphere ``|y| = capacity^(1/3)``. It is cut out
    of the solid's own tets along the piecewise-linear interpolant of ``|f|^2`` (one planar piece
    per tet, :class:`meshparam.apps.cutting.LevelCutMesh`): the wall is a closed surface strictly
    inside the solid (boundary vertices have ``|f| = 1``), it meets the outer surface nowhere, and
    no two of its triangles cross. The shell is the set of pieces outside it, and its boundary is
    the outer surface plus the inner wall, reversed.
    """
    check_options("hollow_shell", locals())
    if capacity is not None and thickness is not None:
        raise ParameterError("thickness", thickness, "either capacity or thickness, not both")
    if thickness is None:
        capacity = 0.63 if capacity is None else capacity
        if isinstance(capacity, bool) or not isinstance(capacity, (int, float, np.floating)) \
                or not 0.0 < float(capacity) < 1.0:
            raise ParameterError("capacity", capacity, "a number strictly between 0 and 1")
        capacity = float(capacity)
    elif isinstance(thickness, bool) or not isinstance(thickness, (int, float, np.floating)) \
            or not np.isfinite(thickness) or thickness <= 0:
        raise ParameterError("thickness", thickness, "a positive length in the solid's units")

    solid = mapped_solid(V, T, U, name=name, method=method, solver=solver, backend=backend, validate=validate)
    outer = boundary_faces(solid.T)
    total = solid.volume
    searches = []
    if thickness is None:
        r0 = capacity ** (1.0 / 3.0)
        base, refinements = _refined(solid, (0.5 * r0, min(1.0, r0 + 0.2)))
        field = _radius_field(base)
        level = _capacity_level(base, field, capacity, total) if balance else capacity ** (2.0 / 3.0)
        mesh, cut = _carve(base, field, level)
        cavity = mesh.region_surface(0)
        stats = _thickness(solid.V, outer, cavity)
    else:
        base, refinements = _refined(solid, (0.1, 1.0))
        level, mesh, cut, cavity, stats, searches = _shell_for_thickness(solid, base, outer, float(thickness),
                                                                         total, name)
    shell = _shell_surface(solid.V, outer, cavity)
    built = mesh.region_volume(0) / total
    return Hollow(shell=shell, cavity=cavity, shell_solid=mesh.region_solid(1), capacity=float(built),
                  radius=float(np.sqrt(level)), thickness=stats, requested_capacity=capacity,
                  requested_thickness=None if thickness is None else float(thickness), balanced=bool(balance),
                  volume=total, cut_tets=cut, map_seconds=solid.map_seconds, map_metrics=solid.map_metrics,
                  searches=searches, refinements=refinements)


#: The sphere is cut along the piecewise-linear interpolant of ``|f|^2``, which lies above it by up to
#: a quarter of the squared image edge. Where the image tets that the sphere crosses have edges longer
#: than this (their median), every tet is split into 8 first (up to :data:`MAX_REFINEMENTS`
#: times, and :data:`MAX_TETS`): a coarse solid, or one whose limbs have no interior vertex (every
#: vertex at ``|f| = 1``, where the interpolant cannot dip below the sphere at all), gets a wall that
#: follows the true preimage.
MAX_IMAGE_EDGE = 0.2
MAX_REFINEMENTS = 3
MAX_TETS = 3_000_000


def _refined(solid, band):
    """A :class:`LevelCutMesh` of the solid, refined until the tets near radii ``band`` are fine enough."""
    mesh = LevelCutMesh(solid.V, solid.U, solid.T)
    refinements = 0
    while refinements < MAX_REFINEMENTS and 8 * len(mesh.T) <= MAX_TETS:
        Y = mesh.Y[mesh.T]
        centre = Y.mean(axis=1)
        spread = np.linalg.norm(Y - centre[:, None], axis=2).max(axis=1)
        reach = np.linalg.norm(Y, axis=2).max(axis=1)
        near = (np.linalg.norm(centre, axis=1) - spread <= band[1]) & (reach >= band[0])
        if not near.any():
            break
        edges = np.linalg.norm(Y[near][:, [1, 2, 3, 2, 3, 3]] - Y[near][:, [0, 0, 0, 1, 1, 2]], axis=2).max(axis=1)
        if np.median(edges) <= MAX_IMAGE_EDGE:
            break
        mesh.refine()
        refinements += 1
    return mesh, refinements


def _radius_field(base) -> np.ndarray:
    """``|Y|^2`` per vertex, and 1 on the solid's boundary (refinement puts boundary midpoints on
    chords, inside the sphere: the cavity must not reach them)."""
    field = np.einsum("ij,ij->i", base.Y, base.Y)
    on_boundary = np.unique(boundary_faces(base.T))
    field[on_boundary] = np.maximum(field[on_boundary], 1.0)
    return field


def _carve(base, field, level):
    mesh = LevelCutMesh(base.X, base.Y, base.T)
    cut = mesh.cut(field, level, above=1, below=0)
    _absorb_pockets(mesh)
    return mesh, cut


def _absorb_pockets(mesh) -> int:
    """Relabel every connected piece of the cavity (label 0) but the largest as shell (label 1), then every
    piece of the shell but the largest as cavity; return how many tets changed.

    The piecewise-linear interpolant of ``|f|^2`` is not ``|f|^2`` inside a tet, so its level set can close
    on itself in a few tets (seen: a pocket of 16 faces, 3e-7 of the volume, beside the 0.45 cavity of a
    2.8K-tet solid): a void that no printer wants and that the reported capacity should not count.
    """
    import scipy.sparse as sp
    from scipy.sparse.csgraph import connected_components

    k = len(mesh.T)
    a, b = face_adjacent_tets(mesh.T)  # tets across each interior face
    changed = 0
    for region in (0, 1):
        lab = mesh.labels
        same = (lab[a] == region) & (lab[b] == region)
        graph = sp.coo_matrix((np.ones(int(same.sum())), (a[same], b[same])), shape=(k, k))
        _, comp = connected_components(graph, directed=False)
        mask = lab == region
        if not mask.any():
            continue
        volume = np.bincount(comp[mask], weights=mesh.volumes[mask], minlength=int(comp.max()) + 1)
        stray = mask & (comp != int(np.argmax(volume)))
        mesh.labels[stray] = 1 - region
        changed += int(stray.sum())
    return changed


def _capacity_level(base, field, capacity, total):
    """Squared radius whose preimage encloses ``capacity`` of the solid's volume."""
    return base.level_for_volume(field, (1.0 - capacity) * total, None, bracket=(0.0, 1.0))


def _shell_for_thickness(solid, base, outer, thickness, total, name):
    """Largest cavity with no wall thinner than ``thickness``: bisection on the squared radius.

    Returns ``(level, mesh, cut tets, cavity, thickness statistics, search log)`` of that cavity.
    """
    field = _radius_field(base)
    searches = []

    def wall(level):
        mesh, cut = _carve(base, field, level)
        cavity = mesh.region_surface(0)
        stats = _thickness(solid.V, outer, cavity)
        value = min(stats["min"], stats["min_outer_to_inner"])
        searches.append({"radius": float(np.sqrt(level)), "capacity": mesh.region_volume(0) / total,
                         "min_thickness": float(value)})
        return value, (level, mesh, cut, cavity, stats)

    # the smallest cavity tried holds 0.1 % of the volume: smaller ones shrink to a few tets
    lo = _capacity_level(base, field, 1e-3, total)
    hi = _capacity_level(base, field, 1.0 - 1e-3, total)
    value, best = wall(lo)
    if value < thickness:
        raise ParameterError("thickness", thickness,
                             f"at most {value:.6g} for {name} (a cavity of {100 * searches[-1]['capacity']:.1f}% "
                             f"of the volume already leaves walls that thin)")
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        value, found = wall(mid)
        if value >= thickness:
            lo, best = mid, found
        else:
            hi = mid
        if hi - lo < 1e-4 * hi:
            break
    return (*best, searches)


def _shell_surface(V, outer, cavity):
    """The solid's own boundary (its vertices and faces as they are) and the inner wall, reversed."""
    used = np.unique(outer)
    remap = np.full(len(V), -1, dtype=np.int64)
    remap[used] = np.arange(used.size)
    Vc, Fc = cavity
    return np.vstack([V[used], Vc]), np.vstack([remap[outer], Fc[:, ::-1] + used.size])


def _thickness(V, outer, cavity) -> dict:
    """Wall thickness: distances between the inner wall ``cavity`` and the outer surface, both ways."""
    import igl

    Vc, Fc = cavity
    if len(Fc) == 0:
        raise ValueError("the cavity is empty: no tet reaches inside the requested sphere")
    Vo = np.ascontiguousarray(V)
    Fo = np.ascontiguousarray(outer, dtype=np.int64)
    d2 = igl.point_mesh_squared_distance(np.ascontiguousarray(Vc), Vo, Fo)[0]
    d = np.sqrt(np.maximum(d2, 0.0))
    used = np.unique(Fo)
    back = igl.point_mesh_squared_distance(np.ascontiguousarray(Vo[used]), np.ascontiguousarray(Vc),
                                           np.ascontiguousarray(Fc, dtype=np.int64))[0]
    return {"min": float(d.min()), "p5": float(np.percentile(d, 5)), "median": float(np.median(d)),
            "mean": float(d.mean()), "max": float(d.max()),
            "min_outer_to_inner": float(np.sqrt(max(float(back.min()), 0.0)))}

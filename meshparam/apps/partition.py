"""Equal-volume partition of a solid through its volume-preserving ball map (Sec. 7.1)."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from ..errors import ParameterError
from ..params import check_options
from .common import mapped_solid
from .cutting import LevelCutMesh

__all__ = ["equal_volume_partition", "Partition", "SCHEMES"]

SCHEMES = ("octants", "slabs", "sectors")
_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass
class Partition:
    """Parts of a solid, each a closed surface and a tet mesh, in the solid's coordinates.

    Attributes
    ----------
    surfaces : list of (V, F)
        Boundary of each part, outward oriented, on its own vertices.
    solids : list of (V, T)
        Tets of each part (positively oriented), on their own vertices.
    volumes : (N,) float array
        Volume of each part divided by the solid's volume (Table 7.1 normalises the same way).
    levels : list of dict
        Every cut: the field (``"x"``, ``"y"``, ``"z"`` or ``"angle"``), where it was placed, and
        the part of the ball it split.
    cut_tets : int
        Tets split by the cuts (each is replaced by 2-12 pieces).
    """

    surfaces: list
    solids: list
    volumes: np.ndarray
    scheme: str
    balanced: bool
    levels: list = field(default_factory=list)
    cut_tets: int = 0
    volume: float = 0.0
    map_seconds: float = 0.0
    map_metrics: dict | None = None

    @property
    def volume_sd(self) -> float:
        """Population standard deviation of :attr:`volumes` (ideal 0)."""
        return float(np.std(self.volumes))

    @property
    def volume_total(self) -> float:
        """Sum of :attr:`volumes` (1 up to round-off: the pieces tile the solid exactly)."""
        return float(np.sum(self.volumes))


def equal_volume_partition(V, T, U=None, *, parts: int = 8, scheme: Literal["octants", "slabs", "sectors"] = "octants",
                           axis: Literal["x", "y", "z"] = "z", balance: bool = True, name: str = "mesh",
                           method: str = "refined", solver: str = "auto", backend: str = "auto",
                           validate: bool = True) -> Partition:
    """Cut a solid into ``parts`` pieces of equal volume by cutting its ball map (Sec. 7.1, Fig. 7.1).

    Parameters
    ----------
    V : (n, 3) float array
    T : (k, 4) int array
        A solid with one genus-0 boundary (as for :func:`meshparam.ball_volume_preserving_map`).
    U : (n, 3) float array, optional
        Its ball map, bijective (no inverted tet). Computed with VSEM (``method``, ``solver``,
        ``backend``) when omitted.
    parts : int
        Number of parts: 8 for ``"octants"``; any ``N >= 1`` for ``"slabs"`` and ``"sectors"``.
    scheme : {"octants", "slabs", "sectors"}
        Cuts of the ball: the three coordinate planes (the paper's x = 0, y = 0, z = 0); ``N - 1``
        planes across ``axis``; ``N`` half-planes around ``axis``.
    axis : {"x", "y", "z"}
        Ball axis across which slabs are stacked, or around which sectors turn.
    balance : bool
        True (default): each cut is moved (a plane parallel to itself, a half-plane about the
        axis) until the solid's volume, not the ball's, splits as asked, so the parts are equal to
        round-off whatever the map's remaining volume distortion. The octants are cut one plane at
        a time (z, then y in each half, then x in each quarter), so the balanced planes of
        different halves differ slightly. False: the ball's own equal-volume cuts, as in the
        paper; the parts' volumes then measure the map's volume distortion.
    name, method, solver, backend, validate
        As in :func:`meshparam.apps.common.mapped_solid`.

    Returns
    -------
    Partition

    Raises
    ------
    ParameterError
        ``parts`` < 1, not an integer, or not 8 for octants; unknown ``scheme`` or ``axis``.
    MeshValidationError
        Invalid solid, or a map that inverts tets.

    Notes
    -----
    The map is affine on each tet, so each part is the preimage of a region of the ball cut out
    of the solid's own tets (:class:`meshparam.apps.cutting.LevelCutMesh`): the parts tile the
    solid exactly, and each is bounded by a closed surface made of pieces of the solid's boundary
    and of the cut planes' preimages.

    Examples
    --------
    >>> from meshparam.apps.partition import equal_volume_partition
    >>> part = equal_volume_partition(V, T)            # doctest: +SKIP
    >>> part.volumes, part.volume_sd                   # doctest: +SKIP
    """
    check_options("equal_volume_partition", locals())
    parts = _check_parts(parts, scheme, axis)
    solid = mapped_solid(V, T, U, name=name, method=method, solver=solver, backend=backend, validate=validate)
    mesh = LevelCutMesh(solid.V, solid.U, solid.T)
    total = mesh.region_volume(None)
    k = _AXES[axis]
    if scheme == "octants":
        levels = _octants(mesh, total, balance)
    elif scheme == "slabs":
        levels = _slabs(mesh, total, parts, k, balance)
    else:
        levels = _sectors(mesh, total, parts, k, balance)
    surfaces = [mesh.region_surface(p) for p in range(parts)]
    solids = [mesh.region_solid(p) for p in range(parts)]
    volumes = np.array([mesh.region_volume(p) for p in range(parts)]) / total
    cut = sum(level["cut_tets"] for level in levels)
    return Partition(surfaces=surfaces, solids=solids, volumes=volumes, scheme=scheme, balanced=bool(balance),
                     levels=levels, cut_tets=cut, volume=total, map_seconds=solid.map_seconds,
                     map_metrics=solid.map_metrics)


def _check_parts(parts, scheme, axis) -> int:
    if scheme not in SCHEMES:
        raise ParameterError("scheme", scheme, f"one of {', '.join(SCHEMES)}")
    if axis not in _AXES:
        raise ParameterError("axis", axis, "one of x, y, z")
    if isinstance(parts, bool) or not isinstance(parts, (int, np.integer)):
        raise ParameterError("parts", parts, "an integer >= 1")
    if parts < 1:
        raise ParameterError("parts", parts, "an integer >= 1")
    if scheme == "octants" and parts != 8:
        raise ParameterError("parts", parts, "8 for scheme 'octants' (use 'slabs' or 'sectors' for other counts)")
    return int(parts)


def _split(mesh, field, *, region, volume_above, plain_level, balance, above, below, name):
    level = mesh.level_for_volume(field, volume_above, region) if balance else plain_level
    cut = mesh.cut(field, level, region=region, above=above, below=below)
    return {"field": name, "level": float(level), "region": int(region) if region is not None else None,
            "cut_tets": int(cut)}


def _octants(mesh, total, balance):
    """Binary tree of cuts: node ``r`` splits into ``2r`` (below) and ``2r + 1`` (above); leaves 8..15.

    Leaf ``8 + 4 bz + 2 by + bx`` is the octant on the positive side of z (``bz = 1``), y, x: part
    ``bx + 2 by + 4 bz``.
    """
    mesh.labels[:] = 1
    levels = []
    for depth, (axis, name) in enumerate(((2, "z"), (1, "y"), (0, "x"))):
        for node in range(2 ** depth, 2 ** (depth + 1)):
            field = mesh.Y[:, axis]
            levels.append(_split(mesh, field, region=node, volume_above=mesh.region_volume(node) / 2,
                                 plain_level=0.0, balance=balance, above=2 * node + 1, below=2 * node, name=name))
    mesh.labels -= 8
    return levels


def _slabs(mesh, total, parts, axis, balance):
    """Part ``j`` lies below part ``j + 1``; the rest waits under label ``parts``."""
    from scipy.optimize import brentq

    name = "xyz"[axis]
    mesh.labels[:] = parts
    levels = []
    for j in range(parts - 1):
        share = (j + 1) / parts
        # the unit ball's volume below height h is (h + 1)^2 (2 - h) / 4 of the whole
        plain = brentq(lambda h: (h + 1) ** 2 * (2 - h) / 4 - share, -1.0, 1.0, xtol=1e-15)
        levels.append(_split(mesh, mesh.Y[:, axis], region=parts, volume_above=total * (parts - 1 - j) / parts,
                             plain_level=plain, balance=balance, above=parts, below=j, name=name))
    mesh.labels[mesh.labels == parts] = parts - 1
    return levels


def _sectors(mesh, total, parts, axis, balance):
    """Half-planes about ``axis`` at angles ``theta_0 = 0 < theta_1 < ... < 2 pi``.

    Every plane through the axis cuts the whole mesh (its two half-planes bound different
    sectors), so the mesh stays conforming everywhere; afterwards each piece lies in one sector
    and is labelled by the angle of its image centroid. The sector ``[theta_j, theta_j+1]`` is
    narrower than pi (``parts >= 3``), so its volume is that of the half-space above
    ``theta_j``'s plane intersected with the half-space below ``theta_j+1``'s: a balanced
    ``theta_j+1`` is the root of a monotone function.
    """
    if parts == 1:
        mesh.labels[:] = 0
        return []
    u, v = [(1, 2), (2, 0), (0, 1)][axis]  # a right-handed frame (u, v, axis)

    def plane_field(theta):
        # positive on the side of angles (theta, theta + pi)
        return -np.sin(theta) * mesh.Y[:, u] + np.cos(theta) * mesh.Y[:, v]

    levels = []

    def cut_at(theta):
        n = mesh.cut(plane_field(theta), 0.0)
        levels.append({"field": "angle", "level": float(theta), "region": None, "cut_tets": int(n)})

    if parts == 2:
        theta = 0.0
        if balance:
            from scipy.optimize import brentq

            def excess(t):
                return mesh.volume_above(plane_field(t), 0.0) - total / 2

            # odd under theta -> theta + pi, so a root lies in [0, pi]
            e0, e1 = excess(0.0), excess(np.pi)
            if e0 * e1 < 0:
                theta = brentq(excess, 0.0, np.pi, xtol=1e-15)
            else:  # already split to round-off
                theta = 0.0 if abs(e0) <= abs(e1) else np.pi
        cut_at(theta)
        thetas = [theta, theta + np.pi]
    else:
        thetas = [0.0]
        cut_at(0.0)
        for j in range(1, parts):
            previous = thetas[-1]
            if balance:
                theta = _balanced_angle(mesh, plane_field, previous, total / parts)
            else:
                theta = 2 * np.pi * j / parts
            thetas.append(theta)
            cut_at(theta)
    centroid = mesh.Y[mesh.T].mean(axis=1)
    angle = np.mod(np.arctan2(centroid[:, v], centroid[:, u]) - thetas[0], 2 * np.pi)
    edges = np.mod(np.asarray(thetas) - thetas[0], 2 * np.pi)
    edges[0] = 0.0
    mesh.labels[:] = np.clip(np.searchsorted(edges, angle, side="right") - 1, 0, parts - 1)
    return levels


def _balanced_angle(mesh, plane_field, previous, share):
    """Angle ``theta`` in ``(previous, previous + pi)`` whose wedge from ``previous`` holds ``share``."""
    from scipy.optimize import brentq

    side = plane_field(previous)[mesh.T].sum(axis=1) > 0  # the pieces above the previous plane
    base = mesh.region_volume(side)

    def wedge(theta):
        return base - mesh.volume_above(plane_field(theta), 0.0, side) - share

    hi = previous + np.pi
    if wedge(hi - 1e-12) < 0:
        raise ValueError(f"no half-plane within pi of {previous:.6g} rad holds {share:.6g} of the volume")
    return brentq(wedge, previous, hi - 1e-12, xtol=1e-15)

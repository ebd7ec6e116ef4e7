"""Application filters (Sec. 7): equal-volume parts and a printable hollow shell, cut through the ball map.

Thin adapters of :func:`meshparam.apps.partition.equal_volume_partition` and
:func:`meshparam.apps.hollow.hollow_shell`: they read the solid (and its ball map, when one is stored)
from the side store, put every new solid's boundary into the MeshSet with its tets beside it, and
report. The library's :class:`~meshparam.errors.ParameterError` becomes the filter layer's
:class:`~meshparam.filters.errors.FilterParameterError`, naming the filter and the parameter.
"""
from __future__ import annotations

import logging
from contextlib import contextmanager
from typing import Annotated, Literal

import pymeshlab

from meshparam.errors import ParameterError
from meshparam.params import option_range

from .errors import FilterParameterError, NativeFilterError
from .preconditions import BALL_PARAMETRIZATION, TET_MESH_ATTACHED
from .spec import Length, Precondition, Range, format_value, register

__all__ = ["SOLID_OR_BALL_MAP", "generate_hollow_shell", "generate_splitting_by_equal_volume"]

log = logging.getLogger(__name__)


def _solid_or_ball_map(ctx, text):
    rec = ctx.record()
    if rec is not None and rec.kind == "ball_map":
        BALL_PARAMETRIZATION.check(ctx, text)
    else:
        TET_MESH_ATTACHED.check(ctx, text)


#: The current mesh is a solid (its map is then computed) or a ball map (reused, with its source solid).
SOLID_OR_BALL_MAP = Precondition("a tet mesh is attached to the current mesh, or it is a ball parametrization "
                                 "whose source solid is in the MeshSet", _solid_or_ball_map)


def _mapped_solid(ctx) -> dict:
    """The solid under the current mesh and its stored ball map, if the current mesh is one.

    A ball map's layer carries the image ``U`` on the solid's rows (``generate_ball_volume_preserving_parametrization``);
    a solid's layer carries no map, and the library computes one (VSEM, refined).
    """
    rec = ctx.record()
    if rec.kind == "ball_map":
        solid = ctx.record(rec.source_id)
        return {"solid_id": rec.source_id, "V": solid.V, "T": rec.T, "U": rec.V, "ball_id": ctx.mesh_id}
    return {"solid_id": ctx.mesh_id, "V": rec.V, "T": rec.T, "U": None, "ball_id": None}


def _map_report(found: dict) -> dict:
    return {"source_mesh_id": found["solid_id"], "ball_map_mesh_id": found["ball_id"],
            "ball_map": "computed" if found["U"] is None else "stored"}


@contextmanager
def _named_parameter_errors(filter_name: str, given: dict | None = None):
    """Turn the library's :class:`ParameterError` into :class:`FilterParameterError`; ``given`` maps an
    option to the value as the caller wrote it, when the library saw it converted."""
    try:
        yield
    except ParameterError as err:
        shown = (given or {}).get(err.option)
        got = f"{err.value!r}" if shown is None else f"{shown} ({err.value:g} in the mesh's units)"
        raise FilterParameterError(filter_name, err.option, f"got {got}: expected {err.expected}") from None


def _topology(ctx, mesh_id: int) -> dict:
    from meshparam.cli.apps import surface_topology

    return surface_topology(*ctx.arrays(mesh_id))


# --------------------------------------------------------------------------------------------------
@register(preconditions=(SOLID_OR_BALL_MAP,))
def generate_splitting_by_equal_volume(ctx, *, parts: Annotated[int, option_range("equal_volume_partition", "parts")] = 8,
                                       scheme: Literal["octants", "slabs", "sectors"] = "octants",
                                       axis: Literal["x", "y", "z"] = "z", balance: bool = True) -> dict:
    """Cut the solid into parts of equal volume by cutting its volume-preserving ball map (Sec. 7.1).

    The current mesh is a solid (a tet mesh attached to it: its ball map is computed, VSEM refined)
    or a ball map made by ``generate_ball_volume_preserving_parametrization`` (reused: the cuts go
    through that map, back to its source solid). Each part becomes a new layer named
    ``"<solid> part k"`` (k from 0, in the library's order), its closed outward surface in the solid's
    coordinates with the part's tets in the side store, so every part is a solid for the next filter.
    The last part is the current mesh afterwards, as each new layer becomes current in turn. Calls
    :func:`meshparam.apps.partition.equal_volume_partition`.

    Parameters
    ----------
    parts : int, default 8
        Number of parts: 8 for ``'octants'``; any count for ``'slabs'`` and ``'sectors'``.
    scheme : {'octants', 'slabs', 'sectors'}, default 'octants'
        Cuts of the ball: the three coordinate planes (the paper's x = 0, y = 0, z = 0);
        ``parts - 1`` parallel planes across ``axis``; ``parts`` half-planes around ``axis``.
    axis : {'x', 'y', 'z'}, default 'z'
        Ball axis across which slabs are stacked, or around which sectors turn (octants ignore it).
    balance : bool, default True
        Move each cut until the solid's volume, not the ball's, splits as asked (parts equal to
        round-off); False cuts the ball at its own equal-volume planes, as the paper does, so the
        parts' volumes show the map's volume distortion.

    Returns
    -------
    dict
        ``mesh_id`` (the last part, current), ``mesh_ids`` (every part's layer, in order),
        ``source_mesh_id`` (the solid), ``ball_map_mesh_id`` (the ball map's layer, or None) and
        ``ball_map`` (``'stored'`` or ``'computed'``); ``parts``, ``scheme``, ``axis``, ``balanced``;
        ``volumes_normalized`` (each part's volume over the solid's), ``volume_sd`` (their population
        SD), ``volume_total_normalized`` (their sum, 1 to round-off), ``volume`` (the solid's),
        ``cut_tets``, ``cuts``; ``part_layers``: per part ``index``, ``mesh_id``, ``label``, sizes,
        ``volume_normalized``, ``closed``, ``components`` and ``euler`` of its surface.

    Raises
    ------
    FilterPreconditionError
        The current mesh is neither a solid nor a ball map whose source solid is in the MeshSet.
    FilterParameterError
        ``parts`` below 1, or other than 8 for ``'octants'``; an unknown ``scheme`` or ``axis``.
    MeshValidationError
        The solid is not one solid with one genus-0 boundary, or the map inverts tets
        (``map_not_bijective``): the parts would overlap.
    """
    from meshparam.apps.partition import equal_volume_partition

    found = _mapped_solid(ctx)
    solid_label = ctx.ms.mesh(found["solid_id"]).label() or f"mesh {found['solid_id']}"
    with _named_parameter_errors(ctx.filter_name):
        part = equal_volume_partition(found["V"], found["T"], found["U"], parts=parts, scheme=scheme, axis=axis,
                                      balance=balance, name=solid_label)
    layers = []
    for k, (Vt, Tt) in enumerate(part.solids):
        label = f"{solid_label} part {k}"
        mid = ctx.attach_tet_mesh(Vt, Tt, label=label,
                                  info={"filter": ctx.filter_name, "source_mesh_id": found["solid_id"], "part": k})
        mesh = ctx.ms.mesh(mid)
        layers.append({"index": k, "mesh_id": mid, "label": label, "n_vertices": mesh.vertex_number(),
                       "n_faces": mesh.face_number(), "n_tets": int(len(Tt)),
                       "volume_normalized": float(part.volumes[k]), **_topology(ctx, mid)})
    open_parts = [layer["index"] for layer in layers if not layer["closed"]]
    if open_parts:
        log.warning("%s: parts %s are not closed surfaces", solid_label, open_parts)
    return {"mesh_id": ctx.mesh_id, "mesh_ids": [layer["mesh_id"] for layer in layers], **_map_report(found),
            "parts": len(layers), "scheme": part.scheme, "axis": axis, "balanced": part.balanced,
            "volumes_normalized": [float(v) for v in part.volumes], "volume_sd": part.volume_sd,
            "volume_total_normalized": part.volume_total, "volume": float(part.volume), "cut_tets": int(part.cut_tets),
            "cuts": part.levels, "part_layers": layers}


# --------------------------------------------------------------------------------------------------
@register(preconditions=(SOLID_OR_BALL_MAP,))
def generate_hollow_shell(ctx, *, capacity: Annotated[float, option_range("hollow_shell", "capacity")]
                          = 0.63,
                          thickness: Annotated[Length, Range(0, 100, max_inclusive=False)]
                          = pymeshlab.PercentageValue(0.0),
                          balance: bool = True, check_self_intersections: bool = True) -> dict:
    """Hollow the solid to a printable shell: the inner wall is the preimage of a sphere in the ball map (Sec. 7.2).

    The current mesh is a solid (its ball map is computed, VSEM refined) or a ball map made by
    ``generate_ball_volume_preserving_parametrization`` (reused). The shell's surface (the outer
    surface plus the inner wall, reversed: one closed, consistently oriented surface) becomes a new
    current layer ``"<solid> shell"``, in the solid's coordinates: the solid's own boundary faces as
    they are, and the inner wall. No tets are attached to it: the shell's tets (``n_tets`` of them) are
    cut from a refined copy of the solid whose boundary subdivides the outer faces, which is not the
    surface to print. Calls :func:`meshparam.apps.hollow.hollow_shell`; then, when asked, pymeshlab's native
    ``compute_selection_by_self_intersections_per_face`` counts the crossing faces (and the
    selection is cleared again).

    Parameters
    ----------
    capacity : float, default 0.63
        Cavity volume over solid volume, strictly between 0 and 1 (0.63 is the paper's figure).
        Ignored when ``thickness`` is set.
    thickness : PercentageValue or PureValue, default PercentageValue(0)
        Instead of ``capacity``: the thinnest wall wanted, in percent of the solid's bounding-box
        diagonal or as an absolute length; the largest cavity whose wall is nowhere thinner is built.
        ``PercentageValue(0)`` (the default) leaves it unset.
    balance : bool, default True
        Set the sphere's radius so that the cavity holds exactly ``capacity`` of the solid's volume
        (to round-off); False uses radius ``capacity ** (1/3)``, as the paper does, so the built
        capacity shows the map's volume distortion.
    check_self_intersections : bool, default True
        Count the shell's self-intersecting faces with pymeshlab (0 for a valid shell).

    Returns
    -------
    dict
        ``mesh_id`` (the shell, current), ``source_mesh_id`` (the solid), ``ball_map_mesh_id`` and
        ``ball_map`` (as for ``generate_splitting_by_equal_volume``); ``sized_by`` (``'capacity'`` or
        ``'thickness'``), ``capacity`` (as built), ``requested_capacity``, ``requested_thickness``
        (absolute, or None), ``balanced``, ``radius`` (of the sphere in the ball), ``min_thickness`` and
        ``thickness`` (wall-thickness statistics: ``min``, ``p5``, ``median``, ``mean``, ``max``,
        ``min_outer_to_inner``), ``cut_tets``; the shell's ``n_vertices``, ``n_faces``, ``n_tets``,
        ``closed``, ``components``, ``euler``; ``self_intersecting_faces`` (None when not checked) and
        ``self_intersecting_faces_outer``, those of them on the solid's own boundary (the inner wall lies
        strictly inside the solid's tets and crosses nothing; a solid whose boundary touches itself, as
        fTetWild's sometimes does in thin parts, passes that on).

    Raises
    ------
    FilterPreconditionError
        The current mesh is neither a solid nor a ball map whose source solid is in the MeshSet.
    FilterParameterError
        ``capacity`` outside (0, 1); a ``thickness`` that no cavity allows (the message gives the
        largest possible).
    MeshValidationError
        The solid is not one solid with one genus-0 boundary, or the map inverts tets.
    NativeFilterError
        pymeshlab's self-intersection check failed.
    """
    from meshparam.apps.hollow import hollow_shell

    found = _mapped_solid(ctx)
    solid_label = ctx.ms.mesh(found["solid_id"]).label() or f"mesh {found['solid_id']}"
    size, given = {"capacity": capacity}, {}
    if thickness.value() > 0:
        if isinstance(thickness, pymeshlab.PercentageValue):
            # pymeshlab's reading of a percentage: of the bounding-box diagonal of the solid's own layer
            wall = thickness.value() / 100.0 * ctx.ms.mesh(found["solid_id"]).bounding_box().diagonal()
        else:
            wall = thickness.value()
        size, given = {"thickness": wall}, {"thickness": format_value(thickness)}
    with _named_parameter_errors(ctx.filter_name, given):
        h = hollow_shell(found["V"], found["T"], found["U"], balance=balance, name=solid_label, **size)
    mid = ctx.add_layer(*h.shell, label=f"{solid_label} shell")
    crossing = crossing_outer = None
    if check_self_intersections:
        try:
            ctx.ms.apply_filter("compute_selection_by_self_intersections_per_face")
            crossing = int(ctx.ms.current_mesh().selected_face_number())
            selected = ctx.ms.current_mesh().face_selection_array()
            ctx.ms.apply_filter("set_selection_none")
            # the shell's faces: the solid's own boundary first, then the inner wall
            n_outer = len(h.shell[1]) - len(h.cavity[1])
            crossing_outer = int(selected[:n_outer].sum())
        except pymeshlab.PyMeshLabException as exc:
            raise NativeFilterError(f"{ctx.filter_name}: native compute_selection_by_self_intersections_per_face: "
                                    f"pymeshlab: {str(exc).strip()}") from None
        if crossing:
            log.warning("%s: %d shell faces intersect others (%d of them on the solid's own boundary)", solid_label,
                        crossing, crossing_outer)
    mesh = ctx.ms.mesh(mid)
    return {"mesh_id": mid, **_map_report(found), "sized_by": next(iter(size)), "capacity": h.capacity,
            "requested_capacity": h.requested_capacity, "requested_thickness": h.requested_thickness,
            "balanced": h.balanced, "radius": h.radius, "min_thickness": h.min_thickness, "thickness": dict(h.thickness),
            "cut_tets": int(h.cut_tets), "n_vertices": mesh.vertex_number(), "n_faces": mesh.face_number(),
            "n_tets": int(len(h.shell_solid[1])), **_topology(ctx, mid), "self_intersecting_faces": crossing,
            "self_intersecting_faces_outer": crossing_outer}

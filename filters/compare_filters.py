"""Filters that use a bijective map to relate shapes: one surface onto another through their sphere maps,
and a solid's coordinates (or its stretch) on a regular grid of the ball through its ball map.
"""
from __future__ import annotations

from typing import Annotated, Literal

from meshparam.solid.resample import MAX_GRID

from .errors import FilterParameterError
from .preconditions import BALL_PARAMETRIZATION, SPHERE_PARAMETRIZATION, sphere_map_layer_problem
from .spec import Range, register
from .store import layer_ids
from .volume_filters import ball_map_arrays

__all__ = ["compute_volume_grid_by_ball_parametrization", "generate_correspondence_by_spherical_parametrization"]


def _sphere_maps(ctx) -> list[int]:
    """Ids of the layers that are valid sphere maps (or ball-map boundaries), in id order."""
    return [i for i in layer_ids(ctx.ms) if sphere_map_layer_problem(ctx, i) is None]


def _target_map(ctx, target_mesh: int) -> int:
    """The layer id of B's sphere map: ``target_mesh``, or for -1 the one other sphere map in the MeshSet."""
    name = "generate_correspondence_by_spherical_parametrization"
    here = ctx.ms.current_mesh_id()
    if target_mesh == -1:
        others = [i for i in _sphere_maps(ctx) if i != here]
        if len(others) != 1:
            found = ", ".join(map(str, others)) or "none"
            raise FilterParameterError(name, "target_mesh", f"-1 (the other sphere map) needs exactly one other "
                                       f"sphere-map layer in the MeshSet, found {found}: name one")
        return others[0]
    if target_mesh == here:
        raise FilterParameterError(name, "target_mesh", f"{target_mesh} is the current mesh; name B's sphere map")
    problem = sphere_map_layer_problem(ctx, target_mesh)
    if problem is not None:
        raise FilterParameterError(name, "target_mesh", f"layer {target_mesh} {problem}")
    return target_mesh


@register(preconditions=(SPHERE_PARAMETRIZATION,))
def generate_correspondence_by_spherical_parametrization(
        ctx, *, target_mesh: Annotated[int, Range(-1, 1_000_000)] = -1) -> dict:
    """The current map's source A drawn on another surface B: each vertex where the two sphere maps put it.

    Each vertex of A goes to the point of B that B's sphere map takes to the same place on the sphere
    (:func:`meshparam.surface.correspond.correspond`). The maps are aligned by the rotation that best matches the two surfaces' shapes over the sphere;
    landmark pairs (a Möbius alignment) are for ``meshparam correspond --landmarks`` and the Python
    function. Adds a new current layer with A's faces and, for each of A's vertices, its point on B: A
    drawn on B's shape, a bijection where both maps are.

    Parameters
    ----------
    target_mesh : int, default -1
        Layer id of B's sphere map (a layer made by a ``generate_spherical_*`` filter); -1 takes the one
        other sphere map in the MeshSet.

    Returns
    -------
    dict
        ``mesh_id`` (the new layer), ``source_mesh_id`` (A), ``target_mesh_id`` (B's sphere map),
        ``target_source_mesh_id`` (B), ``face`` and ``bary`` (where on B each vertex of A lands:
        B's face and barycentric coordinates), ``rotation`` (3 x 3, A's map to B's), ``rms`` (the
        normalised shapes' RMS distance after the rotation).

    Raises
    ------
    FilterPreconditionError
        The current mesh is not a sphere map made by this filter layer, or its source changed.
    FilterParameterError
        ``target_mesh`` is not a valid sphere map, or -1 finds none or several.
    """
    from meshparam.surface.correspond import correspond

    rec = ctx.record()
    UA, FA = ctx.arrays()
    VA, _ = ctx.arrays(rec.source_id)
    target = _target_map(ctx, target_mesh)
    rec_b = ctx.record(target)
    UB, FB = ctx.arrays(target)
    VB, _ = ctx.arrays(rec_b.source_id)
    out = correspond(VA, FA, UA, VB, FB, UB)
    label_a = ctx.ms.mesh(rec.source_id).label() or f"mesh {rec.source_id}"
    label_b = ctx.ms.mesh(rec_b.source_id).label() or f"mesh {rec_b.source_id}"
    mid = ctx.add_layer(out["points"], FA, f"{label_a} on {label_b}")
    return {"mesh_id": mid, "source_mesh_id": rec.source_id, "target_mesh_id": target,
            "target_source_mesh_id": rec_b.source_id, "face": out["face"], "bary": out["bary"],
            "rotation": out["rotation"], "rms": out["rms"]}


@register(preconditions=(BALL_PARAMETRIZATION,))
def compute_volume_grid_by_ball_parametrization(
        ctx, *, grid: Annotated[int, Range(2, MAX_GRID)] = 64,
        field: Literal["position", "stretch_factor"] = "position") -> dict:
    """The source solid of the current ball map sampled on a regular grid of the unit ball (inverse map).

    Each cell centre inside the ball is located in the image tets and carried back to the solid
    (:func:`meshparam.solid.resample.field_on_grid`): ``position`` gives the solid's coordinates there (a
    volumetric geometry image of the solid, 3 channels), ``stretch_factor`` the stretch factor (4.16) of the
    tet holding it. The grid is read back at the map's vertices (trilinear) to measure the round trip.

    Parameters
    ----------
    grid : int, default 64
        Cells along each axis of the cube ``[-1, 1]^3`` (their centres are sampled).
    field : {'position', 'stretch_factor'}, default 'position'
        What each cell holds.

    Returns
    -------
    dict
        ``grid`` (grid, grid, grid, 3) or (grid, grid, grid) float array, NaN outside the ball and where
        no image tet holds the centre; ``inside`` (the share of the cells in the ball that an image tet
        holds); ``round_trip_error`` (position: the RMS distance between the solid's vertices and the grid
        read back at their ball positions, over the solid's bounding-box diagonal; stretch_factor: the
        RMS of the log ratio of the tets' stretch factors read back at their centroids to their own);
        ``source_mesh_id``.

    Raises
    ------
    FilterPreconditionError
        The current mesh is not a ball map made by ``generate_ball_volume_preserving_parametrization``,
        or its source solid was removed or changed.
    """
    from meshparam.solid.resample import solid_on_ball_grid

    rec, V, T, U = ball_map_arrays(ctx)
    values, share, error = solid_on_ball_grid(V, T, U, grid, field=field)
    return {"grid": values, "inside": share, "round_trip_error": error, "source_mesh_id": rec.source_id}

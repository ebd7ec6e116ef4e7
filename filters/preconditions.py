"""The preconditions filters declare, checked before a filter runs (STYLE.md rule 2: validate once, at
the boundary). Each raises :class:`~meshparam.filters.errors.FilterPreconditionError` naming the
filter, the precondition and what the mesh is instead."""
from __future__ import annotations

import numpy as np

from meshparam.errors import MeshValidationError

from .errors import FilterPreconditionError
from .spec import Precondition
from .store import is_stale, tet_mesh

__all__ = ["CLOSED_GENUS0_SURFACE", "HAS_FACES", "SPHERE_PARAMETRIZATION", "TET_MESH_ATTACHED",
           "BALL_PARAMETRIZATION", "sphere_map_layer_problem"]


def _fail(ctx, text, defect, detail, *, defects=None, reason=None):
    raise FilterPreconditionError(ctx.filter_name, text, ctx.label if ctx.ms.mesh_number() else "MeshSet",
                                  defect, detail, defects=defects, reason=reason)


def _has_faces(ctx, text):
    if ctx.ms.mesh_number() == 0:
        _fail(ctx, text, "empty", "the MeshSet holds no mesh", reason="the MeshSet holds no mesh")
    mesh = ctx.ms.current_mesh()
    if mesh.face_number() == 0:
        _fail(ctx, text, "empty", f"{mesh.vertex_number()} vertices and no faces")


def _closed_genus0(ctx, text):
    from meshparam.surface.validation import validate_surface

    _has_faces(ctx, text)
    V, F = ctx.arrays()
    try:
        validate_surface(V, F, name=ctx.label)
    except MeshValidationError as err:
        _fail(ctx, text, err.defect, err.detail, defects=err.defects)


def _tet_attached(ctx, text):
    _has_faces(ctx, text)
    rec = ctx.record()
    if rec is None or rec.T is None:
        _fail(ctx, text, "no_tet_mesh", "no tet mesh is attached to the current mesh (run "
              "generate_tetrahedral_mesh first, or load a tet mesh file)")
    if is_stale(ctx.ms, ctx.mesh_id, rec):
        _fail(ctx, text, "stale_tet_mesh", "the current mesh was changed since its tet mesh was attached, so it "
              "is no longer the tets' boundary (tetrahedralize the changed surface again)")
    if rec.kind != "solid":
        _fail(ctx, text, "not_a_solid", f"the tets attached to the current mesh are a {rec.kind.replace('_', ' ')}, "
              "not a solid (select the solid's layer with ms.set_current_mesh)")


def _map_problem(ctx, mesh_id: int, kinds: tuple, what: str):
    """``(defect, detail)`` where layer ``mesh_id`` is not a valid map of ``kinds`` with its source, else None."""
    if not ctx.ms.mesh_id_exists(mesh_id):
        return "no_such_layer", f"there is no layer {mesh_id} in the MeshSet"
    rec = ctx.record(mesh_id)
    if rec is None or rec.kind not in kinds or rec.source_id is None:
        return "not_a_parametrization", f"is not a {what} made by this filter layer"
    if is_stale(ctx.ms, mesh_id, rec):
        return "stale_parametrization", f"was changed since the {what} was computed"
    if not ctx.ms.mesh_id_exists(rec.source_id):
        return "missing_source", f"has lost its source mesh (id {rec.source_id}): removed from the MeshSet"
    _, F = ctx.arrays(mesh_id)
    Vs, Fs = ctx.arrays(rec.source_id)
    if len(Vs) != len(rec.layer_V) or not np.array_equal(Fs, F):
        return "changed_source", f"has a source mesh (id {rec.source_id}) that no longer has the map's rows"
    return None


def sphere_map_layer_problem(ctx, mesh_id: int) -> str | None:
    """Why layer ``mesh_id`` is not a valid sphere map (or ball-map boundary) with its source, or None."""
    problem = _map_problem(ctx, mesh_id, ("sphere_map", "ball_map"), "sphere parametrization")
    return None if problem is None else problem[1]


def _source_of(ctx, text, kinds: tuple, what: str):
    _has_faces(ctx, text)
    problem = _map_problem(ctx, ctx.mesh_id, kinds, what)
    if problem is not None:
        _fail(ctx, text, problem[0], f"the current mesh {problem[1]}")
    return ctx.record()


def _sphere_parametrization(ctx, text):
    _source_of(ctx, text, ("sphere_map", "ball_map"), "sphere parametrization")


def _ball_parametrization(ctx, text):
    rec = _source_of(ctx, text, ("ball_map",), "ball parametrization")
    if rec.T is None or tet_mesh(ctx.ms, rec.source_id) is None:
        _fail(ctx, text, "missing_source", f"its source solid (id {rec.source_id}) has no tet mesh attached any more")


HAS_FACES = Precondition("current mesh has faces", _has_faces)
CLOSED_GENUS0_SURFACE = Precondition("current mesh is a closed genus-0 surface", _closed_genus0)
TET_MESH_ATTACHED = Precondition("a tet mesh is attached to the current mesh", _tet_attached)
SPHERE_PARAMETRIZATION = Precondition("current mesh is a sphere parametrization (or a ball map's boundary) whose "
                                      "source mesh is in the MeshSet",
                                      _sphere_parametrization)
BALL_PARAMETRIZATION = Precondition("current mesh is a ball parametrization whose source solid is in the MeshSet",
                                    _ball_parametrization)

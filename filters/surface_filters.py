"""Surface filters: repair for parametrization, the sphere maps, per-face distortion."""
from __future__ import annotations

from typing import Annotated, Literal

from meshparam.params import option_range

from .errors import UnrepairableMeshError
from .preconditions import CLOSED_GENUS0_SURFACE, HAS_FACES, SPHERE_PARAMETRIZATION
from .spec import Range, register
from .store import new_record

__all__ = ["NATIVE_REPAIR_FILTERS", "compute_scalar_by_parametrization_distortion_per_face",
           "generate_spherical_area_preserving_parametrization", "generate_spherical_conformal_parametrization",
           "meshing_repair_for_parametrization"]

Solver = Literal["auto", "cholmod", "scipy"]
Backend = Literal["auto", "numpy", "opencl"]


# the ranges of the parameters the maps share are the API's (meshparam.params)
def _cem_range(name):
    return option_range("spherical_conformal_map", name)


def _sem_range(name):
    return option_range("spherical_area_preserving_map", name)


#: The native pymeshlab filters :func:`meshing_repair_for_parametrization` runs, in order, per pass.
NATIVE_REPAIR_FILTERS = (
    "meshing_remove_duplicate_faces",
    "meshing_remove_duplicate_vertices",
    "meshing_remove_null_faces",
    "meshing_remove_unreferenced_vertices",
    "meshing_repair_non_manifold_edges",
    "meshing_repair_non_manifold_vertices",
    "compute_selection_by_small_disconnected_components_per_face",
    "meshing_remove_selected_vertices_and_faces",
    "set_selection_none",
    "meshing_re_orient_faces_coherently",
    "meshing_close_holes",
    "meshing_remove_unreferenced_vertices",
)

_EDGE_METHOD = {"remove_faces": "Remove Faces", "split_vertices": "Split Vertices"}


# --------------------------------------------------------------------------------------------------
@register(preconditions=(HAS_FACES,))
def meshing_repair_for_parametrization(ctx, *, max_hole_size: Annotated[int, Range(3, 1_000_000)] = 100,
                                       keep_largest_component: bool = True,
                                       non_manifold_edge_method: Literal["remove_faces", "split_vertices"]
                                       = "remove_faces",
                                       prevent_self_intersection: bool = False,
                                       max_passes: Annotated[int, Range(1, 10)] = 3) -> dict:
    """Repair the current mesh into a valid sphere-map input with pymeshlab's native filters, then validate.

    Removes duplicate faces and vertices, null faces and unreferenced vertices, repairs non-manifold
    edges and vertices, keeps the largest connected component, makes the orientation coherent and
    closes holes, in place (as native ``meshing_*`` filters do), repeated until the mesh is valid or a
    pass changes nothing. Then :func:`meshparam.surface.validation.check_surface` decides.

    Parameters
    ----------
    max_hole_size : int, default 100
        Holes with fewer boundary edges than this are closed (``meshing_close_holes``'s
        ``maxholesize``; pymeshlab's own default is 30, too small for scanned models such as the
        bunny's 80-edge base).
    keep_largest_component : bool, default True
        Delete every connected component with fewer faces than the largest one.
    non_manifold_edge_method : {'remove_faces', 'split_vertices'}, default 'remove_faces'
        How ``meshing_repair_non_manifold_edges`` fixes an edge shared by more than two faces.
    prevent_self_intersection : bool, default False
        Do not close a hole with faces that would intersect the mesh (``meshing_close_holes``'s
        ``selfintersection``, True in pymeshlab); such holes stay open and the mesh is then rejected. Off
        by default: a sphere map needs the topology closed, and on the scanned bunny one 3-edge hole
        can only be closed that way.
    max_passes : int, default 3
        Most repair passes (a pass can expose defects for the next one, e.g. a closed hole creating
        a non-manifold vertex).

    Returns
    -------
    dict
        ``passes``, ``native_filters`` (the calls made, with parameters), ``defects_before`` and
        ``defects_after`` (lists of ``[defect, detail]``), ``topology_before`` and ``topology_after``
        (pymeshlab's ``get_topological_measures``), ``vertices`` and ``faces`` before and after.

    Raises
    ------
    UnrepairableMeshError
        The mesh is still invalid after repair; the message says why repair cannot fix it: e.g.
        ``"genus 4 is topology, not a defect: cannot become genus 0 by repair"``, or a hole of at least
        ``max_hole_size`` edges left open.

    Notes
    -----
    Every geometric change is a native pymeshlab filter (listed in :data:`NATIVE_REPAIR_FILTERS`); a
    clean input keeps its vertex and face rows. The largest component is kept with
    ``compute_selection_by_small_disconnected_components_per_face(nbfaceratio=1)``: every component
    smaller than the largest is selected, then deleted.

    Examples
    --------
    >>> apply(ms, "meshing_repair_for_parametrization", max_hole_size=200)  # doctest: +SKIP
    """
    from meshparam.surface.validation import check_surface

    ms = ctx.ms
    calls = []

    def native(name, **params):
        getattr(ms, name)(**params)
        calls.append({"filter": name, "params": params})

    V, F = ctx.arrays()
    before = {"vertices": len(V), "faces": len(F), "defects": check_surface(V, F, name=ctx.label),
              "topology": ms.get_topological_measures()}
    defects = before["defects"]
    passes = 0
    state = (len(V), len(F), tuple(d for d, _ in defects))
    while passes < max_passes and defects:
        passes += 1
        native("meshing_remove_duplicate_faces")
        native("meshing_remove_duplicate_vertices")
        native("meshing_remove_null_faces")
        native("meshing_remove_unreferenced_vertices")
        native("meshing_repair_non_manifold_edges", method=_EDGE_METHOD[non_manifold_edge_method])
        native("meshing_repair_non_manifold_vertices", vertdispratio=0.0)
        if keep_largest_component:
            native("compute_selection_by_small_disconnected_components_per_face", nbfaceratio=1.0,
                   nonclosedonly=False)
            native("meshing_remove_selected_vertices_and_faces")
            native("set_selection_none")
        native("meshing_re_orient_faces_coherently")
        native("meshing_close_holes", maxholesize=max_hole_size, selected=False, newfaceselected=False,
               selfintersection=prevent_self_intersection)
        native("meshing_remove_unreferenced_vertices")
        V, F = ctx.arrays()
        defects = check_surface(V, F, name=ctx.label)
        new_state = (len(V), len(F), tuple(d for d, _ in defects))
        if new_state == state:
            break
        state = new_state
    topology = ms.get_topological_measures()
    report = {"passes": passes, "native_filters": calls,
              "vertices_before": before["vertices"], "faces_before": before["faces"],
              "vertices": len(V), "faces": len(F),
              "defects_before": [list(d) for d in before["defects"]], "defects_after": [list(d) for d in defects],
              "topology_before": before["topology"], "topology_after": topology}
    if defects:
        raise UnrepairableMeshError(ctx.label, defects[0][0], defects[0][1], defects=defects,
                                    why=_why_unrepairable(defects, topology, max_hole_size=max_hole_size,
                                                          keep_largest_component=keep_largest_component,
                                                          prevent_self_intersection=prevent_self_intersection))
    return report


def _why_unrepairable(defects, topology, *, max_hole_size, keep_largest_component, prevent_self_intersection) -> str:
    primary = defects[0][0]
    if primary == "genus":
        genus = topology.get("genus")
        return (f"genus {genus} is topology, not a defect: cannot become genus 0 by repair "
                f"(meshing_repair_for_parametrization; cut the handles or use a genus-0 model)")
    if primary == "open_boundary":
        if prevent_self_intersection and topology.get("boundary_edges", max_hole_size) < max_hole_size:
            return ("the holes left are smaller than max_hole_size but could only be closed with faces that "
                    "intersect the mesh: set prevent_self_intersection=False (meshing_repair_for_parametrization)")
        return (f"holes of {max_hole_size} or more boundary edges are left open: raise max_hole_size "
                f"(meshing_repair_for_parametrization)")
    if primary == "components" and not keep_largest_component:
        return "keep_largest_component=False keeps every component; a sphere map needs exactly one"
    return (f"pymeshlab's native repair filters did not remove the {primary.replace('_', ' ')} defect "
            f"(meshing_repair_for_parametrization)")


# --------------------------------------------------------------------------------------------------
def _add_sphere_layer(ctx, result, what: str) -> dict:
    import numpy as np

    from meshparam.fields import sphere_fields

    V, F = ctx.arrays()
    source = ctx.mesh_id
    # the map layer's quality: log2 area ratio per vertex star and per face (meshparam.fields), as the
    # PLY outputs carry it; the source layer gets the sphere position as a custom point attribute
    vertex, face = sphere_fields(V, F, result.U)
    src_mesh = ctx.ms.current_mesh()
    rec = new_record("sphere_map", source_id=source, info={"method": result.method})
    mid = ctx.add_layer(result.U, F, f"{ctx.label} ({what})", rec, vertex_quality=vertex["quality"],
                        face_quality=face["quality"])
    # pymeshlab cannot replace an attribute: a second map of the same source names its layer
    name = "sphere_position"
    try:
        src_mesh.vertex_custom_point_attribute_matrix(name)
        name = f"sphere_position_{mid}"
    except Exception:  # noqa: BLE001 - pymeshlab's "no such attribute"
        pass
    src_mesh.add_vertex_custom_point_attribute(np.ascontiguousarray(result.U, dtype=np.float64), name)
    return {"mesh_id": mid, "source_mesh_id": source, "source_attribute": name, **result.report()}


@register(preconditions=(CLOSED_GENUS0_SURFACE,))
def generate_spherical_conformal_parametrization(ctx, *, max_iterations: Annotated[int, _cem_range("max_iterations")] = 50,
                                                 tolerance: Annotated[float, _cem_range("tolerance")] = 1e-3,
                                                 radius: Annotated[float, _cem_range("radius")] = 1.5,
                                                 mobius: Literal["angle", "area", "none"] = "angle",
                                                 laplacian: Literal["intrinsic_delaunay", "cotangent"] = "intrinsic_delaunay",
                                                 repair: bool = True, polish: bool = True, solver: Solver = "auto",
                                                 backend: Backend = "auto") -> dict:
    """Map the current closed genus-0 surface onto the unit sphere, conformally (CEM, Alg. 4.1, 4.2).

    Adds the map as a new current layer: the source's vertex and face rows, every vertex at radius 1,
    the source's orientation kept. Calls :func:`meshparam.spherical_conformal_map`.

    Parameters
    ----------
    max_iterations : int, default 50
        At most this many iterations of (4.4) after the initial map (the paper uses 5); the usual
        stop is ``tolerance``.
    tolerance : float, default 0.001
        Stop once two iterations in a row lower the least conformal energy (4.1 less the image
        area) by less than this fraction; the map of least conformal energy is kept.
    radius : float, default 1.5
        ``r`` of Alg. 4.2: after the inversion, vertices with ``|h| < r`` are solved again.
    mobius : {'angle', 'area', 'none'}, default 'angle'
        Moebius normalisation at the end: the area-weighted barycentre moved to the centre
        (``'area'``), then the search for the least mean angle distortion (``'angle'``), or none.
    laplacian : {'intrinsic_delaunay', 'cotangent'}, default 'intrinsic_delaunay'
        The cotangent Laplacian of the mesh's intrinsic Delaunay triangulation (no negative edge
        weight: fewer folds and lower angle distortion on meshes with obtuse triangles), or the
        cotangent Laplacian (4.2) of the mesh's own edges, as in the paper.
    repair : bool, default True
        Unfold any folded face (App. B.2).
    polish : bool, default True
        Last, bring the corner angles towards the mesh's own by a fold-free descent (lower angle
        distortion than the harmonic map of (4.4)).
    solver : {'auto', 'cholmod', 'scipy'}, default 'auto'
        Sparse solver.
    backend : {'auto', 'numpy', 'opencl'}, default 'auto'
        Backend of the per-element work.

    Returns
    -------
    dict
        ``mesh_id`` (the new layer), ``source_mesh_id`` and the map's report (:meth:`MapResult.report`:
        ``iterations``, ``energy_history``, ``timings_s``, ``metrics`` with ``folded_faces``, ...).

    Raises
    ------
    FilterPreconditionError
        The current mesh is not a closed genus-0 surface (the defect and its measured value named).
    NumericalError
        A solve was singular or non-finite.
    """
    from meshparam import spherical_conformal_map_result

    V, F = ctx.arrays()
    res = spherical_conformal_map_result(V, F, max_iterations=max_iterations, tolerance=tolerance, radius=radius,
                                  mobius=mobius, laplacian=laplacian,
                                  repair=repair, polish=polish, solver=solver, backend=backend, validate=False,
                                  name=ctx.label)
    return _add_sphere_layer(ctx, res, "spherical conformal")


@register(preconditions=(CLOSED_GENUS0_SURFACE,))
def generate_spherical_area_preserving_parametrization(
        ctx, *, method: Literal["refined", "paper"] = "refined",
        cem_iterations: Annotated[int, _sem_range("cem_iterations")] = 2,
        sem_iterations_max: Annotated[int, _sem_range("sem_iterations_max")] = 3,
        max_iterations: Annotated[int, _sem_range("max_iterations")] = 10,
        area_tolerance: Annotated[float, _sem_range("area_tolerance")] = 0.008,
        tolerance: Annotated[float, _sem_range("tolerance")] = 1e-6,
        radius: Annotated[float, _sem_range("radius")] = 1.2,
        regularization: Annotated[float, _sem_range("regularization")] = 1e-2,
        repair: bool = True, solver: Solver = "auto", backend: Backend = "auto") -> dict:
    """Map the current closed genus-0 surface onto the unit sphere, preserving area (SEM, Alg. 4.3).

    Adds the map as a new current layer (the source's rows, on the unit sphere). Calls
    :func:`meshparam.spherical_area_preserving_map`.

    Parameters
    ----------
    method : {'refined', 'paper'}, default 'refined'
        ``'paper'``: Alg. 4.3 as published; ``'refined'``: fold-free warm-up iterations, then a
        Gauss-Newton refinement that never folds a face; where that stalls, the published iteration
        (its folds repaired) and the same refinement, keeping the lower area-ratio SD.
    cem_iterations : int, default 2
        Iterations of the conformal start (``'refined'``).
    sem_iterations_max : int, default 3
        Warm-up iterations of (4.10) (``'refined'``).
    max_iterations : int, default 10
        Gauss-Newton steps (``'refined'``) or SEM iterations (``'paper'``).
    area_tolerance : float, default 0.008
        ``'refined'`` stops once the root-mean-square log area ratio is below this.
    tolerance : float, default 1e-06
        Energy decrease that stops the SEM iteration.
    radius : float, default 1.2
        ``r`` of Alg. 4.3.
    regularization : float, default 0.01
        Smoothing weight of the Gauss-Newton step.
    repair : bool, default True
        Unfold any folded face (App. B.2).
    solver : {'auto', 'cholmod', 'scipy'}, default 'auto'
        Sparse solver.
    backend : {'auto', 'numpy', 'opencl'}, default 'auto'
        Backend of the per-element work.

    Returns
    -------
    dict
        ``mesh_id``, ``source_mesh_id`` and the map's report (``metrics`` with ``area_ratio_sd``,
        ``folded_faces``, ...).

    Raises
    ------
    FilterPreconditionError
        The current mesh is not a closed genus-0 surface.
    NumericalError
        A solve was singular or non-finite, or folds remain (``'refined'``).
    """
    from meshparam import spherical_area_preserving_map_result

    V, F = ctx.arrays()
    res = spherical_area_preserving_map_result(V, F, method=method, cem_iterations=cem_iterations,
                                        sem_iterations_max=sem_iterations_max, max_iterations=max_iterations,
                                        area_tolerance=area_tolerance, tolerance=tolerance, radius=radius,
                                        regularization=regularization, repair=repair, solver=solver,
                                        backend=backend, validate=False, name=ctx.label)
    return _add_sphere_layer(ctx, res, f"spherical area-preserving, {method}")


def _map_and_source(ctx):
    """``(record, V, U, F, label)`` of the current sphere map: its source's vertices, the map, the faces,
    and the source layer's label."""
    rec = ctx.record()
    U, F = ctx.arrays()
    V, _ = ctx.arrays(rec.source_id)
    return rec, V, U, F, ctx.ms.mesh(rec.source_id).label() or f"mesh {rec.source_id}"


@register(preconditions=(SPHERE_PARAMETRIZATION,))
def compute_texcoord_by_spherical_parametrization(
        ctx, *, projection: Literal["equirectangular", "octahedral"] = "equirectangular") -> dict:
    """The source surface of the current sphere map, textured by it: per-wedge texture coordinates.

    Adds a new current layer with the source's vertex and face rows and, for every face corner, the
    texture coordinate of its sphere point (:func:`meshparam.surface.uv.sphere_uv`): ``equirectangular``
    (longitude, latitude) or ``octahedral``. A seam cuts wedges, not vertices; saved as OBJ or PLY
    (:func:`meshparam.filters.save_current_mesh`) the coordinates go with it, so MeshLab or Blender can
    put a spherical image on the surface.

    Parameters
    ----------
    projection : {'equirectangular', 'octahedral'}, default 'equirectangular'
        The sphere-to-square projection.

    Returns
    -------
    dict
        ``mesh_id`` (the new layer), ``source_mesh_id``, ``projection``, ``seam_faces`` (faces across
        a seam or around a pole), ``uv_faces_not_positive``.

    Raises
    ------
    FilterPreconditionError
        The current mesh is not a sphere map made by a ``generate_spherical_*`` filter, or its source
        was removed or changed.
    """
    import numpy as np
    import pymeshlab

    from meshparam.surface.uv import sphere_uv, uv_signed_areas

    rec, V, U, F, label = _map_and_source(ctx)
    UV, seam = sphere_uv(U, F, projection)
    mesh = pymeshlab.Mesh(V, F.astype(np.int32), w_tex_coords_matrix=np.ascontiguousarray(UV.reshape(-1, 2)))
    ctx.ms.add_mesh(mesh, f"{label} (textured, {projection})")
    return {"mesh_id": ctx.ms.current_mesh_id(), "source_mesh_id": rec.source_id, "projection": projection,
            "seam_faces": int(seam.sum()), "uv_faces_not_positive": int((uv_signed_areas(UV) <= 0).sum())}


@register(preconditions=(SPHERE_PARAMETRIZATION,))
def generate_resampling_by_spherical_parametrization(
        ctx, *, level: Annotated[int, Range(0, 8)] = 6) -> dict:
    """The source surface of the current sphere map, sampled at the vertices of a level-``level`` icosphere.

    Adds a new current layer with the icosphere's faces and, for each of its vertices, the point of the
    source surface that the sphere map takes there (:func:`meshparam.surface.resample.resample_surface`): every
    surface resampled at the same level is in one-to-one correspondence, vertex for vertex.

    Parameters
    ----------
    level : int, default 6
        Icosphere level: ``10 * 4**level + 2`` vertices (6: 40,962).

    Returns
    -------
    dict
        ``mesh_id`` (the new layer), ``source_mesh_id``, ``level``, ``samples``, and per sample the source
        ``face`` and ``bary`` (barycentric coordinates), to carry any per-vertex attribute over.

    Raises
    ------
    FilterPreconditionError
        The current mesh is not a sphere map made by a ``generate_spherical_*`` filter, or its source
        was removed or changed.
    """
    import numpy as np
    import pymeshlab

    from meshparam.surface.resample import icosphere, resample_surface

    rec, V, U, F, label = _map_and_source(ctx)
    P, G = icosphere(level)
    X, face, bary = resample_surface(V, F, U, P)
    ctx.ms.add_mesh(pymeshlab.Mesh(X, G.astype(np.int32)), f"{label} (resampled, icosphere {level})")
    return {"mesh_id": ctx.ms.current_mesh_id(), "source_mesh_id": rec.source_id, "level": int(level),
            "samples": int(len(P)), "face": face, "bary": bary}


# --------------------------------------------------------------------------------------------------
#: Face attributes written by :func:`compute_scalar_by_parametrization_distortion_per_face`.
FACE_ATTRIBUTES = ("angle_distortion_deg", "log2_area_ratio")


@register(preconditions=(SPHERE_PARAMETRIZATION,))
def compute_scalar_by_parametrization_distortion_per_face(
        ctx, *, quality: Literal["log2_area_ratio", "angle_distortion_deg", "none"] = "log2_area_ratio") -> dict:
    """Per-face distortion of the current sphere parametrization against its source mesh.

    Adds two face scalar attributes to the current mesh: ``angle_distortion_deg`` (the mean over the
    face's three corners of |angle on the sphere - angle on the source|, in degrees) and
    ``log2_area_ratio`` (log2 of the normalised area ratio ``(|f(t)|/|f(S)|) / (|t|/|S|)``; 0 where
    area is preserved). One of them is also copied into the face quality with pymeshlab's native
    ``compute_scalar_by_function_per_face``, so native colouring and selection filters can use it.

    Parameters
    ----------
    quality : {'log2_area_ratio', 'angle_distortion_deg', 'none'}, default 'log2_area_ratio'
        Attribute copied into the face quality (``'none'``: leave the quality alone).

    Returns
    -------
    dict
        ``attributes`` (the names added), ``quality``, ``source_mesh_id``, ``metrics``
        (:func:`meshparam.surface.metrics.sphere_distortion`), and the two per-face arrays
        ``angle_distortion_deg`` and ``log2_area_ratio``, shape (m,).

    Raises
    ------
    FilterPreconditionError
        The current mesh is not a sphere map made by a ``generate_spherical_*`` filter (or the
        boundary of a ball map), or its source was removed or changed.
    """
    import numpy as np

    from meshparam.surface.metrics import angle_distortion, area_ratios, sphere_distortion

    rec = ctx.record()
    U, F = ctx.arrays()
    V, _ = ctx.arrays(rec.source_id)
    # the per-face reductions of the library's per-corner and per-face measures (DESIGN.md section 4)
    per_face = {"angle_distortion_deg": angle_distortion(V, F, U).mean(axis=1),
                "log2_area_ratio": np.log2(area_ratios(V, F, U))}
    mesh = ctx.ms.current_mesh()
    for name in FACE_ATTRIBUTES:
        mesh.add_face_custom_scalar_attribute(np.ascontiguousarray(per_face[name], dtype=np.float64), name)
    if quality != "none":
        ctx.ms.compute_scalar_by_function_per_face(q=quality)
    return {"attributes": list(FACE_ATTRIBUTES), "quality": quality, "source_mesh_id": rec.source_id,
            "metrics": sphere_distortion(V, F, U), **per_face}

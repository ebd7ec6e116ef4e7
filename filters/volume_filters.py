"""Volume filters: tetrahedralization, the ball map, per-tet distortion.

Tets live in the side store (:mod:`meshparam.filters.store`); each volume filter puts a boundary
surface into the MeshSet as the new current mesh, so a chain of native filters can go on.
"""
from __future__ import annotations

import logging
from typing import Annotated, Literal

import pymeshlab

from meshparam.params import MIN_EDGE_LENGTH_FRACTION, option_range

from .preconditions import BALL_PARAMETRIZATION, CLOSED_GENUS0_SURFACE, TET_MESH_ATTACHED
from .spec import Length, Percentage, Range, register
from .store import new_record

__all__ = ["compute_scalar_by_parametrization_distortion_per_tet", "generate_ball_volume_preserving_parametrization",
           "generate_tetrahedral_mesh"]

log = logging.getLogger(__name__)

Solver = Literal["auto", "cholmod", "scipy"]
Backend = Literal["auto", "numpy", "opencl"]


def _vsem_range(name):  # the ball map's parameter ranges are the API's (meshparam.params)
    return option_range("ball_volume_preserving_map", name)


def _fraction(percentage) -> float:
    """A ``PercentageValue`` as the fraction of the bounding-box diagonal the library takes."""
    return percentage.value() / 100.0


def _solid_figures(info) -> dict:
    return {"n_vertices": int(info.n_vertices), "n_tets": int(info.n_tets),
            "n_boundary_vertices": int(info.n_boundary_vertices), "n_boundary_faces": int(info.n_boundary_faces),
            "n_interior_vertices": int(info.n_interior_vertices), "volume": float(info.volume),
            "min_dihedral_deg": float(info.min_dihedral_deg)}


# --------------------------------------------------------------------------------------------------
@register(preconditions=(CLOSED_GENUS0_SURFACE,))
def generate_tetrahedral_mesh(ctx, *,
                              edge_length: Annotated[Length, Range(100 * MIN_EDGE_LENGTH_FRACTION, 100)]
                              = pymeshlab.PercentageValue(5.0),
                              envelope: Annotated[Percentage, Range(0, 100, min_inclusive=False,
                                                                    max_inclusive=False)]
                              = pymeshlab.PercentageValue(0.1)) -> dict:
    """Fill the current closed genus-0 surface with tetrahedra (fTetWild, ``pip install pytetwild``).

    The tets go to the side store; their boundary surface becomes a new current layer. The boundary
    is fTetWild's remeshed envelope of the surface (within ``envelope`` of it), not the surface
    itself: new vertices, and different from run to run. Calls :func:`meshparam.solid.tetrahedralize.tetrahedralize`.

    Parameters
    ----------
    edge_length : PercentageValue or PureValue, default PercentageValue(5)
        Target tet edge length: percent of the bounding-box diagonal, or an absolute length.
        Smaller is finer and slower (5% takes 20-40 s on a 20K-face model on 2 cores).
    envelope : PercentageValue, default PercentageValue(0.1)
        How far the solid's boundary may lie from the surface, in percent of the bounding-box diagonal.
        Larger is faster and coarser.

    Returns
    -------
    dict
        ``mesh_id`` (the boundary layer), ``source_mesh_id``, the solid's sizes (``n_vertices``,
        ``n_tets``, ``n_boundary_vertices``, ``n_boundary_faces``, ``n_interior_vertices``), ``volume``
        and ``min_dihedral_deg``.

    Raises
    ------
    FilterPreconditionError
        The current mesh is not a closed genus-0 surface.
    BackendUnavailableError
        pytetwild is not installed.
    MeshValidationError
        fTetWild's solid is not one solid with one genus-0 boundary (try a smaller edge length).
    """
    from meshparam.solid.tetrahedralize import tetrahedralize
    from meshparam.solid.validation import validate_tet_mesh

    V, F = ctx.arrays()
    size = ({"edge_length_fraction": _fraction(edge_length)} if isinstance(edge_length, pymeshlab.PercentageValue)
            else {"edge_length": edge_length.value()})
    Vt, Tt = tetrahedralize(V, F, epsilon=_fraction(envelope), name=ctx.label, **size)
    info = validate_tet_mesh(Vt, Tt, name=f"{ctx.label} (tetrahedralized)")
    source = ctx.mesh_id
    mid = ctx.attach_tet_mesh(Vt, Tt, label=f"{ctx.label} (tetrahedralized)",
                              info={"filter": "generate_tetrahedral_mesh", "source_mesh_id": source})
    return {"mesh_id": mid, "source_mesh_id": source, **_solid_figures(info)}


# --------------------------------------------------------------------------------------------------
@register(preconditions=(TET_MESH_ATTACHED,))
def generate_ball_volume_preserving_parametrization(
        ctx, *, method: Literal["refined", "fast", "newton", "paper"] = "refined",
        max_iterations: Annotated[int, _vsem_range("max_iterations")] = 0,
        gn_iterations: Annotated[int, _vsem_range("gn_iterations")] = 30,
        lbfgs_iterations: Annotated[int, _vsem_range("lbfgs_iterations")] = 0,
        tolerance: Annotated[float, _vsem_range("tolerance")] = 1e-6,
        boundary_method: Literal["refined", "paper"] = "refined",
        solver: Solver = "auto", backend: Backend = "auto") -> dict:
    """Map the solid attached to the current mesh onto the unit ball, preserving volume (VSEM, Alg. 4.4).

    The ball map (the solid's tet rows, mapped) goes to the side store; its boundary on the unit
    sphere becomes a new current layer, with the rows of the solid's boundary layer, its vertex quality
    the log2 local volume ratio (6.2) of each vertex's tets and its face quality the log2 stretch factor
    (4.16) of each face's tet (:func:`meshparam.fields.ball_boundary_quality`). Calls
    :func:`meshparam.maps.ball.ball_volume_preserving_map`.

    Parameters
    ----------
    method : {'refined', 'fast', 'newton', 'paper'}, default 'refined'
        ``'paper'``: Alg. 4.4 as published (10 iterations); ``'refined'``: the harmonic map untangled,
        then a Laplacian-preconditioned L-BFGS on the log volume ratios of the tets, then of the vertex
        stars that (6.1) measures, with the boundary gliding on the sphere (no inverted tet, no folded
        boundary face); ``'fast'``: the same with fewer iterations; ``'newton'``: line-searched
        iterations, then a Gauss-Newton refinement (several times slower).
    max_iterations : int, default 0
        Cap on the iterations of (4.20); 0 means the method's own (10 for ``'paper'``, 3 for ``'newton'``,
        none for ``'refined'`` and ``'fast'`` unless the harmonic map inverts tets).
    gn_iterations : int, default 30
        Cap on the Gauss-Newton steps of ``'newton'``.
    lbfgs_iterations : int, default 0
        Cap on the L-BFGS iterations of ``'refined'`` and ``'fast'``; 0 means the method's own (by size).
    tolerance : float, default 1e-06
        ``epsilon`` of Alg. 4.4 on the decrease of the scaled stretch energy.
    boundary_method : {'refined', 'paper'}, default 'refined'
        Method of the boundary's area-preserving sphere map.
    solver : {'auto', 'cholmod', 'scipy'}, default 'auto'
        Sparse solver.
    backend : {'auto', 'numpy', 'opencl'}, default 'auto'
        Backend of the per-element work.

    Returns
    -------
    dict
        ``mesh_id`` (the boundary on the sphere), ``source_mesh_id`` (the solid's layer) and the map's
        report (``metrics``: ``total_volume_distortion``, ``inverted_tets``, ``boundary_folded_faces``, ...).

    Raises
    ------
    FilterPreconditionError
        No (valid, current) tet mesh is attached to the current mesh.
    MeshValidationError
        The tet mesh is not one solid with one genus-0 boundary.
    NumericalError
        A solve was singular or non-finite.
    """
    from meshparam.fields import ball_boundary_quality
    from meshparam.maps.ball import ball_volume_preserving_map_result

    rec = ctx.record()
    res = ball_volume_preserving_map_result(rec.V, rec.T, method=method,
                                     max_iterations=None if max_iterations == 0 else max_iterations,
                                     tolerance=tolerance, boundary_method=boundary_method, gn_iterations=gn_iterations,
                                     lbfgs_iterations=None if lbfgs_iterations == 0 else lbfgs_iterations,
                                     solver=solver, backend=backend, validate=True, name=ctx.label)
    inverted = int(res.metrics.get("inverted_tets", 0))
    if inverted:
        log.warning("%s: %d of %d tets are inverted in the ball map", ctx.label, inverted, len(rec.T))
    _, F = ctx.arrays()
    source = ctx.mesh_id
    ball = new_record("ball_map", V=res.U, T=rec.T, boundary_vertices=rec.boundary_vertices, source_id=source,
                      info={"method": res.method})
    # the boundary layer's quality: log2 of the local volume ratio (6.2) per vertex and of the stretch
    # factor (4.16) of each face's tet, as the .vtu outputs carry them per point and per tet
    vertex_q, face_q = ball_boundary_quality(rec.V, rec.T, res.U, rec.boundary_vertices, F)
    mid = ctx.add_layer(res.U[rec.boundary_vertices], F, f"{ctx.label} (ball, {method})", ball,
                        vertex_quality=vertex_q, face_quality=face_q)
    return {"mesh_id": mid, "source_mesh_id": source, **res.report()}


def ball_map_arrays(ctx):
    """``(record, V, T, U)`` of the current ball map: its source solid's vertices, the tets, the map."""
    rec = ctx.record()
    return rec, ctx.record(rec.source_id).V, rec.T, rec.V


# --------------------------------------------------------------------------------------------------
@register(preconditions=(BALL_PARAMETRIZATION,))
def compute_scalar_by_parametrization_distortion_per_tet(
        ctx, *, inverted_rtol: Annotated[float, Range(0, 1)] = 1e-12) -> dict:
    """Per-tet distortion of the ball map attached to the current mesh against its source solid.

    Tets do not fit in a ``pymeshlab.Mesh``, so the per-tet values are returned as arrays (rows of the
    solid's tets) rather than stored on the mesh.

    Parameters
    ----------
    inverted_rtol : float, default 1e-12
        A tet counts as inverted when its image's signed volume, relative to its source's orientation,
        is at most this fraction of the mean image volume (App. B.3).

    Returns
    -------
    dict
        ``stretch_factor`` (k,): ``sigma = (|tau|/|M|) / (|f(tau)|/|f(M)|)`` (4.16; 1 where volume is
        preserved, ``inf`` for a flat image); ``inverted`` (k,) bool; ``source_volume`` and
        ``image_volume`` (k,), signed; ``source_mesh_id``; ``metrics``
        (:func:`meshparam.solid.bijectivity.tet_volume_metrics`).

    Raises
    ------
    FilterPreconditionError
        The current mesh is not a ball map made by ``generate_ball_volume_preserving_parametrization``,
        or its source solid was removed or changed.
    """
    from meshparam.backends import get_backend
    from meshparam.solid.bijectivity import inverted_tet_mask, tet_volume_metrics
    from meshparam.solid.laplacian import tet_volumes

    rec, V, T, U = ball_map_arrays(ctx)
    return {"source_mesh_id": rec.source_id,
            "stretch_factor": get_backend("numpy").tet_stretch_factors(V, T, U),
            "inverted": inverted_tet_mask(U, T, V=V, rtol=inverted_rtol),
            "source_volume": tet_volumes(V, T), "image_volume": tet_volumes(U, T),
            "metrics": tet_volume_metrics(V, T, U, rtol=inverted_rtol)}

"""CEM: spherical conformal map of a genus-0 closed triangle mesh (Alg. 4.1 and 4.2)."""
from __future__ import annotations

import logging
import time

import numpy as np

from ..bijectivity import folded_faces, repair_sphere_folds
from ..errors import NumericalError
from ..geometry import element_columns, face_areas
from ..laplacian import LaplacianPattern, cotangent_corner_weights, intrinsic_delaunay
from ..params import check_options
from ..solvers import DirichletSolver, SolverName
from .common import check_finite, check_sphere_image, orient_like_source, pick_backend, prepare_surface
from .mobius import mobius_balance, mobius_minimize_angles
from .result import MapResult
from .stereographic import inverse_stereographic, inversion, outer_set

log = logging.getLogger(__name__)


#: A sphere map whose chordal image area is below this fraction of 4 pi has collapsed. (The
#: initial map of Alg. 4.1 may legitimately cover little: a few large chordal triangles.)
COLLAPSE_FRACTION = 1e-3
#: A CEM step that shrinks the chordal image area below this fraction of the previous one is a
#: collapse (seen on a sphere-like input with faces of area 1e-13), and is undone.
STEP_COLLAPSE_FRACTION = 0.25
#: The options of ``--best-angles`` (CLI) and ``--methods conformal-best`` (benchmark): the intrinsic
#: Delaunay Laplacian and the Möbius normalisation of least angle distortion.
BEST_ANGLES = {"laplacian": "intrinsic_delaunay", "mobius": "angle"}


def image_area(U: np.ndarray, F: np.ndarray) -> float:
    """Total area of the chordal image triangles."""
    return float(face_areas(U, F).sum())


def most_regular_face(V: np.ndarray, F: np.ndarray) -> int:
    """Index of the face whose edge lengths deviate least from their mean (Alg. 4.1, step 2)."""
    p = element_columns(V, np.ascontiguousarray(F.T))
    e = [np.sqrt(sum((p[(k + 1) % 3][i] - p[k][i]) ** 2 for i in range(3))) for k in range(3)]
    mean = (e[0] + e[1] + e[2]) / 3.0
    dev = np.sqrt((e[0] - mean) ** 2 + (e[1] - mean) ** 2 + (e[2] - mean) ** 2) / mean
    # near-ties (subdivided meshes have many equal faces) go to the lowest index, so a rigid
    # motion of the input, which perturbs dev by rounding only, picks the same face
    return int(np.argmin(np.round(dev, 9)))


def _delta_boundary(V: np.ndarray, face: np.ndarray) -> np.ndarray:
    """Boundary values ``h_B`` of eq. (4.6) for the face ``[v_a, v_b, v_c]``."""
    va, vb, vc = V[face[0]], V[face[1]], V[face[2]]
    ab = vb - va
    lab = np.linalg.norm(ab)
    alpha = np.dot(vc - va, ab) / lab**2
    height = np.linalg.norm(vc - (va + alpha * ab))
    return np.array([-1.0 / lab + 1j * (1 - alpha) / height,
                     1.0 / lab + 1j * alpha / height,
                     0.0 - 1j / height])


def dirichlet_energy(data_pattern, data: np.ndarray, U: np.ndarray) -> float:
    """``E_D(f) = 1/2 trace(f^T L_D f)`` (eq. 4.1)."""
    L = data_pattern.matrix(data)
    return 0.5 * float(np.einsum("ij,ij->", U, L @ U))


def cem_iterations(Vn, F, pattern, solver, L_data, *, max_iterations, tolerance, radius, history):
    """Run Alg. 4.1 then the iteration (4.4) of Alg. 4.2; return the sphere map."""
    n = Vn.shape[0]
    face = F[most_regular_face(Vn, F)]
    fixed = np.zeros(n, dtype=bool)
    fixed[face] = True
    h = np.zeros(n, dtype=complex)
    h[face] = _delta_boundary(Vn, face)
    X = solver.solve(L_data, fixed, np.column_stack([h.real, h.imag]), what="CEM initial map (4.7)")
    h = X[:, 0] + 1j * X[:, 1]
    g = inverse_stereographic(h)
    area_g = image_area(g, F)
    if area_g < COLLAPSE_FRACTION * 4 * np.pi:
        raise NumericalError(f"CEM initial map (4.7) collapsed: its image covers {area_g:.3g} "
                             f"of the sphere's 4 pi (the mesh is numerically degenerate)")
    Eg = dirichlet_energy(pattern, L_data, g)
    history.append(Eg)
    # The index set B of (4.4) alternates between two regions (the inversion swaps the
    # hemispheres) and settles after the first two iterations; L_D does not change. So the
    # sets of iterations 1 and 2 are kept for all later odd and even iterations, and their
    # two factorizations serve every later step, which is then a pair of triangular solves.
    frozen = []
    for k in range(max_iterations):
        hi = inversion(h)
        if k < 2:
            frozen.append(outer_set(hi, radius))
        fixed = frozen[k % 2]
        X = solver.solve(L_data, fixed, np.column_stack([hi.real, hi.imag]), reuse=("cem", k % 2),
                         what="CEM iteration (4.4)")
        hn = X[:, 0] + 1j * X[:, 1]
        f = inverse_stereographic(hn)
        Ef = dirichlet_energy(pattern, L_data, f)
        area_f = image_area(f, F)
        if area_f < STEP_COLLAPSE_FRACTION * area_g:
            log.debug("CEM: step collapses the image; step undone")
            break
        if not np.isfinite(Ef) or Ef > Eg:
            log.debug("CEM: energy rose (%.6g -> %.6g); step undone", Eg, Ef)
            break
        history.append(Ef)
        h, g, area_g = hn, f, area_f
        delta, Eg = Eg - Ef, Ef
        if delta <= tolerance:
            break
    return g


def conformal_core(V, F, Vn, orientation, *, max_iterations, tolerance, radius, mobius, solver, history, timings,
                   weights="cotangent", pattern=None, backend=None):
    """CEM on an already validated and normalised surface; returns (U, pattern, dirichlet solver, flipped).

    ``weights="uniform"`` replaces the cotangent weights by 1 on every edge: the initial map of
    Alg. 4.1 is then a convex combination (Tutte) map, bijective in exact arithmetic and far less
    compressive on long protrusions, where the conformal factor underflows (an octopus's
    tentacles reach chordal areas of 1e-22 and fold numerically). ``weights="intrinsic_delaunay"``
    uses the cotangent Laplacian of the intrinsic Delaunay triangulation
    (:func:`meshparam.laplacian.intrinsic_delaunay`; its own pattern, returned).
    ``mobius`` is False, True (or ``"area"``: :func:`mobius_balance`) or ``"angle"`` (then
    :func:`meshparam.maps.mobius.mobius_minimize_angles`).
    """
    t = time.perf_counter()
    if weights == "intrinsic_delaunay":
        F_i, W_i = intrinsic_delaunay(Vn, F)
        pattern = LaplacianPattern(F_i, V.shape[0])
        L_data = pattern.assemble_data(W_i)
    elif weights == "cotangent":
        pattern = pattern or LaplacianPattern(F, V.shape[0])
        L_data = (backend.surface_laplacian_data(pattern, Vn, F) if backend is not None
                  else pattern.assemble_data(cotangent_corner_weights(Vn, F)))
    else:
        pattern = pattern or LaplacianPattern(F, V.shape[0])
        L_data = pattern.assemble_data(np.full(F.shape, 0.5))
    dsolver = DirichletSolver(pattern, solver=solver)
    timings["laplacian"] = time.perf_counter() - t
    t = time.perf_counter()
    U = cem_iterations(Vn, F, pattern, dsolver, L_data, max_iterations=max_iterations,
                          tolerance=tolerance, radius=radius, history=history)
    check_finite(U, "CEM")
    timings["cem"] = time.perf_counter() - t
    if mobius:
        t = time.perf_counter()
        U = mobius_balance(U, F, face_areas(Vn, F))
        if mobius == "angle":
            U = mobius_minimize_angles(Vn, F, U)
        timings["mobius"] = time.perf_counter() - t
    U, flipped = orient_like_source(U, F, orientation)
    return U, pattern, dsolver, flipped


def spherical_conformal_map(V, F, *, max_iterations: int = 5, tolerance: float = 1e-6, radius: float = 1.5,
                            mobius: bool | str = "area", laplacian: str = "cotangent", repair: bool = True,
                            solver: SolverName = "auto",
                            backend: str = "auto", validate: bool = True, name: str = "mesh",
                            return_result: bool = False):
    """Spherical conformal map of a genus-0 closed triangle mesh (CEM, Alg. 4.1 and 4.2).

    Parameters
    ----------
    V : (n, 3) float array
        Vertex positions.
    F : (m, 3) int array
        Triangles of a closed, connected, genus-0, consistently oriented manifold.
    max_iterations : int
        Iterations of (4.4) after the initial map of Alg. 4.1 (the paper uses 5).
    tolerance : float
        Stop when the Dirichlet energy (4.1) decreases by less than this (``epsilon``).
        The surface is first scaled to area 4 pi, so the tolerance has no units.
    radius : float
        ``r`` of Alg. 4.2: after the inversion, vertices with ``|h| < r`` are re-solved.
        The paper uses 1.2; 1.5 gave lower angle distortion on our meshes.
    mobius : {"area", "angle", "none"} or bool
        The Möbius normalisation of :mod:`meshparam.maps.mobius` at the end (keeps conformality,
        lowers the discrete distortion): ``"area"`` (or True) moves the area-weighted barycentre to
        the centre; ``"angle"`` then searches the Möbius map of least mean angle distortion (0.2-0.5 s
        more on 100K faces; bulldog_100k 1.0246 -> 1.0231 deg); ``"none"`` (or False) skips it.
    laplacian : {"cotangent", "intrinsic_delaunay"}
        ``"cotangent"``: (4.2) on the mesh's own edges, as in the paper. ``"intrinsic_delaunay"``: the
        cotangent Laplacian of the mesh's intrinsic Delaunay triangulation (libigl; about 0.1 s more
        on 100K faces), whose edge weights are never negative; lower angle distortion where the mesh
        has obtuse triangles (bulldog_100k 1.0205 deg, lion_100k 1.2706 deg against 1.0246 and
        1.2778), the same map on a Delaunay mesh. It is assembled on the host (``backend`` serves
        (4.2) only).
    repair : bool
        Unfold any folded face with :func:`meshparam.bijectivity.repair_sphere_folds`.
    solver : {"auto", "cholmod", "scipy"}
        Sparse solver backend.
    backend : {"auto", "numpy", "opencl"}
        Backend of the per-element work (:mod:`meshparam.backends`); ``"auto"`` picks OpenCL
        only for large enough work (:data:`meshparam.maps.common.AUTO_OPENCL_WORK`); the
        environment variable ``MESHPARAM_BACKEND`` overrides ``"auto"``.
    validate : bool
        Check the mesh first (:func:`meshparam.validation.validate_surface`).
    name : str
        Mesh name used in error messages.
    return_result : bool
        Return a :class:`MapResult` (with energies, timings, metrics) instead of ``U``.

    Returns
    -------
    U : (n, 3) float array, or MapResult
        Image on the unit sphere, same rows as ``V``, orientation of ``F`` preserved.

    Raises
    ------
    MeshValidationError
        The mesh is not a valid genus-0 closed surface.
    NumericalError
        A solve was singular or non-finite.

    Notes
    -----
    Alg. 4.1 solves (4.7) with the boundary values (4.6) on the most regular face; the
    iteration (4.4) then alternates the inversion ``z -> 1/conj(z)`` with Dirichlet solves
    of the cotangent Laplacian (4.2), whose symbolic factorization is computed once.
    A step that raises the energy is undone. The inversion is a reflection of the sphere,
    so the orientation is fixed once at the end, relative to the input's.

    Examples
    --------
    >>> import numpy as np, igl
    >>> from meshparam import spherical_conformal_map
    >>> V, F = igl.read_triangle_mesh("spot.obj")      # doctest: +SKIP
    >>> U = spherical_conformal_map(V, F)              # doctest: +SKIP
    >>> np.allclose(np.linalg.norm(U, axis=1), 1)      # doctest: +SKIP
    True
    """
    check_options("spherical_conformal_map", locals())
    t0 = time.perf_counter()
    V, F, Vn, orientation = prepare_surface(V, F, validate=validate, name=name)
    if laplacian not in ("cotangent", "intrinsic_delaunay"):
        raise ValueError(f"laplacian must be 'cotangent' or 'intrinsic_delaunay', got {laplacian!r}")
    if mobius not in (True, False, "area", "angle", "none"):
        raise ValueError(f"mobius must be 'area', 'angle', 'none' (or True, False), got {mobius!r}")
    mobius = {True: "area", False: "none"}.get(mobius, mobius)
    be = pick_backend(backend, F.shape[0])
    timings = {"prepare": time.perf_counter() - t0}
    history = []
    U, _, dsolver, flipped = conformal_core(V, F, Vn, orientation, max_iterations=max_iterations,
                                            tolerance=tolerance, radius=radius, mobius=mobius != "none" and mobius,
                                            solver=solver,
                                            history=history, timings=timings, backend=be, weights=laplacian)
    timings["factorization"] = dsolver.factor_seconds
    repaired = 0
    if repair and folded_faces(U, F, orientation=orientation).size:
        t = time.perf_counter()
        U, repaired = repair_sphere_folds(Vn, F, U, orientation=orientation)
        timings["repair"] = time.perf_counter() - t
        left = folded_faces(U, F, orientation=orientation).size
        if left:
            raise NumericalError(f"{name}: {left} folded faces remain after the bijectivity repair "
                                 f"(of {repaired}); the conformal map is not bijective")
    check_sphere_image(U, F, f"{name}: conformal map")
    timings["total"] = time.perf_counter() - t0
    if not return_result:
        return U
    from ..metrics import sphere_distortion

    res = MapResult(U=U, method="conformal", energy_history=history, iterations=len(history) - 1,
                    timings=timings, repaired_faces=repaired, orientation_flipped=flipped,
                    info={"backend": be.describe(), "factorizations": dsolver.factorizations,
                          "laplacian": laplacian, "mobius": mobius,
                          "best_angles": {"laplacian": laplacian, "mobius": mobius} == BEST_ANGLES})
    res.metrics = sphere_distortion(V, F, U)
    return res

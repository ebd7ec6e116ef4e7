"""CEM: spherical conformal map of a genus-0 closed triangle mesh (Alg. 4.1 and 4.2)."""
from __future__ import annotations

import logging
import time

import numpy as np

from ..errors import NotRepresentableError
from ..geometry import element_columns, face_areas
from ..linalg.solvers import DirichletSolver, SolverName
from ..params import check_options
from ..progress import stage
from ..surface.bijectivity import folded_faces, repair_sphere_folds
from ..surface.laplacian import LaplacianPattern, cotangent_corner_weights, intrinsic_delaunay
from .angle_polish import polish_angles
from .common import (
    check_finite,
    check_sphere_image,
    orient_like_source,
    pick_backend,
    prepare_surface,
    raise_folds_left,
)
from .mobius import mobius_balance, mobius_minimize_angles
from .result import MapResult, public_maps
from .stereographic import inverse_stereographic, inversion, outer_set, stereographic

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


def dirichlet_energy(L, U: np.ndarray) -> float:
    """``E_D(f) = 1/2 trace(f^T L_D f)`` (eq. 4.1) for the assembled Laplacian ``L``."""
    return 0.5 * float(np.einsum("ij,ij->", U, L @ U))


def conformal_energy(L, U: np.ndarray, F: np.ndarray, area: float | None = None) -> float:
    """``E_C(f) = E_D(f) - A(f)`` (eq. 4.1 less the chordal image area ``area``, measured if not given):
    zero exactly for conformal maps."""
    return dirichlet_energy(L, U) - (image_area(U, F) if area is None else area)


def cem_iterations(Vn, F, pattern, solver, L_data, *, max_iterations, tolerance, radius, history):
    """Run Alg. 4.1 then the iteration (4.4) of Alg. 4.2; return the sphere map of least conformal energy.

    The initial map (4.7) is first Möbius-balanced (:func:`mobius_balance`: the area-weighted
    barycentre of the image at the centre), so that the index set of (4.4) splits the image where its
    area does; without it a start that covers a small cap makes the first iterate collapse or raise
    the energy (cheburashka_13k, mushroom_23k stopped after 0 iterations). Each iterate is measured by
    the conformal energy ``E_C = E_D - A``; the iteration stops once two iterations in a row lower the
    least ``E_C`` by less than ``tolerance`` (relative), or after ``max_iterations``. ``history``
    receives ``E_C`` of the start and of every iterate.
    """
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
        raise NotRepresentableError(f"CEM initial map (4.7) collapsed: its image covers {area_g:.3g} "
                                    f"of the sphere's 4 pi (the mesh is numerically degenerate)")
    g = mobius_balance(g, F, face_areas(Vn, F))
    h = stereographic(g)
    area_g = image_area(g, F)
    L = pattern.matrix(L_data)  # L_D does not change: assembled once for the energies
    best_E = conformal_energy(L, g, F, area_g)
    best = g
    history.append(best_E)
    # The index set B of (4.4) alternates between two regions (the inversion swaps the
    # hemispheres) and settles after the first two iterations; L_D does not change. So the
    # sets of iterations 1 and 2 are kept for all later odd and even iterations, and their
    # two factorizations serve every later step, which is then a pair of triangular solves.
    frozen = []
    stalled = 0
    for k in range(max_iterations):
        hi = inversion(h)
        if k < 2:
            frozen.append(outer_set(hi, radius))
        fixed = frozen[k % 2]
        X = solver.solve(L_data, fixed, np.column_stack([hi.real, hi.imag]), reuse=("cem", k % 2),
                         what="CEM iteration (4.4)")
        hn = X[:, 0] + 1j * X[:, 1]
        f = inverse_stereographic(hn)
        area_f = image_area(f, F)
        if not area_f >= STEP_COLLAPSE_FRACTION * area_g:
            log.debug("CEM: step collapses the image; stopping")
            break
        Ef = conformal_energy(L, f, F, area_f)
        if not np.isfinite(Ef):
            log.debug("CEM: non-finite energy; stopping")
            break
        history.append(Ef)
        # the iterates alternate (the frozen sets), so progress is judged over two of them
        stalled = 0 if Ef < best_E - tolerance * abs(best_E) else stalled + 1
        if Ef < best_E:
            best_E, best = Ef, f
        if stalled >= 2:
            break
        h, area_g = hn, area_f
    solver.release()  # the two factorizations of the frozen sets serve no later solve
    return best


def conformal_core(V, F, Vn, orientation, *, max_iterations, tolerance, radius, mobius, solver, history, timings,
                   weights="cotangent", pattern=None, backend=None):
    """CEM on an already validated and normalised surface; returns (U, pattern, dirichlet solver, flipped).

    ``weights="uniform"`` replaces the cotangent weights by 1 on every edge: the initial map of
    Alg. 4.1 is then a convex combination (Tutte) map, bijective in exact arithmetic and far less
    compressive on long protrusions, where the conformal factor underflows (an octopus's
    tentacles reach chordal areas of 1e-22 and fold numerically). ``weights="intrinsic_delaunay"``
    uses the cotangent Laplacian of the intrinsic Delaunay triangulation
    (:func:`meshparam.surface.laplacian.intrinsic_delaunay`; its own pattern, returned).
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


def _fold_free_fallback(V, F, Vn, orientation, U, left, repaired, *, solver, name):
    """Where the harmonic map keeps ``left`` folded faces after the repair: the Tutte map (uniform weights,
    Alg. 4.1's solve, bijective in exact arithmetic), Möbius-balanced, refined by the fold-free descent of
    the conformal distortion (:mod:`meshparam.maps.angle_lbfgs`). Returns ``(U, report)``; raises as
    :func:`meshparam.maps.common.raise_folds_left` where the Tutte map folds too."""
    from ..surface.metrics import angle_distortion
    from .angle_lbfgs import refine_conformal_lbfgs

    T, *_ = conformal_core(V, F, Vn, orientation, max_iterations=0, tolerance=1e-6, radius=1.5, mobius=True,
                           solver=solver, history=[], timings={}, weights="uniform")
    T, _ = repair_sphere_folds(Vn, F, T, orientation=orientation)
    still = folded_faces(T, F, orientation=orientation).size
    if still:
        raise_folds_left(Vn, F, U, left, repaired, "conformal map (and its Tutte start)", name)
    with stage("fold-free descent of the conformal distortion"):
        T, info = refine_conformal_lbfgs(Vn, F, T, orientation=orientation)
    angle = float(angle_distortion(Vn, F, T).mean())
    log.warning("%s: the harmonic map folds %d faces that the repair cannot unfold (a spike, a needle or a "
                "self-intersection in the embedding?); mapped instead from the Tutte map by a fold-free descent of "
                "the conformal distortion (%d iterations): mean angle distortion %.2f deg", name, left,
                info["iterations"], angle)
    return T, {"method": "tutte_conformal_descent", "harmonic_folds_left": int(left), **info,
               "angle_distortion_mean_deg": angle}


def _spherical_conformal_map(V, F, *, max_iterations: int = 50, tolerance: float = 1e-3, radius: float = 1.5,
                            mobius: bool | str = "angle", laplacian: str = "intrinsic_delaunay", repair: bool = True,
                            polish: bool = True, solver: SolverName = "auto",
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
        At most this many iterations of (4.4) after the initial map of Alg. 4.1 (the paper uses 5);
        a bound, not the usual stop, which is ``tolerance``.
    tolerance : float
        Stop once two iterations in a row lower the least conformal energy ``E_D - A`` (eq. 4.1 less
        the image area) by less than this fraction of it; the map of least conformal energy is
        returned.
    radius : float
        ``r`` of Alg. 4.2: after the inversion, vertices with ``|h| < r`` are re-solved.
        The paper uses 1.2; 1.5 gave lower angle distortion on our meshes.
    mobius : {"angle", "area", "none"} or bool
        The Möbius normalisation of :mod:`meshparam.maps.mobius` at the end (keeps conformality,
        lowers the discrete distortion): ``"area"`` (or True) moves the area-weighted barycentre to
        the centre; ``"angle"`` (default) then searches the Möbius map of least mean angle distortion;
        ``"none"`` (or False) skips it.
    laplacian : {"intrinsic_delaunay", "cotangent"}
        ``"cotangent"``: (4.2) on the mesh's own edges, as in the paper. ``"intrinsic_delaunay"``
        (default): the cotangent Laplacian of the mesh's intrinsic Delaunay triangulation (libigl),
        whose edge weights are never negative, so the harmonic maps fold less where the mesh has
        obtuse triangles; the same map on a Delaunay mesh. It is assembled on the host (``backend``
        serves (4.2) only). Figures: ``docs/decisions.md``.
    repair : bool
        Unfold any folded face with :func:`meshparam.surface.bijectivity.repair_sphere_folds`.
    polish : bool
        Last, bring the corner angles of the fold-free map towards the mesh's own by a fold-free
        descent of their squared differences (:mod:`meshparam.maps.angle_polish`), stopped on its
        progress: the discrete harmonic map of (4.4) is conformal only in the limit of fine meshes.
    solver : {"auto", "cholmod", "scipy"}
        Sparse solver backend.
    backend : {"auto", "numpy", "opencl"}
        Backend of the per-element work (:mod:`meshparam.backends`); ``"auto"`` picks OpenCL
        only for large enough work (:data:`meshparam.maps.common.AUTO_OPENCL_WORK`); the
        environment variable ``MESHPARAM_BACKEND`` overrides ``"auto"``.
    validate : bool
        Check the mesh first (:func:`meshparam.surface.validation.validate_surface`).
    name : str
        Mesh name used in error messages.

    Returns
    -------
    U : (n, 3) float array
        Image on the unit sphere, same rows as ``V``, orientation of ``F`` preserved.

    Raises
    ------
    MeshValidationError
        The mesh is not a valid genus-0 closed surface.
    NotRepresentableError
        The conformal map needs more precision than float64 has: folds remain after the repair where
        the area ratios fall below :data:`meshparam.maps.common.UNREPRESENTABLE_RATIO` (long tubes), or
        the initial map collapsed (exit code 3 on the command line).
    NumericalError
        A solve was singular or non-finite.

    Notes
    -----
    Alg. 4.1 solves (4.7) with the boundary values (4.6) on the most regular face; its image is
    Möbius-balanced, then the iteration (4.4) alternates the inversion ``z -> 1/conj(z)`` with
    Dirichlet solves of the Laplacian (4.2), whose symbolic factorization is computed once; the
    iterate of least conformal energy is kept. The inversion is a reflection of the sphere,
    so the orientation is fixed once at the end, relative to the input's. Where the map keeps folds
    that App. B.2's repair cannot unfold while it is representable (a vertex dragged far out, a needle),
    the map is the Tutte map refined by the fold-free descent of the conformal distortion
    (:mod:`meshparam.maps.angle_lbfgs`) instead, with a warning and ``info["fallback"]`` in the result.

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
    fallback = None
    if repair and folded_faces(U, F, orientation=orientation).size:
        t = time.perf_counter()
        U, repaired = repair_sphere_folds(Vn, F, U, orientation=orientation)
        timings["repair"] = time.perf_counter() - t
        left = folded_faces(U, F, orientation=orientation).size
        if left:
            t = time.perf_counter()
            U, fallback = _fold_free_fallback(V, F, Vn, orientation, U, left, repaired, solver=solver, name=name)
            timings["fallback"] = time.perf_counter() - t
    polished = None
    if polish and not folded_faces(U, F, orientation=orientation).size:
        t = time.perf_counter()
        with stage("angle polish", unit="it"):
            U, polished = polish_angles(Vn, F, U, orientation=orientation)
        timings["polish"] = time.perf_counter() - t
    check_sphere_image(U, F, f"{name}: conformal map")
    timings["total"] = time.perf_counter() - t0
    if not return_result:
        return U
    from ..surface.metrics import sphere_distortion

    res = MapResult(U=U, method="conformal", energy_history=history, iterations=len(history) - 1,
                    timings=timings, repaired_faces=repaired, orientation_flipped=flipped,
                    info={"backend": be.describe(), "factorizations": dsolver.factorizations,
                          "laplacian": laplacian, "mobius": mobius,
                          "best_angles": {"laplacian": laplacian, "mobius": mobius} == BEST_ANGLES,
                          "polish": polished,
                          **({"fallback": fallback} if fallback else {})})
    res.metrics = sphere_distortion(V, F, U)
    return res


#: U alone, and the MapResult: one return type each
spherical_conformal_map, spherical_conformal_map_result = public_maps(
    _spherical_conformal_map, "spherical_conformal_map", "the vertices on the unit sphere")

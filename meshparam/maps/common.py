"""Shared preparation of the sphere maps: validation, normalisation, orientation."""
from __future__ import annotations

import numpy as np

from ..errors import MeshValidationError, NumericalError
from ..geometry import normalize_surface, signed_volume


def prepare_surface(V, F, *, validate: bool, name: str):
    """Validate (optionally), copy and normalise a surface; return ``(V, F, Vn, orientation)``.

    ``orientation`` is +1 when the faces point outward (positive enclosed volume), -1 otherwise.
    """
    V = np.asarray(V, dtype=np.float64)
    F = np.asarray(F)
    if V.ndim != 2 or V.shape[1] != 3:
        raise MeshValidationError(name, "bad_shape", f"V must have shape (n, 3), got {V.shape}")
    if F.ndim != 2 or F.shape[1] != 3:
        raise MeshValidationError(name, "non_triangle_faces", f"F must have shape (m, 3), got {F.shape}")
    if not np.issubdtype(F.dtype, np.integer):
        raise MeshValidationError(name, "bad_dtype", f"F must hold integers, got {F.dtype}")
    F = F.astype(np.int64)
    if validate:
        from ..surface.validation import validate_surface

        orientation = float(validate_surface(V, F, name=name).orientation)
    else:
        orientation = 1.0 if signed_volume(V, F) >= 0 else -1.0
    Vn, _, _ = normalize_surface(V, F)
    return V, F, Vn, orientation


def orient_like_source(U: np.ndarray, F: np.ndarray, orientation: float):
    """Reflect ``U`` (z -> -z) if its orientation differs from the source's; return (U, flipped)."""
    if signed_volume(U, F) * orientation < 0:
        U = U * np.array([1.0, 1.0, -1.0])
        return U, True
    return U, False


#: Area ratios below this cannot be kept fold-free on the unit sphere in float64: a face's edges are then
#: ~1e-7 of the mean edge, a few thousand ulps of its coordinates, where rounding the projection folds it.
UNREPRESENTABLE_RATIO = 1e-12


def raise_folds_left(V, F, U, folds: int, repaired: int, what: str, name: str):
    """Raise the error for a sphere map with ``folds`` folded faces left after the repair.

    :class:`NotRepresentableError` (exit 3) when the smallest area ratio of the map is below
    :data:`UNREPRESENTABLE_RATIO` (the map needs more precision than float64 has), otherwise
    :class:`NumericalError` (a bug).
    """
    from ..errors import NotRepresentableError
    from ..geometry import face_areas

    a, b = face_areas(V, F), face_areas(U, F)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = float(np.min((b / b.sum()) / (a / a.sum())))
    if not ratio >= UNREPRESENTABLE_RATIO:
        raise NotRepresentableError(
            f"{name}: a {what} is not representable in double precision: its area ratios reach "
            f"{ratio:.2g} (below {UNREPRESENTABLE_RATIO:g}), and {folds} of {repaired} folded faces remain "
            f"after the bijectivity repair")
    raise NumericalError(f"{name}: {folds} folded faces remain after the bijectivity repair "
                         f"(of {repaired}); the {what} is not bijective")


def check_finite(U: np.ndarray, what: str):
    """Raise :class:`NumericalError` if ``U`` has non-finite entries."""
    if not np.all(np.isfinite(U)):
        bad = int((~np.isfinite(U)).any(axis=1).sum())
        raise NumericalError(f"{what}: {bad} vertices with non-finite coordinates in the map")


#: A map whose image covers less than this fraction of the sphere's area (ball's volume) has
#: collapsed: the inscribed polyhedron of a bijective map covers far more.
COLLAPSED_FRACTION = 0.01


def check_sphere_image(U: np.ndarray, F: np.ndarray, what: str):
    """Refuse a sphere map with non-finite coordinates or a collapsed image (:class:`NumericalError`)."""
    from ..geometry import face_areas

    check_finite(U, what)
    area = float(face_areas(U, F).sum())
    if not area > COLLAPSED_FRACTION * 4.0 * np.pi:
        raise NumericalError(f"{what}: the map collapsed (its image has area {area:.3g}, the sphere "
                             f"{4 * np.pi:.4g})")


def check_ball_image(U: np.ndarray, T: np.ndarray, what: str):
    """Refuse a ball map with non-finite coordinates or a collapsed image (:class:`NumericalError`)."""
    from ..solid.laplacian import tet_volumes

    check_finite(U, what)
    volume = float(np.abs(tet_volumes(U, T)).sum())
    if not volume > COLLAPSED_FRACTION * 4.0 * np.pi / 3.0:
        raise NumericalError(f"{what}: the map collapsed (its image has volume {volume:.3g}, the ball "
                             f"{4 * np.pi / 3:.4g})")


#: ``backend="auto"`` uses OpenCL only when a map assembles at least this many element values in all (elements x
#: assemblies): below it, building the programs and the gather lists costs more than the kernels save
#: (benchmarks/bench_kernels.py).
AUTO_OPENCL_WORK = 2_000_000


def pick_backend(backend, work: int):
    """Resolve the element-work backend of a map (:mod:`meshparam.backends`)."""
    import os

    from ..backends import BACKEND_ENV, get_backend

    if backend in (None, "auto") and not os.environ.get(BACKEND_ENV):
        return get_backend("numpy") if work < AUTO_OPENCL_WORK else get_backend("auto", n_elements=work)
    return get_backend(backend, n_elements=work)

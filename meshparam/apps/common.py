"""What the applications share: a validated solid with a bijective ball map."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import MeshValidationError


@dataclass
class MappedSolid:
    """A solid ``(V, T)`` (tets positively oriented) with its ball map ``U`` (no inverted tet)."""

    V: np.ndarray
    T: np.ndarray
    U: np.ndarray
    volume: float
    map_seconds: float = 0.0
    map_metrics: dict | None = None


def mapped_solid(V, T, U=None, *, name: str = "mesh", method: str = "refined", solver: str = "auto",
                 backend: str = "auto", validate: bool = True) -> MappedSolid:
    """Validate a solid, compute its ball map if ``U`` is None, and check that the map is bijective.

    ``validate=False`` skips :func:`meshparam.solid.validation.validate_tet_mesh` for a caller that has
    run it already: ``T`` must then be its positively oriented tets (``info.T``).

    Raises
    ------
    MeshValidationError
        The solid is not a valid input of VSEM (see :func:`meshparam.solid.validation.validate_tet_mesh`),
        ``U`` has the wrong shape or non-finite values (``map_shape``, ``map_non_finite``), or the
        map inverts tets (``map_not_bijective``, with the count): cutting an inverted image would
        give overlapping parts.
    """
    import time

    from ..solid.bijectivity import inverted_tet_mask
    from ..solid.laplacian import tet_volumes
    from ..solid.validation import validate_tet_mesh

    V = np.asarray(V, dtype=np.float64)
    if validate:
        info = validate_tet_mesh(V, T, name=name)
        Tp, volume = np.asarray(info.T, dtype=np.int64), float(info.volume)
    else:
        Tp = np.asarray(T, dtype=np.int64)
        volume = float(np.abs(tet_volumes(V, Tp)).sum())
    seconds, metrics = 0.0, None
    if U is None:
        from ..maps.ball import ball_volume_preserving_map_result

        t = time.perf_counter()
        result = ball_volume_preserving_map_result(V, Tp, method=method, solver=solver, backend=backend, validate=False,
                                            name=name)
        seconds = time.perf_counter() - t
        U, metrics = result.U, dict(result.metrics)
    U = np.asarray(U, dtype=np.float64)
    if U.shape != V.shape:
        raise MeshValidationError(name, "map_shape", f"the ball map has shape {U.shape}, the solid's vertices "
                                                     f"{V.shape}")
    if not np.isfinite(U).all():
        bad = int((~np.isfinite(U).all(axis=1)).sum())
        raise MeshValidationError(name, "map_non_finite", f"{bad} mapped vertices are not finite")
    inverted = inverted_tet_mask(U, Tp, V=V)
    if inverted.any():
        raise MeshValidationError(name, "map_not_bijective",
                                  f"{int(inverted.sum())} of {len(Tp)} tets are inverted or flat in the ball map "
                                  f"(first: tet {int(np.flatnonzero(inverted)[0])}); pieces cut through it would overlap "
                                  "(use the refined or fast map)")
    return MappedSolid(V=V, T=Tp, U=U, volume=volume, map_seconds=seconds, map_metrics=metrics)

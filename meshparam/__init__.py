"""meshparam: bijective, distortion-minimising spherical parameterizations (CEM, SEM; VSEM to come).

Array-level API in libigl's vocabulary: ``V`` (n, 3) float64 vertices, ``F`` (m, 3) int64
triangles, ``U`` the mapped vertices in the same row order.
"""
from .errors import MeshParamError, MeshReadError, MeshValidationError, NumericalError, BackendUnavailableError
from .maps.conformal import spherical_conformal_map
from .maps.equiareal import spherical_area_preserving_map
from .maps.result import MapResult

__version__ = "0.1.0"

__all__ = [
    "spherical_conformal_map",
    "spherical_area_preserving_map",
    "MapResult",
    "MeshParamError",
    "MeshReadError",
    "MeshValidationError",
    "NumericalError",
    "BackendUnavailableError",
]

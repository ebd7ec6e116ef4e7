"""meshparam: bijective, distortion-minimising parameterizations: CEM and SEM onto the sphere, VSEM onto the ball.

Array-level API in libigl's vocabulary: ``V`` (n, 3) float64 vertices, ``F`` (m, 3) int64
triangles, ``U`` the mapped vertices in the same row order.
"""
from .apps import equal_volume_partition, hollow_shell
from .errors import (
                     BackendUnavailableError,
                     MeshParamError,
                     MeshReadError,
                     MeshValidationError,
                     NumericalError,
                     ParameterError,
)
from .maps.ball import ball_volume_preserving_map, ball_volume_preserving_map_result
from .maps.conformal import spherical_conformal_map, spherical_conformal_map_result
from .maps.equiareal import spherical_area_preserving_map, spherical_area_preserving_map_result
from .maps.result import MapResult

__version__ = "0.1.0"

__all__ = [
    "spherical_conformal_map",
    "spherical_area_preserving_map",
    "ball_volume_preserving_map",
    "spherical_conformal_map_result",
    "spherical_area_preserving_map_result",
    "ball_volume_preserving_map_result",
    "equal_volume_partition",
    "hollow_shell",
    "MapResult",
    "MeshParamError",
    "MeshReadError",
    "MeshValidationError",
    "NumericalError",
    "BackendUnavailableError",
    "ParameterError",
]

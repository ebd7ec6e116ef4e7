"""The applications of Sec. 7: equal-volume partition, hollowing for 3D printing, the inverse map.

Each works on a solid ``(V, T)`` and its bijective ball map ``U`` (computed with VSEM when not
given), and cuts the solid's own tets along level sets of the map (:mod:`.cutting`).
"""
from .ballmesh import uniform_ball_mesh
from .hollow import Hollow, hollow_shell
from .inverse import TetLocator, inverse_map, inverse_map_mesh
from .partition import Partition, equal_volume_partition

__all__ = ["equal_volume_partition", "Partition", "hollow_shell", "Hollow", "inverse_map", "inverse_map_mesh",
           "TetLocator", "uniform_ball_mesh"]

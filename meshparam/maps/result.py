"""Result object returned by the maps when ``return_result=True``."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class MapResult:
    """A map and how it was obtained.

    Attributes
    ----------
    U : (n, 3) float array
        Image of the vertices, same row order as the input.
    method : str
        Algorithm that produced it (``"conformal"``, ``"equiareal"``, ...).
    energy_history : list of float
        Energy after each accepted iteration (Dirichlet energy (4.1) for CEM, the
        normalised stretch energy for SEM).
    iterations : int
        Accepted iterations.
    timings : dict
        Seconds per stage.
    repaired_faces : int
        Faces unfolded by the bijectivity repair (App. B.2).
    orientation_flipped : bool
        Whether the final reflection was applied to match the input's orientation.
    metrics : dict
        Distortion figures (:func:`meshparam.metrics.sphere_distortion`).
    """

    U: np.ndarray
    method: str
    energy_history: list = field(default_factory=list)
    iterations: int = 0
    timings: dict = field(default_factory=dict)
    repaired_faces: int = 0
    orientation_flipped: bool = False
    metrics: dict = field(default_factory=dict)
    info: dict = field(default_factory=dict)

    def report(self) -> dict:
        """JSON-ready summary (everything but ``U``)."""
        return {
            "method": self.method,
            "iterations": self.iterations,
            "energy_history": [float(e) for e in self.energy_history],
            "timings_s": {k: float(v) for k, v in self.timings.items()},
            "repaired_faces": int(self.repaired_faces),
            "orientation_flipped": bool(self.orientation_flipped),
            "metrics": self.metrics,
            **self.info,
        }

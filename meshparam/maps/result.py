"""Result object of the maps' ``*_result`` forms, and the helper that makes both public forms of a map."""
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
        Distortion figures (:func:`meshparam.surface.metrics.sphere_distortion`).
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


def public_maps(impl, name: str, what: str):
    """The two public forms of the map ``impl`` (whose last keyword is ``return_result``): ``name`` returns
    the mapped vertices ``U``, ``name + "_result"`` the :class:`MapResult`; one return type each.

    ``what`` says in a few words what ``U`` is, for the result form's docstring.
    """
    import functools
    import inspect

    sig = inspect.signature(impl)
    params = [p for p in sig.parameters.values() if p.name != "return_result"]

    def refuse(options):
        if "return_result" in options:
            raise TypeError(f"{name}() takes no return_result: call {name}_result(...) for the MapResult "
                            f"(energies, timings, distortion figures), {name}(...) for U alone")

    @functools.wraps(impl)
    def array_form(*args, **options):
        refuse(options)
        return impl(*args, **options, return_result=False)

    @functools.wraps(impl)
    def result_form(*args, **options):
        refuse(options)
        return impl(*args, **options, return_result=True)

    for fn, suffix, returns in ((array_form, "", np.ndarray), (result_form, "_result", MapResult)):
        fn.__name__ = fn.__qualname__ = name + suffix
        fn.__signature__ = sig.replace(parameters=params, return_annotation=returns)
        del fn.__wrapped__  # inspect.signature reads __signature__, not the implementation's
    result_form.__doc__ = (
        f":func:`{name}`, returning its :class:`~meshparam.MapResult`: ``U`` ({what}), the energy after each "
        f"iteration, the iterations, the seconds per stage, the faces repaired and the distortion figures "
        f"(``metrics``).\n\nParameters, errors and notes: as :func:`{name}`.\n\nReturns\n-------\n"
        f"MapResult\n")
    return array_form, result_form

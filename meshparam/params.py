"""One specification of the options' valid values, checked by the API, the filters and the command line.

Every public map and app function calls :func:`check_options` first, with its own arguments
(``check_options("spherical_conformal_map", locals())``), before any work; the filter layer takes its
parameter ranges from :data:`SPECS` (:func:`option_range`), and the command line checks its options
with the same entries (``flags=True`` names them ``--like-this``). A violation is a
:class:`~meshparam.errors.ParameterError` (exit code 2) naming the option, the value and the valid
range, e.g. ``max_iterations=-1: expected an integer in [1, 1000]``.

Counts have upper bounds, so that no option can make the work unbounded: iterations at most 1000
(L-BFGS 10000), partition parts at most :data:`MAX_PARTS` and at most the solid's tets.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from numbers import Integral, Real
from typing import Callable, Mapping

import numpy as np

from .errors import ParameterError

__all__ = ["MAX_ITERATIONS", "MAX_LBFGS_ITERATIONS", "MAX_PARTS", "Option", "Range", "SPECS", "check_options",
           "check_value", "option_range"]

#: Upper bound of every iteration count (CEM, SEM, VSEM, Gauss-Newton steps).
MAX_ITERATIONS = 1000
#: Upper bound of the L-BFGS iterations of the ball map.
MAX_LBFGS_ITERATIONS = 10_000
#: Upper bound of the parts of an equal-volume partition (each part is written as one or two files).
MAX_PARTS = 1000
#: Smallest tet edge length of a tetrahedralization, as a fraction of the bounding-box diagonal
#: (fTetWild's work grows with the cube of its inverse).
MIN_EDGE_LENGTH_FRACTION = 0.005
#: Most faces handed to fTetWild after decimation.
MAX_TETRAHEDRALIZE_FACES = 1_000_000


@dataclass(frozen=True)
class Range:
    """Allowed interval of a numeric option (for a length in percent: of its percentage).

    ``None`` leaves a side open; ``*_inclusive`` says whether the end itself is allowed.
    """

    minimum: float | None = None
    maximum: float | None = None
    min_inclusive: bool = True
    max_inclusive: bool = True

    def contains(self, value: float) -> bool:
        """Whether ``value`` lies in the interval."""
        if self.minimum is not None and (value < self.minimum or (value == self.minimum and not self.min_inclusive)):
            return False
        if self.maximum is not None and (value > self.maximum or (value == self.maximum and not self.max_inclusive)):
            return False
        return True

    def text(self) -> str:
        """``"[1, 100]"``, ``"(0, inf)"`` and the like."""
        lo = "-inf" if self.minimum is None else _number(self.minimum)
        hi = "inf" if self.maximum is None else _number(self.maximum)
        left = "[" if self.min_inclusive and self.minimum is not None else "("
        right = "]" if self.max_inclusive and self.maximum is not None else ")"
        return f"{left}{lo}, {hi}{right}"


def _number(x) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


@dataclass(frozen=True)
class Option:
    """The valid values of one option.

    Attributes
    ----------
    kind : {"int", "float", "bool", "choice", "str"}
    range : Range or None
        For ``"int"`` and ``"float"`` (floats must also be finite).
    choices : tuple
        For ``"choice"``: the allowed values (strings, or also ``True``/``False`` where they are aliases).
    optional : bool
        ``None`` is allowed (the function's default).
    """

    kind: str
    range: Range | None = None
    choices: tuple = ()
    optional: bool = False

    def expected(self) -> str:
        """The valid values in words."""
        if self.kind == "int":
            text = "an integer" + (f" in {self.range.text()}" if self.range else "")
        elif self.kind == "float":
            text = "a finite number" + (f" in {self.range.text()}" if self.range else "")
        elif self.kind == "bool":
            text = "True or False"
        elif self.kind == "choice":
            text = "one of " + ", ".join(repr(c) for c in self.choices)
        else:
            text = "a string"
        return text + (" (or None)" if self.optional else "")

    def valid(self, value) -> bool:
        """Whether ``value`` is one of the valid values."""
        if value is None:
            return self.optional
        if self.kind == "bool":
            return isinstance(value, (bool, np.bool_))
        if self.kind == "choice":
            return any(value is c or (isinstance(value, str) and value == c) for c in self.choices)
        if self.kind == "str":
            return isinstance(value, str)
        if isinstance(value, (bool, np.bool_)):
            return False
        if self.kind == "int":
            if not isinstance(value, Integral):
                return False
        elif not isinstance(value, Real) or not math.isfinite(float(value)):
            return False
        return self.range is None or self.range.contains(value)


def _int(lo, hi=None, *, optional=False) -> Option:
    return Option("int", Range(lo, hi), optional=optional)


_POSITIVE = Range(0, None, min_inclusive=False)
_BOOL = Option("bool")
_NAME = Option("str")
_SURFACE_SOLVER = Option("choice", choices=("auto", "cholmod", "scipy"))
_SOLID_SOLVER = Option("choice", choices=("auto", "cholmod", "scipy", "amg"))
_BACKEND = Option("choice", choices=("auto", "numpy", "opencl"))
_BALL_METHOD = Option("choice", choices=("refined", "fast", "newton", "paper"))
_COMMON = {"validate": _BOOL, "name": _NAME, "backend": _BACKEND}

#: function name -> {option: Option}. Options of the function that are not listed are not checked here.
SPECS: dict[str, dict[str, Option]] = {
    "spherical_conformal_map": {
        "max_iterations": _int(1, MAX_ITERATIONS), "tolerance": Option("float", _POSITIVE),
        "radius": Option("float", _POSITIVE),
        "mobius": Option("choice", choices=("area", "angle", "none", True, False)),
        "laplacian": Option("choice", choices=("cotangent", "intrinsic_delaunay")),
        "repair": _BOOL, "polish": _BOOL, "solver": _SURFACE_SOLVER, "return_result": _BOOL, **_COMMON},
    "spherical_area_preserving_map": {
        "method": Option("choice", choices=("refined", "paper")),
        "cem_iterations": _int(1, MAX_ITERATIONS), "sem_iterations_max": _int(0, MAX_ITERATIONS),
        "max_iterations": _int(1, MAX_ITERATIONS), "area_tolerance": Option("float", Range(0, None)),
        "tolerance": Option("float", _POSITIVE), "radius": Option("float", _POSITIVE),
        "regularization": Option("float", Range(0, None)), "warmup_stall": Option("float", Range(0, 1)),
        "repair": _BOOL, "descent": _BOOL, "solver": _SURFACE_SOLVER, "return_result": _BOOL, **_COMMON},
    "ball_volume_preserving_map": {
        "method": _BALL_METHOD, "max_iterations": _int(0, MAX_ITERATIONS, optional=True),
        "tolerance": Option("float", _POSITIVE),
        "boundary_method": Option("choice", choices=("refined", "paper")),
        "gn_iterations": _int(0, MAX_ITERATIONS), "lbfgs_iterations": _int(0, MAX_LBFGS_ITERATIONS, optional=True),
        "solver": _SOLID_SOLVER, "return_result": _BOOL, **_COMMON},
    "equal_volume_partition": {
        "parts": _int(1, MAX_PARTS), "scheme": Option("choice", choices=("octants", "slabs", "sectors")),
        "axis": Option("choice", choices=("x", "y", "z")), "balance": _BOOL, "method": _BALL_METHOD,
        "solver": _SOLID_SOLVER, **_COMMON},
    "hollow_shell": {
        "capacity": Option("float", Range(0, 1, min_inclusive=False, max_inclusive=False), optional=True),
        "thickness": Option("float", _POSITIVE, optional=True), "balance": _BOOL, "method": _BALL_METHOD,
        "solver": _SOLID_SOLVER, **_COMMON},
    "inverse_map": {"tolerance": Option("float", Range(0, None)), "max_distance": Option("float", Range(0, None),
                                                                                          optional=True),
                    "name": _NAME},
    "tetrahedralize": {
        "edge_length": Option("float", _POSITIVE, optional=True),
        "edge_length_fraction": Option("float", Range(MIN_EDGE_LENGTH_FRACTION, 1)),
        "epsilon": Option("float", Range(0, 1, min_inclusive=False, max_inclusive=False)),
        "max_faces": _int(4, MAX_TETRAHEDRALIZE_FACES, optional=True), "name": _NAME},
}
SPECS["inverse_map_mesh"] = SPECS["inverse_map"]


def _partition_rules(values: Mapping, label: Callable[[str], str]) -> None:
    parts, scheme = values.get("parts"), values.get("scheme")
    if scheme == "octants" and "parts" in values and parts != 8:
        raise ParameterError(label("parts"), parts, f"8 for {label('scheme')} 'octants' (use 'slabs' or 'sectors' "
                                                    "for other counts)")
    T = values.get("T")
    n_tets = getattr(T, "shape", (None,))[0] if T is not None else None
    if n_tets is not None and "parts" in values and parts > n_tets:
        raise ParameterError(label("parts"), parts, f"at most the solid's {n_tets} tets")


def _hollow_rules(values: Mapping, label: Callable[[str], str]) -> None:
    if values.get("capacity") is not None and values.get("thickness") is not None:
        raise ParameterError(label("thickness"), values["thickness"],
                             f"either {label('capacity')} or {label('thickness')}, not both")


#: Rules that involve several options (or the data) of one function, checked after the single options.
_RULES = {"equal_volume_partition": _partition_rules, "hollow_shell": _hollow_rules}


def _label(flags: bool) -> Callable[[str], str]:
    return (lambda name: "--" + name.replace("_", "-")) if flags else (lambda name: name)


def check_options(function: str, values: Mapping, *, flags: bool = False) -> None:
    """Check the options of ``function`` among ``values`` against :data:`SPECS`.

    Parameters
    ----------
    function : str
        A key of :data:`SPECS` (the public function's name).
    values : mapping
        ``{option: value}``, e.g. the function's ``locals()`` at its top; names not in the
        specification (the arrays, say) are ignored, except by the rules that relate an option to
        the data (``parts`` at most the tets of ``T``).
    flags : bool
        Name options as command-line flags (``--max-faces``) in the messages.

    Raises
    ------
    ParameterError
        The first option whose value is not valid: its name, the value and the valid range.

    Examples
    --------
    >>> check_options("spherical_conformal_map", {"max_iterations": -1})
    Traceback (most recent call last):
    ...
    meshparam.errors.ParameterError: max_iterations=-1: expected an integer in [1, 1000]
    """
    spec = SPECS[function]
    label = _label(flags)
    for name, option in spec.items():
        if name in values and not option.valid(values[name]):
            raise ParameterError(label(name), values[name], option.expected())
    rule = _RULES.get(function)
    if rule is not None:
        rule(values, label)


def check_value(function: str, name: str, value, *, flags: bool = False) -> None:
    """Check one option (see :func:`check_options`)."""
    check_options(function, {name: value}, flags=flags)


def option_range(function: str, name: str) -> Range:
    """The :class:`Range` of a numeric option (what the filter layer declares for the same parameter)."""
    rng = SPECS[function][name].range
    if rng is None:
        raise KeyError(f"{function}: option {name!r} has no range")
    return rng

"""How a filter is declared: typed keyword-only parameters, ranges, preconditions, one registry.

A filter is a plain function ``f(ctx, *, p1: T1 = d1, ...) -> dict`` whose first argument is the
:class:`~meshparam.filters.store.FilterContext` (the MeshSet and its side store) and whose parameters
are keyword-only, annotated and defaulted. :func:`register` reads everything else from the function
itself, so the signature is the one source of truth (STYLE.md, PyMeshLab): the type from the
annotation (``bool``, ``int``, ``float``, ``Literal[...]`` of strings, :data:`Length`,
:data:`Percentage`), the allowed range from an ``Annotated[..., Range(...)]`` marker, the
description of each parameter from the numpydoc ``Parameters`` section of the docstring.

Lengths follow PyMeshLab: a :data:`Length` is a ``pymeshlab.PercentageValue`` (percent of the
bounding-box diagonal) or a ``pymeshlab.PureValue`` (absolute, in the mesh's units); in text (the
command line, pipeline files) ``"5%"`` is a percentage and ``"0.02"`` an absolute value.
"""
from __future__ import annotations

import inspect
import math
import re
import typing
from dataclasses import dataclass, field
from typing import Annotated, Any, Callable, Literal, Union

import pymeshlab

from meshparam.params import Range  # the one specification of ranges, shared with the API and the CLI

from .errors import FilterNameConflictError, FilterParameterError

__all__ = ["CATEGORIES", "FilterSpec", "Length", "Parameter", "Percentage", "Precondition", "Range", "REGISTRY",
           "format_value", "register"]

#: The first word of every filter name (PyMeshLab's grammar ``category_object_qualifier``).
CATEGORIES = ("meshing", "compute", "generate", "apply")

#: A length: percent of the bounding-box diagonal, or an absolute value (PyMeshLab's two length types).
Length = Union[pymeshlab.PercentageValue, pymeshlab.PureValue]
#: A length that can only be given as a percentage of the bounding-box diagonal.
Percentage = pymeshlab.PercentageValue

NAME_RE = re.compile(r"^(?P<category>[a-z]+)_(?P<object>[a-z0-9]+(?:_[a-z0-9]+)*)$")

#: name -> :class:`FilterSpec`, in registration order.
REGISTRY: dict[str, FilterSpec] = {}


def _number(x) -> str:
    return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


@dataclass(frozen=True)
class Precondition:
    """A property of the MeshSet a filter needs, checked before the filter runs.

    Attributes
    ----------
    text : str
        The precondition in words, e.g. ``"current mesh is a closed genus-0 surface"``.
    check : callable
        ``check(ctx, text)`` (``ctx.filter_name`` names the filter); raises :class:`~meshparam.filters.errors.FilterPreconditionError`
        when it does not hold.
    """

    text: str
    check: Callable = field(repr=False, compare=False)


def format_value(value) -> str:
    """A parameter value as written in documentation and reports: ``5``, ``'refined'``,
    ``PercentageValue(5)``, ``PureValue(0.02)``."""
    if isinstance(value, pymeshlab.PercentageValue):
        return f"PercentageValue({value.value():g})"
    if isinstance(value, pymeshlab.PureValue):
        return f"PureValue({value.value():g})"
    return repr(value)


def json_value(value):
    """A parameter value for a JSON report: lengths as ``"5%"`` or a float."""
    if isinstance(value, pymeshlab.PercentageValue):
        return f"{value.value():g}%"
    if isinstance(value, pymeshlab.PureValue):
        return float(value.value())
    return value


@dataclass(frozen=True)
class Parameter:
    """One keyword-only parameter of a filter, as declared by its annotation and default.

    Attributes
    ----------
    name : str
    kind : {"bool", "int", "float", "choice", "length", "percentage"}
    default : object
    choices : tuple of str
        Allowed values of a ``"choice"`` parameter.
    range : Range or None
    type_text : str
        The type as documented (``"int"``, ``"{'refined', 'paper'}"``, ``"PercentageValue or PureValue"``).
    description : str
        From the docstring.
    """

    name: str
    kind: str
    default: Any
    choices: tuple = ()
    range: Range | None = None
    type_text: str = ""
    description: str = ""

    # ------------------------------------------------------------------------------------------
    def check(self, filter_name: str, value):
        """``value`` converted to this parameter's type, or :class:`FilterParameterError`."""
        def fail(detail):
            raise FilterParameterError(filter_name, self.name, detail)

        got = f"got {type(value).__name__} {format_value(value)}"
        if self.kind == "bool":
            if not isinstance(value, (bool,)):
                fail(f"must be a bool, {got}")
            return bool(value)
        if self.kind == "int":
            if isinstance(value, bool) or not isinstance(value, int):
                fail(f"must be an int, {got}")
            self._check_range(fail, value)
            return int(value)
        if self.kind == "float":
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                fail(f"must be a float, {got}")
            if not math.isfinite(value):
                fail(f"must be finite, {got}")
            self._check_range(fail, value)
            return float(value)
        if self.kind == "choice":
            if not isinstance(value, str):
                fail(f"must be one of {', '.join(map(repr, self.choices))}, {got}")
            if value not in self.choices:
                fail(f"must be one of {', '.join(map(repr, self.choices))}, got {value!r}")
            return value
        if self.kind in ("length", "percentage"):
            allowed = (pymeshlab.PercentageValue,) if self.kind == "percentage" else (
                pymeshlab.PercentageValue, pymeshlab.PureValue)
            if not isinstance(value, allowed):
                how = ("pymeshlab.PercentageValue(p) (percent of the bounding-box diagonal)"
                       if self.kind == "percentage" else
                       "pymeshlab.PercentageValue(p) (percent of the bounding-box diagonal) or "
                       "pymeshlab.PureValue(x) (absolute, in the mesh's units)")
                fail(f"must be a {how}, {got}")
            amount = value.value()
            if not math.isfinite(amount):
                fail(f"must be finite, {got}")
            if isinstance(value, pymeshlab.PercentageValue):
                self._check_range(fail, amount, unit="%")
            elif not amount > 0:
                fail(f"must be a positive length, {got}")
            return value
        raise AssertionError(self.kind)  # pragma: no cover - kinds are fixed at registration

    def _check_range(self, fail, value, unit: str = ""):
        if self.range is not None and not self.range.contains(value):
            fail(f"{_number(value)}{unit} is out of range {self.range.text()}{unit}")

    def parse(self, filter_name: str, text: str):
        """The value written as ``text`` (command line, pipeline files), checked like :meth:`check`.

        Booleans: ``true/false``, ``yes/no``, ``on/off``, ``1/0``; lengths: ``"5%"`` or an absolute number.
        """
        def fail(detail):
            raise FilterParameterError(filter_name, self.name, detail)

        s = str(text).strip()
        if self.kind == "bool":
            low = s.lower()
            if low in ("true", "yes", "on", "1"):
                return True
            if low in ("false", "no", "off", "0"):
                return False
            fail(f"must be a bool (true or false), got {text!r}")
        if self.kind == "int":
            try:
                value = int(s, 10)
            except ValueError:
                fail(f"must be an int, got {text!r}")
            return self.check(filter_name, value)
        if self.kind == "float":
            try:
                value = float(s)
            except ValueError:
                fail(f"must be a float, got {text!r}")
            return self.check(filter_name, value)
        if self.kind == "choice":
            return self.check(filter_name, s)
        if self.kind in ("length", "percentage"):
            return self.check(filter_name, parse_length(filter_name, self.name, s))
        raise AssertionError(self.kind)  # pragma: no cover

    def from_json(self, filter_name: str, value):
        """A value from a JSON/TOML pipeline file: text is parsed, numbers are checked as given
        (a number for a length is absolute)."""
        if isinstance(value, str) and self.kind != "choice":
            return self.parse(filter_name, value)
        if self.kind in ("length", "percentage") and isinstance(value, (int, float)) and not isinstance(value, bool):
            return self.check(filter_name, pymeshlab.PureValue(float(value)))
        return self.check(filter_name, value)


def parse_length(filter_name: str, parameter: str, text: str):
    """``"5%"`` -> ``PercentageValue(5)``; ``"0.02"`` -> ``PureValue(0.02)``."""
    s = text.strip()
    try:
        if s.endswith("%"):
            return pymeshlab.PercentageValue(float(s[:-1]))
        return pymeshlab.PureValue(float(s))
    except ValueError:
        raise FilterParameterError(filter_name, parameter,
                                   f"must be a length such as '5%' (of the bounding-box diagonal) or an "
                                   f"absolute number, got {text!r}") from None
    except pymeshlab.InvalidPercentageException:
        raise FilterParameterError(filter_name, parameter,
                                   f"a percentage must lie in [0, 100], got {text!r}") from None


@dataclass(frozen=True)
class FilterSpec:
    """A registered filter.

    Attributes
    ----------
    name : str
        ``category_object_qualifier``.
    category : str
        One of :data:`CATEGORIES`.
    function : callable
        ``function(ctx, **params) -> dict``.
    parameters : dict of str to Parameter
        In signature order.
    preconditions : tuple of Precondition
    summary : str
        First line of the docstring.
    doc : str
        The whole docstring.
    """

    name: str
    category: str
    function: Callable = field(repr=False)
    parameters: dict = field(default_factory=dict)
    preconditions: tuple = ()
    summary: str = ""
    doc: str = field(default="", repr=False)

    def bind(self, params: dict) -> dict:
        """Every parameter's value: the given ones checked, the others defaulted.

        Raises
        ------
        FilterParameterError
            A parameter the filter does not have (the message lists the valid ones), or a value of the
            wrong type or out of range.
        """
        unknown = [k for k in params if k not in self.parameters]
        if unknown:
            raise FilterParameterError(self.name, unknown[0], self.unknown_detail(unknown[0]))
        values = {}
        for name, p in self.parameters.items():
            values[name] = p.check(self.name, params[name]) if name in params else p.default
        return values

    def unknown_detail(self, name: str, prefix: str = "", spell=lambda n: n) -> str:
        """Why ``name`` is refused: the valid parameters (``prefix`` and ``spell`` write them as the caller
        does), led by the one meant where ``name`` is it with the words run together, as PyMeshLab writes
        its own (``maxholesize`` for ``max_hole_size``)."""
        squashed = name.replace("_", "").replace("-", "").lower()
        meant = [n for n in self.parameters if n.replace("_", "") == squashed]
        if meant:
            return (f"no such parameter; did you mean {prefix}{spell(meant[0])}? (our filters' parameters are "
                    f"snake_case, not run together as PyMeshLab's)")
        valid = ", ".join(prefix + spell(n) for n in self.parameters) or "none"
        return f"no such parameter; valid parameters: {valid}"

    def defaults(self) -> dict:
        """Default value of every parameter."""
        return {name: p.default for name, p in self.parameters.items()}


# --------------------------------------------------------------------------------------------------
def register(*, preconditions=(), native_names=None):
    """Decorator: register ``function`` as the filter named after it.

    Parameters
    ----------
    preconditions : sequence of Precondition
        Checked, in order, before every call.
    native_names : collection of str, optional
        Names that may not be used (default: every native pymeshlab filter).

    Raises
    ------
    FilterNameConflictError
        The name breaks the grammar, is a native pymeshlab filter's, or is registered already.
    TypeError
        A parameter that is not keyword-only, lacks an annotation or a default, has an unsupported type,
        or is not documented in the docstring's ``Parameters`` section.
    """
    def decorate(function):
        spec = build_spec(function, preconditions=tuple(preconditions), native_names=native_names)
        REGISTRY[spec.name] = spec
        function.filter_spec = spec
        return function

    return decorate


def build_spec(function, *, preconditions=(), native_names=None) -> FilterSpec:
    """The :class:`FilterSpec` of ``function`` (see :func:`register`), without registering it."""
    name = function.__name__
    match = NAME_RE.match(name)
    if match is None or match["category"] not in CATEGORIES:
        raise FilterNameConflictError(f"filter name {name!r} does not follow category_object_qualifier with a "
                                      f"category in {', '.join(CATEGORIES)}")
    natives = set(pymeshlab.filter_list()) if native_names is None else set(native_names)
    if name in natives:
        raise FilterNameConflictError(f"filter name {name!r} is a native pymeshlab filter; choose another name")
    if name in REGISTRY and REGISTRY[name].function is not function:
        raise FilterNameConflictError(f"filter name {name!r} is registered already")
    doc = inspect.getdoc(function) or ""
    described = parse_parameter_docs(doc)
    hints = typing.get_type_hints(function, include_extras=True)
    sig = inspect.signature(function)
    items = list(sig.parameters.values())
    if not items or items[0].kind not in (inspect.Parameter.POSITIONAL_ONLY, inspect.Parameter.POSITIONAL_OR_KEYWORD):
        raise TypeError(f"{name}: the first parameter must be the filter context")
    parameters = {}
    for p in items[1:]:
        if p.kind is not inspect.Parameter.KEYWORD_ONLY:
            raise TypeError(f"{name}: parameter {p.name!r} must be keyword-only")
        if p.default is inspect.Parameter.empty:
            raise TypeError(f"{name}: parameter {p.name!r} needs a default")
        if p.name not in hints:
            raise TypeError(f"{name}: parameter {p.name!r} needs a type annotation")
        kind, choices, rng, type_text = _describe_type(name, p.name, hints[p.name])
        if p.name not in described:
            raise TypeError(f"{name}: parameter {p.name!r} is not documented in the docstring")
        param = Parameter(name=p.name, kind=kind, default=p.default, choices=choices, range=rng,
                          type_text=type_text, description=described[p.name][1])
        param.check(name, p.default)  # the default itself must be valid
        parameters[p.name] = param
    summary = doc.splitlines()[0].strip() if doc else ""
    return FilterSpec(name=name, category=match["category"], function=function, parameters=parameters,
                      preconditions=tuple(preconditions), summary=summary, doc=doc)


def _describe_type(filter_name, param_name, hint):
    rng = None
    if typing.get_origin(hint) is Annotated:
        base, *extras = typing.get_args(hint)
        for extra in extras:
            if isinstance(extra, Range):
                rng = extra
        hint = base
    if hint is bool:
        return "bool", (), rng, "bool"
    if hint is int:
        return "int", (), rng, "int"
    if hint is float:
        return "float", (), rng, "float"
    if typing.get_origin(hint) is Literal:
        choices = typing.get_args(hint)
        if all(isinstance(c, str) for c in choices):
            return "choice", tuple(choices), None, "{" + ", ".join(map(repr, choices)) + "}"
    if hint == Length:
        return "length", (), rng, "PercentageValue or PureValue"
    if hint is Percentage:
        return "percentage", (), rng, "PercentageValue"
    raise TypeError(f"{filter_name}: parameter {param_name!r} has an unsupported type {hint!r}")


_PARAM_LINE = re.compile(r"^(?P<names>[A-Za-z_][\w, ]*?)\s*:\s*(?P<type>.+)$")


def parse_parameter_docs(doc: str) -> dict:
    """``{name: (type line, description)}`` from the numpydoc ``Parameters`` section of ``doc``.

    The filter's context argument (``ctx``) is not a parameter and is not listed.
    """
    lines = doc.splitlines()
    out = {}
    try:
        start = next(i for i, line in enumerate(lines[:-1])
                     if line.strip() == "Parameters" and set(lines[i + 1].strip()) == {"-"})
    except StopIteration:
        return out
    i = start + 2
    current = None
    while i < len(lines):
        line = lines[i]
        if i + 1 < len(lines) and line.strip() and set(lines[i + 1].strip()) == {"-"} and not line.startswith(" "):
            break  # next section
        if line and not line.startswith(" "):
            m = _PARAM_LINE.match(line.strip())
            if m:
                current = [n.strip() for n in m["names"].split(",")]
                for n in current:
                    out[n] = (m["type"].strip(), "")
        elif current and line.strip():
            for n in current:
                t, d = out[n]
                out[n] = (t, (d + " " + line.strip()).strip())
        i += 1
    return out

"""The filter registry, and running a filter on a ``pymeshlab.MeshSet``.

::

    import pymeshlab
    from meshparam import filters

    ms = pymeshlab.MeshSet()
    ms.load_new_mesh("bad_bunny_scan_holes.obj")
    ms.meshing_remove_unreferenced_vertices()                       # a native filter
    filters.apply(ms, "meshing_repair_for_parametrization")         # ours, in place
    out = filters.apply(ms, "generate_spherical_conformal_parametrization")  # ours: a new layer
    out["metrics"]["folded_faces"], ms.current_mesh().label()

:func:`apply` finds the filter (:class:`~meshparam.filters.errors.UnknownFilterError` lists the valid
names, closest first), checks every parameter against its declared type and range
(:class:`~meshparam.filters.errors.FilterParameterError` names the filter and the parameter), checks the
declared preconditions (:class:`~meshparam.filters.errors.FilterPreconditionError`), then calls the
filter and returns its outputs as a dict. ``generate_*`` filters add a new current layer, as native
generate filters do; ``meshing_*`` filters change the current mesh in place; ``compute_*`` filters add
attributes or return arrays.
"""
from __future__ import annotations

import difflib
import inspect

import pymeshlab

from . import app_filters, compare_filters, surface_filters, volume_filters  # noqa: F401 - registers the filters
from .errors import FilterNameConflictError, UnknownFilterError
from .spec import REGISTRY, FilterSpec
from .store import FilterContext

__all__ = ["apply", "filter_names", "get_filter", "install", "list_filters"]


def filter_names() -> list[str]:
    """Names of every registered filter, sorted."""
    return sorted(REGISTRY)


def list_filters() -> list[FilterSpec]:
    """Every registered filter, sorted by name."""
    return [REGISTRY[name] for name in filter_names()]


def closest_names(name: str) -> list[str]:
    """Every registered name, the most similar to ``name`` first."""
    return sorted(REGISTRY, key=lambda n: (-difflib.SequenceMatcher(None, name, n).ratio(), n))


def get_filter(name: str) -> FilterSpec:
    """The filter called ``name``.

    Raises
    ------
    UnknownFilterError
        No such filter; the message lists the valid names, closest matches first (and says so when
        ``name`` is a native pymeshlab filter, which runs with ``ms.apply_filter``).
    """
    spec = REGISTRY.get(name) if isinstance(name, str) else None
    if spec is None:
        hint = ""
        if isinstance(name, str) and name in pymeshlab.filter_list():
            hint = (" in meshparam (it is a native pymeshlab filter: run it with ms.apply_filter, or as a "
                    "pipeline step with \"native\": true)")
        raise UnknownFilterError(str(name), closest_names(str(name)), hint=hint)
    return spec


def apply(ms, name: str, /, **params) -> dict:
    """Run the filter ``name`` on the MeshSet ``ms``.

    Parameters
    ----------
    ms : pymeshlab.MeshSet
    name : str
        A registered filter name (:func:`filter_names`).
    **params
        The filter's parameters (keyword-only, typed; the rest take their defaults).

    Returns
    -------
    dict
        The filter's outputs (reports, metrics, arrays), plus ``filter`` (its name) and ``params`` (every
        parameter's value, as used).

    Raises
    ------
    UnknownFilterError, FilterParameterError
        Unknown filter or parameter, wrong type, out of range (exit code 2 on the command line).
    FilterPreconditionError
        A declared precondition does not hold (exit code 3).
    MeshParamError
        Whatever the library call raises (validation, numerics, a missing backend).
    """
    from .spec import json_value

    spec = get_filter(name)
    values = spec.bind(params)
    ctx = FilterContext(ms, spec.name)
    for pre in spec.preconditions:
        pre.check(ctx, pre.text)
    out = spec.function(ctx, **values)
    return {"filter": spec.name, "params": {k: json_value(v) for k, v in values.items()}, **(out or {})}


def _method(spec: FilterSpec):
    def method(self, **params):
        return apply(self, spec.name, **params)

    method.__name__ = spec.name
    method.__qualname__ = f"MeshSet.{spec.name}"
    method.__doc__ = spec.doc
    sig = inspect.signature(spec.function)
    first = inspect.Parameter("self", inspect.Parameter.POSITIONAL_OR_KEYWORD)
    method.__signature__ = sig.replace(parameters=[first, *list(sig.parameters.values())[1:]])
    method.__meshparam_filter__ = spec.name
    return method


def install(target=pymeshlab.MeshSet):
    """Add every registered filter as a method of a MeshSet class (opt-in).

    After ``install(pymeshlab.MeshSet)``, ``ms.generate_spherical_conformal_parametrization(radius=1.5)``
    is ``apply(ms, "generate_spherical_conformal_parametrization", radius=1.5)``, as pymeshlab binds its
    own filters.

    Parameters
    ----------
    target : type or pymeshlab.MeshSet
        ``pymeshlab.MeshSet`` or a subclass; given an instance, its class is used (a MeshSet takes no
        instance attributes, so methods can only live on the class, as pymeshlab's own do; every
        MeshSet of that class gets them).

    Returns
    -------
    type
        The class the methods were added to.

    Raises
    ------
    FilterNameConflictError
        A registered name is a native pymeshlab filter's or an attribute the class already has (other
        than a method this function installed); nothing is installed then.
    """
    cls = target if isinstance(target, type) else type(target)
    if not issubclass(cls, pymeshlab.MeshSet):
        raise FilterNameConflictError(f"install: expected pymeshlab.MeshSet or a subclass, got {cls.__name__}")
    natives = set(pymeshlab.filter_list())
    clashes = []
    for name in filter_names():
        existing = getattr(cls, name, None)
        if name in natives or (existing is not None and getattr(existing, "__meshparam_filter__", None) is None):
            clashes.append(name)
    if clashes:
        raise FilterNameConflictError(f"install: {cls.__name__} already has {', '.join(clashes)} (native pymeshlab "
                                      "filters or existing attributes are never shadowed); nothing installed")
    for name in filter_names():
        setattr(cls, name, _method(REGISTRY[name]))
    return cls

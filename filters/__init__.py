"""pymeshlab-style filter layer of meshparam (installed as ``meshparam.filters``; DESIGN.md section 3).

Our filters are named with PyMeshLab's grammar ``category_object_qualifier`` and run on a
``pymeshlab.MeshSet`` beside the native ones::

    import pymeshlab
    from meshparam import filters

    ms = pymeshlab.MeshSet()
    ms.load_new_mesh("spot.obj")
    ms.meshing_remove_duplicate_vertices()                                  # native
    out = filters.apply(ms, "generate_spherical_conformal_parametrization")  # ours: a new current layer
    filters.apply(ms, "compute_scalar_by_parametrization_distortion_per_face")
    ms.compute_color_from_scalar_per_face()                                 # native again

- :func:`apply` runs one filter; :func:`install` (opt-in) adds them as MeshSet methods.
- :func:`filter_names`, :func:`get_filter`, :func:`list_filters`: the registry; :mod:`.docs` makes the
  README table from it.
- Tets live in a side store beside the MeshSet (:mod:`.store`): :func:`load_mesh` reads a surface or a
  tet mesh, :func:`tet_mesh` returns the tets of a layer, :func:`save_current_mesh` writes both.
- :func:`run_pipeline` runs a JSON or TOML pipeline of native and our filters (:mod:`.pipeline`);
  ready ones are in ``pipelines/`` (:func:`shipped_pipelines`).
- :mod:`.cli` adds ``list``, ``describe``, ``apply`` and ``run`` to the ``meshparam`` command.

Names are imported on first use, so ``meshparam.filters.cli`` can build its parsers without importing
pymeshlab.
"""
from __future__ import annotations

import importlib

__all__ = ["apply", "filter_names", "get_filter", "install", "list_filters", "load_mesh", "run_pipeline",
           "save_current_mesh", "shipped_pipelines", "tet_mesh"]

_WHERE = {
    "apply": "registry", "filter_names": "registry", "get_filter": "registry", "install": "registry",
    "list_filters": "registry",
    "load_mesh": "store", "save_current_mesh": "store", "tet_mesh": "store",
    "run_pipeline": "pipeline", "shipped_pipelines": "pipeline",
}


def __getattr__(name):
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))

"""The side store: what a ``pymeshlab.MeshSet`` cannot hold, kept beside it.

``pymeshlab.Mesh`` holds no tetrahedra, and a ``MeshSet`` takes no Python attributes (it is a
pybind11 object without a ``__dict__``). So the filter layer keeps, per MeshSet, a dict
``mesh id -> LayerRecord`` in a module-level :class:`weakref.WeakKeyDictionary` keyed by the MeshSet
object itself: the records live exactly as long as the MeshSet (no leak, nothing to clean up), and
mesh ids are never reused inside one MeshSet (pymeshlab numbers new layers past deleted ones), so a
record cannot be mistaken for another layer's.

A record says what the layer is:

- a **solid** (``generate_tetrahedral_mesh``, or a tet file loaded with :func:`load_mesh`): the layer
  is the boundary surface of the tet mesh ``(V, T)``; ``boundary_vertices[i]`` is the row of ``V``
  that is vertex ``i`` of the layer;
- a **sphere map** (``generate_spherical_*``): the layer has the rows of its source layer
  ``source_id``, mapped onto the unit sphere;
- a **ball map** (``generate_ball_volume_preserving_parametrization``): the layer is the boundary on
  the sphere, the tets ``(U, T)`` are the image of the solid of layer ``source_id``.

Native filters may change a layer in place (e.g. remeshing a solid's boundary); the record keeps the
layer's vertex and face arrays as they were attached, and a record whose layer no longer has them is
*stale*: :meth:`FilterContext.tet_record` refuses it instead of pairing tets with a surface they no
longer bound.
"""
from __future__ import annotations

import weakref
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pymeshlab

from meshparam.errors import MeshParamError

__all__ = ["FilterContext", "LayerRecord", "TET_EXTENSIONS", "layer_ids", "layer_record", "load_mesh", "mesh_arrays",
           "save_current_mesh", "tet_mesh"]

#: Extensions read and written as tet meshes (:mod:`meshparam.solid.io`).
TET_EXTENSIONS = (".mesh", ".msh", ".vtu", ".vtk")

_STORE: "weakref.WeakKeyDictionary[pymeshlab.MeshSet, dict[int, LayerRecord]]" = weakref.WeakKeyDictionary()


@dataclass
class LayerRecord:
    """What the side store knows about one layer (see the module docstring).

    Attributes
    ----------
    kind : {"solid", "sphere_map", "ball_map"}
    V, T : arrays or None
        The tet mesh of a solid or a ball map (``V`` are the image positions for a ball map).
    boundary_vertices : (nb,) int64 array or None
        Rows of ``V`` that are the layer's vertices, in order.
    source_id : int or None
        Layer this one is a map of (same vertex and face rows).
    layer_V, layer_F : arrays
        The layer's vertices and faces when the record was made (to detect later in-place changes).
    info : dict
        Free-form notes (the file a solid came from, the filter that made it).
    """

    kind: str
    layer_V: np.ndarray = field(repr=False)
    layer_F: np.ndarray = field(repr=False)
    V: np.ndarray | None = field(default=None, repr=False)
    T: np.ndarray | None = field(default=None, repr=False)
    boundary_vertices: np.ndarray | None = field(default=None, repr=False)
    source_id: int | None = None
    info: dict = field(default_factory=dict)


def layer_ids(ms) -> list[int]:
    """Ids of the MeshSet's layers (pymeshlab numbers them 0, 1, ... and never reuses an id)."""
    ids, i = [], 0
    while len(ids) < ms.mesh_number() and i < 10 * ms.mesh_number() + 1000:
        if ms.mesh_id_exists(i):
            ids.append(i)
        i += 1
    return ids


def mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """``(V, F)`` of a ``pymeshlab.Mesh`` as float64 / int64 arrays (rows as in the mesh)."""
    return (np.ascontiguousarray(mesh.vertex_matrix(), dtype=np.float64),
            np.ascontiguousarray(mesh.face_matrix(), dtype=np.int64))


def _records(ms) -> dict:
    try:
        return _STORE.setdefault(ms, {})
    except TypeError:
        raise MeshParamError(f"expected a pymeshlab.MeshSet, got {type(ms).__name__}") from None


def layer_record(ms, mesh_id: int | None = None) -> LayerRecord | None:
    """The record of layer ``mesh_id`` (default: the current mesh), or ``None``."""
    if ms.mesh_number() == 0:
        return None
    mid = ms.current_mesh_id() if mesh_id is None else mesh_id
    recs = _records(ms)
    if not ms.mesh_id_exists(mid):
        recs.pop(mid, None)
        return None
    return recs.get(mid)


def is_stale(ms, mesh_id: int, record: LayerRecord) -> bool:
    """Whether layer ``mesh_id`` was changed since ``record`` was made."""
    V, F = mesh_arrays(ms.mesh(mesh_id))
    return not (np.array_equal(V, record.layer_V) and np.array_equal(F, record.layer_F))


def tet_mesh(ms, mesh_id: int | None = None):
    """``(V, T)`` attached to layer ``mesh_id`` (default: the current mesh), or ``None``.

    For a ball map ``V`` is the image in the unit ball. Stale attachments count as none.
    """
    rec = layer_record(ms, mesh_id)
    if rec is None or rec.T is None:
        return None
    mid = ms.current_mesh_id() if mesh_id is None else mesh_id
    if is_stale(ms, mid, rec):
        return None
    return rec.V, rec.T


def add_layer(ms, V, F, label: str, record: LayerRecord | None = None, *, vertex_quality=None,
              face_quality=None) -> int:
    """Add ``(V, F)`` as a new current layer (``ms.add_mesh``, as native generate filters do), with the
    given per-vertex and per-face quality, attach ``record`` to it, and return its mesh id."""
    extra = {}
    if vertex_quality is not None:
        extra["v_scalar_array"] = np.ascontiguousarray(vertex_quality, dtype=np.float64)
    if face_quality is not None:
        extra["f_scalar_array"] = np.ascontiguousarray(face_quality, dtype=np.float64)
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(V, dtype=np.float64),
                               face_matrix=np.asarray(F, dtype=np.int32), **extra), label)
    mid = ms.current_mesh_id()
    if record is not None:
        record.layer_V, record.layer_F = mesh_arrays(ms.current_mesh())
        _records(ms)[mid] = record
    return mid


def new_record(kind: str, **kwargs) -> LayerRecord:
    """A :class:`LayerRecord` whose layer arrays :func:`add_layer` fills in."""
    empty = np.zeros((0, 3))
    return LayerRecord(kind=kind, layer_V=empty, layer_F=empty.astype(np.int64), **kwargs)


def attach_tet_mesh(ms, V, T, *, label: str, boundary_faces=None, info: dict | None = None) -> int:
    """Put the solid ``(V, T)`` into the MeshSet: its boundary surface becomes a new current layer, the
    tets go to the side store. Returns the new mesh id.

    ``boundary_faces`` (outward triangles in rows of ``V``) default to
    :func:`meshparam.solid.validation.boundary_faces` of ``T``.
    """
    from meshparam.solid.validation import boundary_faces as tet_boundary

    V = np.ascontiguousarray(V, dtype=np.float64)
    T = np.ascontiguousarray(T, dtype=np.int64)
    Fb = tet_boundary(T) if boundary_faces is None else np.asarray(boundary_faces, dtype=np.int64)
    bverts, local = np.unique(Fb, return_inverse=True)
    rec = new_record("solid", V=V, T=T, boundary_vertices=bverts, info=dict(info or {}))
    return add_layer(ms, V[bverts], local.reshape(-1, 3), label, rec)


def load_mesh(ms, path) -> int:
    """Load a file into ``ms`` as a new current layer; returns its mesh id.

    A surface (anything pymeshlab reads: OBJ, OFF, PLY, STL, ...; polygons are triangulated) is loaded
    with ``ms.load_new_mesh``, which keeps the file's vertex and face rows. A tet mesh
    (:data:`TET_EXTENSIONS`) is read with :func:`meshparam.solid.io.read_tet_mesh`, validated
    (:func:`meshparam.solid.validation.validate_tet_mesh`; an invalid one is rejected, exit code 3), and
    attached: its boundary surface becomes the layer, its tets go to the side store.
    """
    from meshparam.errors import MeshReadError

    path = Path(path)
    if path.suffix.lower() in TET_EXTENSIONS:
        from meshparam.solid.io import read_tet_mesh
        from meshparam.solid.validation import validate_tet_mesh

        V, T = read_tet_mesh(path)
        info = validate_tet_mesh(V, T, name=path.name)
        return attach_tet_mesh(ms, V, T, label=path.name, boundary_faces=info.boundary_faces,
                               info={"file": str(path)})
    if not path.is_file():
        raise MeshReadError(path.name, f"no such file: {str(path)!r}")
    _check_with_our_reader(path)
    try:
        ms.load_new_mesh(str(path))
    except pymeshlab.PyMeshLabException as exc:
        raise MeshReadError(path.name, f"pymeshlab cannot load {str(path)!r}: {str(exc).strip()}") from None
    return ms.current_mesh_id()


def _check_with_our_reader(path: Path) -> None:
    """Refuse, before pymeshlab loads it, a file of our formats that our reader finds broken.

    pymeshlab drops what it cannot read without a word (a PLY declaring 10^12 faces loads as 4 vertices
    and no faces, an OBJ index beyond int64 loads) or aborts (std::bad_alloc on a negative OFF count), so
    the counts, the indices and the format are checked by :func:`meshparam.surface.io.read_surface` first.
    Polygons and empty files are left to pymeshlab (it triangulates; the filter's preconditions judge).
    """
    from meshparam.errors import MeshValidationError
    from meshparam.surface.io import SURFACE_FORMATS, read_surface

    if path.suffix.lower() not in SURFACE_FORMATS:
        return
    try:
        read_surface(path)
    except MeshValidationError as exc:
        if exc.defect not in ("non_triangle_faces", "empty"):
            raise


def mesh_fields(mesh) -> tuple[dict, dict]:
    """``(vertex_data, face_data)``: the quality and colour a ``pymeshlab.Mesh`` holds, as PLY properties
    (``quality`` as double, ``red green blue alpha`` as uchar)."""
    vertex, face = {}, {}
    for data, has_q, q, has_c, c in ((vertex, mesh.has_vertex_scalar, mesh.vertex_scalar_array,
                                      mesh.has_vertex_color, mesh.vertex_color_matrix),
                                     (face, mesh.has_face_scalar, mesh.face_scalar_array,
                                      mesh.has_face_color, mesh.face_color_matrix)):
        if has_q():
            data["quality"] = np.asarray(q(), dtype=np.float64)
        if has_c():
            rgba = np.clip(np.rint(np.asarray(c(), dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
            for k, name in enumerate(("red", "green", "blue", "alpha")):
                data[name] = np.ascontiguousarray(rgba[:, k])
    return vertex, face


def save_current_mesh(ms, path, *, tet_path=None) -> dict:
    """Write the current mesh to ``path`` (:func:`meshparam.surface.io.write_surface`: atomic, rows kept) and,
    when it carries tets and ``tet_path`` is given, the tet mesh to ``tet_path``
    (:func:`meshparam.solid.io.write_tet_mesh`, atomic). A PLY keeps the mesh's vertex and face quality and
    colour (:func:`mesh_fields`); the other formats keep neither, and the result names what was dropped.
    Returns ``{"mesh": path, "tet_mesh": path or None, "fields": [...], "dropped": [...]}``.
    """
    from meshparam.surface.io import write_surface

    mesh = ms.current_mesh()
    V, F = mesh_arrays(mesh)
    vertex, face = mesh_fields(mesh)
    names = [f"vertex {k}" for k in vertex] + [f"face {k}" for k in face]
    suffix = Path(path).suffix.lower()
    ply = suffix == ".ply"
    wedge = None
    if mesh.has_wedge_tex_coord():
        if suffix in (".obj", ".ply"):
            wedge = np.asarray(mesh.wedge_tex_coord_matrix(), dtype=np.float64).reshape(-1, 3, 2)
        names.append("wedge texcoord")
    write_surface(path, V, F, vertex_data=vertex if ply else None, face_data=face if ply else None, wedge_uv=wedge)
    kept = names if ply else (["wedge texcoord"] if wedge is not None else [])
    written = {"mesh": str(path), "tet_mesh": None, "fields": kept, "dropped": [n for n in names if n not in kept]}
    tets = tet_mesh(ms)
    if tets is not None and tet_path is not None:
        from meshparam.solid.io import write_tet_mesh

        write_tet_mesh(tet_path, tets[0], tets[1])
        written["tet_mesh"] = str(tet_path)
    return written


class FilterContext:
    """What a filter function gets: the MeshSet, the current layer's arrays, the side store.

    Parameters
    ----------
    ms : pymeshlab.MeshSet
    filter_name : str
        The filter being run (for messages).
    """

    def __init__(self, ms, filter_name: str):
        self.ms = ms
        self.filter_name = filter_name

    @property
    def mesh_id(self) -> int:
        """Id of the current mesh."""
        return self.ms.current_mesh_id()

    @property
    def label(self) -> str:
        """Label of the current mesh (the file name for a loaded mesh), used in messages."""
        label = self.ms.current_mesh().label()
        return label or f"mesh {self.mesh_id}"

    def arrays(self, mesh_id: int | None = None):
        """``(V, F)`` of the current mesh (or of layer ``mesh_id``)."""
        mesh = self.ms.current_mesh() if mesh_id is None else self.ms.mesh(mesh_id)
        return mesh_arrays(mesh)

    def record(self, mesh_id: int | None = None) -> LayerRecord | None:
        """The side-store record of the current mesh (or of ``mesh_id``), stale or not."""
        return layer_record(self.ms, mesh_id)

    def add_layer(self, V, F, label: str, record: LayerRecord | None = None, **quality) -> int:
        """See :func:`add_layer`."""
        return add_layer(self.ms, V, F, label, record, **quality)

    def attach_tet_mesh(self, V, T, *, label: str, info: dict | None = None) -> int:
        """See :func:`attach_tet_mesh`."""
        return attach_tet_mesh(self.ms, V, T, label=label, info=info)

"""Tests of the pymeshlab-style filter layer (``meshparam.filters``, issue 5): the naming grammar, the
registry's declared parameters against the docstrings, parameter validation, MeshSet chains that mix
native and our filters, repair of the ``bad_*`` dev meshes, the side store for tets, pipelines and the
filters' command-line functions."""
from __future__ import annotations

import argparse
import gc
import inspect
import json
import re
import weakref
from pathlib import Path

import numpy as np
import pytest

pymeshlab = pytest.importorskip("pymeshlab")

from conftest import MESHES
from meshparam.filters import store  # noqa: E402
from meshparam.filters.cli import add_subcommands  # noqa: E402
from meshparam.filters.errors import (  # noqa: E402
    FilterNameConflictError,
    FilterParameterError,
    FilterPreconditionError,
    PipelineError,
    UnknownFilterError,
    UnrepairableMeshError,
)
from meshparam.filters.spec import CATEGORIES, REGISTRY, build_spec, format_value, parse_parameter_docs  # noqa: E402

from meshparam import filters  # noqa: E402
from meshparam.errors import BackendUnavailableError, MeshParamError  # noqa: E402
from meshparam.geometry import signed_volume  # noqa: E402
from meshparam.surface.bijectivity import folded_faces  # noqa: E402
from meshparam.surface.io import read_surface  # noqa: E402
from meshparam.surface.validation import validate_surface  # noqa: E402

SPOT = MESHES / "spot.obj"
BUNNY = MESHES / "bad_bunny_scan_holes.obj"
FERTILITY = MESHES / "bad_fertility_genus4.off"
SPOT_TET = MESHES / "tet" / "spot_tet.mesh"
BAD_MESHES = sorted(p.name for p in MESHES.glob("bad_*")) if MESHES.is_dir() else []

REQUIRED = {"meshing_repair_for_parametrization", "generate_tetrahedral_mesh",
            "generate_spherical_conformal_parametrization", "generate_spherical_area_preserving_parametrization",
            "generate_ball_volume_preserving_parametrization", "compute_scalar_by_parametrization_distortion_per_face",
            "compute_scalar_by_parametrization_distortion_per_tet"}

#: A coarse tetrahedralization of spot that fTetWild finishes in a few seconds.
COARSE = {"generate_tetrahedral_mesh.edge_length": "10%", "generate_tetrahedral_mesh.envelope": "0.5%"}


def need(path: Path) -> Path:
    if not path.exists():
        pytest.skip(f"shared mesh {path.name} not available at {path.parent}")
    return path


def loaded(path: Path):
    ms = pymeshlab.MeshSet()
    filters.load_mesh(ms, need(path))
    return ms


def arrays(ms, mesh_id=None):
    return store.mesh_arrays(ms.current_mesh() if mesh_id is None else ms.mesh(mesh_id))


def assert_fold_free_sphere(V, F, U):
    orientation = 1.0 if signed_volume(V, F) >= 0 else -1.0
    np.testing.assert_allclose(np.linalg.norm(U, axis=1), 1.0, rtol=0, atol=1e-9)
    assert folded_faces(U, F, orientation=orientation).size == 0


# --------------------------------------------------------------------------------------------------
# the registry: names, signatures, docstrings
# --------------------------------------------------------------------------------------------------
def test_names_follow_pymeshlab_grammar():
    names = filters.filter_names()
    assert REQUIRED <= set(names)
    natives = set(pymeshlab.filter_list())
    for name in names:
        category, *rest = name.split("_")
        assert category in CATEGORIES and rest, name
        assert re.fullmatch(r"[a-z]+(_[a-z0-9]+)+", name), name
        assert name not in natives, f"{name} shadows a native pymeshlab filter"
        assert REGISTRY[name].category == category
    assert "generate_splitting_by_equal_volume" in names and "generate_hollow_shell" in names


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_docstring_agrees_with_signature(name):
    spec = filters.get_filter(name)
    sig = inspect.signature(spec.function)
    params = list(sig.parameters.values())[1:]
    assert all(p.kind is inspect.Parameter.KEYWORD_ONLY for p in params)
    documented = parse_parameter_docs(spec.doc)
    assert list(documented) == [p.name for p in params], "every parameter documented, in signature order"
    for p in params:
        type_line, description = documented[p.name]
        assert f"default {format_value(p.default)}" in type_line, (p.name, type_line)
        assert description, f"{p.name} has no description"
        assert spec.parameters[p.name].default is p.default
        assert re.fullmatch(r"[a-z][a-z0-9]*(_[a-z0-9]+)*", p.name), "readable snake_case"
    for section in ("Parameters", "Returns", "Raises"):
        assert re.search(rf"^{section}\n-+$", spec.doc, re.M), f"{name}: no {section} section"
    assert spec.summary and spec.preconditions


def test_defaults_agree_with_the_library():
    from meshparam import spherical_area_preserving_map, spherical_conformal_map
    from meshparam.maps.ball import ball_volume_preserving_map
    from meshparam.solid.bijectivity import INVERTED_VOLUME_RTOL
    from meshparam.solid.tetrahedralize import DEFAULT_EDGE_LENGTH_FRACTION, DEFAULT_EPSILON

    pairs = [("generate_spherical_conformal_parametrization", spherical_conformal_map),
             ("generate_spherical_area_preserving_parametrization", spherical_area_preserving_map),
             ("generate_ball_volume_preserving_parametrization", ball_volume_preserving_map)]
    for name, function in pairs:
        lib = inspect.signature(function).parameters
        for pname, param in filters.get_filter(name).parameters.items():
            assert pname in lib, f"{name}.{pname} is not a parameter of {function.__name__}"
            expected = lib[pname].default
            if expected is None:  # the ball map's max_iterations=None is the filter's 0
                assert param.default == 0
            else:
                assert param.default == expected, (name, pname)
    tet = filters.get_filter("generate_tetrahedral_mesh").parameters
    assert tet["edge_length"].default.value() == pytest.approx(100 * DEFAULT_EDGE_LENGTH_FRACTION)
    assert tet["envelope"].default.value() == pytest.approx(100 * DEFAULT_EPSILON)
    per_tet = filters.get_filter("compute_scalar_by_parametrization_distortion_per_tet").parameters
    assert per_tet["inverted_rtol"].default == INVERTED_VOLUME_RTOL


def test_registration_refuses_bad_declarations():
    def meshing_close_holes(ctx, *, size: int = 3):
        """Shadow.

        Parameters
        ----------
        size : int, default 3
            Size.
        """

    with pytest.raises(FilterNameConflictError, match="native pymeshlab filter"):
        build_spec(meshing_close_holes)

    def smooth_things(ctx):
        """Bad category."""

    with pytest.raises(FilterNameConflictError, match="category"):
        build_spec(smooth_things)

    def compute_thing_positional(ctx, size: int = 3):
        """Positional.

        Parameters
        ----------
        size : int, default 3
            Size.
        """

    with pytest.raises(TypeError, match="keyword-only"):
        build_spec(compute_thing_positional)

    def compute_thing_undocumented(ctx, *, size: int = 3):
        """No parameters section."""

    with pytest.raises(TypeError, match="not documented"):
        build_spec(compute_thing_undocumented)


# --------------------------------------------------------------------------------------------------
# parameter validation
# --------------------------------------------------------------------------------------------------
def test_unknown_filter_lists_valid_names_closest_first():
    ms = pymeshlab.MeshSet()
    with pytest.raises(UnknownFilterError) as info:
        filters.apply(ms, "generate_spherical_conformal_parametrisation")
    err = info.value
    assert err.exit_code == 2 and isinstance(err, MeshParamError)
    assert err.valid[0] == "generate_spherical_conformal_parametrization"
    assert set(err.valid) == set(filters.filter_names())
    assert "generate_spherical_conformal_parametrization" in str(err)
    with pytest.raises(UnknownFilterError, match="native pymeshlab filter"):
        filters.apply(ms, "meshing_close_holes")


@pytest.mark.parametrize("name, params, match", [
    ("meshing_repair_for_parametrization", {"max_hole_size": 2}, r"'max_hole_size': 2 is out of range \[3, "),
    ("meshing_repair_for_parametrization", {"max_hole_size": 2.5}, r"'max_hole_size': must be an int, got float"),
    ("meshing_repair_for_parametrization", {"max_hole_size": True}, r"'max_hole_size': must be an int, got bool"),
    ("meshing_repair_for_parametrization", {"keep_largest_component": "yes"}, r"must be a bool, got str"),
    ("meshing_repair_for_parametrization", {"holes": 30},
     r"'holes': no such parameter; valid parameters: max_hole_size, "),
    ("meshing_repair_for_parametrization", {"maxholesize": 30},  # PyMeshLab's spelling: the name meant
     r"'maxholesize': no such parameter; did you mean max_hole_size\? \(our filters' parameters are snake_case"),
    ("generate_spherical_conformal_parametrization", {"tolerance": 0.0}, r"'tolerance': 0 is out of range \(0, inf\)"),
    ("generate_spherical_conformal_parametrization", {"tolerance": float("nan")}, r"'tolerance': must be finite"),
    ("generate_spherical_conformal_parametrization", {"solver": "mumps"},
     r"'solver': must be one of 'auto', 'cholmod', 'scipy', got 'mumps'"),
    ("generate_spherical_area_preserving_parametrization", {"method": 1}, r"'method': must be one of"),
    ("generate_tetrahedral_mesh", {"edge_length": 0.05}, r"'edge_length': must be a pymeshlab.PercentageValue"),
    ("generate_tetrahedral_mesh", {"edge_length": pymeshlab.PercentageValue(0)},
     r"'edge_length': 0% is out of range \[0.5, 100\]%"),
    ("generate_tetrahedral_mesh", {"edge_length": pymeshlab.PureValue(-1.0)},
     r"'edge_length': must be a positive length"),
    ("generate_tetrahedral_mesh", {"envelope": pymeshlab.PureValue(0.01)},
     r"'envelope': must be a pymeshlab.PercentageValue"),
    ("generate_ball_volume_preserving_parametrization", {"max_iterations": -1}, r"'max_iterations': -1 is out of"),
])
def test_parameter_errors_name_filter_and_parameter(name, params, match):
    ms = pymeshlab.MeshSet()
    ms.create_icosahedron()
    with pytest.raises(FilterParameterError, match=match) as info:
        filters.apply(ms, name, **params)
    assert info.value.filter == name and info.value.parameter == next(iter(params))
    assert str(info.value).startswith(f"{name}: parameter ")
    assert info.value.exit_code == 2


def test_parameters_parse_from_text():
    spec = filters.get_filter("generate_tetrahedral_mesh")
    pct = spec.parameters["edge_length"].parse(spec.name, "7.5%")
    assert isinstance(pct, pymeshlab.PercentageValue) and pct.value() == 7.5
    pure = spec.parameters["edge_length"].parse(spec.name, "0.25")
    assert isinstance(pure, pymeshlab.PureValue) and pure.value() == pytest.approx(0.25)
    repair = filters.get_filter("meshing_repair_for_parametrization").parameters
    assert repair["keep_largest_component"].parse("x", "false") is False
    assert repair["max_hole_size"].parse("x", "250") == 250
    with pytest.raises(FilterParameterError, match="must be an int, got '2.5'"):
        repair["max_hole_size"].parse("x", "2.5")
    with pytest.raises(FilterParameterError, match="a percentage must lie in"):
        spec.parameters["edge_length"].parse(spec.name, "150%")


def test_preconditions_are_checked_before_the_call():
    ms = pymeshlab.MeshSet()
    with pytest.raises(FilterPreconditionError, match="holds no mesh"):
        filters.apply(ms, "meshing_repair_for_parametrization")
    ms = loaded(FERTILITY)
    with pytest.raises(FilterPreconditionError) as info:
        filters.apply(ms, "generate_spherical_conformal_parametrization")
    err = info.value
    assert err.exit_code == 3 and err.defect == "genus"
    assert "current mesh is a closed genus-0 surface" in str(err) and "genus 4, expected 0" in str(err)
    assert ms.mesh_number() == 1, "no layer added"
    with pytest.raises(FilterPreconditionError, match="a tet mesh is attached"):
        filters.apply(ms, "generate_ball_volume_preserving_parametrization")
    with pytest.raises(FilterPreconditionError, match="sphere parametrization"):
        filters.apply(ms, "compute_scalar_by_parametrization_distortion_per_face")
    with pytest.raises(FilterPreconditionError, match="ball parametrization"):
        filters.apply(ms, "compute_scalar_by_parametrization_distortion_per_tet")


# --------------------------------------------------------------------------------------------------
# MeshSet chains
# --------------------------------------------------------------------------------------------------
def test_meshset_chain_mixing_native_and_our_filters_on_spot():
    ms = loaded(SPOT)
    V0, F0 = read_surface(SPOT)
    ms.meshing_remove_duplicate_vertices()  # native
    report = filters.apply(ms, "meshing_repair_for_parametrization")  # ours, in place
    assert report["passes"] == 0 and report["defects_after"] == []
    V, F = arrays(ms)
    np.testing.assert_array_equal(V, V0)  # a clean input keeps its rows
    np.testing.assert_array_equal(F, F0)

    out = filters.apply(ms, "generate_spherical_conformal_parametrization")  # ours: a new layer
    assert ms.mesh_number() == 2 and ms.current_mesh_id() == out["mesh_id"] != out["source_mesh_id"]
    assert ms.current_mesh().label() == "spot.obj (spherical conformal)"
    U, G = arrays(ms)
    np.testing.assert_array_equal(G, F0)
    assert_fold_free_sphere(V0, F0, U)
    assert out["metrics"]["folded_faces"] == 0 and out["params"]["radius"] == 1.5

    dist = filters.apply(ms, "compute_scalar_by_parametrization_distortion_per_face")
    mesh = ms.current_mesh()
    np.testing.assert_array_equal(mesh.face_scalar_array(), dist["log2_area_ratio"])  # the face quality
    np.testing.assert_array_equal(mesh.face_custom_scalar_attribute_array("angle_distortion_deg"),
                                  dist["angle_distortion_deg"])
    assert dist["angle_distortion_deg"].shape == (len(F0),)
    assert dist["metrics"]["angle_distortion_mean_deg"] == pytest.approx(dist["angle_distortion_deg"].mean())
    ms.compute_color_from_scalar_per_face()  # native filters go on with our quality
    ms.compute_selection_by_condition_per_face(condselect="fq > 1")
    assert mesh.selected_face_number() == int((dist["log2_area_ratio"] > 1).sum())

    ms.set_current_mesh(out["source_mesh_id"])  # back to spot: the equiareal map
    sem = filters.apply(ms, "generate_spherical_area_preserving_parametrization", max_iterations=4)
    assert ms.mesh_number() == 3 and sem["metrics"]["folded_faces"] == 0
    assert sem["metrics"]["area_ratio_sd"] < out["metrics"]["area_ratio_sd"]


def test_bunny_scan_repaired_then_mapped_without_folds():
    ms = loaded(BUNNY)
    ms.meshing_remove_duplicate_vertices()
    report = filters.apply(ms, "meshing_repair_for_parametrization")
    assert {d for d, _ in report["defects_before"]} == {"open_boundary", "unreferenced_vertices"}
    assert report["defects_after"] == [] and report["topology_after"]["boundary_edges"] == 0
    V, F = arrays(ms)
    assert validate_surface(V, F).genus == 0
    filters.apply(ms, "generate_spherical_conformal_parametrization")
    U, G = arrays(ms)
    np.testing.assert_array_equal(G, F)
    assert_fold_free_sphere(V, F, U)


def test_bunny_scan_pipeline_file(tmp_path):
    pipeline = {
        "name": "bunny_fix",
        "steps": [
            {"filter": "meshing_remove_unreferenced_vertices", "native": True},
            {"filter": "meshing_remove_duplicate_faces", "native": True},
            {"filter": "meshing_repair_for_parametrization", "params": {"max_hole_size": 120}, "save": "fixed.obj"},
            {"filter": "generate_spherical_conformal_parametrization", "params": {"solver": "auto"}},
        ],
        "output": {"mesh": "bunny_sphere.obj"},
    }
    path = tmp_path / "bunny.json"
    path.write_text(json.dumps(pipeline))
    out = tmp_path / "out"
    lines = []
    reports = filters.run_pipeline(path, need(BUNNY), out, progress=lines.append)
    assert [r["filter"] for r in reports] == [s["filter"] for s in pipeline["steps"]]
    assert [r["native"] for r in reports] == [True, True, False, False]
    assert reports[2]["params"]["max_hole_size"] == 120 and reports[3]["outputs"]["metrics"]["folded_faces"] == 0
    V, F = read_surface(out / "fixed.obj")
    U, G = read_surface(out / "bunny_sphere.obj")
    np.testing.assert_array_equal(G, F)
    assert_fold_free_sphere(V, F, U)
    for i, r in enumerate(reports, 1):
        assert json.loads((out / f"step_{i:02d}_{r['filter']}.json").read_text())["step"] == i
    summary = json.loads((out / "pipeline_report.json").read_text())
    assert summary["ok"] and summary["outputs"]["mesh"].endswith("bunny_sphere.obj")
    assert not list(out.glob(".*tmp*")), "no temporary files left"
    assert any("step 3/4" in line for line in lines)


@pytest.mark.parametrize("name", BAD_MESHES or ["(no bad_* meshes)"])
def test_bad_meshes_repaired_or_rejected_with_the_reason(name):
    path = need(MESHES / name)
    ms = loaded(path)
    try:
        filters.apply(ms, "meshing_repair_for_parametrization")
    except UnrepairableMeshError as err:
        assert err.exit_code == 3 and err.why and err.mesh == name
        assert str(err).startswith(f"{name}: {err.defect}: ")
        if name == "bad_fertility_genus4.off":
            assert err.defect == "genus"
            assert "genus 4 is topology, not a defect: cannot become genus 0 by repair" in str(err)
        else:
            assert name not in ("bad_bunny_scan_holes.obj", "bad_cow_pinched_vertex.obj",
                                "bad_suzanne_multi_defect.obj"), f"{name} should be repairable: {err}"
        return
    assert name != "bad_fertility_genus4.off", "a genus-4 mesh cannot be repaired"
    V, F = arrays(ms)
    info = validate_surface(V, F, name=name)
    assert info.genus == 0 and info.components == 1


def test_weakly_keyed_side_store_and_stale_tets():
    ms = pymeshlab.MeshSet()
    ms.create_icosahedron()
    V = np.vstack([ms.current_mesh().vertex_matrix(), [[0.0, 0.0, 0.0]]])
    centre = len(V) - 1
    T = np.array([[centre, *f] for f in ms.current_mesh().face_matrix()[:, [0, 2, 1]]])  # a fan of tets
    mid = store.attach_tet_mesh(ms, V, T, label="ico solid")
    assert ms.current_mesh_id() == mid and ms.current_mesh().vertex_number() == centre
    Vt, Tt = filters.tet_mesh(ms)
    np.testing.assert_array_equal(Tt, T)
    ms.meshing_surface_subdivision_midpoint(iterations=1)  # a native filter changes the boundary in place
    assert filters.tet_mesh(ms) is None, "stale tets are not paired with a changed surface"
    with pytest.raises(FilterPreconditionError, match="stale_tet_mesh"):
        filters.apply(ms, "generate_ball_volume_preserving_parametrization")
    assert ms in store._STORE
    alive = weakref.ref(ms)
    del ms
    gc.collect()
    assert alive() is None, "the side store does not keep a MeshSet alive"
    assert all(isinstance(k, pymeshlab.MeshSet) for k in store._STORE)


def test_tet_file_loaded_and_mapped_to_the_ball():
    from meshparam.solid.io import read_tet_mesh
    from meshparam.solid.validation import validate_tet_mesh

    ms = loaded(SPOT_TET)
    V, T = read_tet_mesh(SPOT_TET)
    info = validate_tet_mesh(V, T)
    assert ms.current_mesh().face_number() == info.n_boundary_faces
    out = filters.apply(ms, "generate_ball_volume_preserving_parametrization")
    assert out["metrics"]["inverted_tets"] == 0
    U, Tb = filters.tet_mesh(ms)
    np.testing.assert_array_equal(Tb, T)  # the solid's rows
    B, Fb = arrays(ms)  # the boundary, on the sphere
    np.testing.assert_allclose(np.linalg.norm(B, axis=1), 1.0, atol=1e-9)
    per_tet = filters.apply(ms, "compute_scalar_by_parametrization_distortion_per_tet")
    assert per_tet["stretch_factor"].shape == (len(T),) and not per_tet["inverted"].any()
    # the layer's quality: log2 sigma of each face's own tet, log2 local volume ratio per vertex
    from meshparam.fields import ball_fields
    from meshparam.solid.validation import boundary_faces

    mesh = ms.current_mesh()
    face_q, vertex_q = mesh.face_scalar_array(), mesh.vertex_scalar_array()
    bverts = store.layer_record(ms).boundary_vertices
    owner = {tuple(sorted(f)): k // 4 for k, f in enumerate(T[:, [[1, 2, 3], [0, 2, 3], [0, 1, 3], [0, 1, 2]]]
                                                          .reshape(-1, 3).tolist())}
    own = np.array([owner[tuple(sorted(bverts[f]))] for f in Fb.tolist()])
    np.testing.assert_allclose(face_q, np.log2(per_tet["stretch_factor"][own]), rtol=1e-12)
    point, _ = ball_fields(V, T, U)
    np.testing.assert_allclose(vertex_q, np.log2(point["volume_ratio"][bverts]), rtol=1e-12, atol=1e-15)
    assert np.abs(face_q).max() > 0  # not a placeholder
    assert len(boundary_faces(T)) == len(Fb)
    assert per_tet["metrics"]["inverted_tets"] == 0
    per_face = filters.apply(ms, "compute_scalar_by_parametrization_distortion_per_face")
    assert per_face["metrics"]["folded_faces"] == 0


def test_install_adds_methods_and_refuses_native_names(monkeypatch):
    class MyMeshSet(pymeshlab.MeshSet):
        pass

    assert filters.install(MyMeshSet) is MyMeshSet
    assert filters.install(MyMeshSet()) is MyMeshSet  # an instance: its class; installing twice is fine
    ms = MyMeshSet()
    ms.create_icosahedron()
    ms.meshing_surface_subdivision_loop(iterations=2)
    out = ms.generate_spherical_conformal_parametrization(max_iterations=3)
    assert out["metrics"]["folded_faces"] == 0 and ms.mesh_number() == 2
    assert "max_iterations" in inspect.signature(MyMeshSet.generate_spherical_conformal_parametrization).parameters
    with pytest.raises(FilterParameterError):
        ms.generate_spherical_conformal_parametrization(max_iterations="3")

    class Clash(pymeshlab.MeshSet):
        def generate_tetrahedral_mesh(self):
            return "mine"

    with pytest.raises(FilterNameConflictError, match="generate_tetrahedral_mesh"):
        filters.install(Clash)
    assert not hasattr(Clash, "meshing_repair_for_parametrization"), "nothing installed on a refusal"

    class Plain(pymeshlab.MeshSet):
        pass

    spec = REGISTRY["generate_tetrahedral_mesh"]
    monkeypatch.setitem(REGISTRY, "meshing_close_holes", spec)  # as if a filter shadowed a native one
    with pytest.raises(FilterNameConflictError, match="meshing_close_holes"):
        filters.install(Plain)


# --------------------------------------------------------------------------------------------------
# pipelines
# --------------------------------------------------------------------------------------------------
def test_shipped_repair_then_sphere_map(tmp_path):
    shipped = filters.shipped_pipelines()
    assert {"repair_then_sphere_map", "tetrahedralize_then_ball_map"} <= set(shipped)
    reports = filters.run_pipeline(shipped["repair_then_sphere_map"], need(SPOT), tmp_path)
    V, F = read_surface(SPOT)
    U, G = read_surface(tmp_path / "spot_repair_then_sphere_map.ply")
    np.testing.assert_array_equal(G, F)
    assert_fold_free_sphere(V, F, U)
    per_face = reports[-1]["outputs"]["log2_area_ratio"]
    log2_ratio = np.load(tmp_path / per_face["array"])
    assert log2_ratio.shape == (len(F),)
    # the PLY keeps the face quality the last step set (MeshLab reads it back as the quality)
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(tmp_path / "spot_repair_then_sphere_map.ply"))
    assert ms.current_mesh().has_face_scalar()
    np.testing.assert_allclose(ms.current_mesh().face_scalar_array(), log2_ratio, rtol=0, atol=1e-12)
    assert (tmp_path / "repaired.ply").exists()


def test_shipped_tetrahedralize_then_ball_map(tmp_path, monkeypatch):
    """The shipped pipeline end to end on fixed tets: fTetWild's output differs from run to run (and with it
    the map's figures), so its call returns the shared spot_tet solid here and every figure is reproducible."""
    import types

    import meshparam.solid.tetrahedralize as tetrahedralize_module
    from meshparam.solid.io import read_tet_mesh
    from meshparam.solid.validation import boundary_faces

    Vf, Tf = read_tet_mesh(need(SPOT_TET))
    calls = []

    def fixed_tets(V, F, fraction, edge_length, epsilon, name, target):  # fTetWild's child process
        calls.append({"fraction": fraction, "edge_length": edge_length, "epsilon": epsilon})
        return Vf.copy(), Tf.astype(np.int32)

    monkeypatch.setattr(tetrahedralize_module, "import_pytetwild", lambda: types.SimpleNamespace(__version__="fixed"))
    monkeypatch.setattr(tetrahedralize_module, "_run_ftetwild", fixed_tets)
    reports = filters.run_pipeline("tetrahedralize_then_ball_map", need(SPOT), tmp_path, overrides=COARSE)
    assert reports[0]["params"]["edge_length"] == "10%" and len(calls) == 1
    assert calls[0]["fraction"] == pytest.approx(0.1) and calls[0]["edge_length"] is None
    Vs, Ts = read_tet_mesh(tmp_path / "solid.mesh")
    np.testing.assert_array_equal(Vs, Vf)
    np.testing.assert_array_equal(Ts, Tf)
    U, T = read_tet_mesh(tmp_path / "spot_tetrahedralize_then_ball_map.mesh")
    np.testing.assert_array_equal(T, Ts)  # the ball has the solid's rows
    assert U.shape == Vs.shape
    bv = np.unique(boundary_faces(T))
    np.testing.assert_allclose(np.linalg.norm(U[bv], axis=1), 1.0, atol=1e-9)
    B, _ = read_surface(tmp_path / "spot_tetrahedralize_then_ball_map.ply")
    np.testing.assert_allclose(np.linalg.norm(B, axis=1), 1.0, atol=1e-9)
    metrics = reports[2]["outputs"]["metrics"]
    assert metrics["n_tets"] == len(T) and metrics["bijective_percent"] == 100
    assert np.load(tmp_path / reports[2]["outputs"]["stretch_factor"]["array"]).shape == (len(T),)


def test_toml_pipeline_and_pipeline_errors(tmp_path):
    toml = tmp_path / "clean.toml"
    toml.write_text('name = "clean"\n'
                    '[[steps]]\nfilter = "meshing_merge_close_vertices"\nnative = true\n'
                    '[steps.params]\nthreshold = "0.001%"\n'
                    '[[steps]]\nfilter = "meshing_repair_for_parametrization"\n'
                    '[steps.params]\nmax_hole_size = 50\n')
    reports = filters.run_pipeline(toml, need(MESHES / "bad_cow_pinched_vertex.obj"), tmp_path / "o")
    assert reports[0]["params"]["threshold"] == "0.001%" and reports[1]["outputs"]["defects_after"] == []
    V, F = read_surface(tmp_path / "o" / "bad_cow_pinched_vertex_clean.obj")
    assert validate_surface(V, F).genus == 0

    def bad(steps, match):
        with pytest.raises(PipelineError, match=match) as info:
            filters.run_pipeline({"name": "bad", "steps": steps}, SPOT, tmp_path / "never")
        assert info.value.exit_code == 2
        assert not (tmp_path / "never").exists(), "checked before anything runs"

    bad([{"filter": "generate_spherical_conformal_parametrisation"}],
        r"step 1: unknown filter .*closest first\): generate_spherical_conformal_parametrization")
    bad([{"filter": "meshing_close_holes"}], r"native pymeshlab filter")
    bad([{"filter": "meshing_close_hole", "native": True}], r"not a native pymeshlab filter; closest native "
                                                            r"filters: meshing_close_holes")
    bad([{"filter": "meshing_close_holes", "native": True, "params": {"max_hole_size": 3}}],
        r"native meshing_close_holes: no parameter 'max_hole_size'; its parameters: .*maxholesize")
    bad([{"filter": "meshing_repair_for_parametrization", "params": {"max_hole_size": "many"}}],
        r"step 1: meshing_repair_for_parametrization: parameter 'max_hole_size': must be an int")
    bad([{"filter": "meshing_repair_for_parametrization", "sav": "x.obj"}], r"unknown key\(s\) sav")
    bad([{"filter": "meshing_repair_for_parametrization", "save": "../x.obj"}], r"plain file name")
    bad([], r"non-empty list")


def test_failed_pipeline_step_still_reports(tmp_path):
    with pytest.raises(UnrepairableMeshError, match="genus 4 is topology"):
        filters.run_pipeline("repair_then_sphere_map", need(FERTILITY), tmp_path)
    step = json.loads((tmp_path / "step_03_meshing_repair_for_parametrization.json").read_text())
    assert step["error"]["type"] == "UnrepairableMeshError" and step["error"]["exit_code"] == 3
    summary = json.loads((tmp_path / "pipeline_report.json").read_text())
    assert summary["ok"] is False and len(summary["steps"]) == 3


# --------------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------------
@pytest.fixture
def cli():
    parser = argparse.ArgumentParser(prog="meshparam")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS)
    sub = parser.add_subparsers(dest="command")
    made = add_subcommands(sub, parents=[common])
    assert set(made) == {"list", "describe", "apply", "run"}

    def run(*argv):
        try:
            args = parser.parse_args([str(a) for a in argv])
        except SystemExit as exc:
            return exc.code
        return args.filters_handler(args)

    return run


def test_cli_list_and_describe(cli, capsys):
    assert cli("list") == 0
    assert "meshing_repair_for_parametrization" in capsys.readouterr().out
    assert cli("list", "--format", "json") == 0
    data = json.loads(capsys.readouterr().out)
    assert {d["name"] for d in data} == set(filters.filter_names())
    assert cli("list", "--format", "md") == 0
    from meshparam.filters.docs import filter_table_markdown

    assert capsys.readouterr().out == filter_table_markdown()
    assert cli("describe", "generate_tetrahedral_mesh") == 0
    out = capsys.readouterr().out
    assert "--edge-length  PercentageValue or PureValue, default PercentageValue(5)" in out
    assert cli("describe", "generate_tetrahedral_mesh_x") == 2
    assert "closest first): generate_tetrahedral_mesh" in capsys.readouterr().err
    assert cli("list", "--format", "xml") == 2


def test_cli_apply_exit_codes(cli, tmp_path, capsys, monkeypatch):
    cow = need(MESHES / "bad_cow_pinched_vertex.obj")
    out = tmp_path / "cow.obj"
    assert cli("apply", "meshing_repair_for_parametrization", cow, out, "--max-hole-size", "50",
               "--report", tmp_path / "r.json", "-q") == 0
    V, F = read_surface(out)
    assert validate_surface(V, F).genus == 0
    assert json.loads((tmp_path / "r.json").read_text())["params"]["max_hole_size"] == 50
    capsys.readouterr()

    sphere = tmp_path / "cow_sphere.obj"
    assert cli("apply", "generate_spherical_conformal_parametrization", out, sphere, "--mobius=none",
               "--report", "-") == 0
    report = json.loads(capsys.readouterr().out)
    assert report["params"]["mobius"] == "none" and report["metrics"]["folded_faces"] == 0
    U, G = read_surface(sphere)
    np.testing.assert_array_equal(G, F)

    assert cli("apply", "meshing_repair_for_parametrization", cow, tmp_path / "x.obj", "--max-hole-size", "2") == 2
    assert "parameter 'max_hole_size': 2 is out of range" in capsys.readouterr().err
    assert cli("apply", "meshing_repair_for_parametrization", cow, tmp_path / "x.obj", "--max-hole-size", "x") == 2
    assert cli("apply", "meshing_repair_for_parametrization", cow, tmp_path / "x.obj", "--holes", "3") == 2
    assert "'holes': no such parameter; valid parameters: --max-hole-size" in capsys.readouterr().err
    assert cli("apply", "meshing_repair_for_parametrization", cow, tmp_path / "x.obj", "--maxholesize", "3") == 2
    assert "'maxholesize': no such parameter; did you mean --max-hole-size?" in capsys.readouterr().err
    assert cli("apply", "meshing_repair_for_parametrisation", cow, tmp_path / "x.obj") == 2
    assert cli("apply", "meshing_repair_for_parametrization", cow, cow) == 2
    assert cli("apply", "meshing_repair_for_parametrization", cow, tmp_path / "x.xyz") == 2
    assert cli("apply", "meshing_repair_for_parametrization", cow, tmp_path / "x.mesh") == 2  # no tets
    capsys.readouterr()
    assert cli("apply", "meshing_repair_for_parametrization", need(FERTILITY), tmp_path / "f.obj") == 3
    assert "genus 4 is topology, not a defect" in capsys.readouterr().err
    assert cli("apply", "generate_spherical_conformal_parametrization", FERTILITY, tmp_path / "f.obj") == 3
    assert cli("apply", "meshing_repair_for_parametrization", tmp_path / "missing.obj", tmp_path / "m.obj") == 3
    assert not (tmp_path / "f.obj").exists() and not (tmp_path / "m.obj").exists()

    import meshparam.solid.tetrahedralize as tetrahedralize

    def unavailable():
        raise BackendUnavailableError("tetrahedralization needs pytetwild (fTetWild): pip install pytetwild")

    monkeypatch.setattr(tetrahedralize, "import_pytetwild", unavailable)
    assert cli("apply", "generate_tetrahedral_mesh", SPOT, tmp_path / "s.mesh", "--edge-length", "20%") == 4
    assert "pip install pytetwild" in capsys.readouterr().err


def test_cli_apply_tet_mesh_in_and_out(cli, tmp_path):
    from meshparam.solid.io import read_tet_mesh

    src = need(SPOT_TET)
    out = tmp_path / "ball.mesh"
    assert cli("apply", "generate_ball_volume_preserving_parametrization", src, out, "--method", "refined",
               "-q") == 0
    V, T = read_tet_mesh(src)
    U, T2 = read_tet_mesh(out)
    np.testing.assert_array_equal(T2, T)  # same rows in and out
    assert U.shape == V.shape and np.linalg.norm(U, axis=1).max() <= 1 + 1e-9


def test_cli_run(cli, tmp_path, capsys):
    assert cli("run", "repair_then_sphere_map", need(MESHES / "bad_suzanne_multi_defect.obj"), tmp_path / "o") == 0
    assert (tmp_path / "o" / "bad_suzanne_multi_defect_repair_then_sphere_map.ply").exists()
    assert "step 5/5" in capsys.readouterr().err
    assert cli("run", "no_such_pipeline", SPOT, tmp_path / "p") == 2
    err = capsys.readouterr().err
    assert "shipped pipelines:" in err and "repair_then_sphere_map" in err and "print_ready_hollow_shell" in err
    assert cli("run", "repair_then_sphere_map", SPOT, tmp_path / "q", "--set", "meshing_repair.max_hole_size=5") == 2
    assert cli("run", "repair_then_sphere_map", SPOT, tmp_path / "q",
               "--set", "meshing_repair_for_parametrization.max_hole_size=2") == 2
    assert cli("run", "repair_then_sphere_map", FERTILITY, tmp_path / "r") == 3


def test_pipeline_schema_is_shipped_valid_and_used(tmp_path, capsys):
    jsonschema = pytest.importorskip("jsonschema")
    from meshparam.filters.pipeline import PipelineError, check_pipeline, load_pipeline, pipeline_schema

    from meshparam.cli import main

    schema = pipeline_schema()
    jsonschema.Draft202012Validator.check_schema(schema)
    for name, path in filters.shipped_pipelines().items():  # the shipped ones, JSON and TOML alike
        jsonschema.validate(load_pipeline(path), schema)
    bad = {"steps": [{"filter": "generate_spherical_conformal_parametrization"}], "description": 5}
    with pytest.raises(PipelineError, match="description: 5 is not of type 'string'"):
        check_pipeline(bad)
    (tmp_path / "p.json").write_text(json.dumps(bad))
    assert main(["run", str(tmp_path / "p.json"), str(need(SPOT)), str(tmp_path / "out")]) == 2
    assert "pipeline.schema.json" in capsys.readouterr().err

"""Fields of a map in the files that hold them: PLY quality and source position, VTU/VTK point and cell data."""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import MESHES, icosphere

from meshparam.cli import main
from meshparam.fields import ball_fields, sphere_fields
from meshparam.solid.bijectivity import inverted_tet_mask, tet_volume_metrics
from meshparam.solid.io import read_tet_mesh, write_tet_mesh
from meshparam.surface.io import read_surface, write_surface
from meshparam.surface.metrics import sphere_distortion

meshio = pytest.importorskip("meshio")


def _ply_properties(path):
    """{element: [property names]} of a PLY header."""
    head = path.read_bytes().split(b"end_header")[0].decode("ascii").splitlines()
    out, elem = {}, None
    for line in head:
        tok = line.split()
        if tok and tok[0] == "element":
            elem = tok[1]
            out[elem] = []
        elif tok and tok[0] == "property":
            out[elem].append(tok[-1])
    return out


def _stretched(V):
    """A smooth map of the unit sphere onto itself that is neither conformal nor equiareal."""
    W = V * np.array([1.0, 1.6, 0.7])
    return W / np.linalg.norm(W, axis=1, keepdims=True)


def test_sphere_fields_identity_and_measures():
    V, F = icosphere(3)
    vertex, face = sphere_fields(V, F, V.copy())
    assert np.abs(vertex["quality"]).max() < 1e-12 and np.abs(face["quality"]).max() < 1e-12
    assert np.abs(face["angle_distortion_deg"]).max() < 1e-9
    np.testing.assert_array_equal(np.column_stack([vertex["source_x"], vertex["source_y"], vertex["source_z"]]), V)
    U = _stretched(V)
    vertex, face = sphere_fields(V, F, U)
    m = sphere_distortion(V, F, U)
    # the fields are the measures' own per-element values
    assert np.std(2.0 ** face["quality"]) == pytest.approx(m["area_ratio_sd"], rel=1e-12)
    assert face["angle_distortion_deg"].mean() == pytest.approx(m["angle_distortion_mean_deg"], rel=1e-12)
    assert np.abs(face["quality"]).max() > 0.1
    # a vertex's star ratio lies between its faces' ratios
    for v in range(0, len(V), 97):
        around = face["quality"][(F == v).any(axis=1)]
        assert around.min() - 1e-12 <= vertex["quality"][v] <= around.max() + 1e-12


def test_ply_extra_properties_round_trip(tmp_path):
    pymeshlab = pytest.importorskip("pymeshlab")
    V, F = icosphere(2)
    vertex, face = sphere_fields(V, F, _stretched(V))
    vertex["red"] = np.arange(len(V), dtype=np.uint8)
    path = tmp_path / "m.ply"
    write_surface(path, V, F, vertex_data=vertex, face_data=face)
    U, G = read_surface(path)  # our reader skips the extra properties
    np.testing.assert_array_equal(U, V)
    np.testing.assert_array_equal(G, F)
    props = _ply_properties(path)
    assert props["vertex"] == ["x", "y", "z", "quality", "source_x", "source_y", "source_z", "red"]
    assert props["face"] == ["vertex_indices", "quality", "angle_distortion_deg"]
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh(str(path))
    mesh = ms.current_mesh()
    np.testing.assert_array_equal(mesh.vertex_scalar_array(), vertex["quality"])
    np.testing.assert_array_equal(mesh.face_scalar_array(), face["quality"])
    # other formats have no place for them: the same geometry, nothing else
    write_surface(tmp_path / "m.obj", V, F, vertex_data=vertex, face_data=face)
    np.testing.assert_array_equal(read_surface(tmp_path / "m.obj")[0], V)
    with pytest.raises(ValueError, match="expected shape"):
        write_surface(tmp_path / "bad.ply", V, F, vertex_data={"quality": np.zeros(3)})
    with pytest.raises(ValueError, match="not allowed"):
        write_surface(tmp_path / "bad.ply", V, F, face_data={"vertex_indices": np.zeros(len(F))})
    assert not (tmp_path / "bad.ply").exists()


def _ball(level=2):
    """A tetrahedralized ball: the icosphere's boundary coned to the centre (one interior vertex)."""
    V, F = icosphere(level)
    V = np.vstack([V, np.zeros(3)])
    T = np.column_stack([F, np.full(len(F), len(V) - 1)])[:, [0, 2, 1, 3]]
    return V, T


def test_ball_fields_identity_inversion_and_vtu(tmp_path):
    V, T = _ball()
    from meshparam.solid.laplacian import tet_volumes

    if (tet_volumes(V, T) < 0).any():
        T = T[:, [0, 2, 1, 3]]
    point, cell = ball_fields(V, T, V.copy())
    np.testing.assert_allclose(cell["sigma"], 1.0, rtol=1e-12)
    np.testing.assert_allclose(point["volume_ratio"], 1.0, rtol=1e-12)
    assert not cell["inverted"].any()
    U = V * np.array([1.0, 1.0, 0.5])
    U[-1] = [0.0, 0.0, 0.9]  # the centre pushed past the top: tets invert
    point, cell = ball_fields(V, T, U)
    np.testing.assert_array_equal(cell["inverted"].astype(bool), inverted_tet_mask(U, T, V=V))
    assert cell["inverted"].any()
    metrics = tet_volume_metrics(V, T, U)
    assert np.percentile(cell["sigma"], 50) == pytest.approx(metrics["sigma_p50"], rel=1e-12)
    assert point["volume_ratio"].mean() == pytest.approx(metrics["volume_ratio_mean"], rel=1e-12)
    for ext in (".vtu", ".vtk"):
        path = tmp_path / f"b{ext}"
        write_tet_mesh(path, U, T, point_data=point, cell_data=cell)
        m = meshio.read(path)
        np.testing.assert_array_equal(m.point_data["source_position"], V)
        np.testing.assert_array_equal(m.cell_data["inverted"][0], cell["inverted"])
        np.testing.assert_array_equal(m.cell_data["sigma"][0], cell["sigma"])
        Ur, Tr = read_tet_mesh(path)
        np.testing.assert_array_equal(Ur, U)
        np.testing.assert_array_equal(Tr, T)
    # MEDIT has no place for them: geometry only
    write_tet_mesh(tmp_path / "b.mesh", U, T, point_data=point, cell_data=cell)
    np.testing.assert_array_equal(read_tet_mesh(tmp_path / "b.mesh")[1], T)
    with pytest.raises(ValueError, match="one per tet"):
        write_tet_mesh(tmp_path / "bad.vtu", U, T, cell_data={"sigma": np.ones(3)})


def test_cli_sphere_ply_carries_the_fields(tmp_path):
    V, F = icosphere(3)
    src = tmp_path / "ell.obj"
    write_surface(src, V * np.array([1.0, 1.5, 0.8]), F)
    assert main(["sphere", str(src), str(tmp_path / "s.ply"), "--report", str(tmp_path / "r.json"), "-q"]) == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["output_fields"] == {"vertex": ["quality", "source_x", "source_y", "source_z"],
                                       "face": ["quality", "angle_distortion_deg"], "wedge_uv": False}
    props = _ply_properties(tmp_path / "s.ply")
    assert "quality" in props["vertex"] and "angle_distortion_deg" in props["face"]
    assert main(["sphere", str(src), str(tmp_path / "s.obj"), "--report", str(tmp_path / "r2.json"), "-q"]) == 0
    assert json.loads((tmp_path / "r2.json").read_text())["output_fields"] == {"vertex": [], "face": [],
                                                                             "wedge_uv": False}


def test_cli_ball_vtu_carries_the_fields(tmp_path):
    src = MESHES / "tet" / "spot_tet.mesh"
    if not src.is_file():
        pytest.skip("spot_tet.mesh not available")
    out = tmp_path / "b.vtu"
    assert main(["ball", str(src), str(out), "--report", str(tmp_path / "r.json"), "-q"]) == 0
    report = json.loads((tmp_path / "r.json").read_text())
    m = meshio.read(out)
    assert set(m.point_data) == {"source_position", "volume_ratio"}
    assert set(m.cell_data) == {"sigma", "log2_sigma", "inverted"}
    assert int(m.cell_data["inverted"][0].sum()) == report["metrics"]["inverted_tets"]
    assert np.percentile(m.cell_data["sigma"][0], 50) == pytest.approx(report["metrics"]["sigma_p50"], rel=1e-9)
    V, _ = read_tet_mesh(src)
    np.testing.assert_array_equal(m.point_data["source_position"], V)


def test_save_current_mesh_keeps_quality_and_colour(tmp_path):
    pymeshlab = pytest.importorskip("pymeshlab")
    from meshparam.filters.store import save_current_mesh

    V, F = icosphere(2)
    q = np.linspace(-1.0, 1.0, len(V))
    colours = np.column_stack([np.linspace(0, 1, len(V)), np.zeros(len(V)), np.ones(len(V)), np.ones(len(V))])
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(V, F, v_scalar_array=q, v_color_matrix=colours))
    written = save_current_mesh(ms, tmp_path / "m.ply")
    assert "vertex quality" in written["fields"] and "vertex red" in written["fields"] and not written["dropped"]
    back = pymeshlab.MeshSet()
    back.load_new_mesh(str(tmp_path / "m.ply"))
    np.testing.assert_allclose(back.current_mesh().vertex_scalar_array(), q, atol=1e-12)
    np.testing.assert_allclose(back.current_mesh().vertex_color_matrix()[:, 0], colours[:, 0], atol=1 / 255)
    written = save_current_mesh(ms, tmp_path / "m.obj")
    assert written["fields"] == [] and "vertex quality" in written["dropped"]


def test_input_attributes_are_named_when_dropped(tmp_path, capsys):
    from meshparam.surface.io import surface_attributes

    V, F = icosphere(2)
    obj = tmp_path / "a.obj"
    lines = ["mtllib a.mtl"] + [f"v {x} {y} {z}" for x, y, z in V] + ["vt 0.5 0.5"] * len(V)
    lines += [f"vn {x} {y} {z}" for x, y, z in V] + [f"f {a}/{a}/{a} {b}/{b}/{b} {c}/{c}/{c}" for a, b, c in F + 1]
    obj.write_text("\n".join(lines) + "\n")
    assert surface_attributes(obj) == [f"{len(V)} texture coordinates (vt)", f"{len(V)} normals (vn)",
                                       "materials (mtllib/usemtl)"]
    ply = tmp_path / "c.ply"
    write_surface(ply, V, F, vertex_data={"red": np.zeros(len(V), np.uint8)}, face_data={"quality": np.zeros(len(F))})
    assert surface_attributes(ply) == ["vertex properties red", "face properties quality"]
    off = tmp_path / "c.off"
    off.write_text("COFF\n3 1 0\n0 0 0 255 0 0 255\n1 0 0 255 0 0 255\n0 1 0 255 0 0 255\n3 0 1 2\n")
    assert surface_attributes(off) == ["colours (C)"]
    write_surface(tmp_path / "plain.obj", V, F)
    assert surface_attributes(tmp_path / "plain.obj") == []
    # the command says so and records it
    assert main(["sphere", str(obj), str(tmp_path / "s.obj"), "--report", str(tmp_path / "r.json"), "-q"]) == 0
    assert "texture coordinates (vt)" in capsys.readouterr().err
    assert json.loads((tmp_path / "r.json").read_text())["dropped_attributes"][1] == f"{len(V)} normals (vn)"


def test_meshset_map_layer_has_quality_and_source_the_sphere_position():
    pymeshlab = pytest.importorskip("pymeshlab")
    from meshparam import filters

    V, F = icosphere(3)
    V = V * np.array([1.0, 1.5, 0.8])
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(V, F.astype(np.int32)), "ell")
    out = filters.apply(ms, "generate_spherical_conformal_parametrization")
    layer = ms.current_mesh()
    U = layer.vertex_matrix()
    vertex, face = sphere_fields(V, F, U)
    np.testing.assert_allclose(layer.vertex_scalar_array(), vertex["quality"], atol=1e-12)
    np.testing.assert_allclose(layer.face_scalar_array(), face["quality"], atol=1e-12)
    assert np.abs(layer.vertex_scalar_array()).max() > 0.01  # not the 0.0 of a fresh layer
    source = ms.mesh(out["source_mesh_id"])
    assert out["source_attribute"] == "sphere_position"
    np.testing.assert_allclose(source.vertex_custom_point_attribute_matrix("sphere_position"), U, atol=1e-15)
    ms.set_current_mesh(out["source_mesh_id"])  # a second map of the same source: its own attribute
    again = filters.apply(ms, "generate_spherical_area_preserving_parametrization")
    assert again["source_attribute"] == f"sphere_position_{again['mesh_id']}"
    np.testing.assert_allclose(source.vertex_custom_point_attribute_matrix(again["source_attribute"]),
                               ms.current_mesh().vertex_matrix(), atol=1e-15)

"""The application filters (issue 5): ``generate_splitting_by_equal_volume`` and ``generate_hollow_shell`` on a
MeshSet chain that mixes native pymeshlab filters and ours, their parameter errors and preconditions, and
the two shipped pipelines that use them (``equal_volume_partition``, ``print_ready_hollow_shell``).

Every test shares one coarse fTetWild solid of spot and its ball map (a module fixture, a few seconds);
the pipelines tetrahedralize the 2K-face bumpy sphere, the quickest closed dev mesh.
"""
from __future__ import annotations

import inspect
import json

import numpy as np
import pytest

pymeshlab = pytest.importorskip("pymeshlab")

from conftest import MESHES
from meshparam.filters import store  # noqa: E402
from meshparam.filters.errors import FilterParameterError, FilterPreconditionError  # noqa: E402
from meshparam.filters.spec import format_value, parse_parameter_docs  # noqa: E402

from meshparam import filters  # noqa: E402
from meshparam.cli.apps import surface_topology  # noqa: E402
from meshparam.errors import BackendUnavailableError  # noqa: E402
from meshparam.solid.laplacian import tet_volumes  # noqa: E402
from meshparam.solid.validation import boundary_faces  # noqa: E402
from meshparam.surface.io import read_surface  # noqa: E402

SPOT = MESHES / "spot.obj"
BUMPY = MESHES / "bumpy_sphere_2k.off"
APP_FILTERS = ("generate_splitting_by_equal_volume", "generate_hollow_shell")
COARSE = {"edge_length": pymeshlab.PercentageValue(10.0), "envelope": pymeshlab.PercentageValue(0.5)}


def need(path):
    if not path.exists():
        pytest.skip(f"shared mesh {path.name} not available at {path.parent}")
    return path


def need_pytetwild():
    from meshparam.solid.tetrahedralize import import_pytetwild

    try:
        import_pytetwild()
    except BackendUnavailableError as exc:
        pytest.skip(str(exc))


@pytest.fixture(scope="module")
def chain():
    """spot -> native clean-up -> coarse solid -> ball map, in one MeshSet; tests pick their layer."""
    need_pytetwild()
    ms = pymeshlab.MeshSet()
    filters.load_mesh(ms, need(SPOT))
    ms.meshing_remove_duplicate_vertices()  # native, a no-op on spot
    solid = filters.apply(ms, "generate_tetrahedral_mesh", **COARSE)["mesh_id"]
    ball = filters.apply(ms, "generate_ball_volume_preserving_parametrization")
    assert ball["metrics"]["inverted_tets"] == 0
    V, T = store.tet_mesh(ms, solid)
    return {"ms": ms, "solid": solid, "ball": ball["mesh_id"], "volume": float(tet_volumes(V, T).sum())}


def test_registered_with_documented_signatures():
    assert set(APP_FILTERS) <= set(filters.filter_names())
    natives = set(pymeshlab.filter_list())
    for name in APP_FILTERS:
        assert name not in natives
        spec = filters.get_filter(name)
        params = list(inspect.signature(spec.function).parameters.values())[1:]
        assert all(p.kind is inspect.Parameter.KEYWORD_ONLY for p in params)
        documented = parse_parameter_docs(spec.doc)
        assert list(documented) == [p.name for p in params], "every parameter documented, in signature order"
        for p in params:
            type_line, description = documented[p.name]
            assert f"default {format_value(p.default)}" in type_line, (name, p.name, type_line)
            assert description
        for section in ("Parameters", "Returns", "Raises"):
            assert f"\n{section}\n" in spec.doc, (name, section)
        assert spec.preconditions


def test_split_ball_map_into_octants(chain):
    ms = chain["ms"]
    ms.set_current_mesh(chain["ball"])
    before = ms.mesh_number()
    out = filters.apply(ms, "generate_splitting_by_equal_volume")
    assert ms.mesh_number() == before + 8 and len(out["mesh_ids"]) == 8 == out["parts"]
    assert out["ball_map"] == "stored" and out["ball_map_mesh_id"] == chain["ball"]
    assert out["source_mesh_id"] == chain["solid"] and out["scheme"] == "octants" and out["balanced"] is True
    assert ms.current_mesh_id() == out["mesh_ids"][-1] == out["mesh_id"], "the last part is current"
    volumes = np.array(out["volumes_normalized"])
    assert volumes.sum() == pytest.approx(1.0, abs=1e-12) and out["volume_total_normalized"] == pytest.approx(1.0)
    assert volumes.std() <= 1e-4 and out["volume_sd"] <= 1e-4
    solid_label = ms.mesh(chain["solid"]).label()
    for k, (mid, layer) in enumerate(zip(out["mesh_ids"], out["part_layers"])):
        mesh = ms.mesh(mid)
        assert mesh.label() == f"{solid_label} part {k}" == layer["label"]
        topology = surface_topology(*store.mesh_arrays(mesh))
        assert topology["closed"] and layer["closed"] and topology["components"] == layer["components"]
        Vt, Tt = store.tet_mesh(ms, mid)  # each part is a solid of its own, its boundary the layer
        assert len(Tt) == layer["n_tets"] and (tet_volumes(Vt, Tt) > 0).all()
        assert tet_volumes(Vt, Tt).sum() == pytest.approx(volumes[k] * chain["volume"], rel=1e-9)
        ms.set_current_mesh(mid)  # cross-check with pymeshlab's own volume of the closed surface
        assert ms.get_geometric_measures()["mesh_volume"] == pytest.approx(chain["volume"] / 8, rel=1e-6)


def test_split_solid_computes_its_map(chain):
    ms = chain["ms"]
    ms.set_current_mesh(chain["solid"])
    out = filters.apply(ms, "generate_splitting_by_equal_volume", parts=3, scheme="slabs", axis="x")
    assert out["ball_map"] == "computed" and out["ball_map_mesh_id"] is None and len(out["mesh_ids"]) == 3
    assert all(layer["closed"] for layer in out["part_layers"])
    np.testing.assert_allclose(out["volumes_normalized"], 1 / 3, atol=1e-9)


def test_hollow_shell(chain):
    ms = chain["ms"]
    ms.set_current_mesh(chain["ball"])
    out = filters.apply(ms, "generate_hollow_shell")
    assert ms.current_mesh_id() == out["mesh_id"] and out["ball_map"] == "stored"
    assert out["sized_by"] == "capacity" and out["requested_capacity"] == 0.63
    # the cut meets the requested volume to round-off; the pockets of the piecewise-linear level set
    # (relabelled with the side around them, meshparam.apps.hollow._absorb_pockets) move it by their share,
    # which on fTetWild's tets varies from run to run (seen: 3e-7 and 4e-6)
    assert abs(out["capacity"] - 0.63) <= 1e-4
    # the inner wall crosses nothing; fTetWild's boundary (the outer surface, kept as it is) may touch
    # itself in thin parts now and then, and those faces are counted apart
    assert out["self_intersecting_faces"] == out["self_intersecting_faces_outer"] == _boundary_crossings(ms, chain)
    assert out["closed"] and out["components"] == 2  # outer + inner wall
    assert 0 < out["min_thickness"] <= out["thickness"]["median"]
    mesh = ms.current_mesh()
    assert mesh.selected_face_number() == 0, "the self-intersection selection is cleared"
    assert surface_topology(*store.mesh_arrays(mesh))["closed"]
    # the shell's volume is what the capacity measured leaves (the capacity itself moves by the pockets' share)
    assert ms.get_geometric_measures()["mesh_volume"] == pytest.approx((1 - out["capacity"]) * chain["volume"],
                                                                       rel=1e-6)
    assert store.tet_mesh(ms) is None and out["n_tets"] > 0  # a printable surface, no tets attached


def test_hollow_shell_by_thickness(chain):
    ms = chain["ms"]
    ms.set_current_mesh(chain["solid"])
    out = filters.apply(ms, "generate_hollow_shell", thickness=pymeshlab.PercentageValue(1.0),
                        check_self_intersections=False)
    diagonal = ms.mesh(chain["solid"]).bounding_box().diagonal()
    assert out["sized_by"] == "thickness" and out["ball_map"] == "computed"
    assert out["requested_thickness"] == pytest.approx(0.01 * diagonal, rel=1e-12)
    assert out["min_thickness"] >= out["requested_thickness"] and out["self_intersecting_faces"] is None
    assert 0 < out["capacity"] < 1 and out["closed"]


@pytest.mark.parametrize("name, params, parameter, message", [
    ("generate_splitting_by_equal_volume", {"parts": 0}, "parts", r"0 is out of range \[1, 1000\]"),
    ("generate_splitting_by_equal_volume", {"parts": 3}, "parts", r"got 3: expected 8 for scheme 'octants'"),
    ("generate_splitting_by_equal_volume", {"scheme": "cubes"}, "scheme",
     r"must be one of 'octants', 'slabs', 'sectors', got 'cubes'"),
    ("generate_splitting_by_equal_volume", {"axis": "w"}, "axis", r"must be one of 'x', 'y', 'z'"),
    ("generate_hollow_shell", {"capacity": 1.5}, "capacity", r"1.5 is out of range \(0, 1\)"),
    ("generate_hollow_shell", {"capacity": 0.0}, "capacity", r"out of range \(0, 1\)"),
    ("generate_hollow_shell", {"thickness": pymeshlab.PureValue(0.0)}, "thickness", r"must be a positive length"),
    ("generate_hollow_shell", {"thickness": pymeshlab.PercentageValue(60.0)}, "thickness",
     r"got PercentageValue\(60\) \([0-9.]+ in the mesh's units\): expected at most"),
    ("generate_hollow_shell", {"radius": 0.5}, "radius", r"no such parameter; valid parameters: capacity"),
])
def test_named_parameter_errors(chain, name, params, parameter, message):
    ms = chain["ms"]
    ms.set_current_mesh(chain["ball"])
    before = ms.mesh_number()
    with pytest.raises(FilterParameterError, match=message) as info:
        filters.apply(ms, name, **params)
    assert info.value.filter == name and info.value.parameter == parameter and info.value.exit_code == 2
    assert str(info.value).startswith(f"{name}: parameter {parameter!r}: ")
    assert ms.mesh_number() == before, "nothing added"


@pytest.mark.parametrize("name", APP_FILTERS)
def test_preconditions(name):
    ms = pymeshlab.MeshSet()
    with pytest.raises(FilterPreconditionError, match="the MeshSet holds no mesh"):
        filters.apply(ms, name)
    ms.create_sphere()  # a closed surface without tets
    with pytest.raises(FilterPreconditionError, match="no tet mesh is attached") as info:
        filters.apply(ms, name)
    assert info.value.filter == name and info.value.exit_code == 3 and ms.mesh_number() == 1


def test_shipped_print_ready_hollow_shell(tmp_path):
    need_pytetwild()
    assert "print_ready_hollow_shell" in filters.shipped_pipelines()
    reports = filters.run_pipeline("print_ready_hollow_shell", need(BUMPY), tmp_path)
    assert [r["filter"] for r in reports][-3:] == ["generate_tetrahedral_mesh",
                                                   "generate_ball_volume_preserving_parametrization",
                                                   "generate_hollow_shell"]
    shell = reports[-1]["outputs"]
    assert shell["self_intersecting_faces"] == shell["self_intersecting_faces_outer"]  # none on the inner wall
    assert shell["closed"] and abs(shell["capacity"] - 0.63) <= 1e-4  # pockets, as above
    V, F = read_surface(tmp_path / "shell.stl")
    assert surface_topology(V, F)["closed"] and len(F) == shell["n_faces"]
    assert not (tmp_path / "shell.mesh").exists()
    summary = json.loads((tmp_path / "pipeline_report.json").read_text())
    assert summary["ok"] and summary["outputs"]["mesh"].endswith("shell.stl")


def test_shipped_equal_volume_partition(tmp_path):
    from meshparam.solid.io import read_tet_mesh

    need_pytetwild()
    reports = filters.run_pipeline("equal_volume_partition", need(BUMPY), tmp_path)
    split = reports[-1]
    assert split["filter"] == "generate_splitting_by_equal_volume" and split["params"]["parts"] == 8
    out = split["outputs"]
    assert out["ball_map"] == "stored" and len(out["part_layers"]) == 8
    assert all(layer["closed"] for layer in out["part_layers"])
    assert sum(out["volumes_normalized"]) == pytest.approx(1.0, abs=1e-12) and out["volume_sd"] <= 1e-4
    Vs, Ts = read_tet_mesh(tmp_path / "solid.mesh")
    U, Tb = read_tet_mesh(tmp_path / "ball.mesh")
    np.testing.assert_array_equal(Tb, Ts)
    V, F = read_surface(tmp_path / "bumpy_sphere_2k_equal_volume_partition.ply")  # the last part, current
    assert len(F) == out["part_layers"][-1]["n_faces"] and surface_topology(V, F)["closed"]
    Vp, Tp = read_tet_mesh(tmp_path / "bumpy_sphere_2k_equal_volume_partition.mesh")
    assert tet_volumes(Vp, Tp).sum() == pytest.approx(out["volumes_normalized"][-1] * out["volume"], rel=1e-9)
    assert json.loads((tmp_path / "pipeline_report.json").read_text())["ok"]
    # every part written, with its tets: the parts tile the solid
    assert len(split["saved"]) == 8
    total = 0.0
    for k in range(8):
        Vk, Fk = read_surface(tmp_path / f"part_{k}.ply")
        assert surface_topology(Vk, Fk)["closed"]
        Vt, Tt = read_tet_mesh(tmp_path / f"part_{k}.mesh")
        total += tet_volumes(Vt, Tt).sum()
    assert total == pytest.approx(np.abs(tet_volumes(Vs, Ts)).sum(), rel=1e-9)


def _boundary_crossings(ms, chain) -> int:
    """Self-intersecting faces of the solid's own boundary surface, by pymeshlab."""
    V, T = store.tet_mesh(ms, chain["solid"])
    F = boundary_faces(T)
    used = np.unique(F)
    remap = np.full(len(V), -1)
    remap[used] = np.arange(used.size)
    probe = pymeshlab.MeshSet()
    probe.add_mesh(pymeshlab.Mesh(V[used], remap[F]))
    probe.compute_selection_by_self_intersections_per_face()
    return int(probe.current_mesh().selected_face_number())

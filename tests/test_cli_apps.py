"""``meshparam partition`` and ``meshparam hollow``: outputs, reports, exit codes, nothing half-written."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from conftest import MESHES, TET_MESHES, icosphere
from test_cli_ball import PNG_MAGIC, needs_pytetwild, needs_spot_tet

from meshparam.cli import main
from meshparam.cli.apps import surface_topology
from meshparam.solid.io import read_tet_mesh, write_tet_mesh
from meshparam.solid.laplacian import tet_volumes
from meshparam.surface.io import read_surface, write_surface

SPOT_TET = TET_MESHES / "spot_tet.mesh"


@pytest.fixture(scope="module")
def spot_partition(tmp_path_factory):
    """``meshparam partition spot_tet.mesh OUTDIR`` run once: (exit code, OUTDIR, stderr)."""
    folder = tmp_path_factory.mktemp("part") / "spot_parts"
    before = SPOT_TET.read_bytes()
    code = main(["partition", str(SPOT_TET), str(folder)])
    assert SPOT_TET.read_bytes() == before
    return code, folder


@needs_spot_tet
def test_partition_writes_eight_closed_parts_of_equal_volume(spot_partition):
    code, folder = spot_partition
    assert code == 0
    names = sorted(p.name for p in folder.iterdir())
    assert names == sorted(["ball.vtu", "report.json", "parts.png"] + [f"part_{k}.{e}" for k in range(8)
                                                                       for e in ("obj", "vtu")])
    data = json.loads((folder / "report.json").read_text())
    assert data["command"] == "partition" and data["parts"] == 8 and data["balanced"]
    assert data["volume_sd"] <= 1e-4
    assert data["volume_total_normalized"] == pytest.approx(1.0, abs=1e-9)
    V, T = read_tet_mesh(SPOT_TET)
    total = np.abs(tet_volumes(V, T)).sum()
    volumes = []
    for k in range(8):
        Vs, Fs = read_surface(folder / f"part_{k}.obj")
        top = surface_topology(Vs, Fs)
        assert top["closed"]
        Vt, Tt = read_tet_mesh(folder / f"part_{k}.vtu")
        assert (tet_volumes(Vt, Tt) > 0).all()
        volumes.append(tet_volumes(Vt, Tt).sum() / total)
        assert data["part_files"][k]["closed"]
    np.testing.assert_allclose(volumes, 1 / 8, atol=1e-9)
    assert (folder / "parts.png").read_bytes()[:8] == PNG_MAGIC
    # ParaView-ready: each part's tets carry its index, the ball map its point and cell fields
    import meshio

    for k in (0, 5):
        assert set(meshio.read(folder / f"part_{k}.vtu").cell_data["part"][0]) == {k}
    ball = meshio.read(folder / "ball.vtu")
    assert {"sigma", "inverted"} <= set(ball.cell_data) and "volume_ratio" in ball.point_data
    np.testing.assert_array_equal(ball.point_data["source_position"], V)


@needs_spot_tet
def test_partition_reuses_a_map_and_writes_other_formats(spot_partition, tmp_path, capsys):
    _, folder = spot_partition
    out = tmp_path / "slabs"
    argv = ["partition", str(SPOT_TET), str(out), "--map", str(folder / "ball.vtu"), "--scheme", "slabs",
            "--parts", "3", "--axis", "x", "--format", "stl", "--no-tets", "--no-picture", "--no-balance"]
    assert main(argv) == 0
    assert sorted(p.name for p in out.iterdir()) == ["ball.vtu", "part_0.stl", "part_1.stl", "part_2.stl",
                                                     "report.json"]
    data = json.loads((out / "report.json").read_text())
    assert not data["balanced"] and data["map"] is None and "map" not in data["seconds"]
    # the paper's plain cuts: equal in the ball, nearly equal in the solid
    assert np.abs(np.array(data["volumes_normalized"]) - 1 / 3).max() < 0.01
    assert "read the ball map" in capsys.readouterr().err


@needs_spot_tet
def test_hollow_writes_a_watertight_shell(spot_partition, tmp_path, capsys):
    _, folder = spot_partition
    out, cavity, tets = tmp_path / "shell.stl", tmp_path / "cavity.ply", tmp_path / "shell.vtu"
    report, picture = tmp_path / "h.json", tmp_path / "cut.png"
    argv = ["hollow", str(SPOT_TET), str(out), "--capacity", "0.63", "--map", str(folder / "ball.vtu"),
            "--cavity", str(cavity), "--shell-tets", str(tets), "--report", str(report), "--picture", str(picture)]
    assert main(argv) == 0
    Vs, Fs = read_surface(out)
    top = surface_topology(Vs, Fs)
    assert top["closed"] and top["components"] == 2
    data = json.loads(report.read_text())
    assert data["capacity"] == pytest.approx(0.63, abs=1e-9) and data["shell"]["closed"]
    assert 0 < data["min_thickness"] <= data["thickness"]["median"]
    Vt, Tt = read_tet_mesh(tets)
    V, T = read_tet_mesh(SPOT_TET)
    assert tet_volumes(Vt, Tt).sum() == pytest.approx(0.37 * np.abs(tet_volumes(V, T)).sum(), rel=1e-9)
    assert surface_topology(*read_surface(cavity))["components"] == 1
    assert picture.read_bytes()[:8] == PNG_MAGIC
    assert "capacity 0.630000" in capsys.readouterr().err


@needs_spot_tet
@pytest.mark.parametrize("argv", [
    ["partition", "{in}", "{tmp}/out", "--parts", "3"],                  # octants need 8
    ["partition", "{in}", "{tmp}/out", "--scheme", "slabs", "--parts", "0"],
    ["partition", "{in}", "{tmp}/out", "--edge-length", "0.1"],          # surface IN only
    ["hollow", "{in}", "{tmp}/shell.stl", "--capacity", "1.2"],
    ["hollow", "{in}", "{tmp}/shell.stl", "--capacity", "0"],
    ["hollow", "{in}", "{tmp}/shell.stl", "--thickness", "-1"],
    ["hollow", "{in}", "{tmp}/shell.stl", "--capacity", "0.5", "--thickness", "0.1"],
    ["hollow", "{in}", "{tmp}/shell.mesh"],                               # OUT must be a surface
    ["hollow", "{in}", "{tmp}/shell.stl", "--picture", "{tmp}/cut.jpg"],
    ["hollow", "{in}", "{in}"],
])
def test_usage_errors_exit_2_and_write_nothing(tmp_path, capsys, argv):
    src = tmp_path / "in" / SPOT_TET.name
    src.parent.mkdir()
    shutil.copy(SPOT_TET, src)
    argv = [a.format(**{"in": src, "tmp": tmp_path}) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("meshparam: error:") or "error" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in"]
    assert src.read_bytes() == SPOT_TET.read_bytes()


@needs_spot_tet
def test_a_map_with_other_rows_is_rejected_exit_3(tmp_path, capsys):
    wrong = tmp_path / "wrong.vtu"
    V, T = read_tet_mesh(SPOT_TET)
    write_tet_mesh(wrong, V[:, [1, 0, 2]], T[:, [1, 0, 2, 3]])
    assert main(["hollow", str(SPOT_TET), str(tmp_path / "s.stl"), "--map", str(wrong)]) == 3
    assert "map_rows" in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["wrong.vtu"]


def test_a_bad_surface_is_rejected_exit_3(tmp_path, capsys):
    bad = MESHES / "bad_fertility_genus4.off"
    if not bad.exists():
        pytest.skip("shared meshes not available")
    assert main(["hollow", str(bad), str(tmp_path / "s.stl")]) == 3
    assert "genus" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@needs_pytetwild
def test_partition_of_a_surface_tetrahedralizes_first(tmp_path, capsys):
    src = tmp_path / "ico.obj"
    write_surface(src, *icosphere(2))
    out = tmp_path / "parts"
    assert main(["partition", str(src), str(out), "--scheme", "sectors", "--parts", "3", "--no-picture"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert "solid.vtu" in names and "ball.vtu" in names
    data = json.loads((out / "report.json").read_text())
    assert data["input_kind"] == "surface" and data["tetrahedralization"] is not None
    np.testing.assert_allclose(data["volumes_normalized"], 1 / 3, atol=1e-9)


def test_the_ball_map_written_by_partition_serves_hollow_on_an_inward_solid(tmp_path):
    # every tet negatively oriented (consistent): ball.vtu keeps IN's tet rows, so --map accepts it
    from tetmeshes import ball_grid

    V, T = ball_grid(4)
    src = tmp_path / "inward.vtu"
    write_tet_mesh(src, V * np.array([2.0, 1.0, 0.5]), T[:, [0, 2, 1, 3]])
    assert main(["partition", str(src), str(tmp_path / "parts"), "-q", "--no-picture"]) == 0
    _, Tb = read_tet_mesh(tmp_path / "parts" / "ball.vtu")
    np.testing.assert_array_equal(Tb, T[:, [0, 2, 1, 3]])
    assert main(["hollow", str(src), str(tmp_path / "shell.stl"), "--map", str(tmp_path / "parts" / "ball.vtu"),
                 "-q"]) == 0
    assert surface_topology(*read_surface(tmp_path / "shell.stl"))["closed"]

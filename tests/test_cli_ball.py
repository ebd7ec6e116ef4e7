"""Tests of ``meshparam ball`` and ``meshparam tetrahedralize``: exit codes, rows kept, atomic outputs.

Contracts only (DESIGN.md section 1): the ball map's distortion and inverted-tet counts are not
asserted on, the algorithm is being changed.
"""
from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from conftest import MESHES, TET_MESHES, icosphere

import meshparam
from meshparam.cli import main
from meshparam.errors import BackendUnavailableError
from meshparam.geometry import signed_volume
from meshparam.solid.io import read_tet_mesh
from meshparam.solid.laplacian import tet_volumes
from meshparam.solid.validation import boundary_faces, validate_tet_mesh
from meshparam.surface.io import write_surface

SPOT_TET = TET_MESHES / "spot_tet.mesh"
BAD_SURFACE = MESHES / "bad_fertility_genus4.off"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
BALL_REPORT_KEYS = {"meshparam_version", "command", "input", "input_kind", "output", "solid", "n_vertices",
                    "n_tets", "n_boundary_vertices", "n_boundary_faces", "method", "solver", "seconds",
                    "iterations", "metrics", "map", "tetrahedralization"}
BALL_METRIC_KEYS = {"total_volume_distortion", "volume_ratio_mean", "volume_ratio_sd", "sigma_p5", "sigma_p50",
                    "sigma_p95", "inverted_tets", "bijective_percent", "boundary_radius_error_max",
                    "boundary_folded_faces"}
TET_REPORT_KEYS = {"meshparam_version", "command", "input", "output", "n_vertices", "n_tets",
                   "n_boundary_vertices", "n_boundary_faces", "volume", "min_dihedral_deg", "surface",
                   "volume_ratio", "edge_length", "edge_length_fraction", "epsilon", "seconds"}

needs_spot_tet = pytest.mark.skipif(not SPOT_TET.exists(), reason=f"shared tet mesh not found at {SPOT_TET}")


def _pytetwild_usable() -> bool:
    from meshparam.solid.tetrahedralize import import_pytetwild

    try:
        import_pytetwild()
    except BackendUnavailableError:
        return False
    return True


needs_pytetwild = pytest.mark.skipif(not _pytetwild_usable(), reason="pytetwild (fTetWild) not installed")


def check_ball_output(V, T, out: Path):
    """OUT has V's rows (mapped) and T's tets row for row, the boundary on the sphere, all in the ball."""
    U, S = read_tet_mesh(out)
    assert U.shape == V.shape
    np.testing.assert_array_equal(S, T)
    radius = np.linalg.norm(U, axis=1)
    bverts = np.unique(boundary_faces(T))
    np.testing.assert_allclose(radius[bverts], 1.0, rtol=0, atol=1e-9)
    assert radius.max() <= 1.0 + 1e-9
    return U


@pytest.fixture(scope="module")
def ico_obj(tmp_path_factory):
    """A closed unit icosphere (320 faces) written to OBJ."""
    path = tmp_path_factory.mktemp("ico") / "ico.obj"
    write_surface(path, *icosphere(2))
    return path


# --------------------------------------------------------------------------------------------------
# meshparam ball
# --------------------------------------------------------------------------------------------------
@needs_spot_tet
def test_ball_on_a_tet_mesh_keeps_rows(tmp_path, capsys):
    before = SPOT_TET.read_bytes()
    out, report, histogram = tmp_path / "spot_ball.mesh", tmp_path / "r.json", tmp_path / "sigma.png"
    assert main(["ball", str(SPOT_TET), str(out), "--report", str(report), "--histogram", str(histogram)]) == 0
    V, T = read_tet_mesh(SPOT_TET)
    check_ball_output(V, T, out)
    data = json.loads(report.read_text())
    assert BALL_REPORT_KEYS <= data.keys() and BALL_METRIC_KEYS <= data["metrics"].keys()
    assert data["command"] == "ball" and data["input_kind"] == "tet" and data["solid"] is None
    assert (data["n_vertices"], data["n_tets"]) == (len(V), len(T))
    assert data["n_boundary_faces"] == len(boundary_faces(T))
    assert data["n_boundary_vertices"] == np.unique(boundary_faces(T)).size
    assert {"read", "validate", "map", "write", "histogram", "total"} <= data["seconds"].keys()
    assert data["solver"] in ("cholmod", "scipy") and data["iterations"] >= 0
    assert data["meshparam_version"] == meshparam.__version__
    assert histogram.read_bytes()[:8] == PNG_MAGIC
    captured = capsys.readouterr()
    assert captured.out == ""
    for stage in ("reading", "validating", "mapping", "writing", "drawing", "done in"):
        assert stage in captured.err
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, report.name, histogram.name])
    assert SPOT_TET.read_bytes() == before


def test_a_map_with_inverted_tets_is_refused_unless_allowed(tmp_path, capsys, monkeypatch):
    """Exit 0 means a bijective map (issue 15's contract): inverted tets left after the untangling are
    exit 3 map_not_bijective with nothing written; --allow-inverted writes the map with a warning."""
    from tetmeshes import cube_grid

    import meshparam.maps.ball as ball_module
    from meshparam.solid.io import write_tet_mesh

    real = ball_module.ball_volume_preserving_map_result

    def leaves_two_inverted(*args, **kwargs):
        result = real(*args, **kwargs)
        result.metrics["inverted_tets"] = 2  # what the octopus solid's untangling leaves (12 there)
        return result

    monkeypatch.setattr(ball_module, "ball_volume_preserving_map_result", leaves_two_inverted)
    src = tmp_path / "cube.mesh"
    write_tet_mesh(src, *cube_grid(3))
    out = tmp_path / "out" / "ball.mesh"
    out.parent.mkdir()
    assert main(["ball", str(src), str(out), "-q"]) == 3
    err = capsys.readouterr().err
    assert "map_not_bijective" in err and "2 of 162 tets are inverted" in err and "cube.mesh" in err
    assert list(out.parent.iterdir()) == []
    assert main(["ball", str(src), str(out), "-q", "--allow-inverted"]) == 0
    assert "2 of 162 tets are inverted in the ball map" in capsys.readouterr().err
    assert [p.name for p in out.parent.iterdir()] == ["ball.mesh"]


@needs_pytetwild
def test_ball_on_a_surface_writes_the_solid(tmp_path, capsys, ico_obj):
    out = tmp_path / "ico_ball.vtu"
    solid = tmp_path / "ico_ball_solid.vtu"
    assert main(["ball", str(ico_obj), str(out), "--report", "-"]) == 0
    captured = capsys.readouterr()
    data = json.loads(captured.out)  # stdout holds only the report
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, solid.name])
    V, T = read_tet_mesh(solid)
    validate_tet_mesh(V, T, name=solid.name)
    assert (tet_volumes(V, T) > 0).all()
    check_ball_output(V, T, out)  # OUT has the solid's rows
    assert data["input_kind"] == "surface" and data["solid"] == str(solid)
    assert (data["n_vertices"], data["n_tets"]) == (len(V), len(T))
    assert TET_REPORT_KEYS - {"meshparam_version", "command", "input", "output", "seconds"} \
        <= data["tetrahedralization"].keys()
    assert "tetrahedralize" in data["seconds"]
    assert str(solid) in captured.err and "tetrahedralizing" in captured.err


@needs_spot_tet
@pytest.mark.parametrize("argv", [
    ["ball", "{in}", "{in}"],                                           # OUT is IN
    ["ball", "{in}", "{tmp}/out.obj"],                                  # OUT must be a tet mesh
    ["ball", "{in}", "{tmp}/out.mesh", "--histogram", "{tmp}/h.jpg"],   # histogram must be PNG
    ["ball", "{in}", "{tmp}/out.mesh", "--edge-length", "0.1"],         # surface IN only
    ["ball", "{in}", "{tmp}/out.mesh", "--report", "{in}"],             # report over IN
    ["ball", "{in}", "{tmp}/missing/out.mesh"],                         # no such folder
    ["ball", "{in}", "{tmp}/out.mesh", "--method", "quick"],            # argparse choice
    ["tetrahedralize", "{in}", "{tmp}/out.obj"],                        # OUT must be a tet mesh
    ["tetrahedralize", "{in}", "{tmp}/out.mesh", "--edge-length", "1", "--edge-length-fraction", "0.1"],
    ["tetrahedralize", "{in}", "{tmp}/out.mesh", "--edge-length-fraction", "2"],
    ["tetrahedralize", "{in}", "{tmp}/out.mesh", "--epsilon", "0"],
    ["tetrahedralize", "{in}", "{tmp}/out.mesh", "--max-faces", "2"],
])
def test_usage_errors_exit_2(tmp_path, capsys, argv):
    src = tmp_path / "in" / SPOT_TET.name
    src.parent.mkdir()
    shutil.copyfile(SPOT_TET, src)
    before = src.read_bytes()
    argv = [a.replace("{in}", str(src)).replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(argv) == 2
    assert "error" in capsys.readouterr().err
    assert src.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in"]
    assert [p.name for p in src.parent.iterdir()] == [src.name]


@pytest.mark.skipif(not BAD_SURFACE.exists(), reason=f"shared mesh not found at {BAD_SURFACE}")
@pytest.mark.parametrize("command", ["ball", "tetrahedralize"])
def test_surface_with_a_defect_exit_3(tmp_path, capsys, command):
    if not _pytetwild_usable():
        pytest.skip("pytetwild (fTetWild) not installed: the backend is checked first (exit 4)")
    assert main([command, str(BAD_SURFACE), str(tmp_path / "out.mesh"), "--report", str(tmp_path / "r.json"),
                 "--quiet"]) == 3
    err = capsys.readouterr().err
    assert err.startswith(f"meshparam: error: {BAD_SURFACE.name}: genus") and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_missing_tet_input_exit_3(tmp_path, capsys):
    assert main(["ball", str(tmp_path / "nothere.mesh"), str(tmp_path / "out.mesh")]) == 3
    assert capsys.readouterr().err.startswith("meshparam: error: nothere.mesh")
    assert list(tmp_path.iterdir()) == []


def test_missing_pytetwild_exit_4(tmp_path, capsys, monkeypatch, ico_obj):
    monkeypatch.setitem(sys.modules, "pytetwild", None)  # import pytetwild now fails
    assert main(["tetrahedralize", str(ico_obj), str(tmp_path / "out.mesh")]) == 4
    assert "pip install pytetwild" in capsys.readouterr().err
    assert main(["ball", str(ico_obj), str(tmp_path / "out.mesh")]) == 4
    assert list(tmp_path.iterdir()) == []


@needs_spot_tet
def test_histogram_without_matplotlib_exit_4(tmp_path, capsys, monkeypatch):
    import meshparam.render

    monkeypatch.setattr(meshparam.render, "matplotlib_available", lambda: False)
    assert main(["ball", str(SPOT_TET), str(tmp_path / "o.mesh"), "--histogram", str(tmp_path / "h.png")]) == 4
    assert "matplotlib" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------------
# meshparam tetrahedralize
# --------------------------------------------------------------------------------------------------
@needs_pytetwild
@pytest.mark.parametrize("ext", [".mesh", ".msh"])
def test_tetrahedralize_an_icosphere(tmp_path, capsys, ico_obj, ext):
    out, report = tmp_path / f"ico{ext}", tmp_path / "r.json"
    assert main(["tetrahedralize", str(ico_obj), str(out), "--edge-length-fraction", "0.1",
                 "--report", str(report)]) == 0
    V, T = read_tet_mesh(out)
    info = validate_tet_mesh(V, T, name=out.name)
    assert info.flipped_tets == 0 and (tet_volumes(V, T) > 0).all()  # written positively oriented
    enclosed = signed_volume(*icosphere(2))
    assert abs(info.volume / enclosed - 1.0) < 0.05
    data = json.loads(report.read_text())
    assert TET_REPORT_KEYS <= data.keys()
    assert (data["n_vertices"], data["n_tets"]) == (len(V), len(T))
    assert data["surface"]["n_faces"] == 320 and data["surface"]["volume"] == pytest.approx(enclosed)
    assert data["volume_ratio"] == pytest.approx(info.volume / enclosed)
    assert data["edge_length_fraction"] == pytest.approx(0.1) and data["epsilon"] == pytest.approx(1e-3)
    assert {"read", "validate", "tetrahedralize", "write", "total"} <= data["seconds"].keys()
    err = capsys.readouterr().err
    assert "tetrahedralizing" in err and "tetrahedralized" in err and "done in" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, report.name])


@needs_pytetwild
def test_tetrahedralize_function_orients_and_compacts(tmp_path, monkeypatch):
    """Inward-facing input too: positive tets, every vertex used, one genus-0 boundary; no stray files."""
    from meshparam.solid.tetrahedralize import tetrahedralize

    monkeypatch.chdir(tmp_path)  # fTetWild writes __tracked_surface.stl into the working directory
    V, F = icosphere(2)
    Vt, Tt = tetrahedralize(V, F[:, ::-1], edge_length_fraction=0.1, name="ico")
    assert list(tmp_path.iterdir()) == [] and Path.cwd() == tmp_path
    assert Vt.dtype == np.float64 and Tt.dtype == np.int64 and Tt.shape[1] == 4
    assert (tet_volumes(Vt, Tt) > 0).all()
    assert np.unique(Tt).size == len(Vt)
    info = validate_tet_mesh(Vt, Tt)
    assert info.boundary_components == 1 and info.boundary_genus == 0
    assert np.linalg.norm(Vt, axis=1).max() < 1.0 + 2e-3 * np.sqrt(12)  # inside the envelope


@needs_pytetwild
@pytest.mark.parametrize("death", ["os.kill(os.getpid(), signal.SIGSEGV)", "sys.exit(7)"])
def test_a_crash_of_ftetwild_is_a_named_rejection(tmp_path, monkeypatch, capsys, ico_obj, death):
    """fTetWild segfaults on some spiked surfaces (a fuzz mutant of bumpy_sphere_2k): it runs in a child
    process, so the caller gets exit 3 naming the surface and how fTetWild ended, and nothing is written."""
    import meshparam.solid.tetrahedralize as mt

    (tmp_path / "crashing_child.py").write_text(f"import os, signal, sys\n{death}\n")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    monkeypatch.setattr(mt, "_CHILD_MODULE", "crashing_child")
    out = tmp_path / "out" / "ball.mesh"
    out.parent.mkdir()
    assert main(["ball", str(ico_obj), str(out), "-q"]) == 3
    err = capsys.readouterr().err
    assert "tetrahedralization_failed" in err and ico_obj.name in err
    assert ("SIGSEGV" in err) if "SIG" in death else ("exit 7" in err)
    assert list(out.parent.iterdir()) == []


@needs_pytetwild
def test_ftetwild_past_its_time_limit_is_a_named_rejection(tmp_path, monkeypatch, capsys, ico_obj):
    """A self-intersecting spot mutant kept fTetWild busy for minutes: past MESHPARAM_FTETWILD_TIMEOUT the
    child is killed and the caller gets exit 3 naming the limit, with nothing written."""
    import time

    import meshparam.solid.tetrahedralize as mt

    (tmp_path / "slow_child.py").write_text("import time\ntime.sleep(60)\n")
    monkeypatch.setenv("PYTHONPATH", str(tmp_path))
    monkeypatch.setenv("MESHPARAM_FTETWILD_TIMEOUT", "1.5")
    monkeypatch.setattr(mt, "_CHILD_MODULE", "slow_child")
    out = tmp_path / "out" / "ball.mesh"
    out.parent.mkdir()
    t = time.perf_counter()
    assert main(["ball", str(ico_obj), str(out), "-q"]) == 3
    assert time.perf_counter() - t < 30
    err = capsys.readouterr().err
    assert "tetrahedralization_failed" in err and "did not finish within 1.5 s" in err
    assert list(out.parent.iterdir()) == []
    monkeypatch.setenv("MESHPARAM_FTETWILD_TIMEOUT", "soon")
    assert main(["ball", str(ico_obj), str(out), "-q"]) == 2
    assert "MESHPARAM_FTETWILD_TIMEOUT" in capsys.readouterr().err


def test_tetrahedralize_rejects_bad_options():
    from meshparam.errors import MeshParamError
    from meshparam.solid.tetrahedralize import tetrahedralize

    V, F = icosphere(1)
    for kwargs in ({"edge_length": -1.0}, {"edge_length_fraction": 0.0}, {"epsilon": 1.5}):
        with pytest.raises(MeshParamError, match=next(iter(kwargs))):
            tetrahedralize(V, F, **kwargs)


@needs_pytetwild
def test_tetrahedralize_decimates_large_inputs(caplog):
    from meshparam.solid.tetrahedralize import tetrahedralize

    V, F = icosphere(3)  # 1280 faces
    with caplog.at_level("INFO", logger="meshparam.solid.tetrahedralize"):
        Vt, Tt = tetrahedralize(V, F, edge_length_fraction=0.1, max_faces=400, name="ico")
    assert "decimated ico from 1280 to" in caplog.text
    info = validate_tet_mesh(Vt, Tt)
    assert abs(info.volume / signed_volume(V, F) - 1.0) < 0.05


def test_tiny_detached_pieces_are_dropped():
    from tetmeshes import cube_grid

    from meshparam.solid.tetrahedralize import _drop_small_pieces

    V, T = cube_grid(3)  # 162 tets of volume 1/162
    tiny = np.array([[0, 0, 5.0], [1e-2, 0, 5], [0, 1e-2, 5], [0, 0, 5.01]])
    V2 = np.vstack([V, tiny])
    T2 = np.vstack([T, len(V) + np.arange(4)[None, :]])
    vol = np.abs(tet_volumes(V2, T2))
    np.testing.assert_array_equal(_drop_small_pieces(T2, vol, "cube"), T)
    big = np.vstack([V, V + [0, 0, 5.0]])  # a second cube of the same volume stays (validation rejects it)
    T3 = np.vstack([T, T + len(V)])
    assert len(_drop_small_pieces(T3, np.abs(tet_volumes(big, T3)), "cubes")) == len(T3)

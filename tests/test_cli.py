"""Tests of the ``meshparam`` command line: exit codes, same rows in and out, atomic outputs, reports."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from importlib.resources import files
from pathlib import Path

import numpy as np
import pytest
from conftest import MESHES, needs_meshes

import meshparam
from meshparam.cli import main
from meshparam.surface.io import read_surface, write_surface

REPO = Path(__file__).resolve().parents[1]
SPOT = Path(str(files("meshparam.data") / "spot.obj"))
KNIGHT = MESHES / "knight_1k.off"

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
REPORT_KEYS = {"meshparam_version", "input", "output", "n_vertices", "n_faces", "method", "algorithm",
               "solver", "seconds", "iterations", "repaired_faces", "metrics", "map"}
METRIC_KEYS = {"angle_distortion_mean_deg", "angle_distortion_sd_deg", "area_ratio_mean", "area_ratio_sd",
               "area_distortion", "folded_faces", "radius_error_max"}


def snapshot(path: Path):
    st = path.stat()
    return path.read_bytes(), st.st_mtime_ns, st.st_size


def check_sphere_output(src: Path, out: Path, *, radius_tol: float = 1e-9):
    V, F = read_surface(src)
    U, G = read_surface(out)
    assert U.shape == V.shape
    np.testing.assert_array_equal(G, F)  # the input's faces, row for row
    np.testing.assert_allclose(np.linalg.norm(U, axis=1), 1.0, rtol=0, atol=radius_tol)
    return V, F, U


def check_report(report: dict, src: Path, *, method: str):
    V, F = read_surface(src)
    assert REPORT_KEYS <= report.keys()
    assert METRIC_KEYS <= report["metrics"].keys()
    assert report["n_vertices"] == len(V) and report["n_faces"] == len(F)
    assert report["method"] == method
    assert report["meshparam_version"] == meshparam.__version__
    assert report["metrics"]["folded_faces"] == 0
    assert report["metrics"]["radius_error_max"] < 1e-9
    assert {"read", "validate", "map", "write", "total"} <= report["seconds"].keys()
    assert report["solver"] in ("cholmod", "scipy")
    assert report["iterations"] >= 0


# --------------------------------------------------------------------------------------------------
# success
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["conformal", "equiareal"])
@pytest.mark.parametrize("name", ["knight", "spot"])
def test_sphere_maps_and_reports(tmp_path, capsys, name, method):
    if name == "knight" and not MESHES.is_dir():
        pytest.skip(f"test meshes not found at {MESHES}")
    src = KNIGHT if name == "knight" else SPOT
    before = snapshot(src)
    out = tmp_path / f"{name}_{method}.obj"
    report = tmp_path / "report.json"
    assert main(["sphere", str(src), str(out), "--method", method, "--report", str(report)]) == 0
    check_sphere_output(src, out)
    check_report(json.loads(report.read_text()), src, method=method)
    assert snapshot(src) == before
    captured = capsys.readouterr()
    assert captured.out == ""
    for stage in ("reading", "validating", "mapping", "writing", "done in"):
        assert stage in captured.err
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, report.name])  # no temp files


@needs_meshes
@pytest.mark.parametrize("ext", [".off", ".ply"])
def test_output_format_follows_extension(tmp_path, ext):
    out = tmp_path / f"knight{ext}"
    assert main(["sphere", str(KNIGHT), str(out), "--quiet"]) == 0
    check_sphere_output(KNIGHT, out)


@needs_meshes
def test_stl_output_keeps_the_facets(tmp_path):
    """STL has float32 corners per facet and no vertex rows: the facets keep IN's order and corners."""
    ref, out = tmp_path / "knight.obj", tmp_path / "knight.stl"
    assert main(["sphere", str(KNIGHT), str(ref), "--quiet"]) == 0
    assert main(["sphere", str(KNIGHT), str(out), "--quiet"]) == 0
    U, F = read_surface(ref)
    W, G = read_surface(out)
    assert len(W) == len(U) and len(G) == len(F)
    np.testing.assert_allclose(W[G], U[F], rtol=0, atol=1e-6)
    stl_in = tmp_path / "in.stl"  # from STL to STL the rows read back match row for row
    write_surface(stl_in, *read_surface(KNIGHT))
    assert main(["sphere", str(stl_in), str(tmp_path / "again.stl"), "--quiet"]) == 0
    check_sphere_output(stl_in, tmp_path / "again.stl", radius_tol=1e-6)


def test_equiareal_paper_algorithm_and_picture(tmp_path, capsys):
    out, picture, report = tmp_path / "spot.ply", tmp_path / "spot.png", tmp_path / "r.json"
    code = main(["sphere", str(SPOT), str(out), "--method", "equiareal", "--algorithm", "paper",
                 "--picture", str(picture), "--report", str(report), "--quiet"])
    assert code == 0
    check_sphere_output(SPOT, out)
    assert picture.read_bytes()[:8] == PNG_MAGIC
    data = json.loads(report.read_text())
    assert data["algorithm"] == "paper" and "picture" in data["seconds"]
    assert capsys.readouterr().err == ""  # --quiet


@needs_meshes
def test_subprocess_report_to_stdout(tmp_path):
    out = tmp_path / "knight.ply"
    proc = subprocess.run([sys.executable, "-m", "meshparam", "sphere", str(KNIGHT), str(out), "--report", "-"],
                          capture_output=True, text=True, cwd=REPO, timeout=120)
    assert proc.returncode == 0, proc.stderr
    check_report(json.loads(proc.stdout), KNIGHT, method="conformal")  # stdout holds only the JSON
    check_sphere_output(KNIGHT, out)
    assert "reading" in proc.stderr and "done in" in proc.stderr


def test_version(capsys):
    assert main(["--version"]) == 0
    assert meshparam.__version__ in capsys.readouterr().out


def test_demo_writes_its_files(tmp_path, capsys):
    folder = tmp_path / "demo"
    assert main(["demo", "--out", str(folder)]) == 0
    names = {"spot_conformal.obj", "spot_equiareal.obj", "report.json", "spot.png"}
    assert {p.name for p in folder.iterdir()} == names
    for method in ("conformal", "equiareal"):
        check_sphere_output(SPOT, folder / f"spot_{method}.obj")
    reports = json.loads((folder / "report.json").read_text())["maps"]
    assert set(reports) == {"conformal", "equiareal"}
    for method, report in reports.items():
        check_report(report, SPOT, method=method)
    assert (folder / "spot.png").read_bytes()[:8] == PNG_MAGIC
    assert capsys.readouterr().out == ""


# --------------------------------------------------------------------------------------------------
# usage errors (exit 2)
# --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("spelling", ["same", "dotted", "symlink", "hardlink"])
def test_out_equal_to_in_is_refused(tmp_path, capsys, spelling):
    src = tmp_path / "spot.obj"
    shutil.copyfile(SPOT, src)
    before = snapshot(src)
    if spelling == "same":
        out = src
    elif spelling == "dotted":
        out = tmp_path / "." / ".." / tmp_path.name / "spot.obj"
    elif spelling == "symlink":
        out = tmp_path / "link.obj"
        out.symlink_to(src)
    else:
        out = tmp_path / "hard.obj"
        os.link(src, out)
    assert main(["sphere", str(src), str(out)]) == 2
    assert "input file" in capsys.readouterr().err
    assert snapshot(src) == before


def test_report_over_input_is_refused(tmp_path):
    src = tmp_path / "spot.obj"
    shutil.copyfile(SPOT, src)
    before = snapshot(src)
    assert main(["sphere", str(src), str(tmp_path / "out.obj"), "--report", str(src)]) == 2
    assert snapshot(src) == before
    assert not (tmp_path / "out.obj").exists()


@pytest.mark.parametrize("argv", [
    ["sphere", str(SPOT), "{tmp}/out.xyz"],                             # unknown OUT extension
    ["sphere", str(SPOT), "{tmp}/out"],                                 # no extension
    ["sphere", str(SPOT), "{tmp}/out.obj", "--picture", "{tmp}/p.jpg"],  # picture must be PNG
    ["sphere", str(SPOT), "{tmp}/out.obj", "--algorithm", "paper"],     # only for equiareal
    ["sphere", str(SPOT), "{tmp}/out.obj", "--method", "equiareal", "--best-angles"],  # only conformal
    ["sphere", str(SPOT), "{tmp}/missing/out.obj"],                     # no such output folder
    ["sphere", str(SPOT), "{tmp}/out.obj", "--method", "isometric"],    # argparse choice
    ["sphere", str(SPOT)],                                              # argparse: OUT missing
    ["frobnicate"],                                                     # unknown command
    [],                                                                 # no command
])
def test_usage_errors_exit_2(tmp_path, capsys, argv):
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(argv) == 2
    assert "error" in capsys.readouterr().err or not argv
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------------------------------
# rejected input (exit 3), missing backend (exit 4), bugs (exit 1)
# --------------------------------------------------------------------------------------------------
def test_missing_input_exit_3(tmp_path, capsys):
    assert main(["sphere", str(tmp_path / "nothere.obj"), str(tmp_path / "out.obj")]) == 3
    err = capsys.readouterr().err
    assert err.startswith("meshparam: error: nothere.obj") and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


@needs_meshes
@pytest.mark.parametrize("name, defect", [
    ("bad_fertility_genus4.off", "genus"),
    ("bad_cow_pinched_vertex.obj", "non_manifold_vertex"),
    ("bad_bunny_scan_holes.obj", "open_boundary"),
    ("bad_suzanne_multi_defect.obj", "non_triangle_faces"),
])
def test_bad_meshes_exit_3(tmp_path, capsys, name, defect):
    out = tmp_path / "out.obj"
    assert main(["sphere", str(MESHES / name), str(out), "--report", str(tmp_path / "r.json"), "--quiet"]) == 3
    err = capsys.readouterr().err
    assert err.startswith(f"meshparam: error: {name}: {defect}")
    assert "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # no output, no temporary file


def test_unavailable_solver_exit_4(tmp_path, capsys, monkeypatch):
    import meshparam.linalg.solvers

    monkeypatch.setattr(meshparam.linalg.solvers, "cholmod_available", lambda: False)
    assert main(["sphere", str(SPOT), str(tmp_path / "out.obj"), "--solver", "cholmod"]) == 4
    assert "scikit-sparse" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("debug", [False, True])
def test_unexpected_error_exit_1(tmp_path, capsys, monkeypatch, debug):
    def broken(*args, **kwargs):
        raise RuntimeError("boom")

    monkeypatch.setattr(meshparam, "spherical_conformal_map_result", broken)
    monkeypatch.delenv("MESHPARAM_DEBUG", raising=False)
    argv = ["sphere", str(SPOT), str(tmp_path / "out.obj"), "--quiet"] + (["--debug"] if debug else [])
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert "RuntimeError: boom" in err and "this is a bug" in err
    assert ("Traceback" in err) == debug
    assert list(tmp_path.iterdir()) == []


def test_sphere_image_of_a_mesh_maps_again(tmp_path, capsys):
    # the knight's own sphere image (faces down to 1e-13 area) as input: it maps, honouring the
    # contract (rows, radius, no fold), or it is refused with exit 3; never exit 1
    from meshparam import spherical_conformal_map
    from meshparam.surface.io import read_surface, write_surface

    V, F = read_surface(MESHES / "knight_1k.off")
    src = tmp_path / "knight_sphere.obj"
    write_surface(src, spherical_conformal_map(V, F), F)
    out = tmp_path / "out.obj"
    code = main(["sphere", str(src), str(out), "--quiet", "--report", "-"])
    assert code in (0, 3)
    if code == 0:
        rep = json.loads(capsys.readouterr().out)
        U, G = read_surface(out)
        assert np.array_equal(G, F) and np.abs(np.linalg.norm(U, axis=1) - 1).max() < 1e-9
        assert rep["metrics"]["folded_faces"] == 0
    else:
        assert not out.exists()


def test_failure_while_writing_leaves_nothing(tmp_path, monkeypatch):
    import meshparam.render

    def broken(*args, **kwargs):
        raise RuntimeError("picture failed")

    monkeypatch.setattr(meshparam.render, "render_sphere_map", broken)
    out = tmp_path / "out.obj"
    code = main(["sphere", str(SPOT), str(out), "--picture", str(tmp_path / "p.png"),
                 "--report", str(tmp_path / "r.json"), "--quiet"])
    assert code == 1
    assert list(tmp_path.iterdir()) == []  # the mesh, already staged, was discarded too


def test_best_angles_is_the_default(tmp_path, capsys):
    """--best-angles (intrinsic Delaunay Laplacian, Möbius of least angle distortion) is the default:
    the flag is accepted, changes nothing, and the report says best_angles either way."""
    reports = {}
    for flag in ([], ["--best-angles"]):
        out = tmp_path / f"spot{len(flag)}.obj"
        assert main(["sphere", str(SPOT), str(out), "--report", "-", "-q", *flag]) == 0
        reports[bool(flag)] = json.loads(capsys.readouterr().out)
        U, G = meshparam.surface.io.read_surface(out)
        assert np.abs(np.linalg.norm(U, axis=1) - 1).max() < 1e-9
    assert reports[True]["best_angles"] is True and reports[False]["best_angles"] is True
    assert reports[True]["metrics"]["folded_faces"] == 0
    assert (reports[True]["metrics"]["angle_distortion_mean_deg"]
            == reports[False]["metrics"]["angle_distortion_mean_deg"])

"""Whole maps through the OpenCL and NumPy backends agree (issue 4); the report names the backend."""
import numpy as np
import pytest
from conftest import load
from tetmeshes import shared_tet

import meshparam as mp
from meshparam.backends import opencl_available
from meshparam.maps.ball import ball_volume_preserving_map_result

needs_opencl = pytest.mark.skipif(not opencl_available(), reason="no OpenCL float64 device (install PoCL)")


@needs_opencl
@pytest.mark.parametrize("fn", [mp.spherical_conformal_map_result, mp.spherical_area_preserving_map_result])
def test_sphere_maps_agree_across_backends(fn):
    V, F = load("spot.obj")
    a = fn(V, F, backend="numpy")
    b = fn(V, F, backend="opencl")
    assert a.info["backend"]["backend"] == "numpy" and b.info["backend"]["backend"] == "opencl"
    assert np.abs(a.U - b.U).max() < 1e-9


@needs_opencl
@pytest.mark.parametrize("method", ["paper", "newton", "refined"])
def test_ball_map_agrees_across_backends(method):
    V, T = shared_tet("spot_tet.mesh")
    a = ball_volume_preserving_map_result(V, T, method=method, backend="numpy")
    b = ball_volume_preserving_map_result(V, T, method=method, backend="opencl")
    assert b.info["backend"]["backend"] == "opencl"
    if method == "refined":
        # the untangling and the L-BFGS (hundreds of line-searched steps each) turn the backends'
        # rounding differences into different paths to maps of the same quality
        Da, Db = (r.metrics["total_volume_distortion"] for r in (a, b))
        assert abs(Da - Db) < 0.05 * Da and b.metrics["inverted_tets"] == 0
    else:
        # the tet gather sums in a different order (agrees to 1e-16 of the largest entry); the Newton
        # steps amplify that to about 1e-9
        assert np.abs(a.U - b.U).max() < (1e-9 if method == "paper" else 1e-7)


def test_auto_picks_numpy_for_small_work(monkeypatch):
    monkeypatch.delenv("MESHPARAM_BACKEND", raising=False)
    V, F = load("knight_1k.off")
    res = mp.spherical_conformal_map_result(V, F)
    assert res.info["backend"]["backend"] == "numpy"


@needs_opencl
def test_cli_ball_backend_opencl_reports_the_device(tmp_path):
    import json

    from tetmeshes import TET_MESHES

    from meshparam.cli import main

    src = TET_MESHES / "spot_tet.mesh"
    if not src.exists():
        pytest.skip("shared tet meshes not available")
    rep = tmp_path / "r.json"
    assert main(["ball", str(src), str(tmp_path / "b.mesh"), "--backend", "opencl", "--report", str(rep), "-q"]) == 0
    report = json.loads(rep.read_text())
    assert report["map"]["backend"]["backend"] == "opencl"
    assert report["map"]["backend"]["float64"] is True


def test_cli_backend_opencl_without_device_exits_4(tmp_path, monkeypatch, capsys):
    from meshparam.cli import main

    monkeypatch.setenv("MESHPARAM_OPENCL_DEVICE", "no-such-device")
    V, F = load("knight_1k.off")
    from meshparam.surface.io import write_surface

    src = tmp_path / "k.obj"
    write_surface(src, V, F)
    out = tmp_path / "o.obj"
    assert main(["sphere", str(src), str(out), "--backend", "opencl", "-q"]) == 4
    assert not out.exists()
    assert "OpenCL" in capsys.readouterr().err

"""Output targets that cannot be written are refused before any work, and failures name OUT (issue 15, items 3, 7)."""
from __future__ import annotations

import errno
import json
import os

import numpy as np
import pytest
from tetmeshes import cube_grid

import meshparam.cli.sphere as cli_sphere
from meshparam.atomic import writable_folder_error
from meshparam.cli import main
from meshparam.solid.io import write_tet_mesh
from meshparam.surface.io import read_surface


@pytest.fixture
def surface():
    from conftest import MESHES

    src = MESHES / "knight_1k.off"
    if not src.exists():
        pytest.skip("knight_1k.off not available")
    return src


def _no_map(*args, **kwargs):
    raise AssertionError("the map ran before the output was checked")


@pytest.mark.parametrize("target", ["/proc/meshparam_out.off", "/proc/self/x/meshparam_out.off"])
def test_an_unwritable_out_is_a_usage_error_before_the_map(monkeypatch, capsys, surface, target):
    monkeypatch.setattr("meshparam.spherical_conformal_map_result", _no_map)
    assert main(["sphere", str(surface), target, "-q"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("meshparam: error: OUT") and repr(target) in err and len(err.strip().splitlines()) == 1


def test_a_read_only_folder_is_refused(tmp_path, monkeypatch, capsys, surface):
    folder = tmp_path / "ro"
    folder.mkdir()
    # permission bits do not stop root: make the probe fail as a read-only mount would
    real_open = os.open

    def read_only(path, flags, *args):
        if str(path).startswith(str(folder)) and flags & os.O_CREAT:
            raise OSError(errno.EROFS, "Read-only file system", str(path))
        return real_open(path, flags, *args)

    monkeypatch.setattr(os, "open", read_only)
    monkeypatch.setattr("meshparam.spherical_conformal_map_result", _no_map)
    assert main(["sphere", str(surface), str(folder / "o.ply"), "-q", "--report", str(tmp_path / "r.json")]) == 2
    assert "Read-only file system" in capsys.readouterr().err
    assert writable_folder_error(tmp_path) is None  # beside it, writing works


def test_report_and_partition_outdir_are_checked_too(tmp_path, capsys, surface):
    assert main(["sphere", str(surface), str(tmp_path / "o.ply"), "-q", "--report", "/proc/r.json"]) == 2
    assert "--report '/proc/r.json' cannot be written" in capsys.readouterr().err
    V, T = cube_grid(1)
    write_tet_mesh(tmp_path / "c.mesh", V, T)
    assert main(["partition", str(tmp_path / "c.mesh"), "/proc/parts", "-q"]) == 2
    assert main(["run", "repair_then_sphere_map", str(surface), "/proc/pipeline_out", "-q"]) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.mesh"]


def test_a_failed_write_names_out_not_a_temporary_file(tmp_path, monkeypatch, capsys, surface):
    out = tmp_path / "o.off"

    def full_disk(path, V, F, **kwargs):
        with open(path, "xb") as fh:
            fh.write(b"OFF\n")
        raise OSError(errno.ENOSPC, "No space left on device", str(path))

    monkeypatch.setattr(cli_sphere, "write_surface", full_disk)
    assert main(["sphere", str(surface), str(out), "-q"]) == 1
    err = capsys.readouterr().err
    assert f"cannot write {str(out)!r}: No space left on device" in err and ".tmp" not in err
    assert list(tmp_path.iterdir()) == []


def test_staged_outputs_are_written_under_one_temporary_name(tmp_path, monkeypatch, surface):
    renamed = []
    real_replace = os.replace

    def record(src, dst):
        renamed.append((os.path.basename(src), os.path.basename(dst)))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "replace", record)
    assert main(["sphere", str(surface), str(tmp_path / "o.off"), "-q"]) == 0
    assert len(renamed) == 1 and renamed[0][1] == "o.off"
    assert renamed[0][0].startswith(".o.") and renamed[0][0].count(".tmp") == 1, renamed


def test_stl_output_reports_its_float32_radius_error(tmp_path, capsys, surface):
    report = tmp_path / "r.json"
    assert main(["sphere", str(surface), str(tmp_path / "o.stl"), "-q", "--report", str(report)]) == 0
    err = capsys.readouterr().err
    assert "warning" in err and "float32" in err and "PLY" in err
    data = json.loads(report.read_text())
    assert 1e-9 < data["output_radius_error_max"] < 1e-6
    assert data["output_precision"] == "float32"
    U, _ = read_surface(tmp_path / "o.stl")
    assert np.abs(np.linalg.norm(U, axis=1) - 1).max() == pytest.approx(data["output_radius_error_max"], rel=0.5)
    assert main(["sphere", str(surface), str(tmp_path / "o.ply"), "-q", "--report", str(report)]) == 0
    data = json.loads(report.read_text())
    assert data["output_radius_error_max"] < 1e-15 and data["output_precision"] == "float64"
    assert "warning" not in capsys.readouterr().err


def test_an_atomic_write_failure_names_the_target(tmp_path, monkeypatch):
    from meshparam.atomic import write_atomic

    def fail(fh):
        raise OSError(errno.ENOSPC, "No space left on device", fh.name)

    with pytest.raises(OSError) as info:
        write_atomic(tmp_path / "o.off", fail)
    assert info.value.filename == str(tmp_path / "o.off")
    assert list(tmp_path.iterdir()) == []

"""The README's commands, run as written on small meshes: the README cannot drift from the code.

The shell lines of "Your own meshes" run in order in an empty folder holding ``my_mesh.obj`` and
``my_mesh.ply`` (an ellipsoid of radii 20-28: a 2-unit wall fits); each line's ``.venv/bin/meshparam``
is :func:`meshparam.cli.main`. The Python example of "Filter layer" runs on a small surface with holes under the example's file name.
"""
from __future__ import annotations

import re
import shlex
from pathlib import Path

import numpy as np
import pytest
from conftest import icosphere
from test_cli_ball import needs_pytetwild

from meshparam.cli import main
from meshparam.surface.io import read_surface, write_surface

README = Path(__file__).resolve().parents[1] / "README.md"


def _section(title: str) -> str:
    text = README.read_text(encoding="utf-8")
    start = text.index(f"## {title}")
    end = text.find("\n## ", start + 3)
    return text[start:end if end > 0 else None]


def _shell_lines(title: str) -> list[str]:
    lines = []
    for block in re.findall(r"```bash\n(.*?)```", _section(title), re.S):
        lines += [ln.strip() for ln in block.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    return lines


@needs_pytetwild
def test_your_own_meshes_commands_run_as_written(tmp_path, monkeypatch):
    pytest.importorskip("matplotlib")
    monkeypatch.chdir(tmp_path)
    V, F = icosphere(3)
    V = V * np.array([20.0, 28.0, 14.0])
    write_surface("my_mesh.obj", V, F)
    write_surface("my_mesh.ply", V, F)
    lines = _shell_lines("Your own meshes")
    assert len(lines) >= 8 and all(ln.startswith(".venv/bin/meshparam ") for ln in lines)
    for line in lines:
        argv = shlex.split(line.split("  #")[0])[1:]
        assert main(argv + ["-q"]) == 0, line
    # what the commands say they write
    U, G = read_surface("my_mesh_sphere.obj")
    np.testing.assert_array_equal(G, F)
    assert np.abs(np.linalg.norm(U, axis=1) - 1).max() < 1e-12
    assert Path("map.png").is_file() and Path("sigma.png").is_file() and Path("cut.png").is_file()
    assert Path("parts/ball.vtu").is_file() and Path("slabs/solid.vtu").is_file()
    assert len(list(Path("parts").glob("part_*.obj"))) == 8 and len(list(Path("slabs").glob("part_*.obj"))) == 5
    assert Path("shell.stl").is_file() and Path("shell.ply").is_file()


def test_filter_layer_example_runs_as_written(tmp_path, monkeypatch):
    pymeshlab = pytest.importorskip("pymeshlab")
    monkeypatch.chdir(tmp_path)
    # the example's file name, on a small scan with two holes (the shared 70K-face scan takes 45 s)
    V, F = icosphere(3)
    write_surface("bad_bunny_scan_holes.obj", V * np.array([1.0, 1.3, 0.8]), np.delete(F, [5, 700], axis=0))
    code = re.search(r"```python\n(.*?)```", _section("Filter layer (pymeshlab pipelines)"), re.S).group(1)
    from meshparam.filters import filter_names

    before = set(vars(pymeshlab.MeshSet))
    scope: dict = {}
    try:
        exec(compile(code, "README.md (filter layer)", "exec"), scope)
    finally:  # the example installs our filters on pymeshlab.MeshSet itself: undo it for the other tests
        for name in filter_names():
            if name not in before and name in vars(pymeshlab.MeshSet):
                delattr(pymeshlab.MeshSet, name)
    assert scope["out"]["metrics"]["folded_faces"] == 0
    ms = pymeshlab.MeshSet()
    ms.load_new_mesh("bunny_sphere.ply")
    assert ms.current_mesh().has_face_scalar()
    ms.load_new_mesh("bunny_textured.obj")
    assert ms.current_mesh().has_wedge_tex_coord()

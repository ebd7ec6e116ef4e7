"""No pipeline field writes outside OUTDIR (symlinks included); malformed pipeline files are exit 2 (issue 15, 4, 5)."""
from __future__ import annotations

import json
import os

import pytest

pytest.importorskip("pymeshlab")

from meshparam.filters.errors import PipelineError  # noqa: E402
from meshparam.filters.pipeline import inside, load_pipeline  # noqa: E402

from meshparam.cli import main  # noqa: E402

OFF_TEXT = "OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"
STEP = {"filter": "meshing_remove_duplicate_vertices", "native": True}

#: Names that lead out of a folder, one way or another.
ESCAPES = ["x/../../escape.obj", "../escape.obj", "/tmp/meshparam_escape_{tag}.obj", "..", ".", "sub/escape.obj",
           "x\\..\\..\\escape.obj", "escape\0.obj", ""]


def _snapshot(root):
    return {os.path.join(d, f) for d, _, files in os.walk(root) for f in files} | {
        os.path.join(d, x) for d, dirs, _ in os.walk(root) for x in dirs}


def _run(tmp_path, pipeline: dict, capsys):
    (tmp_path / "in").mkdir(exist_ok=True)
    src = tmp_path / "in" / "tet.off"
    src.write_text(OFF_TEXT)
    outdir = tmp_path / "out"
    outdir.mkdir(exist_ok=True)
    (outdir / "tet_x").mkdir(exist_ok=True)  # the folder the issue's 'x/../..' walked through
    file = tmp_path / "in" / "p.json"
    file.write_text(json.dumps(pipeline))
    before = _snapshot(tmp_path) - _snapshot(outdir)
    code = main(["run", str(file), str(src), str(outdir), "-q"])
    after = _snapshot(tmp_path) - _snapshot(outdir)
    err = capsys.readouterr().err
    return code, after - before, err


def _pipelines(escape):
    """One pipeline per field that becomes a path, each holding ``escape`` there."""
    yield "name", {"name": escape, "steps": [STEP]}
    yield "save", {"steps": [dict(STEP, save=escape)]}
    yield "save.mesh", {"steps": [dict(STEP, save={"mesh": escape})]}
    yield "save.tet_mesh", {"steps": [dict(STEP, save={"tet_mesh": escape})]}
    yield "save.new_layers", {"steps": [dict(STEP, save={"new_layers": escape + "{index}"})]}
    yield "output.mesh", {"steps": [STEP], "output": {"mesh": escape}}
    yield "output.tet_mesh", {"steps": [STEP], "output": {"tet_mesh": escape}}
    yield "filter", {"steps": [{"filter": escape, "native": True}]}
    yield "description", {"steps": [STEP], "description": escape}
    yield "comment", {"steps": [dict(STEP, comment=escape)], "comment": escape}


@pytest.mark.parametrize("escape", ESCAPES)
def test_no_pipeline_field_writes_outside_outdir(tmp_path, capsys, escape):
    escape = escape.replace("{tag}", tmp_path.name)
    absolute = escape.startswith("/")
    for field, pipeline in _pipelines(escape):
        code, created, err = _run(tmp_path, pipeline, capsys)
        assert code in (0, 2), (field, code, err)
        assert not created, (field, created)
        if absolute:
            assert not os.path.exists(escape), field
        if field == "save.new_layers" and escape in ("..", ".", ""):
            assert code == 0  # '..0', '.0' and '0' are plain names inside OUTDIR
        elif field not in ("description", "comment"):
            assert code == 2 and ("plain file name" in err or "not a native" in err), (field, err)
        assert not (tmp_path / "escape.obj").exists() and not (tmp_path / "name_escape.obj").exists()


def test_the_issue_name_escape_is_refused(tmp_path, capsys):
    code, created, err = _run(tmp_path, {"name": "x/../../name_escape", "steps": [STEP]}, capsys)
    assert code == 2 and "must be a plain file name" in err and not created


def test_a_symlink_in_outdir_that_leads_out_is_not_written_through(tmp_path, capsys):
    outside = tmp_path / "victim.obj"
    outside.write_text("precious\n")
    outdir = tmp_path / "out"
    outdir.mkdir()
    for link in ("final.obj", "pipeline_report.json", "step_01_meshing_remove_duplicate_vertices.json"):
        (outdir / link).unlink(missing_ok=True)
        for other in ("final.obj", "pipeline_report.json", "step_01_meshing_remove_duplicate_vertices.json"):
            if other != link and (outdir / other).is_symlink():
                (outdir / other).unlink()
        (outdir / link).symlink_to(outside)
        code, created, err = _run(tmp_path, {"steps": [STEP], "output": {"mesh": "final.obj"}}, capsys)
        assert code == 2 and "outside the output folder" in err, (link, err)
        assert outside.read_text() == "precious\n"
        assert not created


def test_inside_allows_plain_names_and_links_within(tmp_path):
    (tmp_path / "a.obj").write_text("")
    (tmp_path / "b.obj").symlink_to(tmp_path / "a.obj")
    assert inside(tmp_path, "a.obj") == tmp_path / "a.obj"
    assert inside(tmp_path, "b.obj") == tmp_path / "b.obj"
    for bad in ESCAPES:
        with pytest.raises(PipelineError):
            inside(tmp_path, bad.replace("{tag}", "x"))


@pytest.mark.parametrize("text, suffix", [("[" * 100_000 + "]" * 100_000, ".json"),
                                          ('{"a": ' * 100_000 + "1" + "}" * 100_000, ".json"),
                                          ("a = " + "[" * 100_000 + "]" * 100_000, ".toml")])
def test_a_deeply_nested_pipeline_is_not_valid(tmp_path, capsys, text, suffix):
    file = tmp_path / f"deep{suffix}"
    file.write_text(text)
    with pytest.raises(PipelineError, match="not valid (JSON|TOML)"):
        load_pipeline(file)
    src = tmp_path / "t.off"
    src.write_text(OFF_TEXT)
    assert main(["run", str(file), str(src), str(tmp_path / "out"), "-q"]) == 2
    err = capsys.readouterr().err
    assert "not valid" in err and file.name in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()

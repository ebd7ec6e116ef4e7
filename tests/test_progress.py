"""Progress of the long stages (meshparam.progress): silent by default, lines or tqdm bars when asked."""
from __future__ import annotations

import io

import numpy as np
from conftest import icosphere
from tetmeshes import ball_grid

from meshparam import ball_volume_preserving_map, spherical_area_preserving_map
from meshparam.cli import main
from meshparam.progress import advance, done, reporting, stage
from meshparam.surface.io import write_surface


def test_silent_unless_asked(capsys):
    with stage("work", total=3):
        advance()
    done("x", 1.0)
    V, T = ball_grid(5)
    ball_volume_preserving_map(V, T)
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err == ""


def test_lines_name_each_stage_with_its_count():
    out = io.StringIO()
    with reporting(out, bars=False):
        with stage("outer"):
            with stage("inner", total=5, unit="step"):
                for _ in range(3):
                    advance()
            done("timed", 0.5, "7 it")
    lines = out.getvalue().splitlines()
    assert lines[0].startswith("    inner: 3 steps, ")
    assert lines[1] == "    timed: 7 it, 0.50 s"
    assert lines[2].startswith("  outer, ") and lines[2].endswith(" s")


def test_ball_map_reports_its_stages():
    V, F = icosphere(2)
    out = io.StringIO()
    with reporting(out, bars=False):
        spherical_area_preserving_map(V * np.array([1.0, 1.5, 0.7]), F)
        Vb, T = ball_grid(6)
        ball_volume_preserving_map(Vb * np.array([1.0, 1.4, 0.8]), T)
    text = out.getvalue()
    for name in ("SEM iterations (Alg. 4.3)", "boundary map (SEM)", "harmonic map", "L-BFGS: "):
        assert name in text, name
    lbfgs = [ln for ln in text.splitlines() if "L-BFGS: " in ln][0]
    assert int(lbfgs.split("L-BFGS: ")[1].split()[0]) > 0  # the iterations were counted


def test_bars_on_a_terminal_stream():
    class Terminal(io.StringIO):
        def isatty(self):
            return True

    out = Terminal()
    with reporting(out):
        with stage("L-BFGS", total=10):
            for _ in range(10):
                advance()
    text = out.getvalue()
    assert "L-BFGS" in text and "10/10" in text


def test_cli_quiet_shows_no_stage(tmp_path, capsys):
    V, F = icosphere(2)
    write_surface(tmp_path / "e.obj", V * np.array([1.0, 1.3, 0.9]), F)
    assert main(["sphere", str(tmp_path / "e.obj"), str(tmp_path / "s.obj"), "--method", "equiareal", "-q"]) == 0
    assert "SEM iterations" not in capsys.readouterr().err
    assert main(["sphere", str(tmp_path / "e.obj"), str(tmp_path / "s2.obj"), "--method", "equiareal"]) == 0
    assert "SEM iterations (Alg. 4.3)" in capsys.readouterr().err


def test_ftetwild_ticks_once_per_optimisation_pass():
    import pytest

    from meshparam.errors import BackendUnavailableError
    from meshparam.solid.tetrahedralize import FTETWILD_MAX_PASSES, import_pytetwild, tetrahedralize

    try:
        import_pytetwild()
    except BackendUnavailableError:
        pytest.skip("pytetwild not installed")
    V, F = icosphere(3)
    out = io.StringIO()
    with reporting(out, bars=False):
        Vt, T = tetrahedralize(V, F, edge_length_fraction=0.2, epsilon=0.005)
    line = next(l for l in out.getvalue().splitlines() if "fTetWild" in l)
    passes = int(line.split(": ")[1].split(" pass")[0])  # "  fTetWild (a child process): 7 passes, 1.2 s"
    assert 1 <= passes <= FTETWILD_MAX_PASSES and len(T) > 0

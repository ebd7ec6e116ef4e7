"""Mutants of the dev meshes through ``meshparam sphere`` and ``meshparam ball`` (issue 15; tests/fuzzing.py).

The default run takes 1,000 mutants (about 40 s on the 2-core machine). Most are surfaces: a ball map of
an octopus mutant that stays valid costs about 7 s, so the default run takes the first 13 octopus mutants,
one of which (mutant 12) maps; ``-m fuzz`` runs the larger campaign (:data:`FUZZ_COUNTS`). Every mutant must keep the contract of :func:`fuzzing.check`; an
exit 1 is a failure unless its message is one of :data:`fuzzing.NUMERICS_EXIT_1` (the numerics' own
category, recorded and printed).
"""
from __future__ import annotations

import pytest
from conftest import MESHES, TET_MESHES
from fuzzing import campaign, failures, histogram

FILES = {"knight_1k.off": MESHES / "knight_1k.off", "bumpy_sphere_2k.off": MESHES / "bumpy_sphere_2k.off",
         "spot.obj": MESHES / "spot.obj", "octopus_low_tet.mesh": TET_MESHES / "octopus_low_tet.mesh"}
#: Mutants per file in the default run (1,000 in all) and under ``-m fuzz``.
DEFAULT_COUNTS = {"knight_1k.off": 427, "bumpy_sphere_2k.off": 400, "spot.obj": 160, "octopus_low_tet.mesh": 13}
FUZZ_COUNTS = {"knight_1k.off": 2000, "bumpy_sphere_2k.off": 2000, "spot.obj": 1500, "octopus_low_tet.mesh": 300}


#: Binary renditions of the dev meshes (written by meshparam from the text files), for the binary readers:
#: byte flips and truncations land in PLY records, STL facets, Gmsh/VTU/VTK arrays. Under ``-m fuzz`` only.
BINARY = {"knight_1k_binary.ply": "knight_1k.off", "knight_1k_binary.stl": "knight_1k.off",
          "octopus_low_tet_binary.msh": "octopus_low_tet.mesh", "octopus_low_tet_binary.vtu": "octopus_low_tet.mesh",
          "octopus_low_tet_binary.vtk": "octopus_low_tet.mesh"}
BINARY_COUNTS = {"knight_1k_binary.ply": 1500, "knight_1k_binary.stl": 1000, "octopus_low_tet_binary.msh": 60,
                 "octopus_low_tet_binary.vtu": 60, "octopus_low_tet_binary.vtk": 60}


def _binary_file(name, tmp_path):
    source = FILES[BINARY[name]]
    if not source.exists():
        pytest.skip(f"dev mesh {source} not available")
    path = tmp_path / name
    if path.suffix in (".ply", ".stl"):
        from meshparam.surface.io import read_surface, write_surface

        write_surface(path, *read_surface(source))
    else:
        from meshparam.solid.io import read_tet_mesh, write_tet_mesh

        write_tet_mesh(path, *read_tet_mesh(source))
    return path


def _campaign(name, count, tmp_path, *, job=None, options=()):
    path = FILES[name] if name in FILES else _binary_file(name, tmp_path)
    if not path.exists():
        pytest.skip(f"dev mesh {path} not available")
    outcomes = campaign([path], [count], tmp_path / "work", job=job, options=options)
    bad, known = failures(outcomes)
    slowest = max(outcomes, key=lambda o: o.seconds)
    print(f"\n{name}: {len(outcomes)} mutants in {sum(o.seconds for o in outcomes):.1f} s, {histogram(outcomes)}; "
          f"{len(known)} exit 1 of the numerics' known category; slowest {slowest.seconds:.1f} s "
          f"(mutant {slowest.index}, exit {slowest.code})")
    for o in known:
        print("  known:", o.describe())
    assert not bad, "\n".join(o.describe() for o in bad[:20])
    assert len(outcomes) == count
    return outcomes


@pytest.mark.parametrize("name", list(DEFAULT_COUNTS))
def test_mutants_keep_the_contract(name, tmp_path):
    _campaign(name, DEFAULT_COUNTS[name], tmp_path)


def test_the_default_run_has_a_thousand_mutants():
    assert sum(DEFAULT_COUNTS.values()) >= 1000


@pytest.mark.fuzz
@pytest.mark.parametrize("name", list(FUZZ_COUNTS))
def test_more_mutants_keep_the_contract(name, tmp_path):
    _campaign(name, FUZZ_COUNTS[name], tmp_path)


#: The same mutants through the equiareal map (SEM has fall-backs of its own: its starts, its descent).
EQUIAREAL_COUNTS = {"knight_1k.off": 600, "bumpy_sphere_2k.off": 500}


@pytest.mark.fuzz
@pytest.mark.parametrize("name", list(EQUIAREAL_COUNTS))
def test_more_mutants_through_the_equiareal_map_keep_the_contract(name, tmp_path):
    _campaign(name, EQUIAREAL_COUNTS[name], tmp_path, options=("--method", "equiareal"))


def test_mutants_are_reproducible_from_their_recipe_seed():
    from fuzzing import Source, mutate

    if not FILES["knight_1k.off"].exists():
        pytest.skip("knight_1k.off not available")
    source = Source.load(FILES["knight_1k.off"])
    first = [mutate(source, i) for i in range(50)]
    assert first == [mutate(source, i) for i in range(50)]
    kinds = " ".join(" ".join(recipe) for _, recipe in first)
    for word in ("delete", "duplicate", "swap", "number", "flip", "truncate"):
        assert word in kinds


@pytest.mark.fuzz
@pytest.mark.parametrize("name", list(BINARY_COUNTS))
def test_binary_mutants_keep_the_contract(name, tmp_path):
    _campaign(name, BINARY_COUNTS[name], tmp_path)


#: ``ball`` on a surface: the mutant is tetrahedralized (fTetWild, 3-5 s when it stays valid) and mapped.
#: Coarse tets keep each valid mutant to a few seconds; the contract is checked against the written solid.
BALL_OF_SURFACE = ("--edge-length-fraction", "0.1", "--epsilon", "0.005")


def test_surface_mutants_through_ball_keep_the_contract(tmp_path, monkeypatch):
    monkeypatch.setenv("MESHPARAM_FTETWILD_TIMEOUT", "60")  # a self-intersecting mutant can keep fTetWild busy
    outcomes = _campaign("bumpy_sphere_2k.off", 40, tmp_path, job="ball", options=BALL_OF_SURFACE)
    assert any(o.code == 0 for o in outcomes) and any(o.code == 3 for o in outcomes)


@pytest.mark.fuzz
@pytest.mark.parametrize("name", ["bumpy_sphere_2k.off", "spot.obj"])
def test_more_surface_mutants_through_ball_keep_the_contract(name, tmp_path, monkeypatch):
    monkeypatch.setenv("MESHPARAM_FTETWILD_TIMEOUT", "60")
    _campaign(name, 150, tmp_path, job="ball", options=BALL_OF_SURFACE)

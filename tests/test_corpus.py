"""The wider corpus (``../shared/meshes/corpus``) through the ``meshparam sphere`` command.

A quick smoke set runs by default; every surface runs under ``-m corpus``. Each case asserts the
contract (exit 0 with the same rows on the unit sphere and no folded face, or exit 3 naming why the
map cannot exist in double precision; never exit 1) and, for the conformal map, the mean angle
distortion against the better of FLASH and the authors' CEM where that peer is (nearly) fold-free
(``corpus/anchors.jsonl``; the criterion of ``benchmarks/bench_corpus.py``).
"""
from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import MESHES

from meshparam.cli import main
from meshparam.surface.io import read_surface
from meshparam.surface.metrics import sphere_distortion

CORPUS = MESHES / "corpus"
needs_corpus = pytest.mark.skipif(not CORPUS.is_dir(), reason=f"corpus not found at {CORPUS}")

#: small or hard cases, a few seconds in all: tiny and far off, inward-facing, limbs, a tube
SMOKE = ["sphere_coarse_1k.obj", "cubespikes_2k.obj", "blub_2k.obj", "human_man_tiny_far.obj",
         "blub_22k_reversed.obj", "small_intestine_20k.obj"]
#: conformal maps still above 1.02x the better peer (the robustness issue's table)
CONFORMAL_BEHIND = {"arm_17k.obj"}


def _all_surfaces():
    if not CORPUS.is_dir():
        return []
    return sorted(p.name for p in CORPUS.iterdir() if p.suffix in (".obj", ".off"))


def _best_peer_angle(mesh: str, faces: int):
    best = None
    path = CORPUS / "anchors.jsonl"
    for line in path.read_text().splitlines():
        rec = json.loads(line)
        if rec["mesh"] == mesh and rec["peer"] in ("flash", "yueh_cem") and rec.get("flips", 0) <= 0.005 * faces:
            best = rec["angle_mean_deg"] if best is None else min(best, rec["angle_mean_deg"])
    return best


def _check(tmp_path, capsys, mesh: str, method: str):
    src = CORPUS / mesh
    out = tmp_path / "out.ply"
    code = main(["sphere", str(src), str(out), "--method", method, "--report", "-", "-q"])
    captured = capsys.readouterr()
    assert code in (0, 3), captured.err
    if code == 3:
        assert not out.exists() and mesh in captured.err and "not representable" in captured.err
        return None
    V, F = read_surface(src)
    U, G = read_surface(out)
    assert np.array_equal(G, F) and U.shape == V.shape
    assert np.abs(np.linalg.norm(U, axis=1) - 1).max() < 1e-9
    m = sphere_distortion(V, F, U)  # measured afresh on what was written
    assert m["folded_faces"] == 0
    return m


@needs_corpus
@pytest.mark.parametrize("mesh", SMOKE)
def test_corpus_smoke_conformal(tmp_path, capsys, mesh):
    m = _check(tmp_path, capsys, mesh, "conformal")
    if m is None:
        assert mesh.startswith("small_intestine")  # the one tube of the set: exit 3 is its honest answer
        return
    V, F = read_surface(CORPUS / mesh)
    peer = _best_peer_angle(mesh, len(F))
    if peer is not None:
        assert m["angle_distortion_mean_deg"] <= 1.02 * peer


@needs_corpus
@pytest.mark.corpus
@pytest.mark.parametrize("mesh", _all_surfaces())
def test_corpus_conformal(tmp_path, capsys, mesh):
    m = _check(tmp_path, capsys, mesh, "conformal")
    if m is None:
        return
    V, F = read_surface(CORPUS / mesh)
    peer = _best_peer_angle(mesh, len(F))
    if peer is not None and mesh not in CONFORMAL_BEHIND:
        assert m["angle_distortion_mean_deg"] <= 1.02 * peer


@needs_corpus
@pytest.mark.corpus
@pytest.mark.parametrize("mesh", _all_surfaces())
def test_corpus_equiareal_contract(tmp_path, capsys, mesh):
    _check(tmp_path, capsys, mesh, "equiareal")


@needs_corpus
def test_equiareal_limbs_reach_the_authors_sd():
    # cactus_11k (three arms): the fold-free steps alone stalled at SD 0.73; with the published
    # iteration's global steps the map is at or below the authors' SEM (anchors.jsonl), fold-free
    import meshparam as mp

    V, F = read_surface(CORPUS / "cactus_11k.off")
    res = mp.spherical_area_preserving_map_result(V, F)
    peer = [json.loads(line) for line in (CORPUS / "anchors.jsonl").read_text().splitlines()]
    sem = next(r for r in peer if r["mesh"] == "cactus_11k.off" and r["peer"] == "yueh_sem")
    assert res.metrics["folded_faces"] == 0
    assert res.metrics["area_ratio_sd"] <= sem["area_ratio_sd"]

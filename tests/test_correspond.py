"""Correspondence through two sphere maps (meshparam.surface.correspond, ``meshparam correspond``)."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

from meshparam.cli import main
from meshparam.errors import MeshParamError
from meshparam.surface.correspond import correspond, landmark_mobius
from meshparam.surface.io import write_surface
from meshparam.surface.resample import icosphere

AXES = np.array([1.0, 1.6, 0.6])


def _rotation(seed):
    Q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return Q if np.linalg.det(Q) > 0 else -Q


def _bumpy(level=2):
    """A bumpy ellipsoid (no symmetry a rotation could confuse) and its radial sphere map."""
    U, F = icosphere(level)
    r = 1.0 + 0.15 * U[:, 0] * U[:, 1] + 0.1 * U[:, 2] ** 3
    return U * AXES * r[:, None], F, U


def test_a_surface_corresponds_to_itself():
    V, F, U = _bumpy()
    out = correspond(V, F, U, V, F, U)
    np.testing.assert_allclose(out["rotation"], np.eye(3), atol=1e-6)
    np.testing.assert_allclose(out["points"], V, atol=1e-6)
    assert out["rms"] < 1e-6


def test_a_turned_map_is_found_by_the_rotation():
    V, F, U = _bumpy()
    Q = _rotation(7)
    out = correspond(V, F, U, V, F, U @ Q.T)  # B's map is A's turned by Q
    np.testing.assert_allclose(out["rotation"], Q, atol=1e-6)
    np.testing.assert_allclose(out["points"], V, atol=1e-5)


def _mobius_on_sphere(P, a, b, c, d):
    z = (P[:, 0] + 1j * P[:, 1]) / (1.0 - P[:, 2])
    w = (a * z + b) / (c * z + d)
    r2 = np.abs(w) ** 2
    return np.column_stack([2 * w.real, 2 * w.imag, r2 - 1.0]) / (r2 + 1.0)[:, None]


def test_landmarks_map_onto_their_partners():
    V, F, U = _bumpy()
    Q = _rotation(8)
    U = U @ Q.T  # no vertex at the pole of the stereographic chart
    UB = _mobius_on_sphere(U, 1.3 + 0.2j, 0.1, -0.2j, 1.0)
    L = np.array([[3, 3], [60, 60], [150, 150]])
    out = correspond(V, F, U, V, F, UB, landmarks=L)
    assert out["alignment"] == "mobius"
    assert out["landmark_error"]["sphere_angle_max_rad"] < 1e-9
    assert out["landmark_error"]["distance_max"] < 1e-9
    np.testing.assert_allclose(out["points"], V, atol=1e-8)  # B's map is a Möbius image of A's: exact
    # more pairs than three: least squares, still exact for a Möbius image
    g, err = landmark_mobius(U[[1, 50, 99, 120, 160]], UB[[1, 50, 99, 120, 160]])
    assert err < 1e-9
    with pytest.raises(MeshParamError, match="at least 3"):
        landmark_mobius(U[:2], UB[:2])
    with pytest.raises(MeshParamError, match="repeated"):
        landmark_mobius(U[[0, 1, 2]], UB[[0, 1, 1]])
    # a point at the chart's pole maps to a finite point (the stereographic infinity handled)
    P, _ = icosphere(2)
    g, err = landmark_mobius(P[[0, 1, 2]], P[[0, 1, 2]])
    assert np.isfinite(g(P)).all() and err < 1e-9
    np.testing.assert_allclose(g(P), P, atol=1e-9)  # three fixed points: the identity


def test_cli_correspond(tmp_path, capsys):
    V, F, _ = _bumpy()
    write_surface(tmp_path / "a.obj", V, F)
    write_surface(tmp_path / "b.obj", V @ _rotation(9).T * 2.0, F)  # B: A turned and scaled in space
    (tmp_path / "lm.csv").write_text("a,b\n3,3\n60,60\n150,150\n")
    assert main(["correspond", str(tmp_path / "a.obj"), str(tmp_path / "b.obj"), str(tmp_path / "c.csv"),
                 "--landmarks", str(tmp_path / "lm.csv"), "--report", str(tmp_path / "r.json"), "-q"]) == 0
    rows = list(csv.DictReader(open(tmp_path / "c.csv")))
    assert len(rows) == len(V) and list(rows[0]) == ["vertex", "face", "b0", "b1", "b2", "x", "y", "z"]
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["alignment"] == "mobius" and report["landmark_error"]["distance_max"] < 1e-9
    B = V @ _rotation(9).T * 2.0
    for k in (3, 60, 150):  # the landmarks land on their partners
        np.testing.assert_allclose([float(rows[k][c]) for c in "xyz"], B[k], atol=1e-9)
    (tmp_path / "two.csv").write_text("0,0\n1,1\n")
    assert main(["correspond", str(tmp_path / "a.obj"), str(tmp_path / "b.obj"), str(tmp_path / "d.csv"),
                 "--landmarks", str(tmp_path / "two.csv"), "-q"]) == 2
    assert "at least 3" in capsys.readouterr().err
    assert not (tmp_path / "d.csv").exists()
    assert main(["correspond", str(tmp_path / "a.obj"), str(tmp_path / "b.obj"), str(tmp_path / "d.txt"), "-q"]) == 2
    (tmp_path / "rep.csv").write_text("0,5\n1,5\n2,7\n")  # a vertex of B twice
    assert main(["correspond", str(tmp_path / "a.obj"), str(tmp_path / "b.obj"), str(tmp_path / "d.csv"),
                 "--landmarks", str(tmp_path / "rep.csv"), "-q"]) == 2
    assert "twice" in capsys.readouterr().err
    before = (tmp_path / "b.obj").read_bytes()  # no output over an input
    assert main(["correspond", str(tmp_path / "a.obj"), str(tmp_path / "b.obj"), str(tmp_path / "d.csv"),
                 "--report", str(tmp_path / "b.obj"), "-q"]) == 2
    assert (tmp_path / "b.obj").read_bytes() == before

"""The NumPy text scanners (meshparam.surface.textscan) against the token-by-token readers they stand in front of.

Every text reader of meshparam.surface.io first tries its scanner and falls back to the exact token path; both
must give the same arrays, or the same named error, on every input.
"""
from __future__ import annotations

import contextlib
from pathlib import Path

import numpy as np
import pytest
from fuzzing import Source, mutate

from meshparam.errors import MeshParamError
from meshparam.surface import io as mio
from meshparam.surface import textscan
from meshparam.surface.formats import obj, off, ply, stl

MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"
_FAST = ((obj, "_read_obj_fast"), (off, "_read_off_fast"), (ply, "_ply_ascii_numbers"), (stl, "_stl_ascii_fast"))


@contextlib.contextmanager
def exact_path(monkeypatch):
    """The readers with their scanners switched off."""
    with monkeypatch.context() as m:
        for module, fn in _FAST:
            m.setattr(module, fn, lambda *a, **k: None)
        yield


def outcome(path: Path):
    try:
        V, F = mio.read_surface(path)
    except MeshParamError as exc:
        return type(exc).__name__, getattr(exc, "defect", None)
    return V, F


def assert_same(path: Path, monkeypatch):
    fast = outcome(path)
    with exact_path(monkeypatch):
        exact = outcome(path)
    if isinstance(exact[0], str):
        assert fast == exact, path.read_bytes()[:400]
    else:
        assert not isinstance(fast[0], str), (fast, path.read_bytes()[:400])
        np.testing.assert_array_equal(fast[0], exact[0])
        np.testing.assert_array_equal(fast[1], exact[1])
        assert fast[0].dtype == np.float64 and fast[1].dtype == np.int64


SAMPLES = {
    "plain.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\nf 1 4 2\nf 2 4 3\n",
    "rich.obj": (b"# comment\r\nmtllib C:\\models\\a.mtl\r\nv 0 0 0 1\r\nv 1 0 0 # trailing\r\nvt 0 0\r\n"
                 b"vn 0 0 1\r\nv 0 1 0 0.5 0.5 0.5\r\nv\t0 0 1\r\ng part\r\nf 1/1/1 2/1/1 3//1\r\n"
                 b"f -4 -2 -1\r\nf 1/1 4/1 2/1 # c\r\nf 2 4 3"),
    "interleaved.obj": b"v 0 0 0\nf 1 1 1\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 0 0 1\nf 1 -1 2\n",
    "quad.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 4 3\n",
    "short.obj": b"v 0 0 0\nv 1 0\nv 0 1 0\nf 1 2 3\n",
    "range.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 4\n",
    "zero.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 0 1 2\n",
    "word.obj": b"v 0 0 zero\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "float_index.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3.0\n",
    "huge_index.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 99999999999999999999999999999\n",
    "lead_slash.obj": b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 /3\n",
    "indented.obj": b"  v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "nan.obj": b"v nan 0 inf\nv 1e400 0 0\nv 0 1 -0\nf 1 2 3\n",
    "plain.off": b"OFF\n4 4 6\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 2 3\n3 0 3 1\n3 1 3 2\n",
    "comments.off": (b"# head\r\nOFF # x\r\n\r\n4 4\r\n# v\r\n0 0 0 255 0 0\r\n1 0 0\r\n  0 1 0\r\n0 0 1\r\n"
                     b"3 0 1 2 1 1 1\r\n3 0 2 3\r\n\r\n3 0 3 1\r\n3 1 3 2\r\n1 2\r\n"),
    "counts_first.off": b"4 2 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n3 0 2 3\n",
    "split_counts.off": b"OFF\n4\n1\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n",
    "truncated.off": b"OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 2\n",
    "quad.off": b"OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n",
    "short_face.off": b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1\n",
    "short_vertex.off": b"OFF\n3 1 0\n0 0 0\n1 0\n0 1 0\n3 0 1 2\n",
    "float_index.off": b"OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2.5\n",
    "huge_count.off": b"OFF\n3 1000000000000 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n",
    "ascii.ply": (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                  b"property float z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_indices\n"
                  b"end_header\n0 0 0 255\n1 0 0 0\n0 1 0 7\n3 0 1 2\n"),
    "tokens.ply": (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n"
                   b"property float z\nelement face 2\nproperty list uchar int vertex_indices\n"
                   b"property int flag\nend_header\n0 0 0 1 0 0 0 1 0\n3 0 1 2 9\n3 2 1 0 9\n"),
    "quad.ply": (b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\n"
                 b"property float z\nelement face 1\nproperty list uchar int vertex_indices\n"
                 b"end_header\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n"),
    "ascii.stl": (b"solid t\n facet normal 0 0 1\n  outer loop\n   vertex 0 0 0\n   vertex 1 0 0\n"
                  b"   vertex 0 1 0\n  endloop\n endfacet\nFACET NORMAL 0 0 1\nOUTER LOOP\n\tVERTEX 1 0 0\n"
                  b"VERTEX 1 1 0\nVERTEX 0 1 0\nENDLOOP\nENDFACET\nendsolid t\n"),
    "four.stl": (b"solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 0\nvertex 1 0 0\nvertex 0 1 0\n"
                 b"vertex 1 1 1\nendloop\nendfacet\nendsolid t\n"),
    "word.stl": (b"solid t\nfacet normal 0 0 1\nouter loop\nvertex 0 0 x\nvertex 1 0 0\nvertex 0 1 0\n"
                 b"endloop\nendfacet\nendsolid t\n"),
}


@pytest.mark.parametrize("name", sorted(SAMPLES))
def test_scanner_matches_the_exact_path(name, tmp_path, monkeypatch):
    path = tmp_path / name
    path.write_bytes(SAMPLES[name])
    assert_same(path, monkeypatch)


def test_scanner_reads_what_the_samples_hold(tmp_path):
    path = tmp_path / "rich.obj"
    path.write_bytes(SAMPLES["rich.obj"])
    V, F = mio.read_surface(path)
    np.testing.assert_array_equal(V, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    np.testing.assert_array_equal(F, [[0, 1, 2], [0, 2, 3], [0, 3, 1], [1, 3, 2]])
    path = tmp_path / "interleaved.obj"
    path.write_bytes(SAMPLES["interleaved.obj"])
    np.testing.assert_array_equal(mio.read_surface(path)[1], [[0, 0, 0], [0, 1, 2], [0, 3, 1]])


def test_numbers_reports_what_it_cannot_parse():
    buf = np.frombuffer(b"1 2 3\n4 x 6\n7 8 9\n", dtype=np.uint8)
    starts = textscan.line_starts(buf)
    counts, values = textscan.numbers(buf, starts[[0, 2]], starts[[1, 3]], np.float64)
    np.testing.assert_array_equal(counts, [3, 3])
    np.testing.assert_array_equal(values, [1, 2, 3, 7, 8, 9])
    assert textscan.numbers(buf, starts[:-1], starts[1:], np.float64) is None
    assert textscan.numbers(buf, starts[:1], starts[1:2], np.int64)[1].tolist() == [1, 2, 3]
    big = np.frombuffer(b"1 9223372036854775807\n", dtype=np.uint8)
    assert textscan.numbers(big, np.array([0]), np.array([len(big)]), np.int64) is None


def test_numbers_blocks_give_the_same_values(monkeypatch):
    rng = np.random.default_rng(0)
    values = rng.normal(size=(3000, 3))
    text = "".join("v %.17g %.17g %.17g # c\n" % tuple(r) for r in values).encode()
    buf = np.frombuffer(text, dtype=np.uint8)
    starts = textscan.line_starts(buf)
    monkeypatch.setattr(textscan, "BLOCK_BYTES", 997)  # many blocks, cut at odd places
    counts, got = textscan.numbers(buf, starts[:-1] + 1, starts[1:], np.float64, comment=True)
    assert (counts == 3).all()
    np.testing.assert_array_equal(got.reshape(-1, 3), values)


@pytest.mark.parametrize("extra", ["", "v 1 2 3 4\n", "v 1 2\n"])
def test_numbers_filled_in_place_match_the_joined_blocks(monkeypatch, extra):
    rng = np.random.default_rng(1)
    values = rng.normal(size=(2000, 3))
    rows = ["v %.17g %.17g %.17g\n" % tuple(r) for r in values]
    rows.insert(1000, extra)  # a row of 4 numbers overflows the in-place array, one of 2 leaves it short
    buf = np.frombuffer("".join(r for r in rows if r).encode(), dtype=np.uint8)
    starts = textscan.line_starts(buf)
    monkeypatch.setattr(textscan, "BLOCK_BYTES", 1009)
    monkeypatch.setattr(textscan, "LINE_BLOCK_BYTES", 4099)  # line ends found across many blocks
    assert starts.tolist() == textscan.line_starts(buf).tolist()
    plain = textscan.numbers(buf, starts[:-1] + 1, starts[1:], np.float64)
    filled = textscan.numbers(buf, starts[:-1] + 1, starts[1:], np.float64, per_span=3)
    np.testing.assert_array_equal(plain[0], filled[0])
    np.testing.assert_array_equal(plain[1], filled[1])
    assert len(filled[1]) == 3 * len(values) + len(extra.split()) - (1 if extra else 0)


def test_line_starts_and_keywords():
    buf = np.frombuffer(b"a\n\nvertex 1\n  VERTEX 2\nx vertex 3\nvertexx\nvertex", dtype=np.uint8)
    starts = textscan.line_starts(buf)
    assert starts.tolist() == [0, 2, 3, 12, 23, 34, 42, 48]
    assert textscan.keyword_at(buf, starts, b"vertex").tolist() == [3, 14, 42]


def _dev_text_meshes():
    out = sorted(p for p in MESHES.glob("*") if p.suffix in (".obj", ".off"))
    return out + sorted(p for p in (MESHES / "corpus").glob("*") if p.suffix in (".obj", ".off", ".ply"))


@pytest.mark.skipif(not MESHES.is_dir(), reason="../shared/meshes not present")
def test_scanner_matches_the_exact_path_on_the_dev_meshes(monkeypatch):
    paths = [p for p in _dev_text_meshes() if p.stat().st_size < 3_000_000]
    assert len(paths) >= 10
    for path in paths:
        assert_same(path, monkeypatch)


@pytest.mark.skipif(not MESHES.is_dir(), reason="../shared/meshes not present")
@pytest.mark.parametrize("mesh", ["knight_1k.off", "bumpy_sphere_2k.off", "spot.obj"])
def test_scanner_matches_the_exact_path_on_mutants(mesh, tmp_path, monkeypatch):
    source = Source.load(MESHES / mesh)
    for i in range(150):
        data, _ = mutate(source, i)
        path = tmp_path / f"m{i}{source.path.suffix}"
        path.write_bytes(data)
        assert_same(path, monkeypatch)


def _sphere_like(n=120):
    """A closed grid surface (a UV sphere) of about 2 n^2 faces."""
    t, p = np.meshgrid(np.linspace(0.1, np.pi - 0.1, n), np.linspace(0, 2 * np.pi, n, endpoint=False), indexing="ij")
    V = np.column_stack([np.sin(t).ravel() * np.cos(p).ravel(), np.sin(t).ravel() * np.sin(p).ravel(), np.cos(t).ravel()])
    i = np.arange(n - 1)[:, None] * n
    j = np.arange(n)[None, :]
    a, b, c, d = i + j, i + (j + 1) % n, i + n + j, i + n + (j + 1) % n
    F = np.concatenate([np.stack([a, c, b], -1).reshape(-1, 3), np.stack([b, c, d], -1).reshape(-1, 3)])
    return V, F


@pytest.mark.parametrize("fmt", ["obj", "off", "ascii.ply", "ascii.stl"])
def test_text_readers_hold_a_few_times_the_file(fmt, tmp_path):
    """Issue 15: reading never holds more than a few times the input's size (lists of strings held 18x)."""
    import tracemalloc

    V, F = _sphere_like(200)
    path = tmp_path / f"m.{fmt.split('.')[-1]}"
    if fmt in ("obj", "off"):
        mio.write_surface(path, V, F)
    elif fmt == "ascii.ply":
        body = "".join("%.17g %.17g %.17g\n" % tuple(v) for v in V) + "".join("3 %d %d %d\n" % tuple(f) for f in F)
        path.write_text(f"ply\nformat ascii 1.0\nelement vertex {len(V)}\nproperty double x\nproperty double y\n"
                        f"property double z\nelement face {len(F)}\nproperty list uchar int vertex_indices\n"
                        f"end_header\n{body}")
    else:
        facet = " facet normal 0 0 0\n  outer loop\n" + "   vertex %.17g %.17g %.17g\n" * 3 + "  endloop\n endfacet\n"
        path.write_text("solid m\n" + "".join(facet % tuple(V[f].ravel()) for f in F) + "endsolid m\n")
    size = path.stat().st_size
    tracemalloc.start()
    try:
        U, G = mio.read_surface(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert U.shape == V.shape and G.shape == F.shape
    np.testing.assert_allclose(U[G], V[F], atol=1e-15)
    print(f"{fmt}: peak {peak / size:.2f}x the file ({size / 2**20:.1f} MB)")
    assert peak < 4 * size + 8 * 2**20, f"{fmt}: peak {peak / 2**20:.1f} MB for a {size / 2**20:.1f} MB file"

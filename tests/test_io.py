"""Tests of meshparam.surface.io: row order kept, every format round-trips, errors name the file and defect."""
from __future__ import annotations

import os
import struct

import igl
import numpy as np
import pytest
from conftest import MESHES, needs_meshes

import meshparam.surface.io as mio
from meshparam.errors import MeshParamError, MeshReadError, MeshValidationError
from meshparam.surface.io import SURFACE_FORMATS, read_surface, write_surface


def octahedron():
    V = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], dtype=float)
    F = np.array([[0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4],
                  [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5]], dtype=np.int64)
    return V, F


def awkward_mesh(seed=0):
    """Random coordinates (not float32-representable), an unreferenced vertex, a duplicated position."""
    rng = np.random.default_rng(seed)
    V, F = octahedron()
    V = V + 1e-3 * rng.standard_normal(V.shape) + np.pi
    V = np.vstack([V, [[1e-300, -2.5e17, 0.1]], V[2:3]])  # row 6 unused, row 7 = copy of row 2
    F = F[rng.permutation(len(F))]
    F[F == 2] = 7  # use the copy: positions coincide but rows must not be merged
    F[0] = F[0][::-1].copy()
    return V, F


def write_text(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


# ---------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("ext", [".obj", ".off", ".ply"])
def test_round_trip_keeps_rows_exactly(tmp_path, ext):
    V, F = awkward_mesh()
    out = tmp_path / f"m{ext}"
    write_surface(out, V, F)
    V2, F2 = read_surface(out)
    assert V2.dtype == np.float64 and F2.dtype == np.int64
    assert V2.shape == V.shape and F2.shape == F.shape
    assert np.array_equal(V2, V)  # bit for bit, unreferenced and duplicate rows included
    assert np.array_equal(F2, F)


def test_round_trip_uppercase_extension(tmp_path):
    V, F = octahedron()
    out = tmp_path / "M.OBJ"
    write_surface(out, V, F)
    V2, F2 = read_surface(out)
    assert np.array_equal(V2, V) and np.array_equal(F2, F)


def test_stl_round_trip_equal_after_merging(tmp_path):
    V, F = octahedron()
    V = V * 0.5 + 0.25  # float32-representable
    out = tmp_path / "m.stl"
    write_surface(out, V, F)
    assert out.stat().st_size == 84 + 50 * len(F)
    V2, F2 = read_surface(out)
    assert V2.shape == V.shape and F2.shape == F.shape
    assert np.array_equal(V2[F2], V[F])  # same triangles, same corner order
    # rows rebuilt in order of first appearance in the facets
    first = np.unique(F.ravel(), return_index=True)[1]
    order = F.ravel()[np.sort(first)]
    assert np.array_equal(V2, V[order])


def test_stl_merges_coincident_corners_and_signed_zero(tmp_path):
    V, F = octahedron()
    V = np.vstack([V, [[-0.0, 1.0, 0.0]]])  # vertex 2 is (0, 1, 0): equal up to the sign of zero
    F[F == 2] = np.where(np.arange((F == 2).sum()) % 2 == 0, 2, 6)
    out = tmp_path / "m.stl"
    write_surface(out, V, F)
    V2, F2 = read_surface(out)
    assert len(V2) == 6  # vertex 6 duplicates vertex 2's position: merged on read
    assert np.array_equal(V2[F2], V[F])


def test_stl_ascii_read(tmp_path):
    V, F = octahedron()
    lines = ["solid test"]
    for tri in V[F]:
        lines += ["  facet normal 0 0 0", "    outer loop"]
        lines += [f"      vertex {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in tri]
        lines += ["    endloop", "  endfacet"]
    lines.append("endsolid test")
    V2, F2 = read_surface(write_text(tmp_path, "a.stl", "\n".join(lines) + "\n"))
    assert len(V2) == 6 and len(F2) == 8
    assert np.array_equal(V2[F2], V[F])


@needs_meshes
@pytest.mark.parametrize("ext", SURFACE_FORMATS)
def test_real_mesh_round_trip(tmp_path, ext):
    V, F = read_surface(MESHES / "knight_1k.off")
    write_surface(tmp_path / f"k{ext}", V, F)
    V2, F2 = read_surface(tmp_path / f"k{ext}")
    if ext == ".stl":
        assert V2.shape == V.shape  # no coincident vertices in this mesh
        np.testing.assert_allclose(V2[F2], V[F], rtol=1e-7)
    else:
        assert np.array_equal(V2, V) and np.array_equal(F2, F)


# ---------------------------------------------------------------------------- OBJ
def test_obj_vt_vn_slashes_negative_and_clutter(tmp_path):
    text = """# comment
mtllib m.mtl
o thing
v 0 0 0
v 1 0 0 1.0
vt 0 0
vn 0 0 1
v 0 1 0 0.5 0.5 0.5
g group1
usemtl red
s off
f 1/1/1 2/1/1 3/1/1
v 0 0 1
  f -4//1 -2//1 -3//1
f 1/1 4/1 2/1 # trailing comment
l 1 2
f\t2 4 3
"""
    V, F = read_surface(write_text(tmp_path, "t.obj", text))
    assert np.array_equal(V, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    assert np.array_equal(F, [[0, 1, 2], [0, 2, 1], [0, 3, 1], [1, 3, 2]])


def test_obj_negative_index_counts_from_vertices_defined_so_far(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\nv 5 5 5\nv 6 6 6\nf -5 -1 -2\n"
    V, F = read_surface(write_text(tmp_path, "n.obj", text))
    assert np.array_equal(F, [[0, 1, 2], [0, 4, 3]])


def test_obj_crlf(tmp_path):
    p = tmp_path / "c.obj"
    p.write_bytes(b"v 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\nf 1 2 3\r\n")
    V, F = read_surface(p)
    assert V.shape == (3, 3) and np.array_equal(F, [[0, 1, 2]])


def test_obj_quads_rejected_not_triangulated(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nf 1 2 5\nf 1 2 3 4\nf 2 3 5\nf 1/1 2/2 3/3 4/4 5/5\n"
    with pytest.raises(MeshValidationError) as info:
        read_surface(write_text(tmp_path, "quad.obj", text))
    err = info.value
    assert err.defect == "non_triangle_faces" and err.mesh == "quad.obj" and err.exit_code == 3
    assert "2 faces are not triangles (face 1 has 4 vertices)" in str(err)
    assert "triangulate" in str(err)


def test_obj_face_with_two_vertices_rejected(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 1 2\n"
    with pytest.raises(MeshValidationError, match=r"face 1 has 2 vertices") as info:
        read_surface(write_text(tmp_path, "short.obj", text))
    assert info.value.defect == "non_triangle_faces"


@pytest.mark.parametrize("bad, value", [("9", "9"), ("0", "0"), ("-7", "-7")])
def test_obj_index_out_of_range(tmp_path, bad, value):
    text = f"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 {bad} 3\n"
    with pytest.raises(MeshValidationError) as info:
        read_surface(write_text(tmp_path, "r.obj", text))
    assert info.value.defect == "index_out_of_range"
    assert f"face 1 has index {value}" in str(info.value) and "4 vertices" in str(info.value)


def test_obj_parse_failure_names_file_and_token(tmp_path):
    with pytest.raises(MeshReadError, match=r"p\.obj: unreadable: .*'abc'"):
        read_surface(write_text(tmp_path, "p.obj", "v 0 0 abc\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"))
    with pytest.raises(MeshReadError, match="fewer than 3 coordinates"):
        read_surface(write_text(tmp_path, "q.obj", "v 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"))
    with pytest.raises(MeshReadError, match="'x'"):
        read_surface(write_text(tmp_path, "s.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 x 3\n"))


@pytest.mark.parametrize("text, what", [("v 0 0 0\nv 1 0 0\n", "0 faces"), ("# nothing\n", "0 vertices")])
def test_obj_empty(tmp_path, text, what):
    with pytest.raises(MeshValidationError, match=what) as info:
        read_surface(write_text(tmp_path, "e.obj", text))
    assert info.value.defect == "empty" and info.value.mesh == "e.obj"


# ---------------------------------------------------------------------------- OFF
def test_off_variants_comments_and_colors(tmp_path):
    text = """COFF # header comment
# a comment line
4 4 6

0 0 0 255 0 0 255
1 0 0 0 255 0 255   # trailing comment
0 1 0 0 0 255 255
0 0 1 9 9 9 255
3 0 2 1
3 0 1 3 255 0 0
3 0 3 2
3  1 2 3
"""
    V, F = read_surface(write_text(tmp_path, "c.off", text))
    assert np.array_equal(V, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    assert np.array_equal(F, [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    V2, F2 = read_surface(write_text(tmp_path, "n.off", "NOFF 3 1 0\n0 0 0 0 0 1\n1 0 0 0 0 1\n0 1 0 0 0 1\n3 0 1 2\n"))
    assert np.array_equal(V2, [[0, 0, 0], [1, 0, 0], [0, 1, 0]]) and np.array_equal(F2, [[0, 1, 2]])


def test_off_errors(tmp_path):
    with pytest.raises(MeshReadError, match="declares 5 vertices"):
        read_surface(write_text(tmp_path, "t.off", "OFF\n5 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"))
    with pytest.raises(MeshValidationError, match="face 1 has 4 vertices") as info:
        read_surface(write_text(tmp_path, "q.off", "OFF\n4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n4 0 1 2 3\n"))
    assert info.value.defect == "non_triangle_faces"
    with pytest.raises(MeshValidationError, match="face 0 has index 3") as info:
        read_surface(write_text(tmp_path, "r.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 3\n"))
    assert info.value.defect == "index_out_of_range"
    with pytest.raises(MeshReadError, match="not an OFF file"):
        read_surface(write_text(tmp_path, "x.off", "PLY\n3 1 0\n"))


# ---------------------------------------------------------------------------- PLY
def test_ply_ascii_with_extra_properties(tmp_path):
    text = """ply
format ascii 1.0
comment made by hand
element vertex 4
property float x
property float y
property float z
property uchar red
element face 2
property list uchar int vertex_indices
property uchar flags
end_header
0 0 0 1
1 0 0 2
0 1 0 3
0 0 1 4
3 0 1 2 7
3 0 2 3 8
"""
    V, F = read_surface(write_text(tmp_path, "a.ply", text))
    assert np.array_equal(V, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    assert np.array_equal(F, [[0, 1, 2], [0, 2, 3]])


def _binary_ply(endian, V, faces):
    head = (f"ply\nformat binary_{'little' if endian == '<' else 'big'}_endian 1.0\n"
            f"element vertex {len(V)}\nproperty float x\nproperty float y\nproperty float z\n"
            f"element face {len(faces)}\nproperty list uchar uint vertex_index\nend_header\n").encode()
    body = np.asarray(V, dtype=endian + "f4").tobytes()
    for f in faces:
        body += struct.pack(f"{endian}B{len(f)}I", len(f), *f)
    return head + body


@pytest.mark.parametrize("endian", ["<", ">"])
def test_ply_binary_both_endians(tmp_path, endian):
    V, F = octahedron()
    p = tmp_path / "b.ply"
    p.write_bytes(_binary_ply(endian, V, F.tolist()))
    V2, F2 = read_surface(p)
    assert np.array_equal(V2, V) and np.array_equal(F2, F)


def test_ply_binary_quad_rejected_with_its_index(tmp_path):
    V, F = octahedron()
    faces = F.tolist()[:3] + [[0, 1, 2, 3]] + F.tolist()[3:]
    p = tmp_path / "q.ply"
    p.write_bytes(_binary_ply("<", V, faces))
    with pytest.raises(MeshValidationError, match=r"1 face is not a triangle \(face 3 has 4 vertices\)"):
        read_surface(p)


def test_ply_truncated(tmp_path):
    V, F = octahedron()
    p = tmp_path / "t.ply"
    p.write_bytes(_binary_ply("<", V, F.tolist())[:-7])
    with pytest.raises(MeshReadError, match="t.ply"):
        read_surface(p)


# ---------------------------------------------------------------------------- errors and atomic writes
def test_read_missing_file_and_unknown_extension(tmp_path):
    with pytest.raises(MeshReadError, match=r"nothere\.obj: unreadable: no such file"):
        read_surface(tmp_path / "nothere.obj")
    p = write_text(tmp_path, "m.xyz", "1 2 3\n")
    with pytest.raises(MeshReadError, match=r"unknown extension '\.xyz'; supported: \.obj, \.off, \.ply, \.stl"):
        read_surface(p)


def test_write_unknown_extension(tmp_path):
    V, F = octahedron()
    with pytest.raises(MeshParamError, match=r"'\.xyz'.*\.obj") as info:
        write_surface(tmp_path / "m.xyz", V, F)
    assert not isinstance(info.value, MeshValidationError)
    assert list(tmp_path.iterdir()) == []


def test_write_rejects_bad_arrays_without_output(tmp_path):
    V, F = octahedron()
    with pytest.raises(MeshParamError, match="indices"):
        write_surface(tmp_path / "m.obj", V, F + 3)
    with pytest.raises(MeshParamError, match=r"\(n, 3\)"):
        write_surface(tmp_path / "m.obj", V[:, :2], F)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("ext", SURFACE_FORMATS)
def test_atomic_write_leaves_only_the_output(tmp_path, ext):
    V, F = octahedron()
    write_surface(tmp_path / f"m{ext}", V, F)
    assert [p.name for p in tmp_path.iterdir()] == [f"m{ext}"]
    mode = (tmp_path / f"m{ext}").stat().st_mode & 0o777
    umask = os.umask(0)
    os.umask(umask)
    assert mode == 0o666 & ~umask  # an ordinary file, not a private temporary's 0600


def test_failed_write_leaves_nothing(tmp_path, monkeypatch):
    V, F = octahedron()

    def broken(fh, V, F):
        fh.write(b"v 1 2 3\npartial")
        raise RuntimeError("disk full")

    monkeypatch.setitem(mio._WRITERS, ".obj", broken)
    out = tmp_path / "out.obj"
    with pytest.raises(RuntimeError, match="disk full"):
        write_surface(out, V, F)
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []
    # an existing output is left untouched by a failed write
    out.write_text("old contents")
    with pytest.raises(RuntimeError):
        write_surface(out, V, F)
    assert out.read_text() == "old contents"
    assert [p.name for p in tmp_path.iterdir()] == ["out.obj"]


def test_write_into_missing_folder_fails_cleanly(tmp_path):
    V, F = octahedron()
    with pytest.raises(OSError):
        write_surface(tmp_path / "no" / "m.obj", V, F)
    assert list(tmp_path.iterdir()) == []


# ---------------------------------------------------------------------------- real meshes
@needs_meshes
@pytest.mark.parametrize("name", ["spot.obj", "knight_1k.off", "bad_bunny_scan_holes.obj", "fandisk.obj"])
def test_read_matches_libigl(name):
    V, F = read_surface(MESHES / name)
    Vi, Fi = igl.read_triangle_mesh(str(MESHES / name))
    assert np.array_equal(V, Vi) and np.array_equal(F, Fi)


@needs_meshes
def test_read_keeps_unreferenced_vertices():
    V, F = read_surface(MESHES / "bad_bunny_scan_holes.obj")
    assert V.shape == (35947, 3) and F.shape == (69451, 3)
    assert np.unique(F).size == 35947 - 1113


@needs_meshes
def test_read_100k_obj_matches_libigl():
    import igl

    V, F = read_surface(MESHES / "lion_100k.obj")
    assert V.shape == (50002, 3) and F.shape == (100000, 3)
    Vi, Fi = igl.read_triangle_mesh(str(MESHES / "lion_100k.obj"))
    assert np.array_equal(F, Fi) and np.allclose(V, Vi, rtol=0, atol=1e-12)


@needs_meshes
def test_suzanne_quads_rejected_at_read_time():
    with pytest.raises(MeshValidationError) as info:
        read_surface(MESHES / "bad_suzanne_multi_defect.obj")
    assert info.value.defect == "non_triangle_faces"
    assert info.value.mesh == "bad_suzanne_multi_defect.obj"
    assert "faces are not triangles (face 0 has 4 vertices)" in str(info.value)

"""Tests of meshparam.solid.io: every format round-trips rows exactly, errors name the file and defect."""
from __future__ import annotations

import numpy as np
import pytest
from tetmeshes import TET_MESHES, cube_grid, shared_tet

import meshparam.solid.io as tio
from meshparam.errors import MeshParamError, MeshReadError, MeshValidationError
from meshparam.solid.io import TET_FORMATS, read_tet_mesh, write_tet_mesh
from meshparam.solid.validation import boundary_faces


def awkward_tets(seed=0):
    """A cube grid with permuted tets, non-float32 coordinates and an unreferenced vertex (last row)."""
    rng = np.random.default_rng(seed)
    V, T = cube_grid(2)
    V = V + 1e-3 * rng.standard_normal(V.shape) + np.pi
    V = np.vstack([V, [[1e-300, -2.5e17, 0.1]]])
    T = T[rng.permutation(len(T))]
    return V, T


def leftovers(folder, keep):
    return sorted(p.name for p in folder.iterdir() if p.name not in keep)


@pytest.mark.parametrize("ext", TET_FORMATS)
@pytest.mark.parametrize("with_boundary", [False, True])
def test_round_trip_keeps_rows_exactly(tmp_path, ext, with_boundary):
    V, T = awkward_tets()
    out = tmp_path / f"m{ext}"
    write_tet_mesh(out, V, T, boundary_faces=boundary_faces(T) if with_boundary else None)
    V2, T2 = read_tet_mesh(out)
    assert V2.dtype == np.float64 and T2.dtype == np.int64
    assert V2.flags.c_contiguous and T2.flags.c_contiguous
    assert np.array_equal(V2, V)  # bit for bit, the unreferenced row included
    assert np.array_equal(T2, T)  # same tets, same order, same corner order
    assert leftovers(tmp_path, {out.name}) == []


@pytest.mark.parametrize("ext", [".MESH", ".Vtu"])
def test_round_trip_uppercase_extension(tmp_path, ext):
    V, T = cube_grid(1)
    out = tmp_path / f"m{ext}"
    write_tet_mesh(out, V, T)
    V2, T2 = read_tet_mesh(out)
    assert np.array_equal(V2, V) and np.array_equal(T2, T)


def test_medit_boundary_triangles_written_and_ignored_on_read(tmp_path):
    V, T = cube_grid(2)
    F = boundary_faces(T)
    out = tmp_path / "m.mesh"
    write_tet_mesh(out, V, T, boundary_faces=F)
    text = out.read_text()
    assert "MeshVersionFormatted 2" in text and f"Triangles\n{len(F)}\n" in text
    V2, T2 = read_tet_mesh(out)
    assert np.array_equal(T2, T)


def test_shared_meshes_read_in_double_precision():
    V, T = shared_tet("spot_tet.mesh")
    assert V.shape == (2304, 3) and T.shape == (8103, 4)
    assert V.dtype == np.float64 and T.dtype == np.int64
    # MeshVersionFormatted 1 (single precision): the ascii digits are kept, not float32-rounded
    first = (TET_MESHES / "spot_tet.mesh").read_text().split("Vertices")[1].split()[1:4]
    assert np.array_equal(V[0], np.array(first, dtype=np.float64))
    assert V[0, 0] != np.float64(np.float32(V[0, 0]))
    V, T = shared_tet("octopus_low_tet.mesh")
    assert V.shape == (452, 3) and T.shape == (1140, 4)
    assert T.min() == 0 and T.max() == 451  # 1-based file, 0-based arrays


def test_shared_mesh_round_trip_every_format(tmp_path):
    V, T = shared_tet("octopus_low_tet.mesh")
    for ext in TET_FORMATS:
        out = tmp_path / f"o{ext}"
        write_tet_mesh(out, V, T)
        V2, T2 = read_tet_mesh(out)
        assert np.array_equal(V2, V) and np.array_equal(T2, T), ext


# ---------------------------------------------------------------------------- read errors
def test_missing_file(tmp_path):
    with pytest.raises(MeshReadError, match="no such file") as err:
        read_tet_mesh(tmp_path / "nope.mesh")
    assert err.value.mesh == "nope.mesh" and err.value.defect == "unreadable"


def test_unknown_extension(tmp_path):
    p = tmp_path / "m.obj"
    p.write_text("v 0 0 0\n")
    with pytest.raises(MeshReadError, match=r"unknown extension '\.obj'.*\.mesh, \.msh, \.vtu, \.vtk"):
        read_tet_mesh(p)


@pytest.mark.parametrize("ext", TET_FORMATS)
def test_garbage_is_unreadable(tmp_path, ext):
    p = tmp_path / f"bad{ext}"
    p.write_bytes(b"\x00\x01 this is not a mesh \xff" * 10)
    with pytest.raises(MeshReadError) as err:
        read_tet_mesh(p)
    assert err.value.mesh == f"bad{ext}"


def test_directory_is_unreadable(tmp_path):
    d = tmp_path / "dir.mesh"
    d.mkdir()
    with pytest.raises(MeshReadError, match="not a readable file"):
        read_tet_mesh(d)


def test_surface_only_file_has_no_tetrahedra(tmp_path):
    p = tmp_path / "tri.mesh"
    p.write_text("MeshVersionFormatted 2\nDimension 3\nVertices\n3\n0 0 0 0\n1 0 0 0\n0 1 0 0\n"
                 "Triangles\n1\n1 2 3 0\nEnd\n")
    with pytest.raises(MeshValidationError, match="no tetrahedra.*triangle") as err:
        read_tet_mesh(p)
    assert err.value.defect == "no_tetrahedra"


def test_other_volume_cells_rejected(tmp_path):
    import meshio

    V, T = cube_grid(1)
    hexa = np.array([[0, 4, 6, 2, 1, 5, 7, 3]])
    p = tmp_path / "mixed.vtu"
    meshio.write(p, meshio.Mesh(V, [("tetra", T), ("hexahedron", hexa)]))
    with pytest.raises(MeshValidationError, match="hexahedron") as err:
        read_tet_mesh(p)
    assert err.value.defect == "non_tetrahedral_cells"


def test_lower_dimensional_cells_ignored(tmp_path):
    import meshio

    V, T = cube_grid(1)
    p = tmp_path / "mixed.vtk"
    cells = [("vertex", np.array([[0]])), ("line", np.array([[0, 1]])), ("tetra", T[:3]),
             ("triangle", np.array([[0, 1, 2]])), ("tetra", T[3:])]
    meshio.write(p, meshio.Mesh(V, cells))
    V2, T2 = read_tet_mesh(p)
    assert np.array_equal(T2, T)  # both tet blocks, in file order


def test_index_out_of_range_in_file(tmp_path):
    p = tmp_path / "oor.mesh"
    p.write_text("MeshVersionFormatted 2\nDimension 3\nVertices\n4\n0 0 0 0\n1 0 0 0\n0 1 0 0\n0 0 1 0\n"
                 "Tetrahedra\n1\n1 2 3 99 0\nEnd\n")
    with pytest.raises(MeshValidationError, match="index 98.*4 points") as err:
        read_tet_mesh(p)
    assert err.value.defect == "index_out_of_range"


# ---------------------------------------------------------------------------- write errors, atomicity
def test_write_rejects_bad_input_and_leaves_nothing(tmp_path):
    V, T = cube_grid(1)
    with pytest.raises(MeshParamError, match=r"cannot write extension '\.obj'"):
        write_tet_mesh(tmp_path / "m.obj", V, T)
    with pytest.raises(MeshParamError, match=r"T indices must lie in \[0, 7\]"):
        write_tet_mesh(tmp_path / "m.mesh", V, T + 1)
    with pytest.raises(MeshParamError, match=r"T must be an \(m, 4\) integer array"):
        write_tet_mesh(tmp_path / "m.mesh", V, T[:, :3])
    with pytest.raises(MeshParamError, match=r"boundary_faces must be an \(m, 3\)"):
        write_tet_mesh(tmp_path / "m.mesh", V, T, boundary_faces=T)
    with pytest.raises(MeshParamError, match=r"V must be a numeric \(n, 3\)"):
        write_tet_mesh(tmp_path / "m.mesh", V[:, :2], T)
    assert leftovers(tmp_path, set()) == []


def test_missing_folder_raises_oserror(tmp_path):
    V, T = cube_grid(1)
    with pytest.raises(OSError):
        write_tet_mesh(tmp_path / "no" / "m.vtu", V, T)
    assert leftovers(tmp_path, set()) == []


def test_failure_mid_write_keeps_old_file(tmp_path, monkeypatch):
    import meshio

    V, T = cube_grid(1)
    out = tmp_path / "m.mesh"
    write_tet_mesh(out, V, T)
    before = out.read_bytes()
    seen = []

    def broken(path, mesh, **kwargs):
        seen.append((str(path), kwargs.get("file_format")))
        with open(path, "w") as fh:
            fh.write("MeshVersionFormatted 2\nDimension 3\nVer")
        raise RuntimeError("disk full")

    monkeypatch.setattr(meshio, "write", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        write_tet_mesh(out, 2 * V, T)
    assert out.read_bytes() == before
    assert leftovers(tmp_path, {out.name}) == []
    # the temporary file sits in the same folder, ends in the same extension, format passed explicitly
    tmp, fmt = seen[0]
    assert tmp.startswith(str(tmp_path)) and tmp.endswith(".mesh") and fmt == "medit"


def test_write_never_over_partial_target(tmp_path):
    V, T = cube_grid(1)
    for ext in TET_FORMATS:
        out = tmp_path / f"m{ext}"
        write_tet_mesh(out, V, T)
        write_tet_mesh(out, 3 * V, T)  # overwrite in place
        V2, _ = read_tet_mesh(out)
        assert np.array_equal(V2, 3 * V)
    assert leftovers(tmp_path, {f"m{e}" for e in TET_FORMATS}) == []


def test_formats_registry():
    assert TET_FORMATS == (".mesh", ".msh", ".vtu", ".vtk")
    assert set(tio._READ_FORMAT) == set(TET_FORMATS) == set(tio._WRITE_FORMAT)


@pytest.mark.parametrize("version,binary", [("4.1", True), ("4.1", False), ("2.2", False)])
def test_reads_other_gmsh_flavours(tmp_path, version, binary):
    import meshio

    V, T = awkward_tets()
    p = tmp_path / "g.msh"
    meshio.gmsh.write(str(p), meshio.Mesh(V, [("tetra", T)]), fmt_version=version, binary=binary)
    V2, T2 = read_tet_mesh(p)
    assert np.array_equal(V2, V) and np.array_equal(T2, T)

"""Counts a file cannot hold, integers beyond int64 and misnamed files (issue 15, items 1, 2, 8)."""
from __future__ import annotations

import re

import meshio
import numpy as np
import pytest
from tetmeshes import cube_grid

from meshparam.cli import main
from meshparam.errors import MeshReadError, MeshValidationError
from meshparam.solid.io import read_tet_mesh, write_tet_mesh
from meshparam.surface.io import read_surface, sniff_format, write_surface

V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]])
F = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
OFF_TEXT = "OFF\n4 4 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n"
OBJ_TEXT = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
PLY_ASCII = ("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
             "element face 4\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n"
             "3 0 2 1\n3 0 1 3\n3 0 3 2\n3 1 2 3\n")
TERA = "1000000000000"


@pytest.mark.parametrize("element", ["vertex", "face"])
def test_ply_ascii_count_beyond_the_file_is_refused(tmp_path, element):
    path = tmp_path / "big.ply"
    path.write_text(PLY_ASCII.replace(f"element {element} 4", f"element {element} {TERA}"))
    with pytest.raises(MeshReadError, match=rf"declares {TERA} {element} elements, but the file holds only \d+ values"):
        read_surface(path)


@pytest.mark.parametrize("element", ["vertex", "face"])
def test_ply_binary_count_beyond_the_file_is_refused(tmp_path, element):
    path = tmp_path / "t.ply"
    write_surface(path, V, F)
    path.write_bytes(path.read_bytes().replace(f"element {element} 4".encode(), f"element {element} {TERA}".encode()))
    with pytest.raises(MeshReadError, match=rf"declares {TERA} {element} elements, but the file holds only \d+ bytes"):
        read_surface(path)


def test_ply_negative_count_and_infinite_list_length(tmp_path):
    path = tmp_path / "t.ply"
    path.write_text(PLY_ASCII.replace("element face 4", "element face -4"))
    with pytest.raises(MeshReadError, match="element face -4"):
        read_surface(path)
    path.write_text(PLY_ASCII.replace("3 1 2 3", "inf 1 2 3"))
    with pytest.raises(MeshReadError, match="cannot parse PLY element 'face'"):
        read_surface(path)


def test_the_cli_refuses_a_tera_face_ply_with_exit_3(tmp_path, capsys):
    path = tmp_path / "big.ply"
    path.write_text(PLY_ASCII.replace("element face 4", f"element face {TERA}"))
    assert main(["sphere", str(path), str(tmp_path / "out.ply"), "-q"]) == 3
    err = capsys.readouterr().err
    assert "big.ply" in err and TERA in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["big.ply"]


def test_off_counts_must_not_be_negative(tmp_path):
    path = tmp_path / "t.off"
    path.write_text(OFF_TEXT.replace("4 4 0", "-1 4 0"))
    with pytest.raises(MeshReadError, match="counts cannot be negative"):
        read_surface(path)
    path.write_text(OFF_TEXT.replace("4 4 0", f"4 {TERA} 0"))
    with pytest.raises(MeshReadError, match=f"declares 4 vertices and {TERA} faces"):
        read_surface(path)


@pytest.mark.parametrize("suffix, text", [(".obj", OBJ_TEXT.replace("f 2 3 4", "f 2 3 " + "1" + "0" * 29)),
                                          (".off", OFF_TEXT.replace("3 1 2 3", "3 1 2 " + "1" + "0" * 29))])
def test_an_index_beyond_int64_is_index_out_of_range(tmp_path, suffix, text):
    path = tmp_path / f"t{suffix}"
    path.write_text(text)
    with pytest.raises(MeshValidationError, match="index_out_of_range: face index 10{29} is beyond") as info:
        read_surface(path)
    assert info.value.defect == "index_out_of_range" and info.value.exit_code == 3


def _tet_files(tmp_path):
    Vt, T = cube_grid(2)
    write_tet_mesh(tmp_path / "c.mesh", Vt, T)
    write_tet_mesh(tmp_path / "c.msh", Vt, T)
    write_tet_mesh(tmp_path / "c.vtk", Vt, T)
    mesh = meshio.read(tmp_path / "c.vtk")
    meshio.gmsh.write(tmp_path / "a.msh", mesh, fmt_version="2.2", binary=False)
    meshio.vtk.write(tmp_path / "a.vtk", mesh, binary=False)
    return len(Vt), len(T)


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("name, pattern, replacement", [
    ("c.mesh", r"Vertices\n27", f"Vertices\n{TERA}"),
    ("c.mesh", r"Tetrahedra\n48", "Tetrahedra\n1000000000"),
    ("c.mesh", r"Vertices\n27", "Vertices\n-27"),
    ("c.mesh", r"Dimension 3", "Dimension 1000000000"),
    ("c.msh", r"\$Nodes\n27", f"$Nodes\n{TERA}"),
    ("a.msh", r"\$Nodes\n27", "$Nodes\n100000000"),
    ("a.msh", r"\$Elements\n\d+", f"$Elements\n{TERA}"),
    ("c.vtk", r"POINTS 27", "POINTS 100000000"),
    ("a.vtk", r"CELLS \d+", f"CELLS {TERA}"),
])
def test_tet_formats_refuse_counts_beyond_the_file(tmp_path, name, pattern, replacement):
    _tet_files(tmp_path)
    path = tmp_path / name
    data, n = re.subn(pattern.encode(), replacement.encode(), path.read_bytes(), count=1)
    assert n == 1
    path.write_bytes(data)
    with pytest.raises(MeshReadError, match=r"declares (-?\d+ items in .*, more than its \d+ bytes can hold|"
                                            r"Dimension 1000000000; expected 2 or 3)"):
        read_tet_mesh(path)


@pytest.mark.parametrize("content, suffix, message", [
    (PLY_ASCII, ".obj", "not an OBJ file: it starts with 'ply', as a PLY file does; rename it to .ply"),
    (OFF_TEXT, ".ply", "not a PLY file: it starts with 'OFF', as an OFF file does; rename it to .off"),
    (PLY_ASCII, ".stl", "not an STL file: it starts with 'ply'"),
    (OFF_TEXT, ".obj", "not an OBJ file: it starts with 'OFF'"),
])
def test_a_misnamed_surface_says_what_it_is(tmp_path, content, suffix, message):
    path = tmp_path / f"m{suffix}"
    path.write_text(content)
    with pytest.raises(MeshReadError, match=re.escape(message)):
        read_surface(path)


def test_a_misnamed_tet_mesh_says_what_it_is(tmp_path):
    path = tmp_path / "m.mesh"
    path.write_text(PLY_ASCII)
    with pytest.raises(MeshReadError, match=re.escape("not a MEDIT file: it starts with 'ply'")):
        read_tet_mesh(path)
    Vt, T = cube_grid(1)
    write_tet_mesh(tmp_path / "c.mesh", Vt, T)
    (tmp_path / "c.obj").write_bytes((tmp_path / "c.mesh").read_bytes())
    with pytest.raises(MeshReadError, match=re.escape("as a MEDIT tet mesh file does; rename it to .mesh")):
        read_surface(tmp_path / "c.obj")


def test_sniff_format_knows_the_signatures(tmp_path):
    write_surface(tmp_path / "b.stl", V, F)
    assert sniff_format((tmp_path / "b.stl").read_bytes()) == ("STL", ".stl")
    assert sniff_format(PLY_ASCII.encode()) == ("PLY", ".ply")
    assert sniff_format(OFF_TEXT.encode()) == ("OFF", ".off")
    assert sniff_format(OBJ_TEXT.encode()) is None
    # an OBJ still reads, and so does every format written under its own name
    for suffix in (".obj", ".off", ".ply", ".stl"):
        write_surface(tmp_path / f"r{suffix}", V, F)
        assert read_surface(tmp_path / f"r{suffix}")[1].shape == (4, 3)


@pytest.mark.parametrize("name, content, message", [
    ("big.ply", PLY_ASCII.replace("element face 4", f"element face {TERA}"), f"declares {TERA} face elements"),
    ("neg.off", OFF_TEXT.replace("4 4 0", "-1 4 0"), "counts cannot be negative"),
    ("huge.obj", OBJ_TEXT.replace("f 2 3 4", "f 2 3 " + "1" + "0" * 29), "index_out_of_range"),
])
def test_the_filter_layer_refuses_them_before_pymeshlab_loads(tmp_path, capsys, name, content, message):
    pytest.importorskip("pymeshlab")
    path = tmp_path / name
    path.write_text(content)
    # pymeshlab alone loaded these as 4 vertices and no faces, loaded the OBJ, or aborted (std::bad_alloc)
    assert main(["apply", "generate_spherical_conformal_parametrization", str(path), str(tmp_path / "o.ply"),
                 "-q"]) == 3
    err = capsys.readouterr().err
    assert message in err and name in err
    assert not (tmp_path / "o.ply").exists()


@pytest.mark.parametrize("binary", [False, True])
def test_a_ply_property_declared_twice_is_refused(tmp_path, binary):
    # found by the fuzzer on a binary PLY: numpy's "field 'y' occurs more than once", exit 1
    path = tmp_path / "t.ply"
    if binary:
        write_surface(path, V, F)
        data = path.read_bytes().replace(b"property double y\n", b"property double y\nproperty double y\n", 1)
    else:
        data = PLY_ASCII.replace("property float y\n", "property float y\nproperty float y\n", 1).encode()
    path.write_bytes(data)
    with pytest.raises(MeshReadError, match="PLY element 'vertex' declares property 'y' more than once"):
        read_surface(path)


def test_meshio_prints_nothing_on_the_terminal(tmp_path, capfd):
    # found by the fuzzer: meshio's own "Warning: File contains cells that meshio cannot handle" lines
    Vt, T = cube_grid(1)
    meshio.vtk.write(tmp_path / "c.vtk", meshio.Mesh(Vt, [("tetra", T)]), binary=False)
    capfd.readouterr()  # meshio's note that ASCII VTK is for debugging
    path = tmp_path / "c.vtk"
    head, _, tail = path.read_text().partition("CELL_TYPES")
    path.write_text(head + "CELL_TYPES" + tail.replace("\n10\n", "\n2058\n", 1))
    V2, T2 = read_tet_mesh(path)
    assert len(T2) == len(T) - 1  # the unknown cell is skipped
    out, err = capfd.readouterr()
    assert out == "" and err == ""


def test_a_binary_stl_header_may_say_anything(tmp_path):
    path = tmp_path / "b.stl"
    write_surface(path, V, F)
    data = path.read_bytes()
    path.write_bytes(b"ply made this".ljust(80, b" ") + data[80:])
    assert read_surface(path)[1].shape == (4, 3)


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("tail, what", [
    ("CELL_DATA 48\nFIELD FieldData 1\narr 1 1000000000000 double\n" + "0 " * 48 + "\n", "a FIELD array"),
    ("POINT_DATA 1000000000000\nSCALARS s double 1\nLOOKUP_TABLE default\n" + "0 " * 27 + "\n", "POINT_DATA"),
])
def test_vtk_data_sections_refuse_counts_beyond_the_file(tmp_path, tail, what):
    # meshio allocated 7.28 TiB for these
    _tet_files(tmp_path)
    path = tmp_path / "a.vtk"
    path.write_text(path.read_text() + tail)
    with pytest.raises(MeshReadError, match=f"declares {TERA} items in {what}"):
        read_tet_mesh(path)


@pytest.mark.filterwarnings("ignore")
@pytest.mark.parametrize("binary", [False, True])
@pytest.mark.parametrize("section", ["$Nodes", "$Elements"])
def test_gmsh41_block_counts_beyond_the_file_are_refused(tmp_path, capfd, binary, section):
    import struct

    Vt, T = cube_grid(2)
    path = tmp_path / "g.msh"
    meshio.gmsh.write(path, meshio.Mesh(Vt, [("tetra", T)]), fmt_version="4.1", binary=binary)
    capfd.readouterr()
    data = path.read_bytes()
    assert read_tet_mesh(path)[1].shape == T.shape  # the walk accepts what meshio writes
    at = data.index(f"{section}\n".encode()) + len(section) + 1
    n = len(Vt) if section == "$Nodes" else len(T)
    if binary:  # 4 size_t, then the first block: 3 int32 and its count (size_t)
        at += 32 + 12
        assert struct.unpack_from("<q", data, at)[0] == n
        data = data[:at] + struct.pack("<q", 10**12) + data[at + 8:]
    else:
        head, block, rest = data[:at], data[at:].split(b"\n", 2)[:2], data[at:].split(b"\n", 2)[2]
        fields = block[1].split()
        assert int(fields[3]) == n
        data = head + block[0] + b"\n" + b" ".join(fields[:3] + [TERA.encode()]) + b"\n" + rest
    path.write_bytes(data)
    with pytest.raises(MeshReadError, match=rf"declares {TERA} items in a \{section} block"):
        read_tet_mesh(path)


def test_gmsh_node_data_beyond_the_file_is_refused(tmp_path):
    _tet_files(tmp_path)
    path = tmp_path / "a.msh"
    path.write_text(path.read_text() + f'$NodeData\n1\n"x"\n1\n0.0\n3\n0\n1\n{TERA}\n1 0\n$EndNodeData\n')
    with pytest.raises(MeshReadError, match=rf"declares {TERA} items in \$NodeData"):
        read_tet_mesh(path)


def _compressed_vtu(V, T, *, appended: bool, extra: bytes | None = None, compressor: str = "zlib") -> bytes:
    """A VTU of ``V``, ``T`` with compressed arrays (one block each), inline base64 or appended raw;
    ``extra`` the raw bytes of one more point-data array (``UInt8``)."""
    import base64
    import lzma
    import struct
    import zlib

    pack = zlib.compress if compressor == "zlib" else lzma.compress
    name = {"zlib": "vtkZLibDataCompressor", "lzma": "vtkLZMADataCompressor"}[compressor]
    arrays = [("Points", "Float64", 3, np.ascontiguousarray(V, "<f8").tobytes(), "Points"),
              ("connectivity", "Int64", 1, np.ascontiguousarray(T, "<i8").tobytes(), "Cells"),
              ("offsets", "Int64", 1, (4 * np.arange(1, len(T) + 1)).astype("<i8").tobytes(), "Cells"),
              ("types", "UInt8", 1, np.full(len(T), 10, "u1").tobytes(), "Cells")]
    if extra is not None:
        arrays.append(("z", "UInt8", 1, extra, "PointData"))
    body, sections = b"", {"Points": [], "Cells": [], "PointData": []}
    for label, kind, comps, raw, where in arrays:
        block = pack(raw)
        header = struct.pack("<4I", 1, len(raw), len(raw), len(block))
        attrs = f'type="{kind}" Name="{label}" NumberOfComponents="{comps}"'
        if appended:
            sections[where].append(f'<DataArray {attrs} format="appended" offset="{len(body)}"/>')
            body += header + block
        else:
            text = (base64.b64encode(header) + base64.b64encode(block)).decode()
            sections[where].append(f'<DataArray {attrs} format="binary">\n{text}\n</DataArray>')
    xml = (f'<?xml version="1.0"?>\n<VTKFile type="UnstructuredGrid" version="0.1" byte_order="LittleEndian" '
           f'header_type="UInt32" compressor="{name}">\n<UnstructuredGrid>\n'
           f'<Piece NumberOfPoints="{len(V)}" NumberOfCells="{len(T)}">\n'
           f'<Points>\n{"".join(sections["Points"])}\n</Points>\n<Cells>\n{"".join(sections["Cells"])}\n</Cells>\n'
           + (f'<PointData>\n{"".join(sections["PointData"])}\n</PointData>\n' if sections["PointData"] else "")
           + '</Piece>\n</UnstructuredGrid>\n').encode()
    if appended:
        xml += b'<AppendedData encoding="raw">\n_' + body + b"\n</AppendedData>\n"
    return xml + b"</VTKFile>\n"


@pytest.mark.parametrize("appended,compressor", [(False, "zlib"), (False, "lzma"), (True, "zlib")])
def test_a_compressed_vtu_reads_and_a_decompression_bomb_is_refused(tmp_path, appended, compressor):
    V, T = cube_grid(2)
    ok = tmp_path / "ok.vtu"
    ok.write_bytes(_compressed_vtu(V, T, appended=appended, compressor=compressor,
                                   extra=np.arange(len(V), dtype="u1").tobytes()))
    V2, T2 = read_tet_mesh(ok)
    np.testing.assert_array_equal(T2, T)
    np.testing.assert_array_equal(V2, V)
    # 80 MB of zeros compress to ~80 KB: 1000x the file, past the 64x bound (and its 64 MB floor)
    bomb = tmp_path / "bomb.vtu"
    bomb.write_bytes(_compressed_vtu(V, T, appended=appended, compressor=compressor, extra=bytes(80 << 20)))
    assert bomb.stat().st_size < 1 << 20
    with pytest.raises(MeshReadError, match=r"bomb\.vtu.*inflate to more than 67 MB \(64x the file"):
        read_tet_mesh(bomb)


def test_the_cli_refuses_a_vtu_bomb_with_exit_3_and_writes_nothing(tmp_path, capsys):
    V, T = cube_grid(2)
    bomb = tmp_path / "bomb.vtu"
    bomb.write_bytes(_compressed_vtu(V, T, appended=True, extra=bytes(80 << 20)))
    out = tmp_path / "out.vtu"
    assert main(["ball", str(bomb), str(out)]) == 3
    assert "inflate to more than" in capsys.readouterr().err
    assert not out.exists()

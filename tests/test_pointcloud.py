"""Point-cloud files: every format read back to the array written, and clear errors."""

from __future__ import annotations

import base64
import struct
import zlib

import numpy as np
import pytest

import liverreg as lr
from liverreg.pointcloud import CloudError, CloudNotFoundError, read_cloud

P = np.random.default_rng(3).normal(size=(11, 3))
PL = P.tolist()  # Python floats: repr is the shortest exact text (numpy 2 adds np.float64)


def _ply(path, fmt, extra_face=False, face_first=False):
    """A PLY file written here, byte by byte (with a normal property between y and z)."""
    props = ["x", "y", "nx", "z"]
    data = np.column_stack([P[:, 0], P[:, 1], np.zeros(len(P)), P[:, 2]])
    head = ["ply", f"format {fmt} 1.0", "comment made by a test"]
    face = ["element face 1", "property list uchar int vertex_indices"]
    vert = [f"element vertex {len(P)}"] + [f"property double {p}" for p in props]
    head += (face + vert) if face_first else (vert + (face if extra_face else []))
    head.append("end_header")
    with open(path, "wb") as f:
        f.write(("\n".join(head) + "\n").encode())
        order = "<" if fmt == "binary_little_endian" else ">"
        faces = b"" if not (extra_face or face_first) else (
            b"3 0 1 2\n" if fmt == "ascii" else struct.pack(order + "B3i", 3, 0, 1, 2))
        if face_first:
            f.write(faces)
        if fmt == "ascii":
            f.write("\n".join(" ".join(repr(v) for v in row) for row in data.tolist()).encode()
                    + b"\n")
        else:
            f.write(data.astype(order + "f8").tobytes())
        if not face_first:
            f.write(faces)


def _vtk_legacy(path, binary):
    head = f"# vtk DataFile Version 3.0\npoints\n{'BINARY' if binary else 'ASCII'}\n" \
           f"DATASET POLYDATA\nPOINTS {len(P)} double\n"
    with open(path, "wb") as f:
        f.write(head.encode())
        if binary:
            f.write(P.astype(">f8").tobytes() + b"\n")
        else:
            f.write("\n".join(" ".join(repr(v) for v in row) for row in PL).encode() + b"\n")
        f.write(f"VERTICES {len(P)} {2 * len(P)}\n".encode())
        f.write(("\n".join(f"1 {i}" for i in range(len(P))) + "\n").encode())


def _vtp(path, how):
    """A VTK XML PolyData file (Points only) in one of the encodings VTK writes."""
    raw = P.astype("<f4").tobytes()
    attrs, text, appended, comp = "", "", b"", ""
    if how == "ascii":
        attrs = 'format="ascii"'
        text = " ".join(repr(v) for v in P.astype("<f4").ravel().tolist())
    elif how == "binary":
        attrs = 'format="binary"'
        text = base64.b64encode(struct.pack("<Q", len(raw)) + raw).decode()
    elif how == "zlib":
        attrs, comp = 'format="binary"', ' compressor="vtkZLibDataCompressor"'
        block = zlib.compress(raw)
        header = struct.pack("<4Q", 1, len(raw), len(raw), len(block))
        text = base64.b64encode(header).decode() + base64.b64encode(block).decode()
    elif how == "raw":
        attrs = 'format="appended" offset="0"'
        appended = struct.pack("<Q", len(raw)) + raw
    xml = (f'<?xml version="1.0"?>\n<VTKFile type="PolyData" version="1.0" '
           f'byte_order="LittleEndian" header_type="UInt64"{comp}>\n<PolyData>\n'
           f'<Piece NumberOfPoints="{len(P)}" NumberOfVerts="0">\n<Points>\n'
           f'<DataArray type="Float32" NumberOfComponents="3" {attrs}>{text}</DataArray>\n'
           '</Points>\n</Piece>\n</PolyData>\n')
    with open(path, "wb") as f:
        f.write(xml.encode())
        if appended:
            f.write(b'<AppendedData encoding="raw">\n_' + appended + b"\n</AppendedData>\n")
        f.write(b"</VTKFile>\n")


def test_every_format_reads_back(tmp_path):
    import meshio

    cases = {}
    # text: whitespace with a header, commas, semicolons and comments, named columns
    (tmp_path / "a.txt").write_text("x y z\n" + "\n".join(" ".join(map(repr, r)) for r in PL))
    (tmp_path / "b.csv").write_text("X,Y,Z\n" + "\n".join(",".join(map(repr, r)) for r in PL))
    (tmp_path / "c.xyz").write_text("# scanner\n\n" + "\n".join("; ".join(map(repr, r))
                                                              for r in PL) + "\n")
    (tmp_path / "d.csv").write_text("id,z,x,y,intensity\n" + "\n".join(
        f"{i},{r[2]!r},{r[0]!r},{r[1]!r},7" for i, r in enumerate(PL)))
    np.save(tmp_path / "e.npy", P)
    # three columns in another order, and a spreadsheet's byte-order mark
    (tmp_path / "f.csv").write_text("z,y,x\n" + "\n".join(
        f"{r[2]!r},{r[1]!r},{r[0]!r}" for r in PL))
    (tmp_path / "g.csv").write_bytes(b"\xef\xbb\xbf" + "\n".join(
        ",".join(map(repr, r)) for r in PL).encode())
    cases.update({n: 1e-15 for n in ("a.txt", "b.csv", "c.xyz", "d.csv", "e.npy", "f.csv",
                                     "g.csv")})
    for fmt in ("ascii", "binary_little_endian", "binary_big_endian"):
        _ply(tmp_path / f"{fmt}.ply", fmt, extra_face=True)
        _ply(tmp_path / f"{fmt}-ff.ply", fmt, face_first=True)
        cases[f"{fmt}.ply"] = cases[f"{fmt}-ff.ply"] = 1e-15
    meshio.write(tmp_path / "meshio.ply", meshio.Mesh(P, [("triangle", np.array([[0, 1, 2]]))]))
    cases["meshio.ply"] = 1e-15
    for binary in (False, True):
        _vtk_legacy(tmp_path / f"poly{int(binary)}.vtk", binary)
        cases[f"poly{int(binary)}.vtk"] = 1e-15
    meshio.write(tmp_path / "grid.vtk", meshio.Mesh(P, [("vertex", np.arange(11)[:, None])]))
    cases["grid.vtk"] = 1e-15
    for kw, name in ((dict(binary=True, compression="zlib"), "z.vtu"),
                     (dict(binary=True, compression=None), "b.vtu"), (dict(binary=False), "a.vtu")):
        meshio.write(tmp_path / name, meshio.Mesh(P, [("vertex", np.arange(11)[:, None])]), **kw)
        cases[name] = 1e-15 if kw["binary"] else 1e-9  # meshio's ASCII rounds
    for how in ("ascii", "binary", "zlib", "raw"):
        _vtp(tmp_path / f"{how}.vtp", how)
        cases[f"{how}.vtp"] = 1e-6  # written as Float32
    for name, tol in cases.items():
        got = read_cloud(tmp_path / name)
        assert got.shape == P.shape, name
        assert np.allclose(got, P, rtol=tol, atol=tol), name
    # the scale applies to any of them; Misfit reads files through the same reader
    assert np.allclose(read_cloud(tmp_path / "a.txt", scale=1e-3), 1e-3 * P)
    assert np.allclose(lr.load_points(tmp_path / "raw.vtp"), P, atol=1e-6)


@pytest.mark.parametrize("content,message", [
    ("", "empty"),
    ("x y z\n", "empty"),
    ("1 2\n3 4\n", "2 columns"),
    ("1 2 3\n4 5\n", "line 2 has 2 columns"),
    ("1 2 3\nfoo bar baz\n", "not numbers"),
    ("1 2 3\nnan 1 2\n", "non-finite"),
    ("1 2 3\n1 inf 2\n", "non-finite"),
    ("1 2 3 4 5 6\n", "6 columns"),
    ("1 2 n/a\n4 5 6\n", "line 1 is not numbers"),  # a bad first line, no header
    ("x y z i\n1 2 3\n", "header names 4 columns"),
    ("\x7fELF\x02\x01\n\x00@\x00 \x1f\x06\n", "control bytes .a binary file"),
])
def test_bad_text_clouds(tmp_path, content, message):
    path = tmp_path / "bad.txt"
    path.write_text(content)
    with pytest.raises(CloudError, match=message) as err:
        read_cloud(path)
    assert str(path) in str(err.value)  # the message names the file


def test_text_clouds_as_scanners_write_them(tmp_path):
    """A .pts file's count line and extra columns, a header with units in it, and
    CloudCompare's '//' header are read as the points they hold."""
    P = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5], [-1.0, 0.0, 2.0]])
    rows = "\n".join(" ".join(map(str, p)) for p in P)
    (tmp_path / "a.pts").write_text("3\n" + "\n".join(
        " ".join(map(str, p)) + " 120 10 20 30" for p in P) + "\n")
    (tmp_path / "b.csv").write_text("z (mm),y (mm),x (mm)\n" + "\n".join(
        ",".join(map(str, p[::-1])) for p in P) + "\n")
    (tmp_path / "c.txt").write_text("//X,Y,Z,R,G,B\n" + "\n".join(
        ",".join(map(str, p)) + ",1,2,3" for p in P) + "\n")
    (tmp_path / "d.txt").write_text("// a comment\n" + rows + "\n")
    # comments that say x y z are no header; a plain header after a comment is one
    (tmp_path / "e.txt").write_text("// x y z in metres\n" + rows + "\n")
    (tmp_path / "f.txt").write_text("// exported by a tool\nx,y,z\n" + rows + "\n")
    (tmp_path / "g.txt").write_text("// CloudCompare export\n//X,Y,Z,R,G,B\n" + "\n".join(
        ",".join(map(str, p)) + ",1,2,3" for p in P) + "\n")
    for name in ("a.pts", "b.csv", "c.txt", "d.txt", "e.txt", "f.txt", "g.txt"):
        assert np.array_equal(read_cloud(tmp_path / name), P), name
    (tmp_path / "h.txt").write_text("// z y x\n" + rows + "\n")  # a comment: as written
    assert np.array_equal(read_cloud(tmp_path / "h.txt"), P)
    (tmp_path / "nan.txt").write_text("1 2 3\n4 5 6\nnan 1 2\n")
    with pytest.raises(CloudError, match="the first is point 3"):
        read_cloud(tmp_path / "nan.txt")


def test_a_headers_unit_must_be_the_one_read(tmp_path):
    """A header's unit in brackets is compared with the unit the caller reads in: another
    one is refused (a cloud in cm read as mm comes out 10 times too small)."""
    P = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5], [-1.0, 0.0, 2.0]])
    rows = "\n".join(",".join(map(str, p)) for p in P)
    (tmp_path / "cm.csv").write_text("x [cm],y [cm],z [cm]\n" + rows + "\n")
    (tmp_path / "mm.csv").write_text("X (mm);Y (mm);Z (mm)\n" + rows.replace(",", ";") + "\n")
    (tmp_path / "mixed.csv").write_text("x [mm],y [cm],z [mm]\n" + rows + "\n")
    spaced = "\n".join(" ".join(map(str, p)) for p in P)
    (tmp_path / "ws.txt").write_text("x [cm] y [cm] z [cm]\n" + spaced + "\n")
    (tmp_path / "tab.txt").write_text("x (cm)\ty (cm)\tz (cm)\n" + spaced + "\n")
    (tmp_path / "cc.txt").write_text("//X [cm] Y [cm] Z [cm]\n" + spaced + "\n")
    (tmp_path / "other.csv").write_text("x [px],y [px],z [px],i [a.u.]\n"
                                        + "\n".join(r + ",7" for r in rows.split("\n")) + "\n")
    with pytest.raises(CloudError, match="header gives the coordinates in cm, but they are "
                                         "read in mm"):
        read_cloud(tmp_path / "cm.csv", scale=1e-3, units="mm")
    assert np.array_equal(read_cloud(tmp_path / "cm.csv", units="cm"), P)
    for name in ("ws.txt", "tab.txt", "cc.txt"):  # (split at whitespace: the same)
        with pytest.raises(CloudError, match="header gives the coordinates in cm"):
            read_cloud(tmp_path / name, units="mm")
        assert np.array_equal(read_cloud(tmp_path / name, units="cm"), P)
    assert np.array_equal(read_cloud(tmp_path / "mm.csv", scale=1e-3, units="mm"), 1e-3 * P)
    assert np.array_equal(read_cloud(tmp_path / "cm.csv"), P)  # (no unit said: as written)
    assert np.array_equal(read_cloud(tmp_path / "other.csv", units="m"), P)  # (no length)
    with pytest.raises(CloudError, match="different units"):
        read_cloud(tmp_path / "mixed.csv", units="mm")
    with pytest.raises(ValueError, match="units must be one of"):
        read_cloud(tmp_path / "mm.csv", units="inch")


def test_hints_for_transposed_arrays_and_decimal_commas(tmp_path):
    np.save(tmp_path / "t.npy", np.zeros((3, 40)))
    with pytest.raises(CloudError, match=r"shape \(3, 40\) \(transposed\?"):
        read_cloud(tmp_path / "t.npy")
    (tmp_path / "c.csv").write_text("x;y;z\n1,5;2,25;3,0\n4,0;5,5;6,75\n")
    with pytest.raises(CloudError, match="the data lines have 6 .decimal commas"):
        read_cloud(tmp_path / "c.csv")


def test_a_cloud_is_copied():
    """The caller may refill its array with the next frame."""
    a = np.ones((4, 3))
    b = read_cloud(a)
    a[:] = 2.0
    assert np.all(b == 1.0)


def test_other_errors(tmp_path):
    with pytest.raises(CloudNotFoundError, match="not found"):
        read_cloud(tmp_path / "none.ply")
    assert issubclass(CloudNotFoundError, FileNotFoundError)
    (tmp_path / "a.obj").write_text("v 1 2 3\n")
    with pytest.raises(CloudError, match="unknown point cloud format"):
        read_cloud(tmp_path / "a.obj")
    (tmp_path / "t.ply").write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\n"
                                    "property float y\nproperty float z\nend_header\n1 2 3\n")
    with pytest.raises(CloudError, match="before its 3 vertices"):
        read_cloud(tmp_path / "t.ply")
    (tmp_path / "g.vtk").write_text("garbage\n")
    with pytest.raises(CloudError, match="legacy VTK"):
        read_cloud(tmp_path / "g.vtk")
    (tmp_path / "g.vtp").write_text("<VTKFile")
    with pytest.raises(CloudError, match="g.vtp"):
        read_cloud(tmp_path / "g.vtp")
    np.save(tmp_path / "w.npy", np.zeros((4, 2)))
    with pytest.raises(CloudError, match=r"\(4, 2\)"):
        read_cloud(tmp_path / "w.npy")
    with pytest.raises(CloudError, match="non-empty"):
        read_cloud(np.zeros((0, 3)))
    # duplicated points are a cloud like any other
    assert read_cloud(np.ones((5, 3))).shape == (5, 3)

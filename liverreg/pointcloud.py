"""Reading point clouds: text, NumPy, PLY and VTK files, each to an (m, 3) float array.

Formats, chosen by the file's extension:

* ``.txt``, ``.xyz``, ``.csv``, ``.pts``, ``.asc``: one point a row, the columns
  separated by whitespace, commas or semicolons; lines starting with ``#`` or ``//``
  are comments, and one header line (e.g. ``x,y,z``, ``x (mm);y (mm);z (mm)``, or
  CloudCompare's ``//X,Y,Z,R,G,B``) is tolerated. Three columns, or more when the
  header names ``x``, ``y`` and ``z`` (those are taken); a ``.pts`` file may start
  with its point count and has x y z first (intensity and colours follow).
* ``.npy``: an (m, 3) array.
* ``.ply``: the ``x``, ``y``, ``z`` properties of the ``vertex`` element, ASCII or
  binary (either byte order); a small reader here.
* ``.vtk`` (legacy, ASCII or binary, any dataset with ``POINTS``, e.g. the POLYDATA
  that VTK, ParaView and PCL write), ``.vtu`` and ``.vtp`` (VTK XML: ASCII, base64
  binary with or without zlib compression, appended raw or base64): the ``Points``
  of the file, by a small reader here; meshio does not read point-only or
  POLYDATA files.

Coordinates are returned as they are in the file: the caller scales them
(``scale=1e-3`` for a cloud in millimetres against a model in metres).
"""

from __future__ import annotations

import base64
import os
import re
import struct
import xml.etree.ElementTree as ET
import zlib

import numpy as np
from numpy.typing import ArrayLike

TEXT_SUFFIXES = (".txt", ".xyz", ".csv", ".pts", ".asc")
SUFFIXES = TEXT_SUFFIXES + (".npy", ".ply", ".vtk", ".vtu", ".vtp")


class CloudError(ValueError):
    """A point-cloud file that cannot be read, or whose content is not an (m, 3) cloud."""


class CloudNotFoundError(CloudError, FileNotFoundError):
    """A point-cloud file that does not exist."""


#: length units a text cloud's header may give in brackets ("x [mm]"), in metres
LENGTH_UNITS = {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "um": 1e-6, "µm": 1e-6, "μm": 1e-6}


#: a cloud as the library takes it: an (m, 3) array or the path of a cloud file
Cloud = ArrayLike | str | os.PathLike


def read_cloud(source: Cloud, scale: float = 1.0,
               units: str | None = None) -> np.ndarray:
    """An (m, 3) float array from an array or a point-cloud file (see the module doc).

    Args:
        source: an array-like (m, 3) or a path.
        scale: multiplies the coordinates (e.g. 1e-3 from millimetres to metres).
        units: the unit the caller reads the coordinates in (a key of `LENGTH_UNITS`):
            a text file whose header gives another ("x [cm]") is refused, not read
            wrong by a factor.

    Raises:
        CloudError: an unreadable or malformed file or array (its message names
            the file), or one whose header's unit is not ``units``;
            `CloudNotFoundError` (also a FileNotFoundError) for a missing one.
    """
    if units is not None and units not in LENGTH_UNITS:
        raise ValueError(f"units must be one of {', '.join(LENGTH_UNITS)}, got {units!r}")
    name = "the point cloud"
    declared = None  # the unit a text file's header gives
    if isinstance(source, (str, os.PathLike)):
        path = os.fspath(source)
        name = path
        if not os.path.isfile(path):
            raise CloudNotFoundError(f"point cloud file not found: {path}")
        suffix = os.path.splitext(path)[1].lower()
        try:
            if suffix == ".npy":
                points = np.load(path, allow_pickle=False)
            elif suffix == ".ply":
                points = _read_ply(path)
            elif suffix == ".vtk":
                points = _read_vtk_legacy(path)
            elif suffix in (".vtu", ".vtp"):
                points = _read_vtk_xml(path)
            elif suffix in TEXT_SUFFIXES:
                points, declared = _read_text(path)
            else:
                raise CloudError(f"unknown point cloud format {suffix!r}; use one of "
                                 + ", ".join(SUFFIXES))
        except CloudError as e:
            raise CloudError(f"{path}: {e}") from None
        except (OSError, ValueError, KeyError, struct.error, zlib.error, ET.ParseError) as e:
            raise CloudError(f"{path}: cannot read it as a {suffix} point cloud ({e})") from e
        if declared is not None and units is not None and (
                LENGTH_UNITS[declared] != LENGTH_UNITS[units]):
            raise CloudError(f"{path}: its header gives the coordinates in {declared}, but "
                             f"they are read in {units}: read it in {declared}, or convert it")
    else:
        points = source
    try:
        # a copy: the caller may refill its buffer with the next frame while a misfit
        # keeps (and k-d trees index) these points
        points = np.array(points, dtype=float)
    except (TypeError, ValueError) as e:
        raise CloudError(f"{name}: not an array of numbers ({e})") from None
    if points.ndim != 2 or points.shape[1] != 3 or len(points) == 0:
        what = "is empty" if points.size == 0 else "has the wrong shape"
        hint = (" (transposed? an (m, 3) array is one point a row)"
                if points.ndim == 2 and points.shape[0] == 3 and points.shape[1] > 3 else "")
        raise CloudError(f"{name} {what}: a point cloud must be a non-empty (m, 3) array, "
                         f"got shape {points.shape}{hint}")
    bad = ~np.all(np.isfinite(points), axis=1)
    if bad.any():
        raise CloudError(f"{name}: {np.count_nonzero(bad)} of {len(points)} points have "
                         f"non-finite coordinates (the first is point "
                         f"{int(np.argmax(bad)) + 1}, counting from 1)")
    if not (np.isfinite(scale) and scale > 0):
        raise CloudError(f"the length scale must be positive, got {scale}")
    return points * scale if scale != 1.0 else points


# -- text ------------------------------------------------------------------------------
_SPLIT = re.compile(r"[\s,;]+")


def _header_names(s: str) -> list[str]:
    """Column names of a header line, units in brackets dropped ("x (mm)" is x): split
    at its commas or semicolons when it has any (names may hold spaces), else at
    whitespace."""
    return [n for n, _ in _header_columns(s)]


def _header_columns(s: str) -> list[tuple[str, str | None]]:
    """(name, unit in brackets or None) of each column of a header line (`_header_names`)."""
    # (split at whitespace, "x [cm] y [cm]" keeps each unit with its name)
    parts = re.split(r"[,;]", s) if re.search(r"[,;]", s) else re.sub(
        r"\s+(?=[\(\[])", "", s).split()
    out = []
    for t in parts:
        name = re.sub(r"[\(\[].*?[\)\]]", "", t).strip().strip('"').strip().lower()
        unit = re.search(r"[\(\[]\s*([^\)\]]*?)\s*[\)\]]", t)
        if name:
            out.append((name, unit.group(1).strip().lower() if unit else None))
    return out


def _declared_unit(header: str | None) -> str | None:
    """The length unit a header line gives its x, y and z columns (None if none)."""
    if header is None:
        return None
    units = {u for n, u in _header_columns(header) if n in ("x", "y", "z") and u}
    units = {u for u in units if u in LENGTH_UNITS}
    if len(units) > 1:
        raise CloudError(f"the header gives x, y and z in different units ({', '.join(units)})")
    return units.pop() if units else None


def _read_text(path: str) -> tuple[np.ndarray, str | None]:
    """The x, y, z columns, and the length unit the header gives them (or None)."""
    rows, header, first, line_of = [], None, None, {}
    slashed = None  # a '//' line's names: CloudCompare's header, if no other comes
    pts = path.lower().endswith(".pts")
    # (utf-8-sig: a byte-order mark, as spreadsheets write, is no part of the first line)
    with open(path, encoding="utf-8-sig", errors="replace") as f:
        for lineno, line in enumerate(f, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            if s.startswith("//"):
                # a comment, or CloudCompare's header ("//X,Y,Z,R,G,B") before the data:
                # a line of names starting x, y, z, used only if no plain header comes
                # and it names every column (a comment may say "x y z", or "z y x")
                named = s.lstrip("/").strip()
                names = _header_names(named)
                if not rows and names[:3] == ["x", "y", "z"] and not any(
                        _is_number(t) for t in _SPLIT.split(named) if t):
                    slashed = names
                    line_of["slashed"] = named
                continue
            fields = [t for t in _SPLIT.split(s) if t]
            try:
                values = [float(t) for t in fields]
            except ValueError:
                # a header names columns: a line with a number in it is a bad data line
                if rows or header is not None or any(_is_number(t) for t in fields):
                    binary = any(not (c.isprintable() or c.isspace()) for c in s)
                    raise CloudError(f"line {lineno} is not numbers: " + (
                        "control bytes (a binary file? .ply and .vtk/.vtp/.vtu are read by "
                        "their extension)" if binary else repr(s[:60]))) from None
                header = _header_names(s)
                line_of["header"] = s
                continue
            if pts and not rows and first is None and len(values) == 1:
                continue  # a .pts file's first line: its point count
            if first is None:
                first = len(values)
            elif len(values) != first:
                raise CloudError(f"line {lineno} has {len(values)} columns, the first data "
                                 f"line {first}")
            rows.append(values)
    if not rows:
        raise CloudError("the point cloud is empty (no data line)")
    data = np.array(rows, dtype=float)
    used = "header"
    if header is None and slashed is not None and len(slashed) == data.shape[1]:
        header, used = slashed, "slashed"
    unit = _declared_unit(line_of.get(used))
    if header is not None and {"x", "y", "z"} <= set(header):
        # the header's order, whatever the column count (z y x is no x y z)
        if len(header) != data.shape[1]:
            comma = (" (decimal commas? numbers are read with a decimal point)"
                     if data.shape[1] == 2 * len(header) else "")
            raise CloudError(f"the header names {len(header)} columns ({', '.join(header)}), "
                             f"the data lines have {data.shape[1]}{comma}")
        return data[:, [header.index(c) for c in "xyz"]], unit
    if data.shape[1] == 3 or (pts and data.shape[1] > 3):
        return data[:, :3], unit  # (.pts: x y z, then intensity and colour)
    raise CloudError(f"{data.shape[1]} columns; expected 3 (x y z), or a header line naming "
                     "the x, y and z columns")


def _is_number(t: str) -> bool:
    try:
        float(t)
    except ValueError:
        return False
    return True


# -- PLY -------------------------------------------------------------------------------
_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2",
              "int16": "i2", "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4",
              "uint": "u4", "uint32": "u4", "float": "f4", "float32": "f4", "double": "f8",
              "float64": "f8"}


def _read_ply(path: str) -> np.ndarray:
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise CloudError("not a PLY file (no 'ply' magic line)")
        fmt, elements = None, []  # elements: [name, count, [(prop, type, list types)]]
        while True:
            line = f.readline()
            if not line:
                raise CloudError("PLY header has no end_header")
            words = line.decode("ascii", errors="replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append([words[1], int(words[2]), []])
            elif words[0] == "property":
                if not elements:
                    raise CloudError("PLY property before any element")
                if words[1] == "list":
                    elements[-1][2].append((words[4], None, (words[2], words[3])))
                else:
                    elements[-1][2].append((words[2], words[1], None))
            elif words[0] == "end_header":
                break
        body = f.read()
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise CloudError(f"unknown PLY format {fmt!r}")
    names = [e[0] for e in elements]
    if "vertex" not in names:
        raise CloudError("PLY file has no vertex element")
    if fmt == "ascii":
        tokens = body.split()
        pos = 0
        for name, count, props in elements:
            if name == "vertex":
                if any(p[2] is not None for p in props):
                    raise CloudError("PLY vertex element with list properties")
                k = len(props)
                block = np.array(tokens[pos:pos + k * count], dtype=float)
                if block.size != k * count:
                    raise CloudError(f"PLY data ends before its {count} vertices")
                return _ply_xyz(block.reshape(count, k), [p[0] for p in props])
            for _ in range(count):  # skip an element, lists included
                for _prop, _t, lst in props:
                    pos += 1 + (int(float(tokens[pos])) if lst else 0)
    order = "<" if fmt == "binary_little_endian" else ">"
    pos = 0
    for name, count, props in elements:
        if all(p[2] is None for p in props):
            dtype = np.dtype([(p[0], order + _PLY_TYPES[p[1]]) for p in props])
            if name == "vertex":
                if len(body) < pos + count * dtype.itemsize:
                    raise CloudError(f"PLY data ends before its {count} vertices")
                rec = np.frombuffer(body, dtype=dtype, count=count, offset=pos)
                missing = [c for c in "xyz" if c not in dtype.names]
                if missing:
                    raise CloudError(f"PLY vertices have no {', '.join(missing)} property")
                return np.column_stack([rec[c].astype(float) for c in "xyz"])
            pos += count * dtype.itemsize
        else:
            if name == "vertex":
                raise CloudError("PLY vertex element with list properties")
            for _ in range(count):  # an element with lists (faces) before the vertices
                for _prop, t, lst in props:
                    if lst is None:
                        pos += np.dtype(_PLY_TYPES[t]).itemsize
                    else:
                        ct = np.dtype(order + _PLY_TYPES[lst[0]])
                        n = int(np.frombuffer(body, ct, 1, pos)[0])
                        pos += ct.itemsize + n * np.dtype(_PLY_TYPES[lst[1]]).itemsize
    raise CloudError("PLY vertex element not found")  # pragma: no cover


def _ply_xyz(block: np.ndarray, names: list[str]) -> np.ndarray:
    missing = [c for c in "xyz" if c not in names]
    if missing:
        raise CloudError(f"PLY vertices have no {', '.join(missing)} property")
    return block[:, [names.index(c) for c in "xyz"]]


# -- VTK legacy ------------------------------------------------------------------------
_VTK_TYPES = {"float": "f4", "double": "f8", "int": "i4", "unsigned_int": "u4", "long": "i8",
              "unsigned_long": "u8", "short": "i2", "unsigned_short": "u2", "char": "i1",
              "unsigned_char": "u1", "vtktypeint64": "i8", "vtktypeuint64": "u8"}


def _read_vtk_legacy(path: str) -> np.ndarray:
    with open(path, "rb") as f:
        data = f.read()
    lines = data.split(b"\n", 4)
    if len(lines) < 4 or not lines[0].lower().startswith(b"# vtk datafile"):
        raise CloudError("not a legacy VTK file (no '# vtk DataFile' line)")
    binary = lines[2].strip().upper() == b"BINARY"
    m = re.search(rb"^[ \t]*POINTS[ \t]+(\d+)[ \t]+(\w+)[ \t]*\r?\n", data, flags=re.M)
    if m is None:
        raise CloudError("the VTK file has no POINTS")
    n, vtype = int(m.group(1)), m.group(2).decode().lower()
    if vtype not in _VTK_TYPES:
        raise CloudError(f"unknown VTK point type {vtype!r}")
    start = m.end()
    if binary:
        dtype = np.dtype(">" + _VTK_TYPES[vtype])
        if len(data) < start + 3 * n * dtype.itemsize:
            raise CloudError(f"the VTK data ends before its {n} points")
        return np.frombuffer(data, dtype, 3 * n, start).astype(float).reshape(n, 3)
    tokens = data[start:].split(maxsplit=3 * n)
    values = np.array(tokens[:3 * n], dtype=float)
    if values.size != 3 * n:
        raise CloudError(f"the VTK data ends before its {n} points")
    return values.reshape(n, 3)


# -- VTK XML (.vtu, .vtp) --------------------------------------------------------------
_XML_TYPES = {"Float32": "f4", "Float64": "f8", "Int8": "i1", "UInt8": "u1", "Int16": "i2",
              "UInt16": "u2", "Int32": "i4", "UInt32": "u4", "Int64": "i8", "UInt64": "u8"}


def _read_vtk_xml(path: str) -> np.ndarray:
    with open(path, "rb") as f:
        raw = f.read()
    appended = b""
    # appended raw data is not XML: cut it out before parsing, keep it aside
    m = re.search(rb"<AppendedData[^>]*>\s*_", raw)
    if m is not None:
        end = raw.rfind(b"</AppendedData>")
        appended = raw[m.end():end if end > m.end() else len(raw)]
        raw = raw[:m.start()] + b'<AppendedData encoding="raw"/></VTKFile>' \
            if b'encoding="base64"' not in raw[m.start():m.end()] else raw
    root = ET.fromstring(raw)
    if root.tag != "VTKFile":
        raise CloudError("not a VTK XML file")
    order = "<" if root.get("byte_order", "LittleEndian") == "LittleEndian" else ">"
    header = np.dtype(order + _XML_TYPES[root.get("header_type", "UInt32")])
    compressor = root.get("compressor")
    if compressor not in (None, "", "vtkZLibDataCompressor"):
        raise CloudError(f"unsupported compressor {compressor}")
    pieces = root.findall("./*/Piece")
    if not pieces:
        raise CloudError("the VTK XML file has no Piece")
    app = root.find("AppendedData")
    if app is not None and app.get("encoding") == "base64":
        text = (app.text or "").strip()
        appended = text[1:].encode() if text.startswith("_") else text.encode()
    out = []
    for piece in pieces:
        n = int(piece.get("NumberOfPoints", "0"))
        arr = piece.find("Points/DataArray")
        if arr is None:
            if n == 0:
                continue
            raise CloudError("a Piece has no Points")
        dtype = np.dtype(order + _XML_TYPES[arr.get("type", "Float32")])
        ncomp = int(arr.get("NumberOfComponents", "1"))
        if ncomp != 3:
            raise CloudError(f"Points have {ncomp} components, expected 3")
        fmt = arr.get("format", "ascii")
        if fmt == "ascii":
            values = np.array((arr.text or "").split(), dtype=float)
        elif fmt == "binary":
            values = _xml_binary((arr.text or "").strip().encode(), dtype, header, compressor,
                                 base64_encoded=True)
        elif fmt == "appended":
            offset = int(arr.get("offset", "0"))
            is_b64 = app is not None and app.get("encoding") == "base64"
            chunk = appended[offset:]
            values = _xml_binary(chunk, dtype, header, compressor, base64_encoded=is_b64)
        else:
            raise CloudError(f"unknown DataArray format {fmt!r}")
        if values.size < 3 * n:
            raise CloudError(f"the Points hold {values.size} values for {n} points")
        out.append(np.asarray(values[:3 * n], dtype=float).reshape(n, 3))
    if not out:
        return np.empty((0, 3))
    return np.concatenate(out)


def _b64(data: bytes, nbytes: int) -> tuple[bytes, int]:
    """Decode the base64 chars that encode ``nbytes`` bytes; return them and the chars used."""
    nchars = 4 * ((nbytes + 2) // 3)
    return base64.b64decode(data[:nchars]), nchars


def _xml_binary(data: bytes, dtype: np.dtype, header: np.dtype, compressor,
                base64_encoded: bool) -> np.ndarray:
    hs = header.itemsize
    if not compressor:
        if base64_encoded:
            # header and data are one base64 stream (VTK), or two (some writers)
            full = base64.b64decode(data)
            size = int(np.frombuffer(full[:hs], header)[0])
            if len(full) >= hs + size:
                body = full[hs:hs + size]
            else:
                _, used = _b64(data, hs)
                body = base64.b64decode(data[used:])[:size]
        else:
            size = int(np.frombuffer(data[:hs], header)[0])
            body = data[hs:hs + size]
        return np.frombuffer(body, dtype)
    # zlib: [nblocks, block size, last block size, compressed sizes...] then the blocks
    if base64_encoded:
        first, _ = _b64(data, hs)
        nblocks = int(np.frombuffer(first[:hs], header)[0])
        head, used = _b64(data, hs * (3 + nblocks))
        sizes = np.frombuffer(head[:hs * (3 + nblocks)], header)[3:]
        blocks = base64.b64decode(data[used:])
    else:
        nblocks = int(np.frombuffer(data[:hs], header)[0])
        sizes = np.frombuffer(data[:hs * (3 + nblocks)], header)[3:]
        blocks = data[hs * (3 + nblocks):]
    parts, pos = [], 0
    for s in sizes.astype(np.int64):
        parts.append(zlib.decompress(blocks[pos:pos + s]))
        pos += s
    return np.frombuffer(b"".join(parts), dtype)


__all__ = ["SUFFIXES", "CloudError", "CloudNotFoundError", "read_cloud"]

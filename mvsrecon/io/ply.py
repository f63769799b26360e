"""PLY point clouds and triangle meshes.

We write binary little-endian PLY with the property names and types COLMAP and open3d read:
``x y z`` float, ``nx ny nz`` float, ``red green blue`` uchar, then any extra per-point
``float`` or ``uchar`` properties (COLMAP's reader accepts only float, double and uchar).
Meshes add ``element face`` with ``property list uchar int vertex_indices``.

The reader takes ascii, binary little- and big-endian files with any element and property
layout, and returns a dict of arrays:

* ``xyz`` (N,3) float32 (float64 if stored as double),
* ``normals`` (N,3) float32 when ``nx ny nz`` exist,
* ``rgb`` (N,3) uint8 when ``red green blue`` (or ``r g b``, ``diffuse_red``...) exist,
* ``faces`` (F,3) int32 when an element ``face`` exists (polygons are fan-triangulated),
* every other vertex property under its own name, (N,) in its stored dtype.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from ..errors import FormatError, InputError
from .atomic import atomic_path

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_FORMATS = {"ascii": None, "binary_little_endian": "<", "binary_big_endian": ">"}
_COLOR_NAMES = [("red", "green", "blue"), ("r", "g", "b"),
                ("diffuse_red", "diffuse_green", "diffuse_blue")]
_RESERVED = {"x", "y", "z", "nx", "ny", "nz", "red", "green", "blue"}
_FACE_LISTS = ("vertex_indices", "vertex_index")


@dataclass
class _Property:
    name: str
    dtype: str  # numpy code without byte order, e.g. "f4"
    count_dtype: str | None = None  # set for list properties


@dataclass
class _Element:
    name: str
    count: int
    properties: list[_Property] = field(default_factory=list)

    @property
    def has_lists(self) -> bool:
        return any(p.count_dtype for p in self.properties)


# --------------------------------------------------------------------------- writing

def _vertex_fields(xyz, rgb, normals, extra) -> tuple[list[tuple[str, str]], list[np.ndarray]]:
    """Validated (name, dtype) pairs and columns, in COLMAP's property order."""
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must be (N,3), got {xyz.shape}")
    n = len(xyz)
    fields: list[tuple[str, str]] = []
    columns: list[np.ndarray] = []

    def add(name: str, dtype: str, column: np.ndarray) -> None:
        fields.append((name, dtype))
        columns.append(column)

    for i, name in enumerate("xyz"):
        add(name, "<f4", xyz[:, i])
    if normals is not None:
        normals = np.asarray(normals)
        if normals.shape != (n, 3):
            raise ValueError(f"normals must be ({n},3), got {normals.shape}")
        for i, name in enumerate(("nx", "ny", "nz")):
            add(name, "<f4", normals[:, i])
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (n, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be ({n},3) uint8, got {rgb.dtype} {rgb.shape}")
        for i, name in enumerate(("red", "green", "blue")):
            add(name, "u1", rgb[:, i])
    for name, values in (extra or {}).items():
        values = np.asarray(values)
        if not name or any(c.isspace() for c in name) or name in _RESERVED or name in dict(fields):
            raise ValueError(f"bad or duplicate extra PLY property name {name!r}")
        if values.shape != (n,):
            raise ValueError(f"extra property {name!r} must be ({n},), got {values.shape}")
        if values.dtype == np.bool_ or values.dtype == np.uint8:
            add(name, "u1", values.astype(np.uint8))
        elif np.issubdtype(values.dtype, np.integer) and (n == 0 or (values.min() >= 0 and values.max() <= 255)):
            add(name, "u1", values.astype(np.uint8))
        elif np.issubdtype(values.dtype, np.number):
            add(name, "<f4", values)
        else:
            raise ValueError(f"extra property {name!r} must be numeric, got {values.dtype}")
    return fields, columns


def _ply_type(dtype: str) -> str:
    return {"<f4": "float", "u1": "uchar", "<i4": "int"}[dtype]


def _pack(fields: list[tuple[str, str]], columns: list[np.ndarray], n: int) -> np.ndarray:
    table = np.zeros(n, dtype=np.dtype(fields))  # calloc: no slow first touch of huge pages
    for (name, _), column in zip(fields, columns):
        table[name] = column
    return table


def _write(path: Path, header_lines: list[str], tables: Iterable[np.ndarray]) -> Path:
    """Write the header, then each table's bytes (tables may be produced one at a time)."""
    header = "\n".join(["ply", "format binary_little_endian 1.0", "comment written by mvsrecon",
                        *header_lines, "end_header"]) + "\n"
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(header.encode("ascii"))
            for table in tables:
                f.write(np.ascontiguousarray(table).data)
    return path


def write_ply(path: str | Path, xyz: np.ndarray, rgb: np.ndarray | None = None,
              normals: np.ndarray | None = None,
              extra: dict[str, np.ndarray] | None = None) -> Path:
    """Write a point cloud as binary little-endian PLY, atomically.

    xyz (N,3) (stored float32), rgb (N,3) uint8, normals (N,3) (stored float32), extra
    {name: (N,)}: bool/uint8 and integer arrays within 0..255 are stored as uchar, other
    numbers as float. Returns the path.
    """
    return write_ply_parts(path, [{"xyz": xyz, "rgb": rgb, "normals": normals, "extra": extra}])


def write_ply_parts(path: str | Path, parts: list[dict]) -> Path:
    """Write the concatenation of ``parts`` as one binary PLY, atomically, packing one part at a
    time (no copy of the whole cloud). Each part is a dict of :func:`write_ply`'s arguments
    (``xyz``, optional ``rgb``, ``normals``, ``extra``) with the same properties; extra integer
    columns should come as uint8 where they are to be stored as uchar (decided per part)."""
    if not parts:
        raise ValueError("write_ply_parts needs at least one part")
    fields = _vertex_fields(parts[0]["xyz"], parts[0].get("rgb"), parts[0].get("normals"), parts[0].get("extra"))[0]
    n = sum(len(p["xyz"]) for p in parts)
    lines = [f"element vertex {n}"] + [f"property {_ply_type(t)} {name}" for name, t in fields]

    def tables():
        for p in parts:
            got, columns = _vertex_fields(p["xyz"], p.get("rgb"), p.get("normals"), p.get("extra"))
            if got != fields:
                raise ValueError(f"parts differ in their PLY properties: {got} vs {fields}")
            yield _pack(fields, columns, len(columns[0]))

    return _write(Path(path), lines, tables())


def write_mesh_ply(path: str | Path, vertices: np.ndarray, faces: np.ndarray,
                   rgb: np.ndarray | None = None) -> Path:
    """Write a triangle mesh: vertices (N,3), faces (F,3) vertex indices, rgb (N,3) uint8."""
    fields, columns = _vertex_fields(vertices, rgb, None, None)
    n = len(columns[0])
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be (F,3), got {faces.shape}")
    if len(faces) and (faces.min() < 0 or faces.max() >= n):
        raise ValueError(f"face indices must lie in [0, {n}), got [{faces.min()}, {faces.max()}]")
    face_table = np.empty(len(faces), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face_table["n"] = 3
    face_table["v"] = faces
    lines = ([f"element vertex {n}"] + [f"property {_ply_type(t)} {name}" for name, t in fields]
             + [f"element face {len(faces)}", "property list uchar int vertex_indices"])
    return _write(Path(path), lines, [_pack(fields, columns, n), face_table])


# --------------------------------------------------------------------------- reading

def _parse_header(data: bytes, path: Path) -> tuple[str | None, list[_Element], int]:
    """Returns (byte order or None for ascii, elements, offset of the first data byte)."""
    if not data.startswith(b"ply"):
        raise FormatError("not a PLY file (does not start with 'ply')", path)
    end = data.find(b"end_header")
    if end < 0:
        raise FormatError("PLY header has no 'end_header' line", path)
    offset = end + len(b"end_header")
    if data[offset:offset + 2] == b"\r\n":
        offset += 2
    elif data[offset:offset + 1] in (b"\n", b"\r"):
        offset += 1
    order: str | None = "missing"
    elements: list[_Element] = []
    lines = data[:end].decode("ascii", errors="replace").splitlines()
    for number, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        bad = FormatError(f"malformed PLY header line {number}: {line.strip()!r}", path)
        if words[0] == "format":
            if len(words) < 2 or words[1] not in _FORMATS:
                raise bad
            order = _FORMATS[words[1]]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise bad
            elements.append(_Element(words[1], int(words[2])))
        elif words[0] == "property":
            if not elements:
                raise bad
            if len(words) == 5 and words[1] == "list" and words[2] in _TYPES and words[3] in _TYPES:
                elements[-1].properties.append(_Property(words[4], _TYPES[words[3]], _TYPES[words[2]]))
            elif len(words) == 3 and words[1] in _TYPES:
                elements[-1].properties.append(_Property(words[2], _TYPES[words[1]]))
            else:
                raise bad
        else:
            raise bad
    if order == "missing":
        raise FormatError("PLY header has no 'format' line", path)
    return order, elements, offset


def _read_binary_element(data: bytes, offset: int, element: _Element, order: str,
                         path: Path) -> tuple[dict[str, np.ndarray], int]:
    """Parse one element. Returns ({property: column}, offset after it).

    List properties come back as a list of (k,) arrays, or (count,k) when every row has the
    same length (the common case, parsed in one go).
    """
    truncated = FormatError(f"PLY file is truncated inside element {element.name!r}", path)
    if not element.has_lists:
        dtype = np.dtype([(p.name, order + p.dtype) for p in element.properties])
        size = dtype.itemsize * element.count
        if offset + size > len(data):
            raise truncated
        table = np.frombuffer(data, dtype=dtype, count=element.count, offset=offset)
        return {p.name: table[p.name] for p in element.properties}, offset + size
    if element.count == 0:
        return {p.name: np.zeros((0, 3)) for p in element.properties}, offset
    # fast path: take the list lengths of the first row for every row, then verify
    fields, pos = [], offset
    for p in element.properties:
        if p.count_dtype:
            ct = np.dtype(order + p.count_dtype)
            if pos + ct.itemsize > len(data):
                raise truncated
            k = int(np.frombuffer(data, ct, count=1, offset=pos)[0])
            fields += [(p.name + "#n", ct), (p.name, np.dtype(order + p.dtype), (k,))]
            pos += ct.itemsize + k * np.dtype(p.dtype).itemsize
        else:
            fields.append((p.name, np.dtype(order + p.dtype)))
            pos += np.dtype(p.dtype).itemsize
    dtype = np.dtype(fields)
    if offset + dtype.itemsize * element.count <= len(data):
        table = np.frombuffer(data, dtype=dtype, count=element.count, offset=offset)
        if all((table[p.name + "#n"] == dtype[p.name].shape[0]).all()
               for p in element.properties if p.count_dtype):
            return ({p.name: table[p.name] for p in element.properties},
                    offset + dtype.itemsize * element.count)
    # slow path: rows of varying length
    columns: dict[str, list] = {p.name: [] for p in element.properties}
    pos = offset
    for _ in range(element.count):
        for p in element.properties:
            k = 1
            if p.count_dtype:
                ct = np.dtype(order + p.count_dtype)
                if pos + ct.itemsize > len(data):
                    raise truncated
                k = int(np.frombuffer(data, ct, count=1, offset=pos)[0])
                pos += ct.itemsize
            vt = np.dtype(order + p.dtype)
            if pos + k * vt.itemsize > len(data):
                raise truncated
            values = np.frombuffer(data, vt, count=k, offset=pos)
            columns[p.name].append(values if p.count_dtype else values[0])
            pos += k * vt.itemsize
    return {name: (np.array(v) if not element.properties[i].count_dtype else v)
            for i, (name, v) in enumerate(columns.items())}, pos


def _read_ascii_element(tokens: list[bytes], cursor: int, element: _Element,
                        path: Path) -> tuple[dict[str, np.ndarray], int]:
    truncated = FormatError(f"PLY file is truncated inside element {element.name!r}", path)
    try:
        if not element.has_lists:
            width = len(element.properties)
            end = cursor + width * element.count
            if end > len(tokens):
                raise truncated
            table = np.array(tokens[cursor:end], dtype=np.float64).reshape(element.count, width)
            return ({p.name: table[:, i].astype(p.dtype) for i, p in enumerate(element.properties)},
                    end)
        columns: dict[str, list] = {p.name: [] for p in element.properties}
        for _ in range(element.count):
            for p in element.properties:
                if p.count_dtype:
                    k = int(float(tokens[cursor]))
                    values = np.array(tokens[cursor + 1:cursor + 1 + k], dtype=np.float64)
                    if len(values) != k:
                        raise truncated
                    columns[p.name].append(values.astype(p.dtype))
                    cursor += 1 + k
                else:
                    columns[p.name].append(float(tokens[cursor]))
                    cursor += 1
    except IndexError as e:
        raise truncated from e
    except ValueError as e:
        raise FormatError(f"PLY element {element.name!r} holds a value that is not a number ({e})",
                          path) from e
    out = {}
    for p in element.properties:
        v = columns[p.name]
        out[p.name] = v if p.count_dtype else np.array(v, dtype=p.dtype)
    return out, cursor


def _triangles(lists, path: Path) -> np.ndarray:
    """Face index lists -> (F,3) int32, fan-triangulating polygons with more than 3 corners."""
    if isinstance(lists, np.ndarray) and lists.ndim == 2:
        if lists.shape[1] == 3:
            return lists.astype(np.int32)
        lists = list(lists)
    tris = []
    for poly in lists:
        if len(poly) < 3:
            raise FormatError(f"PLY face with {len(poly)} vertices", path)
        for i in range(1, len(poly) - 1):
            tris.append((poly[0], poly[i], poly[i + 1]))
    return np.array(tris, dtype=np.int32).reshape(-1, 3)


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Read a PLY point cloud or mesh (ascii or binary) into a dict of arrays (see module doc)."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError as e:
        raise InputError("PLY file not found", path) from e
    except OSError as e:
        raise InputError(f"cannot read PLY file: {e.strerror}", path) from e
    order, elements, offset = _parse_header(data, path)
    parsed: dict[str, dict] = {}
    if order is None:
        tokens = data[offset:].split()
        cursor = 0
        for element in elements:
            parsed[element.name], cursor = _read_ascii_element(tokens, cursor, element, path)
    else:
        for element in elements:
            parsed[element.name], offset = _read_binary_element(data, offset, element, order, path)

    vertex = parsed.get("vertex")
    if vertex is None or not all(k in vertex for k in "xyz"):
        raise FormatError("PLY file has no vertex element with x, y, z properties", path)
    out: dict[str, np.ndarray] = {}
    used = {"x", "y", "z"}
    xyz_dtype = np.float64 if any(vertex[k].dtype == np.float64 for k in "xyz") else np.float32
    out["xyz"] = np.stack([vertex[k] for k in "xyz"], axis=1).astype(xyz_dtype)
    if all(k in vertex for k in ("nx", "ny", "nz")):
        out["normals"] = np.stack([vertex[k] for k in ("nx", "ny", "nz")], axis=1).astype(np.float32)
        used |= {"nx", "ny", "nz"}
    for names in _COLOR_NAMES:
        if all(k in vertex for k in names):
            out["rgb"] = np.stack([vertex[k] for k in names], axis=1).astype(np.uint8)
            used |= set(names)
            break
    for name, column in vertex.items():
        if name not in used and isinstance(column, np.ndarray) and column.ndim == 1:
            out[name] = np.ascontiguousarray(column).astype(column.dtype.newbyteorder("="))
    face = parsed.get("face")
    if face is not None:
        key = next((k for k in _FACE_LISTS if k in face), None)
        if key is None:
            raise FormatError("PLY face element has no vertex_indices list", path)
        out["faces"] = _triangles(face[key], path)
    return out

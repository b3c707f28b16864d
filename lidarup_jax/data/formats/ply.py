"""``.ply`` files: ascii or binary (either byte order), the ``vertex`` element's scalar properties; read and written."""

from __future__ import annotations

import numpy as np

from lidarup_jax.data.formats.common import PathLike, PointCloudFormatError
from lidarup_jax.data.formats.common import ascii_rows, parse_ascii_numbers, read_bytes, split_header

_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _header(path: PathLike, lines: list[str]) -> tuple[str, list[dict]]:
    """(format, elements): each element {"name", "count", "props": [(name, numpy code or None for a list)]}."""
    fmt = None
    elements: list[dict] = []
    for line in lines[1:-1]:
        words = line.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "format":
            if len(words) != 3 or words[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise PointCloudFormatError(path, f"malformed PLY header: bad format line {line!r}")
            fmt = words[1]
        elif words[0] == "element":
            try:
                elements.append({"name": words[1], "count": int(words[2]), "props": []})
            except (IndexError, ValueError):
                raise PointCloudFormatError(path, f"malformed PLY header: bad element line {line!r}") from None
            if elements[-1]["count"] < 0:
                raise PointCloudFormatError(path, f"malformed PLY header: negative element count in {line!r}")
        elif words[0] == "property":
            if not elements:
                raise PointCloudFormatError(path, "malformed PLY header: property before any element")
            if len(words) == 5 and words[1] == "list":
                if words[2] not in _PLY_TYPES or words[3] not in _PLY_TYPES:
                    raise PointCloudFormatError(path, f"malformed PLY header: unknown type in {line!r}")
                elements[-1]["props"].append((words[4], None))
            elif len(words) == 3 and words[1] in _PLY_TYPES:
                elements[-1]["props"].append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise PointCloudFormatError(path, f"malformed PLY header: bad property line {line!r}")
        else:
            raise PointCloudFormatError(path, f"malformed PLY header: unknown line {line!r}")
    if fmt is None:
        raise PointCloudFormatError(path, "malformed PLY header: no format line")
    return fmt, elements


def _vertex_index(path: PathLike, elements: list[dict]) -> int:
    """Position of the ``vertex`` element, checked: scalar properties with distinct names."""
    vertex_at = next((k for k, e in enumerate(elements) if e["name"] == "vertex"), None)
    if vertex_at is None:
        raise PointCloudFormatError(path, "PLY file has no 'vertex' element")
    vertex = elements[vertex_at]
    if any(code is None for _, code in vertex["props"]):
        raise PointCloudFormatError(path, "PLY vertex element has list properties, which are not supported")
    names = [n for n, _ in vertex["props"]]
    if len(set(n.lower() for n in names)) != len(names):
        raise PointCloudFormatError(path, f"malformed PLY header: repeated vertex properties {names}")
    return vertex_at


def _ascii_vertices(path: PathLike, body: bytes, elements: list[dict], vertex_at: int) -> dict:
    vertex = elements[vertex_at]
    n, names = vertex["count"], [name for name, _ in vertex["props"]]
    text_lines = body.split(b"\n")
    skip = sum(e["count"] for e in elements[:vertex_at])
    rows = [l for l in text_lines[skip:skip + n]]
    if len(rows) < n:
        raise PointCloudFormatError(path, f"truncated ASCII PLY: expected {n} vertex lines, found {len(rows)}")
    values = parse_ascii_numbers(path, b" ".join(rows), "ASCII PLY vertex data")
    if values.size != n * len(names):
        raise PointCloudFormatError(
            path, f"malformed ASCII PLY: expected {n} x {len(names)} vertex values, found {values.size}"
        )
    values = values.reshape(n, len(names))
    return {name: values[:, k].astype(code) for k, (name, code) in enumerate(vertex["props"])}


def _binary_vertices(path: PathLike, body: bytes, elements: list[dict], vertex_at: int, endian: str) -> dict:
    vertex = elements[vertex_at]
    n = vertex["count"]
    offset = 0
    for element in elements[:vertex_at]:
        if any(code is None for _, code in element["props"]):
            raise PointCloudFormatError(
                path, f"binary PLY element {element['name']!r} before 'vertex' has list properties: not supported"
            )
        offset += element["count"] * np.dtype([(nm, endian + c) for nm, c in element["props"]]).itemsize
    dtype = np.dtype([(name, endian + code) for name, code in vertex["props"]])
    need = offset + n * dtype.itemsize
    if len(body) < need:
        raise PointCloudFormatError(path, f"truncated binary PLY: {n} vertices need {need} bytes of data, found {len(body)}")
    table = np.frombuffer(body, dtype=dtype, count=n, offset=offset)
    return {name: table[name].astype(table[name].dtype.newbyteorder("=")) for name, _ in vertex["props"]}


def read_ply(path: PathLike):
    """(fields: the vertex element's properties, name -> (N,) array, None)."""
    data = read_bytes(path)
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r\n")):
        raise PointCloudFormatError(path, "not a PLY file (it does not start with 'ply')")
    lines, body_at = split_header(path, data, lambda l: l == "end_header")
    fmt, elements = _header(path, lines)
    vertex_at = _vertex_index(path, elements)
    body = data[body_at:]
    if fmt == "ascii":
        return _ascii_vertices(path, body, elements, vertex_at), None
    endian = "<" if fmt == "binary_little_endian" else ">"
    return _binary_vertices(path, body, elements, vertex_at, endian), None


_PLY_CODE = {"f4": "float", "f8": "double", "i1": "char", "i2": "short", "i4": "int",
             "u1": "uchar", "u2": "ushort", "u4": "uint"}


def ply_bytes(path, table: np.ndarray, binary: bool) -> bytes:
    lines = ["ply", "format " + ("binary_little_endian 1.0" if binary else "ascii 1.0"),
             "comment written by lidarup_jax", f"element vertex {table.shape[0]}"]
    for name in table.dtype.names:
        code = table.dtype[name].str[1:]
        if code not in _PLY_CODE:
            raise PointCloudFormatError(path, f"PLY cannot store extra field {name!r} of type {table.dtype[name]}")
        lines.append(f"property {_PLY_CODE[code]} {name}")
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii")
    return header + (table.tobytes() if binary else ascii_rows(table))


def ply_extras(path, extras: dict) -> dict:
    """PLY has no 64-bit integers: narrow int64/uint64 extra fields to 32 bits when they fit."""
    out = {}
    for name, arr in extras.items():
        if arr.dtype.kind in "iu" and arr.dtype.itemsize == 8:
            narrow = np.int32 if arr.dtype.kind == "i" else np.uint32
            info = np.iinfo(narrow)
            if arr.size and (arr.min() < info.min or arr.max() > info.max):
                raise PointCloudFormatError(path, f"extra field {name!r} does not fit PLY's 32-bit integers")
            arr = arr.astype(narrow)
        out[name] = arr
    return out

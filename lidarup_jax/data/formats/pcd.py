"""PCL ``.pcd`` files: ``DATA ascii`` or ``binary``, any PCL field types and counts; read and written."""

from __future__ import annotations

import numpy as np

from lidarup_jax.data.formats.common import PathLike, PointCloudFormatError
from lidarup_jax.data.formats.common import ascii_rows, parse_ascii_numbers, read_bytes, split_header

_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _header(path: PathLike, lines: list[str]) -> dict[str, list[str]]:
    """Header keyword (upper case) -> its values; FIELDS, SIZE, TYPE and DATA must be there."""
    header: dict[str, list[str]] = {}
    for line in lines:
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if key not in header:
            raise PointCloudFormatError(path, f"malformed PCD header: no {key} line")
    return header


def _layout(path: PathLike, header: dict[str, list[str]]):
    """(numpy record fields [(label, dtype[, (count,)])], per-field counts, number of points).

    PCL's ``_`` padding fields get the labels ``__pad{k}``.
    """
    names = header["FIELDS"]
    n_fields = len(names)
    try:
        sizes = [int(s) for s in header["SIZE"]]
        counts = [int(c) for c in header.get("COUNT", ["1"] * n_fields)]
        width = int(header.get("WIDTH", ["0"])[0])
        height = int(header.get("HEIGHT", ["1"])[0])
        points = int(header["POINTS"][0]) if "POINTS" in header else width * height
    except (ValueError, IndexError):
        raise PointCloudFormatError(path, "malformed PCD header: SIZE/COUNT/WIDTH/HEIGHT/POINTS must be integers") from None
    types = [t.upper() for t in header["TYPE"]]
    if not (len(sizes) == len(types) == len(counts) == n_fields) or n_fields == 0:
        raise PointCloudFormatError(
            path, f"malformed PCD header: FIELDS/SIZE/TYPE/COUNT have {n_fields}/{len(sizes)}/{len(types)}/{len(counts)} entries"
        )
    if points < 0 or any(c < 1 for c in counts):
        raise PointCloudFormatError(path, "malformed PCD header: negative POINTS or COUNT < 1")
    if "WIDTH" in header and width * height != points:
        raise PointCloudFormatError(path, f"malformed PCD header: POINTS {points} != WIDTH*HEIGHT {width}*{height}")
    real = [n for n in names if n != "_"]
    if len(set(n.lower() for n in real)) != len(real):
        raise PointCloudFormatError(path, f"malformed PCD header: repeated field names {names}")
    dtype_fields = []
    for k, (name, size, typ, count) in enumerate(zip(names, sizes, types, counts)):
        code = _PCD_TYPES.get((typ, size))
        if code is None:
            raise PointCloudFormatError(path, f"malformed PCD header: field {name!r} has unsupported TYPE {typ} SIZE {size}")
        label = name if name != "_" else f"__pad{k}"
        dtype_fields.append((label, "<" + code, (count,)) if count > 1 else (label, "<" + code))
    return dtype_fields, counts, points


def _ascii_table(path: PathLike, body: bytes, dtype_fields, counts, points: int) -> np.ndarray:
    values = parse_ascii_numbers(path, body, "ASCII PCD data")
    per_point = sum(counts)
    if values.size != points * per_point:
        problem = "truncated" if values.size < points * per_point else "too much"
        raise PointCloudFormatError(
            path, f"{problem} ASCII PCD data: expected {points} x {per_point} values, found {values.size}"
        )
    values = values.reshape(points, per_point)
    table = np.empty(points, dtype=np.dtype(dtype_fields))
    col = 0
    for (label, *_), count in zip(dtype_fields, counts):
        chunk = values[:, col:col + count]
        table[label] = chunk[:, 0] if count == 1 else chunk
        col += count
    return table


def _table(path: PathLike, body: bytes, mode: str, dtype_fields, counts, points: int) -> np.ndarray:
    """The (points,) record array of the data section in `mode` ("binary" or "ascii")."""
    if mode == "binary":
        dtype = np.dtype(dtype_fields)
        need = points * dtype.itemsize
        if len(body) < need:
            raise PointCloudFormatError(
                path, f"truncated binary PCD: {points} points need {need} bytes of data, found {len(body)}"
            )
        return np.frombuffer(body, dtype=dtype, count=points)
    if mode == "ascii":
        return _ascii_table(path, body, dtype_fields, counts, points)
    if mode == "binary_compressed":
        raise PointCloudFormatError(
            path, "DATA binary_compressed (LZF) PCD is not supported; re-save it as binary or ascii (e.g. pcl_convert_pcd_ascii_binary)"
        )
    raise PointCloudFormatError(path, f"malformed PCD header: unknown DATA mode {mode!r}")


def read_pcd(path: PathLike):
    """(fields: name -> (N,) array, None): a field with COUNT k becomes ``name_0 .. name_{k-1}``."""
    data = read_bytes(path)
    lines, body_at = split_header(path, data, lambda l: l.upper().startswith("DATA"))
    header = _header(path, lines)
    dtype_fields, counts, points = _layout(path, header)
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    table = _table(path, data[body_at:], mode, dtype_fields, counts, points)
    fields = {}
    for (label, *_), count in zip(dtype_fields, counts):
        if label.startswith("__pad"):
            continue
        column = np.array(table[label])
        if count == 1:
            fields[label] = column
        else:
            for j in range(count):
                fields[f"{label}_{j}"] = column[:, j]
    return fields, None


_PCD_CODE = {"f4": ("F", 4), "f8": ("F", 8), "i1": ("I", 1), "i2": ("I", 2), "i4": ("I", 4), "i8": ("I", 8),
             "u1": ("U", 1), "u2": ("U", 2), "u4": ("U", 4), "u8": ("U", 8)}


def pcd_bytes(path, table: np.ndarray, binary: bool) -> bytes:
    names = table.dtype.names
    codes = [_PCD_CODE[table.dtype[n].str[1:]] for n in names]
    n = table.shape[0]
    header = "\n".join([
        "# .PCD v0.7 - Point Cloud Data file format (written by lidarup_jax)",
        "VERSION 0.7",
        "FIELDS " + " ".join(names),
        "SIZE " + " ".join(str(s) for _, s in codes),
        "TYPE " + " ".join(t for t, _ in codes),
        "COUNT " + " ".join("1" for _ in names),
        f"WIDTH {n}",
        "HEIGHT 1",
        "VIEWPOINT 0 0 0 1 0 0 0",
        f"POINTS {n}",
        "DATA " + ("binary" if binary else "ascii"),
    ]) + "\n"
    return header.encode("ascii") + (table.tobytes() if binary else ascii_rows(table))

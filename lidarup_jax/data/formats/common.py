"""What the point-cloud readers and writers share: the error, byte and header helpers, the record table.

`PointCloudFormatError` names the file first (``str(err)`` starts with the path). The writers
build one structured array (`record_table`: x, y, z, intensity float32, then the extra fields) and
write it with `write_file`, atomically.
"""

from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Callable, Union

import numpy as np

from lidarup_jax.io.fileio import atomic_write

PathLike = Union[str, os.PathLike]


class PointCloudFormatError(ValueError):
    """A point-cloud file could not be read or written; ``str(err)`` starts with the path.

    Attributes:
      path: the file.
      problem: what is wrong with it.
    """

    def __init__(self, path: PathLike, problem: str):
        self.path = os.fspath(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")

    def __reduce__(self):
        return (type(self), (self.path, self.problem))


def read_bytes(path: PathLike) -> bytes:
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        raise PointCloudFormatError(path, "no such file") from None
    except IsADirectoryError:
        raise PointCloudFormatError(path, "is a directory, not a point-cloud file") from None
    if not data:
        raise PointCloudFormatError(path, "empty file")
    return data


def split_header(path: PathLike, data: bytes, end_marker: Callable[[str], bool], limit: int = 1 << 16):
    """Header lines (decoded) and the byte offset where the body starts."""
    lines, pos = [], 0
    while True:
        nl = data.find(b"\n", pos)
        if nl < 0:
            raise PointCloudFormatError(path, "malformed header: ended before its last line")
        raw = data[pos:nl]
        try:
            line = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            raise PointCloudFormatError(path, f"malformed header: non-ASCII bytes at offset {pos}") from None
        pos = nl + 1
        lines.append(line)
        if end_marker(line):
            return lines, pos
        if pos > limit:
            raise PointCloudFormatError(path, "malformed header: no end of header in the first 64 KiB")


def parse_ascii_numbers(path: PathLike, text: bytes, what: str) -> np.ndarray:
    try:
        return np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise PointCloudFormatError(path, f"malformed {what}: a value is not a number") from None


def record_table(pts: np.ndarray, extras: dict) -> np.ndarray:
    """(N,) little-endian record array: x, y, z, intensity (float32, from (N, 4) points), then the extras."""
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")]
    dtype += [(name, arr.dtype.newbyteorder("<").str) for name, arr in extras.items()]
    table = np.empty(pts.shape[0], dtype=dtype)
    for k, axis in enumerate(("x", "y", "z", "intensity")):
        table[axis] = pts[:, k]
    for name, arr in extras.items():
        table[name] = arr
    return table


def ascii_rows(table: np.ndarray) -> bytes:
    """A record array as ASCII lines, one per record (floats round-trip exactly, ints as %d)."""
    fmts = []
    for name in table.dtype.names:
        kind = table.dtype[name]
        fmts.append("%.9g" if kind == np.float32 else "%.17g" if kind.kind == "f" else "%d")
    buf = io.StringIO()
    if table.shape[0]:
        np.savetxt(buf, table, fmt=fmts, delimiter=" ")
    return buf.getvalue().encode("ascii")


def write_file(path: PathLike, payload: Callable[[io.BufferedWriter], None]) -> None:
    """`lidarup_jax.io.fileio.atomic_write`, with a missing folder as a `PointCloudFormatError`."""
    try:
        atomic_write(path, payload)
    except FileNotFoundError as exc:
        raise PointCloudFormatError(path, f"folder {Path(path).parent} does not exist") from exc

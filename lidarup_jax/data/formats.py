"""Point-cloud files: KITTI / nuScenes ``.bin``, ``.pcd``, ``.ply``, ``.npy`` and ``.npz``.

Every reader returns float32 (N, 4): x, y, z [m], reflectance in [0, 1]. Problems with a file
raise `PointCloudFormatError` (a ValueError) whose message starts with the file's path.

Formats (chosen by extension, or by ``fmt=``):

* ``.bin``: headerless little-endian float32 records. KITTI: (N, 4) x, y, z, reflectance
  [0, 1]. nuScenes: (N, 5) x, y, z, intensity [0, 255], ring index; intensity / 255 becomes
  the reflectance and the ring is the extra field ``"ring"``. Which one a ``.bin`` is:

  1. ``columns=4`` / ``columns=5`` (or ``fmt="kitti"`` / ``fmt="nuscenes"``) decide;
  2. a name ending in ``.pcd.bin`` is nuScenes (their naming);
  3. otherwise the size decides when it is a multiple of only one record size (16 or 20 bytes);
     a 20-byte-only file must also look like nuScenes (see 4);
  4. when it is a multiple of both (N a multiple of 5 resp. 4), the content decides: nuScenes if
     column 5 is an integer ring index in [0, 255] and column 4 an intensity in [0, 255]
     while the KITTI reading has reflectance outside [0, 1]; KITTI if the KITTI reading has
     reflectance in [0, 1] and the nuScenes reading does not look like rings; if both readings
     are plausible KITTI wins; if neither, an error asks for ``columns=``.

  A size that is a multiple of neither record (a truncated file) is an error.
* ``.pcd`` (PCL): ``DATA ascii`` or ``binary`` (``binary_compressed`` is refused with a clear
  error); any fields, any of the PCL types and counts (a field with COUNT k becomes extra fields
  ``name_0 .. name_{k-1}``; PCL's ``_`` padding fields are skipped); VIEWPOINT is ignored.
* ``.ply``: ``ascii``, ``binary_little_endian`` or ``binary_big_endian``; the ``vertex`` element's
  scalar properties (elements before it are skipped; list properties are only supported outside
  the vertex element, and in binary files only after it).
* ``.npy``: a numeric (N, >=4) array (columns 5+ become extra fields ``column_4`` ...).
* ``.npz``: an array ``points`` (N, >=4) (plus other length-N arrays as extra fields), or
  ``xyz`` (N, 3) with a reflectance array, or an organised (H, W, 3) ``xyz`` with (H, W)
  arrays (Ouster-style: ``reflectivity`` uint8); organised pixels without a return (``range_mm``
  or ``range`` == 0 when present, else xyz == 0) are dropped.

Reflectance: the first field named ``reflectance``, ``intensity``, ``i``, ``reflectivity``,
``remission`` or ``scalar_intensity`` (case-insensitive). It is scaled to [0, 1] by, in order:
an explicit ``reflectance_scale``; the format's convention (KITTI: as stored; nuScenes: / 255);
uint8 / int8 storage: / 255; otherwise by value: kept if all values are in [0, 1], / 255 if
they are in [0, 255], / 65535 if in [0, 65535], else an error asking for ``reflectance_scale``.
A file without such a field is an error unless ``fill_reflectance`` is given.

NaN/inf in x, y, z or reflectance are an error unless ``drop_nonfinite=True``.

`write_points` writes atomically (a temporary file in the same folder, then ``os.replace``), binary
by default, reflectance as a float32 field named ``intensity`` (pcd/ply), with optional extra
per-point fields.
"""

from __future__ import annotations

import io
import os
import re
from pathlib import Path
from typing import Callable, Mapping, Optional, Union

import numpy as np

from lidarup_jax.fileio import atomic_write

__all__ = [
    "PointCloudFormatError",
    "FORMATS",
    "SUPPORTED_EXTENSIONS",
    "detect_format",
    "read_points",
    "read_fields",
    "read_kitti_bin",
    "read_nuscenes_bin",
    "write_points",
]

PathLike = Union[str, os.PathLike]

FORMATS = ("kitti", "nuscenes", "pcd", "ply", "npy", "npz")
SUPPORTED_EXTENSIONS = (".bin", ".pcd.bin", ".pcd", ".ply", ".npy", ".npz")
REFLECTANCE_NAMES = ("reflectance", "intensity", "i", "reflectivity", "remission", "scalar_intensity")
_RESERVED = {"x", "y", "z", "reflectance", "intensity", "points", "xyz"}
_FIELD_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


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


# --------------------------------------------------------------------------------------------
# Format detection
# --------------------------------------------------------------------------------------------


def detect_format(path: PathLike) -> str:
    """Format name from the file name: ``"bin"`` (KITTI or nuScenes, decided on read),
    ``"nuscenes"`` (``.pcd.bin``), ``"pcd"``, ``"ply"``, ``"npy"`` or ``"npz"``."""
    name = Path(path).name.lower()
    if name.endswith(".pcd.bin"):
        return "nuscenes"
    for ext, fmt in ((".bin", "bin"), (".pcd", "pcd"), (".ply", "ply"), (".npy", "npy"), (".npz", "npz")):
        if name.endswith(ext):
            return fmt
    raise PointCloudFormatError(
        path, f"unknown point-cloud extension; supported: {', '.join(SUPPORTED_EXTENSIONS)}"
    )


def _read_format(path: PathLike, fmt: Optional[str]) -> str:
    if fmt is None:
        return detect_format(path)
    fmt = fmt.lower()
    if fmt not in FORMATS + ("bin",):
        raise PointCloudFormatError(path, f"unknown format {fmt!r}; known: {', '.join(FORMATS)}")
    return fmt


# --------------------------------------------------------------------------------------------
# Readers: each returns (fields: dict name -> (N,) array, reflectance_scale or None)
# --------------------------------------------------------------------------------------------


def _read_bytes(path: PathLike) -> bytes:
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


def _looks_like_rings(arr5: np.ndarray) -> bool:
    ring, intensity = arr5[:, 4], arr5[:, 3]
    with np.errstate(invalid="ignore"):
        return bool(
            np.all(np.isfinite(ring))
            and np.all(ring == np.round(ring))
            and np.all((ring >= 0) & (ring <= 255))
            and np.all((intensity >= 0) & (intensity <= 255))
        )


def _looks_like_kitti(arr4: np.ndarray) -> bool:
    refl = arr4[:, 3]
    with np.errstate(invalid="ignore"):
        return bool(np.all((refl >= 0) & (refl <= 1)))


def _bin_columns(path: PathLike, flat: np.ndarray, nbytes: int) -> int:
    by16, by20 = nbytes % 16 == 0, nbytes % 20 == 0
    if not by16 and not by20:
        raise PointCloudFormatError(
            path,
            f"size {nbytes} bytes is a multiple of neither 16 (KITTI x, y, z, reflectance float32) nor "
            "20 (nuScenes x, y, z, intensity, ring) bytes: truncated or not a point cloud",
        )
    rings = by20 and _looks_like_rings(flat.reshape(-1, 5))
    if not by16:
        if rings:
            return 5
        raise PointCloudFormatError(
            path,
            f"size {nbytes} bytes is not a multiple of the 16-byte KITTI record, and as 20-byte nuScenes "
            "records column 5 is not a ring index: truncated or not a point cloud",
        )
    kitti = _looks_like_kitti(flat.reshape(-1, 4))
    if kitti or not by20:
        return 4
    if rings:
        return 5
    raise PointCloudFormatError(
        path,
        "cannot tell KITTI (N, 4) from nuScenes (N, 5) records: column 4 is not a reflectance in [0, 1] "
        "and column 5 is not a ring index; pass columns=4 or columns=5",
    )


def _read_bin(path: PathLike, columns: Optional[int]):
    data = _read_bytes(path)
    nbytes = len(data)
    if nbytes % 4:
        raise PointCloudFormatError(path, f"size {nbytes} bytes is not a whole number of float32 values: truncated")
    flat = np.frombuffer(data, dtype="<f4")
    if columns is None:
        columns = 5 if Path(path).name.lower().endswith(".pcd.bin") else _bin_columns(path, flat, nbytes)
    if columns not in (4, 5):
        raise PointCloudFormatError(path, f"columns must be 4 (KITTI) or 5 (nuScenes), got {columns!r}")
    record = 4 * columns
    if nbytes % record:
        raise PointCloudFormatError(
            path, f"size {nbytes} bytes is not a multiple of the {record}-byte {columns}-column record: truncated"
        )
    arr = flat.reshape(-1, columns).astype(np.float32)
    if columns == 4:
        return {"x": arr[:, 0], "y": arr[:, 1], "z": arr[:, 2], "reflectance": arr[:, 3]}, 1.0
    return {"x": arr[:, 0], "y": arr[:, 1], "z": arr[:, 2], "intensity": arr[:, 3], "ring": arr[:, 4]}, 1.0 / 255.0


def _split_header(path: PathLike, data: bytes, end_marker: Callable[[str], bool], limit: int = 1 << 16):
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


def _parse_ascii_numbers(path: PathLike, text: bytes, what: str) -> np.ndarray:
    try:
        return np.array(text.split(), dtype=np.float64)
    except ValueError:
        raise PointCloudFormatError(path, f"malformed {what}: a value is not a number") from None


_PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8",
              ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}


def _read_pcd(path: PathLike):
    data = _read_bytes(path)
    lines, body_at = _split_header(path, data, lambda l: l.upper().startswith("DATA"))
    header: dict[str, list[str]] = {}
    for line in lines:
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if key not in header:
            raise PointCloudFormatError(path, f"malformed PCD header: no {key} line")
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
    dtype = np.dtype(dtype_fields)
    mode = header["DATA"][0].lower() if header["DATA"] else ""
    body = data[body_at:]
    if mode == "binary":
        need = points * dtype.itemsize
        if len(body) < need:
            raise PointCloudFormatError(
                path, f"truncated binary PCD: {points} points need {need} bytes of data, found {len(body)}"
            )
        table = np.frombuffer(body, dtype=dtype, count=points)
    elif mode == "ascii":
        values = _parse_ascii_numbers(path, body, "ASCII PCD data")
        per_point = sum(counts)
        if values.size != points * per_point:
            problem = "truncated" if values.size < points * per_point else "too much"
            raise PointCloudFormatError(
                path, f"{problem} ASCII PCD data: expected {points} x {per_point} values, found {values.size}"
            )
        values = values.reshape(points, per_point)
        table = np.empty(points, dtype=dtype)
        col = 0
        for (label, *_), count in zip(dtype_fields, counts):
            chunk = values[:, col:col + count]
            table[label] = chunk[:, 0] if count == 1 else chunk
            col += count
    elif mode == "binary_compressed":
        raise PointCloudFormatError(
            path, "DATA binary_compressed (LZF) PCD is not supported; re-save it as binary or ascii (e.g. pcl_convert_pcd_ascii_binary)"
        )
    else:
        raise PointCloudFormatError(path, f"malformed PCD header: unknown DATA mode {mode!r}")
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


_PLY_TYPES = {"char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
              "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
              "float": "f4", "float32": "f4", "double": "f8", "float64": "f8"}


def _read_ply(path: PathLike):
    data = _read_bytes(path)
    if not (data.startswith(b"ply\n") or data.startswith(b"ply\r\n")):
        raise PointCloudFormatError(path, "not a PLY file (it does not start with 'ply')")
    lines, body_at = _split_header(path, data, lambda l: l == "end_header")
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
    vertex_at = next((k for k, e in enumerate(elements) if e["name"] == "vertex"), None)
    if vertex_at is None:
        raise PointCloudFormatError(path, "PLY file has no 'vertex' element")
    vertex = elements[vertex_at]
    if any(code is None for _, code in vertex["props"]):
        raise PointCloudFormatError(path, "PLY vertex element has list properties, which are not supported")
    names = [n for n, _ in vertex["props"]]
    if len(set(n.lower() for n in names)) != len(names):
        raise PointCloudFormatError(path, f"malformed PLY header: repeated vertex properties {names}")
    n = vertex["count"]
    body = data[body_at:]
    if fmt == "ascii":
        text_lines = body.split(b"\n")
        skip = sum(e["count"] for e in elements[:vertex_at])
        rows = [l for l in text_lines[skip:skip + n]]
        if len(rows) < n:
            raise PointCloudFormatError(path, f"truncated ASCII PLY: expected {n} vertex lines, found {len(rows)}")
        values = _parse_ascii_numbers(path, b" ".join(rows), "ASCII PLY vertex data")
        if values.size != n * len(names):
            raise PointCloudFormatError(
                path, f"malformed ASCII PLY: expected {n} x {len(names)} vertex values, found {values.size}"
            )
        values = values.reshape(n, len(names))
        return {name: values[:, k].astype(code) for k, (name, code) in enumerate(vertex["props"])}, None
    endian = "<" if fmt == "binary_little_endian" else ">"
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
    return {name: table[name].astype(table[name].dtype.newbyteorder("=")) for name in names}, None


def _load_numpy(path: PathLike):
    _read_bytes(path)  # uniform "no such file" / "empty file" errors
    try:
        return np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise PointCloudFormatError(path, f"not a readable numpy file ({err})") from None


def _columns_to_fields(path: PathLike, arr: np.ndarray, what: str) -> dict:
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise PointCloudFormatError(path, f"{what} must have shape (N, >=4) = x, y, z, reflectance, ...; got {arr.shape}")
    if not (np.issubdtype(arr.dtype, np.number) and not np.issubdtype(arr.dtype, np.complexfloating)):
        raise PointCloudFormatError(path, f"{what} must be a real numeric array, got dtype {arr.dtype}")
    fields = {"x": arr[:, 0], "y": arr[:, 1], "z": arr[:, 2]}
    if arr.shape[1] >= 4:
        fields["reflectance"] = arr[:, 3]
    for k in range(4, arr.shape[1]):
        fields[f"column_{k}"] = arr[:, k]
    return fields


def _read_npy(path: PathLike):
    arr = _load_numpy(path)
    if not isinstance(arr, np.ndarray):
        raise PointCloudFormatError(path, "expected a .npy array, found an .npz archive")
    return _columns_to_fields(path, arr, "the .npy array"), None


def _read_npz(path: PathLike):
    archive = _load_numpy(path)
    if isinstance(archive, np.ndarray):
        raise PointCloudFormatError(path, "expected an .npz archive, found a .npy array")
    with archive:
        arrays = {k: archive[k] for k in archive.files}
    if "points" in arrays:
        fields = _columns_to_fields(path, arrays.pop("points"), "array 'points'")
        n = fields["x"].shape[0]
        for key, value in arrays.items():
            if value.ndim == 1 and value.shape[0] == n and key.lower() not in fields:
                fields[key] = value
        return fields, None
    if "xyz" not in arrays:
        raise PointCloudFormatError(
            path, f"npz needs an array 'points' (N, >=4) or 'xyz' (N, 3) / (H, W, 3); it has {sorted(arrays)}"
        )
    xyz = arrays.pop("xyz")
    if xyz.ndim not in (2, 3) or xyz.shape[-1] != 3:
        raise PointCloudFormatError(path, f"array 'xyz' must have shape (N, 3) or (H, W, 3), got {xyz.shape}")
    lead = xyz.shape[:-1]
    if xyz.ndim == 3:
        rng = arrays.get("range_mm", arrays.get("range"))
        if rng is not None and rng.shape == lead:
            keep = rng.reshape(-1) > 0
        else:
            keep = np.any(xyz.reshape(-1, 3) != 0, axis=1)
    else:
        keep = np.ones(lead[0], dtype=bool)
    flat = xyz.reshape(-1, 3)[keep]
    fields = {"x": flat[:, 0], "y": flat[:, 1], "z": flat[:, 2]}
    for key, value in arrays.items():
        if value.shape == lead and key.lower() not in fields:
            fields[key] = value.reshape(-1)[keep]
    return fields, None


# --------------------------------------------------------------------------------------------
# Public readers
# --------------------------------------------------------------------------------------------


def read_fields(path: PathLike, *, fmt: Optional[str] = None, columns: Optional[int] = None):
    """All per-point fields of a file, as stored: dict name -> (N,) array.

    Always has "x", "y", "z"; the reflectance field keeps its file name (see the module
    docstring) and raw values; extra fields (e.g. "ring", "uncertainty") are included.
    ``columns`` applies to ``.bin`` files (4 = KITTI, 5 = nuScenes).
    """
    fields, _ = _read_any(path, fmt, columns)
    return fields


def _read_any(path: PathLike, fmt: Optional[str], columns: Optional[int]):
    fmt = _read_format(path, fmt)
    if fmt in ("bin", "kitti", "nuscenes"):
        if fmt == "kitti":
            columns = 4 if columns is None else columns
        elif fmt == "nuscenes":
            columns = 5 if columns is None else columns
        fields, scale = _read_bin(path, columns)
    elif fmt == "pcd":
        fields, scale = _read_pcd(path)
    elif fmt == "ply":
        fields, scale = _read_ply(path)
    elif fmt == "npy":
        fields, scale = _read_npy(path)
    else:
        fields, scale = _read_npz(path)
    lower = {k.lower(): k for k in fields}
    for axis in ("x", "y", "z"):
        if axis not in lower:
            raise PointCloudFormatError(path, f"no '{axis}' field (fields: {', '.join(fields)})")
        if lower[axis] != axis:
            fields[axis] = fields.pop(lower[axis])
    return fields, scale


def _reflectance(path, fields, format_scale, reflectance_scale, fill_reflectance) -> np.ndarray:
    lower = {k.lower(): k for k in fields}
    key = next((lower[name] for name in REFLECTANCE_NAMES if name in lower), None)
    n = fields["x"].shape[0]
    if key is None:
        if fill_reflectance is None:
            raise PointCloudFormatError(
                path,
                f"no reflectance field (looked for {', '.join(REFLECTANCE_NAMES)}; the file has "
                f"{', '.join(fields)}); pass fill_reflectance=0.0 to use a constant",
            )
        return np.full(n, float(fill_reflectance), dtype=np.float64)
    raw = fields[key]
    values = raw.astype(np.float64)
    finite = values[np.isfinite(values)]
    if reflectance_scale is not None:
        values = values * float(reflectance_scale)
    elif format_scale is not None:
        values = values * format_scale
    elif raw.dtype in (np.uint8, np.int8):
        values = values / 255.0
    elif finite.size and (finite.min() < 0 or finite.max() > 65535):
        raise PointCloudFormatError(
            path,
            f"field {key!r} has values in [{finite.min():g}, {finite.max():g}], not an intensity scale this "
            "reader knows; pass reflectance_scale=",
        )
    elif finite.size and finite.max() > 255:
        values = values / 65535.0
    elif finite.size and finite.max() > 1:
        values = values / 255.0
    finite = values[np.isfinite(values)]
    if finite.size and (finite.min() < 0 or finite.max() > 1):
        raise PointCloudFormatError(
            path,
            f"reflectance field {key!r} is outside [0, 1] after scaling (values in [{finite.min():g}, "
            f"{finite.max():g}]); pass reflectance_scale=",
        )
    return values


def read_points(
    path: PathLike,
    *,
    fmt: Optional[str] = None,
    columns: Optional[int] = None,
    reflectance_scale: Optional[float] = None,
    fill_reflectance: Optional[float] = None,
    drop_nonfinite: bool = False,
) -> np.ndarray:
    """Read any supported file as float32 (N, 4): x, y, z [m], reflectance in [0, 1].

    Args:
      path: the file; the format comes from its extension unless ``fmt`` is given
        ("kitti", "nuscenes", "pcd", "ply", "npy", "npz").
      columns: for ``.bin`` files, 4 (KITTI) or 5 (nuScenes); default: detected (module docstring).
      reflectance_scale: multiply the stored reflectance/intensity by this instead of the
        automatic rule.
      fill_reflectance: constant reflectance for files without such a field (default: error).
      drop_nonfinite: drop points with NaN/inf in x, y, z or reflectance (default: error).

    Raises:
      PointCloudFormatError: the message names the file and the problem.
    """
    fields, format_scale = _read_any(path, fmt, columns)
    refl = _reflectance(path, fields, format_scale, reflectance_scale, fill_reflectance)
    points = np.stack([fields["x"].astype(np.float64), fields["y"].astype(np.float64),
                       fields["z"].astype(np.float64), refl], axis=1)
    finite = np.isfinite(points).all(axis=1)
    if not finite.all():
        if not drop_nonfinite:
            bad = np.flatnonzero(~finite)
            raise PointCloudFormatError(
                path,
                f"{bad.size} of {points.shape[0]} points have NaN/inf values (first at index {bad[0]}); "
                "pass drop_nonfinite=True to drop them",
            )
        points = points[finite]
    return points.astype(np.float32)


def read_kitti_bin(path: PathLike) -> np.ndarray:
    """A KITTI ``.bin`` (float32 (N, 4): x, y, z, reflectance in [0, 1]) as float32 (N, 4)."""
    return read_points(path, fmt="kitti")


def read_nuscenes_bin(path: PathLike) -> np.ndarray:
    """A nuScenes ``.pcd.bin`` (float32 (N, 5): x, y, z, intensity 0-255, ring) as float32 (N, 4),
    reflectance = intensity / 255. The ring index is ``read_fields(path, fmt="nuscenes")["ring"]``."""
    return read_points(path, fmt="nuscenes")


# --------------------------------------------------------------------------------------------
# Writer
# --------------------------------------------------------------------------------------------


def _check_points_for_write(path, points) -> np.ndarray:
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise PointCloudFormatError(
            path, f"points to write must have shape (N, 4) = x, y, z, reflectance (extras go in extra_fields); got {pts.shape}"
        )
    if not (np.issubdtype(pts.dtype, np.floating) or np.issubdtype(pts.dtype, np.integer)):
        raise PointCloudFormatError(path, f"points must be numeric, got dtype {pts.dtype}")
    pts = pts.astype(np.float32)
    if not np.isfinite(pts).all():
        bad = np.flatnonzero(~np.isfinite(pts).all(axis=1))
        raise PointCloudFormatError(path, f"refusing to write {bad.size} points with NaN/inf values (first at index {bad[0]})")
    if pts.size and (pts[:, 3].min() < 0 or pts[:, 3].max() > 1):
        raise PointCloudFormatError(
            path, f"reflectance (column 3) must lie in [0, 1], got [{pts[:, 3].min():g}, {pts[:, 3].max():g}]"
        )
    return pts


def _check_extra_fields(path, extra_fields, n: int) -> dict:
    if extra_fields is None:
        return {}
    if not isinstance(extra_fields, Mapping):
        raise PointCloudFormatError(path, "extra_fields must be a mapping name -> (N,) array")
    out = {}
    for name, values in extra_fields.items():
        if not isinstance(name, str) or not _FIELD_NAME.match(name) or name.lower() in _RESERVED:
            raise PointCloudFormatError(
                path, f"bad extra field name {name!r}: need an identifier other than {sorted(_RESERVED)}"
            )
        if name.lower() in (k.lower() for k in out):
            raise PointCloudFormatError(path, f"extra field {name!r} given twice (names are case-insensitive)")
        arr = np.asarray(values)
        if arr.dtype == bool:
            arr = arr.astype(np.uint8)
        if arr.shape != (n,):
            raise PointCloudFormatError(path, f"extra field {name!r} must have shape ({n},), got {arr.shape}")
        if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
            raise PointCloudFormatError(path, f"extra field {name!r} must be numeric, got dtype {arr.dtype}")
        if np.issubdtype(arr.dtype, np.floating):
            if arr.dtype not in (np.float32, np.float64):
                arr = arr.astype(np.float32)
            if not np.isfinite(arr).all():
                raise PointCloudFormatError(path, f"extra field {name!r} contains NaN/inf values")
        out[name] = arr
    return out


def _table(pts: np.ndarray, extras: dict) -> np.ndarray:
    dtype = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")]
    dtype += [(name, arr.dtype.newbyteorder("<").str) for name, arr in extras.items()]
    table = np.empty(pts.shape[0], dtype=dtype)
    for k, axis in enumerate(("x", "y", "z", "intensity")):
        table[axis] = pts[:, k]
    for name, arr in extras.items():
        table[name] = arr
    return table


def _ascii_rows(table: np.ndarray) -> bytes:
    fmts = []
    for name in table.dtype.names:
        kind = table.dtype[name]
        fmts.append("%.9g" if kind == np.float32 else "%.17g" if kind.kind == "f" else "%d")
    buf = io.StringIO()
    if table.shape[0]:
        np.savetxt(buf, table, fmt=fmts, delimiter=" ")
    return buf.getvalue().encode("ascii")


_PCD_CODE = {"f4": ("F", 4), "f8": ("F", 8), "i1": ("I", 1), "i2": ("I", 2), "i4": ("I", 4), "i8": ("I", 8),
             "u1": ("U", 1), "u2": ("U", 2), "u4": ("U", 4), "u8": ("U", 8)}
_PLY_CODE = {"f4": "float", "f8": "double", "i1": "char", "i2": "short", "i4": "int",
             "u1": "uchar", "u2": "ushort", "u4": "uint"}


def _pcd_bytes(path, table: np.ndarray, binary: bool) -> bytes:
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
    return header.encode("ascii") + (table.tobytes() if binary else _ascii_rows(table))


def _ply_bytes(path, table: np.ndarray, binary: bool) -> bytes:
    lines = ["ply", "format " + ("binary_little_endian 1.0" if binary else "ascii 1.0"),
             "comment written by lidarup_jax", f"element vertex {table.shape[0]}"]
    for name in table.dtype.names:
        code = table.dtype[name].str[1:]
        if code not in _PLY_CODE:
            raise PointCloudFormatError(path, f"PLY cannot store extra field {name!r} of type {table.dtype[name]}")
        lines.append(f"property {_PLY_CODE[code]} {name}")
    lines.append("end_header")
    header = ("\n".join(lines) + "\n").encode("ascii")
    return header + (table.tobytes() if binary else _ascii_rows(table))


def _ply_extras(path, extras: dict) -> dict:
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


def _atomic_write(path: PathLike, payload: Callable[[io.BufferedWriter], None]) -> None:
    try:
        atomic_write(path, payload)
    except FileNotFoundError as exc:
        raise PointCloudFormatError(path, f"folder {Path(path).parent} does not exist") from exc


def write_points(
    path: PathLike,
    points,
    fmt: Optional[str] = None,
    extra_fields: Optional[Mapping[str, np.ndarray]] = None,
    *,
    binary: bool = True,
) -> None:
    """Write (N, 4) points [x, y, z m, reflectance 0-1] atomically.

    Args:
      path: destination; the format comes from the extension unless ``fmt`` is given.
      points: (N, 4), finite, reflectance in [0, 1]; stored as float32.
      fmt: "kitti" (.bin), "nuscenes" (.pcd.bin: needs extra_fields["ring"]; intensity = 255 r),
        "pcd", "ply", "npy", "npz".
      extra_fields: name -> (N,) numeric array, e.g. {"uncertainty": u}; written as extra
        pcd/ply fields or npz arrays (kitti and npy have no room for them: error).
      binary: pcd/ply only; False writes ASCII.

    Raises:
      PointCloudFormatError: bad points or fields, unknown format (naming the file).
    """
    fmt = detect_format(path) if fmt is None else fmt.lower()
    fmt = "kitti" if fmt == "bin" else fmt
    if fmt not in FORMATS:
        raise PointCloudFormatError(path, f"unknown format {fmt!r}; known: {', '.join(FORMATS)}")
    pts = _check_points_for_write(path, points)
    extras = _check_extra_fields(path, extra_fields, pts.shape[0])
    if not binary and fmt not in ("pcd", "ply"):
        raise PointCloudFormatError(path, f"binary=False is only available for pcd and ply, not {fmt}")
    if fmt in ("kitti", "npy") and extras:
        raise PointCloudFormatError(
            path, f"{fmt} files hold only x, y, z, reflectance; write extra fields {sorted(extras)} to .npz, .pcd or .ply"
        )
    if fmt == "kitti":
        if pts.shape[0] == 0:
            raise PointCloudFormatError(path, "refusing to write an empty KITTI .bin (an empty file reads as an error)")
        blob = pts.astype("<f4").tobytes()
        _atomic_write(path, lambda f: f.write(blob))
    elif fmt == "nuscenes":
        if set(extras) != {"ring"}:
            raise PointCloudFormatError(path, "nuScenes .pcd.bin needs exactly one extra field, 'ring' (N,)")
        if pts.shape[0] == 0:
            raise PointCloudFormatError(path, "refusing to write an empty nuScenes .bin (an empty file reads as an error)")
        ring = extras["ring"]
        if np.any(ring != np.round(ring)) or ring.min() < 0 or ring.max() > 255:
            raise PointCloudFormatError(path, "ring indices must be integers in [0, 255]")
        rec = np.concatenate([pts[:, :3], pts[:, 3:4] * 255.0, ring[:, None].astype(np.float32)], axis=1)
        blob = rec.astype("<f4").tobytes()
        _atomic_write(path, lambda f: f.write(blob))
    elif fmt == "pcd":
        blob = _pcd_bytes(path, _table(pts, extras), binary)
        _atomic_write(path, lambda f: f.write(blob))
    elif fmt == "ply":
        blob = _ply_bytes(path, _table(pts, _ply_extras(path, extras)), binary)
        _atomic_write(path, lambda f: f.write(blob))
    elif fmt == "npy":
        _atomic_write(path, lambda f: np.save(f, pts, allow_pickle=False))
    else:
        _atomic_write(path, lambda f: np.savez(f, points=pts, **extras))

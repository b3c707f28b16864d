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

  A size that is a multiple of neither record (a truncated file) is an error, and so is a file
  read as KITTI by rules 3–4 whose points are mostly not finite or not 0.1–1000 m from the
  sensor (another packed format read as float32, e.g. NCLT's uint16 records).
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

import re
from pathlib import Path
from typing import Mapping, Optional

import numpy as np

from lidarup_jax.data.formats.common import PathLike, PointCloudFormatError, record_table, write_file
from lidarup_jax.data.formats.kitti import kitti_bytes, nuscenes_bytes, read_bin
from lidarup_jax.data.formats.npy import read_npy, read_npz
from lidarup_jax.data.formats.pcd import pcd_bytes, read_pcd
from lidarup_jax.data.formats.ply import ply_bytes, ply_extras, read_ply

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

FORMATS = ("kitti", "nuscenes", "pcd", "ply", "npy", "npz")
SUPPORTED_EXTENSIONS = (".bin", ".pcd.bin", ".pcd", ".ply", ".npy", ".npz")
REFLECTANCE_NAMES = ("reflectance", "intensity", "i", "reflectivity", "remission", "scalar_intensity")
_RESERVED = {"x", "y", "z", "reflectance", "intensity", "points", "xyz"}
_FIELD_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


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
        fields, scale = read_bin(path, columns)
    elif fmt == "pcd":
        fields, scale = read_pcd(path)
    elif fmt == "ply":
        fields, scale = read_ply(path)
    elif fmt == "npy":
        fields, scale = read_npy(path)
    else:
        fields, scale = read_npz(path)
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
        blob = kitti_bytes(path, pts)
        write_file(path, lambda f: f.write(blob))
    elif fmt == "nuscenes":
        blob = nuscenes_bytes(path, pts, extras)
        write_file(path, lambda f: f.write(blob))
    elif fmt == "pcd":
        blob = pcd_bytes(path, record_table(pts, extras), binary)
        write_file(path, lambda f: f.write(blob))
    elif fmt == "ply":
        blob = ply_bytes(path, record_table(pts, ply_extras(path, extras)), binary)
        write_file(path, lambda f: f.write(blob))
    elif fmt == "npy":
        write_file(path, lambda f: np.save(f, pts, allow_pickle=False))
    else:
        write_file(path, lambda f: np.savez(f, points=pts, **extras))

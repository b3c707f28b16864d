"""LAS / LAZ point clouds (ASPRS LAS 1.4, point format 6) through ``laspy``.

    from lidarup_jax.data.las import write_las, read_las, write_las_merged

    write_las("dense.laz", cloud.points, extra_fields={"generated": cloud.generated})
    points, fields = read_las("dense.laz")          # (N, 4) float32, {"generated": (N,), ...}
    write_las_merged("map.laz", [c.points for c in clouds], poses, extra_fields=[...])

A ``.laz`` name is compressed (``lazrs``). Both are optional extras:
``pip install "lidarup-jax[las]"``; a missing package raises `LasError` naming the pip command.

Storage: x, y, z with a 0.1 mm scale (``scale_m``) around the cloud's minimum; reflectance in
[0, 1] as the 16-bit ``intensity`` (``round(65535 r)``, read back to within 7.7e-6); every
extra field (``generated`` as uint8, ``uncertainty`` [m] as float32, any other (N,) numeric
array) as a LAS extra dimension of the same name; ``gps_time`` [s] per point when given.
Writes are atomic: a failed write leaves nothing behind.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Mapping, Optional, Sequence

import numpy as np

from lidarup_jax.io.fileio import atomic_write

__all__ = ["LasError", "PIP_HINT", "write_las", "read_las", "write_las_merged"]

PIP_HINT = 'pip install "lidarup-jax[las]"'
_INTENSITY_SCALE = 65535.0
_TYPES = {np.dtype(np.uint8): "uint8", np.dtype(np.bool_): "uint8", np.dtype(np.int16): "int16",
          np.dtype(np.uint16): "uint16", np.dtype(np.int32): "int32", np.dtype(np.uint32): "uint32",
          np.dtype(np.int64): "int64", np.dtype(np.float32): "float32", np.dtype(np.float64): "float64"}
_RESERVED = {"x", "y", "z", "intensity", "gps_time", "X", "Y", "Z"}


class LasError(ValueError):
    """A LAS/LAZ file cannot be written or read (one line naming the file)."""


def _laspy(path):
    try:
        import laspy
    except ImportError:
        raise LasError(f"{path}: LAS/LAZ files need the optional package 'laspy': {PIP_HINT}") from None
    return laspy


def _compressed(path) -> bool:
    return str(path).lower().endswith(".laz")


def _check(path, points, extra_fields, gps_time):
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 4:
        raise LasError(f"{path}: points must be (N, 4) x, y, z, reflectance, got shape {pts.shape}")
    pts = pts[:, :4].astype(np.float64)
    if not np.all(np.isfinite(pts)):
        raise LasError(f"{path}: points hold NaN or inf")
    if pts.shape[0] and (pts[:, 3].min() < 0.0 or pts[:, 3].max() > 1.0):
        raise LasError(f"{path}: reflectance must be in [0, 1]")
    extras = {}
    for name, values in (extra_fields or {}).items():
        arr = np.asarray(values)
        if name in _RESERVED:
            raise LasError(f"{path}: extra field {name!r} clashes with a LAS standard dimension")
        if arr.shape != (pts.shape[0],):
            raise LasError(f"{path}: extra field {name!r} has shape {arr.shape}, expected ({pts.shape[0]},)")
        if arr.dtype not in _TYPES:
            raise LasError(f"{path}: extra field {name!r} has unsupported dtype {arr.dtype}")
        extras[name] = arr.astype(np.uint8) if arr.dtype == np.bool_ else arr
    if gps_time is not None:
        gps_time = np.broadcast_to(np.asarray(gps_time, np.float64), (pts.shape[0],))
    return pts, extras, gps_time


def write_las(path, points, *, extra_fields: Optional[Mapping[str, np.ndarray]] = None, gps_time=None,
              scale_m: float = 1e-4) -> Path:
    """Write (N, 4) points [x, y, z m, reflectance 0-1] as LAS (or LAZ for a ``.laz`` name).

    Args:
      path: destination (.las or .laz); its folder must exist.
      points: (N, 4) finite, reflectance in [0, 1].
      extra_fields: name -> (N,) numeric array (bool is stored as uint8), e.g.
        ``{"generated": g, "uncertainty": u}``; stored as LAS extra dimensions.
      gps_time: scalar or (N,) seconds, stored in each point's ``gps_time``.
      scale_m: coordinate quantum [m] (0.1 mm; LAS stores int32 multiples of it).
    Returns:
      the path written. Raises LasError for bad input (naming the file).
    """
    laspy = _laspy(path)
    pts, extras, gps = _check(path, points, extra_fields, gps_time)
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.scales = np.full(3, float(scale_m))
    header.offsets = np.floor(pts[:, :3].min(axis=0)) if pts.shape[0] else np.zeros(3)
    span = (pts[:, :3].max(axis=0) - header.offsets) / scale_m if pts.shape[0] else np.zeros(3)
    if np.any(span >= 2**31 - 1):
        raise LasError(f"{path}: the cloud spans more than {(2**31 - 1) * scale_m:.0f} m: raise scale_m")
    for name, arr in extras.items():
        header.add_extra_dim(laspy.ExtraBytesParams(name=name, type=_TYPES[arr.dtype]))
    las = laspy.LasData(header)
    las.x, las.y, las.z = pts[:, 0], pts[:, 1], pts[:, 2]
    las.intensity = np.round(pts[:, 3] * _INTENSITY_SCALE).astype(np.uint16)
    if gps is not None:
        las.gps_time = gps
    for name, arr in extras.items():
        las[name] = arr
    buf = io.BytesIO()
    try:
        las.write(buf, do_compress=_compressed(path))
    except Exception as exc:  # noqa: BLE001 - laspy raises its own error types (e.g. no LAZ backend)
        hint = f" ({PIP_HINT} installs the LAZ backend lazrs)" if _compressed(path) else ""
        raise LasError(f"{path}: {type(exc).__name__}: {' '.join(str(exc).split())}{hint}") from None
    try:
        return atomic_write(path, lambda f: f.write(buf.getvalue()))
    except FileNotFoundError as exc:
        raise LasError(str(exc)) from None


def read_las(path):
    """Read a LAS/LAZ file: ((N, 4) float32 x, y, z, reflectance in [0, 1], {name: (N,) array}).

    The fields dict holds every extra dimension (e.g. ``generated``, ``uncertainty``) and
    ``gps_time`` when the point format has it. Reflectance is ``intensity / 65535``.
    """
    laspy = _laspy(path)
    try:
        las = laspy.read(str(path))
    except FileNotFoundError:
        raise LasError(f"{path}: no such file") from None
    except Exception as exc:  # noqa: BLE001 - laspy's errors for bad files
        raise LasError(f"{path}: not a readable LAS/LAZ file ({' '.join(str(exc).split())})") from None
    pts = np.stack([np.asarray(las.x), np.asarray(las.y), np.asarray(las.z),
                    np.asarray(las.intensity, np.float64) / _INTENSITY_SCALE], axis=1).astype(np.float32)
    fields = {name: np.asarray(las[name]) for name in las.point_format.extra_dimension_names}
    if "gps_time" in las.point_format.dimension_names:
        fields["gps_time"] = np.asarray(las.gps_time, np.float64)
    return pts, fields


def write_las_merged(path, clouds: Sequence[np.ndarray], poses: Optional[Sequence[np.ndarray]] = None, *,
                     extra_fields: Optional[Sequence[Mapping[str, np.ndarray]]] = None,
                     timestamps: Optional[Sequence[float]] = None, scale_m: float = 1e-4) -> Path:
    """Merge several scans into one LAS/LAZ file, each moved into the common frame by its pose.

    Args:
      clouds: S arrays (N_s, 4) in their own sensor frames.
      poses: S (4, 4) sensor-to-world transforms (metres), or None (scans stacked as they are).
      extra_fields: S dicts of per-point fields (e.g. ``generated``); every scan must have the
        same names.
      timestamps: S scan times [s], stored as every point's ``gps_time``.
    Adds the extra dimension ``scan_index`` (uint32, s). Returns the path written.
    """
    if not clouds:
        raise LasError(f"{path}: no scans to merge")
    s = len(clouds)
    if poses is not None and len(poses) != s:
        raise LasError(f"{path}: {len(poses)} poses for {s} scans")
    if extra_fields is not None and len(extra_fields) != s:
        raise LasError(f"{path}: {len(extra_fields)} extra-field sets for {s} scans")
    if timestamps is not None and len(timestamps) != s:
        raise LasError(f"{path}: {len(timestamps)} timestamps for {s} scans")
    parts, idx, times = [], [], []
    names = sorted(extra_fields[0]) if extra_fields else []
    merged_extra = {n: [] for n in names}
    for i, pts in enumerate(clouds):
        pts = np.asarray(pts, np.float64)[:, :4]
        if poses is not None:
            pose = np.asarray(poses[i], np.float64)
            if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
                raise LasError(f"{path}: pose {i} must be a finite (4, 4) matrix, got shape {pose.shape}")
            pts = np.concatenate([pts[:, :3] @ pose[:3, :3].T + pose[:3, 3], pts[:, 3:4]], axis=1)
        parts.append(pts)
        idx.append(np.full(pts.shape[0], i, np.uint32))
        if timestamps is not None:
            times.append(np.full(pts.shape[0], float(timestamps[i])))
        if extra_fields:
            if sorted(extra_fields[i]) != names:
                raise LasError(f"{path}: scan {i} has extra fields {sorted(extra_fields[i])}, scan 0 has {names}")
            for n in names:
                merged_extra[n].append(np.asarray(extra_fields[i][n]))
    extras = {n: np.concatenate(v) for n, v in merged_extra.items()}
    extras["scan_index"] = np.concatenate(idx)
    return write_las(path, np.concatenate(parts), extra_fields=extras,
                     gps_time=np.concatenate(times) if times else None, scale_m=scale_m)

"""Headerless ``.bin`` records: KITTI (N, 4) x, y, z, reflectance and nuScenes (N, 5) with intensity and ring.

Which of the two an ambiguous file is follows the rules in `lidarup_jax.data.formats` (explicit
``columns``, the ``.pcd.bin`` name, the size, then the content).
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from lidarup_jax.data.formats.common import PathLike, PointCloudFormatError, read_bytes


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


def _plausible_share(arr4: np.ndarray) -> float:
    """Share of the points whose x, y, z are finite and 0.1–1000 m from the sensor."""
    xyz = arr4[:, :3].astype(np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        r = np.sqrt(np.sum(xyz * xyz, axis=1))
        return float(np.mean((r >= 0.1) & (r <= 1000.0))) if len(r) else 0.0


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
        share = _plausible_share(flat.reshape(-1, 4))
        if share < 0.5:  # e.g. NCLT's packed uint16 velodyne_sync records, read as float32
            raise PointCloudFormatError(
                path,
                f"not a KITTI float32 (N, 4) scan: only {100 * share:.1f} % of the points lie 0.1–1000 m "
                "from the sensor (another packed format, e.g. NCLT's uint16 records? convert it to x, y, z, "
                "reflectance float32, or pass columns=4 to read it as it is)",
            )
        return 4
    if rings:
        return 5
    raise PointCloudFormatError(
        path,
        "cannot tell KITTI (N, 4) from nuScenes (N, 5) records: column 4 is not a reflectance in [0, 1] "
        "and column 5 is not a ring index; pass columns=4 or columns=5",
    )


def read_bin(path: PathLike, columns: Optional[int]):
    data = read_bytes(path)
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


def kitti_bytes(path: PathLike, pts: np.ndarray) -> bytes:
    """(N, 4) float32 points as a KITTI ``.bin``: little-endian float32 x, y, z, reflectance."""
    if pts.shape[0] == 0:
        raise PointCloudFormatError(path, "refusing to write an empty KITTI .bin (an empty file reads as an error)")
    return pts.astype("<f4").tobytes()


def nuscenes_bytes(path: PathLike, pts: np.ndarray, extras: dict) -> bytes:
    """(N, 4) points and ``extras["ring"]`` as a nuScenes ``.pcd.bin`` (intensity = 255 reflectance)."""
    if set(extras) != {"ring"}:
        raise PointCloudFormatError(path, "nuScenes .pcd.bin needs exactly one extra field, 'ring' (N,)")
    if pts.shape[0] == 0:
        raise PointCloudFormatError(path, "refusing to write an empty nuScenes .bin (an empty file reads as an error)")
    ring = extras["ring"]
    if np.any(ring != np.round(ring)) or ring.min() < 0 or ring.max() > 255:
        raise PointCloudFormatError(path, "ring indices must be integers in [0, 255]")
    rec = np.concatenate([pts[:, :3], pts[:, 3:4] * 255.0, ring[:, None].astype(np.float32)], axis=1)
    return rec.astype("<f4").tobytes()

"""Reading and checking one scan: KITTI ``.bin`` sizes, point clouds, range images.

Every problem is a `BadScanError` (a ``ValueError``) naming the file (or item) and a short
reason ("truncated", "empty", "non-finite", "columns", "format", "unreadable", "image"), so a
source in skip mode can count what it skipped and a command can say which file is broken.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from lidarup_jax.data import formats
from lidarup_jax.model.config import ImageSpec

__all__ = [
    "BadScanError",
    "MAX_LISTED",
    "read_scan",
    "reason_of",
    "is_kitti_bin",
    "check_bin_file_size",
    "check_bin_sizes",
    "listing_error",
    "validate_points",
    "validate_image",
    "list_scan_files",
]

_BYTES_PER_KITTI_POINT = 16  # float32 x, y, z, reflectance
MAX_LISTED = 20  # bad files named in one message


class BadScanError(ValueError):
    """A scan that cannot be used; the message names the file (or item) and the problem.

    Attributes:
      reason: short category: "truncated", "empty", "non-finite", "columns", "format",
        "unreadable" or "image".
      name: the file path or item description.
    """

    def __init__(self, name: str, reason: str, detail: str):
        self.name = str(name)
        self.reason = reason
        self.detail = detail
        super().__init__(f"{name}: {detail}")

    def __reduce__(self):  # picklable across worker processes
        return (type(self), (self.name, self.reason, self.detail))


def _classify_format_problem(problem: str) -> str:
    text = problem.lower()
    if "nan" in text or "inf" in text:
        return "non-finite"
    if "empty" in text or "no point" in text:
        return "empty"
    if "truncated" in text or "multiple of" in text:
        return "truncated"
    if "reflectance" in text or "column" in text or "intensity" in text:
        return "columns"
    if "no such file" in text or "directory" in text:
        return "unreadable"
    return "format"


def read_scan(path: os.PathLike | str) -> np.ndarray:
    """Read one scan as float32 (N, 4) and validate it; every problem is a `BadScanError`.

    Plain ``.bin`` files are KITTI records (`formats.read_kitti_bin`, float32 x, y, z,
    reflectance); other files (``.pcd.bin`` nuScenes, ``.pcd``, ``.ply``, ``.npy``, ``.npz``)
    go through `formats.read_points`.
    """
    path = Path(path)
    kitti = is_kitti_bin(path)
    try:
        if kitti:
            check_bin_file_size(path)
            points = formats.read_kitti_bin(path)
        else:
            points = formats.read_points(path)
    except BadScanError:
        raise
    except formats.PointCloudFormatError as err:
        reason = _classify_format_problem(err.problem)
        detail = err.problem
        if reason == "columns" and kitti:
            detail += " (is the column layout float32 x, y, z, reflectance in [0, 1]?)"
        raise BadScanError(path, reason, detail) from err
    except OSError as err:
        raise BadScanError(path, "unreadable", f"cannot read: {err}") from err
    return validate_points(points, str(path))


def is_kitti_bin(path: Path) -> bool:
    """A plain KITTI ``.bin`` (not nuScenes' ``.pcd.bin``)."""
    name = path.name.lower()
    return name.endswith(".bin") and not name.endswith(".pcd.bin")


def reason_of(err: BaseException) -> str:
    """The `BadScanError` reason of any error met while loading a scan."""
    if isinstance(err, BadScanError):
        return err.reason
    if isinstance(err, OSError):
        return "unreadable"
    return "format"



def check_bin_file_size(path: os.PathLike | str, size: Optional[int] = None) -> None:
    """Raise `BadScanError` unless a KITTI ``.bin`` file's size is a positive multiple of 16.

    Args:
      path: the file.
      size: its size in bytes if already known (saves a ``stat``).
    """
    size = os.path.getsize(path) if size is None else size
    if size == 0:
        raise BadScanError(path, "empty", "file is empty (0 bytes); expected float32 (N, 4) points")
    if size % _BYTES_PER_KITTI_POINT:
        raise BadScanError(
            path,
            "truncated",
            f"size {size} bytes is not a multiple of {_BYTES_PER_KITTI_POINT} "
            "(float32 x, y, z, reflectance per point): the file is truncated or not a KITTI .bin",
        )


def validate_points(points: np.ndarray, name: str, *, check_reflectance: bool = True) -> np.ndarray:
    """Check a point cloud before projection; return it as float32 (N, C).

    Args:
      points: (N, C) array with C >= 4 columns: x, y, z in metres, reflectance in [0, 1].
      name: the file (or item) named in errors.
      check_reflectance: also require the 4th column to lie in [0, 1] (a file with the
        wrong column count read as 4 columns puts coordinates there).

    Raises:
      BadScanError: wrong shape or column count, no points, NaN/inf values, or a
        reflectance column outside [0, 1].
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[-1] < 4:
        raise BadScanError(
            name, "columns", f"expected points of shape (N, 4) (x, y, z, reflectance), got {pts.shape}"
        )
    if pts.shape[0] == 0:
        raise BadScanError(name, "empty", "scan has no points")
    pts = pts.astype(np.float32, copy=False)
    bad = ~np.isfinite(pts[:, :4])
    if bad.any():
        rows = int(bad.any(axis=1).sum())
        raise BadScanError(name, "non-finite", f"{rows} of {len(pts)} points have NaN or inf values")
    if check_reflectance:
        lo, hi = float(pts[:, 3].min()), float(pts[:, 3].max())
        if lo < -1e-3 or hi > 1.0 + 1e-3:
            raise BadScanError(
                name,
                "columns",
                f"reflectance column spans [{lo:.3g}, {hi:.3g}], expected [0, 1]: the file's column "
                "layout is not x, y, z, reflectance (float32), or intensities are unscaled (e.g. 0-255)",
            )
    return pts


def validate_image(image: np.ndarray, name: str, spec: Optional[ImageSpec] = None) -> np.ndarray:
    """Check a normalised range image: shape (H, W, 2), finite, inside [-1, 1], not all invalid.

    Raises:
      BadScanError: naming `name` and the problem.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[-1] != 2:
        raise BadScanError(name, "image", f"expected a range image of shape (H, W, 2), got {img.shape}")
    if spec is not None and img.shape[:2] != (spec.height, spec.width):
        raise BadScanError(
            name, "image", f"image is {img.shape[0]}x{img.shape[1]}, expected {spec.height}x{spec.width}"
        )
    if not np.isfinite(img).all():
        raise BadScanError(name, "non-finite", "range image has NaN or inf pixels")
    if not (img[..., 0] > -1.0).any():
        raise BadScanError(name, "empty", "no point lies within the valid depth range (all pixels invalid)")
    return img.astype(np.float32, copy=False)



def list_scan_files(root: os.PathLike | str, pattern: str = "*.bin") -> list[Path]:
    """All files matching `pattern` under `root` (recursively), sorted by relative path."""
    root = Path(root)
    return sorted((p for p in root.rglob(pattern) if p.is_file()), key=lambda p: p.relative_to(root).as_posix())


def check_bin_sizes(files: Sequence[Path]) -> tuple[list[Path], list[BadScanError]]:
    """(files whose size is sound, errors of the bad ones): `check_bin_file_size` on every KITTI
    ``.bin`` (other formats pass unchecked), in the given order."""
    good, bad = [], []
    for p in files:
        if is_kitti_bin(p):
            try:
                check_bin_file_size(p)
            except BadScanError as err:
                bad.append(err)
                continue
        good.append(p)
    return good, bad


def listing_error(bad: Sequence[BadScanError], what: str) -> BadScanError:
    """One error for several bad files: ``"{n} bad file(s) {what}:"``, then the first `MAX_LISTED` of them."""
    listing = "\n  ".join(str(e) for e in bad[:MAX_LISTED])
    more = f"\n  ... and {len(bad) - MAX_LISTED} more" if len(bad) > MAX_LISTED else ""
    return BadScanError(bad[0].name, bad[0].reason, f"{len(bad)} bad file(s) {what}:\n  {listing}{more}")

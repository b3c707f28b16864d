"""Per-point semantic labels (SemanticKITTI-style ``.label`` files) and their range-image form.

Pure numpy (no TensorFlow): used by the SemanticKITTI / SynLiDAR builders when preparing and by
the evaluation when it reads labels next to raw scans.
"""

from __future__ import annotations

import os
from typing import Optional

import numpy as np

from lidarup_jax.data.scans import BadScanError

__all__ = ["read_label_file", "label_image"]

_LABEL_BYTES = 4  # uint32 per point


def read_label_file(path: os.PathLike | str, num_points: int) -> np.ndarray:
    """Read a SemanticKITTI-style ``.label`` file: uint32 per point; returns (N,) raw semantic ids.

    The semantic id is the lower 16 bits (``l & 0xFFFF``); the upper 16 bits (instance)
    are dropped.

    Raises:
      BadScanError: the size is not 4 bytes per point of the matching scan.
    """
    size = os.path.getsize(path)
    if size != _LABEL_BYTES * num_points:
        raise BadScanError(
            path,
            "truncated" if size % _LABEL_BYTES else "columns",
            f"label file has {size} bytes, expected {_LABEL_BYTES} x {num_points} points = "
            f"{_LABEL_BYTES * num_points} (uint32 per point of the matching .bin)",
        )
    raw = np.fromfile(path, dtype="<u4")
    return (raw & 0xFFFF).astype(np.int32)


def label_image(points: np.ndarray, labels: np.ndarray, spec, image: Optional[np.ndarray] = None) -> np.ndarray:
    """Per-pixel label of the nearest point: (N, >=3) points + (N,) labels -> (H, W) int32.

    Uses the range image's own rule (`projection.point_index_image`: the nearest point in
    a pixel wins); `spec` is an ImageSpec or a Sensor.
    Pixels with no point are 0; if `image` (H, W, 2) is given, pixels that are invalid
    there are also 0, so label and image always agree on which pixels are empty.
    """
    from lidarup_jax.geometry import projection  # jax: keeps `datasets` (and the prepare command) light

    labels = np.asarray(labels)
    if labels.shape != (points.shape[0],):
        raise ValueError(f"label_image: labels have shape {labels.shape}, expected ({points.shape[0]},)")
    idx = projection.point_index_image(points, spec)
    out = np.where(idx >= 0, labels[np.maximum(idx, 0)], 0).astype(np.int32)
    if image is not None:
        out[np.asarray(image)[..., 0] <= -1.0] = 0
    return out

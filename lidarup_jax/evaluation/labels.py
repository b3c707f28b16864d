"""Ground-truth labels and segmenter plug-ins for the IoU scores.

Labels: a SemanticKITTI ``.label`` file beside a scan (or in ``../labels/``) is projected into
the range image with the image's own pixel rule (`attach_labels`). Scans whose labels are
missing (no label file, or an all-zero label image) are left out of the ``gt_labels`` scores only.

Segmenters: ``fn(img (B, H, W, 2) normalised) -> (B, H, W) int`` SemanticKITTI train ids,
loaded from ``module:function`` or ``file.py:function`` (`load_segmenter`); `height_segmenter`
is a geometric stand-in for testing the plumbing.

Label projection and ``.label`` reading come from `lidarup_jax.data.labels` (numpy only).
"""

from __future__ import annotations

import functools
import importlib
import importlib.util
import inspect
from pathlib import Path
from typing import Callable, Mapping, Optional

import numpy as np

from lidarup_jax.data import formats
from lidarup_jax.data.labels import label_image, read_label_file
from lidarup_jax.geometry import projection
from lidarup_jax.model.config import ImageSpec

__all__ = ["find_label_file", "project_labels", "attach_labels", "load_segmenter", "height_segmenter"]


def find_label_file(scan_path) -> Optional[Path]:
    """The SemanticKITTI ``.label`` file of a scan, if there is one.

    Looks for ``<stem>.label`` beside the scan, then in ``../labels/`` (the dataset's
    ``sequences/XX/velodyne`` / ``sequences/XX/labels`` layout).
    """
    p = Path(scan_path)
    for cand in (p.with_suffix(".label"), p.parent.parent / "labels" / f"{p.stem}.label"):
        if cand.is_file():
            return cand
    return None


def project_labels(points, labels, spec, image=None) -> np.ndarray:
    """Per-point labels -> (H, W) int32 label image; the nearest point of a pixel wins.

    The pixel rule is the range image's own (`projection.point_index_image`, through
    `lidarup_jax.data.labels.label_image`), so labels and image agree pixel for pixel.
    Args: points (N, >=4), labels (N,), spec ImageSpec or Sensor, image (H, W, 2) optional
    (its invalid pixels get label 0). Empty pixels are 0.
    """
    return label_image(np.asarray(points), np.asarray(labels), spec, image)


def attach_labels(element: Mapping, geometry) -> dict:
    """The element with ``"label"`` (H, W) raw SemanticKITTI ids added from its ``.label`` file.

    Elements that already carry a label, or have no ``"path"`` / no label file, are returned
    unchanged (as a new dict). The scan is re-read to project the per-point labels.
    """
    element = dict(element)
    if "label" in element or "path" not in element:
        return element
    label_path = find_label_file(element["path"])
    if label_path is None:
        return element
    path = Path(element["path"])
    points = formats.read_kitti_bin(path) if path.suffix.lower() == ".bin" else formats.read_points(path)
    raw = read_label_file(label_path, len(points))
    element["label"] = project_labels(points, raw, geometry, element["image"])
    element["label_path"] = str(label_path)
    return element


def _import_segmenter_module(mod_name: str):
    try:
        if mod_name.endswith(".py"):
            file = Path(mod_name)
            if not file.is_file():
                raise ValueError(f"segmenter file {file} does not exist")
            module_spec = importlib.util.spec_from_file_location(f"_segmenter_{file.stem}", file)
            module = importlib.util.module_from_spec(module_spec)
            module_spec.loader.exec_module(module)
            return module
        return importlib.import_module(mod_name)
    except ImportError as exc:
        raise ValueError(f"cannot import segmenter module {mod_name!r}: {exc}") from exc


def load_segmenter(spec_string: str, spec=None) -> Callable:
    """Load ``module:function`` or ``path/to/file.py:function`` as a segmenter.

    The function is called as ``fn(img (B, H, W, 2) normalised) -> (B, H, W) int labels``
    (SemanticKITTI train ids 0..19); if it has a ``spec`` parameter, the evaluation's spec is
    passed. Raises ValueError with a one-line message when it cannot be loaded.
    """
    if ":" not in spec_string:
        raise ValueError(f"--segmenter must be 'module:function' or 'file.py:function', got {spec_string!r}")
    mod_name, fn_name = spec_string.rsplit(":", 1)
    module = _import_segmenter_module(mod_name)
    fn = getattr(module, fn_name, None)
    if not callable(fn):
        raise ValueError(f"segmenter {spec_string!r}: module {mod_name!r} has no function {fn_name!r}")
    try:
        takes_spec = "spec" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        takes_spec = False
    return functools.partial(fn, spec=spec) if takes_spec and spec is not None else fn


def height_segmenter(img, spec=ImageSpec(), ground_z_m: float = -1.2) -> np.ndarray:
    """A geometric stand-in segmenter for testing the IoU plumbing — NOT a semantic model.

    Back-projects each pixel and labels points below ``ground_z_m`` (sensor frame) as "road"
    (9) and the rest as "building" (13); invalid pixels 0. Use RangeNet++ or your own model
    for real scores (``--segmenter mypkg.rangenet:segment``).
    Args: img (B, H, W, 2) normalised. Returns (B, H, W) int32.
    """
    img = np.asarray(img, np.float32)
    xyz = projection.image_to_xyz(img, spec)
    _, _, valid = projection.denormalize(img, spec)
    labels = np.where(xyz[..., 2] < ground_z_m, 9, 13)
    return np.where(valid, labels, 0).astype(np.int32)

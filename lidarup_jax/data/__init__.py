"""Data: point-cloud file formats, synthetic scans, datasets.

Layout (imports run one way, from the top of this list down):

* `prepare` (the TFDS command) -> `datasets` (the four TFDS builders, their registry,
  `TfdsSource`) -> `builder` (what the builders share) -> `labels` (``.label`` files);
* `pipeline` (grain: shuffle, augment, shard, batch) reads any random-access source;
* `sources` (generated scans, scan files, caches, mixtures) -> `scan_source` (the base class
  and its skip-and-count policy) -> `scans` (reading and checking one scan) -> `formats`
  (KITTI / nuScenes ``.bin``, ``.pcd``, ``.ply``, ``.npy`` / ``.npz``; one module per family);
* `synthetic` (the procedural scene generator), `las` (LAS / LAZ through laspy) and `splits`
  (the scene split of the real scans) stand on their own.

Submodules load on first use (``from lidarup_jax.data import synthetic_scan`` imports only
`lidarup_jax.data.synthetic`), so importing this package stays cheap.
"""

from __future__ import annotations

import importlib

# public name -> submodule that defines it
_EXPORTS = {
    "synthetic_scan": "synthetic",
    "read_points": "formats",
    "read_fields": "formats",
    "read_kitti_bin": "formats",
    "read_nuscenes_bin": "formats",
    "write_points": "formats",
    "PointCloudFormatError": "formats",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str):
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))

"""One part of the real-scan split as range images: ``load_part("val", "data/real", spec)``.

The scans are read from the folder the split's files were gathered into
(`lidarup_jax.data.splits.gather`, ``python -m experiments.gather_real``) and projected as
``experiments.evaluate`` projects scan files for a model of image geometry ``spec``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from lidarup_jax.data import sources, splits
from lidarup_jax.geometry.sensors import get_sensor

__all__ = ["load_part"]


def load_part(part: str, data_dir, spec, split=None, count: Optional[int] = None):
    """(images (N, H, W, 2) float32 normalised, file names) of one part of the split.

    Args:
      part: ``train``, ``val`` or ``test``; data_dir: the gathered scans' folder.
      spec: the model's `ImageSpec`; split: a split file (default: the packaged one).
      count: only this many of the part's scans, spread over its scenes.
    Raises:
      splits.SplitError: a scan of the part is missing (the message says how to gather them).
    """
    try:
        files = splits.split_files(part, data_dir, entries=splits.read_split(split), count=count)
    except splits.SplitError as exc:
        raise splits.SplitError(f"{exc} (gather them with python -m experiments.gather_real)") from exc
    sensor = get_sensor("hdl64e")
    geometry = sensor if sensor.image_spec == spec else spec
    src = sources.BinDirectorySource.from_files([str(f) for f in files], geometry)
    images = np.stack([np.asarray(src[i]["image"], np.float32) for i in range(len(src))])
    return images, [Path(f).name for f in src.files]

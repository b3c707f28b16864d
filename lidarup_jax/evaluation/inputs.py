"""The inputs every evaluated method sees: sparse rows of the ground truth and the generated mask.

For every scan the ground truth is the source's full image (H, W, 2); the sparse input is its
rows 0, r, 2r, … (`lidarup_jax.evaluation.baselines.sparse_rows`, ratio ``r``), the same array
for every method. The generated pixels are the rows i with i mod r != 0 (`generated_mask`):
the complement of the one row rule `lidarup_jax.geometry.projection.row_is_kept`, as the
training-time upsampling mask `lidarup_jax.diffusion.masks.upsample_mask` is.
"""

from __future__ import annotations

import numpy as np

from lidarup_jax.checks import positive_int
from lidarup_jax.geometry.projection import keep_rows, row_is_kept

__all__ = ["generated_mask", "known_and_mask"]


def generated_mask(height: int, width: int, ratio: int) -> np.ndarray:
    """(H, W) bool numpy: True on the rows the upsampling generates (i mod ratio != 0)."""
    ratio = positive_int(ratio, "ratio", where="generated_mask")
    return np.broadcast_to(~row_is_kept(int(height), ratio)[:, None], (int(height), int(width)))


def known_and_mask(gt, ratio: int):
    """Sampler inputs of a batch: (known (B, H, W, 2) float32 with the generated rows set to −1
    (ignored by the samplers), mask (B, H, W) float32, 1 on generated pixels)."""
    known = keep_rows(np.asarray(gt, np.float32), ratio)
    b, h, w = known.shape[:3]
    mask = np.broadcast_to(generated_mask(h, w, ratio)[None], (b, h, w)).astype(np.float32)
    return known, mask

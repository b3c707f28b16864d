"""The model bundle passed to every public call: weights, ray-angle table and static config.

`ModelParams` is a pytree: `weights` (the U-Net's parameter dict) and `coords` (the
ray-angle table) are leaves, `config` is static auxiliary data (hashable, so `jax.jit`
specialises on it). That is what lets ``upsample(params, sparse_img, steps=8)`` work with
three arguments: the architecture travels with the arrays.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from flax import struct

from lidarup_jax.model.config import Config

__all__ = ["ModelParams", "count_parameters", "nest_flat_dict"]


@struct.dataclass
class ModelParams:
    """Attributes:
    weights: nested dict of float32 arrays, the trainable U-Net parameters (Flax layout).
    coords: (H, W, 2) float32, per-pixel (elevation, azimuth) in radians — R2DM's
      `model.coords` buffer; not trained.
    config: the static `Config` the weights belong to.
    """

    weights: Any
    coords: jax.Array
    config: Config = struct.field(pytree_node=False)

    def replace_weights(self, weights) -> "ModelParams":
        return self.replace(weights=weights)


def count_parameters(tree) -> int:
    """Number of scalar entries in a pytree (for ModelParams: the trainable weights only)."""
    if isinstance(tree, ModelParams):
        tree = tree.weights
    return int(sum(np.prod(np.shape(x)) for x in jax.tree_util.tree_leaves(tree)))


def nest_flat_dict(flat: dict) -> dict:
    """{(name, ..., leaf_name): value} -> the nested dict layout of Flax parameters."""
    out: dict = {}
    for names, value in flat.items():
        d = out
        for n in names[:-1]:
            d = d.setdefault(n, {})
        d[names[-1]] = value
    return out

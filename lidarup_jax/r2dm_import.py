"""Compatibility module: the R2DM / Fast-LiDAR checkpoint import now lives in `lidarup_jax.r2dm`.

Every name this module had is re-exported from there, and

    python -m lidarup_jax.r2dm_import CKPT.pth OUTDIR [--ema | --weights] [--conditional]

still converts a checkpoint (`lidarup_jax.r2dm.convert.main`).
"""

import sys

from lidarup_jax.r2dm import (
    FASTLIDAR_KEYS,
    R2DM_KEYS,
    KeyStyle,
    LazyTensor,
    R2DMCheckpoint,
    checkpoint_format,
    config_from_r2dm,
    convert_r2dm_checkpoint,
    convert_to_directory,
    fastlidar_cfg,
    jax_flatten,
    key_style,
    main,
    r2dm_buffer_shapes,
    r2dm_cfg,
    r2dm_key_map,
    read_r2dm_checkpoint,
    weights_from_state_dict,
    weights_from_torch,
    weights_to_torch,
    write_r2dm_checkpoint,
)

__all__ = [
    "R2DMCheckpoint",
    "read_r2dm_checkpoint",
    "checkpoint_format",
    "KeyStyle",
    "R2DM_KEYS",
    "FASTLIDAR_KEYS",
    "key_style",
    "config_from_r2dm",
    "r2dm_key_map",
    "r2dm_buffer_shapes",
    "weights_from_torch",
    "weights_to_torch",
    "weights_from_state_dict",
    "convert_r2dm_checkpoint",
    "r2dm_cfg",
    "fastlidar_cfg",
    "write_r2dm_checkpoint",
    "main",
]
# Public, though not in the original __all__: LazyTensor, jax_flatten, convert_to_directory.

if __name__ == "__main__":
    sys.exit(main())

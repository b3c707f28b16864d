"""Theirs -> ours: an R2DM / Fast-LiDAR ``.pth`` checkpoint as `ModelParams` or a lidarup-jax
checkpoint directory, and the ``python -m lidarup_jax.r2dm`` command line."""

from __future__ import annotations

import argparse
import sys
from typing import Optional

import jax
import jax.numpy as jnp

from lidarup_jax.model.checkpoint import save_checkpoint
from lidarup_jax.model.params import ModelParams, count_parameters
from lidarup_jax.r2dm.archive import R2DMCheckpoint, read_r2dm_checkpoint
from lidarup_jax.r2dm.cfg import config_from_r2dm
from lidarup_jax.r2dm.keys import weights_from_state_dict

__all__ = ["convert_r2dm_checkpoint", "convert_to_directory", "main"]


def convert_r2dm_checkpoint(path: str, use_ema: bool = True, conditional: Optional[bool] = None):
    """Read an R2DM or Fast-LiDAR ``.pth`` checkpoint into `ModelParams` (float32).

    The format is detected: R2DM (nested ``cfg``, ``model.*`` keys) or the Fast-LiDAR fork
    (flat ``cfg``, ``denoiser.*`` keys).

    Args:
      path: the checkpoint file.
      use_ema: take ``ema_weights`` (default, what both sample with) or ``weights``.
      conditional: a conditional (Fast-LiDAR, mask-trained) model, sampled with `upsample`, or
        an unconditional one (R2DM), sampled with RePaint; None (default): conditional exactly
        for a fork checkpoint. See `config_from_r2dm`.
    Returns:
      `ModelParams` with the converted weights, ``coords`` = the checkpoint's ``coords`` buffer
      as (H, W, 2) radians, and the `Config` built by `config_from_r2dm`.
    """
    ckpt = read_r2dm_checkpoint(path)
    try:
        params, _ = _convert(ckpt, use_ema, conditional)
    finally:
        ckpt.close()
    return params


def _convert(ckpt: R2DMCheckpoint, use_ema: bool, conditional: Optional[bool] = None):
    """(`ModelParams` of jax arrays, the checkpoint's ``global_step`` or None) of an open checkpoint."""

    sd = ckpt.state_dict(use_ema)
    config = config_from_r2dm(ckpt.cfg, sd, ckpt.path, conditional)
    weights, coords = weights_from_state_dict(sd, config, ckpt.path)
    weights = jax.tree_util.tree_map(jnp.asarray, weights)
    return ModelParams(weights=weights, coords=jnp.asarray(coords), config=config), ckpt.global_step


def _read_params(path: str, use_ema: bool, conditional: Optional[bool]):
    """(params, global_step, format) of the checkpoint at ``path`` (the file is closed after)."""
    ckpt = read_r2dm_checkpoint(path)
    try:
        fmt = ckpt.format
        params, step = _convert(ckpt, use_ema, conditional)
    finally:
        ckpt.close()
    return params, step, fmt


def _save(params, step: Optional[int], fmt: str, checkpoint: str, outdir: str, use_ema: bool) -> str:
    """Save ``params`` as a lidarup-jax checkpoint at ``outdir`` (at ``step``, 0 if unknown);
    returns the one-line summary."""
    save_checkpoint(outdir, params, step=0 if step is None else step)
    m = params.config.model
    blocks = m.num_res_blocks if isinstance(m.num_res_blocks, int) else list(m.num_res_blocks)
    kind = "unconditional" if params.config.masks.unconditional else "conditional"
    return (
        f"converted {checkpoint} ({'Fast-LiDAR' if fmt == 'fastlidar' else 'R2DM'}, {kind}, "
        f"{'ema_weights' if use_ema else 'weights'}, step {step}): "
        f"{count_parameters(params):,} parameters, base {m.base_channels}, multipliers {m.channel_multipliers}, "
        f"{blocks} blocks/level, {params.config.image.height}x{params.config.image.width} -> {outdir}"
    )


def convert_to_directory(checkpoint: str, outdir: str, use_ema: bool = True, conditional: Optional[bool] = None) -> str:
    """Convert the ``.pth`` file ``checkpoint`` and save it as a lidarup-jax checkpoint directory.

    Args:
      checkpoint: an R2DM or Fast-LiDAR checkpoint file (the format is detected).
      outdir: the checkpoint directory to write (`lidarup_jax.model.checkpoint.save_checkpoint`), at
        the file's ``global_step`` (0 if it has none).
      use_ema, conditional: as for `convert_r2dm_checkpoint`.
    Returns:
      A one-line summary: format, kind, weights, step, parameter count, architecture, size.
    Raises:
      ValueError: the file is unreadable or holds something we cannot convert, or ``outdir``
        already holds that step.
    """
    params, step, fmt = _read_params(checkpoint, use_ema, conditional)
    return _save(params, step, fmt, checkpoint, outdir, use_ema)


def main(argv: Optional[list[str]] = None) -> int:
    """``python -m lidarup_jax.r2dm CKPT.pth OUTDIR [--ema | --weights] [--conditional]``."""
    parser = argparse.ArgumentParser(
        prog="python -m lidarup_jax.r2dm",
        description="Convert an R2DM or Fast-LiDAR PyTorch checkpoint (.pth) to a lidarup-jax checkpoint "
        "(no PyTorch needed; the format is detected).",
    )
    parser.add_argument("checkpoint", help="R2DM / Fast-LiDAR checkpoint file (.pth)")
    parser.add_argument("outdir", help="output checkpoint directory")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--ema", dest="use_ema", action="store_true", default=True, help="use ema_weights (default)")
    group.add_argument("--weights", dest="use_ema", action="store_false", help="use the raw training weights")
    parser.add_argument("--conditional", action="store_true", default=None,
                        help="a conditional (mask-trained) model, sampled with upsample; default: conditional for a "
                        "Fast-LiDAR checkpoint, unconditional (RePaint) for an R2DM one")
    args = parser.parse_args(argv)
    try:
        params, step, fmt = _read_params(args.checkpoint, args.use_ema, args.conditional)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(_save(params, step, fmt, args.checkpoint, args.outdir, args.use_ema))
    return 0

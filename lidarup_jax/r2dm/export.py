"""Ours -> theirs: `ModelParams` as an R2DM (or Fast-LiDAR) ``.pth`` checkpoint, without torch."""

from __future__ import annotations

import os
from typing import Mapping, Optional

import numpy as np

from lidarup_jax.r2dm.cfg import fastlidar_cfg, r2dm_cfg
from lidarup_jax.r2dm.keys import _FIR_DOWN, _FIR_UP, _fourier_tables, _torch_key_order, weights_to_torch
from lidarup_jax.r2dm.styles import FASTLIDAR_KEYS, R2DM_KEYS, KeyStyle
from lidarup_jax.r2dm.torch_writer import TorchTensor, write_torch_zip

__all__ = ["write_r2dm_checkpoint"]


def write_r2dm_checkpoint(
    path: str,
    params,
    cfg: Optional[Mapping] = None,
    *,
    ema_params=None,
    global_step: int = 0,
    format: str = "r2dm",
) -> None:
    """Write `ModelParams` as an R2DM (or Fast-LiDAR) ``.pth`` checkpoint, without torch.

    The file has ``torch.save``'s zip layout and the keys R2DM's ``train.py`` saves that
    inference needs: ``cfg``, ``weights``, ``ema_weights`` and ``global_step`` (no optimizer or
    scheduler state). Each state dict is the diffusion wrapper's: ``_dummy`` and every network
    tensor in torch layout and ``state_dict()`` order, buffers included (``coords`` from
    ``params.coords``, the Fourier ``freqs`` / ``phase``, every ``Resample.kernel`` and every
    ``scale``: float32 in R2DM HEAD's files, float64 in the fork's). The pickle uses the globals
    and records ``torch.save`` writes (``torch._utils._rebuild_tensor_v2``, typed storages,
    ``collections.OrderedDict``; uncompressed, 64-byte aligned storages), which is what
    ``torch.load(path, weights_only=True)`` accepts (not checked here: torch is no dependency).

    Args:
      path: the ``.pth`` file to write.
      params: the model (its ``weights`` become ``weights``).
      cfg: the checkpoint's ``cfg``; default `r2dm_cfg` (or `fastlidar_cfg`) of ``params.config``.
      ema_params: the weights for ``ema_weights`` (default: ``params``' own).
      global_step: stored as ``global_step``.
      format: "r2dm" (``model.*`` keys, nested cfg) or "fastlidar" (``denoiser.*`` keys,
        ``coords_embedding``, flat cfg).
    Raises:
      ValueError: an architecture R2DM's ``EfficientUNet`` cannot build (not 4 levels,
        attention elsewhere than the lowest level, a prior, no circular padding, v-prediction).
    """
    if format not in ("r2dm", "fastlidar"):
        raise ValueError(f"write_r2dm_checkpoint: format must be 'r2dm' or 'fastlidar', got {format!r}")
    config = params.config
    _r2dm_representable(config)
    style = R2DM_KEYS if format == "r2dm" else FASTLIDAR_KEYS
    if cfg is None:
        cfg = r2dm_cfg(config) if format == "r2dm" else fastlidar_cfg(config)
    freqs, phase = _fourier_tables(config)
    scale_dtype = np.float32 if format == "r2dm" else np.float64  # as each code base stores it
    coords = np.asarray(params.coords, np.float32)
    if coords.shape != (config.image.height, config.image.width, 2):
        raise ValueError(f"write_r2dm_checkpoint: params.coords has shape {coords.shape}, expected "
                         f"({config.image.height}, {config.image.width}, 2)")
    buffers = {
        "_dummy": np.zeros((0,), np.float32),
        "model.coords": coords.transpose(2, 0, 1)[None],
        "model.coords_encoding.freqs": freqs,
        "model.coords_encoding.phase": phase,
    }
    tensors: list[TorchTensor] = []
    payload = {
        "cfg": dict(cfg),
        "weights": _state_dict(params.weights, config, buffers, style, scale_dtype, tensors),
        "ema_weights": _state_dict((params if ema_params is None else ema_params).weights, config, buffers, style,
                                   scale_dtype, tensors),
        "global_step": int(global_step),
    }
    write_torch_zip(os.fspath(path), payload, tensors)


def _state_dict(weights, config, buffers: dict, style: KeyStyle, scale_dtype, tensors: list[TorchTensor]) -> dict:
    """The diffusion wrapper's state dict for our ``weights`` of ``config``'s network: `TorchTensor`
    values (appended to ``tensors`` with consecutive storage keys), every key in ``state_dict()``
    order and ``style``'s spelling; ``buffers`` by canonical name."""
    trainable = weights_to_torch(weights, config)
    sd = {}
    for canonical in _torch_key_order(config):
        if canonical in trainable:
            a = trainable[canonical]
        elif canonical in buffers:
            a = buffers[canonical]
        elif canonical.endswith(".scale"):
            a = np.array(1 / np.sqrt(2), scale_dtype)
        elif canonical.endswith("downsample.1.kernel"):
            a = _FIR_DOWN
        elif canonical.endswith("upsample.0.kernel"):
            a = _FIR_UP
        else:  # pragma: no cover - _torch_key_order and the key maps disagree
            raise AssertionError(canonical)
        t = TorchTensor(a, str(len(tensors)))
        tensors.append(t)
        sd[style.name(canonical)] = t
    missing = set(trainable) - set(_torch_key_order(config))
    if missing:  # pragma: no cover
        raise AssertionError(sorted(missing))
    return sd


def _r2dm_representable(config) -> None:
    """Refuse, naming every reason, a `Config` whose network R2DM's ``EfficientUNet`` cannot build."""
    m = config.model
    problems = []
    if m.num_levels != 4:
        problems.append(f"{m.num_levels} levels (R2DM's U-Net has 4)")
    if m.attention_levels != (False, False, False, True):
        problems.append(f"attention_levels {m.attention_levels} (R2DM: the lowest level only)")
    if m.prior != "none":
        problems.append(f"prior {m.prior!r} (R2DM's network sees only the noisy image)")
    if not m.circular_padding:
        problems.append("circular_padding=False (R2DM pads circularly)")
    if m.data_channels not in (1, 2):
        problems.append(f"{m.data_channels} data channels (R2DM: depth and/or reflectance)")
    if config.diffusion.prediction != "eps":
        problems.append(f"prediction {config.diffusion.prediction!r} (only eps models are exported)")
    if problems:
        raise ValueError("write_r2dm_checkpoint: R2DM's EfficientUNet cannot represent " + "; ".join(problems))


"""Which code base wrote a checkpoint, and how it spells the network's tensor names.

R2DM names the network's tensors ``model.*`` (Fourier buffers under ``model.coords_encoding.*``),
the Fast-LiDAR fork (sander3101/Fast-LiDAR) ``denoiser.*`` (``denoiser.coords_embedding.*``) and
keeps its ``cfg`` flat. Pure string logic: no numpy, no torch.
"""

from __future__ import annotations

import dataclasses
from typing import Mapping

__all__ = ["KeyStyle", "R2DM_KEYS", "FASTLIDAR_KEYS", "key_style", "checkpoint_format"]


def _err(path: str, msg: str) -> ValueError:
    """The ValueError every reader raises: ``"<path>: <msg>"``."""
    return ValueError(f"{path}: {msg}")


@dataclasses.dataclass(frozen=True)
class KeyStyle:
    """How a checkpoint names the network's tensors.

    R2DM (``R2DM_KEYS``): ``model.*``, Fourier buffers under ``model.coords_encoding.*``.
    The Fast-LiDAR fork (``FASTLIDAR_KEYS``): ``denoiser.*`` and ``denoiser.coords_embedding.*``
    (R2DM checkpoints from before its rename use ``model.coords_embedding.*``). This package
    builds names in R2DM's spelling (the canonical one) and renames them with `name`.
    """

    prefix: str = "model."
    coords_module: str = "coords_encoding"

    def name(self, canonical: str) -> str:
        """R2DM spelling (``model.…``) -> this style's spelling."""
        if not canonical.startswith("model."):
            return canonical  # e.g. _dummy
        rest = canonical[len("model."):]
        if rest.startswith("coords_encoding."):
            rest = self.coords_module + rest[len("coords_encoding"):]
        return self.prefix + rest


R2DM_KEYS = KeyStyle()
FASTLIDAR_KEYS = KeyStyle("denoiser.", "coords_embedding")


def key_style(keys) -> KeyStyle:
    """The `KeyStyle` of a collection of torch tensor names (``model.`` or ``denoiser.``)."""
    keys = list(keys)
    found = [p for p in ("model.", "denoiser.") if any(k.startswith(p) for k in keys)]
    if len(found) != 1:
        what = "both 'model.' and 'denoiser.'" if found else "neither 'model.' nor 'denoiser.'"
        raise ValueError(f"the tensor names start with {what} (expected R2DM's 'model.*' or the Fast-LiDAR fork's 'denoiser.*')")
    prefix = found[0]
    coords = "coords_embedding" if any(k.startswith(prefix + "coords_embedding.") for k in keys) else "coords_encoding"
    return KeyStyle(prefix, coords)


def checkpoint_format(cfg: Mapping, keys=()) -> str:
    """"fastlidar" for the fork's checkpoints (flat ``cfg`` or ``denoiser.*`` keys), else "r2dm"."""
    flat = not isinstance(cfg.get("model"), Mapping) and any(str(k).startswith("model_") or k == "resolution" for k in cfg)
    if flat or any(str(k).startswith("denoiser.") for k in keys):
        return "fastlidar"
    return "r2dm"


"""Import (and export) R2DM and Fast-LiDAR PyTorch checkpoints (``*.pth``) without PyTorch.

An R2DM checkpoint is a ``torch.save`` zip archive holding one pickled dict: ``cfg`` (nested
dict: data / model / diffusion / training), ``weights`` and ``ema_weights`` (state dicts of the
diffusion wrapper; network keys start with ``model.``), ``optimizer``, ``lr_scheduler`` and
``global_step``. The Fast-LiDAR fork (sander3101/Fast-LiDAR) saves the same keys, but its ``cfg``
is flat (its ``TrainingConfig`` fields: ``resolution``, ``model_base_channels``, ...) and its
network keys start with ``denoiser.`` (Fourier buffers: ``denoiser.coords_embedding.*``, R2DM:
``model.coords_encoding.*``); the format is detected (`checkpoint_format`, `key_style`).

    params = convert_r2dm_checkpoint("r2dm-h-kitti360-300k.pth")     # EMA weights, unconditional
    params = convert_r2dm_checkpoint("fastlidar.pth")                 # the fork: conditional
    python -m lidarup_jax.r2dm CKPT.pth OUTDIR [--ema | --weights] [--conditional]
    grads = weights_from_torch({"denoiser.in_conv.weight": g, ...}, config)   # torch names -> ours
    write_r2dm_checkpoint("out.pth", params)                           # ours -> R2DM's format

The result of a conversion is a `ModelParams` whose ``config`` is ``load_config("r2dm")``
(unconditional) or ``load_config("c")`` (conditional) with the image / model / training fields
replaced (`config_from_r2dm`), and whose ``coords`` is the checkpoint's ``coords`` table (R2DM's
network input angles; not necessarily the sensor's projection table). Any missing or
unexpected key, wrong shape or unsupported option raises a ValueError naming it.

One job per module, imported in this order (no module imports a later one):

    styles        which code base wrote a checkpoint; `KeyStyle`, `R2DM_KEYS`, `FASTLIDAR_KEYS`
    archive       torch-free reading: restricted unpickler, `LazyTensor`, `read_r2dm_checkpoint`
    torch_writer  torch-free writing of the same zip/pickle format
    keys          state-dict keys <-> our weight tree, torch layouts, buffers, key order
    cfg           their cfg <-> our `Config` (`config_from_r2dm`, `r2dm_cfg`, `fastlidar_cfg`)
    export        ours -> theirs: `write_r2dm_checkpoint`
    convert       theirs -> ours: `convert_r2dm_checkpoint`, `convert_to_directory`, `main`
"""

from lidarup_jax.r2dm import archive, cfg, convert, export, keys, styles
from lidarup_jax.r2dm.archive import LazyTensor, R2DMCheckpoint, read_r2dm_checkpoint
from lidarup_jax.r2dm.cfg import config_from_r2dm, fastlidar_cfg, r2dm_cfg
from lidarup_jax.r2dm.convert import convert_r2dm_checkpoint, convert_to_directory, main
from lidarup_jax.r2dm.export import write_r2dm_checkpoint
from lidarup_jax.r2dm.keys import (
    jax_flatten,
    r2dm_buffer_shapes,
    r2dm_key_map,
    weights_from_state_dict,
    weights_from_torch,
    weights_to_torch,
)
from lidarup_jax.r2dm.styles import FASTLIDAR_KEYS, R2DM_KEYS, KeyStyle, checkpoint_format, key_style

# every submodule's public names, in the docstring's order
__all__ = [*styles.__all__, *archive.__all__, *keys.__all__, *cfg.__all__, *export.__all__, *convert.__all__]

"""Import (and export) R2DM and Fast-LiDAR PyTorch checkpoints (``*.pth``) without PyTorch.

An R2DM checkpoint is a ``torch.save`` zip archive holding one pickled dict: ``cfg`` (nested
dict: data / model / diffusion / training), ``weights`` and ``ema_weights`` (state dicts of the
diffusion wrapper; network keys start with ``model.``), ``optimizer``, ``lr_scheduler`` and
``global_step``. The Fast-LiDAR fork (sander3101/Fast-LiDAR) saves the same keys, but its ``cfg``
is flat (its ``TrainingConfig`` fields: ``resolution``, ``model_base_channels``, ...) and its
network keys start with ``denoiser.`` (Fourier buffers: ``denoiser.coords_embedding.*``, R2DM:
``model.coords_encoding.*``); the format is detected (`checkpoint_format`, `key_style`).
This module reads the archive with a restricted unpickler that only admits the globals a state
dict needs (tensor rebuilding, the typed storage classes, ``OrderedDict``) and reads tensor
storages lazily into numpy, so only the chosen weights are ever loaded.

    params = convert_r2dm_checkpoint("r2dm-h-kitti360-300k.pth")     # EMA weights, unconditional
    params = convert_r2dm_checkpoint("fastlidar.pth")                 # the fork: conditional
    python -m lidarup_jax.r2dm_import CKPT.pth OUTDIR [--ema | --weights] [--conditional]
    grads = weights_from_torch({"denoiser.in_conv.weight": g, ...}, config)   # torch names -> ours
    write_r2dm_checkpoint("out.pth", params)                           # ours -> R2DM's format

The architecture is read from ``cfg`` and cross-checked against the state-dict shapes
(`config_from_r2dm`: any base width, channel multipliers, per-level residual block counts,
GroupNorm groups, heads and time-embedding width R2DM's ``EfficientUNet`` accepts); the result
is a `ModelParams` whose ``config`` is ``load_config("r2dm")`` (unconditional) or
``load_config("c")`` (conditional) with the image / model / training fields replaced, and whose
``coords`` is the checkpoint's ``coords`` table (R2DM's network input angles; not necessarily
the sensor's projection table). Any missing or unexpected key, wrong shape or unsupported
option raises a ValueError naming it.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import io
import os
import pickle
import struct
import sys
import zipfile
from typing import Any, Mapping, Optional

import numpy as np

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

# --------------------------------------------------------------------------- torch-free reading

_STORAGE_DTYPES = {
    "FloatStorage": np.float32,
    "DoubleStorage": np.float64,
    "HalfStorage": np.float16,
    "LongStorage": np.int64,
    "IntStorage": np.int32,
    "ShortStorage": np.int16,
    "CharStorage": np.int8,
    "ByteStorage": np.uint8,
    "BoolStorage": np.bool_,
    "BFloat16Storage": "bfloat16",
}


@dataclasses.dataclass(frozen=True)
class _StorageType:
    name: str

    @property
    def dtype(self):
        dt = _STORAGE_DTYPES[self.name]
        if dt == "bfloat16":
            import ml_dtypes

            return np.dtype(ml_dtypes.bfloat16)
        return np.dtype(dt)


class _Storage:
    """A storage of the archive, read on first use."""

    def __init__(self, archive: "_Archive", key: str, stype: _StorageType, numel: int):
        self.archive, self.key, self.stype, self.numel = archive, key, stype, numel
        self._data = None

    def array(self) -> np.ndarray:
        if self._data is None:
            raw = self.archive.read(f"data/{self.key}")
            dt = self.stype.dtype
            if len(raw) < self.numel * dt.itemsize:
                raise ValueError(f"{self.archive.path}: storage data/{self.key} is truncated")
            self._data = np.frombuffer(raw, dtype=dt.newbyteorder(self.archive.byteorder), count=self.numel)
        return self._data


class LazyTensor:
    """A tensor of the checkpoint: ``shape``, ``dtype`` now, ``.numpy()`` reads its storage."""

    def __init__(self, storage: _Storage, offset: int, shape: tuple[int, ...], stride: tuple[int, ...]):
        self.storage, self.offset, self.shape, self.stride = storage, int(offset), tuple(shape), tuple(stride)

    @property
    def dtype(self) -> np.dtype:
        return self.storage.stype.dtype

    def numpy(self) -> np.ndarray:
        """A fresh, contiguous, native-byte-order numpy copy."""
        flat = self.storage.array()
        n = int(np.prod(self.shape)) if self.shape else 1
        if n == 0:
            return np.zeros(self.shape, self.dtype)
        last = self.offset + sum((s - 1) * st for s, st in zip(self.shape, self.stride))
        if self.offset < 0 or last >= flat.size:
            raise ValueError(f"{self.storage.archive.path}: tensor view runs past storage data/{self.storage.key}")
        view = np.lib.stride_tricks.as_strided(
            flat[self.offset :], shape=self.shape, strides=[st * flat.itemsize for st in self.stride]
        )
        return np.array(view, dtype=self.dtype.newbyteorder("="), order="C")  # 0-d stays 0-d

    def __repr__(self):
        return f"LazyTensor(shape={self.shape}, dtype={self.dtype})"


def _rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, backward_hooks=None, metadata=None):
    if not isinstance(storage, _Storage):
        raise pickle.UnpicklingError("tensor rebuilt from something that is not a storage")
    return LazyTensor(storage, storage_offset, tuple(size), tuple(stride))


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None):
    return data


class _Archive:
    def __init__(self, path: str, zf: zipfile.ZipFile):
        self.path = path
        self.zf = zf
        names = zf.namelist()
        pkls = [n for n in names if n.endswith("/data.pkl") or n == "data.pkl"]
        if len(pkls) != 1:
            raise ValueError(f"{path}: not a torch.save zip archive (expected one data.pkl, found {len(pkls)})")
        self.prefix = pkls[0][: -len("data.pkl")]
        bo = self.prefix + "byteorder"
        self.byteorder = "<"
        if bo in names:
            order = zf.read(bo).decode().strip()
            if order not in ("little", "big"):
                raise ValueError(f"{path}: unknown byteorder {order!r}")
            self.byteorder = "<" if order == "little" else ">"

    def read(self, name: str) -> bytes:
        try:
            return self.zf.read(self.prefix + name)
        except KeyError:
            raise ValueError(f"{self.path}: archive entry {self.prefix + name!r} is missing") from None


class _RestrictedUnpickler(pickle.Unpickler):
    """Only the globals a (nested) state dict needs; anything else is refused by name."""

    _ALLOWED = {
        ("collections", "OrderedDict"): collections.OrderedDict,
        ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor_v2,
        ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    }

    def __init__(self, file, archive: _Archive):
        super().__init__(file)
        self.archive = archive
        self.storages: dict[str, _Storage] = {}

    def find_class(self, module, name):
        if (module, name) in self._ALLOWED:
            return self._ALLOWED[(module, name)]
        if module == "torch" and name in _STORAGE_DTYPES:
            return _StorageType(name)
        raise pickle.UnpicklingError(
            f"{self.archive.path}: refusing to load global {module}.{name} (not part of a plain state-dict checkpoint)"
        )

    def persistent_load(self, pid):
        if not (isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage"):
            raise pickle.UnpicklingError(f"{self.archive.path}: unsupported persistent id {pid!r}")
        _, stype, key, _location, numel = pid
        if not isinstance(stype, _StorageType):
            raise pickle.UnpicklingError(f"{self.archive.path}: unsupported storage type {stype!r}")
        key = str(key)
        if key not in self.storages:
            self.storages[key] = _Storage(self.archive, key, stype, int(numel))
        return self.storages[key]


def _load_pickle(path: str) -> tuple[Any, zipfile.ZipFile]:
    if not os.path.isfile(path):
        raise ValueError(f"{path}: no such checkpoint file")
    try:
        zf = zipfile.ZipFile(path)
    except zipfile.BadZipFile:
        raise ValueError(f"{path}: not a zip archive (legacy torch.save format is not supported)") from None
    archive = _Archive(path, zf)
    try:
        obj = _RestrictedUnpickler(io.BytesIO(archive.read("data.pkl")), archive).load()
    except (pickle.UnpicklingError, EOFError, AttributeError, TypeError) as e:
        raise ValueError(f"{path}: cannot read checkpoint: {e}") from None
    return obj, zf


@dataclasses.dataclass
class R2DMCheckpoint:
    """A read checkpoint: ``cfg`` (dict), state dicts of `LazyTensor` and ``global_step``."""

    path: str
    cfg: dict
    weights: Mapping[str, LazyTensor]
    ema_weights: Optional[Mapping[str, LazyTensor]]
    global_step: Optional[int]
    _zip: Any = dataclasses.field(default=None, repr=False)

    def close(self):
        if self._zip is not None:
            self._zip.close()
            self._zip = None

    @property
    def format(self) -> str:
        """"r2dm" or "fastlidar" (the Fast-LiDAR fork: flat cfg, ``denoiser.*`` keys)."""
        return checkpoint_format(self.cfg, self.weights)

    def state_dict(self, use_ema: bool = True) -> Mapping[str, LazyTensor]:
        which = "ema_weights" if use_ema else "weights"
        sd = self.ema_weights if use_ema else self.weights
        if sd is None:
            raise ValueError(f"{self.path}: checkpoint has no {which!r} entry")
        return sd


def read_r2dm_checkpoint(path: str) -> R2DMCheckpoint:
    """Open an R2DM checkpoint; tensors stay in the file until `LazyTensor.numpy` (call
    `R2DMCheckpoint.close` when done)."""
    path = os.fspath(path)
    obj, zf = _load_pickle(path)
    if not isinstance(obj, dict):
        zf.close()
        raise ValueError(f"{path}: expected a dict with cfg/weights/ema_weights, got {type(obj).__name__}")
    for k in ("cfg", "weights"):
        if k not in obj:
            zf.close()
            raise ValueError(f"{path}: checkpoint has no {k!r} entry (keys: {sorted(map(str, obj))})")
    for k in ("weights", "ema_weights"):
        sd = obj.get(k)
        if sd is not None and not (isinstance(sd, Mapping) and all(isinstance(v, LazyTensor) for v in sd.values())):
            zf.close()
            raise ValueError(f"{path}: {k!r} is not a state dict of tensors")
    if not isinstance(obj["cfg"], Mapping):
        zf.close()
        raise ValueError(f"{path}: 'cfg' is not a dict")
    step = obj.get("global_step")
    return R2DMCheckpoint(
        path=path,
        cfg=dict(obj["cfg"]),
        weights=obj["weights"],
        ema_weights=obj.get("ema_weights"),
        global_step=None if step is None else int(step),
        _zip=zf,
    )


# --------------------------------------------------------------------------- key naming

_FIR_DOWN = np.array([1, 3, 3, 1], np.float32) / np.float32(8)
_FIR_UP = _FIR_DOWN * np.float32(2)
_SCALE = np.float32(1 / np.sqrt(2))
_COORDS_ENCODINGS = {"fourier_features": "fourier", None: "none", "none": "none"}


@dataclasses.dataclass(frozen=True)
class KeyStyle:
    """How a checkpoint names the network's tensors.

    R2DM (``R2DM_KEYS``): ``model.*``, Fourier buffers under ``model.coords_encoding.*``.
    The Fast-LiDAR fork (``FASTLIDAR_KEYS``): ``denoiser.*`` and ``denoiser.coords_embedding.*``
    (R2DM checkpoints from before its rename use ``model.coords_embedding.*``). This module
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


# --------------------------------------------------------------------------- architecture


def _err(path: str, msg: str) -> ValueError:
    return ValueError(f"{path}: {msg}")


def _shape(sd: Mapping[str, Any], key: str, path: str) -> tuple[int, ...]:
    if key not in sd:
        raise _err(path, f"missing key {key!r}")
    return tuple(sd[key].shape)


def _levels_tuple(value, n: int, name: str, path: str) -> tuple[int, ...]:
    if isinstance(value, int) and not isinstance(value, bool):
        return (value,) * n
    if isinstance(value, (list, tuple)) and all(isinstance(v, int) and not isinstance(v, bool) for v in value):
        if len(value) != n:
            raise _err(path, f"{name}={list(value)!r} has {len(value)} entries, the weights have {n} levels")
        return tuple(value)
    raise _err(path, f"{name} must be an int or a list of ints, got {value!r}")


# The fork's flat TrainingConfig field -> (section, key) of R2DM's nested cfg.
_FORK_CFG = {
    "model_name": ("model", "architecture"),
    "model_base_channels": ("model", "base_channels"),
    "model_temb_channels": ("model", "temb_channels"),
    "model_channel_multiplier": ("model", "channel_multiplier"),
    "model_num_residual_blocks": ("model", "num_residual_blocks"),
    "model_gn_num_groups": ("model", "gn_num_groups"),
    "model_gn_eps": ("model", "gn_eps"),
    "model_attn_num_heads": ("model", "attn_num_heads"),
    "model_coords_embedding": ("model", "coords_encoding"),
    # model_dropout is never read by the fork (dropout 0 is hard-coded): not mapped
    "resolution": ("data", "resolution"),
    "image_format": ("data", "depth_format"),
    "lidar_projection": ("data", "projection"),
    "train_depth": ("data", "train_depth"),
    "train_reflectance": ("data", "train_reflectance"),
    "diffusion_objective": ("diffusion", "prediction_type"),
    "diffusion_beta_schedule": ("diffusion", "noise_schedule"),
    "diffusion_timesteps_type": ("diffusion", "timestep_type"),
    "diffusion_task": ("diffusion", "task"),
    "diffusion_mask": ("diffusion", "mask"),
    "diffusion_num_sampling_steps": ("diffusion", "num_sampling_steps"),
    **{k: ("training", k) for k in (
        "batch_size_train", "num_steps", "lr", "lr_warmup_steps", "adam_beta1", "adam_beta2",
        "adam_weight_decay", "adam_epsilon", "ema_decay", "ema_update_every", "mixed_precision", "seed")},
}

# The fork's diffusion_mask -> our mask families ("complex" = jitter lines; "mixed" draws from
# its class attribute mixed_tasks = complex, pepper, upsample). Every upsampling mask is 4x.
_FORK_MASKS = {
    "upsample": ("upsample",),
    "simple": ("simple",),
    "complex": ("jitter",),
    "pepper": ("pepper",),
    "mixed": ("jitter", "pepper", "upsample"),
}


def _nested_cfg(cfg: Mapping, path: str) -> tuple[str, dict, dict]:
    """(format, R2DM-style nested cfg, {(section, key): the name to show in messages})."""
    if checkpoint_format(cfg) == "r2dm":
        if not isinstance(cfg.get("model"), Mapping):
            raise _err(path, "cfg has no 'model' section")
        nested = {s: dict(cfg.get(s) or {}) for s in ("data", "model", "diffusion", "training")}
        return "r2dm", nested, {}
    nested: dict = {"data": {}, "model": {}, "diffusion": {}, "training": {}}
    names = {}
    for flat, (section, key) in _FORK_CFG.items():
        if flat in cfg:
            nested[section][key] = cfg[flat]
            names[(section, key)] = flat
    return "fastlidar", nested, names


def config_from_r2dm(cfg: Mapping, state_dict: Mapping[str, Any], path: str = "checkpoint", conditional: Optional[bool] = None):
    """Our `Config` for the ``cfg`` of an R2DM or Fast-LiDAR checkpoint, cross-checked against
    the state-dict shapes (either key style, see `KeyStyle`).

    Args:
      cfg: R2DM's nested cfg (data / model / diffusion / training) or the fork's flat one.
      state_dict: tensor name -> anything with ``.shape`` (`LazyTensor`, numpy array).
      conditional: the model was trained with masks (Fast-LiDAR): base ``load_config("c")``,
        sampled with `upsample`; or not (R2DM): base ``load_config("r2dm")``, sampled with
        RePaint. None (default): True for a fork checkpoint (unless its diffusion_task is
        "generate"), False for an R2DM one.
    Returns:
      The base config with ``image`` (size from ``cfg.data.resolution`` / ``cfg.resolution``,
      else the ``coords`` buffer), ``model`` and the training hyper-parameters replaced; a fork
      checkpoint also gets its training masks (``diffusion_mask``, 4x upsampling).
    Raises:
      ValueError naming any option our network cannot represent or any entry that disagrees
      with the weights.
    """
    from lidarup_jax.config import ModelConfig, load_config

    fmt, c, names = _nested_cfg(cfg, path)

    def label(section, key):
        return "cfg." + names.get((section, key), f"{section}.{key}")

    mcfg, dcfg, diff = c["model"], c["data"], c["diffusion"]
    try:
        style = key_style(state_dict)
    except ValueError as e:
        raise _err(path, str(e)) from None
    K = style.name
    arch = mcfg.get("architecture", "efficient_unet")
    if arch != "efficient_unet":
        raise _err(path, f"unsupported architecture {label('model', 'architecture')}={arch!r} (only 'efficient_unet')")
    enc = mcfg.get("coords_encoding", mcfg.get("coords_embedding", "fourier_features"))
    if enc not in _COORDS_ENCODINGS:
        raise _err(path, f"unsupported {label('model', 'coords_encoding')}={enc!r} (supported: 'fourier_features', None)")
    coord_encoding = _COORDS_ENCODINGS[enc]
    if float(mcfg.get("dropout", 0.0) or 0.0) != 0.0:
        raise _err(path, f"unsupported {label('model', 'dropout')}={mcfg['dropout']!r} (only 0)")
    depth_format = dcfg.get("depth_format", "log_depth")
    if depth_format != "log_depth":
        raise _err(path, f"unsupported {label('data', 'depth_format')}={depth_format!r} (only 'log_depth')")
    projection = str(dcfg.get("projection", "spherical"))
    if not projection.startswith("spherical"):
        raise _err(path, f"unsupported {label('data', 'projection')}={projection!r} (only the 'spherical' projection)")
    for key, want in (("prediction_type", "eps"), ("noise_schedule", "cosine"), ("timestep_type", "continuous")):
        if key in diff and diff[key] != want:
            raise _err(path, f"unsupported {label('diffusion', key)}={diff[key]!r} (only {want!r})")

    # --- from the state dict
    in_key, out_key, coords_key = K("model.in_conv.weight"), K("model.out_conv.weight"), K("model.coords")
    base = _shape(state_dict, in_key, path)
    if len(base) != 4:
        raise _err(path, f"key {in_key!r} has shape {base}, expected a 4-d conv weight")
    base_channels, in_channels = base[0], base[1]
    data_channels = _shape(state_dict, out_key, path)[0]
    coords_shape = _shape(state_dict, coords_key, path)
    if len(coords_shape) != 4 or coords_shape[:2] != (1, 2):
        raise _err(path, f"key {coords_key!r} has shape {coords_shape}, expected (1, 2, H, W)")
    if dcfg.get("resolution") is not None:
        height, width = _levels_tuple(dcfg["resolution"], 2, label("data", "resolution"), path)
        if (height, width) != coords_shape[2:]:
            raise _err(path, f"{label('data', 'resolution')}={[height, width]} disagrees with key {coords_key!r} "
                       f"of shape {coords_shape}")
    else:
        height, width = coords_shape[2], coords_shape[3]
    levels = 0
    while any(k.startswith(K(f"model.d_block{levels + 1}.")) for k in state_dict):
        levels += 1
    if levels == 0:
        raise _err(path, f"missing key {K('model.d_block1.residual_blocks.0.conv1.weight')!r} (no down blocks)")
    mults, blocks, attn = [], [], []
    for k in range(1, levels + 1):
        out_ch = _shape(state_dict, K(f"model.d_block{k}.residual_blocks.0.conv1.weight"), path)[0]
        if out_ch % base_channels:
            raise _err(path, f"d_block{k} width {out_ch} is not a multiple of base_channels {base_channels}")
        mults.append(out_ch // base_channels)
        n = 0
        while K(f"model.d_block{k}.residual_blocks.{n}.conv1.weight") in state_dict:
            n += 1
        blocks.append(n)
        attn.append(K(f"model.d_block{k}.self_attn_block.norm.weight") in state_dict)

    # --- cross-check against cfg
    def check(section, key, cfg_value, found):
        if cfg_value is not None and cfg_value != found:
            raise _err(path, f"{label(section, key)}={cfg_value!r} disagrees with the weights ({found!r})")

    check("model", "base_channels", mcfg.get("base_channels"), base_channels)
    if mcfg.get("channel_multiplier") is not None:
        want = _levels_tuple(mcfg["channel_multiplier"], levels, label("model", "channel_multiplier"), path)
        check("model", "channel_multiplier", want, tuple(mults))
    if mcfg.get("num_residual_blocks") is not None:
        want = _levels_tuple(mcfg["num_residual_blocks"], levels, label("model", "num_residual_blocks"), path)
        for k, (w, n) in enumerate(zip(want, blocks), start=1):
            if w != n:
                key = K(f"model.d_block{k}.residual_blocks.{min(w, n)}.conv1.weight")
                raise _err(path, f"{label('model', 'num_residual_blocks')}={mcfg['num_residual_blocks']!r} disagrees with "
                           f"the weights ({blocks}): level {k} has {n} residual blocks, so key {key!r} is "
                           f"{'missing' if w > n else 'unexpected'}")
    temb = mcfg.get("temb_channels")
    temb_key = K("model.time_embedding.1.weight")
    temb_shape = _shape(state_dict, temb_key, path)
    if len(temb_shape) != 2 or temb_shape[1] != base_channels:
        raise _err(path, f"key {temb_key!r} has shape {temb_shape}, expected (temb_channels, {base_channels})")
    temb_found = temb_shape[0]
    check("model", "temb_channels", temb, temb_found)
    if dcfg.get("train_depth") is not None or dcfg.get("train_reflectance") is not None:
        n_data = int(bool(dcfg.get("train_depth"))) + int(bool(dcfg.get("train_reflectance")))
        if n_data != data_channels:
            raise _err(path, f"{label('data', 'train_depth')} + {label('data', 'train_reflectance')} = {n_data} "
                       f"channels disagrees with the weights ({data_channels})")

    if conditional is None:
        conditional = fmt == "fastlidar" and diff.get("task", "inpaint") != "generate"
    base_cfg = load_config("c" if conditional else "r2dm")
    masks = base_cfg.masks
    if conditional and fmt == "fastlidar" and diff.get("mask") is not None:
        if diff["mask"] not in _FORK_MASKS:
            raise _err(path, f"unsupported {label('diffusion', 'mask')}={diff['mask']!r} (known: {sorted(_FORK_MASKS)})")
        masks = dataclasses.replace(masks, families=_FORK_MASKS[diff["mask"]], upsample_factors=(4,))
    try:
        model = ModelConfig(
            data_channels=data_channels,
            base_channels=base_channels,
            channel_multipliers=tuple(mults),
            num_res_blocks=blocks[0] if len(set(blocks)) == 1 else tuple(blocks),
            attention_levels=tuple(attn),
            num_groups=int(mcfg.get("gn_num_groups", 8)),
            gn_eps=float(mcfg.get("gn_eps", 1e-6)),
            num_heads=int(mcfg.get("attn_num_heads", 8)),
            coord_encoding=coord_encoding,
            circular_padding=bool(mcfg.get("ring", True)),
            dropout=0.0,
            compute_dtype="float32",
            temb_channels=None if temb_found == 4 * base_channels else temb_found,
        )
        image = dataclasses.replace(
            base_cfg.image,
            height=height,
            width=width,
            min_depth=float(dcfg.get("min_depth", base_cfg.image.min_depth)),
            max_depth=float(dcfg.get("max_depth", base_cfg.image.max_depth)),
        )
        train = _train_from_r2dm(base_cfg.train, c["training"])
        name = ("fast-lidar" if fmt == "fastlidar" else "r2dm") + "-checkpoint"
        if fmt == "r2dm" and conditional:
            name = "fast-lidar-checkpoint"
        config = dataclasses.replace(base_cfg, name=name, image=image, model=model, train=train, masks=masks)
    except ValueError as e:
        raise _err(path, f"unsupported architecture: {e}") from None
    expected_in = data_channels + _num_coord_channels(model, height, width)
    if in_channels != expected_in:
        raise _err(path, f"key {in_key!r} has {in_channels} input channels, expected {expected_in} "
                   f"({data_channels} data + coordinate features of {coord_encoding!r})")
    return config


def _train_from_r2dm(train, t: dict):
    mapping = {
        "batch_size_train": "batch_size",
        "lr": "learning_rate",
        "adam_beta1": "adam_b1",
        "adam_beta2": "adam_b2",
        "adam_epsilon": "adam_eps",
        "adam_weight_decay": "weight_decay",
        "lr_warmup_steps": "warmup_steps",
        "num_steps": "total_steps",
        "ema_decay": "ema_decay",
        "ema_update_every": "ema_every",
    }
    kw = {ours: t[theirs] for theirs, ours in mapping.items() if t.get(theirs) is not None}
    for k in ("batch_size", "warmup_steps", "total_steps", "ema_every"):
        if k in kw:
            kw[k] = int(kw[k])
    for k in ("learning_rate", "adam_b1", "adam_b2", "adam_eps", "weight_decay", "ema_decay"):
        if k in kw:
            kw[k] = float(kw[k])
    if "warmup_steps" in kw:  # R2DM's EMA starts after the warm-up (update_after_step)
        kw["ema_start"] = kw["warmup_steps"]
    return dataclasses.replace(train, **kw)


def _num_coord_channels(model, height: int, width: int) -> int:
    from lidarup_jax.unet import num_fourier_features

    return 0 if model.coord_encoding == "none" else 2 * sum(num_fourier_features(height, width))


# --------------------------------------------------------------------------- key mapping


def _r2dm_module(names: tuple[str, ...]) -> str:
    """Our module path (without the leaf) -> R2DM module name (canonical spelling)."""
    top = names[0]
    fixed = {"time_mlp_in": "time_embedding.1", "time_mlp_out": "time_embedding.3", "in_conv": "in_conv", "out_conv": "out_conv"}
    if top in fixed:
        return "model." + fixed[top]
    kind, k = top.split("_")
    block = f"model.{'d' if kind == 'down' else 'u'}_block{int(k) + 1}"
    sub = names[1]
    if sub == "down_conv":
        return f"{block}.downsample.0"
    if sub == "up_conv":
        return f"{block}.upsample.1"
    if sub.startswith("res_"):
        i = int(sub.split("_")[1])
        layer = {"norm1": "norm1", "conv1": "conv1", "adagn": "norm2.proj.1", "conv2": "conv2", "skip": "skip"}[names[2]]
        return f"{block}.residual_blocks.{i}.{layer}"
    if sub == "attn":
        return f"{block}.self_attn_block." + {"norm": "norm", "qkv": "attn", "out_proj": "attn.out_proj"}[names[2]]
    raise KeyError(names)


def _r2dm_leaf(module_names: tuple[str, ...], leaf: str) -> str:
    if module_names[-1] == "qkv":
        return {"kernel": "in_proj_weight", "bias": "in_proj_bias"}[leaf]
    return {"kernel": "weight", "scale": "weight", "bias": "bias"}[leaf]


def _to_torch_shape(shape: tuple[int, ...]) -> tuple[int, ...]:
    if len(shape) == 4:  # HWIO -> OIHW
        return (shape[3], shape[2], shape[0], shape[1])
    if len(shape) == 2:  # (in, out) -> (out, in)
        return (shape[1], shape[0])
    return tuple(shape)


def _from_torch(a: np.ndarray) -> np.ndarray:
    """Torch layout -> ours: OIHW -> HWIO, (out, in) -> (in, out), vectors unchanged."""
    if a.ndim == 4:
        return np.ascontiguousarray(a.transpose(2, 3, 1, 0))
    if a.ndim == 2:
        return np.ascontiguousarray(a.T)
    return a


def _to_torch(a: np.ndarray) -> np.ndarray:
    """Our layout -> torch: HWIO -> OIHW, (in, out) -> (out, in), vectors unchanged."""
    if a.ndim == 4:
        return np.ascontiguousarray(a.transpose(3, 2, 0, 1))
    if a.ndim == 2:
        return np.ascontiguousarray(a.T)
    return a


def r2dm_key_map(config, style: KeyStyle = R2DM_KEYS) -> dict[str, tuple[tuple[str, ...], tuple[int, ...]]]:
    """Torch state-dict key -> (our weight path, torch tensor shape), for every trainable tensor
    (names in ``style``: `R2DM_KEYS` by default, `FASTLIDAR_KEYS` for the fork)."""
    from lidarup_jax.model import weight_shapes

    out = {}
    for path, sd in jax_flatten(weight_shapes(config)):
        key = _r2dm_module(path[:-1]) + "." + _r2dm_leaf(path[:-1], path[-1])
        out[style.name(key)] = (path, _to_torch_shape(tuple(sd.shape)))
    return out


def r2dm_buffer_shapes(config, style: KeyStyle = R2DM_KEYS) -> dict[str, tuple[tuple[int, ...], ...]]:
    """Torch buffer key -> accepted shapes (not trainable; checked, not converted).

    ``_dummy`` (a device-tracking buffer of the diffusion wrapper) is optional."""
    return {style.name(k): v for k, v in _canonical_buffer_shapes(config).items()}


def _canonical_buffer_shapes(config) -> dict[str, tuple[tuple[int, ...], ...]]:
    m = config.model
    h, w = config.image.height, config.image.width
    out: dict[str, tuple[tuple[int, ...], ...]] = {"model.coords": ((1, 2, h, w),)}
    if m.coord_encoding == "fourier":
        f = _num_coord_channels(m, h, w) // 2
        out["model.coords_encoding.freqs"] = ((f, 2, 1, 1),)
        out["model.coords_encoding.phase"] = ((f,),)
    for k in range(1, m.num_levels + 1):
        for side in "du":
            block = f"model.{side}_block{k}"
            for i in range(m.blocks_per_level[k - 1]):
                out[f"{block}.residual_blocks.{i}.scale"] = ((), (1,))
            if m.attention_levels[k - 1]:
                out[f"{block}.self_attn_block.scale"] = ((), (1,))
        if k > 1:
            out[f"model.d_block{k}.downsample.1.kernel"] = ((4,),)
            out[f"model.u_block{k}.upsample.0.kernel"] = ((4,),)
    return out


def jax_flatten(tree, prefix=()):
    """[(path tuple, leaf)] of a nested dict, sorted by path."""
    items = []
    for k in sorted(tree):
        v = tree[k]
        if isinstance(v, Mapping):
            items.extend(jax_flatten(v, prefix + (k,)))
        else:
            items.append((prefix + (k,), v))
    return items


def _fourier_tables(config) -> tuple[np.ndarray, np.ndarray]:
    """R2DM's FourierFeatures buffers: freqs (F, 2, 1, 1) = 2^k per angle, phase (F,) = 0."""
    from lidarup_jax.unet import num_fourier_features

    lh, lw = num_fourier_features(config.image.height, config.image.width)
    freqs = np.zeros((lh + lw, 2), np.float32)
    freqs[:lh, 0] = 2.0 ** np.arange(lh)
    freqs[lh:, 1] = 2.0 ** np.arange(lw)
    return freqs.reshape(lh + lw, 2, 1, 1), np.zeros(lh + lw, np.float32)


def _check_buffer(canonical: str, key: str, arr: np.ndarray, config, path: str):
    if canonical.endswith(".scale"):
        if not np.allclose(arr, _SCALE, rtol=0, atol=1e-7):
            raise _err(path, f"unsupported architecture: key {key!r} = {arr.ravel().tolist()} (only 1/sqrt(2))")
    elif canonical.endswith("downsample.1.kernel") or canonical.endswith("upsample.0.kernel"):
        want = _FIR_DOWN if "downsample" in canonical else _FIR_UP
        if not np.allclose(arr, want, rtol=0, atol=1e-7):
            raise _err(path, f"unsupported architecture: key {key!r} = {arr.tolist()} (only the [1,3,3,1] FIR, {want.tolist()})")
    elif canonical == "model.coords_encoding.freqs":
        want, _ = _fourier_tables(config)
        if not np.array_equal(arr.reshape(want.shape), want):
            raise _err(path, f"unsupported architecture: key {key!r} is not the standard Fourier frequency table")
    elif canonical == "model.coords_encoding.phase":
        if np.any(arr != 0):
            raise _err(path, f"unsupported architecture: key {key!r} has a non-zero phase")
    elif canonical == "model.coords":
        if not np.all(np.isfinite(arr)):
            raise _err(path, f"key {key!r} has non-finite angles")


def _as_float32(v, key: str, path: str) -> np.ndarray:
    a = v.numpy() if isinstance(v, LazyTensor) else np.asarray(v)
    if not np.issubdtype(a.dtype, np.floating) and a.dtype.name != "bfloat16":
        raise _err(path, f"key {key!r} has dtype {a.dtype}, expected floating point")
    return a.astype(np.float32)


def _check_keys(keys, required, allowed, path: str):
    missing = sorted(set(required) - set(keys))
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise _err(path, f"missing key {missing[0]!r}{more}")
    unexpected = sorted(set(keys) - set(allowed))
    if unexpected:
        more = f" (and {len(unexpected) - 1} more)" if len(unexpected) > 1 else ""
        raise _err(path, f"unexpected key {unexpected[0]!r}{more}")


def _map_trainable(arrays: Mapping[str, Any], kmap, path: str, check_finite: bool) -> dict:
    from lidarup_jax.params import nest_flat_dict

    flat = {}
    for key, (ours, shape) in kmap.items():
        shp = tuple(arrays[key].shape)
        if shp != shape:
            raise _err(path, f"key {key!r} has shape {shp}, expected {shape}")
        a = _as_float32(arrays[key], key, path)
        if check_finite and not np.all(np.isfinite(a)):
            raise _err(path, f"key {key!r} has non-finite values")
        flat[ours] = _from_torch(a)
    return nest_flat_dict(flat)


def weights_from_torch(arrays: Mapping[str, Any], config, path: str = "arrays") -> dict:
    """Torch-named trainable tensors -> our nested weight dict (e.g. recorded gradients).

    Args:
      arrays: ``{state-dict key: array}`` for every trainable tensor of ``config``'s network, in
        torch layout (conv OIHW, linear (out, in)), named either way (``model.*`` or
        ``denoiser.*``, see `key_style`); values are numpy arrays, `LazyTensor` or anything
        ``np.asarray`` takes. Buffers (``coords``, ``*.scale``, ``*.kernel``, Fourier tables,
        ``_dummy``) may be present and are ignored.
    Returns:
      The weight pytree of `lidarup_jax.model.weight_shapes(config)` (Flax layout: conv HWIO,
      dense (in, out)) of float32 numpy arrays; the mapping is a pure transpose per tensor, so
      it maps gradients as it maps weights.
    Raises:
      ValueError naming the first missing / unexpected key or wrong shape.
    """
    try:
        style = key_style(arrays)
    except ValueError as e:
        raise _err(path, str(e)) from None
    kmap = r2dm_key_map(config, style)
    buffers = r2dm_buffer_shapes(config, style)
    _check_keys(arrays, kmap, set(kmap) | set(buffers) | {"_dummy"}, path)
    return _map_trainable(arrays, kmap, path, check_finite=False)


def weights_to_torch(weights: Mapping, config, style: KeyStyle = R2DM_KEYS) -> dict[str, np.ndarray]:
    """Inverse of `weights_from_torch`: our weight pytree -> ``{torch key: float32 numpy array}``
    in torch layout, trainable tensors only, in the key order of `r2dm_key_map`."""
    kmap = r2dm_key_map(config, style)
    out = {}
    for key, (ours, shape) in kmap.items():
        leaf = weights
        for n in ours:
            leaf = leaf[n]
        a = _to_torch(np.asarray(leaf, np.float32))
        if a.shape != shape:
            raise ValueError(f"weights_to_torch: weight {'/'.join(ours)} has torch shape {a.shape}, expected {shape}")
        out[key] = a
    return out


def weights_from_state_dict(state_dict: Mapping[str, Any], config, path: str = "checkpoint") -> tuple[dict, np.ndarray]:
    """Convert a full R2DM / Fast-LiDAR state dict (values: `LazyTensor` or numpy arrays) for
    ``config``, checking every buffer.

    Returns:
      (weights, coords): our nested weight dict of float32 numpy arrays and the (H, W, 2)
      float32 ``coords`` table (elevation, azimuth in radians).
    Raises:
      ValueError naming the first missing / unexpected key, wrong shape or unsupported buffer.
    """
    try:
        style = key_style(state_dict)
    except ValueError as e:
        raise _err(path, str(e)) from None
    kmap = r2dm_key_map(config, style)
    canon_buffers = _canonical_buffer_shapes(config)
    buffers = {style.name(k): v for k, v in canon_buffers.items()}
    _check_keys(state_dict, set(kmap) | set(buffers), set(kmap) | set(buffers) | {"_dummy"}, path)
    for canonical, shapes in canon_buffers.items():
        key = style.name(canonical)
        shp = tuple(state_dict[key].shape)
        if shp not in shapes:
            raise _err(path, f"key {key!r} has shape {shp}, expected {shapes[0]}")
        _check_buffer(canonical, key, _as_float32(state_dict[key], key, path), config, path)
    weights = _map_trainable(state_dict, kmap, path, check_finite=True)
    coords_key = style.name("model.coords")
    coords = np.ascontiguousarray(_as_float32(state_dict[coords_key], coords_key, path)[0].transpose(1, 2, 0))
    return weights, coords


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
    import jax
    import jax.numpy as jnp

    from lidarup_jax.params import ModelParams

    sd = ckpt.state_dict(use_ema)
    config = config_from_r2dm(ckpt.cfg, sd, ckpt.path, conditional)
    weights, coords = weights_from_state_dict(sd, config, ckpt.path)
    weights = jax.tree_util.tree_map(jnp.asarray, weights)
    return ModelParams(weights=weights, coords=jnp.asarray(coords), config=config), ckpt.global_step


# --------------------------------------------------------------------------- torch-free writing


def _torch_key_order(config) -> list[str]:
    """Every state-dict key of the diffusion wrapper in torch's ``state_dict()`` order
    (canonical spelling): ``_dummy``, the network's own buffer, then its modules as R2DM's
    ``EfficientUNet`` registers them (per module: parameters, then buffers, then children)."""
    m = config.model
    keys = ["_dummy", "model.coords"]
    if m.coord_encoding == "fourier":
        keys += ["model.coords_encoding.freqs", "model.coords_encoding.phase"]
    keys += [f"model.time_embedding.{i}.{p}" for i in (1, 3) for p in ("weight", "bias")]
    keys += ["model.in_conv.weight", "model.in_conv.bias"]
    wb = ("weight", "bias")
    levels = m.num_levels
    widths = [m.base_channels] + [m.base_channels * c for c in m.channel_multipliers]

    def block(side: str, k: int) -> list[str]:
        b = f"model.{side}_block{k}"
        out = []
        if side == "d" and k > 1:
            out += [f"{b}.downsample.0.{p}" for p in wb] + [f"{b}.downsample.1.kernel"]
        for i in range(m.blocks_per_level[k - 1]):
            r = f"{b}.residual_blocks.{i}"
            out += [f"{r}.scale"] + [f"{r}.{layer}.{p}" for layer in ("norm1", "conv1", "norm2.proj.1", "conv2") for p in wb]
            if side == "d":
                cin = widths[k] if (i or k > 1) else widths[0]
                cout = widths[k]
            else:
                cin = (widths[k] if k == levels else 2 * widths[k]) if i == 0 else widths[k - 1]
                cout = widths[k - 1]
            if cin != cout:
                out += [f"{r}.skip.{p}" for p in wb]
        if m.attention_levels[k - 1]:
            a = f"{b}.self_attn_block"
            out += [f"{a}.scale", f"{a}.norm.weight", f"{a}.norm.bias", f"{a}.attn.in_proj_weight",
                    f"{a}.attn.in_proj_bias", f"{a}.attn.out_proj.weight", f"{a}.attn.out_proj.bias"]
        if side == "u" and k > 1:
            out += [f"{b}.upsample.0.kernel"] + [f"{b}.upsample.1.{p}" for p in wb]
        return out

    for k in range(1, levels + 1):
        keys += block("d", k)
    for k in range(levels, 0, -1):
        keys += block("u", k)
    return keys + ["model.out_conv.weight", "model.out_conv.bias"]


def _r2dm_representable(config) -> None:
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


def r2dm_cfg(config) -> dict:
    """R2DM's nested ``cfg`` dict (data / model / diffusion / training) for our `Config`."""
    m, img, t = config.model, config.image, config.train
    return {
        "data": {
            "dataset": "kitti_360",
            "depth_format": "log_depth",
            "projection": f"spherical-{img.width}",
            "train_depth": True,
            "train_reflectance": m.data_channels == 2,
            "resolution": [img.height, img.width],
            "min_depth": float(img.min_depth),
            "max_depth": float(img.max_depth),
        },
        "model": {
            "architecture": "efficient_unet",
            "base_channels": m.base_channels,
            "temb_channels": m.temb_channels,
            "channel_multiplier": list(m.channel_multipliers),
            "num_residual_blocks": list(m.blocks_per_level),
            "gn_num_groups": m.num_groups,
            "gn_eps": float(m.gn_eps),
            "attn_num_heads": m.num_heads,
            "coords_encoding": "fourier_features" if m.coord_encoding == "fourier" else None,
            "dropout": 0.0,
        },
        "diffusion": {
            "num_training_steps": None,
            "num_sampling_steps": config.sample_steps,
            "prediction_type": config.diffusion.prediction,
            "loss_type": "l2",
            "noise_schedule": "cosine",
            "timestep_type": "continuous",
        },
        "training": _training_cfg(t),
    }


def _training_cfg(t) -> dict:
    return {
        "batch_size_train": t.batch_size,
        "num_steps": t.total_steps,
        "lr": float(t.learning_rate),
        "lr_warmup_steps": t.warmup_steps,
        "adam_beta1": float(t.adam_b1),
        "adam_beta2": float(t.adam_b2),
        "adam_weight_decay": float(t.weight_decay),
        "adam_epsilon": float(t.adam_eps),
        "ema_decay": float(t.ema_decay),
        "ema_update_every": t.ema_every,
        "mixed_precision": "no",
        "seed": 0,
    }


def fastlidar_cfg(config) -> dict:
    """The Fast-LiDAR fork's flat ``cfg`` (its ``TrainingConfig`` fields) for our `Config`."""
    nested = r2dm_cfg(config)
    flat = {}
    for name, (section, key) in _FORK_CFG.items():
        if key in nested[section]:
            flat[name] = nested[section][key]
    flat["resolution"] = tuple(flat["resolution"])
    flat["model_name"] = "efficient_unet"
    flat["model_channel_multiplier"] = tuple(flat["model_channel_multiplier"])
    nb = config.model.blocks_per_level
    flat["model_num_residual_blocks"] = nb[0] if len(set(nb)) == 1 else tuple(nb)
    flat["model_coords_embedding"] = nested["model"]["coords_encoding"]
    flat["image_format"] = "log_depth"
    flat["diffusion_task"] = "generate" if config.masks.unconditional else "inpaint"
    fam = config.masks.families
    flat["diffusion_mask"] = next((k for k, v in _FORK_MASKS.items() if v == fam), "mixed")
    return flat


class _Tensor:
    """A tensor to pickle: contiguous numpy data and its storage key."""

    def __init__(self, array: np.ndarray, key: str):
        self.array = np.asarray(array, order="C")  # (np.ascontiguousarray would make 0-d 1-d)
        self.key = key


_STORAGE_NAMES = {np.dtype(np.float32): "FloatStorage", np.dtype(np.float64): "DoubleStorage",
                  np.dtype(np.int64): "LongStorage", np.dtype(np.float16): "HalfStorage"}


class _PickleWriter:
    """Protocol-2 pickle of plain containers and `_Tensor`s, as ``torch.save`` lays them out
    (tensors via ``torch._utils._rebuild_tensor_v2`` over persistent storages), written opcode
    by opcode so that neither torch nor any stand-in module is needed."""

    def __init__(self):
        self.out = io.BytesIO()

    def dumps(self, obj) -> bytes:
        self.out.write(pickle.PROTO + b"\x02")
        self._obj(obj)
        self.out.write(pickle.STOP)
        return self.out.getvalue()

    def _global(self, module: str, name: str):
        self.out.write(pickle.GLOBAL + module.encode() + b"\n" + name.encode() + b"\n")

    def _int(self, v: int):
        w = self.out.write
        if 0 <= v < 256:
            w(pickle.BININT1 + bytes([v]))
        elif 0 <= v < 65536:
            w(pickle.BININT2 + v.to_bytes(2, "little"))
        elif -(2**31) <= v < 2**31:
            w(pickle.BININT + v.to_bytes(4, "little", signed=True))
        else:
            n = (v.bit_length() + 8) // 8
            w(pickle.LONG1 + bytes([n]) + v.to_bytes(n, "little", signed=True))

    def _obj(self, v):
        w = self.out.write
        if v is None:
            w(pickle.NONE)
        elif v is True or v is False or isinstance(v, np.bool_):
            w(pickle.NEWTRUE if v else pickle.NEWFALSE)
        elif isinstance(v, (int, np.integer)):
            self._int(int(v))
        elif isinstance(v, (float, np.floating)):
            w(pickle.BINFLOAT + struct.pack(">d", float(v)))
        elif isinstance(v, str):
            b = v.encode("utf-8")
            w(pickle.BINUNICODE + struct.pack("<I", len(b)) + b)
        elif isinstance(v, _Tensor):
            self._tensor(v)
        elif isinstance(v, tuple):
            if not v:
                w(pickle.EMPTY_TUPLE)
                return
            w(pickle.MARK)
            for x in v:
                self._obj(x)
            w(pickle.TUPLE)
        elif isinstance(v, list):
            w(pickle.EMPTY_LIST)
            if v:
                w(pickle.MARK)
                for x in v:
                    self._obj(x)
                w(pickle.APPENDS)
        elif isinstance(v, Mapping):
            w(pickle.EMPTY_DICT)
            if v:
                w(pickle.MARK)
                for k, x in v.items():
                    self._obj(k)
                    self._obj(x)
                w(pickle.SETITEMS)
        else:
            raise TypeError(f"write_r2dm_checkpoint: cannot store a {type(v).__name__} in the cfg")

    def _tensor(self, t: _Tensor):
        w = self.out.write
        a = t.array
        if a.dtype not in _STORAGE_NAMES:
            raise TypeError(f"write_r2dm_checkpoint: unsupported tensor dtype {a.dtype}")
        self._global("torch._utils", "_rebuild_tensor_v2")
        w(pickle.MARK)
        w(pickle.MARK)  # persistent id: ("storage", type, key, location, numel)
        self._obj("storage")
        self._global("torch", _STORAGE_NAMES[a.dtype])
        self._obj(t.key)
        self._obj("cpu")
        self._int(a.size)
        w(pickle.TUPLE + pickle.BINPERSID)
        self._int(0)  # storage offset
        self._obj(tuple(int(s) for s in a.shape))
        strides, acc = [], 1
        for s in reversed(a.shape):
            strides.append(acc)
            acc *= int(s)
        self._obj(tuple(reversed(strides)))
        w(pickle.NEWFALSE)  # requires_grad
        self._global("collections", "OrderedDict")  # backward hooks
        w(pickle.EMPTY_TUPLE + pickle.REDUCE)
        w(pickle.TUPLE + pickle.REDUCE)


def _write_torch_zip(path: str, payload, tensors: list[_Tensor]):
    """``torch.save``'s zip layout: <name>/data.pkl, version records, data/<key> storages
    (uncompressed, 64-byte aligned), <name>/.data/serialization_id."""
    import hashlib

    pkl = _PickleWriter().dumps(payload)
    name = os.path.splitext(os.path.basename(path))[0] or "archive"
    records = [("data.pkl", pkl), (".format_version", b"1"), (".storage_alignment", b"64"), ("byteorder", b"little")]
    records += [(f"data/{t.key}", t.array.astype(t.array.dtype.newbyteorder("<"), copy=False).tobytes()) for t in tensors]
    digest = hashlib.sha256(pkl).hexdigest()
    records += [("version", b"3\n"), (".data/serialization_id", str(int(digest[:32], 16)).zfill(40)[:40].encode())]
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED, allowZip64=True) as zf:
        for rec, data in records:
            info = zipfile.ZipInfo(f"{name}/{rec}", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_STORED
            if rec.startswith("data/"):
                start = zf.fp.tell() + 30 + len(info.filename.encode()) + 4
                pad = -start % 64
                info.extra = struct.pack("<HH", 0x4246, pad) + b"Z" * pad  # "FB" padding field, as torch
            zf.writestr(info, data)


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
    tensors: list[_Tensor] = []

    def state_dict(p):
        trainable = weights_to_torch(p.weights, config)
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
            t = _Tensor(a, str(len(tensors)))
            tensors.append(t)
            sd[style.name(canonical)] = t
        missing = set(trainable) - set(_torch_key_order(config))
        if missing:  # pragma: no cover
            raise AssertionError(sorted(missing))
        return sd

    payload = {
        "cfg": dict(cfg),
        "weights": state_dict(params),
        "ema_weights": state_dict(params if ema_params is None else ema_params),
        "global_step": int(global_step),
    }
    _write_torch_zip(os.fspath(path), payload, tensors)


# --------------------------------------------------------------------------- command line


def main(argv: Optional[list[str]] = None) -> int:
    """``python -m lidarup_jax.r2dm_import CKPT.pth OUTDIR [--ema | --weights] [--conditional]``."""
    parser = argparse.ArgumentParser(
        prog="python -m lidarup_jax.r2dm_import",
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
    from lidarup_jax.checkpoint import save_checkpoint
    from lidarup_jax.params import count_parameters

    try:
        ckpt = read_r2dm_checkpoint(args.checkpoint)
        try:
            fmt = ckpt.format
            params, step = _convert(ckpt, args.use_ema, args.conditional)
        finally:
            ckpt.close()
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    save_checkpoint(args.outdir, params, step=0 if step is None else step)
    m = params.config.model
    blocks = m.num_res_blocks if isinstance(m.num_res_blocks, int) else list(m.num_res_blocks)
    kind = "unconditional" if params.config.masks.unconditional else "conditional"
    print(
        f"converted {args.checkpoint} ({'Fast-LiDAR' if fmt == 'fastlidar' else 'R2DM'}, {kind}, "
        f"{'ema_weights' if args.use_ema else 'weights'}, step {step}): "
        f"{count_parameters(params):,} parameters, base {m.base_channels}, multipliers {m.channel_multipliers}, "
        f"{blocks} blocks/level, {params.config.image.height}x{params.config.image.width} -> {args.outdir}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Import R2DM PyTorch checkpoints (``*.pth``) without PyTorch.

An R2DM checkpoint is a ``torch.save`` zip archive holding one pickled dict: ``cfg`` (nested
dict: data / model / diffusion / training), ``weights`` and ``ema_weights`` (state dicts of the
diffusion wrapper; network keys start with ``model.``), ``optimizer``, ``lr_scheduler`` and
``global_step``. This module reads it with a restricted unpickler that only admits the globals a
state dict needs (tensor rebuilding, the typed storage classes, ``OrderedDict``) and reads tensor
storages lazily from the archive into numpy, so only the chosen weights are ever loaded.

    params = convert_r2dm_checkpoint("r2dm-h-kitti360-300k.pth")          # EMA weights
    python -m lidarup_jax.r2dm_import CKPT.pth OUTDIR [--ema | --weights]

The architecture is read from ``cfg`` and cross-checked against the state-dict shapes; the result
is a `ModelParams` whose ``config`` is ``load_config("c")`` with the image / model (and training
hyper-parameter) fields replaced, and whose ``coords`` is the checkpoint's ``model.coords`` table
(R2DM's network input angles; not necessarily the sensor's projection table). Any missing or
unexpected key, wrong shape or unsupported option raises a ValueError naming it.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import io
import os
import pickle
import sys
import zipfile
from typing import Any, Mapping, Optional

import numpy as np

__all__ = [
    "R2DMCheckpoint",
    "read_r2dm_checkpoint",
    "config_from_r2dm",
    "r2dm_key_map",
    "weights_from_state_dict",
    "convert_r2dm_checkpoint",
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
        return np.ascontiguousarray(view).astype(self.dtype.newbyteorder("="), copy=True)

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


# --------------------------------------------------------------------------- architecture

_FIR_DOWN = np.array([1, 3, 3, 1], np.float32) / np.float32(8)
_FIR_UP = _FIR_DOWN * np.float32(2)
_SCALE = np.float32(1 / np.sqrt(2))
_COORDS_ENCODINGS = {"fourier_features": "fourier", None: "none", "none": "none"}


def _err(path: str, msg: str) -> ValueError:
    return ValueError(f"{path}: {msg}")


def _shape(sd: Mapping[str, LazyTensor], key: str, path: str) -> tuple[int, ...]:
    if key not in sd:
        raise _err(path, f"missing key {key!r}")
    return tuple(sd[key].shape)


def _levels_tuple(value, n: int, name: str, path: str) -> tuple[int, ...]:
    if isinstance(value, int):
        return (value,) * n
    if isinstance(value, (list, tuple)) and all(isinstance(v, int) for v in value):
        return tuple(value)
    raise _err(path, f"cfg.model.{name} must be an int or a list of ints, got {value!r}")


def config_from_r2dm(cfg: Mapping, state_dict: Mapping[str, LazyTensor], path: str = "checkpoint", conditional: bool = False):
    """Our `Config` for an R2DM ``cfg`` dict, cross-checked against the state-dict shapes.

    Base: ``load_config("r2dm")`` (R2DM's models are unconditional: sample them with RePaint) or,
    with ``conditional=True`` (a Fast-LiDAR checkpoint trained with 4x upsampling masks),
    ``load_config("c")``; ``image``, ``model`` and the training hyper-parameters replaced. Raises ValueError naming any unsupported option or inconsistent entry.
    """
    from lidarup_jax.config import ModelConfig, load_config

    mcfg = dict(cfg.get("model") or {})
    dcfg = dict(cfg.get("data") or {})
    if not mcfg:
        raise _err(path, "cfg has no 'model' section")
    arch = mcfg.get("architecture", "efficient_unet")
    if arch != "efficient_unet":
        raise _err(path, f"unsupported architecture cfg.model.architecture={arch!r} (only 'efficient_unet')")
    enc = mcfg.get("coords_encoding", mcfg.get("coords_embedding", "fourier_features"))
    if enc not in _COORDS_ENCODINGS:
        raise _err(path, f"unsupported cfg.model.coords_encoding={enc!r} (supported: 'fourier_features', None)")
    coord_encoding = _COORDS_ENCODINGS[enc]
    if float(mcfg.get("dropout", 0.0) or 0.0) != 0.0:
        raise _err(path, f"unsupported cfg.model.dropout={mcfg['dropout']!r} (only 0)")
    depth_format = dcfg.get("depth_format", "log_depth")
    if depth_format != "log_depth":
        raise _err(path, f"unsupported cfg.data.depth_format={depth_format!r} (only 'log_depth')")
    projection = str(dcfg.get("projection", "spherical"))
    if not projection.startswith("spherical"):
        raise _err(path, f"unsupported cfg.data.projection={projection!r} (only the 'spherical' projection)")
    diff = dict(cfg.get("diffusion") or {})
    for key, want in (("prediction_type", "eps"), ("noise_schedule", "cosine"), ("timestep_type", "continuous")):
        if key in diff and diff[key] != want:
            raise _err(path, f"unsupported cfg.diffusion.{key}={diff[key]!r} (only {want!r})")

    # --- from the state dict
    base = _shape(state_dict, "model.in_conv.weight", path)
    if len(base) != 4:
        raise _err(path, f"key 'model.in_conv.weight' has shape {base}, expected a 4-d conv weight")
    base_channels, in_channels = base[0], base[1]
    out_shape = _shape(state_dict, "model.out_conv.weight", path)
    data_channels = out_shape[0]
    coords_shape = _shape(state_dict, "model.coords", path)
    if len(coords_shape) != 4 or coords_shape[:2] != (1, 2):
        raise _err(path, f"key 'model.coords' has shape {coords_shape}, expected (1, 2, H, W)")
    height, width = coords_shape[2], coords_shape[3]
    levels = 0
    while any(k.startswith(f"model.d_block{levels + 1}.") for k in state_dict):
        levels += 1
    if levels == 0:
        raise _err(path, "missing key 'model.d_block1.residual_blocks.0.conv1.weight' (no down blocks)")
    mults, blocks, attn = [], [], []
    for k in range(1, levels + 1):
        out_ch = _shape(state_dict, f"model.d_block{k}.residual_blocks.0.conv1.weight", path)[0]
        if out_ch % base_channels:
            raise _err(path, f"d_block{k} width {out_ch} is not a multiple of base_channels {base_channels}")
        mults.append(out_ch // base_channels)
        n = 0
        while f"model.d_block{k}.residual_blocks.{n}.conv1.weight" in state_dict:
            n += 1
        blocks.append(n)
        attn.append(f"model.d_block{k}.self_attn_block.norm.weight" in state_dict)
    if len(set(blocks)) != 1:
        raise _err(path, f"unsupported per-level residual block counts {blocks} (only one count for all levels)")

    # --- cross-check against cfg
    def check(name, cfg_value, found):
        if cfg_value is not None and cfg_value != found:
            raise _err(path, f"cfg.{name}={cfg_value!r} disagrees with the weights ({found!r})")

    check("model.base_channels", mcfg.get("base_channels"), base_channels)
    if "channel_multiplier" in mcfg:
        check("model.channel_multiplier", _levels_tuple(mcfg["channel_multiplier"], levels, "channel_multiplier", path), tuple(mults))
    if "num_residual_blocks" in mcfg:
        check("model.num_residual_blocks", _levels_tuple(mcfg["num_residual_blocks"], levels, "num_residual_blocks", path), tuple(blocks))
    temb = mcfg.get("temb_channels")
    temb_found = _shape(state_dict, "model.time_embedding.1.weight", path)[0]
    if temb_found != 4 * base_channels or (temb is not None and temb != temb_found):
        raise _err(path, f"unsupported cfg.model.temb_channels={temb!r} / weights {temb_found} (only 4 * base_channels)")
    if "resolution" in dcfg:
        check("data.resolution", tuple(_levels_tuple(dcfg["resolution"], 2, "resolution", path)), (height, width))
    if "train_depth" in dcfg or "train_reflectance" in dcfg:
        check("data.train_depth + train_reflectance", int(bool(dcfg.get("train_depth"))) + int(bool(dcfg.get("train_reflectance"))), data_channels)

    heads = int(mcfg.get("attn_num_heads", 8))
    groups = int(mcfg.get("gn_num_groups", 8))
    top = base_channels * mults[-1]
    if any(attn) and top % heads:
        raise _err(path, f"cfg.model.attn_num_heads={heads} does not divide the attention width {top}")
    base_cfg = load_config("c" if conditional else "r2dm")
    try:
        model = ModelConfig(
            data_channels=data_channels,
            base_channels=base_channels,
            channel_multipliers=tuple(mults),
            num_res_blocks=blocks[0],
            attention_levels=tuple(attn),
            num_groups=groups,
            gn_eps=float(mcfg.get("gn_eps", 1e-6)),
            num_heads=heads,
            coord_encoding=coord_encoding,
            circular_padding=bool(mcfg.get("ring", True)),
            dropout=0.0,
            compute_dtype="float32",
        )
        image = dataclasses.replace(
            base_cfg.image,
            height=height,
            width=width,
            min_depth=float(dcfg.get("min_depth", base_cfg.image.min_depth)),
            max_depth=float(dcfg.get("max_depth", base_cfg.image.max_depth)),
        )
        train = _train_from_r2dm(base_cfg.train, dict(cfg.get("training") or {}))
        config = dataclasses.replace(base_cfg, name="fast-lidar-checkpoint" if conditional else "r2dm-checkpoint", image=image, model=model, train=train)
    except ValueError as e:
        raise _err(path, f"unsupported architecture: {e}") from None
    expected_in = data_channels + _num_coord_channels(model, height, width)
    if in_channels != expected_in:
        raise _err(path, f"key 'model.in_conv.weight' has {in_channels} input channels, expected {expected_in} "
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
    return dataclasses.replace(train, **kw)


def _num_coord_channels(model, height: int, width: int) -> int:
    from lidarup_jax.unet import num_fourier_features

    return 0 if model.coord_encoding == "none" else 2 * sum(num_fourier_features(height, width))


# --------------------------------------------------------------------------- key mapping


def _r2dm_module(names: tuple[str, ...]) -> str:
    """Our module path (without the leaf) -> R2DM module name."""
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
    if a.ndim == 4:
        return np.ascontiguousarray(a.transpose(2, 3, 1, 0))
    if a.ndim == 2:
        return np.ascontiguousarray(a.T)
    return a


def r2dm_key_map(config) -> dict[str, tuple[tuple[str, ...], tuple[int, ...]]]:
    """R2DM state-dict key -> (our weight path, R2DM tensor shape), for every trainable tensor."""
    from lidarup_jax.model import weight_shapes

    out = {}
    for path, sd in jax_flatten(weight_shapes(config)):
        key = _r2dm_module(path[:-1]) + "." + _r2dm_leaf(path[:-1], path[-1])
        out[key] = (path, _to_torch_shape(tuple(sd.shape)))
    return out


def r2dm_buffer_shapes(config) -> dict[str, tuple[tuple[int, ...], ...]]:
    """R2DM buffer key -> accepted shapes (not trainable; checked, not converted).

    ``_dummy`` (a device-tracking buffer of R2DM's diffusion wrapper) is optional."""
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
            for i in range(m.num_res_blocks):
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


def _check_buffer(key: str, arr: np.ndarray, config, path: str):
    m = config.model
    if key.endswith(".scale"):
        if not np.allclose(arr, _SCALE, rtol=0, atol=1e-7):
            raise _err(path, f"unsupported architecture: key {key!r} = {arr.ravel().tolist()} (only 1/sqrt(2))")
    elif key.endswith("downsample.1.kernel") or key.endswith("upsample.0.kernel"):
        want = _FIR_DOWN if "downsample" in key else _FIR_UP
        if not np.allclose(arr, want, rtol=0, atol=1e-7):
            raise _err(path, f"unsupported architecture: key {key!r} = {arr.tolist()} (only the [1,3,3,1] FIR, {want.tolist()})")
    elif key == "model.coords_encoding.freqs":
        from lidarup_jax.unet import num_fourier_features

        lh, lw = num_fourier_features(config.image.height, config.image.width)
        want = np.zeros((lh + lw, 2), np.float32)
        want[:lh, 0] = 2.0 ** np.arange(lh)
        want[lh:, 1] = 2.0 ** np.arange(lw)
        if not np.array_equal(arr.reshape(lh + lw, 2), want):
            raise _err(path, f"unsupported architecture: key {key!r} is not the standard Fourier frequency table")
    elif key == "model.coords_encoding.phase":
        if np.any(arr != 0):
            raise _err(path, f"unsupported architecture: key {key!r} has a non-zero phase")
    elif key == "model.coords":
        if not np.all(np.isfinite(arr)):
            raise _err(path, f"key {key!r} has non-finite angles")


def weights_from_state_dict(state_dict: Mapping[str, Any], config, path: str = "checkpoint") -> tuple[dict, np.ndarray]:
    """Convert an R2DM state dict (values: `LazyTensor` or numpy arrays) for ``config``.

    Returns:
      (weights, coords): our nested weight dict of float32 numpy arrays and the (H, W, 2)
      float32 ``model.coords`` table.
    Raises:
      ValueError naming the first missing / unexpected key, wrong shape or unsupported buffer.
    """
    kmap = r2dm_key_map(config)
    buffers = r2dm_buffer_shapes(config)
    keys = set(state_dict)
    missing = sorted((set(kmap) | set(buffers)) - keys)
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise _err(path, f"missing key {missing[0]!r}{more}")
    unexpected = sorted(keys - set(kmap) - set(buffers) - {"_dummy"})
    if unexpected:
        more = f" (and {len(unexpected) - 1} more)" if len(unexpected) > 1 else ""
        raise _err(path, f"unexpected key {unexpected[0]!r}{more}")

    def load(key):
        v = state_dict[key]
        a = v.numpy() if isinstance(v, LazyTensor) else np.asarray(v)
        if not np.issubdtype(a.dtype, np.floating) and a.dtype.name != "bfloat16":
            raise _err(path, f"key {key!r} has dtype {a.dtype}, expected floating point")
        return a.astype(np.float32)

    for key, shapes in buffers.items():
        shp = tuple(state_dict[key].shape)
        if shp not in shapes:
            raise _err(path, f"key {key!r} has shape {shp}, expected {shapes[0]}")
        _check_buffer(key, load(key), config, path)
    flat = {}
    for key, (ours, shape) in kmap.items():
        shp = tuple(state_dict[key].shape)
        if shp != shape:
            raise _err(path, f"key {key!r} has shape {shp}, expected {shape}")
        a = load(key)
        if not np.all(np.isfinite(a)):
            raise _err(path, f"key {key!r} has non-finite values")
        flat[ours] = _from_torch(a)
    from lidarup_jax.params import nest_flat_dict

    weights = nest_flat_dict(flat)
    coords = np.ascontiguousarray(load("model.coords")[0].transpose(1, 2, 0))
    return weights, coords


def convert_r2dm_checkpoint(path: str, use_ema: bool = True, conditional: bool = False):
    """Read an R2DM ``.pth`` checkpoint into `ModelParams` (float32).

    Args:
      path: the checkpoint file.
      use_ema: take ``ema_weights`` (default, what R2DM samples with) or ``weights``.
      conditional: the checkpoint is a Fast-LiDAR (conditional, 4x-mask) model rather than an
        unconditional R2DM one; it then gets config "c"'s masks and samples with `upsample`.
    Returns:
      `ModelParams` with the converted weights, ``coords`` = the checkpoint's ``model.coords``
      as (H, W, 2) radians, and the `Config` built by `config_from_r2dm`.
    """
    ckpt = read_r2dm_checkpoint(path)
    try:
        params, _ = _convert(ckpt, use_ema, conditional)
    finally:
        ckpt.close()
    return params


def _convert(ckpt: R2DMCheckpoint, use_ema: bool, conditional: bool = False):
    import jax
    import jax.numpy as jnp

    from lidarup_jax.params import ModelParams

    sd = ckpt.state_dict(use_ema)
    config = config_from_r2dm(ckpt.cfg, sd, ckpt.path, conditional)
    weights, coords = weights_from_state_dict(sd, config, ckpt.path)
    weights = jax.tree_util.tree_map(jnp.asarray, weights)
    return ModelParams(weights=weights, coords=jnp.asarray(coords), config=config), ckpt.global_step


def main(argv: Optional[list[str]] = None) -> int:
    """``python -m lidarup_jax.r2dm_import CKPT.pth OUTDIR [--ema | --weights]``."""
    parser = argparse.ArgumentParser(
        prog="python -m lidarup_jax.r2dm_import",
        description="Convert an R2DM PyTorch checkpoint (.pth) to a lidarup-jax checkpoint (no PyTorch needed).",
    )
    parser.add_argument("checkpoint", help="R2DM checkpoint file (.pth)")
    parser.add_argument("outdir", help="output checkpoint directory")
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--ema", dest="use_ema", action="store_true", default=True, help="use ema_weights (default)")
    group.add_argument("--weights", dest="use_ema", action="store_false", help="use the raw training weights")
    parser.add_argument("--conditional", action="store_true",
                        help="a Fast-LiDAR (conditional) checkpoint; default: an unconditional R2DM model for RePaint")
    args = parser.parse_args(argv)
    from lidarup_jax.checkpoint import save_checkpoint
    from lidarup_jax.params import count_parameters

    try:
        ckpt = read_r2dm_checkpoint(args.checkpoint)
        try:
            params, step = _convert(ckpt, args.use_ema, args.conditional)
        finally:
            ckpt.close()
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    save_checkpoint(args.outdir, params, step=0 if step is None else step)
    m = params.config.model
    print(
        f"converted {args.checkpoint} ({'ema_weights' if args.use_ema else 'weights'}, step {step}): "
        f"{count_parameters(params):,} parameters, base {m.base_channels}, multipliers {m.channel_multipliers}, "
        f"{m.num_res_blocks} blocks/level, {params.config.image.height}x{params.config.image.width} -> {args.outdir}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())

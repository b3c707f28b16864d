"""Reading ``torch.save`` zip archives without PyTorch: a restricted unpickler and lazy tensors.

A checkpoint is a zip archive holding one pickled object (``<name>/data.pkl``) whose tensors
point at storages stored as ``<name>/data/<key>``. `read_r2dm_checkpoint` unpickles it with a
`pickle.Unpickler` that only admits the globals a state dict needs (tensor rebuilding, the typed
storage classes, ``OrderedDict``; anything else is refused by name) and turns every tensor into
a `LazyTensor`: its shape and dtype are known at once, its storage is read into numpy only on
`LazyTensor.numpy`, so only the chosen weights are ever loaded.
"""

from __future__ import annotations

import collections
import dataclasses
import io
import os
import pickle
import zipfile
from typing import Any, Mapping, Optional

import ml_dtypes
import numpy as np

from lidarup_jax.r2dm.styles import checkpoint_format

__all__ = ["LazyTensor", "R2DMCheckpoint", "read_r2dm_checkpoint"]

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


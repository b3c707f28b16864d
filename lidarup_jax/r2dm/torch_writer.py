"""Writing ``torch.save``'s zip format without PyTorch (the inverse of `lidarup_jax.r2dm.archive`).

`write_torch_zip` lays out a protocol-2 pickle of plain containers (dict, list, tuple, str,
numbers, None) and `TorchTensor` leaves the way ``torch.save`` does: tensors rebuilt by
``torch._utils._rebuild_tensor_v2`` over persistent typed storages, each storage an
uncompressed, 64-byte aligned ``data/<key>`` record. Knows nothing about networks.
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import struct
import zipfile
from typing import Mapping

import numpy as np

__all__ = ["TorchTensor", "write_torch_zip"]


class TorchTensor:
    """A tensor to pickle: contiguous numpy data (float32 / float64 / float16 / int64) and its
    storage key (``data/<key>`` in the archive)."""

    def __init__(self, array: np.ndarray, key: str):
        self.array = np.asarray(array, order="C")  # (np.ascontiguousarray would make 0-d 1-d)
        self.key = key


_STORAGE_NAMES = {np.dtype(np.float32): "FloatStorage", np.dtype(np.float64): "DoubleStorage",
                  np.dtype(np.int64): "LongStorage", np.dtype(np.float16): "HalfStorage"}


class _PickleWriter:
    """Protocol-2 pickle of plain containers and `TorchTensor`s, as ``torch.save`` lays them out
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

    def _marked(self, values, close: bytes):
        """MARK, every value, then the opcode ``close`` that builds them into the container."""
        self.out.write(pickle.MARK)
        for x in values:
            self._obj(x)
        self.out.write(close)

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
        elif isinstance(v, TorchTensor):
            self._tensor(v)
        elif isinstance(v, tuple):
            if v:
                self._marked(v, pickle.TUPLE)
            else:
                w(pickle.EMPTY_TUPLE)
        elif isinstance(v, list):
            w(pickle.EMPTY_LIST)
            if v:
                self._marked(v, pickle.APPENDS)
        elif isinstance(v, Mapping):
            w(pickle.EMPTY_DICT)
            if v:
                self._marked([y for item in v.items() for y in item], pickle.SETITEMS)
        else:
            raise TypeError(f"write_r2dm_checkpoint: cannot store a {type(v).__name__} in the cfg")

    def _tensor(self, t: TorchTensor):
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


def write_torch_zip(path: str, payload, tensors: list[TorchTensor]) -> None:
    """Write ``payload`` in ``torch.save``'s zip layout: <name>/data.pkl, version records,
    data/<key> storages (uncompressed, 64-byte aligned), <name>/.data/serialization_id.

    Args:
      path: the file to write (``<name>`` is its base name without extension).
      payload: plain containers with `TorchTensor` leaves.
      tensors: every `TorchTensor` of ``payload`` (their ``key`` s distinct).
    Raises:
      TypeError: a value the pickle cannot hold, or a tensor dtype without a torch storage.
    """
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


"""Metrics logs for training and evaluation: TensorBoard event files and a JSON-lines file.

    writer = MetricsWriter("runs/c/logs")              # only process 0 writes; others get no-ops
    writer.scalars(step, {"loss": loss, "lr": lr})      # numbers, numpy or jax scalars
    writer.image(step, "samples", rgb_uint8)            # (H, W), (H, W, 1|3|4) uint8 (or float in [0, 1])
    writer.figure(step, "samples", fig)                 # a matplotlib Figure, rendered with Agg
    writer.close()

Files in ``logdir``:

* ``events.out.tfevents.*`` — TensorBoard (``tensorboard --logdir runs``), written with
  tensorboardX: a maintained, pure-Python writer (numpy + protobuf) that needs neither TensorFlow
  (``flax.metrics.tensorboard`` and ``clu`` import TensorFlow, 1.3 GB) nor PyTorch
  (``torch.utils.tensorboard``).
* ``metrics.jsonl`` — one JSON object per line, flushed on every call so a crash loses nothing:
  ``{"step": 100, "time": 1712345678.9, "loss": 0.0123, ...}`` for scalars (non-finite values
  are written as ``null``: strict JSON has no NaN) and
  ``{"step": 100, "time": ..., "image": "samples", "file": "images/samples/00000100.png"}``
  for images, which are also saved as PNG under ``images/`` (readable without TensorBoard).

Multi-host: only ``jax.process_index() == 0`` writes; on other processes, and with
``enabled=False``, every method is a no-op and nothing is created (`NullWriter`).
"""

from __future__ import annotations

import json
import math
import os
import re
import time
from pathlib import Path
from typing import Mapping, Optional, Union

import jax
import numpy as np

from lidarup_jax.evaluation.viz import figure_to_array
from lidarup_jax.io.fileio import atomic_write

__all__ = ["NullWriter", "MetricsWriter", "JSONL_NAME"]

JSONL_NAME = "metrics.jsonl"
_TAG = re.compile(r"[^A-Za-z0-9_.\-/]")


class NullWriter:
    """A writer that writes nothing (disabled logging, or a process other than 0)."""

    active = False
    logdir: Optional[Path] = None

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        """Log scalar values at ``step``."""

    def image(self, step: int, name: str, image) -> None:
        """Log an (H, W[, C]) image at ``step``."""

    def figure(self, step: int, name: str, fig) -> None:
        """Log a matplotlib figure at ``step``."""

    def flush(self) -> None:
        """Push buffered events to disk."""

    def close(self) -> None:
        """Flush and release the files (idempotent)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _step(step) -> int:
    try:
        value = int(np.asarray(step))
    except (TypeError, ValueError):
        raise ValueError(f"metrics: step must be an integer, got {step!r}") from None
    if value < 0 or value != np.asarray(step):
        raise ValueError(f"metrics: step must be a non-negative integer, got {step!r}")
    return value


def _scalar(name: str, value) -> float:
    arr = np.asarray(value)
    if arr.size != 1 or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ValueError(f"metrics: value {name!r} must be a single number, got shape {arr.shape} dtype {arr.dtype}")
    return float(arr.reshape(()))


def _image(name: str, image) -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if not (arr.ndim == 2 or (arr.ndim == 3 and arr.shape[-1] in (3, 4))) or arr.size == 0:
        raise ValueError(f"metrics: image {name!r} must be (H, W), (H, W, 1), (H, W, 3) or (H, W, 4), got {arr.shape}")
    if arr.dtype == np.uint8:
        return arr
    if np.issubdtype(arr.dtype, np.floating):
        if not np.all(np.isfinite(arr)) or arr.min() < 0.0 or arr.max() > 1.0:
            raise ValueError(f"metrics: float image {name!r} must be finite and in [0, 1]")
        return (arr * 255.0 + 0.5).astype(np.uint8)
    raise ValueError(f"metrics: image {name!r} must be uint8 (or float in [0, 1]), got dtype {arr.dtype}")


class MetricsWriter(NullWriter):
    """TensorBoard + JSONL metrics writer (see the module docstring).

    Args:
      logdir: folder for the event file, ``metrics.jsonl`` and ``images/`` (created on process 0).
      enabled: False makes every call a no-op.
      tensorboard: write TensorBoard events (needs tensorboardX).
      save_images: also save logged images as PNG files under ``images/``.
      flush_secs: how often TensorBoard events are flushed.
      process_index: override ``jax.process_index()`` (default: asked from JAX).
    """

    def __init__(self, logdir: Union[str, os.PathLike], enabled: bool = True, *, tensorboard: bool = True,
                 save_images: bool = True, flush_secs: int = 30, process_index: Optional[int] = None):
        if process_index is None and enabled:
            process_index = jax.process_index()
        self.active = bool(enabled) and process_index == 0
        self.logdir = Path(logdir)
        self._tb = None
        self._jsonl = None
        self._save_images = save_images
        if not self.active:
            return
        self.logdir.mkdir(parents=True, exist_ok=True)
        if tensorboard:
            try:
                from tensorboardX import SummaryWriter
            except ImportError as exc:
                raise ImportError("MetricsWriter(tensorboard=True) needs tensorboardX (pip install tensorboardX)") from exc
            self._tb = SummaryWriter(logdir=str(self.logdir), flush_secs=flush_secs)
        self._jsonl = open(self.logdir / JSONL_NAME, "a", encoding="utf-8")

    # -- writing ------------------------------------------------------------------------------

    def _line(self, record: dict) -> None:
        self._jsonl.write(json.dumps(record, allow_nan=False) + "\n")
        self._jsonl.flush()

    def scalars(self, step: int, values: Mapping[str, float]) -> None:
        """Log ``{name: number}`` at ``step`` (jax / numpy scalars accepted)."""
        if not self.active:
            return
        step = _step(step)
        if not isinstance(values, Mapping):
            raise ValueError(f"metrics: scalars wants a mapping name -> number, got {type(values).__name__}")
        clean = {str(k): _scalar(str(k), v) for k, v in values.items()}
        for reserved in ("step", "time"):
            if reserved in clean:
                raise ValueError(f"metrics: {reserved!r} is a reserved name in the JSONL file; rename the value")
        now = time.time()
        if self._tb is not None:
            for name, value in clean.items():
                self._tb.add_scalar(name, value, global_step=step, walltime=now)
        record = {"step": step, "time": round(now, 3)}
        record.update({k: (v if math.isfinite(v) else None) for k, v in clean.items()})
        self._line(record)

    def image(self, step: int, name: str, image) -> None:
        """Log an image: (H, W) or (H, W, 1|3|4), uint8 or float in [0, 1]."""
        if not self.active:
            return
        step = _step(step)
        arr = _image(name, image)
        now = time.time()
        if self._tb is not None:
            self._tb.add_image(name, arr, global_step=step, walltime=now, dataformats="HW" if arr.ndim == 2 else "HWC")
        record = {"step": step, "time": round(now, 3), "image": name}
        if self._save_images:
            rel = Path("images") / _TAG.sub("_", name).strip("/") / f"{step:08d}.png"
            _write_png(self.logdir / rel, arr)
            record["file"] = rel.as_posix()
        self._line(record)

    def figure(self, step: int, name: str, fig) -> None:
        """Log a matplotlib Figure (rendered with the Agg canvas; the figure is left open)."""
        if not self.active:
            return
        self.image(step, name, figure_to_array(fig))

    def flush(self) -> None:
        if self._tb is not None:
            self._tb.flush()
        if self._jsonl is not None:
            self._jsonl.flush()

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()
            self._tb = None
        if self._jsonl is not None:
            self._jsonl.close()
            self._jsonl = None
        self.active = False


def _write_png(path: Path, arr: np.ndarray) -> None:
    from matplotlib import image as mpimg

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write(path, lambda f: mpimg.imsave(f, arr, format="png", cmap="gray" if arr.ndim == 2 else None, vmin=0, vmax=255))

"""Streaming input pipeline on grain: shuffle, repeat, per-process shard, augment, batch, prefetch.

Why grain (and not tf.data): it needs no TensorFlow; its iterators have a small JSON state
(``get_state`` / ``set_state``) that orbax saves next to the model
(``grain.checkpoint.CheckpointSave(it)`` / ``CheckpointRestore(it)``), so a resumed run sees
exactly the batches it would have seen; and a ``MapDataset`` is random access, so
per-process sharding is an index map (a block of every global batch) with no coordination.

Training pipeline (`make_train_iterator`), in order::

    source -> seed(seed) -> shuffle (a new permutation each epoch) -> repeat (forever)
           -> random_map(augment)      # RNG from (seed, global stream position); only with
                                       # roll / flip / crop (TrainConfig.augment: R2DM and
                                       # the paper configs use none, "tiny" roll + flip)
           -> block shard (process i takes positions [i*B, (i+1)*B) of every global batch)
           -> batch(batch_size, drop_remainder) -> threads + prefetch

Augmentation sits before the shard, so an element's augmentation depends only on the seed
and its position in the global stream, never on the number of processes; and because each
process takes a contiguous block of every global batch of n*B elements, the per-process
batches of step k, concatenated in process order (as `jax.make_array_from_process_local_data`
does), are exactly the single-process global batch of step k, element for element. Everything is a pure function of (seed, index),
which is why restoring a saved state replays the stream exactly.
"""

from __future__ import annotations

import logging
from typing import Any, Mapping, Optional, Sequence, Union

import grain
import jax
import numpy as np

from lidarup_jax.checks import positive_int
from lidarup_jax.model.config import AUGMENTATIONS, ImageSpec

__all__ = [
    "AugmentConfig",
    "augment_names",
    "augment_example",
    "roll_azimuth",
    "flip_azimuth",
    "crop_azimuth",
    "ScanBatchIterator",
    "make_train_iterator",
]

log = logging.getLogger("lidarup_jax.data")

_SPATIAL_KEYS = ("image", "label")  # per-pixel arrays with (H, W, ...) layout


# --------------------------------------------------------------------------- augmentation (pure numpy)


def roll_azimuth(x: np.ndarray, shift: int) -> np.ndarray:
    """Rotate a range image about the vertical axis by whole columns: (H, W, ...) -> same.

    Column j moves to (j + shift) mod W, i.e. the scene turns by -360°·shift/W in azimuth.
    """
    return np.roll(x, int(shift), axis=1)


def flip_azimuth(x: np.ndarray) -> np.ndarray:
    """Mirror the azimuth axis (left-right): column j -> W-1-j. (H, W, ...) -> same."""
    return x[:, ::-1]


def crop_azimuth(x: np.ndarray, start: int, width: int) -> np.ndarray:
    """Columns [start, start+width) of (H, W, ...), wrapping around (azimuth is periodic)."""
    w = x.shape[1]
    if not 0 < width <= w:
        raise ValueError(f"crop_azimuth: crop width {width} must be in [1, {w}]")
    cols = (int(start) + np.arange(width)) % w
    return np.take(x, cols, axis=1)


class AugmentConfig:
    """Static augmentation settings.

    Attributes:
      roll: random rotation by a whole number of columns (uniform over [0, W)).
      flip: left-right mirror of the azimuth axis with probability 1/2.
      crop_width: if set, keep `crop_width` consecutive columns (circularly, starting at a
        uniform column; with `roll` the crop starts at column 0 of the rolled image, which
        is the same distribution).
    """

    def __init__(self, roll: bool = True, flip: bool = True, crop_width: Optional[int] = None):
        self.roll, self.flip, self.crop_width = bool(roll), bool(flip), crop_width

    def __repr__(self):
        return f"AugmentConfig(roll={self.roll}, flip={self.flip}, crop_width={self.crop_width})"


def augment_names(augment: Union[bool, str, Sequence[str], None]) -> tuple[str, ...]:
    """Validated augmentation names, a subset of ("roll", "flip") in that order.

    Accepts a sequence of names (e.g. `TrainConfig.augment`), a comma-separated string
    ("roll,flip"; "none" or "" for none), True (both) or False / None (none).
    """
    if augment is True:
        return AUGMENTATIONS
    if augment is False or augment is None:
        return ()
    if isinstance(augment, str):
        augment = [] if augment.strip().lower() in ("", "none") else [a.strip() for a in augment.split(",")]
    names = tuple(augment)
    bad = [a for a in names if a not in AUGMENTATIONS]
    if bad:
        raise ValueError(f"augment_names: unknown augmentation(s) {bad}; known: {', '.join(AUGMENTATIONS)} (or none)")
    return tuple(a for a in AUGMENTATIONS if a in names)


def augment_example(example: Mapping[str, Any], rng: np.random.Generator, cfg: AugmentConfig) -> dict[str, Any]:
    """Apply roll / flip / crop to every per-pixel array ("image", "label") of an element.

    The same draws are used for all per-pixel arrays, so labels stay aligned. Three numbers
    are always drawn (shift, flip, crop start) whatever is enabled, so enabling one
    augmentation does not change the others' draws.

    Args:
      example: dict with "image" (H, W, 2) and optionally "label" (H, W).
      rng: a numpy Generator (grain's per-index generator).
      cfg: which augmentations to apply.

    Returns:
      A new dict; per-pixel arrays are contiguous with W replaced by crop_width if set.
    """
    w = example["image"].shape[1]
    shift = int(rng.integers(w))
    flip = bool(rng.integers(2))
    start = int(rng.integers(w))
    out = dict(example)
    for key in _SPATIAL_KEYS:
        if key not in out:
            continue
        x = out[key]
        if cfg.roll:
            x = roll_azimuth(x, shift)
        if cfg.flip and flip:
            x = flip_azimuth(x)
        if cfg.crop_width is not None:
            x = crop_azimuth(x, 0 if cfg.roll else start, cfg.crop_width)
        out[key] = np.ascontiguousarray(x)
    return out


# --------------------------------------------------------------------------- iterators


def _keep(example: Mapping[str, Any], keys: Optional[Sequence[str]]) -> dict[str, Any]:
    if keys is None:
        return dict(example)
    missing = [k for k in keys if k not in example]
    if missing:
        raise KeyError(f"make_train_iterator: element has no key(s) {missing}; it has {sorted(example)}")
    return {k: example[k] for k in keys}


def _check_shard(shard_index: Optional[int], shard_count: Optional[int]) -> tuple[int, int]:
    if shard_index is None or shard_count is None:
        shard_index = jax.process_index() if shard_index is None else shard_index
        shard_count = jax.process_count() if shard_count is None else shard_count
    shard_index, shard_count = int(shard_index), int(shard_count)
    if shard_count < 1 or not 0 <= shard_index < shard_count:
        raise ValueError(f"make_train_iterator: need 0 <= shard_index < shard_count, got {shard_index} / {shard_count}")
    return shard_index, shard_count


def _spec_crop(image_spec: Optional[ImageSpec], crop_width: Optional[int]) -> Optional[int]:
    if crop_width is None:
        return None
    crop_width = int(crop_width)
    width = image_spec.width if image_spec is not None else None
    if crop_width < 1 or (width is not None and crop_width > width):
        raise ValueError(f"make_train_iterator: crop_width must be in [1, {width or 'W'}], got {crop_width}")
    return crop_width


class _BlockShard(grain.MapDataset):
    """Process `shard_index`'s view of a stream cut into global batches of `block * shard_count`:
    local element k is global element (k // block) * block * shard_count + shard_index * block + k % block.
    Lazy: only this process's elements are ever read."""

    def __init__(self, parent, shard_index: int, shard_count: int, block: int):
        super().__init__(parent)
        self._index, self._count, self._block = int(shard_index), int(shard_count), int(block)

    def __len__(self) -> int:
        return len(self._parent) // self._count

    def __getitem__(self, k):
        if isinstance(k, slice):
            return self.slice(k)
        k = int(k)
        g = (k // self._block) * self._block * self._count + self._index * self._block + (k % self._block)
        return self._parent[g]

    def __str__(self) -> str:
        return f"BlockShard(shard {self._index} of {self._count}, block {self._block})"


class ScanBatchIterator(grain.DatasetIterator):
    """A grain iterator of numpy batches that also reports and logs skipped bad scans.

    It is a ``grain.DatasetIterator``: ``get_state()`` / ``set_state()`` and
    ``grain.checkpoint.CheckpointSave(it)`` / ``CheckpointRestore(it)`` work on it directly
    (the state is the wrapped grain iterator's state).

    Attributes:
      source: the underlying random-access source (or None).
    """

    def __init__(self, parent, source=None, *, log_every_new_skip: bool = True):
        super().__init__(parent)
        self.source = source
        self._reported_bad = 0
        self._log = log_every_new_skip

    def __next__(self):
        batch = next(self._parent)
        if self._log:
            stats = self.skip_stats()
            if stats is not None and stats.total_bad > self._reported_bad:
                self._reported_bad = stats.total_bad
                log.warning("input pipeline: %s", stats.summary())
        return batch

    def skip_stats(self):
        """`SkipStats` of the source (None if the source has no skip counter)."""
        fn = getattr(self.source, "skip_stats", None)
        return fn() if fn is not None else None

    def get_state(self) -> dict[str, Any]:
        return self._parent.get_state()

    def set_state(self, state: dict[str, Any]) -> None:
        self._parent.set_state(state)

    def __str__(self) -> str:
        return f"ScanBatchIterator({self.source!r})"


def make_train_iterator(
    source,
    *,
    batch_size: int,
    seed: int,
    image_spec: Optional[ImageSpec] = None,
    crop_width: Optional[int] = None,
    shard_index: Optional[int] = None,
    shard_count: Optional[int] = None,
    num_threads: int = 2,
    prefetch: int = 4,
    augment: Union[bool, str, Sequence[str]] = True,
    keys: Optional[Sequence[str]] = ("image",),
    shuffle: bool = True,
) -> ScanBatchIterator:
    """Infinite iterator of training batches {"image": (B, H, Wc, 2) float32}.

    Args:
      source: random-access source (``len``, ``[i]`` -> dict with "image" (H, W, 2)).
      batch_size: per-process batch size B (global batch = B * shard_count).
      seed: seed of the shuffle and of the augmentation (0 <= seed < 2**32).
      image_spec: geometry, used only to validate crop_width.
      crop_width: random azimuth crop to this many columns (None: full width). Applied
        even without roll/flip (then at a random start).
      shard_index, shard_count: this process's shard (default jax.process_index() /
        jax.process_count()); a process reads elements shard_index, shard_index +
        shard_count, ... of the global shuffled stream.
      num_threads, prefetch: grain read threads and prefetch buffer (elements).
      augment: which random augmentations to apply: names from ("roll", "flip"), e.g.
        ``config.train.augment`` (``()`` for the paper configs: the images pass unchanged
        apart from the crop); True means both, False none (see `augment_names`).
      keys: element keys kept in the batch (default only "image"; None keeps all;
        "label" is augmented with the image).
      shuffle: shuffle each epoch (on by default).

    Returns:
      `ScanBatchIterator`; batches are dicts of numpy arrays with a leading B axis.
    """
    batch_size = positive_int(batch_size, "batch_size", where="make_train_iterator")
    if not 0 <= int(seed) < 2**32:
        raise ValueError(f"make_train_iterator: seed must be in [0, 2**32), got {seed}")
    if len(source) < 1:
        raise ValueError("make_train_iterator: the source is empty")
    shard_index, shard_count = _check_shard(shard_index, shard_count)
    crop_width = _spec_crop(image_spec, crop_width)
    names = augment_names(augment)
    cfg = AugmentConfig(roll="roll" in names, flip="flip" in names, crop_width=crop_width)

    ds = grain.MapDataset.source(source).seed(int(seed))
    if shuffle:
        ds = ds.shuffle()
    ds = ds.repeat()
    ds = ds.map(lambda ex: _keep(ex, keys))
    if cfg.roll or cfg.flip or cfg.crop_width is not None:
        ds = ds.random_map(lambda ex, rng: augment_example(ex, rng, cfg))
    if shard_count > 1:
        ds = _BlockShard(ds, shard_index, shard_count, batch_size)
    ds = ds.batch(batch_size, drop_remainder=True)
    it = ds.to_iter_dataset(grain.ReadOptions(num_threads=int(num_threads), prefetch_buffer_size=int(prefetch)))
    return ScanBatchIterator(iter(it), source)

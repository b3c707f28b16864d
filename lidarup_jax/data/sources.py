"""Random-access sources of range images: generated scans, scan files, caches and mixtures.

Every source here is a random-access sequence (``len(src)``, ``src[i]``) that a
``grain.MapDataset.source`` can wrap. An element is a dict of numpy arrays::

    {"image": (H, W, 2) float32 in [-1, 1]   # normalised (depth, reflectance), invalid = -1
     "index": () int64                      # position of the element in the source
     ... source-specific extras ("path", "label", "sequence", "frame")}

Bad data (a truncated ``.bin``, non-finite coordinates, an empty scan, a file whose
columns are not x, y, z, reflectance) raises `BadScanError` (a ``ValueError``) naming the
file. With ``on_error="skip"`` a bad item is replaced by the next good index (the policy of
`lidarup_jax.data.scan_source.ScanSource`), logged once, and counted; ``source.skip_stats()``
returns the counts. Checks that are cheap (file sizes) run once, when a directory is
listed, so that a broken download fails in seconds rather than hours into training.

Where things live: reading and checking one scan in `lidarup_jax.data.scans`, the base class
and its skip policy in `lidarup_jax.data.scan_source`, the prepared TFDS datasets
(`TfdsSource`) beside their builders in `lidarup_jax.data.datasets`. The names from `scans`
and `scan_source` stay importable from here.
"""

from __future__ import annotations

import operator
import os
import threading
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from lidarup_jax.checks import positive_int
from lidarup_jax.data.scan_source import LockPickling, ScanSource, SkipStats
from lidarup_jax.data.scans import (
    BadScanError,
    check_bin_file_size,
    check_bin_sizes,
    list_scan_files,
    listing_error,
    read_scan,
    validate_image,
    validate_points,
)
from lidarup_jax.data.synthetic import synthetic_scan
from lidarup_jax.geometry import projection
from lidarup_jax.geometry.sensors import get_sensor
from lidarup_jax.model.config import ImageSpec

__all__ = [
    "BadScanError",
    "SkipStats",
    "ScanSource",
    "SyntheticSource",
    "BinDirectorySource",
    "CachedSource",
    "MixedSource",
    "validate_points",
    "validate_image",
    "check_bin_file_size",
    "list_scan_files",
    "read_scan",
]


def _project(points: np.ndarray, spec) -> np.ndarray:
    return np.asarray(projection.scan_to_image(points, spec), dtype=np.float32)


def _resolve_spec(image_spec, sensor: Optional[str]):
    """(object passed to the projection: ImageSpec or Sensor, its ImageSpec)."""
    if image_spec is None:
        image_spec = ImageSpec() if sensor is None else get_sensor(sensor)
    return image_spec, projection.as_image_spec(image_spec)


class SyntheticSource(ScanSource):
    """Deterministic synthetic scans: item i is ``synthetic_scan(seed * 1_000_003 + i, sensor)``.

    Args:
      num_scans: number of items.
      seed: non-negative base seed; two sources with different seeds share no scans
        as long as num_scans < 1_000_003.
      image_spec: projection geometry, an ImageSpec or a `sensors.Sensor` (default: the
        sensor's preset, including its projection centre and beam offsets).
      sensor: sensor name passed to the generator (default "hdl64e").

    Elements: {"image": (H, W, 2) float32, "index": int64}.
    """

    SEED_STRIDE = 1_000_003

    def __init__(
        self,
        num_scans: int,
        seed: int = 0,
        image_spec: Optional[ImageSpec] = None,
        sensor: str = "hdl64e",
        *,
        on_error: str = "raise",
    ):
        super().__init__(on_error=on_error)
        self.num_scans = positive_int(num_scans, "num_scans", where="SyntheticSource")
        self.seed = positive_int(seed, "seed", where="SyntheticSource", minimum=0)
        self.sensor = sensor
        self.spec, self.image_spec = _resolve_spec(image_spec, sensor)

    def __len__(self) -> int:
        return self.num_scans

    def scan_seed(self, index: int) -> int:
        return self.seed * self.SEED_STRIDE + int(index)

    def describe(self, index: int) -> str:
        return f"synthetic scan (seed {self.scan_seed(index)}, sensor {self.sensor})"

    def load(self, index: int) -> dict[str, Any]:
        name = self.describe(index)
        points = validate_points(synthetic_scan(self.scan_seed(index), self.sensor), name)
        image = validate_image(_project(points, self.spec), name, self.image_spec)
        return {"image": image, "index": np.int64(index)}

    def __repr__(self) -> str:
        return f"SyntheticSource(num_scans={self.num_scans}, seed={self.seed}, sensor={self.sensor!r})"


class BinDirectorySource(ScanSource):
    """Scan files found recursively under a directory (default: KITTI ``.bin``).

    Files are sorted by their path relative to `root`. File sizes are checked when the
    directory is listed: with ``on_error="raise"`` a bad size raises at construction
    (listing every bad file), with ``on_error="skip"`` those files are dropped up front
    and counted in ``skip_stats().skipped_at_listing``. The content (NaN/inf, empty,
    reflectance range) is checked when an item is loaded.

    Args:
      root: directory to search.
      image_spec: projection geometry, an ImageSpec or a `sensors.Sensor` (default
        `ImageSpec()`, R2DM's 64x1024 HDL-64E table).
      pattern: file-name glob (default "*.bin": KITTI float32 x, y, z, reflectance);
        other formats (e.g. "*.pcd.bin" for nuScenes with ``image_spec=get_sensor("hdl32e")``,
        "*.npy", "*.ply") are read with `formats.read_points`.
      on_error: "raise" or "skip".

    Elements: {"image": (H, W, 2) float32, "index": int64, "path": str}.
    """

    def __init__(
        self,
        root: os.PathLike | str,
        image_spec: Optional[ImageSpec] = None,
        *,
        pattern: str = "*.bin",
        on_error: str = "raise",
        max_bad_fraction: float = 0.5,
    ):
        super().__init__(on_error=on_error, max_bad_fraction=max_bad_fraction)
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"BinDirectorySource: {self.root} is not a directory")
        self.spec, self.image_spec = _resolve_spec(image_spec, None)
        files = list_scan_files(self.root, pattern)
        if not files:
            raise FileNotFoundError(f"BinDirectorySource: no files matching {pattern!r} under {self.root}")
        self.files = self._check_listing(files, f"under {self.root}")

    def _check_listing(self, files: Sequence[Path], where: str) -> tuple[Path, ...]:
        """The files whose KITTI ``.bin`` size is sound; bad ones raise (listing them all) or,
        with ``on_error="skip"``, are left out and counted. No good file at all always raises."""
        good, bad = check_bin_sizes(files)
        if bad and self.on_error == "raise":
            raise listing_error(bad, f"{where} (use on_error='skip' to leave them out)")
        for err in bad:
            self._record_listing_skip(err)
        if not good:
            raise BadScanError(self.root, "empty", f"every one of the {len(files)} files {where} is bad")
        return tuple(good)

    def __len__(self) -> int:
        return len(self.files)

    @classmethod
    def from_files(
        cls, files: Sequence[os.PathLike | str], image_spec: Optional[ImageSpec] = None, *, on_error: str = "raise"
    ) -> "BinDirectorySource":
        """A source over an explicit list of scan files (kept in the given order).

        Missing files raise FileNotFoundError; KITTI ``.bin`` sizes are checked as for a
        directory (a bad one raises `BadScanError`, or is left out with ``on_error="skip"``).
        """
        paths = [Path(f) for f in files]
        if not paths:
            raise FileNotFoundError("BinDirectorySource.from_files: no files given")
        for p in paths:
            if not p.is_file():
                raise FileNotFoundError(f"BinDirectorySource.from_files: {p} is not a file")
        src = cls.__new__(cls)
        ScanSource.__init__(src, on_error=on_error)
        src.root = Path(os.path.commonpath([str(p.resolve().parent) for p in paths]))
        src.spec, src.image_spec = _resolve_spec(image_spec, None)
        src.files = src._check_listing(paths, "given")
        return src

    def subset(self, indices: Sequence[int]) -> "BinDirectorySource":
        """A source over some of these files (e.g. a train / held-out split), same settings.

        The new source counts its own bad scans; ``indices`` index ``self.files``.
        """
        sub = BinDirectorySource.__new__(BinDirectorySource)
        ScanSource.__init__(sub, on_error=self.on_error, max_bad_fraction=self.max_bad_fraction)
        sub.root, sub.spec, sub.image_spec = self.root, self.spec, self.image_spec
        sub.files = tuple(self.files[operator.index(i)] for i in indices)
        if not sub.files:
            raise ValueError("BinDirectorySource.subset: no files selected")
        return sub

    def describe(self, index: int) -> str:
        return str(self.files[index])

    def load(self, index: int) -> dict[str, Any]:
        path = self.files[index]
        name = str(path)
        points = read_scan(path)
        image = validate_image(_project(points, self.spec), name, self.image_spec)
        return {"image": image, "index": np.int64(index), "path": name}

    def __repr__(self) -> str:
        return f"BinDirectorySource({str(self.root)!r}, {len(self)} files, on_error={self.on_error!r})"


class CachedSource(LockPickling):
    """Keep the elements of another source in memory after their first load.

    For small sets whose elements are expensive to make (synthetic scans take ~0.1 s
    each, a raw-scan projection ~60 ms) and cheap to hold (a 64x1024 image is 512 KiB).
    Thread-safe; the cache holds at most `max_items` elements (later ones are recomputed).
    Elements are shared, not copied: do not modify them in place (the pipeline does not).

    Args:
      source: any random-access source.
      max_items: cache capacity (default: all items).
    """

    def __init__(self, source, max_items: Optional[int] = None):
        self.source = source
        self.max_items = len(source) if max_items is None else int(max_items)
        self._cache: dict[int, Any] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self.source)

    def _cached(self, key, fn):
        with self._lock:
            if key in self._cache:
                return self._cache[key]
        value = fn()
        with self._lock:
            if len(self._cache) < self.max_items:
                self._cache[key] = value
        return value

    def __getitem__(self, index):
        i = operator.index(index)
        i = i + len(self) if i < 0 else i
        return self._cached(("item", i), lambda: self.source[i])

    def try_get(self, index):
        getter = getattr(self.source, "try_get", None)
        if getter is None:
            return self[index]
        i = operator.index(index)
        return self._cached(("try", i), lambda: getter(i))

    def skip_stats(self):
        fn = getattr(self.source, "skip_stats", None)
        return fn() if fn is not None else SkipStats()

    def __repr__(self) -> str:
        return f"CachedSource({self.source!r}, {len(self._cache)}/{len(self)} cached)"


class MixedSource:
    """Several random-access sources as one, each repeated a whole number of times.

    Index i runs through the parts in order; inside part k it wraps around that part, so a
    part of n items repeated r times occupies n * r consecutive indices. Used to mix a few
    real scans into a pool of generated ones (shuffling is the pipeline's job).

    Args:
      parts: sequence of (source, repeats) with repeats >= 1.
    """

    def __init__(self, parts: Sequence[tuple[Any, int]]):
        parts = [(src, int(rep)) for src, rep in parts]
        if not parts:
            raise ValueError("MixedSource: no parts")
        for src, rep in parts:
            if rep < 1 or len(src) < 1:
                raise ValueError(f"MixedSource: every part needs >= 1 item and repeats >= 1, got {len(src)} x {rep}")
        self.parts = tuple(parts)
        self._starts = np.cumsum([0] + [len(src) * rep for src, rep in parts])

    def __len__(self) -> int:
        return int(self._starts[-1])

    def _locate(self, index) -> tuple[Any, int]:
        i = operator.index(index)
        i = i + len(self) if i < 0 else i
        if not 0 <= i < len(self):
            raise IndexError(f"MixedSource: index {index} out of range for {len(self)} items")
        k = int(np.searchsorted(self._starts, i, side="right") - 1)
        src = self.parts[k][0]
        return src, (i - int(self._starts[k])) % len(src)

    def __getitem__(self, index):
        src, j = self._locate(index)
        return src[j]

    def try_get(self, index):
        src, j = self._locate(index)
        getter = getattr(src, "try_get", None)
        return getter(j) if getter is not None else src[j]

    def skip_stats(self):
        """The first part's `SkipStats` that reports bad scans (else an empty one)."""
        for src, _ in self.parts:
            fn = getattr(src, "skip_stats", None)
            if fn is not None:
                stats = fn()
                if stats.total_bad:
                    return stats
        return SkipStats()

    def __repr__(self) -> str:
        return "MixedSource(" + ", ".join(f"{src!r} x{rep}" for src, rep in self.parts) + ")"

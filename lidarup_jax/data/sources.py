"""Random-access sources of range images, with a skip-and-count mode for bad scans.

Every source here is a random-access sequence (``len(src)``, ``src[i]``) that a
``grain.MapDataset.source`` can wrap. An element is a dict of numpy arrays::

    {"image": (H, W, 2) float32 in [-1, 1]   # normalised (depth, reflectance), invalid = -1
     "index": () int64                      # position of the element in the source
     ... source-specific extras ("path", "label", "sequence", "frame")}

Bad data (a truncated ``.bin``, non-finite coordinates, an empty scan, a file whose
columns are not x, y, z, reflectance) raises `BadScanError` (a ``ValueError``) naming the
file. With ``on_error="skip"`` a bad item is replaced by the next good index
(``i+1, i+2, ...`` modulo the length, so the substitution is deterministic and a resumed
pipeline sees exactly the same data), logged once, and counted; ``source.skip_stats()``
returns the counts. Checks that are cheap (file sizes) run once, when a directory is
listed, so that a broken download fails in seconds rather than hours into training.
"""

from __future__ import annotations

import abc
import dataclasses
import logging
import operator
import os
import threading
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from lidarup_jax.config import ImageSpec

__all__ = [
    "BadScanError",
    "SkipStats",
    "ScanSource",
    "SyntheticSource",
    "BinDirectorySource",
    "TfdsSource",
    "CachedSource",
    "MixedSource",
    "validate_points",
    "validate_image",
    "check_bin_file_size",
    "list_scan_files",
    "read_scan",
]

log = logging.getLogger("lidarup_jax.data")

_ON_ERROR = ("raise", "skip")
_BYTES_PER_KITTI_POINT = 16  # float32 x, y, z, reflectance
_MAX_EXAMPLES = 20  # bad-item messages kept in SkipStats


class BadScanError(ValueError):
    """A scan that cannot be used; the message names the file (or item) and the problem.

    Attributes:
      reason: short category: "truncated", "empty", "non-finite", "columns", "format",
        "unreadable" or "image".
      name: the file path or item description.
    """

    def __init__(self, name: str, reason: str, detail: str):
        self.name = str(name)
        self.reason = reason
        self.detail = detail
        super().__init__(f"{name}: {detail}")

    def __reduce__(self):  # picklable across worker processes
        return (type(self), (self.name, self.reason, self.detail))


def _classify_format_problem(problem: str) -> str:
    text = problem.lower()
    if "nan" in text or "inf" in text:
        return "non-finite"
    if "empty" in text or "no point" in text:
        return "empty"
    if "truncated" in text or "multiple of" in text:
        return "truncated"
    if "reflectance" in text or "column" in text or "intensity" in text:
        return "columns"
    if "no such file" in text or "directory" in text:
        return "unreadable"
    return "format"


def read_scan(path: os.PathLike | str) -> np.ndarray:
    """Read one scan as float32 (N, 4) and validate it; every problem is a `BadScanError`.

    Plain ``.bin`` files are KITTI records (`formats.read_kitti_bin`, float32 x, y, z,
    reflectance); other files (``.pcd.bin`` nuScenes, ``.pcd``, ``.ply``, ``.npy``, ``.npz``)
    go through `formats.read_points`.
    """
    from lidarup_jax.data import formats

    path = Path(path)
    kitti = _is_kitti_bin(path)
    try:
        if kitti:
            check_bin_file_size(path)
            points = formats.read_kitti_bin(path)
        else:
            points = formats.read_points(path)
    except BadScanError:
        raise
    except formats.PointCloudFormatError as err:
        reason = _classify_format_problem(err.problem)
        detail = err.problem
        if reason == "columns" and kitti:
            detail += " (is the column layout float32 x, y, z, reflectance in [0, 1]?)"
        raise BadScanError(path, reason, detail) from err
    except OSError as err:
        raise BadScanError(path, "unreadable", f"cannot read: {err}") from err
    return validate_points(points, str(path))


def _is_kitti_bin(path: Path) -> bool:
    name = path.name.lower()
    return name.endswith(".bin") and not name.endswith(".pcd.bin")


def _reason_of(err: BaseException) -> str:
    if isinstance(err, BadScanError):
        return err.reason
    if isinstance(err, OSError):
        return "unreadable"
    return "format"


@dataclasses.dataclass(frozen=True)
class SkipStats:
    """What a source in ``on_error="skip"`` mode has skipped so far.

    Attributes:
      bad_items: distinct bad indices found when loading (each is logged once).
      substitutions: how many times a bad index was served by a substitute (grows
        every epoch that reaches a bad item; includes items read ahead by prefetch).
      skipped_at_listing: files dropped up front (e.g. truncated sizes) when listing.
      by_reason: counts of distinct bad items (listing included) per reason.
      examples: the first few error messages (file names included).
    """

    bad_items: int = 0
    substitutions: int = 0
    skipped_at_listing: int = 0
    by_reason: Mapping[str, int] = dataclasses.field(default_factory=dict)
    examples: tuple[str, ...] = ()

    @property
    def total_bad(self) -> int:
        """Distinct bad scans, found at listing or at load time."""
        return self.bad_items + self.skipped_at_listing

    def summary(self) -> str:
        reasons = ", ".join(f"{k}: {v}" for k, v in sorted(self.by_reason.items())) or "none"
        return (
            f"{self.total_bad} bad scan(s) skipped ({self.skipped_at_listing} at listing, "
            f"{self.bad_items} at load; {self.substitutions} substitution(s)); by reason: {reasons}"
        )


# --------------------------------------------------------------------------- validation


def check_bin_file_size(path: os.PathLike | str, size: Optional[int] = None) -> None:
    """Raise `BadScanError` unless a KITTI ``.bin`` file's size is a positive multiple of 16.

    Args:
      path: the file.
      size: its size in bytes if already known (saves a ``stat``).
    """
    size = os.path.getsize(path) if size is None else size
    if size == 0:
        raise BadScanError(path, "empty", "file is empty (0 bytes); expected float32 (N, 4) points")
    if size % _BYTES_PER_KITTI_POINT:
        raise BadScanError(
            path,
            "truncated",
            f"size {size} bytes is not a multiple of {_BYTES_PER_KITTI_POINT} "
            "(float32 x, y, z, reflectance per point): the file is truncated or not a KITTI .bin",
        )


def validate_points(points: np.ndarray, name: str, *, check_reflectance: bool = True) -> np.ndarray:
    """Check a point cloud before projection; return it as float32 (N, C).

    Args:
      points: (N, C) array with C >= 4 columns: x, y, z in metres, reflectance in [0, 1].
      name: the file (or item) named in errors.
      check_reflectance: also require the 4th column to lie in [0, 1] (a file with the
        wrong column count read as 4 columns puts coordinates there).

    Raises:
      BadScanError: wrong shape or column count, no points, NaN/inf values, or a
        reflectance column outside [0, 1].
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[-1] < 4:
        raise BadScanError(
            name, "columns", f"expected points of shape (N, 4) (x, y, z, reflectance), got {pts.shape}"
        )
    if pts.shape[0] == 0:
        raise BadScanError(name, "empty", "scan has no points")
    pts = pts.astype(np.float32, copy=False)
    bad = ~np.isfinite(pts[:, :4])
    if bad.any():
        rows = int(bad.any(axis=1).sum())
        raise BadScanError(name, "non-finite", f"{rows} of {len(pts)} points have NaN or inf values")
    if check_reflectance:
        lo, hi = float(pts[:, 3].min()), float(pts[:, 3].max())
        if lo < -1e-3 or hi > 1.0 + 1e-3:
            raise BadScanError(
                name,
                "columns",
                f"reflectance column spans [{lo:.3g}, {hi:.3g}], expected [0, 1]: the file's column "
                "layout is not x, y, z, reflectance (float32), or intensities are unscaled (e.g. 0-255)",
            )
    return pts


def validate_image(image: np.ndarray, name: str, spec: Optional[ImageSpec] = None) -> np.ndarray:
    """Check a normalised range image: shape (H, W, 2), finite, inside [-1, 1], not all invalid.

    Raises:
      BadScanError: naming `name` and the problem.
    """
    img = np.asarray(image)
    if img.ndim != 3 or img.shape[-1] != 2:
        raise BadScanError(name, "image", f"expected a range image of shape (H, W, 2), got {img.shape}")
    if spec is not None and img.shape[:2] != (spec.height, spec.width):
        raise BadScanError(
            name, "image", f"image is {img.shape[0]}x{img.shape[1]}, expected {spec.height}x{spec.width}"
        )
    if not np.isfinite(img).all():
        raise BadScanError(name, "non-finite", "range image has NaN or inf pixels")
    if not (img[..., 0] > -1.0).any():
        raise BadScanError(name, "empty", "no point lies within the valid depth range (all pixels invalid)")
    return img.astype(np.float32, copy=False)


# --------------------------------------------------------------------------- base class


class _LockPickling:
    """Pickling support for objects holding a `threading.Lock` in ``self._lock`` (grain may copy
    sources to worker processes): the lock is dropped and a fresh one made on unpickling."""

    def __getstate__(self):
        state = self.__dict__.copy()
        state.pop("_lock", None)
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = threading.Lock()


class ScanSource(_LockPickling, abc.ABC):
    """Base of the random-access sources: bounds checks and the ``on_error`` policy.

    Subclasses implement ``__len__``, ``load(index)`` (raising on bad data) and
    ``describe(index)`` (the file named in messages).

    Args:
      on_error: "raise" (default: the first bad item raises `BadScanError`) or "skip"
        (substitute the next good index, log once, count; see `skip_stats`).
      max_bad_fraction: in "skip" mode, raise once more than this fraction of the distinct
        items loaded so far were bad (checked after `min_items_for_fraction` items) —
        a systematic problem (wrong format, wrong directory) surfaces early instead of
        training on substitutes.
    """

    def __init__(self, *, on_error: str = "raise", max_bad_fraction: float = 0.5, min_items_for_fraction: int = 50):
        if on_error not in _ON_ERROR:
            raise ValueError(f"on_error must be one of {_ON_ERROR}, got {on_error!r}")
        if not 0.0 < max_bad_fraction <= 1.0:
            raise ValueError(f"max_bad_fraction must be in (0, 1], got {max_bad_fraction}")
        self.on_error = on_error
        self.max_bad_fraction = float(max_bad_fraction)
        self.min_items_for_fraction = int(min_items_for_fraction)
        self._lock = threading.Lock()
        self._bad: dict[int, str] = {}  # index -> reason
        self._good: set[int] = set()
        self._substitutions = 0
        self._listing_reasons: dict[str, int] = {}
        self._examples: list[str] = []

    # -- to implement
    @abc.abstractmethod
    def __len__(self) -> int: ...

    @abc.abstractmethod
    def load(self, index: int) -> dict[str, Any]:
        """Element `index` (0 <= index < len); raises `BadScanError` / OSError on bad data."""

    def describe(self, index: int) -> str:
        return f"{type(self).__name__}[{index}]"

    # -- policy
    def _record_listing_skip(self, err: BadScanError) -> None:
        self._listing_reasons[err.reason] = self._listing_reasons.get(err.reason, 0) + 1
        if len(self._examples) < _MAX_EXAMPLES:
            self._examples.append(str(err))
        log.warning("skipping bad scan at listing: %s", err)

    def _normalise_index(self, index) -> int:
        i = operator.index(index)
        n = len(self)
        if i < 0:
            i += n
        if not 0 <= i < n:
            raise IndexError(f"{type(self).__name__}: index {index} out of range for {n} items")
        return i

    def __getitem__(self, index) -> dict[str, Any]:
        i = self._normalise_index(index)
        if self.on_error == "raise":
            return self.load(i)
        n = len(self)
        for step in range(n):
            j = (i + step) % n
            with self._lock:
                known_bad = j in self._bad
            if known_bad:
                continue
            try:
                element = self.load(j)
            except (ValueError, OSError) as err:
                self._record_bad(j, err)
                continue
            with self._lock:
                self._good.add(j)
                if step:
                    self._substitutions += 1
            if step:
                element = dict(element)
                element["index"] = np.int64(j)
            return element
        raise BadScanError(self.describe(i), "empty", f"all {n} items of {type(self).__name__} are bad: {self.skip_stats().summary()}")

    def _record_bad(self, index: int, err: BaseException) -> None:
        reason = _reason_of(err)
        with self._lock:
            if index in self._bad:
                return
            self._bad[index] = reason
            if len(self._examples) < _MAX_EXAMPLES:
                self._examples.append(str(err))
            nbad, ngood = len(self._bad), len(self._good)
        log.warning("skipping bad scan (%d skipped so far): %s", nbad, err)
        seen = nbad + ngood
        if seen >= self.min_items_for_fraction and nbad > self.max_bad_fraction * seen:
            raise BadScanError(
                self.describe(index),
                reason,
                f"{nbad} of the {seen} items read so far are bad (more than max_bad_fraction="
                f"{self.max_bad_fraction}); this looks systematic, e.g. the wrong format or directory. "
                f"First problems: {self._examples[:3]}",
            )

    def skip_stats(self) -> SkipStats:
        """Counts of what the skip mode has skipped so far (a consistent snapshot)."""
        with self._lock:
            by_reason = dict(self._listing_reasons)
            for r in self._bad.values():
                by_reason[r] = by_reason.get(r, 0) + 1
            return SkipStats(
                bad_items=len(self._bad),
                substitutions=self._substitutions,
                skipped_at_listing=sum(self._listing_reasons.values()),
                by_reason=by_reason,
                examples=tuple(self._examples),
            )

    def try_get(self, index) -> Optional[dict[str, Any]]:
        """The element at `index`, or None (counted and logged) if it is bad.

        Used by evaluation, which drops bad items instead of substituting them.
        With ``on_error="raise"`` this raises like ``src[index]``.
        """
        i = self._normalise_index(index)
        if self.on_error == "raise":
            return self.load(i)
        with self._lock:
            if i in self._bad:
                return None
        try:
            element = self.load(i)
        except (ValueError, OSError) as err:
            self._record_bad(i, err)
            return None
        with self._lock:
            self._good.add(i)
        return element


# --------------------------------------------------------------------------- concrete sources


def _project(points: np.ndarray, spec) -> np.ndarray:
    from lidarup_jax import projection  # late import: keeps `sources` importable on its own

    return np.asarray(projection.scan_to_image(points, spec), dtype=np.float32)


def _resolve_spec(image_spec, sensor: Optional[str]):
    """(object passed to the projection: ImageSpec or Sensor, its ImageSpec)."""
    from lidarup_jax import projection

    if image_spec is None:
        if sensor is None:
            image_spec = ImageSpec()
        else:
            from lidarup_jax.sensors import get_sensor

            image_spec = get_sensor(sensor)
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
        if int(num_scans) < 1:
            raise ValueError(f"SyntheticSource: num_scans must be >= 1, got {num_scans}")
        if int(seed) < 0:
            raise ValueError(f"SyntheticSource: seed must be >= 0, got {seed}")
        self.num_scans = int(num_scans)
        self.seed = int(seed)
        self.sensor = sensor
        self.spec, self.image_spec = _resolve_spec(image_spec, sensor)

    def __len__(self) -> int:
        return self.num_scans

    def scan_seed(self, index: int) -> int:
        return self.seed * self.SEED_STRIDE + int(index)

    def describe(self, index: int) -> str:
        return f"synthetic scan (seed {self.scan_seed(index)}, sensor {self.sensor})"

    def load(self, index: int) -> dict[str, Any]:
        from lidarup_jax.data.synthetic import synthetic_scan

        name = self.describe(index)
        points = validate_points(synthetic_scan(self.scan_seed(index), self.sensor), name)
        image = validate_image(_project(points, self.spec), name, self.image_spec)
        return {"image": image, "index": np.int64(index)}

    def __repr__(self) -> str:
        return f"SyntheticSource(num_scans={self.num_scans}, seed={self.seed}, sensor={self.sensor!r})"


def list_scan_files(root: os.PathLike | str, pattern: str = "*.bin") -> list[Path]:
    """All files matching `pattern` under `root` (recursively), sorted by relative path."""
    root = Path(root)
    return sorted((p for p in root.rglob(pattern) if p.is_file()), key=lambda p: p.relative_to(root).as_posix())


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
        good, bad = [], []
        for p in files:
            if _is_kitti_bin(p):
                try:
                    check_bin_file_size(p)
                except BadScanError as err:
                    bad.append(err)
                    continue
            good.append(p)
        if bad and self.on_error == "raise":
            listing = "\n  ".join(str(e) for e in bad[:_MAX_EXAMPLES])
            more = f"\n  ... and {len(bad) - _MAX_EXAMPLES} more" if len(bad) > _MAX_EXAMPLES else ""
            raise BadScanError(
                bad[0].name,
                bad[0].reason,
                f"{len(bad)} bad file(s) {where} (use on_error='skip' to leave them out):\n  {listing}{more}",
            )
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


def _as_str(value) -> str:
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value.item()
    if isinstance(value, bytes):
        return value.decode("utf-8")
    return str(value)


class TfdsSource(ScanSource):
    """A prepared TFDS dataset (array_record), read through ``tfds.data_source``; no TensorFlow.

    Args:
      name: builder name, e.g. "kitti360", "kitti_raw", "semantic_kitti" (or the prepare
        command's "semantickitti"), "synlidar", optionally with a config
        ("kitti360/spherical_1024"); any other registered TFDS dataset with an "image"
        feature works too.
      data_dir: the ``--data-dir`` the dataset was prepared into.
      split: TFDS split string ("train", "test", "train[:10%]", "train+test", ...).
      on_error: "raise" or "skip".

    Elements: {"image": (H, W, 2) float32, "index": int64, "sequence": str, "frame": int64,
    "path": str, and "label": (H, W) int32 + "has_label": bool where the dataset has labels}.
    """

    def __init__(self, name: str, data_dir: os.PathLike | str, split: str = "train", *, on_error: str = "raise"):
        super().__init__(on_error=on_error)
        import tensorflow_datasets as tfds

        from lidarup_jax.data import datasets  # noqa: F401  (registers the builders)

        name = datasets.tfds_name(name)
        self.name, self.data_dir, self.split = name, str(data_dir), split
        hint = (
            f"run `python -m lidarup_jax.data.prepare {datasets.cli_name(name)} --manual-dir DIR "
            f"--data-dir {self.data_dir}` first"
        )
        try:
            builder = tfds.builder(name, data_dir=self.data_dir)
            prepared = builder.is_prepared()
        except (AssertionError, KeyError) as err:  # TFDS signals "not prepared" like this
            raise FileNotFoundError(f"TFDS dataset {name!r} is not prepared under {self.data_dir}: {hint} ({err})") from err
        if not prepared:
            raise FileNotFoundError(f"TFDS dataset {name!r} is not prepared under {self.data_dir}: {hint}")
        self._ds = builder.as_data_source(split=split)

    def __len__(self) -> int:
        return len(self._ds)

    def describe(self, index: int) -> str:
        return f"{self.name}[{self.split}][{index}] under {self.data_dir}"

    def load(self, index: int) -> dict[str, Any]:
        ex = self._ds[index]
        name = _as_str(ex["path"]) if "path" in ex else self.describe(index)
        out: dict[str, Any] = {"image": validate_image(ex["image"], name), "index": np.int64(index)}
        for key in ("sequence", "path"):
            if key in ex:
                out[key] = _as_str(ex[key])
        if "frame" in ex:
            out["frame"] = np.int64(ex["frame"])
        if "label" in ex:
            out["label"] = np.asarray(ex["label"], dtype=np.int32)
        if "has_label" in ex:
            out["has_label"] = np.bool_(ex["has_label"])
        return out

    def __repr__(self) -> str:
        return f"TfdsSource({self.name!r}, {self.data_dir!r}, split={self.split!r}, {len(self)} items)"


class CachedSource(_LockPickling):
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

"""The machinery shared by the LiDAR TFDS builders: configs, manual-dir checks, scan listing, examples.

`LidarBuilder` stores one example per scan (the projected range image, and labels where the
dataset has them) as array_record, checks the manual directory and every file's size before
writing anything, and applies the bad-scan policy (``on_error="raise"`` or ``"skip"``). The
concrete builders (`lidarup_jax.data.datasets`) only say where their scans are (`list_scans`)
and how they are split.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import logging
import multiprocessing
import os
from pathlib import Path
from typing import Any, Iterator, Optional, Sequence

import numpy as np
import tensorflow_datasets as tfds
from etils import epath

from lidarup_jax.checks import positive_int
from lidarup_jax.data.labels import label_image, read_label_file
from lidarup_jax.data.scan_source import check_on_error
from lidarup_jax.data.scans import BadScanError, check_bin_sizes, listing_error, read_scan, validate_image

__all__ = ["ManualDownloadError", "RangeImageConfig", "Scan", "LidarBuilder", "frame_number", "first_existing",
           "list_bins"]

log = logging.getLogger("lidarup_jax.data")


class ManualDownloadError(FileNotFoundError):
    """The manual directory is missing or incomplete; the message says what to download where."""


@dataclasses.dataclass(eq=False)
class RangeImageConfig(tfds.core.BuilderConfig):
    """Builder config: which projection the stored images use.

    Attributes:
      sensor: `lidarup_jax.geometry.sensors` name whose ``image_spec`` is used ("hdl64e": R2DM's
        64x1024 linear table, +3 deg to -25 deg, 1.45-80 m).
    """

    sensor: str = "hdl64e"


def _default_configs() -> list[RangeImageConfig]:
    return [
        RangeImageConfig(
            name="spherical_1024",
            description="R2DM 'spherical-1024': HDL-64E, 64x1024, linear elevation table +3..-25 deg, 1.45-80 m",
            sensor="hdl64e",
        )
    ]


def _sensor_for(config: RangeImageConfig):
    from lidarup_jax.geometry.sensors import get_sensor  # jax: not needed to list or explain the datasets

    return get_sensor(config.sensor)


@dataclasses.dataclass(frozen=True)
class Scan:
    key: str
    bin_path: Path
    rel_path: str
    sequence: str
    frame: int
    label_path: Optional[Path] = None


def frame_number(path: Path) -> int:
    try:
        return int(path.stem)
    except ValueError as err:
        raise BadScanError(path, "format", f"file name {path.name!r} is not a frame number") from err


def first_existing(root: Path, candidates: Sequence[str], marker: str) -> Optional[Path]:
    for c in candidates:
        base = root / c if c else root
        if (base / marker).is_dir():
            return base
    return None


def list_bins(d: Path) -> list[Path]:
    return sorted(p for p in d.glob("*.bin") if p.is_file()) if d.is_dir() else []


class LidarBuilder(tfds.core.GeneratorBasedBuilder, skip_registration=True):
    """Shared machinery: array_record by default, manual-dir checks, bad-file policy (not a dataset itself)."""

    VERSION = tfds.core.Version("1.0.0")
    # TFDS 4.9's default `code_path` touches the `importlib_resources` backport, which it
    # declares only for Python < 3.9; the module file is what it would find anyway.
    code_path = epath.Path(__file__)
    RELEASE_NOTES = {"1.0.0": "Range images (R2DM spherical-1024 projection) with identifiers."}
    BUILDER_CONFIGS = _default_configs()
    HAS_LABELS = False
    CLI_NAME = ""
    # Splits in a fixed order (name -> sequences / drives).
    SPLITS: dict[str, Sequence[Any]] = {}

    def __init__(self, *, on_error: str = "raise", num_workers: int = 1, **kwargs):
        check_on_error(on_error, type(self).__name__)
        num_workers = positive_int(num_workers, "num_workers", where=type(self).__name__)
        kwargs.setdefault("file_format", "array_record")
        super().__init__(**kwargs)
        self.on_error = on_error
        self.num_workers = int(num_workers)
        self.skipped: list[str] = []  # messages of scans skipped while preparing

    # -- features
    def _info(self) -> tfds.core.DatasetInfo:
        spec = _sensor_for(self.builder_config).image_spec
        feats = {
            "image": tfds.features.Tensor(
                shape=(spec.height, spec.width, 2), dtype=np.float32, encoding=tfds.features.Encoding.ZLIB
            ),
            "sequence": tfds.features.Text(),
            "frame": tfds.features.Scalar(dtype=np.int32),
            "path": tfds.features.Text(),
        }
        if self.HAS_LABELS:
            feats["label"] = tfds.features.Tensor(
                shape=(spec.height, spec.width), dtype=np.int32, encoding=tfds.features.Encoding.ZLIB
            )
            feats["has_label"] = tfds.features.Scalar(dtype=np.bool_)
        return self.dataset_info_from_configs(
            features=tfds.features.FeaturesDict(feats),
            supervised_keys=None,
            # Keep the scans in (sequence, frame) order: evaluation reads them in order and
            # the training pipeline shuffles by itself.
            disable_shuffling=True,
            homepage=self.HOMEPAGE,
            description=self.__doc__,
        )

    # -- manual dir
    def _missing(self, root: Path, what: str) -> ManualDownloadError:
        return ManualDownloadError(
            f"{self.name}: {what} (manual directory: {root}).\n"
            f"Download and place the data like this:\n{tfds.core.utils.dedent(self.MANUAL_DOWNLOAD_INSTRUCTIONS)}\n"
            f"then run: python -m lidarup_jax.data.prepare {self.CLI_NAME} --manual-dir {root} --data-dir OUT"
        )

    def list_scans(self, root: Path) -> dict[str, list[Scan]]:
        """Scans per split found under the manual directory `root` (no file is read)."""
        raise NotImplementedError

    def _checked_split_lists(self, root: Path) -> dict[str, list[Scan]]:
        if not root.is_dir():
            raise self._missing(root, "the manual directory does not exist")
        splits = self.list_scans(root)
        total = sum(len(v) for v in splits.values())
        if total == 0:
            raise self._missing(root, "no scans found in the expected layout")
        empty = [name for name, scans in splits.items() if not scans]
        if empty:
            raise self._missing(root, f"split(s) {empty} would be empty: their sequences/drives are missing")
        # Cheap up-front validation: file sizes of every scan.
        bad = []
        for name in splits:
            good, errors = check_bin_sizes([s.bin_path for s in splits[name]])
            kept = set(good)
            splits[name] = [s for s in splits[name] if s.bin_path in kept]
            bad.extend(errors)
        if bad:
            if self.on_error == "raise":
                raise listing_error(bad, "found before preparing (re-download them, or prepare with "
                                         "--on-error skip to leave them out)")
            self.skipped.extend(map(str, bad))
            for err in bad:
                log.warning("skipping bad scan: %s", err)
            empty = [name for name, scans in splits.items() if not scans]
            if empty:
                raise self._missing(root, f"every scan of split(s) {empty} is bad (first: {bad[0]})")
        return splits

    def _split_generators(self, dl_manager: tfds.download.DownloadManager):
        root = Path(os.fspath(dl_manager.manual_dir))
        splits = self._checked_split_lists(root)
        for name, scans in splits.items():
            log.info("%s: split %s has %d scans", self.name, name, len(scans))
        return {name: self._generate_examples(scans) for name, scans in splits.items()}

    # -- examples
    def _generate_examples(self, scans: Sequence[Scan]) -> Iterator[tuple[int, dict[str, Any]]]:
        # Integer keys = position in the sorted listing: with disable_shuffling TFDS stores
        # the examples in key order.
        job = functools.partial(_scan_example, sensor_name=self.builder_config.sensor, has_labels=self.HAS_LABELS)
        if self.num_workers > 1 and len(scans) > 1:
            ctx = multiprocessing.get_context("spawn")  # no fork of a process that imported jax
            pool = concurrent.futures.ProcessPoolExecutor(self.num_workers, mp_context=ctx)
            results = pool.map(job, scans, chunksize=8)
        else:
            pool, results = None, map(job, scans)
        try:
            for position, (scan, (ex, err)) in enumerate(zip(scans, results)):
                if err is not None:
                    if self.on_error == "raise":
                        raise err
                    self.skipped.append(str(err))
                    log.warning("skipping bad scan (%d so far): %s", len(self.skipped), err)
                    continue
                yield position, ex
        finally:
            if pool is not None:
                pool.shutdown(wait=True, cancel_futures=True)


def _scan_example(scan: Scan, *, sensor_name: str, has_labels: bool):
    """(example, None) for a good scan, (None, error) for a bad one (runs in worker processes)."""
    from lidarup_jax.geometry import projection  # jax, only where scans are projected
    from lidarup_jax.geometry.sensors import get_sensor

    sensor = get_sensor(sensor_name)
    spec = sensor.image_spec
    name = str(scan.bin_path)
    try:
        points = read_scan(scan.bin_path)
        image = validate_image(np.asarray(projection.scan_to_image(points, sensor), np.float32), name, spec)
        ex = {"image": image, "sequence": scan.sequence, "frame": np.int32(scan.frame), "path": scan.rel_path}
        if has_labels:
            if scan.label_path is not None:
                labels = read_label_file(scan.label_path, len(points))
                ex["label"] = label_image(points, labels, sensor, image)
                ex["has_label"] = True
            else:
                ex["label"] = np.zeros((spec.height, spec.width), np.int32)
                ex["has_label"] = False
    except (ValueError, OSError) as err:
        if not isinstance(err, BadScanError):
            err = BadScanError(name, "format" if isinstance(err, ValueError) else "unreadable", str(err))
        return None, err
    return ex, None

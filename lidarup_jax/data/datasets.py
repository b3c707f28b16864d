"""TFDS builders for the LiDAR datasets (manual downloads), prepared and read without TensorFlow.

Builders (TFDS names; the prepare command's names in brackets):

* ``kitti360``        [kitti360]      KITTI-360 ``data_3d_raw`` (HDL-64E). train: sequences
  3, 4, 5, 6, 7, 9, 10; test: 0, 2 (the LiDARGen / R2DM / paper split).
* ``kitti_raw``       [kitti_raw]     KITTI raw recordings (HDL-64E). Split by drive:
  test = ``2011_09_30_drive_0028`` (the drive of KITTI odometry / SemanticKITTI sequence 08,
  the SemanticKITTI validation sequence), train = every other drive.
* ``semantic_kitti``  [semantickitti] SemanticKITTI (KITTI odometry scans + point labels).
  train: 00-07, 09, 10; validation: 08; test: 11-21 (no labels).
* ``synlidar``        [synlidar]      SynLiDAR (synthetic, 64 beams). train: 2-12; test: 0, 1.

Each example is one scan, already projected::

    image:    (64, 1024, 2) float32  `projection.scan_to_image` (normalised depth, reflectance;
                                     invalid = -1), stored zlib-compressed
    label:    (64, 1024) int32       semantic_kitti / synlidar only: raw semantic id
                                     (label & 0xFFFF) of the point that won the pixel
                                     (the nearest), 0 for empty pixels or unlabelled scans
    has_label: bool                  semantic_kitti / synlidar only
    sequence: text                   e.g. "2013_05_28_drive_0003_sync", "08"
    frame:    int32                  frame number from the file name
    path:     text                   the .bin path relative to the manual directory

Why the image and not the raw points: the image is what training and evaluation consume,
so the projection runs once at preparation instead of on every read; and it is smaller
(an HDL-64E scan is ~120k points x 16 B = 1.9 MB raw; the float32 64x1024x2 image is
512 KiB, ~240 KiB zlib-compressed, decompressing in ~2 ms). The cost: the stored data is
tied to one projection (the builder config); another geometry means preparing another
config, from the same manual directory.

Reading: ``tfds.data_source("kitti360", split="train", data_dir=...)`` or
`lidarup_jax.data.sources.TfdsSource`. The file format is array_record, so neither
preparation nor reading needs TensorFlow (``tfds.load`` / ``as_dataset`` would).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import logging
import multiprocessing
import os
import re
from pathlib import Path
from typing import Any, Iterator, Optional, Sequence

import numpy as np
import tensorflow_datasets as tfds
from etils import epath

from lidarup_jax.data.sources import (
    BadScanError,
    check_bin_file_size,
    read_scan,
    validate_image,
)

__all__ = [
    "ManualDownloadError",
    "RangeImageConfig",
    "Kitti360",
    "KittiRaw",
    "SemanticKitti",
    "Synlidar",
    "BUILDERS",
    "CLI_NAMES",
    "cli_name",
    "tfds_name",
    "get_builder",
    "prepare_dataset",
    "label_image",
    "read_label_file",
]

log = logging.getLogger("lidarup_jax.data")

_LABEL_BYTES = 4  # uint32 per point


class ManualDownloadError(FileNotFoundError):
    """The manual directory is missing or incomplete; the message says what to download where."""


@dataclasses.dataclass(eq=False)
class RangeImageConfig(tfds.core.BuilderConfig):
    """Builder config: which projection the stored images use.

    Attributes:
      sensor: `lidarup_jax.sensors` name whose ``image_spec`` is used ("hdl64e": R2DM's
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
    from lidarup_jax.sensors import get_sensor

    return get_sensor(config.sensor)


# --------------------------------------------------------------------------- labels


def read_label_file(path: os.PathLike | str, num_points: int) -> np.ndarray:
    """Read a SemanticKITTI-style ``.label`` file: uint32 per point; returns (N,) raw semantic ids.

    The semantic id is the lower 16 bits (``l & 0xFFFF``); the upper 16 bits (instance)
    are dropped.

    Raises:
      BadScanError: the size is not 4 bytes per point of the matching scan.
    """
    size = os.path.getsize(path)
    if size != _LABEL_BYTES * num_points:
        raise BadScanError(
            path,
            "truncated" if size % _LABEL_BYTES else "columns",
            f"label file has {size} bytes, expected {_LABEL_BYTES} x {num_points} points = "
            f"{_LABEL_BYTES * num_points} (uint32 per point of the matching .bin)",
        )
    raw = np.fromfile(path, dtype="<u4")
    return (raw & 0xFFFF).astype(np.int32)


def label_image(points: np.ndarray, labels: np.ndarray, spec, image: Optional[np.ndarray] = None) -> np.ndarray:
    """Per-pixel label of the nearest point: (N, >=3) points + (N,) labels -> (H, W) int32.

    Uses the range image's own rule (`projection.point_index_image`: the nearest point in
    a pixel wins); `spec` is an ImageSpec or a Sensor.
    Pixels with no point are 0; if `image` (H, W, 2) is given, pixels that are invalid
    there are also 0, so label and image always agree on which pixels are empty.
    """
    from lidarup_jax import projection

    labels = np.asarray(labels)
    if labels.shape != (points.shape[0],):
        raise ValueError(f"labels have shape {labels.shape}, expected ({points.shape[0]},)")
    idx = projection.point_index_image(points, spec)
    out = np.where(idx >= 0, labels[np.maximum(idx, 0)], 0).astype(np.int32)
    if image is not None:
        out[np.asarray(image)[..., 0] <= -1.0] = 0
    return out


# --------------------------------------------------------------------------- scan listing


@dataclasses.dataclass(frozen=True)
class _Scan:
    key: str
    bin_path: Path
    rel_path: str
    sequence: str
    frame: int
    label_path: Optional[Path] = None


def _frame_number(path: Path) -> int:
    try:
        return int(path.stem)
    except ValueError as err:
        raise BadScanError(path, "format", f"file name {path.name!r} is not a frame number") from err


def _first_existing(root: Path, candidates: Sequence[str], marker: str) -> Optional[Path]:
    for c in candidates:
        base = root / c if c else root
        if (base / marker).is_dir():
            return base
    return None


def _list_bins(d: Path) -> list[Path]:
    return sorted(p for p in d.glob("*.bin") if p.is_file()) if d.is_dir() else []


class _LidarBuilder(tfds.core.GeneratorBasedBuilder):
    """Shared machinery: array_record by default, manual-dir checks, bad-file policy."""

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
        if on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        if int(num_workers) < 1:
            raise ValueError(f"num_workers must be >= 1, got {num_workers}")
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

    def list_scans(self, root: Path) -> dict[str, list[_Scan]]:
        """Scans per split found under the manual directory `root` (no file is read)."""
        raise NotImplementedError

    def _checked_split_lists(self, root: Path) -> dict[str, list[_Scan]]:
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
            kept = []
            for s in splits[name]:
                try:
                    check_bin_file_size(s.bin_path)
                except BadScanError as err:
                    bad.append(err)
                    continue
                kept.append(s)
            splits[name] = kept
        if bad:
            if self.on_error == "raise":
                shown = "\n  ".join(map(str, bad[:20])) + (f"\n  ... and {len(bad) - 20} more" if len(bad) > 20 else "")
                raise BadScanError(
                    bad[0].name,
                    bad[0].reason,
                    f"{len(bad)} bad file(s) found before preparing (re-download them, or prepare with "
                    f"--on-error skip to leave them out):\n  {shown}",
                )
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
    def _generate_examples(self, scans: Sequence[_Scan]) -> Iterator[tuple[int, dict[str, Any]]]:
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


def _scan_example(scan: _Scan, *, sensor_name: str, has_labels: bool):
    """(example, None) for a good scan, (None, error) for a bad one (runs in worker processes)."""
    from lidarup_jax import projection
    from lidarup_jax.sensors import get_sensor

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


# --------------------------------------------------------------------------- KITTI-360


class Kitti360(_LidarBuilder):
    """KITTI-360 raw Velodyne HDL-64E scans as 64x1024 range images (R2DM / LiDARGen split)."""

    HOMEPAGE = "https://www.cvlibs.net/datasets/kitti-360/"
    CLI_NAME = "kitti360"
    SPLITS = {"train": (3, 4, 5, 6, 7, 9, 10), "test": (0, 2)}
    MANUAL_DOWNLOAD_INSTRUCTIONS = """
    KITTI-360 needs registration: https://www.cvlibs.net/datasets/kitti-360/ -> Download ->
    "3D Raw Velodyne Scans" (download_3d_velodyne.zip runs a script fetching
    data_3d_raw/2013_05_28_drive_XXXX_sync/velodyne_points.zip for each sequence; ~120 GB).
    Unzip so that the manual directory contains

        MANUAL_DIR/data_3d_raw/2013_05_28_drive_0000_sync/velodyne_points/data/0000000000.bin
        MANUAL_DIR/data_3d_raw/2013_05_28_drive_0002_sync/velodyne_points/data/...
        ... sequences 0000, 0002 (test) and 0003, 0004, 0005, 0006, 0007, 0009, 0010 (train)

    (MANUAL_DIR may also be the KITTI-360 folder that contains data_3d_raw).
    Only the velodyne .bin files are read (float32 x, y, z, reflectance).
    """

    def list_scans(self, root: Path) -> dict[str, list[_Scan]]:
        base = _first_existing(root, ("", "KITTI-360", "kitti360"), "data_3d_raw")
        if base is None:
            raise self._missing(root, "no data_3d_raw/ folder found")
        out: dict[str, list[_Scan]] = {}
        for split, seqs in self.SPLITS.items():
            scans = []
            for seq in seqs:
                seq_name = f"2013_05_28_drive_{seq:04d}_sync"
                d = base / "data_3d_raw" / seq_name / "velodyne_points" / "data"
                files = _list_bins(d)
                if not files:
                    log.warning("kitti360: sequence %s missing or empty (%s)", seq_name, d)
                for f in files:
                    frame = _frame_number(f)
                    scans.append(
                        _Scan(f"{seq_name}/{frame:010d}", f, f.relative_to(root).as_posix(), seq_name, frame)
                    )
            out[split] = scans
        return out


# --------------------------------------------------------------------------- KITTI raw


_DRIVE_RE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_sync$")
KITTI_RAW_TEST_DRIVES = ("2011_09_30_drive_0028_sync",)


class KittiRaw(_LidarBuilder):
    """KITTI raw data Velodyne HDL-64E scans; test = drive 2011_09_30_0028 (odometry 08), train = the rest."""

    HOMEPAGE = "https://www.cvlibs.net/datasets/kitti/raw_data.php"
    CLI_NAME = "kitti_raw"
    SPLITS = {"train": ("all drives but the test drives",), "test": KITTI_RAW_TEST_DRIVES}
    MANUAL_DOWNLOAD_INSTRUCTIONS = """
    KITTI raw data: https://www.cvlibs.net/datasets/kitti/raw_data.php (registration). Download the
    "[synced+rectified data]" zip of each drive (YYYY_MM_DD_drive_XXXX_sync.zip) and unzip them all
    into the manual directory, which then contains

        MANUAL_DIR/2011_09_26/2011_09_26_drive_0001_sync/velodyne_points/data/0000000000.bin
        MANUAL_DIR/2011_09_30/2011_09_30_drive_0028_sync/velodyne_points/data/...
        ...

    Split (by drive, so that no scene appears in both): test = 2011_09_30_drive_0028_sync (the drive
    of KITTI odometry sequence 08 = the SemanticKITTI validation sequence); train = every other
    drive found. The test drive must be present.
    """

    def list_scans(self, root: Path) -> dict[str, list[_Scan]]:
        base = root
        if not any(root.glob("20??_??_??")) and (root / "raw_data").is_dir():
            base = root / "raw_data"
        drives = sorted(d for d in base.glob("20??_??_??/20??_??_??_drive_????_sync") if d.is_dir())
        if not drives:
            raise self._missing(root, "no YYYY_MM_DD/YYYY_MM_DD_drive_XXXX_sync/ folders found")
        out: dict[str, list[_Scan]] = {"train": [], "test": []}
        for d in drives:
            if not _DRIVE_RE.match(d.name) or not d.name.startswith(d.parent.name):
                continue
            split = "test" if d.name in KITTI_RAW_TEST_DRIVES else "train"
            files = _list_bins(d / "velodyne_points" / "data")
            if not files:
                log.warning("kitti_raw: drive %s has no velodyne_points/data/*.bin", d.name)
            for f in files:
                frame = _frame_number(f)
                out[split].append(_Scan(f"{d.name}/{frame:010d}", f, f.relative_to(root).as_posix(), d.name, frame))
        return out


# --------------------------------------------------------------------------- SemanticKITTI / SynLiDAR


def _sequence_scans(root: Path, base: Path, seqs: Sequence[int], width: int, with_labels: str) -> list[_Scan]:
    """Scans of `sequences/{seq}/velodyne/*.bin`; with_labels: "required", "optional", "none"."""
    scans = []
    for seq in seqs:
        seq_name = f"{seq:0{width}d}"
        vel = base / "sequences" / seq_name / "velodyne"
        lab = base / "sequences" / seq_name / "labels"
        files = _list_bins(vel)
        if not files:
            log.warning("sequence %s missing or empty (%s)", seq_name, vel)
            continue
        use_labels = with_labels != "none" and lab.is_dir()
        if with_labels == "required" and not lab.is_dir():
            raise FileNotFoundError(str(lab))
        for f in files:
            frame = _frame_number(f)
            label = lab / f"{f.stem}.label" if use_labels else None
            scans.append(_Scan(f"{seq_name}/{frame:06d}", f, f.relative_to(root).as_posix(), seq_name, frame, label))
    return scans


class SemanticKitti(_LidarBuilder):
    """SemanticKITTI scans (KITTI odometry, HDL-64E) with per-pixel raw semantic labels."""

    HOMEPAGE = "http://www.semantic-kitti.org/"
    CLI_NAME = "semantickitti"
    HAS_LABELS = True
    SPLITS = {"train": (0, 1, 2, 3, 4, 5, 6, 7, 9, 10), "validation": (8,), "test": tuple(range(11, 22))}
    MANUAL_DOWNLOAD_INSTRUCTIONS = """
    SemanticKITTI: the scans are KITTI odometry's "velodyne laser data" (data_odometry_velodyne.zip,
    80 GB, https://www.cvlibs.net/datasets/kitti/eval_odometry.php) and the labels are
    data_odometry_labels.zip from http://www.semantic-kitti.org/dataset.html#download. Unzip both into
    the manual directory so that it contains

        MANUAL_DIR/dataset/sequences/00/velodyne/000000.bin
        MANUAL_DIR/dataset/sequences/00/labels/000000.label
        ... sequences 00-10 with velodyne/ and labels/, 11-21 with velodyne/ only

    (MANUAL_DIR may also be the dataset/ folder itself). Splits: train 00-07, 09, 10;
    validation 08; test 11-21 (no labels: label is all 0 and has_label False).
    """

    def list_scans(self, root: Path) -> dict[str, list[_Scan]]:
        base = _first_existing(root, ("", "dataset", "SemanticKITTI/dataset", "semantic_kitti/dataset"), "sequences")
        if base is None:
            raise self._missing(root, "no dataset/sequences/ folder found")
        out = {}
        for split, seqs in self.SPLITS.items():
            try:
                out[split] = _sequence_scans(root, base, seqs, 2, "none" if split == "test" else "required")
            except FileNotFoundError as err:
                raise self._missing(root, f"labels folder {err} is missing (data_odometry_labels.zip not unzipped?)")
        return out


class Synlidar(_LidarBuilder):
    """SynLiDAR synthetic 64-beam scans with per-pixel semantic labels (where labels are present)."""

    HOMEPAGE = "https://github.com/xiaoaoran/SynLiDAR"
    CLI_NAME = "synlidar"
    HAS_LABELS = True
    SPLITS = {"train": tuple(range(2, 13)), "test": (0, 1)}
    MANUAL_DOWNLOAD_INSTRUCTIONS = """
    SynLiDAR: https://github.com/xiaoaoran/SynLiDAR (download from DR-NTU,
    doi:10.21979/N9/BSKUOE; sequences come as split archives: cat the parts, then extract).
    The manual directory must contain

        MANUAL_DIR/SynLiDAR/sequences/00/velodyne/000000.bin
        MANUAL_DIR/SynLiDAR/sequences/00/labels/000000.label      (optional)
        ... sequences 00-12

    (MANUAL_DIR may also be the SynLiDAR folder itself). Splits: train 02-12; test 00, 01.
    Sequences without a labels/ folder are stored with label all 0 and has_label False.
    """

    def list_scans(self, root: Path) -> dict[str, list[_Scan]]:
        base = _first_existing(root, ("SynLiDAR", "synlidar", ""), "sequences")
        if base is None:
            raise self._missing(root, "no SynLiDAR/sequences/ folder found")
        return {split: _sequence_scans(root, base, seqs, 2, "optional") for split, seqs in self.SPLITS.items()}


# --------------------------------------------------------------------------- preparation


BUILDERS: dict[str, type[_LidarBuilder]] = {
    "kitti360": Kitti360,
    "kitti_raw": KittiRaw,
    "semantickitti": SemanticKitti,
    "synlidar": Synlidar,
}
CLI_NAMES = tuple(BUILDERS)


def cli_name(tfds_name: str) -> str:
    """The prepare command's dataset name for a TFDS name ("semantic_kitti" -> "semantickitti")."""
    base = tfds_name.split("/")[0].split(":")[0]
    for k, cls in BUILDERS.items():
        if cls.name == base or k == base:
            return k
    return base


def tfds_name(name: str) -> str:
    """The TFDS name for a prepare-command name ("semantickitti" -> "semantic_kitti");
    TFDS names (optionally with "/config") pass through unchanged."""
    base, sep, rest = name.partition("/")
    cls = BUILDERS.get(base)
    return (cls.name if cls is not None else base) + sep + rest


def get_builder(
    dataset: str,
    data_dir: os.PathLike | str,
    *,
    config: Optional[str] = None,
    on_error: str = "raise",
    num_workers: int = 1,
):
    """A builder instance for a prepare-command name or TFDS name."""
    key = cli_name(dataset)
    if key not in BUILDERS:
        raise ValueError(f"unknown dataset {dataset!r}; known: {', '.join(CLI_NAMES)}")
    return BUILDERS[key](data_dir=os.fspath(data_dir), config=config, on_error=on_error, num_workers=num_workers)


def prepare_dataset(
    dataset: str,
    manual_dir: os.PathLike | str,
    data_dir: os.PathLike | str,
    *,
    config: Optional[str] = None,
    on_error: str = "raise",
    num_workers: int = 1,
) -> tuple[dict[str, int], list[str]]:
    """Prepare a dataset from its manual directory into `data_dir` (array_record).

    Args:
      dataset: prepare-command name ("kitti360", "kitti_raw", "semantickitti", "synlidar")
        or TFDS name.
      manual_dir: the folder with the downloaded, extracted data (see the builder's
        ``MANUAL_DOWNLOAD_INSTRUCTIONS``).
      data_dir: TFDS data directory to write into.
      config: builder config name (default "spherical_1024").
      on_error: "raise" (stop at the first bad scan, naming it) or "skip" (leave bad
        scans out and return their messages). File sizes are checked for every scan
        before anything is written, so a truncated download fails in seconds.
      num_workers: processes projecting scans in parallel (1: in this process).

    Returns:
      ({split: number of scans}, [messages of scans skipped with on_error="skip"]).

    Raises:
      ManualDownloadError: the manual directory is missing or incomplete (says what to
        download and where to put it).
      BadScanError: a bad scan with on_error="raise".
    """
    builder = get_builder(dataset, data_dir, config=config, on_error=on_error, num_workers=num_workers)
    manual = Path(os.fspath(manual_dir)).expanduser()
    if not manual.is_dir() or not any(manual.iterdir()):
        raise builder._missing(manual, "the manual directory does not exist or is empty")
    try:
        builder.download_and_prepare(download_config=tfds.download.DownloadConfig(manual_dir=os.fspath(manual)))
    except AssertionError as err:  # TFDS's way of saying the manual dir is missing
        raise builder._missing(manual, f"TFDS could not use it ({err})") from err
    counts = {name: int(info.num_examples) for name, info in builder.info.splits.items()}
    return counts, list(builder.skipped)

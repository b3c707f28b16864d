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

Reading: `TfdsSource` (below), or ``tfds.data_source("kitti360", split="train", data_dir=...)``
once this module is imported (importing it registers the builders). The file format is
array_record, so neither preparation nor reading needs TensorFlow (``tfds.load`` /
``as_dataset`` would).

The machinery the builders share is `lidarup_jax.data.builder`, the label files
`lidarup_jax.data.labels`; both keep their names importable from here.
"""

from __future__ import annotations

import logging
import os
import re
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import tensorflow_datasets as tfds

from lidarup_jax.data.builder import (
    LidarBuilder,
    ManualDownloadError,
    RangeImageConfig,
    Scan,
    first_existing,
    frame_number,
    list_bins,
)
from lidarup_jax.data.labels import label_image, read_label_file
from lidarup_jax.data.scan_source import ScanSource
from lidarup_jax.data.scans import validate_image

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
    "TfdsSource",
    "label_image",
    "read_label_file",
]

log = logging.getLogger("lidarup_jax.data")


# --------------------------------------------------------------------------- KITTI-360


class Kitti360(LidarBuilder):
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

    def list_scans(self, root: Path) -> dict[str, list[Scan]]:
        base = first_existing(root, ("", "KITTI-360", "kitti360"), "data_3d_raw")
        if base is None:
            raise self._missing(root, "no data_3d_raw/ folder found")
        out: dict[str, list[Scan]] = {}
        for split, seqs in self.SPLITS.items():
            scans = []
            for seq in seqs:
                seq_name = f"2013_05_28_drive_{seq:04d}_sync"
                d = base / "data_3d_raw" / seq_name / "velodyne_points" / "data"
                files = list_bins(d)
                if not files:
                    log.warning("kitti360: sequence %s missing or empty (%s)", seq_name, d)
                for f in files:
                    frame = frame_number(f)
                    scans.append(
                        Scan(f"{seq_name}/{frame:010d}", f, f.relative_to(root).as_posix(), seq_name, frame)
                    )
            out[split] = scans
        return out


# --------------------------------------------------------------------------- KITTI raw


_DRIVE_RE = re.compile(r"^(\d{4}_\d{2}_\d{2})_drive_(\d{4})_sync$")
KITTI_RAW_TEST_DRIVES = ("2011_09_30_drive_0028_sync",)


class KittiRaw(LidarBuilder):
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

    def list_scans(self, root: Path) -> dict[str, list[Scan]]:
        base = root
        if not any(root.glob("20??_??_??")) and (root / "raw_data").is_dir():
            base = root / "raw_data"
        drives = sorted(d for d in base.glob("20??_??_??/20??_??_??_drive_????_sync") if d.is_dir())
        if not drives:
            raise self._missing(root, "no YYYY_MM_DD/YYYY_MM_DD_drive_XXXX_sync/ folders found")
        out: dict[str, list[Scan]] = {"train": [], "test": []}
        for d in drives:
            if not _DRIVE_RE.match(d.name) or not d.name.startswith(d.parent.name):
                continue
            split = "test" if d.name in KITTI_RAW_TEST_DRIVES else "train"
            files = list_bins(d / "velodyne_points" / "data")
            if not files:
                log.warning("kitti_raw: drive %s has no velodyne_points/data/*.bin", d.name)
            for f in files:
                frame = frame_number(f)
                out[split].append(Scan(f"{d.name}/{frame:010d}", f, f.relative_to(root).as_posix(), d.name, frame))
        return out


# --------------------------------------------------------------------------- SemanticKITTI / SynLiDAR


def _sequence_scans(root: Path, base: Path, seqs: Sequence[int], width: int, with_labels: str) -> list[Scan]:
    """Scans of `sequences/{seq}/velodyne/*.bin`; with_labels: "required", "optional", "none"."""
    scans = []
    for seq in seqs:
        seq_name = f"{seq:0{width}d}"
        vel = base / "sequences" / seq_name / "velodyne"
        lab = base / "sequences" / seq_name / "labels"
        files = list_bins(vel)
        if not files:
            log.warning("sequence %s missing or empty (%s)", seq_name, vel)
            continue
        use_labels = with_labels != "none" and lab.is_dir()
        if with_labels == "required" and not lab.is_dir():
            raise FileNotFoundError(str(lab))
        for f in files:
            frame = frame_number(f)
            label = lab / f"{f.stem}.label" if use_labels else None
            scans.append(Scan(f"{seq_name}/{frame:06d}", f, f.relative_to(root).as_posix(), seq_name, frame, label))
    return scans


class SemanticKitti(LidarBuilder):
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

    def list_scans(self, root: Path) -> dict[str, list[Scan]]:
        base = first_existing(root, ("", "dataset", "SemanticKITTI/dataset", "semantic_kitti/dataset"), "sequences")
        if base is None:
            raise self._missing(root, "no dataset/sequences/ folder found")
        out = {}
        for split, seqs in self.SPLITS.items():
            try:
                out[split] = _sequence_scans(root, base, seqs, 2, "none" if split == "test" else "required")
            except FileNotFoundError as err:
                raise self._missing(root, f"labels folder {err} is missing (data_odometry_labels.zip not unzipped?)")
        return out


class Synlidar(LidarBuilder):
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

    def list_scans(self, root: Path) -> dict[str, list[Scan]]:
        base = first_existing(root, ("SynLiDAR", "synlidar", ""), "sequences")
        if base is None:
            raise self._missing(root, "no SynLiDAR/sequences/ folder found")
        return {split: _sequence_scans(root, base, seqs, 2, "optional") for split, seqs in self.SPLITS.items()}


# --------------------------------------------------------------------------- preparation


BUILDERS: dict[str, type[LidarBuilder]] = {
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
        name = tfds_name(name)
        self.name, self.data_dir, self.split = name, str(data_dir), split
        hint = (
            f"run `python -m lidarup_jax.data.prepare {cli_name(name)} --manual-dir DIR "
            f"--data-dir {self.data_dir}` first"
        )
        try:
            builder = tfds.builder(name, data_dir=self.data_dir)
            prepared = builder.is_prepared()
        except (AssertionError, KeyError) as err:  # TFDS signals "not prepared" like this
            raise FileNotFoundError(f"TfdsSource: dataset {name!r} is not prepared under {self.data_dir}: {hint} ({err})") from err
        if not prepared:
            raise FileNotFoundError(f"TfdsSource: dataset {name!r} is not prepared under {self.data_dir}: {hint}")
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
        raise ValueError(f"get_builder: unknown dataset {dataset!r}; known: {', '.join(CLI_NAMES)}")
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

"""TFDS builders (array_record, no TensorFlow) on fake manual directories made of real scans."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

tfds = pytest.importorskip("tensorflow_datasets")

from lidarup_jax.data import datasets, sources  # noqa: E402  (datasets registers the builders)
from lidarup_jax.data.datasets import ManualDownloadError, TfdsSource, prepare_dataset  # noqa: E402
from lidarup_jax.data.formats import read_kitti_bin  # noqa: E402
from lidarup_jax.data.pipeline import make_train_iterator  # noqa: E402
from lidarup_jax.data.scans import BadScanError  # noqa: E402
from lidarup_jax.geometry.projection import pixel_indices, scan_to_image  # noqa: E402

LIDAR = Path(__file__).resolve().parents[1] / "fixtures" / "lidar"


def kitti_bins() -> list[Path]:
    files = sorted((LIDAR / "kitti_hdl64e").glob("*.bin"))
    assert len(files) >= 4, f"real KITTI fixture scans missing under {LIDAR / 'kitti_hdl64e'}"
    return files


def semantic_pair() -> tuple[Path, Path]:
    bins = sorted((LIDAR / "semantickitti_hdl64e").glob("*.bin"))
    assert bins, f"SemanticKITTI fixture missing under {LIDAR / 'semantickitti_hdl64e'}"
    return bins[0], bins[0].with_suffix(".label")


def make_semantickitti(root: Path, test_scan: Path) -> Path:
    """SemanticKITTI layout under `root`: the labelled fixture scan as sequences 00 (train) and 08
    (validation), `test_scan` as sequence 11 (test, no labels). Returns the sequences folder."""
    scan, label = semantic_pair()
    base = root / "dataset" / "sequences"
    for seq in ("00", "08"):
        _put(scan, base / seq / "velodyne" / "000720.bin")
        _put(label, base / seq / "labels" / "000720.label")
    _put(test_scan, base / "11" / "velodyne" / "000000.bin")
    return base


def _expected_image(path: Path) -> np.ndarray:
    return scan_to_image(read_kitti_bin(path))


def _put(src: Path, dst: Path) -> Path:
    dst.parent.mkdir(parents=True, exist_ok=True)
    shutil.copy(src, dst)
    return dst


def make_kitti360(root: Path, seqs=(0, 3)) -> dict[tuple[int, int], Path]:
    """Fixture scans as frames of KITTI-360 sequences: 2 frames per sequence."""
    placed, files = {}, kitti_bins()
    for k, seq in enumerate(seqs):
        for j, frame in enumerate((0, 7)):
            d = root / "data_3d_raw" / f"2013_05_28_drive_{seq:04d}_sync" / "velodyne_points" / "data"
            placed[(seq, frame)] = _put(files[(2 * k + j) % len(files)], d / f"{frame:010d}.bin")
    return placed


@pytest.fixture(scope="module")
def kitti360_prepared(tmp_path_factory):
    root = tmp_path_factory.mktemp("kitti360_manual")
    placed = make_kitti360(root)
    out = tmp_path_factory.mktemp("tfds")
    counts, skipped = prepare_dataset("kitti360", root, out)
    return root, out, placed, counts, skipped


def test_kitti360_prepare_counts_and_stored_images_equal_the_projection(kitti360_prepared):
    root, out, placed, counts, skipped = kitti360_prepared
    assert counts == {"train": 2, "test": 2} and skipped == []
    for split, seq in (("train", 3), ("test", 0)):
        ds = tfds.data_source("kitti360", split=split, data_dir=str(out))
        assert len(ds) == 2
        for i, frame in enumerate((0, 7)):  # stored in (sequence, frame) order
            ex = ds[i]
            assert ex["image"].shape == (64, 1024, 2) and ex["image"].dtype == np.float32
            assert ex["sequence"].decode() == f"2013_05_28_drive_{seq:04d}_sync" and int(ex["frame"]) == frame
            path = placed[(seq, frame)]
            assert ex["path"].decode() == path.relative_to(root).as_posix()
            np.testing.assert_array_equal(ex["image"], _expected_image(path))


def test_prepared_dataset_feeds_the_training_pipeline(kitti360_prepared):
    _, out, placed, _, _ = kitti360_prepared
    src = TfdsSource("kitti360", out, "train")
    assert len(src) == 2 and src[1]["frame"] == 7 and src[1]["sequence"] == "2013_05_28_drive_0003_sync"
    it = make_train_iterator(src, batch_size=2, seed=0, crop_width=128, shard_index=0, shard_count=1, num_threads=1)
    batch = next(it)
    assert batch["image"].shape == (2, 64, 128, 2)
    valid = batch["image"][..., 0] > -1
    assert valid.mean() > 0.3  # real scans, not padding


def test_parallel_preparation_stores_the_same_examples(kitti360_prepared, tmp_path):
    root, out, _, _, _ = kitti360_prepared
    counts, _ = prepare_dataset("kitti360", root, tmp_path / "par", num_workers=2)
    assert counts == {"train": 2, "test": 2}
    for split in ("train", "test"):
        serial = tfds.data_source("kitti360", split=split, data_dir=str(out))
        parallel = tfds.data_source("kitti360", split=split, data_dir=str(tmp_path / "par"))
        for i in range(2):
            assert parallel[i]["path"] == serial[i]["path"]
            np.testing.assert_array_equal(parallel[i]["image"], serial[i]["image"])


def test_missing_manual_dir_says_what_to_download_and_where(tmp_path):
    with pytest.raises(ManualDownloadError) as err:
        prepare_dataset("kitti360", tmp_path / "not_there", tmp_path / "out")
    msg = str(err.value)
    assert str(tmp_path / "not_there") in msg
    assert "data_3d_raw/2013_05_28_drive_0000_sync/velodyne_points/data/0000000000.bin" in msg
    assert "cvlibs.net/datasets/kitti-360" in msg


def test_incomplete_manual_dir_names_the_empty_split(tmp_path):
    make_kitti360(tmp_path / "m", seqs=(3,))
    with pytest.raises(ManualDownloadError, match=r"\['test'\] would be empty"):
        prepare_dataset("kitti360", tmp_path / "m", tmp_path / "out")
    (tmp_path / "wrong").mkdir()
    (tmp_path / "wrong" / "readme.txt").write_text("x")
    with pytest.raises(ManualDownloadError, match="no data_3d_raw/ folder found"):
        prepare_dataset("kitti360", tmp_path / "wrong", tmp_path / "out")


def test_truncated_scan_stops_before_writing_or_is_skipped_and_reported(tmp_path):
    placed = make_kitti360(tmp_path / "m")
    bad = placed[(3, 7)]
    bad.write_bytes(bad.read_bytes()[:-10])
    with pytest.raises(BadScanError, match=r"0000000007\.bin.*multiple of 16"):
        prepare_dataset("kitti360", tmp_path / "m", tmp_path / "out")
    assert not list((tmp_path / "out").glob("kitti360/*/*/dataset_info.json"))
    counts, skipped = prepare_dataset("kitti360", tmp_path / "m", tmp_path / "out2", on_error="skip")
    assert counts == {"train": 1, "test": 2}
    assert len(skipped) == 1 and "0000000007.bin" in skipped[0]


def test_semantickitti_labels_follow_the_nearest_point_of_each_pixel(tmp_path):
    scan, label = semantic_pair()
    make_semantickitti(tmp_path / "m", kitti_bins()[0])  # test: a KITTI scan, no labels
    counts, _ = prepare_dataset("semantickitti", tmp_path / "m", tmp_path / "out")
    assert counts == {"train": 1, "validation": 1, "test": 1}

    ex = tfds.data_source("semantic_kitti", split="validation", data_dir=str(tmp_path / "out"))[0]
    img, lab = ex["image"], ex["label"]
    assert lab.shape == (64, 1024) and lab.dtype == np.int32 and bool(ex["has_label"])
    np.testing.assert_array_equal(img, _expected_image(scan))
    valid = img[..., 0] > -1
    assert (lab[~valid] == 0).all() and (lab[valid] > 0).mean() > 0.9

    # Independent check on a sample of pixels: the label of the nearest point in the pixel.
    pts = np.fromfile(scan, dtype=np.float32).reshape(-1, 4)
    raw = np.fromfile(label, dtype="<u4") & 0xFFFF
    rows, cols, keep = pixel_indices(pts)
    dist = np.linalg.norm(pts[:, :3].astype(np.float64), axis=1)
    vr, vc = np.nonzero(valid)
    pick = np.random.default_rng(0).choice(len(vr), 100, replace=False)
    for r, c in zip(vr[pick], vc[pick]):
        members = np.flatnonzero(keep & (rows == r) & (cols == c))
        assert lab[r, c] == raw[members[np.argmin(dist[members])]]

    test_ex = TfdsSource("semantickitti", tmp_path / "out", "test")[0]  # the prepare command's name works too
    assert not test_ex["has_label"] and test_ex["label"].shape == (64, 1024) and (test_ex["label"] == 0).all()


def test_semantickitti_label_file_of_the_wrong_length_is_named(tmp_path):
    base = make_semantickitti(tmp_path / "m", semantic_pair()[0])
    short = base / "08" / "labels" / "000720.label"
    short.write_bytes(short.read_bytes()[:-8])
    with pytest.raises(BadScanError, match=r"08/labels/000720\.label: label file has"):
        prepare_dataset("semantickitti", tmp_path / "m", tmp_path / "out")


def test_semantickitti_without_labels_folder_asks_for_the_labels_zip(tmp_path):
    scan, _ = semantic_pair()
    base = tmp_path / "m" / "dataset" / "sequences"
    for seq in ("00", "08", "11"):
        _put(scan, base / seq / "velodyne" / "000720.bin")
    with pytest.raises(ManualDownloadError, match="data_odometry_labels.zip"):
        prepare_dataset("semantickitti", tmp_path / "m", tmp_path / "out")


def test_kitti_raw_is_split_by_drive(tmp_path):
    files = kitti_bins()
    for j, drive in enumerate(("2011_09_26_drive_0001_sync", "2011_09_26_drive_0001_sync", "2011_09_30_drive_0028_sync")):
        d = tmp_path / "m" / drive[:10] / drive / "velodyne_points" / "data"
        _put(files[j], d / f"{j:010d}.bin")
    counts, _ = prepare_dataset("kitti_raw", tmp_path / "m", tmp_path / "out")
    assert counts == {"train": 2, "test": 1}
    test = TfdsSource("kitti_raw", tmp_path / "out", "test")[0]
    assert test["sequence"] == "2011_09_30_drive_0028_sync" and test["frame"] == 2

    shutil.rmtree(tmp_path / "m" / "2011_09_30")
    with pytest.raises(ManualDownloadError, match=r"\['test'\] would be empty") as err:
        prepare_dataset("kitti_raw", tmp_path / "m", tmp_path / "out_b")
    assert "2011_09_30_drive_0028_sync" in str(err.value)


def test_synlidar_layout_and_optional_labels(tmp_path):
    scan, label = semantic_pair()
    base = tmp_path / "m" / "SynLiDAR" / "sequences"
    _put(scan, base / "00" / "velodyne" / "000000.bin")
    _put(label, base / "00" / "labels" / "000000.label")
    _put(scan, base / "02" / "velodyne" / "000005.bin")  # no labels folder for 02
    counts, _ = prepare_dataset("synlidar", tmp_path / "m", tmp_path / "out")
    assert counts == {"train": 1, "test": 1}
    test = tfds.data_source("synlidar", split="test", data_dir=str(tmp_path / "out"))[0]
    train = tfds.data_source("synlidar", split="train", data_dir=str(tmp_path / "out"))[0]
    assert bool(test["has_label"]) and (test["label"] > 0).any()
    assert not bool(train["has_label"]) and (train["label"] == 0).all() and int(train["frame"]) == 5


def test_unprepared_dataset_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="lidarup_jax.data.prepare kitti360"):
        TfdsSource("kitti360", tmp_path / "empty", "train")


def test_builder_names_map_to_the_prepare_command_and_back():
    for cli, cls in datasets.BUILDERS.items():
        assert datasets.cli_name(cls.name) == cli and datasets.tfds_name(cli) == cls.name
    assert datasets.tfds_name("semantickitti/spherical_1024") == "semantic_kitti/spherical_1024"


def test_tfds_source_lives_beside_the_builders_only():
    assert issubclass(TfdsSource, sources.ScanSource)
    assert not hasattr(sources, "TfdsSource")  # the pre-layout alias is gone (issue 30)

"""Random-access sources and bad-data handling, on real KITTI scans (tests/fixtures/lidar)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from lidarup_jax.data import scan_source, scans, sources
from lidarup_jax.data.formats import read_kitti_bin, read_points
from lidarup_jax.data.scans import BadScanError, validate_points
from lidarup_jax.data.sources import BinDirectorySource, CachedSource, MixedSource, SyntheticSource
from lidarup_jax.data.synthetic import synthetic_scan
from lidarup_jax.geometry.projection import scan_to_image
from lidarup_jax.geometry.sensors import get_sensor
from lidarup_jax.model.config import ImageSpec

LIDAR = Path(__file__).resolve().parents[1] / "fixtures" / "lidar"


def kitti_bins() -> list[Path]:
    files = sorted((LIDAR / "kitti_hdl64e").glob("*.bin"))
    assert len(files) >= 2, f"real KITTI fixture scans missing under {LIDAR / 'kitti_hdl64e'}"
    return files


def _points(path: Path) -> np.ndarray:
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def _expected_image(path: Path, spec=ImageSpec()) -> np.ndarray:
    return scan_to_image(read_kitti_bin(path), spec)


def test_bin_directory_is_listed_recursively_in_path_order_and_projected(tmp_path):
    a, b = kitti_bins()[:2]
    (tmp_path / "s1").mkdir()
    (tmp_path / "s0").mkdir()
    shutil.copy(a, tmp_path / "s1" / "000000.bin")
    shutil.copy(b, tmp_path / "s0" / "000010.bin")
    shutil.copy(a, tmp_path / "s0" / "000002.bin")
    (tmp_path / "s0" / "notes.txt").write_text("not a scan")
    src = BinDirectorySource(tmp_path)
    rel = [p.relative_to(tmp_path).as_posix() for p in src.files]
    assert rel == ["s0/000002.bin", "s0/000010.bin", "s1/000000.bin"]
    item = src[1]
    assert item["image"].shape == (64, 1024, 2) and item["image"].dtype == np.float32
    np.testing.assert_array_equal(item["image"], _expected_image(b))
    assert item["path"] == str(tmp_path / "s0" / "000010.bin") and item["index"] == 1
    with pytest.raises(IndexError):
        src[3]


def test_truncated_files_fail_at_listing_or_are_left_out_and_counted(tmp_path):
    good = kitti_bins()[0]
    shutil.copy(good, tmp_path / "000000.bin")
    data = good.read_bytes()
    (tmp_path / "000001.bin").write_bytes(data[: len(data) - 6])  # a cut-off download
    (tmp_path / "000002.bin").write_bytes(b"")
    with pytest.raises(BadScanError, match=r"000001\.bin.*multiple of 16") as err:
        BinDirectorySource(tmp_path)
    assert "000002.bin" in str(err.value)  # every bad file is listed, not just the first
    src = BinDirectorySource(tmp_path, on_error="skip")
    assert len(src) == 1 and src.files[0].name == "000000.bin"
    stats = src.skip_stats()
    assert stats.skipped_at_listing == 2 and stats.by_reason == {"truncated": 1, "empty": 1}


def test_nan_points_raise_naming_the_file_or_are_substituted_in_skip_mode(tmp_path):
    a, b = kitti_bins()[:2]
    pts = _points(a).copy()
    pts[10, 0] = np.nan
    pts[20, 2] = np.inf
    pts.tofile(tmp_path / "000000.bin")
    shutil.copy(b, tmp_path / "000001.bin")
    with pytest.raises(BadScanError, match=r"000000\.bin: 2 of \d+ points have NaN"):
        BinDirectorySource(tmp_path)[0]
    src = BinDirectorySource(tmp_path, on_error="skip")
    item = src[0]
    assert item["index"] == 1
    np.testing.assert_array_equal(item["image"], _expected_image(b))
    assert src.skip_stats().by_reason == {"non-finite": 1} and src.skip_stats().substitutions == 1


def test_wrong_column_count_is_detected_even_when_the_size_looks_right(tmp_path):
    # A real nuScenes sweep (float32 x, y, z, intensity 0-255, ring: 20 bytes per point) has
    # 34,688 points, so its size is also a multiple of 16; read as KITTI (N, 4) records its
    # "reflectance" column holds coordinates and intensities.
    sweep = next((LIDAR / "nuscenes_hdl32e").glob("*.pcd.bin"))
    assert sweep.stat().st_size % 16 == 0
    shutil.copy(sweep, tmp_path / "sweep.bin")
    with pytest.raises(BadScanError, match=r"sweep\.bin: .*column layout") as err:
        BinDirectorySource(tmp_path)[0]
    assert err.value.reason == "columns"
    with pytest.raises(BadScanError, match="shape"):
        validate_points(_points(kitti_bins()[0])[:, :3], "xyz_only.npy")


def test_other_formats_are_read_by_pattern_with_their_sensor(tmp_path):
    sweep = next((LIDAR / "nuscenes_hdl32e").glob("*.pcd.bin"))
    shutil.copy(sweep, tmp_path / "a.pcd.bin")
    src = BinDirectorySource(tmp_path, get_sensor("hdl32e"), pattern="*.pcd.bin")
    item = src[0]
    assert item["image"].shape == (32, 1024, 2)
    np.testing.assert_array_equal(item["image"], scan_to_image(read_points(sweep), get_sensor("hdl32e")))


def test_cached_source_loads_each_item_once():
    class Counting(SyntheticSource):
        loads = 0

        def load(self, index):
            Counting.loads += 1
            return {"image": np.full((2, 4, 2), float(index), np.float32), "index": np.int64(index)}

    src = CachedSource(Counting(3, seed=0))
    first = [src[i]["image"] for i in (0, 1, 2, 1, 0, -1)]
    assert Counting.loads == 3
    assert [float(x[0, 0, 0]) for x in first] == [0, 1, 2, 1, 0, 2]


def test_a_scan_with_no_point_in_range_is_an_empty_scan(tmp_path):
    pts = _points(kitti_bins()[0]).copy()
    pts[:, :3] *= 500.0 / np.linalg.norm(pts[:, :3], axis=1, keepdims=True)  # everything at 500 m
    pts.tofile(tmp_path / "far.bin")
    with pytest.raises(BadScanError, match=r"far\.bin: no point lies within the valid depth range") as err:
        BinDirectorySource(tmp_path)[0]
    assert err.value.reason == "empty"


def test_missing_directory_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="not a directory"):
        BinDirectorySource(tmp_path / "nowhere")
    with pytest.raises(FileNotFoundError, match=r"no files matching '\*\.bin'"):
        BinDirectorySource(tmp_path)


def test_synthetic_source_is_deterministic_per_seed_and_index():
    src = SyntheticSource(4, seed=2)
    item = src[3]
    assert len(src) == 4 and item["index"] == 3
    want = scan_to_image(synthetic_scan(2 * SyntheticSource.SEED_STRIDE + 3, "hdl64e"), get_sensor("hdl64e"))
    np.testing.assert_array_equal(item["image"], want)
    np.testing.assert_array_equal(SyntheticSource(4, seed=2)[3]["image"], item["image"])
    assert not np.array_equal(SyntheticSource(4, seed=5)[3]["image"], item["image"])
    with pytest.raises(ValueError, match="num_scans"):
        SyntheticSource(0)


def test_mixed_source_repeats_parts_in_order():
    class Const(SyntheticSource):
        def __init__(self, n, value):
            super().__init__(n, seed=0)
            self.value = value

        def load(self, index):
            return {"image": np.full((2, 4, 2), self.value + index, np.float32), "index": np.int64(index)}

    mixed = MixedSource([(Const(2, 10.0), 3), (Const(3, 20.0), 1)])
    assert len(mixed) == 9
    values = [float(mixed[i]["image"][0, 0, 0]) for i in range(9)]
    assert values == [10, 11, 10, 11, 10, 11, 20, 21, 22]
    assert float(mixed[-1]["image"][0, 0, 0]) == 22 and float(mixed.try_get(4)["image"][0, 0, 0]) == 10
    with pytest.raises(IndexError):
        mixed[9]
    with pytest.raises(ValueError, match="repeats"):
        MixedSource([(Const(2, 0.0), 0)])


def test_bin_directory_subset_is_a_split(tmp_path):
    for f in kitti_bins()[:3]:
        shutil.copy(f, tmp_path / f.name)
    src = BinDirectorySource(tmp_path, ImageSpec(height=16, width=64))
    train, held = src.subset([0, 1]), src.subset([2])
    assert train.files == src.files[:2] and held.files == src.files[2:]
    np.testing.assert_array_equal(held[0]["image"], src[2]["image"])
    with pytest.raises(ValueError, match="no files"):
        src.subset([])


def test_source_from_explicit_files_keeps_their_order(tmp_path):
    files = kitti_bins()[:2][::-1]
    src = BinDirectorySource.from_files(files, ImageSpec(height=16, width=64))
    assert src.files == tuple(files)
    np.testing.assert_array_equal(src[0]["image"], BinDirectorySource(LIDAR / "kitti_hdl64e", ImageSpec(height=16, width=64))[1]["image"])
    with pytest.raises(FileNotFoundError, match="not a file"):
        BinDirectorySource.from_files([tmp_path / "missing.bin"])
    bad = tmp_path / "cut.bin"
    bad.write_bytes(files[0].read_bytes()[:100])  # not a whole number of points
    with pytest.raises(BadScanError):
        BinDirectorySource.from_files([bad])
    assert len(BinDirectorySource.from_files([bad, files[0]], on_error="skip")) == 1


def test_names_moved_out_of_sources_stay_importable_from_it():
    for name in ("BadScanError", "read_scan", "validate_points", "validate_image", "check_bin_file_size",
                 "list_scan_files"):
        assert getattr(sources, name) is getattr(scans, name)
    assert sources.ScanSource is scan_source.ScanSource and sources.SkipStats is scan_source.SkipStats

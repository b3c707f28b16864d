"""LAS/LAZ out (`lidarup_jax.data.las`): round trips of a real KITTI scan, merged scans with poses,
bad input."""

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("laspy")

from lidarup_jax.data.formats import read_points  # noqa: E402
from lidarup_jax.data.las import LasError, read_las, write_las, write_las_merged  # noqa: E402

KITTI = Path(__file__).parent.parent / "fixtures" / "lidar" / "kitti_hdl64e"


@pytest.fixture(scope="module")
def scan():
    return read_points(KITTI / "odometry00_000000.bin")


@pytest.mark.parametrize("ext", ["las", "laz"])
def test_real_scan_round_trips_with_generated_and_uncertainty(tmp_path, scan, ext):
    if ext == "laz":
        pytest.importorskip("lazrs")
    rng = np.random.default_rng(0)
    gen = rng.random(scan.shape[0]) < 0.3
    unc = np.where(gen, rng.random(scan.shape[0]), 0.0).astype(np.float32)
    path = write_las(tmp_path / f"scan.{ext}", scan, extra_fields={"generated": gen, "uncertainty": unc},
                     gps_time=1355263594.25)
    pts, fields = read_las(path)
    assert pts.shape == scan.shape and pts.dtype == np.float32
    # 0.1 mm quantum (half of it at most) plus float32 rounding of coordinates up to 80 m
    assert np.abs(pts[:, :3] - scan[:, :3]).max() <= 0.5e-4 + 8e-6
    assert np.abs(pts[:, 3] - scan[:, 3]).max() <= 0.5 / 65535 + 1e-7
    assert fields["generated"].dtype == np.uint8
    np.testing.assert_array_equal(fields["generated"].astype(bool), gen)
    np.testing.assert_array_equal(fields["uncertainty"], unc)
    np.testing.assert_array_equal(fields["gps_time"], 1355263594.25)
    if ext == "laz":
        plain = write_las(tmp_path / "same.las", scan)
        assert path.stat().st_size < 0.5 * plain.stat().st_size  # compressed


def test_merged_scans_are_moved_by_their_poses(tmp_path, scan):
    a, b = scan[:1000], scan[1000:1500]
    yaw = np.deg2rad(90.0)
    pose_b = np.eye(4)
    pose_b[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    pose_b[:3, 3] = [10.0, -5.0, 0.5]
    flags = [{"generated": np.zeros(1000, np.uint8)}, {"generated": np.ones(500, np.uint8)}]
    path = write_las_merged(tmp_path / "map.las", [a, b], [np.eye(4), pose_b], extra_fields=flags,
                            timestamps=[100.0, 100.1])
    pts, fields = read_las(path)
    assert pts.shape == (1500, 4)
    np.testing.assert_array_equal(fields["scan_index"], np.repeat([0, 1], [1000, 500]))
    np.testing.assert_array_equal(fields["generated"], np.repeat([0, 1], [1000, 500]))
    np.testing.assert_allclose(fields["gps_time"], np.repeat([100.0, 100.1], [1000, 500]))
    np.testing.assert_allclose(pts[:1000, :3], a[:, :3], atol=1e-4)
    expected = np.stack([10.0 - b[:, 1], -5.0 + b[:, 0], 0.5 + b[:, 2]], axis=1)
    np.testing.assert_allclose(pts[1000:, :3], expected, atol=1e-4)
    with pytest.raises(LasError, match="1 poses for 2 scans"):
        write_las_merged(tmp_path / "x.las", [a, b], [np.eye(4)])
    with pytest.raises(LasError, match="scan 1 has extra fields"):
        write_las_merged(tmp_path / "x.las", [a, b], extra_fields=[flags[0], {}])


def test_bad_input_names_the_problem_and_writes_nothing(tmp_path, scan):
    bad = scan.copy()
    bad[3, 0] = np.nan
    with pytest.raises(LasError, match="bad.las: points hold NaN"):
        write_las(tmp_path / "bad.las", bad)
    with pytest.raises(LasError, match="extra field 'generated' has shape"):
        write_las(tmp_path / "bad.las", scan, extra_fields={"generated": np.zeros(3)})
    with pytest.raises(LasError, match="clashes"):
        write_las(tmp_path / "bad.las", scan, extra_fields={"intensity": np.zeros(scan.shape[0])})
    with pytest.raises(LasError, match="does not exist"):
        write_las(tmp_path / "no" / "such.las", scan)
    assert list(tmp_path.iterdir()) == []  # not even a temporary file
    (tmp_path / "junk.las").write_bytes(b"LASF but not really")
    with pytest.raises(LasError, match="junk.las: not a readable LAS/LAZ file"):
        read_las(tmp_path / "junk.las")

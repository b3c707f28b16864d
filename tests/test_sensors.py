"""Sensor presets against real scans: HDL-64E (KITTI), HDL-32E (nuScenes), Ouster OS1-128."""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax import projection as P
from lidarup_jax import sensors as S
from lidarup_jax.config import ImageSpec

LIDAR = Path(__file__).parent / "fixtures" / "lidar"
NUSCENES = next((LIDAR / "nuscenes_hdl32e").glob("*.pcd.bin"))
OUSTER = next((LIDAR / "ouster").glob("*.npz"))
KITTI = LIDAR / "kitti_hdl64e" / "odometry00_000000.bin"


@pytest.fixture(scope="module")
def nuscenes():
    raw = np.fromfile(NUSCENES, dtype=np.float32).reshape(-1, 5)
    points = np.concatenate([raw[:, :3], raw[:, 3:4] / 255.0], axis=1)
    return points, raw[:, 4].astype(int)


@pytest.fixture(scope="module")
def ouster():
    with np.load(OUSTER) as z:
        return {k: z[k] for k in z.files}


def test_presets_and_unknown_name():
    for name in S.SENSOR_NAMES:
        sensor = S.get_sensor(name)
        assert sensor.name == name and sensor.beams == sensor.image_spec.height
        lo, hi = sensor.range_limits
        assert 0 < lo < hi
        hash(sensor)  # usable as a static jit argument
        edges = P.row_edges_deg(sensor)
        assert np.all(np.diff(edges) < 0)
    assert S.get_sensor().name == S.DEFAULT_SENSOR == "hdl64e"
    assert S.get_sensor("HDL-32E").name == "hdl32e"
    with pytest.raises(ValueError, match="unknown sensor 'hdl128'.*hdl64e.*os1-128"):
        S.get_sensor("hdl128")


def test_hdl64e_is_r2dm_geometry_and_projects_kitti_identically():
    sensor = S.get_sensor("hdl64e")
    assert sensor.image_spec == ImageSpec()
    assert sensor.beam_elevations_deg is None
    pts = np.fromfile(KITTI, dtype=np.float32).reshape(-1, 4)
    np.testing.assert_array_equal(P.scan_to_image(pts, sensor), P.scan_to_image(pts, ImageSpec()))
    np.testing.assert_array_equal(P.ray_angles(sensor), P.ray_angles(ImageSpec()))


def test_hdl32e_ring_order_found_from_data(nuscenes):
    points, ring = nuscenes
    d = np.linalg.norm(points[:, :3], axis=1)
    elev = np.degrees(np.arcsin(points[:, 2] / np.maximum(d, 1e-9)))
    kept = d >= 1.45
    medians = np.array([np.median(elev[kept & (ring == k)]) for k in range(32)])
    assert np.all(np.diff(medians) > 0)  # ring 0 is the lowest beam -> row = 31 - ring
    # the preset's table is the sensor's: compare with rings seen beyond 20 m (little parallax)
    table = S.get_sensor("hdl32e").elevation_table_deg()[::-1]  # ring order
    far = [k for k in range(32) if np.count_nonzero((d > 20) & (ring == k)) >= 50]
    assert len(far) >= 10
    far_medians = [np.median(elev[(d > 20) & (ring == k)]) for k in far]
    np.testing.assert_allclose(far_medians, table[far], atol=0.05)


def test_hdl32e_rows_equal_rings(nuscenes):
    points, ring = nuscenes
    sensor = S.get_sensor("hdl32e")
    rows, _, keep = P.pixel_indices(points, sensor)
    d = np.linalg.norm(points[:, :3].astype(np.float64), axis=1)
    agree = rows == 31 - ring
    overall = agree[keep].mean()
    far = keep & (d >= 10.0)
    print(f"HDL-32E: row == 31 - ring for {overall:.4f} of {keep.sum()} kept points, "
          f"{agree[far].mean():.4f} of {far.sum()} beyond 10 m")
    # The sweep is ego-motion compensated (the acquisition origin moves ~0.33 m during the
    # sweep), so close points can be one beam off; beyond 10 m the parallax is below half a beam.
    assert agree[far].mean() >= 0.99
    assert np.all(d[keep & ~agree] < 10.0)  # every disagreement is a close point


def test_os1_128_rows_are_beams(ouster):
    sensor = S.get_sensor("os1-128")
    np.testing.assert_allclose(sensor.elevation_table_deg(), ouster["beam_altitude_angles"])
    np.testing.assert_allclose(S.OS1_128_BEAM_AZIMUTHS_DEG, ouster["beam_azimuth_angles"])
    valid = ouster["range_mm"] > 0
    beam, col = np.nonzero(valid)
    points = np.concatenate([ouster["xyz"][valid], ouster["reflectivity"][valid][:, None] / 255.0], axis=1)
    rows, cols, keep = P.pixel_indices(points, sensor)
    frac = (rows[keep] == beam[keep]).mean()
    print(f"OS1-128: {frac:.4f} of {keep.sum()} kept points land in their own beam's row")
    assert keep.mean() > 0.99 and frac >= 0.99
    # Ouster's destaggered columns sit ~12 columns (4.2 deg) from ours: one constant shift, up to
    # the column edge (Ouster's column azimuth falls near one of our cell edges)
    shift = np.mod(cols[keep] - col[keep], 1024)
    counts = np.bincount(shift, minlength=1024)
    top2 = np.sort(np.argsort(counts)[-2:])
    assert top2[1] - top2[0] == 1 and counts[top2].sum() >= 0.99 * shift.size
    # the 36.18 mm optical-centre offset is what makes the rows right
    no_origin = dataclasses.replace(sensor, origin_m=(0.0, 0.0, 0.0))
    rows0, _, keep0 = P.pixel_indices(points, no_origin)
    assert (rows0[keep0] == beam[keep0]).mean() < 0.9


def test_ouster_round_trip_with_origin(ouster):
    sensor = S.get_sensor("os1-128")
    valid = ouster["range_mm"] > 0
    points = np.concatenate([ouster["xyz"][valid], ouster["reflectivity"][valid][:, None] / 255.0], axis=1)
    img = P.scan_to_image(points, sensor)
    index = P.point_index_image(points, sensor)
    rec = P.image_to_points(img, sensor)
    orig = points[index[index >= 0]]
    d0 = np.linalg.norm(orig[:, :3] - np.array(sensor.origin_m), axis=1)
    d1 = np.linalg.norm(rec[:, :3] - np.array(sensor.origin_m), axis=1)
    assert np.max(np.abs(d1 - d0) / d0) < 1e-5
    # points come back within one angular cell of where they were
    assert np.percentile(np.linalg.norm(rec[:, :3] - orig[:, :3], axis=1) / d0, 99) < np.deg2rad(0.6)


def test_staggered_layout_with_azimuth_offsets():
    sensor = S.Sensor.from_beam_table("toy", [2.0, 0.0, -2.0], width=36, azimuths_deg=[3.0, 0.0, -3.0])
    table = P.azimuth_table_deg(sensor)
    for row, elev in enumerate([2.0, 0.0, -2.0]):
        az = table[5] + sensor.beam_azimuths_deg[row] - 1e-6
        e, a = np.deg2rad(elev), np.deg2rad(az)
        p = np.array([[10 * np.cos(e) * np.cos(a), 10 * np.cos(e) * np.sin(a), 10 * np.sin(e), 0.5]])
        rows, cols, _ = P.pixel_indices(p, sensor)
        assert (rows[0], cols[0]) == (row, 5)
        img = P.scan_to_image(p, sensor)
        np.testing.assert_allclose(P.image_to_points(img, sensor)[0, :3], p[0, :3], atol=1e-3)
    angles = P.ray_angles(sensor)
    np.testing.assert_allclose(np.degrees(angles[:, 5, 1]), table[5] + np.array([3.0, 0.0, -3.0]), atol=1e-4)


def test_from_beam_table_sorts_and_validates():
    s = S.Sensor.from_beam_table("x", [-1.0, 1.0, 0.0], azimuths_deg=[0.1, 0.3, 0.2], width=64)
    assert s.image_spec.beam_elevations_deg == (1.0, 0.0, -1.0)
    assert s.beam_azimuths_deg == (0.3, 0.2, 0.1)
    assert s.image_spec.elevation_top_deg == pytest.approx(1.5)
    with pytest.raises(ValueError, match="repeated"):
        S.Sensor.from_beam_table("x", [1.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="azimuths_deg"):
        S.Sensor.from_beam_table("x", [1.0, 0.0], azimuths_deg=[0.0])
    with pytest.raises(ValueError, match="beam_azimuths_deg"):
        S.Sensor("x", ImageSpec(height=4, width=8), 1.7, 0.2, beam_azimuths_deg=(0.0,))


@pytest.mark.parametrize("name", ["hdl64e", "os1-128", "hdl32e"])
@pytest.mark.parametrize("r", [2, 4])
def test_sparse_sensor_matches_thinned_rows(name, r):
    sensor = S.get_sensor(name)
    rng = np.random.default_rng(r)
    n = 3000
    edges = P.row_edges_deg(sensor)
    e = np.deg2rad(rng.uniform(edges[-1] + 0.01, edges[0] - 0.01, n))
    a = rng.uniform(-np.pi, np.pi, n)
    d = rng.uniform(2.0, 70.0, n)
    pts = np.stack([d * np.cos(e) * np.cos(a), d * np.cos(e) * np.sin(a), d * np.sin(e), rng.uniform(0, 1, n)], 1)
    pts[:, :3] += np.array(sensor.origin_m)
    dense = P.scan_to_image(pts, sensor)
    sparse_img = S.thin_to_sparse(dense, r)
    sparse = S.sparse_sensor(sensor, r)
    assert sparse_img.shape == (-(-sensor.beams // r), dense.shape[1], 2)
    assert sparse.beams == sparse_img.shape[0] and sparse.image_spec == S.sparse_spec(sensor, r)
    np.testing.assert_allclose(P.ray_angles(sparse), P.ray_angles(sensor)[::r], atol=1e-6)
    # the sparse geometry turns the kept rows back into the same points as the dense one
    kept = P.keep_rows(dense, r)
    np.testing.assert_allclose(P.image_to_points(sparse_img, sparse), P.image_to_points(kept, sensor), atol=1e-4)


def test_sparse_spec_linear_and_per_beam():
    spec = S.sparse_spec("hdl64e", 4)
    assert spec.beam_elevations_deg is None and spec.height == 16
    odd = S.sparse_spec(ImageSpec(height=6, width=8), 4)  # 6 rows, ratio 4: rows 0 and 4
    np.testing.assert_allclose(odd.beam_elevations_deg, P.elevation_table_deg(ImageSpec(height=6, width=8))[::4])
    assert S.sparse_spec("vlp16", 1) == S.get_sensor("vlp16").image_spec
    with pytest.raises(ValueError, match="integer >= 1"):
        S.sparse_spec("vlp16", 0)
    img = jnp.zeros((2, 64, 32, 2))
    assert jax.jit(lambda x: S.thin_to_sparse(x, 4))(img).shape == (2, 16, 32, 2)

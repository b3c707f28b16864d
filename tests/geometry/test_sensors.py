"""Sensor presets against real scans: HDL-64E (KITTI), HDL-32E (nuScenes), Ouster OS1-128."""

import dataclasses
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax.geometry import projection as P
from lidarup_jax.geometry import sensors as S
from lidarup_jax.model.config import ImageSpec

LIDAR = Path(__file__).resolve().parents[1] / "fixtures" / "lidar"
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
    with pytest.raises(ValueError, match="positive integer"):
        S.sparse_spec("vlp16", 0)
    img = jnp.zeros((2, 64, 32, 2))
    assert jax.jit(lambda x: S.thin_to_sparse(x, 4))(img).shape == (2, 16, 32, 2)


# ------------------------------------------------------------------ VLP-32C, OS0/OS2, metadata

CADC = LIDAR / "cadc_vlp32c" / "linassign_0000000000.bin"
NCLT = LIDAR / "nclt_hdl32e" / "scancontext_nclt_1326652795280148.bin"
OUSTER_JSON = LIDAR / "ouster" / "OS-1-128_v2.3.0_1024x10.json"


def _far(points, origin=(0.0, 0.0, 0.0), metres=10.0):
    return np.linalg.norm(points[:, :3] - np.asarray(origin), axis=1) > metres


def test_vlp32c_preset_fits_the_cadc_scan():
    """CADC (VLP-32C) carries no ring index: every point beyond 10 m must sit within 0.1 deg of
    one beam of the table (the closest beams are 0.333 deg apart), nearly every beam must be hit,
    and the HDL-32E table (same beam count) must not fit."""
    pts = np.fromfile(CADC, dtype=np.float32).reshape(-1, 4)
    far = _far(pts)
    r = np.linalg.norm(pts[far, :3], axis=1)
    elev = np.degrees(np.arcsin(pts[far, 2] / r))

    def fit(sensor):
        table = np.asarray(sensor.beam_elevations_deg)
        dist = np.abs(elev[:, None] - table[None])
        return (dist.min(axis=1) < 0.1).mean(), np.unique(dist.argmin(axis=1)).size

    share, beams = fit(S.get_sensor("vlp32c"))
    assert far.sum() > 30000 and share >= 0.99 and beams >= 30
    rows, _, keep = P.pixel_indices(pts[far], S.get_sensor("vlp32c"))
    assert keep.mean() >= 0.99  # inside the table's elevation span and range limits
    wrong, _ = fit(S.get_sensor("hdl32e"))
    assert wrong < 0.5


def test_vlp32c_table_equals_velodyne_decoders_calibration():
    pytest.importorskip("velodyne_decoder")
    import importlib.resources
    import re

    text = (importlib.resources.files("velodyne_decoder") / "calibrations" / "VLP-32C.yml").read_text()
    vert = sorted((np.degrees(float(v)) for v in re.findall(r"vert_correction:\s*([-0-9.eE]+)", text)), reverse=True)
    np.testing.assert_allclose(S.VLP32C_BEAM_ELEVATIONS_DEG, vert, atol=1e-3)


def test_hdl32e_preset_fits_nclt_laser_ids():
    """NCLT stores uint16 x, y, z (* 0.005 - 100 m), uint8 intensity, uint8 laser id (firing
    order: even ids -30.67 + 4/3 k, odd ids -9.33 + 4/3 k). Its points sit 1.05 m above the
    optical centre's frame (measured: 100 % agreement from 1.0 to 1.1 m, < 92 % outside), so
    the sensor's origin is (0, 0, -1.05)."""
    raw = np.fromfile(NCLT, dtype=np.dtype([("x", "<u2"), ("y", "<u2"), ("z", "<u2"), ("i", "u1"), ("l", "u1")]))
    xyz = np.stack([raw["x"], raw["y"], raw["z"]], axis=1) * 0.005 - 100.0
    pts = np.concatenate([xyz, raw["i"][:, None] / 255.0], axis=1).astype(np.float32)
    laser = raw["l"].astype(int)
    elev = np.where(laser % 2 == 0, -30.67, -9.33) + (laser // 2) * 4.0 / 3.0
    sensor = dataclasses.replace(S.get_sensor("hdl32e"), origin_m=(0.0, 0.0, -1.05))
    own_row = np.abs(np.asarray(sensor.beam_elevations_deg)[None] - elev[:, None]).argmin(axis=1)
    far = _far(pts, sensor.origin_m)
    rows, _, keep = P.pixel_indices(pts, sensor)
    assert far.sum() > 15000
    assert np.mean(keep[far] & (rows[far] == own_row[far])) >= 0.99
    # without the origin shift the same table puts far fewer points into their own row
    rows0, _, keep0 = P.pixel_indices(pts, S.get_sensor("hdl32e"))
    assert np.mean(keep0[far] & (rows0[far] == own_row[far])) < 0.9


@pytest.mark.parametrize("family,fov", [("os0", 90.0), ("os2", 22.5)])
@pytest.mark.parametrize("beams", [32, 64, 128])
def test_ouster_nominal_presets_span_the_datasheet_fov(family, fov, beams):
    s = S.get_sensor(f"{family}-{beams}")
    table = np.asarray(s.beam_elevations_deg)
    assert s.beams == beams and s.name == f"{family}-{beams}"
    np.testing.assert_allclose([table[0], table[-1]], [fov / 2, -fov / 2], atol=1e-9)
    np.testing.assert_allclose(np.diff(table), -fov / (beams - 1), atol=1e-9)
    assert s.origin_m == (0.0, 0.0, 0.03618)
    assert S.get_sensor(f"OS-{family[-1]}-{beams}") is s


def test_sensor_from_ouster_metadata_reads_the_units_beams(tmp_path, ouster):
    s = S.sensor_from_ouster_metadata(OUSTER_JSON)
    assert (s.name, s.beams, s.image_spec.width) == ("os-1-128", 128, 1024)
    np.testing.assert_allclose(s.beam_elevations_deg, ouster["beam_altitude_angles"], atol=1e-9)
    np.testing.assert_allclose(s.origin_m, (0.0, 0.0, 0.03618), atol=1e-12)
    assert s.beam_azimuths_deg is None  # destaggered: points are projected by their true azimuth
    assert S.sensor_from_ouster_metadata(OUSTER_JSON.read_text()).image_spec == s.image_spec
    # the nested (firmware 3.x) layout gives the same sensor
    import json

    flat = json.loads(OUSTER_JSON.read_text())
    nested = {"beam_intrinsics": {k: flat[k] for k in ("beam_altitude_angles", "beam_azimuth_angles",
                                                       "lidar_origin_to_beam_origin_mm")},
              "lidar_data_format": flat["data_format"], "sensor_info": {"prod_line": flat["prod_line"]},
              "lidar_to_sensor_transform": flat["lidar_to_sensor_transform"]}
    assert S.sensor_from_ouster_metadata(nested).image_spec == s.image_spec
    bad = dict(flat, data_format=dict(flat["data_format"], pixels_per_column=64))
    with pytest.raises(ValueError, match="128 beam_altitude_angles but pixels_per_column = 64"):
        S.sensor_from_ouster_metadata(bad)
    with pytest.raises(ValueError, match="no beam_altitude_angles"):
        S.sensor_from_ouster_metadata({"prod_line": "OS-1-64"})
    (tmp_path / "x.json").write_text("not json")
    with pytest.raises(ValueError, match="x.json: not JSON"):
        S.sensor_from_ouster_metadata(tmp_path / "x.json")

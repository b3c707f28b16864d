"""Point clouds in, point clouds out (`lidarup_jax.cloud`): geometry planning, per-scan numerics,
and `upsample_points` / `upsample_clouds` on real scans with a 64x64 micro model."""

from pathlib import Path

import jax
import numpy as np
import pytest

from helpers import micro_cli_params
from lidarup_jax import cloud
from lidarup_jax.apps import cli
from lidarup_jax.cloud import GeometryError
from lidarup_jax.model.config import ImageSpec
from lidarup_jax.model.denoiser import init_params
from lidarup_jax.data.formats import read_fields, read_points
from lidarup_jax.geometry.projection import elevation_table_deg
from lidarup_jax.geometry.sensors import get_sensor, sparse_sensor

FIXTURES = Path(__file__).parent / "fixtures" / "lidar"
KITTI = sorted((FIXTURES / "kitti_hdl64e").glob("*.bin"))
NUSCENES = next((FIXTURES / "nuscenes_hdl32e").glob("*.pcd.bin"))


@pytest.fixture(scope="module")
def params():
    return micro_cli_params("micro-cloud")


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory, params):
    from lidarup_jax.model.checkpoint import save_checkpoint

    path = tmp_path_factory.mktemp("ckpt") / "micro"
    save_checkpoint(path, params, step=1, extra={"note": "random test weights"})
    return path


# ------------------------------------------------------------------------------ geometry


def test_dense_grid_interleaves_the_real_beams():
    s = get_sensor("hdl32e")
    for r in (2, 3):
        d = cloud.dense_sensor(s, r)
        table, beams = elevation_table_deg(d), elevation_table_deg(s)
        assert d.image_spec.height == 32 * r
        np.testing.assert_allclose(table[::r], beams, atol=1e-12)
        # rows between two beams lie strictly between them, evenly spaced
        assert np.all(np.diff(table) < 0)
        np.testing.assert_allclose(np.diff(table), (beams[1] - beams[0]) / r, atol=1e-9)
        # the inverse of sensors.sparse_sensor
        np.testing.assert_allclose(elevation_table_deg(sparse_sensor(d, r)), beams, atol=1e-12)
    lin = get_sensor("hdl64e")
    d = cloud.dense_sensor(lin, 2)
    np.testing.assert_allclose(elevation_table_deg(d)[::2], elevation_table_deg(lin), atol=1e-12)


def test_plan_geometry_auto_mode_and_ratio(ckpt):
    from lidarup_jax.model.checkpoint import restore_params

    config = restore_params(ckpt).config
    g = cloud.plan_geometry(config, get_sensor("hdl32e"))
    assert (g.mode, g.ratio, g.height) == ("sparse", 2, 64)
    assert g.dense.image_spec.width == 64  # columns come from the model
    g = cloud.plan_geometry(config, get_sensor("vlp16"))
    assert (g.mode, g.ratio) == ("sparse", 4)
    g = cloud.plan_geometry(config, get_sensor("hdl64e"))
    assert (g.mode, g.ratio) == ("thin", config.eval_ratio)
    with pytest.raises(GeometryError, match="--ratio 2"):
        cloud.plan_geometry(config, get_sensor("hdl32e"), "sparse", 4)
    with pytest.raises(GeometryError, match="--mode sparse --ratio 2"):
        cloud.plan_geometry(config, get_sensor("hdl32e"), "thin", 2)


def test_model_coords_replaced_only_for_a_foreign_grid(ckpt):
    from lidarup_jax.model.checkpoint import restore_params
    from lidarup_jax.geometry.projection import ray_angles

    params = restore_params(ckpt)
    same = cloud.plan_geometry(params.config, get_sensor("hdl64e"))
    coords, replaced = cloud.model_coords(params, same.dense)
    assert not replaced and coords is params.coords
    other = cloud.plan_geometry(params.config, get_sensor("hdl32e"))
    coords, replaced = cloud.model_coords(params, other.dense)
    assert replaced
    np.testing.assert_allclose(np.asarray(coords), ray_angles(other.dense))
    assert params.replace(coords=coords).config == params.config


def test_aggregate_samples_majority_mean_and_std():
    from lidarup_jax.geometry.projection import normalize

    spec = ImageSpec(height=1, width=3)
    depth = np.array([[[10.0, 5.0, 7.0]], [[12.0, 0.0, 0.0]], [[0.0, 0.0, 9.0]]])  # 3 samples, 0 = no return
    samples = normalize(depth, np.full_like(depth, 0.5), spec)
    d, r, valid, std = cloud.aggregate_samples(samples, spec)
    assert valid.tolist() == [[True, False, True]]  # pixel 1 has a return in only 1 of 3 samples
    np.testing.assert_allclose(d[0, [0, 2]], [11.0, 8.0], rtol=1e-5)
    np.testing.assert_allclose(std[0, [0, 2]], [1.0, 1.0], rtol=1e-4)
    np.testing.assert_allclose(r[0, [0, 2]], 0.5, atol=1e-6)
    assert d[0, 1] == 0 and std[0, 1] == 0


# ------------------------------------------------------------------------------ upsample_points


def test_upsample_points_sparse_keeps_every_point_and_flags_generated(params):
    pts = read_points(NUSCENES)
    out = cloud.upsample_points(params, pts, sensor="hdl32e", steps=2, samples=2)
    n = pts.shape[0]
    assert out.num_input == n
    np.testing.assert_array_equal(out.points[:n], pts[:, :4])
    assert not out.generated[:n].any() and out.generated[n:].all() and out.num_generated > 0
    assert out.points.dtype == np.float32 and out.points.shape[1] == 4
    assert np.all(out.uncertainty[:n] == 0) and np.all(out.uncertainty[n:] >= 0)
    assert np.isfinite(out.points).all()


def test_results_do_not_depend_on_batching(params):
    """Scan i of a run gets the same cloud alone (index=i) as inside a batch of 2: the same noise, so
    the same points up to float32 rounding (XLA compiles each batch shape on its own)."""
    scans = [read_points(p) for p in KITTI[:2]]
    geom = cloud.plan_geometry(params.config, get_sensor("hdl64e"), "thin", 4)
    p, _ = cloud.prepare_model(params, geom)
    key = jax.random.key(3)
    both = cloud.upsample_clouds(p, scans, geom, steps=2, keys=cloud.scan_keys(key, [0, 1]))
    for i, scan in enumerate(scans):
        alone = cloud.upsample_points(params, scan, sensor="hdl64e", mode="thin", ratio=4, steps=2, key=key, index=i)
        assert alone.points.shape == both[i].points.shape
        np.testing.assert_array_equal(alone.generated, both[i].generated)
        np.testing.assert_allclose(alone.points, both[i].points, rtol=1e-5, atol=1e-5)
    assert not np.array_equal(both[0].depth_m, both[1].depth_m)


def test_upsample_points_bad_input(params):
    with pytest.raises(GeometryError, match="--ratio 2"):
        cloud.upsample_points(params, read_points(NUSCENES), sensor="hdl32e", mode="sparse", ratio=4, steps=2)
    bad = read_points(NUSCENES).copy()
    bad[3, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        cloud.upsample_points(params, bad, sensor="hdl32e", steps=2)
    with pytest.raises(ValueError, match="samples"):
        cloud.upsample_points(params, read_points(NUSCENES), sensor="hdl32e", steps=2, samples=0)


def test_cli_output_does_not_depend_on_batch_size(ckpt, tmp_path, monkeypatch):
    monkeypatch.setenv("LIDARUP_COMPILE_CACHE", "off")
    outs = {}
    for batch in ("1", "2"):
        out = tmp_path / f"b{batch}"
        rc = cli.main(["upsample", *map(str, KITTI[:2]), "-o", str(out), "--checkpoint", str(ckpt), "--mode", "thin",
                       "--ratio", "4", "--steps", "2", "--batch-size", batch, "--format", "ply", "--quiet"])
        assert rc == 0
        outs[batch] = {p.name: read_fields(p) for p in sorted(out.glob("*.ply"))}
    assert sorted(outs["1"]) == sorted(outs["2"]) and len(outs["1"]) == 2
    for name, fields in outs["1"].items():
        for field, values in fields.items():  # same noise per file; float32 rounding of the batch shape only
            np.testing.assert_allclose(values, outs["2"][name][field], rtol=1e-5, atol=1e-5, err_msg=f"{name}:{field}")


def test_prepare_scan_with_given_rows_matches_elevation_rows(params):
    """Beam rows given per point (a ring field) reproduce the elevation projection when they agree
    with it, in both modes; rows that disagree move the points."""
    from lidarup_jax.geometry.projection import pixel_indices

    pts = read_points(KITTI[0])
    d = np.linalg.norm(pts[:, :3], axis=1)
    for mode, sensor in (("thin", "hdl64e"), ("sparse", "hdl32e")):
        geom = cloud.plan_geometry(params.config, get_sensor(sensor), mode)
        grid = geom.dense if mode == "thin" else geom.input
        rows, _, keep = pixel_indices(pts, grid)
        sub = pts[keep & (d > 2.0) & (d < 70.0)]
        rows = pixel_indices(sub, grid)[0]
        a, b = cloud.prepare_scan(sub, geom), cloud.prepare_scan(sub, geom, rows=rows)
        np.testing.assert_array_equal(a.sparse, b.sparse)
        np.testing.assert_array_equal(a.kept, b.kept)
        moved = cloud.prepare_scan(sub, geom, rows=np.zeros_like(rows))
        assert not np.array_equal(moved.sparse, a.sparse)
    with pytest.raises(ValueError, match="rows must"):
        cloud.prepare_scan(sub, geom, rows=rows[:-1])


def test_regression_model_in_a_batch_and_at_x2():
    """The one-pass model through `upsample_clouds`: a batch of 2 gives each scan what it gets alone
    (it once indexed the batch as samples), and sparse x2 (HDL-32E) works (its settings once
    carried the x4 row offsets); the untrained model's generated rows are `fill`'s."""
    from lidarup_jax.regression import regression_config

    base = micro_cli_params("micro-regress").config
    params = init_params(regression_config(base), jax.random.key(0))
    scans = [read_points(p) for p in KITTI[:2]]
    geom = cloud.plan_geometry(params.config, get_sensor("hdl64e"), "thin", 4)
    both = cloud.upsample_clouds(params, scans, geom, pad_to=3)
    for i, scan in enumerate(scans):
        alone = cloud.upsample_clouds(params, [scan], geom)[0]
        np.testing.assert_array_equal(alone.generated, both[i].generated)
        np.testing.assert_allclose(alone.points, both[i].points, rtol=1e-5, atol=1e-5)
    assert both[0].points.shape != both[1].points.shape
    geom2 = cloud.plan_geometry(params.config, get_sensor("hdl32e"), "auto", None)
    assert geom2.ratio == 2
    up = cloud.upsample_clouds(params, [read_points(NUSCENES)], geom2)[0]
    assert up.num_generated > 0 and up.points.shape[0] == up.num_generated + read_points(NUSCENES).shape[0]


# ------------------------------------------------------------------------------ scans too empty to upsample


def _points_on_rows(pts, grid, r, offset):
    """The points of ``pts`` whose pixel on ``grid`` lies on a row ``offset`` modulo ``r``."""
    from lidarup_jax.geometry.projection import pixel_indices

    rows, _, keep = pixel_indices(pts, grid)
    return pts[keep & (rows % r == offset)]


def test_scans_without_returns_on_the_kept_rows_are_refused(params):
    """A real scan whose points lie on rows 2, 6, 10, ... only (none on the kept rows 0, 4, 8, ...)
    and a 10-point scan are refused with EmptyScanError instead of becoming an invented scene; a
    whole scan passes, and the rule is an argument."""
    full = read_points(KITTI[0])
    geom = cloud.plan_geometry(params.config, get_sensor("hdl64e"), "thin", 4)
    off = _points_on_rows(full, geom.dense, 4, 2)
    assert off.shape[0] > 10_000  # a real scan's worth of points, all on generated rows
    with pytest.raises(cloud.EmptyScanError, match=r"only 0 of the 1,024 pixels on the kept rows 0, 4, 8, \.\.\. "):
        cloud.upsample_points(params, off, sensor="hdl64e", mode="thin", ratio=4, steps=2)
    ten = full[:: full.shape[0] // 10][:10]
    for sensor, mode in (("hdl64e", "thin"), ("hdl32e", "sparse")):
        with pytest.raises(cloud.EmptyScanError, match=r"at least 5% needed\): too few points to upsample"):
            cloud.upsample_points(params, ten, sensor=sensor, mode=mode, steps=2)
    p, _ = cloud.prepare_model(params, geom)
    with pytest.raises(cloud.EmptyScanError, match="^scan 1 of 2: only 0 of"):  # a batch names the scan
        cloud.upsample_clouds(p, [full, off], geom, steps=2)
    cloud.check_known_rows(cloud.prepare_scan(full, geom), geom)  # a whole scan passes
    assert cloud.MIN_KNOWN_FRACTION == 0.05
    with pytest.raises(cloud.EmptyScanError):
        cloud.check_known_rows(cloud.prepare_scan(full[:500], geom), geom, 0.9)
    out = cloud.upsample_points(params, off, sensor="hdl64e", mode="thin", ratio=4, steps=2, min_known_fraction=0.0)
    assert out.prepared.kept.shape[0] == 0 and out.num_generated > 0  # what the rule prevents: all invented
    with pytest.raises(ValueError, match=r"min_known_fraction must lie in \[0, 1\]"):
        cloud.check_known_rows(cloud.prepare_scan(full, geom), geom, 1.5)

"""Points <-> range images: R2DM's spherical projection on real KITTI scans and edge cases."""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax.geometry import projection as P
from lidarup_jax.model.config import ImageSpec

LIDAR = Path(__file__).resolve().parents[1] / "fixtures" / "lidar"
KITTI = sorted((LIDAR / "kitti_hdl64e").glob("*.bin"))
SPEC = ImageSpec()


def kitti(path) -> np.ndarray:
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def point_at(elev_deg, azim_deg, dist, refl=0.5):
    e, a = np.deg2rad(elev_deg), np.deg2rad(azim_deg)
    return np.array([dist * np.cos(e) * np.cos(a), dist * np.cos(e) * np.sin(a), dist * np.sin(e), refl])


def test_fixtures_present():
    assert len(KITTI) == 4


@pytest.mark.parametrize("path", KITTI, ids=lambda p: p.stem)
def test_kitti_round_trip_recovers_each_pixels_point(path):
    pts = kitti(path)
    img = P.scan_to_image(pts, SPEC)
    index = P.point_index_image(pts, SPEC)
    valid = index >= 0
    assert img.shape == (64, 1024, 2) and img.dtype == np.float32
    # Invalid <=> exactly -1 in the depth channel; both channels -1 there.
    np.testing.assert_array_equal(img[..., 0] > -1, valid)
    assert np.all(img[~valid] == -1.0)
    frac = valid.mean()
    print(f"{path.name}: valid-pixel fraction {frac:.4f}")
    assert 0.6 < frac < 0.95  # a 64-beam scan fills most of the 64x1024 grid, not all of it

    rec = P.image_to_points(img, SPEC).astype(np.float64)
    orig = pts[index[valid]].astype(np.float64)
    assert rec.shape == orig.shape
    d_orig = np.linalg.norm(orig[:, :3], axis=1)
    d_rec = np.linalg.norm(rec[:, :3], axis=1)
    assert np.max(np.abs(d_rec - d_orig) / d_orig) <= 1e-5
    np.testing.assert_allclose(rec[:, 3], orig[:, 3], atol=1e-6)

    rows, cols = np.nonzero(valid)
    table = P.ray_angles(SPEC).astype(np.float64)[rows, cols]  # radians
    # The recovered point lies on its pixel's table ray.
    rec_el = np.arcsin(rec[:, 2] / d_rec)
    rec_az = np.arctan2(rec[:, 1], rec[:, 0])
    assert np.max(np.abs(rec_el - table[:, 0])) < 1e-5
    assert np.max(np.abs(np.angle(np.exp(1j * (rec_az - table[:, 1]))))) < 1e-5
    # The original point lies inside the pixel's angular cell (table angle = upper edge), unless
    # it lies above +3 deg / below -25 deg and was clamped into the top / bottom row (R2DM).
    cell_el, cell_az = np.deg2rad(SPEC.fov_deg / SPEC.height), 2 * np.pi / SPEC.width
    orig_el = np.arcsin(orig[:, 2] / d_orig)
    clamped = (orig_el > np.deg2rad(SPEC.elevation_top_deg)) | (orig_el <= np.deg2rad(SPEC.elevation_bottom_deg))
    d_el = table[:, 0] - orig_el
    d_az = np.mod(table[:, 1] - np.arctan2(orig[:, 1], orig[:, 0]), 2 * np.pi)
    d_az = np.where(d_az > np.pi, d_az - 2 * np.pi, d_az)
    tol = 1e-6  # the float32 table's rounding
    assert d_el[~clamped].min() >= -tol and d_el[~clamped].max() <= cell_el + tol
    assert d_az.min() >= -tol and d_az.max() <= cell_az + tol
    np.testing.assert_array_equal(rows[clamped & (orig_el > 0)], 0)
    np.testing.assert_array_equal(rows[clamped & (orig_el < 0)], SPEC.height - 1)
    print(f"{path.name}: {clamped.sum()} pixels show a clamped point, max {np.degrees(-d_el.min()):.2f} deg above the top edge")


@pytest.mark.parametrize("path", KITTI, ids=lambda p: p.stem)
def test_kitti_projection_matches_r2dm_rule_and_drop_options(path):
    """Default: R2DM's clamp + occlude rule; "drop"/"drop" is the rule of earlier versions."""
    pts = kitti(path)
    p = pts.astype(np.float64)
    d = np.linalg.norm(p[:, :3], axis=1)
    el = np.degrees(np.arcsin(p[:, 2] / d))
    row = np.floor((1 - (el + 25.0) / 28.0) * 64)
    col = np.floor(np.mod((-np.arctan2(p[:, 1], p[:, 0]) / np.pi + 1) / 2, 1) * 1024).astype(int) % 1024
    in_range = (d >= 1.45) & (d <= 80.0)
    in_fov = (row >= 0) & (row < 64)

    def zbuffer(use, rows):
        best = np.full(64 * 1024, np.inf)
        np.minimum.at(best, rows[use].astype(int) * 1024 + col[use], d[use])
        return best.reshape(64, 1024)

    nearest = zbuffer(d > 0, np.clip(row, 0, 63))  # R2DM: every point, nearest wins, then the range mask
    r2dm_depth = np.where((nearest >= 1.45) & (nearest <= 80.0), nearest, 0.0)
    depth, _ = P.points_to_depth_reflectance(pts, SPEC)
    np.testing.assert_allclose(depth, r2dm_depth, rtol=1e-6)
    drop_spec = ImageSpec(out_of_fov="drop", out_of_range="drop")
    old = zbuffer(in_range & in_fov, row)
    depth_drop, _ = P.points_to_depth_reflectance(pts, drop_spec)
    np.testing.assert_allclose(depth_drop, np.where(np.isfinite(old), old, 0.0), rtol=1e-6)
    _, _, keep = P.pixel_indices(pts, SPEC)
    np.testing.assert_array_equal(keep, in_range)
    _, _, keep_drop = P.pixel_indices(pts, drop_spec)
    np.testing.assert_array_equal(keep_drop, in_range & in_fov)
    occluded = (np.isfinite(nearest) & (r2dm_depth == 0)).sum()
    print(f"{path.name}: {(in_range & ~in_fov).sum()} of {len(pts)} in-range points outside +3..-25 deg "
          f"({(el > 3).sum()} above, {(el <= -25).sum()} below); {(~in_range).sum()} out of range; valid pixels "
          f"clamp+occlude {(depth > 0).sum()}, drop+drop {(depth_drop > 0).sum()}; {occluded} pixels emptied because "
          f"their nearest point is out of range; {(depth != depth_drop).sum()} pixels differ")
    assert 0 < (in_range & ~in_fov).sum() < 0.01 * len(pts)


def test_kitti_every_kept_point_is_behind_its_pixels_point():
    pts = kitti(KITTI[0])
    rows, cols, keep = P.pixel_indices(pts, SPEC)
    depth, _ = P.points_to_depth_reflectance(pts, SPEC)
    d = np.linalg.norm(pts[:, :3].astype(np.float64), axis=1)
    assert np.all(depth[rows[keep], cols[keep]] <= d[keep].astype(np.float32))
    # Dropped points are exactly those out of range (out-of-FOV points are clamped into rows) ...
    np.testing.assert_array_equal(keep, (d >= 1.45) & (d <= 80.0))
    # ... and with out_of_fov="drop" also those outside the +3..-25 degree rows.
    elev = np.degrees(np.arcsin(pts[:, 2] / d))
    in_rows = (elev <= 3.0) & (elev > -25.0)
    _, _, keep = P.pixel_indices(pts, ImageSpec(out_of_fov="drop"))
    np.testing.assert_array_equal(keep, (d >= 1.45) & (d <= 80.0) & in_rows)


def test_nearest_point_wins_regardless_of_order():
    dists = np.array([30.0, 5.0, 12.0, 5.0, 79.0])
    pts = np.stack([point_at(-10.1, 20.1, d, refl=r) for d, r in zip(dists, [0.1, 0.2, 0.3, 0.4, 0.5])])
    for perm in ([0, 1, 2, 3, 4], [4, 3, 2, 1, 0], [2, 0, 4, 1, 3]):
        p = pts[perm]
        depth, refl = P.points_to_depth_reflectance(p, SPEC)
        assert np.count_nonzero(depth) == 1
        assert depth.max() == pytest.approx(5.0, rel=1e-6)
        # exact tie at 5 m: the point with the lower index in the given order wins
        first = min(i for i, k in enumerate(perm) if dists[k] == 5.0)
        assert refl.max() == pytest.approx(p[first, 3])
        idx = P.point_index_image(p, SPEC)
        assert idx.max() == first


def test_range_limits_inclusive_and_normalised_values():
    spec = SPEC
    pts = np.array([
        [spec.min_depth, 0.0, 0.0, 0.5],  # kept (inclusive; on an axis so d is exact)
        [0.0, spec.max_depth, 0.0, 0.5],  # kept (inclusive)
        [-spec.min_depth * 0.999, 0.0, 0.0, 0.5],
        [0.0, -spec.max_depth * 1.001, 0.0, 0.5],
        [0.0, 0.0, 0.0, 0.5],  # no direction
    ])
    _, _, keep = P.pixel_indices(pts, spec)
    np.testing.assert_array_equal(keep, [True, True, False, False, False])
    img = P.scan_to_image(pts, spec)
    v = np.sort(img[..., 0][img[..., 0] > -1])
    v_min = 2 * np.log2(spec.min_depth + 1) / np.log2(spec.max_depth + 1) - 1
    np.testing.assert_allclose(v, [v_min, 1.0], atol=1e-6)
    assert v[0] > -1 and v[0] > P.validity_threshold(spec) > -1


def test_near_point_occludes_by_default_and_is_dropped_on_request():
    behind = point_at(-10.1, 20.1, 12.0, refl=0.7)
    near = point_at(-10.1, 20.1, 1.0, refl=0.2)  # closer than min_depth, same pixel
    far = point_at(-5.1, 20.1, 95.0, refl=0.2)  # beyond max_depth, alone in its pixel
    pts = np.stack([behind, near, far])
    depth, _ = P.points_to_depth_reflectance(pts, SPEC)
    assert np.count_nonzero(depth) == 0  # R2DM: the nearest point decides, and it is out of range
    assert np.all(P.point_index_image(pts, SPEC) == -1)
    _, _, keep = P.pixel_indices(pts, SPEC)
    np.testing.assert_array_equal(keep, [True, False, False])  # kept, but hidden
    depth, refl = P.points_to_depth_reflectance(pts, ImageSpec(out_of_range="drop"))
    assert np.count_nonzero(depth) == 1 and depth.max() == pytest.approx(12.0, rel=1e-6)
    assert refl.max() == pytest.approx(0.7)
    depth, _ = P.points_to_depth_reflectance(np.stack([near, behind]), SPEC)  # order does not matter
    assert np.count_nonzero(depth) == 0


def test_minmax_reflectance_spans_the_kept_points():
    spec = ImageSpec(reflectance_norm="minmax")
    pts = np.stack([
        point_at(-1.1, 10.1, 10.0, refl=40.0),  # raw intensities are fine with minmax
        point_at(-1.1, 30.1, 10.0, refl=100.0),
        point_at(-1.1, 50.1, 10.0, refl=60.0),
        point_at(-1.1, 70.1, 0.5, refl=0.0),  # out of range: not part of the min/max
        point_at(-1.1, 90.1, 90.0, refl=255.0),
    ])
    depth, refl = P.points_to_depth_reflectance(pts, spec)
    np.testing.assert_allclose(np.sort(refl[depth > 0]), [0.0, 1.0 / 3.0, 1.0], atol=1e-6)
    img = P.scan_to_image(pts, spec)
    np.testing.assert_allclose(np.sort(img[..., 1][img[..., 0] > -1]), [-1.0, -1.0 / 3.0, 1.0], atol=1e-6)
    # a hidden (kept but occluded) point still counts
    hidden = np.concatenate([pts[:3], point_at(-1.1, 10.1, 20.0, refl=0.0)[None]])
    _, refl = P.points_to_depth_reflectance(hidden, spec)
    np.testing.assert_allclose(np.sort(refl[refl > 0]), [0.4, 0.6, 1.0], atol=1e-6)
    # degenerate scans: one value (or one point) gives 0 everywhere; no kept point gives an empty image
    _, refl = P.points_to_depth_reflectance(pts[:1], spec)
    assert refl.max() == 0.0
    depth, refl = P.points_to_depth_reflectance(pts[3:4], spec)
    assert depth.max() == 0.0 and refl.max() == 0.0
    # "stored" (default) keeps the values and rejects raw intensities
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        P.points_to_depth_reflectance(pts, SPEC)
    kitti_pts = kitti(KITTI[0])
    _, r_stored = P.points_to_depth_reflectance(kitti_pts, SPEC)
    depth, r_mm = P.points_to_depth_reflectance(kitti_pts, spec)
    _, _, keep = P.pixel_indices(kitti_pts, spec)
    lo, hi = kitti_pts[keep, 3].min(), kitti_pts[keep, 3].max()
    np.testing.assert_allclose(r_mm[depth > 0], (r_stored[depth > 0] - lo) / (hi - lo), atol=1e-6)


def test_image_spec_rejects_unknown_options():
    for field in ("out_of_fov", "out_of_range", "reflectance_norm"):
        with pytest.raises(ValueError, match=field):
            ImageSpec(**{field: "sometimes"})


def test_valid_point_with_zero_reflectance_is_still_valid():
    img = P.scan_to_image(point_at(-1.1, 0.1, 10.0, refl=0.0)[None], SPEC)
    valid = img[..., 0] > -1
    assert valid.sum() == 1
    assert img[valid][0, 1] == -1.0  # reflectance channel is -1 for r = 0 ...
    depth, refl, ok = P.denormalize(img, SPEC)
    assert ok.sum() == 1 and depth[ok][0] == pytest.approx(10.0, rel=1e-6)  # ... but the pixel is valid


def test_zero_min_depth_keeps_valid_pixels_above_minus_one():
    spec = ImageSpec(min_depth=0.0)
    depth = np.array([[0.0, 1e-9, 0.5]], dtype=np.float32)
    img = P.normalize(depth, np.zeros_like(depth), spec)
    assert img[0, 0, 0] == -1.0  # depth 0 = no point
    assert img[0, 1, 0] > -1.0 and img[0, 2, 0] > -1.0
    _, _, valid = P.denormalize(img, spec)
    np.testing.assert_array_equal(valid, [[False, True, True]])


def test_denormalize_threshold_for_generated_values():
    spec = SPEC
    thr = P.validity_threshold(spec)
    img = np.array([[[-1.0, 0.3], [thr - 1e-3, 0.3], [thr + 1e-3, 0.3], [0.5, 2.0], [1.7, -3.0]]], np.float32)
    depth, refl, valid = P.denormalize(img, spec)
    np.testing.assert_array_equal(valid, [[False, False, True, True, True]])
    assert depth[0, 2] == pytest.approx(spec.min_depth, rel=1e-6)  # clipped up to the valid range
    assert depth[0, 4] == pytest.approx(spec.max_depth, rel=1e-6)
    np.testing.assert_allclose(refl[0], [0, 0, 0.65, 1.0, 0.0], atol=1e-6)
    assert np.all(depth[~valid] == 0)


def test_normalize_denormalize_inverse_on_depth_grid():
    d = np.linspace(SPEC.min_depth, SPEC.max_depth, 4096, dtype=np.float32).reshape(4, 1024)
    r = np.linspace(0, 1, d.size, dtype=np.float32).reshape(d.shape)
    depth, refl, valid = P.denormalize(P.normalize(d, r, SPEC), SPEC)
    assert valid.all()
    np.testing.assert_allclose(depth, d, rtol=1e-5)
    np.testing.assert_allclose(refl, r, atol=1e-6)
    # out-of-range and NaN depths are invalid
    bad = np.array([[0.0, 1.0, 81.0, np.nan]], np.float32)
    assert np.all(P.normalize(bad, np.ones_like(bad), SPEC) == -1.0)


def test_column_convention_and_wraparound():
    spec = ImageSpec(height=8, width=16)
    az_table = P.azimuth_table_deg(spec)
    for j in (0, 1, 7, 15):
        _, cols, keep = P.pixel_indices(point_at(-1.0, az_table[j] - 1e-6, 10.0)[None], spec)
        assert keep[0] and cols[0] == j
    # the seam behind the sensor: azimuth +-180 deg (y = +-0) is column 0, just below -180 is the last
    seam = np.array([[-10.0, 0.0, -0.1, 0.5], [-10.0, -0.0, -0.1, 0.5]])
    _, cols, _ = P.pixel_indices(seam, spec)
    np.testing.assert_array_equal(cols, [0, 0])
    _, cols, _ = P.pixel_indices(point_at(-1.0, -180.0 + 1e-6, 10.0)[None], spec)
    assert cols[0] == 15


def test_linear_rows_follow_spec_formula():
    spec = SPEC
    elev = np.linspace(2.999, -24.999, 200)
    pts = np.stack([point_at(e, 3.3, 10.0) for e in elev])
    rows, _, keep = P.pixel_indices(pts, spec)
    assert keep.all()
    np.testing.assert_array_equal(rows, np.floor((1 - (elev + 25.0) / 28.0) * 64).astype(int))
    # above the top edge / below the bottom edge: clamped into the first / last row (R2DM) ...
    outside = np.stack([point_at(3.01, 0.0, 10.0), point_at(-25.01, 0.0, 10.0), point_at(80.0, 0.0, 10.0)])
    rows, _, keep = P.pixel_indices(outside, spec)
    assert keep.all()
    np.testing.assert_array_equal(rows, [0, 63, 0])
    # ... or dropped on request
    _, _, keep = P.pixel_indices(outside, ImageSpec(out_of_fov="drop"))
    assert not keep.any()


def test_per_beam_table_uses_nearest_beam():
    beams = (10.0, 4.0, 0.0, -8.0)
    spec = ImageSpec(height=4, width=32, beam_elevations_deg=beams)
    np.testing.assert_allclose(P.row_edges_deg(spec), [13.0, 7.0, 2.0, -4.0, -12.0])
    elev = np.array([12.9, 7.1, 6.9, 2.1, 1.9, -3.9, -4.1, -11.9])
    rows, _, keep = P.pixel_indices(np.stack([point_at(e, 1.0, 10.0) for e in elev]), spec)
    assert keep.all()
    np.testing.assert_array_equal(rows, [0, 0, 1, 1, 2, 2, 3, 3])
    outside = np.stack([point_at(13.1, 1.0, 10.0), point_at(-12.1, 1.0, 10.0), point_at(-60.0, 1.0, 10.0)])
    rows, _, keep = P.pixel_indices(outside, spec)  # clamp: the nearest beam, however far off
    assert keep.all()
    np.testing.assert_array_equal(rows, [0, 3, 3])
    _, _, keep = P.pixel_indices(outside, ImageSpec(height=4, width=32, beam_elevations_deg=beams, out_of_fov="drop"))
    assert not keep.any()
    # a recovered point lies on its beam
    img = P.scan_to_image(point_at(6.5, 1.0, 10.0)[None], spec)
    rec = P.image_to_points(img, spec)
    assert np.degrees(np.arcsin(rec[0, 2] / np.linalg.norm(rec[0, :3]))) == pytest.approx(4.0, abs=1e-4)


def test_per_beam_table_must_decrease():
    spec = ImageSpec(height=3, width=8, beam_elevations_deg=(1.0, 2.0, 0.0))
    with pytest.raises(ValueError, match="strictly decreasing"):
        P.scan_to_image(point_at(0.0, 0.0, 5.0)[None], spec)


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((5, 3)), r"\(N, >=4\).*add a reflectance"),
        (np.zeros((5,)), r"\(N, >=4\)"),
        (np.zeros((2, 5, 4)), r"\(N, >=4\)"),
        (np.array([["a", "b", "c", "d"]]), "numeric"),
    ],
)
def test_bad_point_shapes_raise(bad, match):
    with pytest.raises(ValueError, match=match):
        P.scan_to_image(bad, SPEC)


def test_nonfinite_points_error_by_default_and_drop_on_request():
    pts = np.stack([point_at(-1.0, 5.0, 10.0), point_at(-2.0, 15.0, 20.0)])
    bad = pts.copy()
    bad[1, 0] = np.nan
    with pytest.raises(ValueError, match="NaN/inf.*index 1.*nonfinite='drop'"):
        P.scan_to_image(bad, SPEC)
    inf = pts.copy()
    inf[0, 3] = np.inf
    with pytest.raises(ValueError, match="NaN/inf"):
        P.points_to_depth_reflectance(inf, SPEC)
    img = P.scan_to_image(bad, SPEC, nonfinite="drop")
    assert (img[..., 0] > -1).sum() == 1
    np.testing.assert_array_equal(img, P.scan_to_image(pts[:1], SPEC))
    with pytest.raises(ValueError, match="nonfinite"):
        P.scan_to_image(pts, SPEC, nonfinite="ignore")


def test_reflectance_outside_unit_interval_raises():
    pts = point_at(-1.0, 5.0, 10.0, refl=37.0)[None]
    with pytest.raises(ValueError, match=r"\[0, 1\].*divide by 255"):
        P.scan_to_image(pts, SPEC)


def test_empty_scan_gives_all_invalid_image():
    img = P.scan_to_image(np.zeros((0, 4), np.float32), SPEC)
    assert img.shape == (64, 1024, 2) and np.all(img == -1)
    assert P.image_to_points(img, SPEC).shape == (0, 4)


def test_image_shape_errors():
    with pytest.raises(ValueError, match=r"\(\.\.\., H, W, 2\)"):
        P.denormalize(np.zeros((4, 8, 3)), SPEC)
    with pytest.raises(ValueError, match="64x1024"):
        P.image_to_xyz(np.zeros((32, 1024, 2)), SPEC)
    with pytest.raises(ValueError, match="one"):
        P.image_to_points(np.zeros((2, 64, 1024, 2)), SPEC)
    with pytest.raises(ValueError, match="shapes differ"):
        P.normalize(np.zeros((4, 8)), np.zeros((4, 9)), SPEC)
    with pytest.raises(TypeError, match="ImageSpec or a Sensor"):
        P.ray_angles("hdl64e")


def test_jnp_versions_match_numpy_under_jit():
    spec = ImageSpec(height=16, width=64)
    rng = np.random.default_rng(0)
    n = 400
    pts = np.stack([point_at(e, a, d, r) for e, a, d, r in zip(
        rng.uniform(-24.9, 2.9, n), rng.uniform(-180, 180, n), rng.uniform(1.0, 90.0, n), rng.uniform(0, 1, n))])
    depth, refl = P.points_to_depth_reflectance(pts, spec)
    img_np = P.normalize(depth, refl, spec)
    img_j = jax.jit(P.normalize, static_argnums=2)(jnp.asarray(depth), jnp.asarray(refl), spec)
    assert isinstance(img_j, jax.Array)
    np.testing.assert_allclose(np.asarray(img_j), img_np, atol=2e-6)
    batch = jnp.stack([img_j, img_j])
    d_j, r_j, v_j = jax.jit(P.denormalize, static_argnums=1)(batch, spec)
    d_np, r_np, v_np = P.denormalize(img_np, spec)
    np.testing.assert_array_equal(np.asarray(v_j[1]), v_np)
    np.testing.assert_allclose(np.asarray(d_j[0]), d_np, rtol=2e-5)
    np.testing.assert_allclose(np.asarray(r_j[0]), r_np, atol=1e-6)
    xyz_j = jax.jit(P.image_to_xyz, static_argnums=1)(batch, spec)
    assert xyz_j.shape == (2, 16, 64, 3)
    np.testing.assert_allclose(np.asarray(xyz_j[0]), P.image_to_xyz(img_np, spec), atol=1e-3)


def test_thin_and_keep_rows():
    img = np.arange(2 * 8 * 4 * 2, dtype=np.float32).reshape(2, 8, 4, 2)
    thin = P.thin_rows(img, 3)
    np.testing.assert_array_equal(thin, img[:, [0, 3, 6]])
    kept = P.keep_rows(img, 4)
    np.testing.assert_array_equal(kept[:, [0, 4]], img[:, [0, 4]])
    assert np.all(kept[:, [1, 2, 3, 5, 6, 7]] == -1)
    kept_j = jax.jit(lambda x: P.keep_rows(x, 4))(jnp.asarray(img))
    np.testing.assert_array_equal(np.asarray(kept_j), kept)
    np.testing.assert_array_equal(P.thin_rows(img[0, ..., 0], 2, axis=-2), img[0, ::2, :, 0])
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="positive integer"):
            P.thin_rows(img, bad)
    with pytest.raises(ValueError, match="no axis"):
        P.keep_rows(np.zeros((4, 4)), 2)


def test_ray_angles_table():
    table = P.ray_angles(SPEC)
    assert table.shape == (64, 1024, 2) and table.dtype == np.float32
    np.testing.assert_allclose(np.degrees(table[:, 0, 0]), 3 - 28 * np.arange(64) / 64, atol=1e-5)
    np.testing.assert_allclose(np.degrees(table[0, :, 1]), 180 - 360 * np.arange(1024) / 1024, atol=1e-4)

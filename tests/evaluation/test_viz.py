"""Pictures: what each panel shows (metres, shared scales, extents), and atomic PNG writes."""

from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

from lidarup_jax.data.formats import read_points
from lidarup_jax.evaluation import viz
from lidarup_jax.geometry.projection import denormalize, normalize, scan_to_image
from lidarup_jax.geometry.sensors import get_sensor
from lidarup_jax.model.config import ImageSpec

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "lidar"
KITTI = FIXTURES / "kitti_hdl64e" / "odometry00_000000.bin"
NUSCENES = next((FIXTURES / "nuscenes_hdl32e").glob("*.pcd.bin"))
PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(scope="module")
def scans():
    s64, s32 = get_sensor("hdl64e"), get_sensor("hdl32e")
    k, n = read_points(KITTI), read_points(NUSCENES)
    return {"kitti": (k, scan_to_image(k, s64), s64), "nuscenes": (n, scan_to_image(n, s32), s32)}


def _image_axes(fig):
    return [ax for ax in fig.axes if ax.images and ax.get_label() != "<colorbar>"]


def test_range_panel_shows_metres_with_invalid_pixels_masked(scans):
    pts, img, s = scans["kitti"]
    fig = viz.range_image_panel({"kitti": img}, s)
    assert isinstance(fig, Figure)
    depth_ax, refl_ax = _image_axes(fig)
    shown = depth_ax.images[0].get_array()
    depth, refl, valid = denormalize(img, s)
    np.testing.assert_array_equal(np.ma.getmaskarray(shown), ~valid)
    np.testing.assert_allclose(shown.compressed(), depth[valid], rtol=1e-6)
    np.testing.assert_allclose(refl_ax.images[0].get_array().compressed(), refl[valid], rtol=1e-6)
    # the reflectance colour range ends at the 99th percentile: readable for dim scans
    assert refl_ax.images[0].norm.vmax == pytest.approx(np.percentile(refl[valid], 99), rel=1e-6)


def test_range_panel_stretches_rows_and_shares_scales_across_grids(scans):
    _, a, s32 = scans["nuscenes"]
    _, b, s64 = scans["kitti"]
    fig = viz.range_image_panel({"a": a, "b": b}, {"a": s32, "b": s64})
    axes = _image_axes(fig)
    assert len(axes) == 4
    viz.figure_to_array(fig)  # lays the figure out
    heights = [ax.get_window_extent().height for ax in axes]
    # a 32-row and a 64-row image are drawn equally tall, and tall enough to read (rows stretched)
    assert heights[0] == pytest.approx(heights[2], rel=0.05)
    widths = [ax.get_window_extent().width for ax in axes]
    assert heights[0] / widths[0] > 1.9 * 2 * (32 / 1024)  # 32 rows: stretched about 4x
    assert heights[2] / widths[2] > 1.9 * (64 / 1024)  # 64 rows: about 2x
    d_norms = {(ax.images[0].norm.vmin, ax.images[0].norm.vmax) for ax in (axes[0], axes[2])}
    assert len(d_norms) == 1


def test_range_panel_rejects_mismatched_images():
    spec = ImageSpec(height=8, width=16)
    with pytest.raises(ValueError, match="'x'.*8x16"):
        viz.range_image_panel({"x": np.zeros((4, 16, 2), np.float32)}, spec)
    with pytest.raises(ValueError, match="no spec"):
        viz.range_image_panel({"x": np.zeros((8, 16, 2), np.float32)}, {"y": spec})
    with pytest.raises(ValueError, match=r"\(H, W, 2\)"):
        viz.range_image_panel({"x": np.zeros((8, 16), np.float32)}, spec)


def test_bev_panel_extent_and_shared_colours(scans):
    k = scans["kitti"][0]
    n = scans["nuscenes"][0]
    fig = viz.bev_panel({"kitti": k, "nuscenes": n}, extent=30.0)
    axes = [ax for ax in fig.axes if ax.collections and ax.get_label() != "<colorbar>"]
    assert len(axes) == 2
    for ax, pts in zip(axes, (k, n)):
        assert ax.get_xlim() == (-30.0, 30.0) and ax.get_ylim() == (-30.0, 30.0)
        inside = (np.abs(pts[:, 0]) <= 30) & (np.abs(pts[:, 1]) <= 30)
        offsets = ax.collections[0].get_offsets()
        assert len(offsets) == inside.sum()
        assert np.abs(np.asarray(offsets)).max() <= 30.0
    assert axes[0].collections[0].get_clim() == axes[1].collections[0].get_clim()


def test_perspective_panel_drops_points_behind_the_camera():
    pts = np.array([[10.0, 0.0, 0.0, 0.5], [-30.0, 0.0, 0.0, 0.5], [12.0, 1.0, 0.5, 0.5]])
    fig = viz.perspective_panel({"p": pts}, eye=(0.0, 0.0, 1.0), target=(10.0, 0.0, 0.0))
    ax = next(ax for ax in fig.axes if ax.collections and ax.get_label() != "<colorbar>")
    assert len(ax.collections[0].get_offsets()) == 2
    with pytest.raises(ValueError, match="color_by"):
        viz.perspective_panel({"p": pts}, color_by="speed")


def test_save_figure_is_atomic(tmp_path, scans, monkeypatch):
    fig = viz.bev_panel({"n": scans["nuscenes"][0]})
    path = viz.save_figure(fig, tmp_path / "bev.png")
    assert path.read_bytes()[:8] == PNG
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bev.png"]

    def broken(*args, **kwargs):
        raise RuntimeError("disk full")

    monkeypatch.setattr(fig, "savefig", broken)
    with pytest.raises(RuntimeError):
        viz.save_figure(fig, tmp_path / "other.png")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bev.png"]  # no partial file, no temp left
    with pytest.raises(ValueError, match="does not exist"):
        viz.save_figure(fig, tmp_path / "missing" / "x.png")


def test_palette_png_is_smaller_and_looks_the_same(tmp_path, scans):
    from PIL import Image

    fig = viz.bev_panel({"n": scans["nuscenes"][0]})
    full = viz.save_figure(fig, tmp_path / "full.png")
    small = viz.save_figure(fig, tmp_path / "small.png", palette=True)
    assert small.read_bytes()[:8] == PNG and Image.open(small).mode == "P"
    assert small.stat().st_size < full.stat().st_size
    a = np.asarray(Image.open(full).convert("RGB"), np.float32)
    b = np.asarray(Image.open(small).convert("RGB"), np.float32)
    assert a.shape == b.shape and np.abs(a - b).mean() < 2.0  # per channel, of 255


def test_figure_to_array_and_range_image_rgb():
    fig = Figure(figsize=(2.0, 1.0), dpi=50)
    fig.add_subplot().plot([0, 1], [0, 1])
    arr = viz.figure_to_array(fig)
    assert arr.shape == (50, 100, 3) and arr.dtype == np.uint8
    spec = ImageSpec(height=4, width=32)
    depth = np.full((4, 32), 10.0)
    depth[1] = 0.0  # an invalid row
    rgb = viz.range_image_rgb(normalize(depth, np.full_like(depth, 0.5), spec), spec, row_repeat=2)
    assert rgb.shape == (16, 32, 3) and rgb.dtype == np.uint8
    assert np.all(rgb[2:4] == 0) and np.all(rgb[8 + 2 : 8 + 4] == 0)  # invalid pixels black in both halves
    assert rgb[0].max() > 0 and rgb[8].max() > 0

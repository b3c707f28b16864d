"""Pictures of scans: range / reflectance images, bird's-eye and perspective point views.

Pure functions: each builds and returns a `matplotlib.figure.Figure` (no pyplot, no global
state, no display needed: figures render with the Agg canvas), or draws into a figure / subfigure
passed as ``fig=``. `save_figure` writes a PNG atomically; `figure_to_array` renders a figure to
an (H, W, 3) uint8 array (for `lidarup_jax.fitting.metrics_log.MetricsWriter.image`).

    from lidarup_jax.evaluation import viz
    fig = viz.range_image_panel({"input": sparse_img, "upsampled": dense_img}, {"input": s32, "upsampled": s64})
    viz.save_figure(fig, "out/scan_range.png")
    fig = viz.bev_panel({"input": points_in, "upsampled": points_out})       # (N, >=3) metres

Conventions: range images are the network's normalised (H, W, 2) images (depth, reflectance in
[-1, 1], invalid = -1; see `lidarup_jax.geometry.projection`); depth is shown in metres on a log colour
scale (turbo, invalid pixels black), reflectance on cividis with its upper limit at the 99th
percentile of the valid values (scans differ a lot: KITTI's median is 0.30, nuScenes' 0.05).
Rows are stretched so that every image is ~1.5 inch tall whatever its row count, which also
lines up a sparse scan's beams with the dense image's rows in a comparison. The x axis is
azimuth in degrees (+180 at the left edge, as the projection lays it out), the y axis elevation.
Panels sharing a figure share their colour scales.

matplotlib (a dependency) is imported on first use (`_mpl`), not with the module: the command
line imports `compose_dense_image` from here and should not pay for matplotlib's import.
"""

from __future__ import annotations

import functools
import io
import math
import os
import types
from pathlib import Path
from typing import Mapping, Optional, Union

import numpy as np

from lidarup_jax.cloud import dense_sensor
from lidarup_jax.geometry.projection import as_image_spec, denormalize, elevation_table_deg, scan_to_image
from lidarup_jax.io.fileio import atomic_write

__all__ = [
    "range_image_panel",
    "range_image_rgb",
    "bev_panel",
    "perspective_panel",
    "comparison_figure",
    "save_figure",
    "figure_to_array",
    "compose_dense_image",
]

DEPTH_CMAP = "turbo"
REFLECTANCE_CMAP = "cividis"
HEIGHT_CMAP = "turbo"  # truncated to its brighter part (_points_cmap): readable on the dark background
INVALID_COLOR = "black"
_PANEL_WIDTH_IN = 12.0  # width of one range-image axes
_PANEL_HEIGHT_IN = 1.5  # displayed height of one range image, whatever its row count


@functools.cache
def _mpl() -> types.SimpleNamespace:
    """The matplotlib pieces the figures use, imported once on first use (see the docstring)."""
    try:
        import matplotlib
        from matplotlib import colors, ticker
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as exc:  # pragma: no cover - matplotlib is a dependency of the pictures
        raise ImportError("lidarup_jax.evaluation.viz needs matplotlib (pip install matplotlib)") from exc
    return types.SimpleNamespace(
        colormaps=matplotlib.colormaps, colors=colors, ticker=ticker, Figure=Figure, FigureCanvasAgg=FigureCanvasAgg
    )


def _spec_for(spec, name):
    if isinstance(spec, Mapping):
        if name not in spec:
            raise ValueError(f"range_image_panel: no spec given for image {name!r}")
        return spec[name]
    return spec


def _check_image(name, img) -> np.ndarray:
    arr = np.asarray(img, dtype=np.float32)
    if arr.ndim != 3 or arr.shape[-1] != 2:
        raise ValueError(f"range_image_panel: image {name!r} must be (H, W, 2) = (depth, reflectance), got {arr.shape}")
    return arr


def _depth_refl(images: Mapping, spec):
    out = {}
    for name, img in images.items():
        arr = _check_image(name, img)
        s = as_image_spec(_spec_for(spec, name))
        if arr.shape[:2] != (s.height, s.width):
            raise ValueError(f"range_image_panel: image {name!r} is {arr.shape[0]}x{arr.shape[1]}, its spec {s.height}x{s.width}")
        depth, refl, valid = denormalize(arr, s)
        out[name] = (np.asarray(depth), np.asarray(refl), np.asarray(valid), s, _spec_for(spec, name))
    return out


def _reflectance_vmax(parts) -> float:
    vals = np.concatenate([r[v] for _, r, v, _, _ in parts.values()] or [np.zeros(0)])
    if vals.size == 0:
        return 1.0
    return float(min(1.0, max(np.percentile(vals, 99.0), 0.05)))


def _azimuth_ticks(ax, width: int):
    az = np.array([180.0, 90.0, 0.0, -90.0])
    cols = (180.0 - az) / 360.0 * width
    ax.set_xticks(np.append(cols, width - 0.5))
    ax.set_xticklabels([f"{a:+.0f}°" for a in az] + ["-180°"])


def _elevation_ticks(ax, spec_like):
    elev = elevation_table_deg(spec_like)
    rows = np.unique(np.linspace(0, elev.size - 1, 4).round().astype(int))
    ax.set_yticks(rows)
    ax.set_yticklabels([f"{elev[r]:.1f}°" for r in rows])


def range_image_panel(images: Mapping[str, np.ndarray], spec, *, fig=None, title: Optional[str] = None):
    """Depth and reflectance of each named range image, one row each, with colour bars.

    Args:
      images: name -> (H, W, 2) normalised range image (numpy or jax).
      spec: an ImageSpec / Sensor for all images, or a mapping name -> ImageSpec / Sensor
        (images of different row counts, e.g. a 32-beam input and its 64-row output).
      fig: optional Figure or SubFigure to draw into; default a new Figure sized to fit.
      title: optional figure title.
    Returns:
      The Figure (or the given fig).
    """
    mpl = _mpl()
    colors = mpl.colors
    if not images:
        raise ValueError("range_image_panel: no images given")
    parts = _depth_refl(images, spec)
    n = 2 * len(parts)
    if fig is None:
        fig = mpl.Figure(figsize=(_PANEL_WIDTH_IN + 2.0, n * (_PANEL_HEIGHT_IN + 0.55) + (0.4 if title else 0.1)),
                     layout="constrained")
    any_spec = next(iter(parts.values()))[3]
    depth_norm = colors.LogNorm(vmin=max(any_spec.min_depth, 0.5), vmax=max(s.max_depth for *_, s, _ in parts.values()))
    refl_norm = colors.Normalize(vmin=0.0, vmax=_reflectance_vmax(parts))
    axes = fig.subplots(n, 1, squeeze=False)[:, 0]
    depth_cmap = mpl.colormaps[DEPTH_CMAP].with_extremes(bad=INVALID_COLOR)
    refl_cmap = mpl.colormaps[REFLECTANCE_CMAP].with_extremes(bad=INVALID_COLOR)
    for k, (name, (depth, refl, valid, s, spec_like)) in enumerate(parts.items()):
        h, w = depth.shape
        aspect = _PANEL_HEIGHT_IN * w / (_PANEL_WIDTH_IN * h)
        for j, (data, cmap, norm, label) in enumerate(
            ((depth, depth_cmap, depth_norm, "depth [m]"), (refl, refl_cmap, refl_norm, "reflectance"))
        ):
            ax = axes[2 * k + j]
            im = ax.imshow(np.ma.masked_array(data, ~valid), cmap=cmap, norm=norm, aspect=aspect,
                           interpolation="nearest")
            ax.set_title(f"{name}: {label.split(' ')[0]} ({h}x{w}, {int(valid.sum()):,} returns)", fontsize=9, loc="left")
            _azimuth_ticks(ax, w)
            _elevation_ticks(ax, spec_like)
            ax.tick_params(labelsize=7)
            cb = fig.colorbar(im, ax=ax, fraction=0.03, pad=0.01)
            cb.set_label(label, fontsize=8)
            cb.ax.tick_params(labelsize=7)
            if j == 0:
                ticks = [t for t in (2, 5, 10, 20, 50, 100, 200) if norm.vmin <= t <= norm.vmax]
                cb.ax.yaxis.set_minor_locator(mpl.ticker.NullLocator())
                cb.set_ticks(ticks)
                cb.set_ticklabels([str(t) for t in ticks])
    axes[-1].set_xlabel("azimuth", fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def range_image_rgb(img, spec, *, row_repeat: Optional[int] = None) -> np.ndarray:
    """(H, W, 2) normalised image -> (H*rep*2, W, 3) uint8: depth (log turbo) over reflectance.

    A quick picture without axes (e.g. for TensorBoard). ``row_repeat`` stretches rows (default:
    enough to make the image at least W/8 tall).
    """
    mpl = _mpl()
    s = as_image_spec(spec)
    arr = _check_image("img", img)
    depth, refl, valid = (np.asarray(a) for a in denormalize(arr, s))
    h, w = depth.shape
    rep = row_repeat if row_repeat is not None else max(1, math.ceil(w / (8 * h)))
    d = mpl.colors.LogNorm(vmin=max(s.min_depth, 0.5), vmax=s.max_depth, clip=True)(np.where(valid, depth, s.min_depth))
    vmax = float(min(1.0, max(np.percentile(refl[valid], 99.0), 0.05))) if valid.any() else 1.0
    rgb_d = mpl.colormaps[DEPTH_CMAP](np.ma.filled(d, 0.0))[..., :3]
    rgb_r = mpl.colormaps[REFLECTANCE_CMAP](np.clip(refl / vmax, 0.0, 1.0))[..., :3]
    rgb_d[~valid] = 0.0
    rgb_r[~valid] = 0.0
    out = np.concatenate([np.repeat(rgb_d, rep, axis=0), np.repeat(rgb_r, rep, axis=0)], axis=0)
    return (out * 255.0 + 0.5).astype(np.uint8)


def compose_dense_image(points: np.ndarray, generated, sensor, ratio: int) -> np.ndarray:
    """(H_s * ratio, W, 2) range image of an upsampled cloud on ``dense_sensor(sensor, ratio)``'s grid.

    With a per-point ``generated`` flag (ply/pcd/npz outputs of ``lidarup upsample``), original
    points are projected onto the sensor's own beams and placed on rows 0, r, 2r, ... and
    generated points onto the dense grid's other rows: the image the model produced. (Re-projecting
    real points onto the dense grid directly spills beams that deviate from the table by more
    than a quarter spacing into the neighbouring rows.) Without flags: plain projection.
    """
    dense = dense_sensor(sensor, ratio)
    if generated is None or ratio == 1:
        return scan_to_image(points, dense)
    gen = np.asarray(generated).astype(bool)
    img = scan_to_image(points[gen], dense)
    known = scan_to_image(points[~gen], sensor)
    img[::ratio] = known[: img[::ratio].shape[0]]
    return img


def _points_cmap():
    mpl = _mpl()
    return mpl.colors.ListedColormap(mpl.colormaps[HEIGHT_CMAP](np.linspace(0.12, 1.0, 256)), name="lidarup_points")


def _check_points(name, pts) -> np.ndarray:
    arr = np.asarray(pts)
    if arr.ndim != 2 or arr.shape[1] < 3:
        raise ValueError(f"point panel: {name!r} must be (N, >=3) points [m], got shape {arr.shape}")
    arr = arr[:, :3].astype(np.float64)
    return arr[np.isfinite(arr).all(axis=1)]


def _colour_values(xyz: np.ndarray, color_by: str):
    if color_by == "height":
        return xyz[:, 2], "height z [m]"
    if color_by == "range":
        return np.linalg.norm(xyz, axis=1), "range [m]"
    raise ValueError(f"point panel: color_by must be 'height' or 'range', got {color_by!r}")


def _colour_limits(values: list, color_by: str):
    vals = np.concatenate(values) if values else np.zeros(1)
    if vals.size == 0:
        return 0.0, 1.0
    lo, hi = np.percentile(vals, [1.0, 99.0])
    if color_by == "range":
        lo = 0.0
    if hi - lo < 1e-3:
        hi = lo + 1.0
    return float(lo), float(hi)


def bev_panel(points_dict: Mapping[str, np.ndarray], *, extent: float = 50.0, color_by: str = "height",
              point_size: float = 1.0, fig=None, title: Optional[str] = None):
    """Bird's-eye view (x right, y up, sensor at the origin) of each named point cloud, side by side.

    Args:
      points_dict: name -> (N, >=3) points in metres (extra columns ignored).
      extent: half-width of the square view in metres (default ±50 m).
      color_by: "height" (z, shared 1st–99th percentile range) or "range" (distance).
      point_size: marker area in points².
      fig: optional Figure / SubFigure to draw into.
    Returns the Figure.
    """
    Figure = _mpl().Figure
    if not points_dict:
        raise ValueError("bev_panel: no point clouds given")
    clouds = {name: _check_points(name, p) for name, p in points_dict.items()}
    n = len(clouds)
    if fig is None:
        fig = Figure(figsize=(5.6 * n + 0.9, 5.6 + (0.4 if title else 0.0)), layout="constrained")
    vals = {name: _colour_values(xyz, color_by) for name, xyz in clouds.items()}
    vmin, vmax = _colour_limits([v for v, _ in vals.values()], color_by)
    axes = fig.subplots(1, n, squeeze=False)[0]
    sc = None
    for ax, (name, xyz) in zip(axes, clouds.items()):
        v, label = vals[name]
        inside = (np.abs(xyz[:, 0]) <= extent) & (np.abs(xyz[:, 1]) <= extent)
        order = np.argsort(xyz[inside, 2], kind="stable")  # draw high points last
        sc = ax.scatter(xyz[inside, 0][order], xyz[inside, 1][order], c=v[inside][order], s=point_size,
                        marker=".", linewidths=0, cmap=_points_cmap(), vmin=vmin, vmax=vmax, rasterized=True)
        ax.plot([0.0], [0.0], marker="^", color="red", markersize=5)
        ax.set_xlim(-extent, extent)
        ax.set_ylim(-extent, extent)
        ax.set_aspect("equal")
        ax.set_facecolor("0.08")
        ax.set_title(f"{name} ({xyz.shape[0]:,} points)", fontsize=9)
        ax.set_xlabel("x [m] (forward)", fontsize=8)
        ax.set_ylabel("y [m] (left)", fontsize=8)
        ax.tick_params(labelsize=7)
    cb = fig.colorbar(sc, ax=list(axes), fraction=0.04, pad=0.01, shrink=0.85)
    cb.set_label(vals[next(iter(vals))][1], fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def _look_at(eye, target):
    eye, target = np.asarray(eye, float), np.asarray(target, float)
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return eye, fwd, right, up


def perspective_panel(points_dict: Mapping[str, np.ndarray], *, eye=(-22.0, 14.0, 16.0), target=(14.0, -4.0, -1.5),
                      fov_deg: float = 75.0, color_by: str = "height", fig=None, title: Optional[str] = None):
    """A pinhole-camera view of each named point cloud (a chase camera above and behind the sensor).

    Args:
      points_dict: name -> (N, >=3) points [m].
      eye, target: camera position and the point it looks at, in the cloud's frame [m].
      fov_deg: horizontal field of view.
      color_by: "height" or "range" (shared colour range across panels).
    Near points are drawn larger and on top. Returns the Figure.
    """
    Figure = _mpl().Figure
    if not points_dict:
        raise ValueError("perspective_panel: no point clouds given")
    clouds = {name: _check_points(name, p) for name, p in points_dict.items()}
    n = len(clouds)
    aspect = 0.62
    if fig is None:
        fig = Figure(figsize=(7.0 * n + 0.9, 7.0 * aspect + 0.5 + (0.4 if title else 0.0)), layout="constrained")
    vals = {name: _colour_values(xyz, color_by) for name, xyz in clouds.items()}
    vmin, vmax = _colour_limits([v for v, _ in vals.values()], color_by)
    eye, fwd, right, up = _look_at(eye, target)
    f = 1.0 / math.tan(math.radians(fov_deg) / 2.0)
    axes = fig.subplots(1, n, squeeze=False)[0]
    sc = None
    for ax, (name, xyz) in zip(axes, clouds.items()):
        rel = xyz - eye
        z = rel @ fwd
        u = f * (rel @ right) / np.maximum(z, 1e-6)
        v = f * (rel @ up) / np.maximum(z, 1e-6)
        keep = (z > 0.5) & (np.abs(u) <= 1.0) & (np.abs(v) <= aspect)
        order = np.argsort(-z[keep], kind="stable")  # far first, near on top
        size = np.clip(60.0 / z[keep][order], 0.05, 3.0)
        sc = ax.scatter(u[keep][order], v[keep][order], c=vals[name][0][keep][order], s=size, marker=".",
                        linewidths=0, cmap=_points_cmap(), vmin=vmin, vmax=vmax, rasterized=True)
        ax.set_xlim(-1.0, 1.0)
        ax.set_ylim(-aspect, aspect)
        ax.set_aspect("equal")
        ax.set_facecolor("0.08")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"{name} ({xyz.shape[0]:,} points)", fontsize=9)
    cb = fig.colorbar(sc, ax=list(axes), fraction=0.04, pad=0.01, shrink=0.85)
    cb.set_label(vals[next(iter(vals))][1], fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def comparison_figure(images: Mapping[str, np.ndarray], specs, points_dict: Mapping[str, np.ndarray], *,
                      title: Optional[str] = None, extent: float = 50.0):
    """Input vs output: range / reflectance images on top, bird's-eye views below, one figure."""
    Figure = _mpl().Figure
    n_img, n_pts = len(images), len(points_dict)
    top_h = 2 * n_img * (_PANEL_HEIGHT_IN + 0.55)
    bev_h = 5.2
    width = max(_PANEL_WIDTH_IN + 2.0, 5.2 * n_pts + 0.9)
    fig = Figure(figsize=(width, top_h + bev_h + (0.4 if title else 0.1)), layout="constrained")
    top, bottom = fig.subfigures(2, 1, height_ratios=[top_h, bev_h])
    range_image_panel(images, specs, fig=top)
    bev_panel(points_dict, extent=extent, fig=bottom)
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def save_figure(fig, path: Union[str, os.PathLike], *, dpi: int = 110, palette: bool = False) -> Path:
    """Write ``fig`` to ``path`` atomically (temporary file in the same folder, then rename).

    The format comes from the extension (png, pdf, svg, jpg). ``palette`` (PNG only) stores 256
    colours instead of full RGBA, about a third of the bytes, for figures kept in a repository.
    Returns the path.
    """
    path = Path(path)
    fmt = path.suffix.lstrip(".").lower() or "png"
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise ValueError(f"{path}: folder {folder} does not exist")
    if palette and fmt == "png":
        atomic_write(path, lambda f: _palette_png(fig, f, dpi))
    else:
        atomic_write(path, lambda f: fig.savefig(f, format=fmt, dpi=dpi))
    return path


def _palette_png(fig, f, dpi: int) -> None:
    from PIL import Image  # matplotlib's own dependency

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi)
    buf.seek(0)
    Image.open(buf).convert("RGB").quantize(256).save(f, format="PNG", optimize=True)


def figure_to_array(fig, *, dpi: Optional[int] = None) -> np.ndarray:
    """Render a Figure with the Agg canvas: (H, W, 3) uint8 RGB."""
    if dpi is not None:
        fig.set_dpi(dpi)
    canvas = _mpl().FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[..., :3].copy()

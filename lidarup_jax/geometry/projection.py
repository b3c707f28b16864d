"""Points <-> range images: R2DM's "spherical" projection and its inverse.

Geometry (SPEC.md, "spherical-1024"), for a point p = (x, y, z) seen from the projection centre
(the origin, or ``Sensor.origin_m`` when a `lidarup_jax.geometry.sensors.Sensor` is passed as ``spec``):

* ``d = ||p||``, elevation ``asin(z / d)``, azimuth ``atan2(y, x)``.
* Linear table (``spec.beam_elevations_deg is None``, R2DM):
  ``row = floor((top - elevation) / fov * H)`` (with top = +3°, fov = 28° this is SPEC's
  ``floor((1 - (asin(z/d) + 25°)/28°) H)``). Row i covers elevations
  ``(top - fov (i+1)/H, top - fov i/H]`` and its table angle is that cell's *upper* edge.
* Per-beam table: the row is the beam nearest in elevation; cell edges lie halfway between
  neighbouring beams, the outer edges half a spacing beyond the first and last beam. The table
  angle is the beam itself. The table must be strictly decreasing (top row first).
* ``column = floor(((-atan2(y, x) / pi + 1) / 2 mod 1) W)``. Column j covers azimuths
  ``(180° - 360° (j+1)/W, 180° - 360° j/W]`` and its table angle is the upper edge. With per-beam
  azimuth offsets (``Sensor.beam_azimuths_deg``, e.g. Ouster), row i's azimuths are shifted by
  offset_i before the column is computed, and row i's table azimuths include the offset.
* Out-of-FOV points (``spec.out_of_fov``): "clamp" (default, R2DM's ``clip(0, H - 1)``) puts
  points above the top cell into row 0 and points below the bottom cell into row H - 1 (with a
  per-beam table: the nearest beam, however far off); "drop" leaves them out.
* Out-of-range points (``spec.out_of_range``): "occlude" (default, R2DM) lets every point with
  ``d > 0`` enter the z-buffer; a pixel whose nearest point lies outside
  ``[min_depth, max_depth]`` is then empty (a return closer than ``min_depth``, e.g. from the
  vehicle, hides the points behind it). "drop" removes such points first.
* A point is *kept* when ``d > 0``, ``min_depth <= d <= max_depth`` and (with "drop") its
  elevation falls inside a row. Where several points fall into one pixel the nearest wins (R2DM
  writes far-to-near); exact ties go to the lowest point index.

Image channels (``(H, W, 2)`` float32, ``[..., 0]`` depth, ``[..., 1]`` reflectance):

* valid pixel: depth channel ``2 log2(d + 1) / log2(max_depth + 1) - 1`` and reflectance channel
  ``2 r - 1``: reflectance as stored, in [0, 1] (``spec.reflectance_norm == "stored"``), or
  min-max normalised over the scan's kept points ("minmax", the paper's text);
* invalid pixel: ``-1`` in both channels.

A valid pixel's depth channel is at least ``v_min = 2 log2(min_depth + 1)/log2(max_depth + 1) - 1``
(-0.592 for 1.45 m / 80 m) and is clamped to be strictly above -1 even when ``min_depth == 0``,
so for a projected image "depth channel == -1 exactly" <=> invalid. For images that did not come
from a projection (network outputs), `denormalize` calls a pixel valid when its depth channel is
above `validity_threshold(spec)`, the midpoint between -1 and ``v_min``; on projected images the
two rules agree.

Input points are (N, >=4) x, y, z [m], reflectance in [0, 1] (extra columns ignored). NaN/inf
in the first four columns raise ValueError by default; ``nonfinite="drop"`` ignores such points.
Reflectance outside [0, 1] raises (raw 0-255 intensities must be divided by 255 first), except
with ``reflectance_norm="minmax"``, which accepts any finite scale.

I/O-side functions (`pixel_indices`, `point_index_image`, `points_to_depth_reflectance`,
`scan_to_image`, `image_to_points`) are numpy and compute angles in float64. `normalize`,
`denormalize`, `image_to_xyz`, `thin_rows` and `keep_rows` also accept ``jax.Array`` inputs and
then run as jnp code (jit-able; ``spec`` must be a static argument).
"""

from __future__ import annotations

import math
from typing import Any, Optional, Union

import jax
import jax.numpy as jnp
import numpy as np

from lidarup_jax.checks import positive_int
from lidarup_jax.model.config import ImageSpec

__all__ = [
    "SpecLike",
    "as_image_spec",
    "elevation_table_deg",
    "azimuth_table_deg",
    "ray_angles",
    "row_edges_deg",
    "pixel_indices",
    "point_index_image",
    "points_to_depth_reflectance",
    "normalize",
    "denormalize",
    "validity_threshold",
    "scan_to_image",
    "image_to_xyz",
    "image_to_points",
    "row_is_kept",
    "thin_rows",
    "keep_rows",
]

# An ImageSpec, or any object with an ``image_spec`` attribute (a `lidarup_jax.geometry.sensors.Sensor`),
# optionally with ``origin_m`` (3,) and ``beam_azimuths_deg`` (H,).
SpecLike = Union[ImageSpec, Any]

_NONFINITE_MODES = ("error", "drop")
# Smallest float32 strictly above -1: the floor of a valid pixel's depth channel.
_ABOVE_MINUS_ONE = float(np.nextafter(np.float32(-1.0), np.float32(0.0)))


# --------------------------------------------------------------------------------------------
# Geometry
# --------------------------------------------------------------------------------------------


def _resolve(spec: SpecLike) -> tuple[ImageSpec, np.ndarray, Optional[np.ndarray]]:
    """(image spec, projection centre (3,) float64, per-row azimuth offsets (H,) deg or None)."""
    if isinstance(spec, ImageSpec):
        return spec, np.zeros(3), None
    image_spec = getattr(spec, "image_spec", None)
    if not isinstance(image_spec, ImageSpec):
        raise TypeError(f"spec must be an ImageSpec or a Sensor (with .image_spec), got {type(spec).__name__}")
    origin = np.asarray(getattr(spec, "origin_m", (0.0, 0.0, 0.0)), dtype=np.float64).reshape(3)
    offsets = getattr(spec, "beam_azimuths_deg", None)
    if offsets is not None:
        offsets = np.asarray(offsets, dtype=np.float64)
        if offsets.shape != (image_spec.height,):
            raise ValueError(f"beam_azimuths_deg has {offsets.size} entries, image height is {image_spec.height}")
    return image_spec, origin, offsets


def as_image_spec(spec: SpecLike) -> ImageSpec:
    """The `ImageSpec` of an ImageSpec or a Sensor."""
    return _resolve(spec)[0]


def elevation_table_deg(spec: SpecLike) -> np.ndarray:
    """(H,) float64 elevation of each row in degrees, top row first.

    Linear table (R2DM): elevation_i = top - fov * i / H (each cell's upper edge); a per-beam
    table when `spec.beam_elevations_deg` is set.
    """
    spec = as_image_spec(spec)
    if spec.beam_elevations_deg is not None:
        return np.asarray(spec.beam_elevations_deg, dtype=np.float64)
    i = np.arange(spec.height, dtype=np.float64)
    return spec.elevation_top_deg - spec.fov_deg * i / spec.height


def azimuth_table_deg(spec: SpecLike) -> np.ndarray:
    """(W,) float64 azimuth of each column in degrees: 180 - 360 * j / W (before beam offsets)."""
    spec = as_image_spec(spec)
    j = np.arange(spec.width, dtype=np.float64)
    return 180.0 - 360.0 * j / spec.width


def _ray_angles64(spec: SpecLike) -> np.ndarray:
    image_spec, _, offsets = _resolve(spec)
    elev = np.deg2rad(elevation_table_deg(image_spec))
    azim = azimuth_table_deg(image_spec)[None, :]
    if offsets is not None:
        azim = azim + offsets[:, None]
    azim = np.deg2rad(azim)
    return np.stack(np.broadcast_arrays(elev[:, None], azim), axis=-1)


def ray_angles(spec: SpecLike) -> np.ndarray:
    """(H, W, 2) float32 ray-angle table in radians: [..., 0] elevation, [..., 1] azimuth.

    For a Sensor with per-beam azimuth offsets, row i's azimuths include offset_i (not wrapped,
    so they may leave (-pi, pi] by the offset).
    """
    return _ray_angles64(spec).astype(np.float32)


def row_edges_deg(spec: SpecLike) -> np.ndarray:
    """(H+1,) float64 elevation cell edges in degrees, strictly decreasing; row i is (e[i+1], e[i]].

    Linear table: top - fov * i / H. Per-beam table: halfway between neighbouring beams, the
    outer edges half a spacing beyond the first and last beam (a single beam uses the spec's
    top/bottom). Raises ValueError for a per-beam table that is not strictly decreasing.
    """
    spec = as_image_spec(spec)
    if spec.beam_elevations_deg is None:
        i = np.arange(spec.height + 1, dtype=np.float64)
        return spec.elevation_top_deg - spec.fov_deg * i / spec.height
    beams = np.asarray(spec.beam_elevations_deg, dtype=np.float64)
    if not np.all(np.isfinite(beams)):
        raise ValueError("ImageSpec.beam_elevations_deg contains NaN/inf")
    if beams.size == 1:
        return np.array([spec.elevation_top_deg, spec.elevation_bottom_deg])
    steps = np.diff(beams)
    if not np.all(steps < 0):
        bad = int(np.argmax(steps >= 0))
        raise ValueError(
            "ImageSpec.beam_elevations_deg must be strictly decreasing (top row first); "
            f"entries {bad} and {bad + 1} are {beams[bad]} and {beams[bad + 1]}"
        )
    mid = 0.5 * (beams[1:] + beams[:-1])
    top = beams[0] - 0.5 * steps[0]
    bottom = beams[-1] + 0.5 * steps[-1]
    return np.concatenate([[top], mid, [bottom]])


# --------------------------------------------------------------------------------------------
# Points -> image (numpy)
# --------------------------------------------------------------------------------------------


def _check_points(points, nonfinite: str, check_reflectance: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Validated float64 copy of points (N, >=4) and the mask of rows to consider."""
    if nonfinite not in _NONFINITE_MODES:
        raise ValueError(f"nonfinite must be one of {_NONFINITE_MODES}, got {nonfinite!r}")
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 4:
        hint = " (add a reflectance column, e.g. zeros)" if pts.ndim == 2 and pts.shape[1] == 3 else ""
        raise ValueError(f"points must have shape (N, >=4) = x, y, z, reflectance, ...; got {pts.shape}{hint}")
    if not (np.issubdtype(pts.dtype, np.floating) or np.issubdtype(pts.dtype, np.integer)):
        raise ValueError(f"points must be a numeric array, got dtype {pts.dtype}")
    pts = pts[:, :4].astype(np.float64)
    finite = np.isfinite(pts).all(axis=1)
    if not finite.all() and nonfinite == "error":
        bad = np.flatnonzero(~finite)
        raise ValueError(
            f"points contain {bad.size} row(s) with NaN/inf in x, y, z or reflectance (first at index "
            f"{bad[0]}); pass nonfinite='drop' to ignore them"
        )
    refl = pts[finite, 3]
    if check_reflectance and refl.size and (refl.min() < 0.0 or refl.max() > 1.0):
        hint = " (raw 0-255 intensities? divide by 255)" if refl.max() <= 255.0 and refl.min() >= 0 else ""
        raise ValueError(
            f"reflectance (column 3) must lie in [0, 1]; got values in [{refl.min():g}, {refl.max():g}]{hint}"
        )
    return pts, finite


def _check_rows(rows, n: int, height: int) -> np.ndarray:
    r = np.asarray(rows)
    if r.ndim != 1 or r.shape[0] != n:
        raise ValueError(f"rows must have shape ({n},), one beam row per point; got {r.shape}")
    if r.size and not (np.issubdtype(r.dtype, np.integer) or np.all(r == np.round(r))):
        raise ValueError("rows must be integer beam rows")
    r = r.astype(np.int64)
    if r.size and (r.min() < 0 or r.max() >= height):
        raise ValueError(f"rows must lie in [0, {height - 1}] (the image's rows); got [{r.min()}, {r.max()}]")
    return r


def _project(points, spec: SpecLike, nonfinite: str, rows=None):
    """Pixel of every point under the spec's out_of_fov / out_of_range rules.

    ``rows``: optional (N,) given beam row of every point (e.g. a ring field), used instead of
    the row its elevation falls in (out_of_fov then does not apply).
    Returns rows (N,), cols (N,) int64 (-1 where the point enters no pixel), placed (N,) bool
    (the point enters the z-buffer), in_range (N,) bool, dist (N,) f64, pts (N, 4) f64.
    Kept points are ``placed & in_range``.
    """
    image_spec, origin, offsets = _resolve(spec)
    pts, finite = _check_points(points, nonfinite, check_reflectance=image_spec.reflectance_norm == "stored")
    h, w = image_spec.height, image_spec.width
    xyz = np.where(finite[:, None], pts[:, :3] - origin, 0.0)
    dist = np.sqrt(np.sum(xyz * xyz, axis=1))
    placed = finite & (dist > 0.0)
    in_range = placed & (dist >= image_spec.min_depth) & (dist <= image_spec.max_depth)
    if rows is not None:
        rows = _check_rows(rows, pts.shape[0], h)
    else:
        safe = np.where(dist > 0.0, dist, 1.0)
        elev = np.degrees(np.arcsin(np.clip(xyz[:, 2] / safe, -1.0, 1.0)))
        if image_spec.beam_elevations_deg is None:
            rows = np.floor((image_spec.elevation_top_deg - elev) / image_spec.fov_deg * h)
        else:
            ascending = row_edges_deg(image_spec)[::-1]
            rows = h - np.searchsorted(ascending, elev, side="left")
        if image_spec.out_of_fov == "clamp":
            rows = np.clip(rows, 0, h - 1)
        else:
            placed &= (rows >= 0) & (rows < h)
    if image_spec.out_of_range == "drop":
        placed &= in_range
    rows = np.where(placed, rows, -1).astype(np.int64)
    azim = np.arctan2(xyz[:, 1], xyz[:, 0])
    if offsets is not None:
        azim = azim - np.deg2rad(offsets)[np.maximum(rows, 0)]
    u = np.mod((-azim / np.pi + 1.0) / 2.0, 1.0)
    cols = np.mod(np.floor(u * w).astype(np.int64), w)
    cols = np.where(placed, cols, -1)
    return rows, cols, placed, in_range & placed, dist, pts


def pixel_indices(points, spec: SpecLike = ImageSpec(), *, nonfinite: str = "error", rows=None):
    """Pixel of every point.

    Args:
      points: (N, >=4) x, y, z [m], reflectance [0, 1], extra columns ignored.
      spec: ImageSpec or Sensor.
      nonfinite: "error" (default: NaN/inf in the first four columns raise ValueError) or "drop"
        (such points are simply not kept).
      rows: optional (N,) given beam row of every point (e.g. a ring field; see
        `points_to_depth_reflectance`).

    Returns:
      rows, cols: (N,) int64, -1 for points that are not kept.
      keep: (N,) bool, the point has a direction, is in range and (with ``out_of_fov="drop"``)
        inside the image's elevation span. A kept point may still be hidden by a nearer one
        (with ``out_of_range="occlude"`` also by a nearer out-of-range one).
    """
    rows, cols, _, keep, _, _ = _project(points, spec, nonfinite, rows)
    return np.where(keep, rows, -1), np.where(keep, cols, -1), keep


def _winners(points, spec: SpecLike, nonfinite: str, rows=None):
    """(H, W) index of each pixel's point (-1: empty), dist (N,), pts (N, 4), keep (N,)."""
    image_spec = as_image_spec(spec)
    rows, cols, placed, keep, dist, pts = _project(points, spec, nonfinite, rows)
    h, w = image_spec.height, image_spec.width
    idx = np.flatnonzero(placed)
    pix = rows[idx] * w + cols[idx]
    order = np.lexsort((idx, dist[idx], pix))  # by pixel, then nearest, then lowest index
    pix_sorted = pix[order]
    first = np.ones(pix_sorted.shape, dtype=bool)
    first[1:] = pix_sorted[1:] != pix_sorted[:-1]
    index = np.full(h * w, -1, dtype=np.int64)
    winner = idx[order][first]
    # "occlude": a pixel whose nearest point is out of range stays empty
    index[pix_sorted[first]] = np.where(keep[winner], winner, -1)
    return index.reshape(h, w), dist, pts, keep


def point_index_image(points, spec: SpecLike = ImageSpec(), *, nonfinite: str = "error") -> np.ndarray:
    """(H, W) int64: index of the point each pixel shows (the nearest one), -1 for empty pixels.

    Useful to carry per-point data (labels, uncertainty) into the image: ``labels[idx]`` where
    ``idx >= 0``. Arguments as in `pixel_indices`.
    """
    return _winners(points, spec, nonfinite)[0]


def _normalised_reflectance(refl: np.ndarray, keep: np.ndarray, spec: ImageSpec) -> np.ndarray:
    """(N,) reflectance after ``spec.reflectance_norm`` (min-max over the kept points)."""
    if spec.reflectance_norm == "stored" or not keep.any():
        return refl
    lo, hi = float(refl[keep].min()), float(refl[keep].max())
    if not hi > lo:  # one value (or one point): min-max is undefined; every point gets 0
        return np.zeros_like(refl)
    return (refl - lo) / (hi - lo)


def points_to_depth_reflectance(points, spec: SpecLike = ImageSpec(), *, nonfinite: str = "error", rows=None):
    """Project a scan to depth and reflectance images.

    Args:
      points: (N, >=4) x, y, z [m], reflectance [0, 1] (columns beyond 4 ignored).
      spec: ImageSpec or Sensor.
      nonfinite: "error" (default) raises ValueError on NaN/inf points; "drop" ignores them.
      rows: optional (N,) integer beam row of every point in [0, H) (e.g. from a ring field),
        used instead of the row its elevation falls in; columns, depth, range limits and the
        nearest-point rule are unchanged.

    Returns:
      depth: (H, W) float32 metres, distance from the projection centre, 0 = no point.
      reflectance: (H, W) float32 in [0, 1], 0 where there is no point; as stored, or min-max
        normalised over the kept points (``reflectance_norm="minmax"``: the smallest kept
        reflectance maps to 0, the largest to 1; all 0 if they are equal).

    Raises:
      ValueError: wrong shape or dtype, NaN/inf (with nonfinite="error"), reflectance outside
        [0, 1] (with ``reflectance_norm="stored"``).
    """
    index, dist, pts, keep = _winners(points, spec, nonfinite, rows)
    hit = index >= 0
    depth = np.zeros(index.shape, dtype=np.float32)
    refl = np.zeros(index.shape, dtype=np.float32)
    depth[hit] = dist[index[hit]]
    refl[hit] = _normalised_reflectance(pts[:, 3], keep, as_image_spec(spec))[index[hit]]
    return depth, refl


# --------------------------------------------------------------------------------------------
# Normalisation (numpy or jnp)
# --------------------------------------------------------------------------------------------


def _is_jax(*arrays) -> bool:
    return any(isinstance(a, jax.Array) for a in arrays)


def _log2_scale(spec: ImageSpec) -> float:
    return math.log2(spec.max_depth + 1.0)


def validity_threshold(spec: SpecLike) -> float:
    """Depth-channel value above which `denormalize` calls a pixel valid.

    The midpoint between -1 (invalid) and the channel value of ``min_depth``; -1 itself when
    ``min_depth == 0`` (then only exactly -1 is invalid).
    """
    spec = as_image_spec(spec)
    v_min = 2.0 * math.log2(spec.min_depth + 1.0) / _log2_scale(spec) - 1.0
    return 0.5 * (v_min - 1.0)


def normalize(depth, reflectance, spec: SpecLike = ImageSpec()):
    """Depth [m] and reflectance [0, 1] images -> the network's (..., H, W, 2) image in [-1, 1].

    Args:
      depth: (..., H, W) metres; a pixel is valid iff ``depth > 0`` and
        ``min_depth <= depth <= max_depth`` (compared in float32; 0 = no point, NaN invalid).
      reflectance: same shape, in [0, 1] (clipped; non-finite values count as 0).
      spec: ImageSpec or Sensor (only the depth limits are used, so crops work).

    Returns:
      (..., H, W, 2) float32: valid pixels ``2 log2(d+1)/log2(max+1) - 1`` (strictly above -1)
      and ``2 r - 1``; invalid pixels -1 in both channels. numpy in, numpy out (computed in
      float64); jax in, jax out (float32, jit-able with ``spec`` static).
    """
    spec = as_image_spec(spec)
    if np.shape(depth) != np.shape(reflectance):
        raise ValueError(f"depth and reflectance shapes differ: {np.shape(depth)} vs {np.shape(reflectance)}")
    xp = jnp if _is_jax(depth, reflectance) else np
    work = jnp.float32 if xp is jnp else np.float64
    d32 = xp.asarray(depth).astype(xp.float32)
    valid = (d32 > 0) & (d32 >= np.float32(spec.min_depth)) & (d32 <= np.float32(spec.max_depth))
    d = d32.astype(work)
    v = 2.0 * xp.log2(xp.where(valid, d, 0.0) + 1.0) / _log2_scale(spec) - 1.0
    v = xp.clip(v, _ABOVE_MINUS_ONE, 1.0)
    r = xp.asarray(reflectance).astype(work)
    r = xp.where(xp.isfinite(r), xp.clip(r, 0.0, 1.0), 0.0) * 2.0 - 1.0
    out = xp.stack([xp.where(valid, v, -1.0), xp.where(valid, r, -1.0)], axis=-1)
    return out.astype(xp.float32)


def _check_image(img, what: str):
    if np.ndim(img) < 1 or np.shape(img)[-1] != 2:
        raise ValueError(f"{what}: image must have shape (..., H, W, 2) = (depth, reflectance); got {np.shape(img)}")


def denormalize(img, spec: SpecLike = ImageSpec(), *, threshold: Optional[float] = None):
    """The network's image -> depth [m], reflectance [0, 1] and validity.

    Args:
      img: (..., H, W, 2) in [-1, 1] (values outside are clipped), numpy or jax.
      spec: ImageSpec or Sensor (depth limits only).
      threshold: a pixel is valid iff its depth channel > threshold (default
        `validity_threshold(spec)`; on projected images that means "not exactly -1").

    Returns:
      depth: (..., H, W) float32, ``(max+1)^((v+1)/2) - 1`` clipped to [min_depth, max_depth]
        on valid pixels, 0 elsewhere.
      reflectance: (..., H, W) float32, ``(r+1)/2`` clipped to [0, 1] on valid pixels, 0 elsewhere.
      valid: (..., H, W) bool.
    """
    spec = as_image_spec(spec)
    _check_image(img, "denormalize")
    thr = validity_threshold(spec) if threshold is None else float(threshold)
    xp = jnp if _is_jax(img) else np
    work = jnp.float32 if xp is jnp else np.float64
    img = xp.asarray(img).astype(work)
    v, r = img[..., 0], img[..., 1]
    valid = v > thr
    v = xp.clip(v, -1.0, 1.0)
    depth = xp.exp2((v + 1.0) * (0.5 * _log2_scale(spec))) - 1.0
    depth = xp.where(valid, xp.clip(depth, spec.min_depth, spec.max_depth), 0.0)
    refl = xp.where(valid, xp.clip((r + 1.0) * 0.5, 0.0, 1.0), 0.0)
    return depth.astype(xp.float32), refl.astype(xp.float32), valid


def scan_to_image(points, spec: SpecLike = ImageSpec(), *, nonfinite: str = "error", rows=None) -> np.ndarray:
    """(N, >=4) scan -> (H, W, 2) float32 normalised image (see `points_to_depth_reflectance`)."""
    depth, refl = points_to_depth_reflectance(points, spec, nonfinite=nonfinite, rows=rows)
    return normalize(depth, refl, spec)


# --------------------------------------------------------------------------------------------
# Image -> points
# --------------------------------------------------------------------------------------------


def image_to_xyz(img, spec: SpecLike = ImageSpec(), *, threshold: Optional[float] = None):
    """(..., H, W, 2) normalised image -> (..., H, W, 3) float32 points [m], 0 on invalid pixels.

    Each valid pixel becomes ``centre + depth * (cos e cos a, cos e sin a, sin e)`` with (e, a)
    the pixel's `ray_angles`. numpy or jax (jit-able with ``spec`` static).
    """
    image_spec, origin, _ = _resolve(spec)
    _check_image(img, "image_to_xyz")
    if tuple(np.shape(img)[-3:-1]) != (image_spec.height, image_spec.width):
        raise ValueError(
            f"image_to_xyz: image is {tuple(np.shape(img)[-3:-1])} pixels, spec is "
            f"{image_spec.height}x{image_spec.width}"
        )
    depth, _, valid = denormalize(img, image_spec, threshold=threshold)
    angles = _ray_angles64(spec)
    if _is_jax(img):
        xp, depth_w, angles, origin = jnp, depth, jnp.asarray(angles, jnp.float32), jnp.asarray(origin, jnp.float32)
    else:
        xp, depth_w = np, depth.astype(np.float64)
    elev, azim = angles[..., 0], angles[..., 1]
    xyz = xp.stack(
        [
            depth_w * xp.cos(elev) * xp.cos(azim),
            depth_w * xp.cos(elev) * xp.sin(azim),
            depth_w * xp.sin(elev),
        ],
        axis=-1,
    )
    xyz = xp.where(valid[..., None], xyz + origin, 0.0)
    return xyz.astype(xp.float32)


def image_to_points(img, spec: SpecLike = ImageSpec(), *, threshold: Optional[float] = None) -> np.ndarray:
    """(H, W, 2) normalised image -> (N, 4) float32 points [x, y, z m, reflectance], invalid dropped.

    Points come in row-major pixel order (the order of ``point_index_image(...)[valid]``).
    Always returns numpy (N depends on the data).
    """
    img = np.asarray(img)
    _check_image(img, "image_to_points")
    if img.ndim != 3:
        raise ValueError(f"image_to_points takes one (H, W, 2) image, got shape {img.shape}")
    xyz = image_to_xyz(img, spec, threshold=threshold)
    _, refl, valid = denormalize(img, spec, threshold=threshold)
    return np.concatenate([xyz[valid], refl[valid][:, None]], axis=1).astype(np.float32)


# --------------------------------------------------------------------------------------------
# Row thinning (simulated sparse sensors)
# --------------------------------------------------------------------------------------------


def _check_ratio(r, where: str = "thin_rows") -> int:
    return positive_int(r, "row ratio", where=where)


def row_is_kept(rows, r):
    """The one row rule of row thinning: row i is kept (a real beam) when ``i % r == 0``.

    ``rows``: an int H (then the (H,) flags of rows 0..H-1) or an array of row indices (the flag
    of each). ``r`` may be a Python int (numpy result) or a traced integer (jax result, for
    `lidarup_jax.diffusion.masks.upsample_mask`, whose mask is ``~row_is_kept``).
    """
    if isinstance(r, jax.Array) or _is_jax(rows):
        index = jnp.arange(rows) if isinstance(rows, (int, np.integer)) else jnp.asarray(rows)
        return jnp.mod(index, r) == 0
    index = np.arange(rows) if isinstance(rows, (int, np.integer)) else np.asarray(rows)
    return index % r == 0


def _check_axis(img, axis: int, what: str) -> None:
    if not -img.ndim <= axis < img.ndim:
        raise ValueError(f"{what}: image of shape {img.shape} has no axis {axis}")


def thin_rows(img, r: int, *, axis: int = -3):
    """Keep rows 0, r, 2r, ... of an image: (..., H, W, C) -> (..., ceil(H/r), W, C).

    ``axis`` is the row axis (-3 for NHWC / (H, W, C), -2 for (H, W) images). numpy or jax.
    """
    r = _check_ratio(r)
    xp = jnp if _is_jax(img) else np
    img = xp.asarray(img)
    _check_axis(img, axis, "thin_rows")
    index = [slice(None)] * img.ndim
    index[axis] = slice(None, None, r)
    return img[tuple(index)]


def keep_rows(img, r: int, *, fill: float = -1.0, axis: int = -3):
    """Same shape as ``img``; rows 0, r, 2r, ... kept, every other row set to ``fill``.

    With the default fill -1 this is the image a sparse sensor with every r-th beam would give,
    laid out on the dense grid. numpy or jax.
    """
    r = _check_ratio(r, "keep_rows")
    xp = jnp if _is_jax(img) else np
    img = xp.asarray(img)
    _check_axis(img, axis, "keep_rows")
    height = img.shape[axis]
    shape = [1] * img.ndim
    shape[axis] = height
    kept = row_is_kept(height, r).reshape(shape)
    return xp.where(kept, img, xp.asarray(fill, dtype=img.dtype))

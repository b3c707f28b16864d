"""Interpolation baselines (the paper's group I): nearest, bilinear and bicubic ROW interpolation.

The sparse image holds rows 0, r, 2r, … of the dense image (`sparse_rows`); `interpolate_rows`
fills the rows in between along the elevation axis, column by column and channel by channel
(azimuth is untouched, so its wrap-around does not matter). Pure `jax.numpy`, jittable (`ratio`,
`method`, `domain`, `spec`, `cubic_a` static) and vmappable; any leading batch axes work.

Geometry: dense row i sits at sparse coordinate y = i / r, so sparse row k *is* dense row k·r.
The known rows are copied bit for bit. (PyTorch's ``F.interpolate(..., align_corners=False)``
uses half-pixel centres instead, which shifts every output row by (r − 1) / (2r) of a sparse row
and does not reproduce the known rows; we do not follow it.) Rows below the last known row,
(h−1)·r + 1 … h·r − 1, have no known row beneath them: taps past the last row are clamped to it
(edge replication), as are taps above row 0 for bicubic.

Kernels: nearest copies the closest known row (ties, at y = k + ½, go to the row below);
bilinear blends the two bracketing rows; bicubic is Keys' cubic convolution over four rows with
parameter ``cubic_a`` (−0.75 as PyTorch / OpenCV; −0.5 as Keys / PIL / MATLAB). Bilinear
reproduces linear ramps exactly; Keys with a = −0.5 reproduces quadratics (away from the edges),
while any other a reproduces only constants (a = −0.75 bends even a linear ramp slightly); no
4-tap cubic-convolution kernel reproduces general cubics (a 4-point Lagrange kernel would).

Domains (what is interpolated):

* ``"normalized"`` (default) — the normalised image is treated as a plain 2-channel image, as
  standard image interpolation of the range image would (our reading of the paper's baselines,
  whose numbers are reused from R2DM's paper and whose code is not public). The invalid marker
  −1 is blended like any value: between a valid pixel and an invalid one bilinear puts a point
  at a depth between 0 m and the valid depth (in log-depth), i.e. a phantom point in front of
  the surface. Bicubic results are clamped to [−1, 1].
* ``"metric_valid"`` — interpolates depth in metres and reflectance in [0, 1], using only valid
  rows: a pixel is interpolated when every tap is valid (bicubic falls back to bilinear when
  only the two central taps are, and overshoot is clamped to [min_depth, max_depth] and
  [0, 1]); otherwise it takes the nearest known row's value unchanged (which may be invalid).
  Results are re-normalised with `lidarup_jax.geometry.projection.normalize`. Validity and metres
  follow `lidarup_jax.evaluation.metrics.denormalize_r2dm` (as the evaluation does).

Nearest is the same in both domains (it only copies values).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from lidarup_jax.checks import positive_int
from lidarup_jax.evaluation.metrics.image import denormalize_r2dm
from lidarup_jax.geometry.projection import normalize, thin_rows
from lidarup_jax.model.config import ImageSpec

__all__ = ["METHODS", "DOMAINS", "sparse_rows", "interpolation_taps", "interpolate_rows"]

METHODS = ("nearest", "bilinear", "bicubic")
DOMAINS = ("normalized", "metric_valid")


def sparse_rows(dense, ratio: int):
    """Rows 0, r, 2r, … of a dense image: (..., H, W, C) -> (..., H / r, W, C)."""
    ratio = positive_int(ratio, "ratio", where="sparse_rows")
    if dense.ndim < 3:
        raise ValueError(f"sparse_rows: image must be (..., H, W, C), got shape {dense.shape}")
    if dense.shape[-3] % ratio:
        raise ValueError(f"sparse_rows: height {dense.shape[-3]} is not divisible by ratio {ratio}")
    return thin_rows(dense, ratio, axis=-3)


def _keys(x: np.ndarray, a: float) -> np.ndarray:
    x = np.abs(x)
    inner = (a + 2) * x**3 - (a + 3) * x**2 + 1
    outer = a * x**3 - 5 * a * x**2 + 8 * a * x - 4 * a
    return np.where(x <= 1, inner, np.where(x < 2, outer, 0.0))


def interpolation_taps(h: int, ratio: int, method: str, cubic_a: float = -0.75):
    """Static tap table of row interpolation from h sparse rows to h·ratio dense rows.

    Returns:
      taps (H, K) int32 sparse-row indices (clamped to [0, h−1]), weights (H, K) float32
      (each row sums to 1), known (H,) bool (dense rows that are sparse rows), K = 1 / 2 / 4.
    """
    ratio = positive_int(ratio, "ratio", where="interpolation_taps")
    if method not in METHODS:
        raise ValueError(f"interpolation_taps: unknown method {method!r}; known: {METHODS}")
    if h < 1:
        raise ValueError("interpolation_taps: need at least one sparse row")
    i = np.arange(h * ratio)
    k = i // ratio
    t = (i % ratio) / ratio
    if method == "nearest":
        taps = np.floor(i / ratio + 0.5).astype(np.int64)[:, None]
        weights = np.ones((len(i), 1))
    elif method == "bilinear":
        taps = np.stack([k, k + 1], 1)
        weights = np.stack([1 - t, t], 1)
    else:
        taps = np.stack([k - 1, k, k + 1, k + 2], 1)
        weights = _keys(np.stack([1 + t, t, 1 - t, 2 - t], 1), cubic_a)
    taps = np.clip(taps, 0, h - 1).astype(np.int32)
    return taps, weights.astype(np.float32), (i % ratio) == 0


def _gather(x, taps: np.ndarray):
    """x (..., h, W, C), taps (H, K) -> (..., H, K, W, C)."""
    g = jnp.take(x, jnp.asarray(taps.reshape(-1)), axis=-3)
    return g.reshape(x.shape[:-3] + taps.shape + x.shape[-2:])


def _matrices(h: int, taps: np.ndarray, weights: np.ndarray):
    """Dense (H, h) interpolation matrix and tap-incidence matrix (1 where a sparse row is a tap).

    A row interpolation is then one small matmul along the row axis, far faster in XLA than a
    gather followed by a weighted sum over taps.
    """
    rows = np.repeat(np.arange(taps.shape[0]), taps.shape[1])
    weight = np.zeros((taps.shape[0], h), np.float64)
    np.add.at(weight, (rows, taps.reshape(-1)), weights.reshape(-1).astype(np.float64))
    incidence = np.zeros_like(weight)
    incidence[rows, taps.reshape(-1)] = 1.0
    return weight.astype(np.float32), incidence.astype(np.float32)


def _apply_rows(matrix: np.ndarray, x, row_axis: int):
    """Apply an (H, h) matrix along `row_axis` of x: (..., h, ...) -> (..., H, ...)."""
    moved = jnp.moveaxis(x, row_axis, -1)
    out = jnp.matmul(moved, jnp.asarray(matrix.T), precision=jax.lax.Precision.HIGHEST)
    return jnp.moveaxis(out, -1, row_axis)


def interpolate_rows(
    sparse,
    ratio: int,
    method: str = "bilinear",
    *,
    domain: str = "normalized",
    spec: ImageSpec = ImageSpec(),
    cubic_a: float = -0.75,
):
    """Upsample a sparse range image along its rows by `ratio`.

    Args:
      sparse: (..., h, W, 2) normalised image in [−1, 1] holding rows 0, r, 2r, … of the dense
        image (e.g. `sparse_rows(dense, r)`); invalid pixels are −1 in both channels.
      ratio: integer upsampling factor r (static).
      method: ``"nearest"``, ``"bilinear"`` or ``"bicubic"``.
      domain: ``"normalized"`` (plain image interpolation, default) or ``"metric_valid"``
        (metres, only valid rows blended); see the module docstring.
      spec: ImageSpec (only the depth range is used, by ``"metric_valid"``).
      cubic_a: Keys' parameter for bicubic.
    Returns:
      (..., h·r, W, 2) float32 normalised image; rows 0, r, 2r, … equal `sparse` bit for bit.
    """
    if domain not in DOMAINS:
        raise ValueError(f"interpolate_rows: unknown domain {domain!r}; known: {DOMAINS}")
    sparse = jnp.asarray(sparse, jnp.float32)
    if sparse.ndim < 3 or sparse.shape[-1] != 2:
        raise ValueError(f"interpolate_rows: sparse image must be (..., h, W, 2), got shape {sparse.shape}")
    h = sparse.shape[-3]
    taps, weights, known = interpolation_taps(h, ratio, method, cubic_a)
    known_rows = jnp.repeat(sparse, ratio, axis=-3)  # dense row i -> sparse row i // r
    near_taps, _, _ = interpolation_taps(h, ratio, "nearest")
    nearest = _gather(sparse, near_taps)[..., 0, :, :]
    if method == "nearest":
        out = nearest
    elif domain == "normalized":
        weight, _ = _matrices(h, taps, weights)
        out = jnp.clip(_apply_rows(weight, sparse, -3), -1.0, 1.0)
    else:
        depth, refl = denormalize_r2dm(sparse, spec)  # (..., h, W)
        invalid = (depth <= 0).astype(jnp.float32)
        weight, incidence = _matrices(h, taps, weights)
        d = _apply_rows(weight, depth, -2)
        r = _apply_rows(weight, refl, -2)
        use = _apply_rows(incidence, invalid, -2) < 0.5  # every tap valid
        if method == "bicubic":
            # Fall back to bilinear between the two central taps where only those are valid.
            lin_taps, lin_w, _ = interpolation_taps(h, ratio, "bilinear")
            l_weight, l_incidence = _matrices(h, lin_taps, lin_w)
            l_use = _apply_rows(l_incidence, invalid, -2) < 0.5
            d = jnp.where(use, d, _apply_rows(l_weight, depth, -2))
            r = jnp.where(use, r, _apply_rows(l_weight, refl, -2))
            use = use | l_use
        d = jnp.clip(d, spec.min_depth, spec.max_depth)
        r = jnp.clip(r, 0.0, 1.0)
        out = jnp.where(use[..., None], normalize(d, r, spec), nearest)
    known_b = jnp.asarray(known).reshape((-1, 1, 1))
    return jnp.where(known_b, known_rows, out)

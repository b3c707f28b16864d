"""Per-row statistics of a dense range image whose rows 0, r, 2r, … are real and the others
generated: how an upsampled scan of a sensor without ground truth is judged
(`experiments.other_sensors`).

`row_statistics` gives per row the fraction of pixels with a return, the median / 90th-percentile
depth [m] and the mean reflectance; `step_statistics` the depth step [m] from each generated pixel
to the real pixels above and below it against the step between those two real pixels, and the
share of generated pixels outside their depth bracket; `summarize_rows` pools both over the real,
interior generated and extrapolated rows; `empty_rows` finds generated rows left empty between
returning real rows. `fill_image` is the validity-aware linear interpolation of the real rows, the
reference every model is compared with.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from lidarup_jax.diffusion.prior import column_fill
from lidarup_jax.geometry.projection import denormalize, row_is_kept

__all__ = ["BRACKET_TOL", "row_statistics", "step_statistics", "summarize_rows", "empty_rows", "fill_image", "image_parts"]

BRACKET_TOL = 0.05  # a generated depth more than 5 % outside its two real neighbours is "outside"


# --------------------------------------------------------------------------------------------
# Per-row statistics of a dense image
# --------------------------------------------------------------------------------------------


def _row_sets(height: int, ratio: int):
    """Boolean (H,) masks: real rows (0, r, 2r, ...), interior generated rows (a real row above and
    below) and extrapolated rows (after the last real row)."""
    real = np.asarray(row_is_kept(height, ratio))
    last_real = (height - 1) // ratio * ratio
    rows = np.arange(height)
    return real, ~real & (rows < last_real), ~real & (rows > last_real)


def row_statistics(depth_m, reflectance, valid) -> dict:
    """Per-row statistics of an (H, W) range image.

    Args:
      depth_m: (H, W) depth [m]; reflectance: (H, W) in [0, 1]; valid: (H, W) bool (a return).
    Returns:
      dict of (H,) float64 arrays: ``return_fraction`` (valid pixels / W), ``median_depth_m``,
      ``p90_depth_m`` and ``mean_reflectance`` over the row's valid pixels (NaN for a row
      without a return).
    """
    depth = np.asarray(depth_m, np.float64)
    refl = np.asarray(reflectance, np.float64)
    valid = np.asarray(valid, bool)
    if depth.ndim != 2 or depth.shape != refl.shape or depth.shape != valid.shape:
        raise ValueError(f"row_statistics: need (H, W) depth, reflectance and valid, got {depth.shape}, {refl.shape}, {valid.shape}")
    h = depth.shape[0]
    out = {k: np.full(h, np.nan) for k in ("median_depth_m", "p90_depth_m", "mean_reflectance")}
    out["return_fraction"] = valid.mean(axis=1)
    for i in range(h):
        d = depth[i, valid[i]]
        if d.size:
            out["median_depth_m"][i] = np.median(d)
            out["p90_depth_m"][i] = np.percentile(d, 90.0)
            out["mean_reflectance"][i] = refl[i, valid[i]].mean()
    return out


def step_statistics(depth_m, valid, ratio: int, tol: float = BRACKET_TOL) -> dict:
    """Depth steps between generated rows and the real rows around them (a plausibility check).

    Real rows are 0, r, 2r, ...; an interior generated row g lies between the real rows
    a = r floor(g / r) and b = a + r. Over the columns where the rows involved have a return:

    * ``gen_step_m``: median |d_g - d_a| and |d_g - d_b| (both neighbours pooled);
    * ``real_step_m``: median |d_b - d_a| over the pairs of adjacent real rows;
    * ``step_ratio``: gen_step_m / real_step_m (a generated row on a smooth surface halfway
      between its real rows gives about 1/2 at r = 2; a row as noisy as a new beam gives ~1);
    * ``outside_fraction``: fraction of generated pixels (g, a, b all returning) whose depth
      lies outside [min(d_a, d_b) (1 - tol), max(d_a, d_b) (1 + tol)]: off the surface the two
      real beams span (linear interpolation gives 0);
    * ``pixels``: the number of generated pixels with both neighbours returning.

    Args:
      depth_m: (H, W) depth [m]; valid: (H, W) bool; ratio: r >= 2; tol: relative bracket slack.
    """
    depth = np.asarray(depth_m, np.float64)
    valid = np.asarray(valid, bool)
    r = int(ratio)
    if depth.ndim != 2 or depth.shape != valid.shape:
        raise ValueError(f"step_statistics: need (H, W) depth and valid, got {depth.shape}, {valid.shape}")
    if r < 2:
        raise ValueError(f"step_statistics: ratio must be >= 2 (there are no generated rows at {ratio})")
    _, interior, _ = _row_sets(depth.shape[0], r)
    gen_steps, inside, real_steps = [], [], []
    for a in range(0, depth.shape[0] - r, r):
        b = a + r
        both = valid[a] & valid[b]
        real_steps.append(np.abs(depth[b] - depth[a])[both])
        lo = np.minimum(depth[a], depth[b]) * (1.0 - tol)
        hi = np.maximum(depth[a], depth[b]) * (1.0 + tol)
        for g in range(a + 1, b):
            if not interior[g]:
                continue
            for n in (a, b):
                m = valid[g] & valid[n]
                gen_steps.append(np.abs(depth[g] - depth[n])[m])
            m = valid[g] & both
            inside.append(((depth[g] >= lo) & (depth[g] <= hi))[m])
    gen = np.concatenate(gen_steps) if gen_steps else np.zeros(0)
    real = np.concatenate(real_steps) if real_steps else np.zeros(0)
    ins = np.concatenate(inside) if inside else np.zeros(0, bool)
    gen_med = float(np.median(gen)) if gen.size else math.nan
    real_med = float(np.median(real)) if real.size else math.nan
    return {
        "gen_step_m": gen_med,
        "real_step_m": real_med,
        "step_ratio": gen_med / real_med if real_med > 0 else math.nan,
        "outside_fraction": float(1.0 - ins.mean()) if ins.size else math.nan,
        "pixels": int(ins.size),
    }


def _pooled(depth, refl, valid, rows) -> dict:
    """Return fraction, median / p90 depth and mean reflectance pooled over the rows ``rows``."""
    v = valid[rows]
    d, f = depth[rows][v], refl[rows][v]
    return {
        "return_fraction": float(v.mean()) if v.size else math.nan,
        "median_depth_m": float(np.median(d)) if d.size else math.nan,
        "p90_depth_m": float(np.percentile(d, 90.0)) if d.size else math.nan,
        "mean_reflectance": float(f.mean()) if f.size else math.nan,
    }


def summarize_rows(depth_m, reflectance, valid, ratio: int) -> dict:
    """Scan-level summary: pooled statistics of the real rows, the interior generated rows and the
    extrapolated rows (`_pooled`), and the `step_statistics` of the generated rows."""
    depth = np.asarray(depth_m, np.float64)
    refl = np.asarray(reflectance, np.float64)
    valid = np.asarray(valid, bool)
    real, interior, extra = _row_sets(depth.shape[0], ratio)
    return {
        "real": _pooled(depth, refl, valid, real),
        "generated": _pooled(depth, refl, valid, interior),
        "extrapolated": _pooled(depth, refl, valid, extra),
        "steps": step_statistics(depth, valid, ratio),
    }



# --------------------------------------------------------------------------------------------
# The fill reference and image parts
# --------------------------------------------------------------------------------------------


_column_fill = jax.jit(column_fill, static_argnames=("spec",))  # one compilation instead of op-by-op dispatch


def fill_image(sparse: np.ndarray, ratio: int, spec) -> np.ndarray:
    """(H, W, 2) ``fill`` (validity-aware linear interpolation) of (H/r, W, 2) sparse rows."""
    h = sparse.shape[0] * ratio
    dense = np.full((1, h, sparse.shape[1], 2), -1.0, np.float32)
    dense[0, ::ratio] = sparse
    mask = np.broadcast_to(~np.asarray(row_is_kept(h, ratio))[None, :, None], dense.shape[:3]).astype(np.float32)
    return np.asarray(_column_fill(jnp.asarray(dense), jnp.asarray(mask), spec=spec))[0]


def image_parts(img, spec):
    depth, refl, valid = (np.asarray(a) for a in denormalize(np.asarray(img), spec))
    return np.where(valid, depth, 0.0), np.where(valid, refl, 0.0), valid


def empty_rows(return_fraction, ratio: int, *, empty: float = 0.1, full: float = 0.5) -> np.ndarray:
    """Indices of the generated rows that are (nearly) empty between returning real rows: return
    fraction < ``empty`` while every real row around them returns on > ``full`` of its pixels
    (extrapolated rows count with the one real row above them)."""
    frac = np.asarray(return_fraction, np.float64)
    h, r = frac.size, int(ratio)
    out = []
    for g in range(h):
        if g % r == 0 or frac[g] >= empty:
            continue
        a = g - g % r
        around = [a] + ([a + r] if a + r < h else [])
        if all(frac[n] > full for n in around):
            out.append(g)
    return np.asarray(out, np.int64)

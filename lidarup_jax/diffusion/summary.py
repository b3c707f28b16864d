"""Summaries of K samples of the same scan: one image, a per-pixel depth spread, and a filter.

`summarize_samples` is the one reduction of K samples (used by `lidarup_jax.evaluation` for its
``ours@N/mean{K}`` entries and by `lidarup_jax.cloud` for the points it writes). Its ``rule``
says how a pixel where only some samples have a return is treated:

* ``"all"`` (the default; the evaluation's): every sample counts. ``mean`` is the mean of the
  normalised samples (a log-depth mean) and ``depth_std_m`` the standard deviation of their
  depth in metres, a sample with no return counting as 0 m (so ray-drop disagreement shows up
  as a large spread, which `filter_uncertain` then drops).
* ``"majority"`` (point clouds): a pixel is valid when more than half of the samples have a
  return there; its depth [m] and reflectance are the means over those samples and
  ``depth_std_m`` their depth standard deviation; invalid pixels are 0 (-1 in ``mean``).

Either way a pixel where every sample is identical (a known pixel) has spread exactly 0 and
keeps that value exactly. numpy in, numpy out (float64 arithmetic, float32 results).
"""

from __future__ import annotations

import numpy as np

from lidarup_jax.geometry.projection import denormalize, normalize

__all__ = ["SUMMARY_RULES", "summarize_samples", "filter_uncertain"]

SUMMARY_RULES = ("all", "majority")


def _over_all(samples, depth, refl, valid, spec):
    identical = np.all(depth == depth[:1], axis=0)  # known pixels: exactly 0, not round-off
    std = np.where(identical, 0.0, np.std(depth.astype(np.float64), axis=0))
    mean = np.where(identical[..., None], samples[0], np.mean(samples.astype(np.float64), axis=0))
    m_depth, m_refl, m_valid = denormalize(mean.astype(np.float32), spec)
    return mean, np.asarray(m_depth), np.asarray(m_refl), np.asarray(m_valid), std


def _over_majority(depth, refl, valid, spec):
    k = depth.shape[0]
    count = valid.sum(axis=0)
    ok = 2 * count > k
    n = np.maximum(count, 1).astype(np.float64)
    mean_d = np.where(valid, depth, 0.0).astype(np.float64).sum(axis=0) / n
    mean_r = np.where(valid, refl, 0.0).sum(axis=0) / n
    var = np.where(valid, (depth - mean_d[None]) ** 2, 0.0).sum(axis=0) / n
    zero = np.zeros_like(mean_d)
    mean_d, mean_r = np.where(ok, mean_d, zero), np.where(ok, mean_r, zero)
    std = np.where(ok, np.sqrt(np.maximum(var, 0.0)), zero)
    mean = np.where(ok[..., None], np.asarray(normalize(mean_d, mean_r, spec)), -1.0)
    return mean, mean_d, mean_r, ok, std


def summarize_samples(samples, spec, *, rule: str = "all") -> dict:
    """One summary of K samples per pixel (see the module docstring for ``rule``).

    Args:
      samples: (K, ..., H, W, 2) normalised samples (e.g. `lidarup_jax.diffusion.sampling.upsample_samples`'s
        (K, B, H, W, 2)); spec: the model's ImageSpec (depth limits).
      rule: "all" or "majority".
    Returns:
      dict of float32 numpy arrays (bool for ``valid``), ``...`` the batch axes: ``mean``
      (..., H, W, 2) normalised, ``depth_m`` and ``reflectance`` (..., H, W) the summary's
      depth [m] and reflectance, ``valid`` (..., H, W), ``depth_std_m`` (..., H, W) [m].
    """
    if rule not in SUMMARY_RULES:
        raise ValueError(f"summarize_samples: unknown rule {rule!r}; known: {SUMMARY_RULES}")
    samples = np.asarray(samples, np.float32)
    if samples.ndim < 4 or samples.shape[0] < 1:
        raise ValueError(f"summarize_samples: need samples (K, ..., H, W, C) with K >= 1, got {samples.shape}")
    depth, refl, valid = (np.asarray(a) for a in denormalize(samples, spec))
    if rule == "all":
        mean, d, r, ok, std = _over_all(samples, depth, refl, valid, spec)
    else:
        mean, d, r, ok, std = _over_majority(depth, refl, valid, spec)
    f32 = np.float32
    return {"mean": mean.astype(f32), "depth_m": d.astype(f32), "reflectance": r.astype(f32), "valid": ok,
            "depth_std_m": std.astype(f32)}


def filter_uncertain(image, depth_std_m, max_std_m: float | None = None, max_relative_std: float | None = 0.05, spec=None):
    """Mark pixels whose depth spread is large as invalid (-1 in both channels).

    A pixel is dropped when its depth std exceeds `max_std_m` metres, or exceeds
    `max_relative_std` times its (mean) depth; `spec` is needed for the relative test.
    Known pixels have zero spread and are never dropped.

    Args:
      image: (B, H, W, 2) normalised (e.g. the mean of `summarize_samples`);
      depth_std_m: (B, H, W). Returns (filtered image, dropped (B, H, W) bool).
    """
    image = np.asarray(image)
    depth_std_m = np.asarray(depth_std_m)
    drop = np.zeros(image.shape[:-1], bool)
    if max_std_m is not None:
        drop = drop | (depth_std_m > max_std_m)
    if max_relative_std is not None:
        if spec is None:
            raise ValueError("filter_uncertain: the relative threshold needs spec=")
        depth, _, _ = denormalize(image, spec)
        drop = drop | (depth_std_m > max_relative_std * np.maximum(np.asarray(depth), 1e-6))
    return np.where(drop[..., None], np.asarray(-1.0, image.dtype), image), drop

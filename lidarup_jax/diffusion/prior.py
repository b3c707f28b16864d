"""A validity-aware interpolation prior that the residual model refines.

With ``ModelConfig.prior = "column_fill"`` the network receives, besides the noisy image, a
cheap estimate of the dense image made from the known pixels only, and the diffusion runs on
the residual ``x - prior`` (`lidarup_jax.diffusion.training`, `lidarup_jax.diffusion.sampling`). The generative
model then spends its capacity on what interpolation gets wrong (object boundaries, ray drop,
thin structures) instead of re-learning smooth surfaces from noise.

The arithmetic of that split lives here, for training and sampling alike: `residual` is what the
chain diffuses (``image - prior``), `compose` turns a sample of it back into an image
(``prior + residual``) and `residual_clip` bounds x̂₀ so that ``prior + x̂₀`` stays in [-1, 1].
Each takes ``prior=None`` for a plain model and is then the identity (or the plain clip).

`column_fill` works for any mask, not only row masks: every generated pixel looks up the
nearest known pixel above and below it in its column (azimuth is never mixed) and

* both valid: blends them linearly in the normalised domain (log-depth, reflectance) by row
  distance;
* one valid: copies the valid one (ray drop in a known row does not erase the surface);
* none valid, or no known pixel on that side and the other invalid: invalid (-1, -1).

Pixels with no known pixel above (below) take the one below (above). Known pixels are copied
bit for bit, so the residual there is exactly 0. Pure `jax.numpy`, jittable (``spec`` static).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from lidarup_jax.geometry.projection import validity_threshold
from lidarup_jax.model.config import ImageSpec

__all__ = ["PRIORS", "column_fill", "compute_prior", "residual", "compose", "residual_clip"]

PRIORS = ("none", "column_fill")


def column_fill(image, mask, spec: ImageSpec = ImageSpec()):
    """Validity-aware column interpolation of the known pixels.

    Args:
      image: (B, H, W, C) normalised range image (depth channel first); values under
        ``mask = 1`` are ignored.
      mask: (B, H, W) float or bool, 1 = generated (unknown), 0 = known.
      spec: image geometry (only the depth limits, for the validity threshold).
    Returns:
      (B, H, W, C) float32 in [-1, 1]; equals ``image`` where ``mask = 0``.
    """
    image = jnp.asarray(image, jnp.float32)
    known = jnp.asarray(mask) < 0.5  # (B, H, W)
    if image.ndim != 4 or known.shape != image.shape[:3]:
        raise ValueError(f"column_fill: need image (B,H,W,C) and mask (B,H,W), got {image.shape} and {known.shape}")
    height = image.shape[1]
    rows = jnp.arange(height, dtype=jnp.int32)[None, :, None]
    above = jax.lax.cummax(jnp.where(known, rows, -1), axis=1)  # nearest known row <= i, or -1
    below = jax.lax.cummin(jnp.where(known, rows, height), axis=1, reverse=True)  # >= i, or H
    has_above, has_below = above >= 0, below < height

    def take(idx):
        idx = jnp.clip(idx, 0, height - 1)
        return jnp.take_along_axis(image, idx[..., None], axis=1)

    v_above, v_below = take(above), take(below)
    threshold = validity_threshold(spec)
    ok_above = has_above & (v_above[..., 0] > threshold)
    ok_below = has_below & (v_below[..., 0] > threshold)
    gap = jnp.maximum(below - above, 1).astype(jnp.float32)
    w = ((rows - above).astype(jnp.float32) / gap)[..., None]  # 0 at the row above, 1 below
    blend = (1.0 - w) * v_above + w * v_below
    invalid = jnp.full_like(image, -1.0)
    filled = jnp.where(
        (ok_above & ok_below)[..., None],
        blend,
        jnp.where(ok_above[..., None], v_above, jnp.where(ok_below[..., None], v_below, invalid)),
    )
    return jnp.where(known[..., None], image, jnp.clip(filled, -1.0, 1.0))


def compute_prior(name: str, image, mask, spec: ImageSpec):
    """The prior named by ``ModelConfig.prior`` (None for ``"none"``); shapes as `column_fill`."""
    if name == "none":
        return None
    if name == "column_fill":
        return column_fill(image, mask, spec)
    raise ValueError(f"unknown prior {name!r}; known: {PRIORS}")


def residual(image, prior):
    """What the diffusion runs on: ``image - prior`` (``image`` itself when ``prior`` is None).

    Shapes (B, H, W, C) each. Exactly 0 on known pixels, where `column_fill` copies the image.
    """
    return image if prior is None else image - prior


def compose(residual_image, prior, *, clamp: bool = False):
    """The image of a residual sample: ``prior + residual_image`` (unchanged when ``prior`` is
    None), clipped to [-1, 1] with ``clamp``. Shapes (B, H, W, C)."""
    image = residual_image if prior is None else prior + residual_image
    return jnp.clip(image, -1.0, 1.0) if clamp else image


def residual_clip(prior, clip_x0: bool):
    """The x̂₀ clip for `lidarup_jax.diffusion.schedule`'s reverse steps: ``clip_x0`` (True: [-1, 1])
    for a plain model; for a residual one the per-pixel bounds ``(-1 - prior, 1 - prior)`` (or
    False), so that ``prior + x̂₀`` stays in [-1, 1]."""
    if prior is None:
        return clip_x0
    return (-1.0 - prior, 1.0 - prior) if clip_x0 else False

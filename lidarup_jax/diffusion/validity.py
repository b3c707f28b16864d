"""The validity channel of a model with ``ModelConfig.validity_channel``: where the sensor returns.

Such a model diffuses three channels: depth, reflectance and validity (+1: the pixel has a
return, -1: it has none). Images in and out of the sampler stay (B, H, W, 2) (depth,
reflectance; no return = (-1, -1)):

* `add_validity` derives the channel from the depth on the way in (the known pixels, the
  training truth);
* `read_validity` turns a (B, H, W, 3) sample into an image: reading ``"drop"`` says "no return"
  where the validity channel is below 0 (what the ``seed`` protocol rewards: the sensor's look,
  ray drop included), ``"keep"`` ignores it and keeps every surface (what ``masked`` rewards: a
  dense cloud);
* `read_generated` reads one raw chain (``sample_inpaint(..., reading="raw")``) on its generated
  pixels and keeps the known ones exactly, so that one chain gives both readings.

Under the l1_x0 objective the validity estimate is trained with an L1 error against ±1, whose
minimiser is the more likely of the two: the reading drops a pixel when a return is less likely
than not.
"""

from __future__ import annotations

import jax.numpy as jnp

from lidarup_jax.geometry.projection import validity_threshold

__all__ = ["READINGS", "add_validity", "read_validity", "read_generated"]

READINGS = ("drop", "keep")


def add_validity(image, spec):
    """(B, H, W, 2) normalised image -> (B, H, W, 3) with the validity channel (+1 where the
    depth is above `validity_threshold(spec)`, else -1)."""
    image = jnp.asarray(image, jnp.float32)
    valid = jnp.where(image[..., :1] > validity_threshold(spec), 1.0, -1.0)
    return jnp.concatenate([image[..., :2], valid], axis=-1)


def read_validity(image3, reading: str = "drop"):
    """(B, H, W, 3) -> (B, H, W, 2): depth and reflectance, with (-1, -1) where the validity
    channel is below 0 for ``reading="drop"``; unchanged surfaces for ``"keep"``."""
    if reading not in READINGS:
        raise ValueError(f"unknown validity reading {reading!r}; known: {READINGS}")
    image = image3[..., :2]
    if reading == "keep":
        return image
    return jnp.where(image3[..., 2:3] < 0.0, -1.0, image)


def read_generated(raw, known, generate, reading: str = "drop"):
    """An image from a raw sample: ``read_validity(raw, reading)`` where ``generate`` is true,
    ``known`` (the input image, exactly) elsewhere.

    Args:
      raw: (..., H, W, 3) sample with its validity channel, or (..., H, W, 2) of a model without
        one (returned unchanged: it has one reading).
      known: (..., H, W, 2) the image whose known pixels the result keeps.
      generate: (..., H, W) or (..., H, W, 1) bool, the generated pixels.
    Returns (..., H, W, 2).
    """
    if raw.shape[-1] == 2:
        return raw
    generate = jnp.asarray(generate)
    if generate.ndim == raw.ndim - 1:
        generate = generate[..., None]
    return jnp.where(generate, read_validity(raw, reading), known)

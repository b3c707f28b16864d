"""Inpainting masks as pure functions of a PRNG key (jittable and vmappable).

Convention everywhere in this project: mask = 1 on pixels the model generates (missing),
0 on known pixels. Masks are float32 of shape (H, W) for one sample, (B, H, W) for a batch.

Families (the paper's Palette-style training masks):
  simple   straight rows, each masked with probability p, p ~ U(simple_p)
  jitter   random-walk lines running across the columns from start rows chosen with
           probability q ~ U(jitter_start_p), drifting one row up or down at a column with
           probability `JITTER_DRIFT_P`, thickness drawn from jitter_thickness (rows)
  pepper   every pixel masked with probability p ~ U(pepper_p)
  upsample rows i with i mod k != 0 masked (rows 0, k, 2k, ... kept); k drawn from
           upsample_factors per sample
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from lidarup_jax.config import MASK_FAMILIES, MaskConfig

__all__ = [
    "JITTER_DRIFT_P",
    "simple_lines_mask",
    "jitter_lines_mask",
    "pepper_mask",
    "upsample_mask",
    "random_upsample_mask",
    "sample_mask",
    "sample_masks",
]

JITTER_DRIFT_P = 0.1  # probability that a jitter line moves one row at a given column


def _uniform(key, lo_hi):
    lo, hi = lo_hi
    return jax.random.uniform(key, (), minval=lo, maxval=hi)


def simple_lines_mask(key, height: int, width: int, p_range=(0.1, 0.8)):
    """(H, W) mask of whole rows, each masked with probability p ~ U(p_range)."""
    kp, kr = jax.random.split(key)
    p = _uniform(kp, p_range)
    rows = jax.random.bernoulli(kr, p, (height,))
    return jnp.broadcast_to(rows[:, None], (height, width)).astype(jnp.float32)


def jitter_lines_mask(key, height: int, width: int, start_p_range=(0.1, 0.4), thickness=(1, 2)):
    """(H, W) mask of random-walk lines across the columns.

    Every row starts a line with probability q ~ U(start_p_range). A line's row drifts by +-1
    at each column with probability JITTER_DRIFT_P (clipped to the image), and covers
    `thick` rows from its current row, thick ~ U{thickness[0], ..., thickness[1]}.
    """
    kq, ks, kstep, kdir, kt = jax.random.split(key, 5)
    q = _uniform(kq, start_p_range)
    starts = jax.random.bernoulli(ks, q, (height,))  # (L=H,) one candidate line per row
    move = jax.random.bernoulli(kstep, JITTER_DRIFT_P, (height, width))
    direction = jnp.where(jax.random.bernoulli(kdir, 0.5, (height, width)), 1, -1)
    steps = (move * direction).at[:, 0].set(0)
    pos = jnp.clip(jnp.arange(height)[:, None] + jnp.cumsum(steps, axis=1), 0, height - 1)  # (L, W)
    thick = jax.random.randint(kt, (height,), thickness[0], thickness[1] + 1)  # (L,)
    rows = jnp.arange(height)[:, None, None]  # (H, 1, 1)
    covered = (rows >= pos[None]) & (rows < pos[None] + thick[None, :, None])  # (H, L, W)
    return jnp.any(covered & starts[None, :, None], axis=1).astype(jnp.float32)


def pepper_mask(key, height: int, width: int, p_range=(0.1, 0.8)):
    """(H, W) mask with every pixel masked independently with probability p ~ U(p_range)."""
    kp, kx = jax.random.split(key)
    p = _uniform(kp, p_range)
    return jax.random.bernoulli(kx, p, (height, width)).astype(jnp.float32)


def upsample_mask(height: int, width: int, factor):
    """(H, W) row-upsampling mask: rows i with i mod factor != 0 are masked (1).

    `factor` may be a Python int or a traced integer scalar.
    """
    rows = jnp.mod(jnp.arange(height), factor) != 0
    return jnp.broadcast_to(rows[:, None], (height, width)).astype(jnp.float32)


def random_upsample_mask(key, height: int, width: int, factors=(2, 4, 8)):
    """(H, W) upsampling mask with the factor drawn uniformly from `factors`."""
    k = jax.random.choice(key, jnp.asarray(factors, jnp.int32))
    return upsample_mask(height, width, k)


def _family_fn(name: str, cfg: MaskConfig, height: int, width: int):
    if name == "simple":
        return lambda k: simple_lines_mask(k, height, width, cfg.simple_p)
    if name == "jitter":
        return lambda k: jitter_lines_mask(k, height, width, cfg.jitter_start_p, cfg.jitter_thickness)
    if name == "pepper":
        return lambda k: pepper_mask(k, height, width, cfg.pepper_p)
    if name == "upsample":
        return lambda k: random_upsample_mask(k, height, width, cfg.upsample_factors)
    raise ValueError(f"unknown mask family {name!r}; known: {MASK_FAMILIES}")


def sample_mask(key, cfg: MaskConfig, height: int, width: int, family=None):
    """One (H, W) training mask from the configured mixture.

    Args:
      family: optional integer index into `cfg.families` (may be traced); drawn uniformly from
        the key when None. An unconditional config (no families) gives all ones.
    """
    if cfg.unconditional:
        return jnp.ones((height, width), jnp.float32)
    kf, km = jax.random.split(key)
    branches = [_family_fn(name, cfg, height, width) for name in cfg.families]
    if len(branches) == 1:
        return branches[0](km)
    if family is None:
        family = jax.random.randint(kf, (), 0, len(branches))
    return jax.lax.switch(family, branches, km)


def sample_masks(key, cfg: MaskConfig, batch: int, height: int, width: int):
    """(B, H, W) masks. With ``cfg.mixing == "per_batch"`` (the authors' code) one family is
    drawn for the whole batch; with "per_sample" each sample draws its own."""
    kf, kb = jax.random.split(key)
    keys = jax.random.split(kb, batch)
    if cfg.mixing == "per_batch" and len(cfg.families) > 1:
        family = jax.random.randint(kf, (), 0, len(cfg.families))
        return jax.vmap(lambda k: sample_mask(k, cfg, height, width, family))(keys)
    return jax.vmap(lambda k: sample_mask(k, cfg, height, width))(keys)

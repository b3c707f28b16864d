"""Inpainting masks as pure functions of a PRNG key (jittable and vmappable).

Convention everywhere in this project: mask = 1 on pixels the model generates (missing),
0 on known pixels. Masks are float32 of shape (H, W) for one sample, (B, H, W) for a batch.

Families (the paper's Palette-style training masks):
  simple   straight rows, each masked with probability p, p ~ U(simple_p)
  jitter   random-walk lines running across the columns from start rows chosen with
           probability q ~ U(jitter_start_p) (see the two styles below)
  pepper   every pixel masked with probability p ~ U(pepper_p)
  upsample rows i with i mod k != 0 masked (rows 0, k, 2k, ... kept); k drawn per sample

``MaskConfig.style`` picks how they are drawn:

"code" (default): as the authors' training code (Fast-LiDAR ``train.py``, its "mixed" mode)
  draws them. With several families "simple" is never drawn (`MaskConfig.drawn_families`).
  Jitter (`code_jitter_lines_mask`): per sample a block of start rows [r0, r1) and columns
  [c0, c1) with r0 ~ U{0..H//2}, r1 ~ U{H//2..H-1} (likewise c0, c1 over W), one thickness
  t ~ U{jitter_thickness} and two turn factors a, b ~ U(`CODE_JITTER_TURN_P`); each start row
  i starts a line with probability q. A line keeps a row offset s (start 0) and a counter n
  (start 0) and walks the columns c0..c1-1; at each column:
    1. with probability 1/(n+1): n <- n+1 (n < 5) or 0 (n = 5); then if s < 0 it moves back
       up (s+1) with probability max(0, 1 - 10a/(log|s| + 1)), else further out (s-1); if
       s > 0 likewise with b (s-1 back, else s+1);
    2. it paints the 2t rows [i+s-t, i+s+t) of the column, unless they leave the image
       (i+s+t >= H or i+s-t < 0: nothing painted there);
    3. if s = 0 it moves to -1 or +1 with probability `CODE_JITTER_LEAVE_P` each.
  (At |s| = 1 the return probability is 0, so a line that leaves its row goes at least two
  rows out before it can come back.) Upsampling with several factors draws k uniformly from
  the integers min..max (the code's commented-out 2-8x line, ``randint(2, 8)``).
"text": the paper's text, as this project drew them before: every family listed is drawn;
  jitter (`jitter_lines_mask`) lines span the full width, drift one row with probability
  `JITTER_DRIFT_P` per column and are t rows thick (t ~ U{jitter_thickness} per line); k is
  drawn from `upsample_factors` as listed.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from lidarup_jax.geometry.projection import row_is_kept
from lidarup_jax.model.config import MASK_FAMILIES, MaskConfig

__all__ = [
    "JITTER_DRIFT_P",
    "CODE_JITTER_TURN_P",
    "CODE_JITTER_LEAVE_P",
    "simple_lines_mask",
    "jitter_lines_mask",
    "code_jitter_lines_mask",
    "upsample_factors_drawn",
    "pepper_mask",
    "upsample_mask",
    "random_upsample_mask",
    "sample_mask",
    "sample_masks",
]

JITTER_DRIFT_P = 0.1  # "text" style: probability that a jitter line moves one row at a given column
CODE_JITTER_TURN_P = (0.1, 0.2)  # "code" style: range of the per-sample turn factors (up_prob, down_prob)
CODE_JITTER_LEAVE_P = 0.3  # "code" style: probability of leaving offset 0 upwards, and downwards
CODE_JITTER_MAX_COUNT = 5  # "code" style: the walk's change counter cycles 0..5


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


def code_jitter_lines_mask(key, height: int, width: int, start_p_range=(0.1, 0.4), thickness=(1, 2),
                           turn_p_range=CODE_JITTER_TURN_P):
    """(H, W) jitter-line mask as the authors' code draws it (the module docstring has the walk).

    Lines start in a random block of rows [r0, r1) and cover a random block of columns
    [c0, c1); a line of thickness t paints 2t rows. Pure and jittable.
    """
    k_scalars, k_starts, k_draws = jax.random.split(key, 3)
    u = jax.random.uniform(k_scalars, (8,))

    def between(v, lo, hi):  # a uniform integer in lo..hi (inclusive) from v ~ U[0, 1)
        return jnp.minimum(lo + jnp.floor(v * (hi - lo + 1)).astype(jnp.int32), hi)

    def scaled(v, lo_hi):
        return lo_hi[0] + v * (lo_hi[1] - lo_hi[0])

    q = scaled(u[0], start_p_range)
    r0, r1 = between(u[1], 0, height // 2), between(u[2], height // 2, height - 1)
    c0, c1 = between(u[3], 0, width // 2), between(u[4], width // 2, width - 1)
    up, down = scaled(u[5], turn_p_range), scaled(u[6], turn_p_range)
    thick = between(u[7], thickness[0], thickness[1])
    line_rows = jnp.arange(height)
    starts = (jax.random.uniform(k_starts, (height,)) < q) & (line_rows >= r0) & (line_rows < r1)
    draws = jax.random.uniform(k_draws, (width, 4, height))
    return _code_jitter_paint(starts, draws, c0, c1, up, down, thick)


def _code_jitter_paint(starts, draws, c0, c1, up, down, thick):
    """The code-style walk of every candidate line, painted: (H, W) float32.

    Args:
      starts: (H,) bool, row i starts a line.
      draws: (W, 4, H) uniforms in [0, 1): per column and line the gate, back-up, back-down
        and leave-0 draws (steps 1 and 3 of the module docstring).
      c0, c1: the walk covers columns [c0, c1); up, down: turn factors; thick: t (2t rows).
    One `lax.scan` over the W columns carries the (H,) row offsets and counters.
    """
    height = starts.shape[0]
    width = draws.shape[0]
    line_rows = jnp.arange(height)

    def column(carry, inputs):
        shift, count = carry  # (L,) int32 each
        j, u = inputs
        active = (j >= c0) & (j < c1)
        gate = u[0] < 1.0 / (count + 1.0)
        count_new = jnp.where(gate, jnp.where(count < CODE_JITTER_MAX_COUNT, count + 1, 0), count)
        log_s = jnp.log(jnp.maximum(jnp.abs(shift), 1).astype(jnp.float32)) + 1.0
        from_below = jnp.where(u[1] > 10.0 * up / log_s, shift + 1, shift - 1)  # s < 0
        from_above = jnp.where(u[2] > 10.0 * down / log_s, shift - 1, shift + 1)  # s > 0
        moved = jnp.where(shift < 0, from_below, jnp.where(shift > 0, from_above, shift))
        shift_g = jnp.where(gate, moved, shift)
        pos = line_rows + shift_g
        paint = active & (pos + thick < height) & (pos - thick >= 0)
        leave = jnp.where(u[3] < CODE_JITTER_LEAVE_P, -1, jnp.where(u[3] > 1.0 - CODE_JITTER_LEAVE_P, 1, 0))
        shift_next = jnp.where(shift_g == 0, shift_g + leave, shift_g)
        carry = (jnp.where(active, shift_next, shift), jnp.where(active, count_new, count))
        return carry, (pos, paint)

    zeros = jnp.zeros((height,), jnp.int32)
    _, (pos, paint) = jax.lax.scan(column, (zeros, zeros), (jnp.arange(width), draws))  # (W, L) each
    rows = jnp.arange(height)[:, None, None]  # (H, 1, 1)
    covered = (rows >= (pos - thick).T[None]) & (rows < (pos + thick).T[None])  # (H, L, W)
    drawn = covered & (paint.T & starts[:, None])[None]
    return jnp.any(drawn, axis=1).astype(jnp.float32)


def pepper_mask(key, height: int, width: int, p_range=(0.1, 0.8)):
    """(H, W) mask with every pixel masked independently with probability p ~ U(p_range)."""
    kp, kx = jax.random.split(key)
    p = _uniform(kp, p_range)
    return jax.random.bernoulli(kx, p, (height, width)).astype(jnp.float32)


def upsample_mask(height: int, width: int, factor):
    """(H, W) row-upsampling mask: rows i with i mod factor != 0 are masked (1).

    `factor` may be a Python int or a traced integer scalar.
    """
    rows = ~row_is_kept(height, jnp.asarray(factor))  # the row rule of `lidarup_jax.geometry.projection.thin_rows`
    return jnp.broadcast_to(rows[:, None], (height, width)).astype(jnp.float32)


def random_upsample_mask(key, height: int, width: int, factors=(2, 4, 8)):
    """(H, W) upsampling mask with the factor drawn uniformly from `factors`."""
    k = jax.random.choice(key, jnp.asarray(factors, jnp.int32))
    return upsample_mask(height, width, k)


def upsample_factors_drawn(cfg: MaskConfig) -> tuple[int, ...]:
    """The factors k the upsample family draws from (uniformly): `cfg.upsample_factors` for
    style "text"; for style "code" every integer from their min to their max (2-8x: 2..8)."""
    if cfg.style == "code" and len(cfg.upsample_factors) > 1:
        return tuple(range(min(cfg.upsample_factors), max(cfg.upsample_factors) + 1))
    return tuple(cfg.upsample_factors)


def _family_fn(name: str, cfg: MaskConfig, height: int, width: int):
    if name == "simple":
        return lambda k: simple_lines_mask(k, height, width, cfg.simple_p)
    if name == "jitter":
        jitter = code_jitter_lines_mask if cfg.style == "code" else jitter_lines_mask
        return lambda k: jitter(k, height, width, cfg.jitter_start_p, cfg.jitter_thickness)
    if name == "pepper":
        return lambda k: pepper_mask(k, height, width, cfg.pepper_p)
    if name == "upsample":
        factors = upsample_factors_drawn(cfg)
        return lambda k: random_upsample_mask(k, height, width, factors)
    raise ValueError(f"unknown mask family {name!r}; known: {MASK_FAMILIES}")


def sample_mask(key, cfg: MaskConfig, height: int, width: int, family=None):
    """One (H, W) training mask from the configured mixture.

    Args:
      family: optional integer index into `cfg.drawn_families` (may be traced; with style
        "text" that is `cfg.families`); drawn uniformly from the key when None. An
        unconditional config (no families) gives all ones.
    """
    if cfg.unconditional:
        return jnp.ones((height, width), jnp.float32)
    kf, km = jax.random.split(key)
    branches = [_family_fn(name, cfg, height, width) for name in cfg.drawn_families]
    if len(branches) == 1:
        return branches[0](km)
    if family is None:
        family = jax.random.randint(kf, (), 0, len(branches))
    return jax.lax.switch(family, branches, km)


def sample_masks(key, cfg: MaskConfig, batch: int, height: int, width: int):
    """(B, H, W) masks. With ``cfg.mixing == "per_batch"`` (the authors' code) one family of
    `cfg.drawn_families` is drawn for the whole batch; with "per_sample" each sample draws
    its own. Each sample's mask parameters (p, k, jitter blocks) are its own either way."""
    kf, kb = jax.random.split(key)
    keys = jax.random.split(kb, batch)
    families = cfg.drawn_families
    if cfg.mixing == "per_batch" and len(families) > 1:
        family = jax.random.randint(kf, (), 0, len(families))
        return jax.vmap(lambda k: sample_mask(k, cfg, height, width, family))(keys)
    return jax.vmap(lambda k: sample_mask(k, cfg, height, width))(keys)

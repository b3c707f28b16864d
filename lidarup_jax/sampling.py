"""Sampling: conditional upsampling / inpainting and the RePaint baseline.

Each sampler is one `lax.scan` over the reverse steps inside one `jax.jit`, traced once per
(shapes, steps, config). Known pixels are blended back after every step
(x <- m * x + (1 - m) * x_known, done with `jnp.where` so they stay bit-exact), so the result's
known pixels equal the input exactly.

Shapes: images are NHWC (B, H, W, C) float32 in the normalised range [-1, 1]
(see `lidarup_jax.projection.normalize`); masks are (B, H, W) with 1 = generate.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from lidarup_jax import diffusion
from lidarup_jax.model import denoise_cached, precompute_coord_term
from lidarup_jax.params import ModelParams

__all__ = [
    "DEFAULT_KEY_SEED",
    "upsample",
    "inpaint",
    "repaint",
    "repaint_schedule",
    "sample_inpaint",
    "sample_repaint",
    "validate_image",
]

DEFAULT_KEY_SEED = 0  # `key=None` means jax.random.key(DEFAULT_KEY_SEED): deterministic by default


def _default_key(key):
    return jax.random.key(DEFAULT_KEY_SEED) if key is None else key


def validate_image(image, name: str, channels: int, width: int | None = None):
    """Check an image batch (B, H, W, C) or single image (H, W, C); return (batched, was_single).

    Raises ValueError for wrong rank, channel count or width, non-finite values, or values
    outside the normalised range [-1, 1].
    """
    arr = jnp.asarray(image)
    if arr.ndim not in (3, 4):
        raise ValueError(f"{name}: expected shape (H, W, {channels}) or (B, H, W, {channels}), got {tuple(arr.shape)}")
    single = arr.ndim == 3
    if single:
        arr = arr[None]
    if arr.shape[-1] != channels:
        raise ValueError(f"{name}: expected {channels} channels (depth, reflectance) in the last axis, got shape {tuple(arr.shape)}")
    if width is not None and arr.shape[2] != width:
        raise ValueError(f"{name}: width {arr.shape[2]} does not match the model's {width} columns")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{name}: empty image batch {tuple(arr.shape)}")
    arr = arr.astype(jnp.float32)
    finite, lo, hi = jax.device_get((jnp.all(jnp.isfinite(arr)), jnp.min(arr), jnp.max(arr)))
    if not finite:
        raise ValueError(f"{name}: contains NaN or inf")
    if lo < -1.0 - 1e-5 or hi > 1.0 + 1e-5:
        raise ValueError(
            f"{name}: values must be normalised to [-1, 1] (got [{lo:.4g}, {hi:.4g}]); "
            "use lidarup_jax.projection.scan_to_image to make a range image from points"
        )
    return arr, single


def _validate_steps(steps):
    if isinstance(steps, bool) or int(steps) != steps or steps < 1:
        raise ValueError(f"steps must be a positive integer, got {steps!r}")
    return int(steps)


# --------------------------------------------------------------------------------------------
# Conditional sampler (the paper's method)
# --------------------------------------------------------------------------------------------


@partial(jax.jit, static_argnames=("steps",))
def sample_inpaint(params: ModelParams, x_known, mask, key, *, steps: int):
    """Jitted conditional reverse diffusion with in-loop mask blending.

    Args:
      params: the model bundle.
      x_known: (B, H, W, C) known image (values under mask = 1 are ignored).
      mask: (B, H, W) float/bool, 1 where pixels are generated.
      key: PRNG key; steps: number of reverse steps (static).
    Returns:
      (B, H, W, C) float32 sample; pixels with mask = 0 equal x_known exactly.
    """
    cfg = params.config.diffusion
    step_fn = diffusion.reverse_step(cfg)
    logsnr = diffusion.logsnr_schedule(diffusion.time_grid(steps), cfg)  # (steps + 1,)
    generate = mask[..., None] > 0.5  # (B, H, W, 1)
    k_init, k_loop = jax.random.split(key)
    x = jnp.where(generate, jax.random.normal(k_init, x_known.shape, jnp.float32), x_known)
    batch = x_known.shape[0]
    coord_term = precompute_coord_term(params)  # loop-invariant: computed once, outside the scan

    def body(x, inputs):
        logsnr_t, logsnr_s, k = inputs
        eps = denoise_cached(params, coord_term, x, jnp.full((batch,), logsnr_t))
        x = step_fn(x, eps, logsnr_t, logsnr_s, jax.random.normal(k, x.shape, jnp.float32), cfg.clip_x0)
        return jnp.where(generate, x, x_known), None

    x, _ = jax.lax.scan(body, x, (logsnr[:-1], logsnr[1:], jax.random.split(k_loop, steps)))
    return x


def inpaint(params: ModelParams, image, mask, steps: int = 8, *, key=None):
    """Fill the pixels where `mask` is 1, keeping the others exactly.

    Args:
      params: model bundle from `init_params` / `restore_params`.
      image: (H, W, 2) or (B, H, W, 2) normalised range image at the model's resolution.
      mask: (H, W) or (B, H, W), 1 = generate, 0 = keep (or a bool array).
      steps: reverse diffusion steps (the paper: 8).
      key: PRNG key; default `jax.random.key(DEFAULT_KEY_SEED)`.
    Returns:
      An image of the input's shape.
    """
    steps = _validate_steps(steps)
    spec = params.config.image
    x, single = validate_image(image, "image", params.config.model.data_channels, spec.width)
    if x.shape[1] != spec.height:
        raise ValueError(f"image: height {x.shape[1]} does not match the model's {spec.height} rows")
    m = jnp.asarray(mask)
    if m.ndim == 2:
        m = jnp.broadcast_to(m[None], x.shape[:3])
    if m.shape != x.shape[:3]:
        raise ValueError(f"mask: expected shape {x.shape[1:3]} or {x.shape[:3]}, got {tuple(m.shape)}")
    out = sample_inpaint(params, x, m.astype(jnp.float32), _default_key(key), steps=steps)
    return out[0] if single else out


def _dense_from_sparse(params: ModelParams, sparse_img, ratio):
    spec = params.config.image
    x, single = validate_image(sparse_img, "sparse_img", params.config.model.data_channels, spec.width)
    rows = x.shape[1]
    if ratio is None:
        if spec.height % rows:
            raise ValueError(
                f"sparse_img: {rows} rows do not divide the model's {spec.height} rows; pass ratio= explicitly"
            )
        ratio = spec.height // rows
    if int(ratio) != ratio or ratio < 1 or -(-spec.height // ratio) != rows:
        raise ValueError(
            f"sparse_img: {rows} rows at ratio {ratio} cannot fill {spec.height} rows "
            f"(expected {-(-spec.height // max(int(ratio), 1))} rows)"
        )
    ratio = int(ratio)
    dense = jnp.zeros((x.shape[0], spec.height, spec.width, x.shape[3]), jnp.float32).at[:, ::ratio].set(x)
    keep = (np.arange(spec.height) % ratio) == 0
    mask = jnp.broadcast_to(jnp.asarray(~keep, jnp.float32)[None, :, None], dense.shape[:3])
    return dense, mask, single, ratio


def upsample(params: ModelParams, sparse_img, steps: int = 8, *, key=None, ratio: int | None = None):
    """Upsample a sparse range image by an integer factor in rows.

    Args:
      params: model bundle (carries the static config: resolution, network, schedule).
      sparse_img: (H/r, W, 2) or (B, H/r, W, 2) normalised low-resolution scan (channels depth,
        reflectance in [-1, 1]; invalid pixels -1), where H, W are the model's resolution.
      steps: reverse diffusion steps (the paper: 8).
      key: PRNG key; default `jax.random.key(DEFAULT_KEY_SEED)`. Batched inputs draw independent
        noise per sample from this one key.
      ratio: the row factor r (inferred from the shapes when None).
    Returns:
      (H, W, 2) or (B, H, W, 2); rows 0, r, 2r, ... equal the input bit for bit.
    """
    steps = _validate_steps(steps)
    dense, mask, single, _ = _dense_from_sparse(params, sparse_img, ratio)
    out = sample_inpaint(params, dense, mask, _default_key(key), steps=steps)
    return out[0] if single else out


# --------------------------------------------------------------------------------------------
# RePaint (R2DM's upsampling with an unconditional model: the paper's main baseline)
# --------------------------------------------------------------------------------------------


def repaint_schedule(steps: int = 32, resamples: int = 10, jump: int = 1):
    """The RePaint time schedule as transitions between levels of linspace(1, 0, steps + 1).

    Follows RePaint's jump schedule: going down one level at a time, and at every level but
    the start and the end, `resamples - 1` times jump `jump` levels up (re-noising) and come
    back down. With the defaults (32, 10, 1) there are 311 down transitions (network calls).

    Returns:
      (t_from, t_to) float32 arrays of equal length; a transition with t_to < t_from is a
      reverse (network) step, one with t_to > t_from a forward re-noising step.
    """
    steps, resamples, jump = int(steps), int(resamples), int(jump)
    if steps < 1 or resamples < 1 or jump < 1:
        raise ValueError("repaint_schedule: steps, resamples and jump must be >= 1")
    jumps = {j: resamples - 1 for j in range(0, steps - jump, jump)}
    level, levels = steps, []
    while level >= 1:
        level -= 1
        levels.append(level)
        if jumps.get(level, 0) > 0:
            jumps[level] -= 1
            for _ in range(jump):
                level += 1
                levels.append(level)
    levels.append(-1)
    t = (np.asarray(levels, np.float64) + 1.0) / steps  # level k <-> t = (k + 1) / steps
    return t[:-1].astype(np.float32), t[1:].astype(np.float32)


@partial(jax.jit, static_argnames=("steps", "resamples", "jump"))
def sample_repaint(params: ModelParams, x_known, mask, key, *, steps: int, resamples: int, jump: int):
    """Jitted RePaint: unconditional reverse steps with the known part re-noised to the current
    level, plus forward re-noising jumps; one `lax.scan` over all transitions.

    Args/returns as `sample_inpaint`; the known pixels of the result equal x_known exactly
    (the last level's tiny noise on them is replaced by the clean values).
    """
    cfg = params.config.diffusion
    t_from, t_to = repaint_schedule(steps, resamples, jump)
    lam_from = diffusion.logsnr_schedule(t_from, cfg)
    lam_to = diffusion.logsnr_schedule(t_to, cfg)
    is_down = jnp.asarray(t_to < t_from)
    generate = mask[..., None] > 0.5
    batch = x_known.shape[0]
    k_init, k_loop = jax.random.split(key)
    x = jax.random.normal(k_init, x_known.shape, jnp.float32)
    coord_term = precompute_coord_term(params)

    def down(x, lam_t, lam_s, k):
        k_net, k_known = jax.random.split(k)
        eps = denoise_cached(params, coord_term, x, jnp.full((batch,), lam_t))
        x_unknown = diffusion.ancestral_step(
            x, eps, lam_t, lam_s, jax.random.normal(k_net, x.shape, jnp.float32), cfg.clip_x0
        )
        x_known_s = diffusion.q_sample(x_known, lam_s, jax.random.normal(k_known, x.shape, jnp.float32))
        return jnp.where(generate, x_unknown, x_known_s)

    def up(x, lam_s, lam_t, k):
        return diffusion.q_sample_from(x, lam_s, lam_t, jax.random.normal(k, x.shape, jnp.float32))

    def body(x, inputs):
        lam_a, lam_b, down_flag, k = inputs
        x = jax.lax.cond(down_flag, down, up, x, lam_a, lam_b, k)
        return x, None

    n = t_from.shape[0]
    x, _ = jax.lax.scan(body, x, (lam_from, lam_to, is_down, jax.random.split(k_loop, n)))
    return jnp.where(generate, x, x_known)


def repaint(params: ModelParams, sparse_img, steps: int = 32, resamples: int = 10, jump: int = 1, *, key=None, ratio=None):
    """R2DM-style upsampling with an unconditional model and RePaint.

    Args:
      params: an unconditional model bundle (config "r2dm" or a converted R2DM checkpoint).
      sparse_img: (H/r, W, 2) or (B, H/r, W, 2) normalised sparse scan, as for `upsample`.
      steps, resamples, jump: RePaint schedule (R2DM: 32, 10, 1 -> 311 network evaluations).
    Returns:
      (H, W, 2) or (B, H, W, 2) with the known rows equal to the input exactly.
    """
    steps = _validate_steps(steps)
    dense, mask, single, _ = _dense_from_sparse(params, sparse_img, ratio)
    out = sample_repaint(
        params, dense, mask, _default_key(key), steps=steps, resamples=_validate_steps(resamples), jump=_validate_steps(jump)
    )
    return out[0] if single else out

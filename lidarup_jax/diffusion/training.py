"""Training: train state, the masked epsilon loss, the Optax chain, EMA and the jitted step.

The conditioning follows the authors' code: x_t = q(x0, t, eps), then known pixels are
replaced by the clean data, x_t <- m * x_t + (1 - m) * x0, and the network sees only that
blended image. The loss is the squared epsilon error summed over channels on the masked
pixels, divided by the number of masked pixels of each sample, weighted by min-SNR-5.
An unconditional config (no mask families, e.g. "r2dm") noises every pixel; its loss covers
every pixel and channel (``TrainConfig.unconditional_loss="all"``, R2DM: the squared error
averaged over C*H*W) or only the valid pixels (``"valid"``: depth channel > -1).

One step is split in two (the seam the parity tests use):

* `draw_training_inputs` — every random draw: the azimuth crop, the mask m, t and eps;
* `diffusion_loss` — a pure function of (weights, coords, config, images, m, t, eps) that
  returns the loss and its intermediates (blended x_t, network output, per-sample losses,
  min-SNR weights).

`loss_and_metrics` (and so `train_step`) is exactly the composition of the two.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from lidarup_jax.diffusion import schedule as diffusion
from lidarup_jax.diffusion.masks import sample_masks
from lidarup_jax.diffusion.prior import compose, compute_prior, residual, residual_clip
from lidarup_jax.diffusion.validity import add_validity
from lidarup_jax.geometry.projection import validity_threshold
from lidarup_jax.model.config import Config, TrainConfig
from lidarup_jax.model.denoiser import denoise, init_params
from lidarup_jax.model.params import ModelParams

__all__ = [
    "TrainState",
    "learning_rate_schedule",
    "make_optimizer",
    "init_train_state",
    "depth_metres",
    "masked_loss",
    "random_azimuth_crop",
    "draw_times",
    "draw_training_inputs",
    "diffusion_loss",
    "loss_and_metrics",
    "ema_rule",
    "ema_update",
    "train_step",
    "jit_train_step",
]

LOSS_EPS = 1e-8  # added to the per-sample masked-pixel count, as in the authors' code
L1_DEPTH_SCALE_M = 10.0  # the l1_x0 objective's depth error is in units of 10 m (as the regression model's)

# ema-pytorch 0.3.0 (pinned by the Fast-LiDAR fork) warm-up constants: inv_gamma, power, min_value
EMA_INV_GAMMA = 1.0
EMA_POWER = 2.0 / 3.0
EMA_MIN_DECAY = 0.0


@struct.dataclass
class TrainState:
    """Everything a training run updates, as one pytree.

    Attributes:
      step: () int32, optimiser steps taken.
      weights: U-Net parameters being trained.
      ema_weights: exponential moving average of `weights` (the weights used for sampling).
      opt_state: Optax state.
      key: PRNG key for the next step.
      coords: (H, W, 2) ray-angle table in radians (not trained).
      config: static `Config`.
    """

    step: jax.Array
    weights: Any
    ema_weights: Any
    opt_state: Any
    key: jax.Array
    coords: jax.Array
    config: Config = struct.field(pytree_node=False)

    def model_params(self, ema: bool = True) -> ModelParams:
        """The inference bundle (EMA weights by default)."""
        return ModelParams(weights=self.ema_weights if ema else self.weights, coords=self.coords, config=self.config)


def learning_rate_schedule(cfg: TrainConfig) -> optax.Schedule:
    """Linear warm-up from 0 over `warmup_steps`, then cosine decay to 0 at `total_steps`."""
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=cfg.learning_rate,
        warmup_steps=cfg.warmup_steps,
        decay_steps=max(cfg.total_steps, cfg.warmup_steps + 1),
        end_value=0.0,
    )


def make_optimizer(cfg: TrainConfig) -> optax.GradientTransformation:
    """Global-norm clipping followed by AdamW with the warm-up/cosine schedule."""
    adamw = optax.adamw(
        learning_rate_schedule(cfg), b1=cfg.adam_b1, b2=cfg.adam_b2, eps=cfg.adam_eps, weight_decay=cfg.weight_decay
    )
    if cfg.grad_clip_norm is None:
        return adamw
    return optax.chain(optax.clip_by_global_norm(cfg.grad_clip_norm), adamw)


def init_train_state(config: Config, key, params: ModelParams | None = None) -> TrainState:
    """Fresh train state; `params` (e.g. a restored or converted model) replaces the random init."""
    k_init, k_state = jax.random.split(key)
    if params is None:
        params = init_params(config, k_init)
    elif params.config.model != config.model or params.config.image != config.image:
        raise ValueError("init_train_state: params were made for a different network or image geometry")
    weights = params.weights
    opt_state = make_optimizer(config.train).init(weights)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        weights=weights,
        ema_weights=jax.tree_util.tree_map(jnp.copy, weights),
        opt_state=opt_state,
        key=k_state,
        coords=jnp.asarray(params.coords),
        config=config,
    )


def _masked_loss_parts(output, target, loss_mask, logsnr, cfg: Config):
    """(loss (), per_sample (B,), weight (B,)); see `masked_loss`."""
    err = jnp.square(output.astype(jnp.float32) - target)  # (B, H, W, C)
    if loss_mask.ndim == 3:  # a pixel mask: sum the channels, count pixels (the fork)
        per_sample = jnp.sum(jnp.sum(err, axis=-1) * loss_mask, axis=(1, 2)) / (jnp.sum(loss_mask, axis=(1, 2)) + LOSS_EPS)
    elif loss_mask.shape == err.shape:  # an element mask: count elements (R2DM unconditional)
        per_sample = jnp.sum(err * loss_mask, axis=(1, 2, 3)) / (jnp.sum(loss_mask, axis=(1, 2, 3)) + LOSS_EPS)
    else:
        raise ValueError(f"masked_loss: loss_mask must be (B, H, W) or {tuple(err.shape)}, got {tuple(loss_mask.shape)}")
    weight = diffusion.loss_weight(logsnr, cfg.diffusion.min_snr_gamma, cfg.diffusion.prediction)
    if cfg.diffusion.weight_mode == "batch_mean":
        loss = jnp.mean(per_sample) * jnp.mean(weight)
    else:
        loss = jnp.mean(per_sample * weight)
    return loss, per_sample, weight


def depth_metres(depth, spec):
    """Normalised depth (B, H, W) -> metres, smooth: (max + 1)^((v + 1) / 2) - 1 (0 m at the
    invalid marker -1, where the depth MAE counts an empty pixel)."""
    return jnp.power(jnp.float32(spec.max_depth + 1.0), (depth + 1.0) * 0.5) - 1.0


def _l1_x0_loss_parts(output, x_t, images, prior, loss_mask, logsnr, cfg: Config, mask=None):
    """The ``objective="l1_x0"`` loss: (loss (), per_sample (B,), weight (B,) of ones).

    The clean-image estimate (clipped so that prior + x0_hat stays in [-1, 1]) composed with
    the prior is compared with ``images`` (B, H, W, C) on the (B, H, W) ``loss_mask``: depth
    error in metres / L1_DEPTH_SCALE_M plus half the reflectance error ([0, 1] scale), summed
    per pixel and averaged over each sample's masked pixels. With a validity channel (C = 3),
    plus half its error (0 or 1 for a ±1 estimate) averaged over the generated pixels of ``mask``.
    """
    if loss_mask.ndim != 3:
        raise ValueError("l1_x0 objective: needs a (B, H, W) pixel loss mask (a conditional config)")
    x0_hat = diffusion.x0_from_output(output.astype(jnp.float32), x_t, logsnr, cfg.diffusion.prediction,
                                      residual_clip(prior, True))  # fmt: skip
    pred = compose(x0_hat, prior)
    depth_err = jnp.abs(depth_metres(pred[..., 0], cfg.image) - depth_metres(images[..., 0], cfg.image))
    err = depth_err / L1_DEPTH_SCALE_M + 0.5 * jnp.abs(pred[..., 1] - images[..., 1])
    per_sample = jnp.sum(err * loss_mask, axis=(1, 2)) / (jnp.sum(loss_mask, axis=(1, 2)) + LOSS_EPS)
    if cfg.model.validity_channel:
        v_err = 0.5 * jnp.abs(pred[..., 2] - images[..., 2])
        per_sample = per_sample + jnp.sum(v_err * mask, axis=(1, 2)) / (jnp.sum(mask, axis=(1, 2)) + LOSS_EPS)
    weight = jnp.ones_like(per_sample)
    return jnp.mean(per_sample), per_sample, weight


def masked_loss(output, target, loss_mask, logsnr, cfg: Config):
    """Weighted squared error of the network output over the masked pixels.

    Args:
      output, target: (B, H, W, C) network output and its target (the noise for
        ``cfg.diffusion.prediction == "eps"``, `diffusion.v_target` for "v").
      loss_mask: float, 1 where the error counts. (B, H, W): a pixel mask; the squared error
        is summed over channels and divided by the number of masked pixels (the fork's
        (B, 1, H, W) mask). (B, H, W, C): an element mask, divided by the number of masked
        elements (R2DM's unconditional ones_like(x0): the mean over C*H*W).
      logsnr: (B,) log-SNR of each sample.
    Returns:
      (loss (), per_sample_loss (B,)). With ``weight_mode="batch_mean"`` (the authors' code)
      loss = mean_b(loss_b) * mean_b(w_b); with "per_sample", mean_b(w_b * loss_b).
      Reduced in float32 (the fork reduces in float64: on its recorded step the same network
      output gives losses 5e-8 apart, relative; tests/test_training_parity.py).
    """
    loss, per_sample, _ = _masked_loss_parts(output, target, loss_mask, logsnr, cfg)
    return loss, per_sample


def random_azimuth_crop(key, images, coords, crop_width: int):
    """Crop a random window of `crop_width` columns (circularly, one offset for the batch).

    Args:
      images: (B, H, W, C); coords: (H, W, 2). Returns the cropped (B, H, Wc, C), (H, Wc, 2).
    The ray-angle table is cropped with the data so that each pixel keeps its true angles.
    """
    width = images.shape[2]
    offset = jax.random.randint(key, (), 0, width)
    cols = (offset + jnp.arange(crop_width)) % width
    return jnp.take(images, cols, axis=2), jnp.take(coords, cols, axis=1)


def draw_times(key, batch: int, cfg: TrainConfig):
    """(batch,) diffusion times: uniform in [0, 1), except that a ``cfg.high_noise_fraction``
    share of them (each sample independently) is t = 1, the pure-noise end where the network
    must predict the clean image from the condition alone (the first sampling step)."""
    if cfg.high_noise_fraction <= 0.0:  # the draw of the releases before this option, bit for bit
        return jax.random.uniform(key, (batch,))
    k_u, k_high = jax.random.split(key)
    t = jax.random.uniform(k_u, (batch,))
    return jnp.where(jax.random.uniform(k_high, (batch,)) < cfg.high_noise_fraction, 1.0, t)


def draw_training_inputs(key, images, coords, config: Config):
    """Every random draw of one training step: crop, mask, diffusion time and noise.

    Args:
      key: PRNG key; images: (B, H, W, C) float32 normalised range images;
      coords: (H, W, 2) ray angles in radians; config: static `Config`.
    Returns:
      (images, coords, mask, t, noise): the images and angles after the random azimuth crop
      (``train.crop_width``; unchanged without one), mask (B, H, W') float32 with 1 on the
      pixels to generate (all ones for an unconditional config), t (B,) uniform in [0, 1),
      noise (B, H, W', C) standard normal, C = ``config.model.data_channels`` (one more than the
      images' for a model with a validity channel).
    """
    k_crop, k_mask, k_t, k_noise = jax.random.split(key, 4)
    crop = config.train.crop_width
    if crop is not None and crop < images.shape[2]:
        images, coords = random_azimuth_crop(k_crop, images, coords, crop)
    batch, height, width, _ = images.shape
    t = draw_times(k_t, batch, config.train)
    noise = jax.random.normal(k_noise, images.shape[:3] + (config.model.data_channels,), jnp.float32)
    if config.masks.unconditional:
        mask = jnp.ones((batch, height, width), jnp.float32)
    else:
        mask = sample_masks(k_mask, config.masks, batch, height, width)
    return images, coords, mask, t, noise


def diffusion_loss(weights, coords, config: Config, images, mask, t, noise):
    """The training loss for given draws (pure and deterministic; differentiable in `weights`).

    Args:
      weights: U-Net parameters; coords: (H, W, 2) ray angles (radians) of `images`;
      config: static `Config`; images: (B, H, W, C) float32 normalised range images;
      mask: (B, H, W) float, 1 = generate (noised, in the loss), 0 = known (kept clean);
      t: (B,) diffusion times in [0, 1]; noise: (B, H, W, C) the eps of q(x_t | x0).
    Returns:
      (loss (), aux) with aux: ``logsnr`` (B,); ``x0`` (B, H, W, C), what is diffused (the
      image, or image - prior for a residual model); ``prior`` (None without one); ``x_t``
      (B, H, W, C), the network input m * q(x0, t, eps) + (1 - m) * x0; ``output`` and
      ``target`` (B, H, W, C); ``loss_mask`` ((B, H, W), or (B, H, W, C) for the
      unconditional "all" loss); ``per_sample`` (B,) masked losses before weighting;
      ``weight`` (B,) the min-SNR weights.
    """
    cfg = config
    logsnr = diffusion.logsnr_schedule(t, cfg.diffusion)
    prior = None
    x0 = images
    loss_mask = mask
    if cfg.masks.unconditional:
        if cfg.train.unconditional_loss == "valid":
            loss_mask = mask * (images[..., 0] > -1.0).astype(mask.dtype)
        else:  # R2DM: every element counts, the loss is the mean over C*H*W
            loss_mask = jnp.broadcast_to(mask[..., None], images.shape).astype(jnp.float32)
    else:
        if cfg.model.validity_channel:  # (depth, reflectance) -> (depth, reflectance, validity)
            images = add_validity(images, cfg.image)
        prior = compute_prior(cfg.model.prior, images, mask, cfg.image)
        x0 = residual(images, prior)  # a residual model diffuses image - prior (0 on the known pixels)
        if cfg.train.ignore_ray_drop:  # surfaces only: no target, no loss where the truth has no return
            valid = images[..., 0] > validity_threshold(cfg.image)
            surface = jnp.where(valid[..., None], x0[..., :2], 0.0)
            x0 = jnp.concatenate([surface, x0[..., 2:]], axis=-1)  # the validity channel keeps its target
            loss_mask = mask * valid.astype(mask.dtype)
    x_t = jnp.where(mask[..., None] > 0.5, diffusion.q_sample(x0, logsnr, noise), x0)
    params = ModelParams(weights=weights, coords=coords, config=cfg)
    output = denoise(params, x_t, logsnr, prior=prior)
    if cfg.train.objective == "l1_x0":
        target = x0
        loss, per_sample, weight = _l1_x0_loss_parts(output, x_t, images, prior, loss_mask, logsnr, cfg, mask)
    elif cfg.model.validity_channel:
        raise ValueError(f"Config {cfg.name!r}: a validity channel needs the l1_x0 objective")
    else:
        target = noise if cfg.diffusion.prediction == "eps" else diffusion.v_target(x0, noise, logsnr)
        if cfg.diffusion.prediction == "x0":
            target = x0
        loss, per_sample, weight = _masked_loss_parts(output, target, loss_mask, logsnr, cfg)
    aux = {"logsnr": logsnr, "x0": x0, "prior": prior, "x_t": x_t, "output": output, "target": target,
           "loss_mask": loss_mask, "per_sample": per_sample, "weight": weight}
    return loss, aux


def loss_and_metrics(weights, state: TrainState, images, key):
    """Loss for one batch (differentiable in `weights`): `draw_training_inputs`, then
    `diffusion_loss`.

    Args:
      weights: U-Net parameters; state: supplies coords and config;
      images: (B, H, W, C) float32 normalised full-width range images; key: PRNG key.
    Returns:
      (loss, metrics dict).
    """
    cfg = state.config
    images, coords, mask, t, noise = draw_training_inputs(key, images, state.coords, cfg)
    loss, aux = diffusion_loss(weights, coords, cfg, images, mask, t, noise)
    return loss, {"loss": loss, "masked_fraction": jnp.mean(aux["loss_mask"])}


def ema_rule(cfg: TrainConfig, step):
    """What the EMA does after optimiser step `step` (1-based: the n-th EMA call).

    ``ema_schedule="ema_pytorch"`` (ema-pytorch 0.3.0 as the fork calls it, once after each
    optimiser step, with update_after_step = `ema_start`, update_every = `ema_every`): with
    c = step - 1 (its counter before the call), the EMA is touched only when c % ema_every
    == 0; it copies the weights while c <= ema_start and on the first call after (ema-pytorch
    copies once before its first average); later calls average with decay
    min(ema_decay, 1 - (1 + e / inv_gamma) ** -power), e = c - ema_start = step - ema_start - 1,
    inv_gamma = 1, power = 2/3 (≈ 0.80 at the first average with the paper's 10k/10; 0.995
    about 2.8k steps later).

    ``"constant"``: copies on every step <= ema_start, then averages with the fixed
    `ema_decay` on every step divisible by `ema_every`.

    Returns:
      (touch, copy, decay): () bool arrays (is the EMA changed at all; is it set to the
      weights) and the () float32 decay of an averaging call (0 up to `ema_start`).
    """
    step = jnp.asarray(step, jnp.int32)
    if cfg.ema_schedule == "constant":
        copy = step <= cfg.ema_start
        touch = copy | (step % cfg.ema_every == 0)
        return touch, copy, jnp.where(copy, 0.0, cfg.ema_decay).astype(jnp.float32)
    c = step - 1
    touch = c % cfg.ema_every == 0
    first_average = (cfg.ema_start // cfg.ema_every + 1) * cfg.ema_every
    copy = touch & ((c <= cfg.ema_start) | (c == first_average))
    e = jnp.maximum(c - cfg.ema_start, 0).astype(jnp.float32)
    ramp = 1.0 - (1.0 + e / EMA_INV_GAMMA) ** (-EMA_POWER)
    decay = jnp.where(e <= 0, 0.0, jnp.clip(ramp, EMA_MIN_DECAY, cfg.ema_decay))
    return touch, copy, decay.astype(jnp.float32)


def ema_update(ema_weights, weights, step, cfg: TrainConfig):
    """The EMA after optimiser step `step` (1-based), following `ema_rule`.

    Args:
      ema_weights, weights: pytrees of the same structure (the EMA and the new weights).
      step: () int, optimiser steps taken including this one; cfg: the `TrainConfig`.
    Returns:
      (new_ema_weights, decay): decay () float32 is that of an averaging call, 0 up to
      `ema_start` (logged as ``ema_decay``, as the fork logs ema-pytorch's decay).
    """
    touch, copy, decay = ema_rule(cfg, step)

    if cfg.ema_schedule == "constant":
        def blend(ema, w):  # the fixed-decay form of the earlier releases (bit-identical)
            return cfg.ema_decay * ema + (1.0 - cfg.ema_decay) * w
    else:
        def blend(ema, w):  # torch's ema.lerp_(w, 1 - decay)
            return ema + (1.0 - decay) * (w - ema)

    def leaf(ema, w):
        return jnp.where(copy, w, jnp.where(touch, blend(ema, w), ema))

    return jax.tree_util.tree_map(leaf, ema_weights, weights), decay


def train_step(state: TrainState, images):
    """One optimiser step (pure). Returns (new_state, metrics).

    Args:
      state: current TrainState.
      images: (B, H, W, C) float32 normalised range images (the global batch).
    """
    key, k_step = jax.random.split(state.key)
    grad_fn = jax.value_and_grad(loss_and_metrics, has_aux=True)
    (_, metrics), grads = grad_fn(state.weights, state, images, k_step)
    optimizer = make_optimizer(state.config.train)
    updates, opt_state = optimizer.update(grads, state.opt_state, state.weights)
    weights = optax.apply_updates(state.weights, updates)
    new_step = state.step + 1
    ema_weights, ema_decay = ema_update(state.ema_weights, weights, new_step, state.config.train)
    metrics = dict(
        metrics,
        grad_norm=optax.tree.norm(grads),
        learning_rate=learning_rate_schedule(state.config.train)(state.step),
        ema_decay=ema_decay,
    )
    new_state = state.replace(
        step=new_step,
        weights=weights,
        ema_weights=ema_weights,
        opt_state=opt_state,
        key=key,
    )
    return new_state, metrics


def jit_train_step(**jit_kwargs):
    """`train_step` jitted with the state donated (rebind the returned state)."""
    return jax.jit(train_step, donate_argnums=(0,), **jit_kwargs)

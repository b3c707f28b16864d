"""Training: train state, the masked epsilon loss, the Optax chain, EMA and the jitted step.

The conditioning follows the authors' code: x_t = q(x0, t, eps), then known pixels are
replaced by the clean data, x_t <- m * x_t + (1 - m) * x0, and the network sees only that
blended image. The loss is the squared epsilon error summed over channels on the masked
pixels, divided by the number of masked pixels of each sample, weighted by min-SNR-5.
An unconditional config (no mask families, e.g. "r2dm") noises every pixel and averages the
loss over the valid pixels (depth channel > -1), as R2DM does.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
from flax import struct

from lidarup_jax import diffusion
from lidarup_jax.config import Config, TrainConfig
from lidarup_jax.masks import sample_masks
from lidarup_jax.model import denoise, init_params
from lidarup_jax.params import ModelParams
from lidarup_jax.prior import compute_prior
from lidarup_jax.projection import validity_threshold

__all__ = [
    "TrainState",
    "learning_rate_schedule",
    "make_optimizer",
    "init_train_state",
    "masked_loss",
    "random_azimuth_crop",
    "loss_and_metrics",
    "train_step",
    "jit_train_step",
]

LOSS_EPS = 1e-8  # added to the per-sample masked-pixel count, as in the authors' code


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


def masked_loss(output, target, loss_mask, logsnr, cfg: Config):
    """Weighted squared error of the network output over the masked pixels.

    Args:
      output, target: (B, H, W, C) network output and its target (the noise for
        ``cfg.diffusion.prediction == "eps"``, `diffusion.v_target` for "v").
      loss_mask: (B, H, W) float, 1 on pixels that count.
      logsnr: (B,) log-SNR of each sample.
    Returns:
      (loss (), per_sample_loss (B,)). With ``weight_mode="batch_mean"`` (the authors' code)
      loss = mean_b(loss_b) * mean_b(w_b); with "per_sample", mean_b(w_b * loss_b).
    """
    sq = jnp.sum(jnp.square(output.astype(jnp.float32) - target), axis=-1)  # (B, H, W)
    per_sample = jnp.sum(sq * loss_mask, axis=(1, 2)) / (jnp.sum(loss_mask, axis=(1, 2)) + LOSS_EPS)
    weight = diffusion.loss_weight(logsnr, cfg.diffusion.min_snr_gamma, cfg.diffusion.prediction)
    if cfg.diffusion.weight_mode == "batch_mean":
        loss = jnp.mean(per_sample) * jnp.mean(weight)
    else:
        loss = jnp.mean(per_sample * weight)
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


def loss_and_metrics(weights, state: TrainState, images, key):
    """Loss for one batch (differentiable in `weights`).

    Args:
      weights: U-Net parameters; state: supplies coords and config;
      images: (B, H, W, C) float32 normalised full-width range images; key: PRNG key.
    Returns:
      (loss, metrics dict).
    """
    cfg = state.config
    k_crop, k_mask, k_t, k_noise = jax.random.split(key, 4)
    coords = state.coords
    crop = cfg.train.crop_width
    if crop is not None and crop < images.shape[2]:
        images, coords = random_azimuth_crop(k_crop, images, coords, crop)
    batch, height, width, _ = images.shape
    t = jax.random.uniform(k_t, (batch,))
    logsnr = diffusion.logsnr_schedule(t, cfg.diffusion)
    noise = jax.random.normal(k_noise, images.shape, jnp.float32)
    prior = None
    x0 = images
    if cfg.masks.unconditional:
        loss_mask = (images[..., 0] > -1.0).astype(jnp.float32)
        x_t = diffusion.q_sample(x0, logsnr, noise)
    else:
        mask = sample_masks(k_mask, cfg.masks, batch, height, width)
        prior = compute_prior(cfg.model.prior, images, mask, cfg.image)
        # a residual model diffuses x0 = image - prior, which is 0 on the known pixels
        x0 = images if prior is None else images - prior
        loss_mask = mask
        if cfg.train.ignore_ray_drop:  # surfaces only: no target, no loss where the truth has no return
            valid = images[..., 0] > validity_threshold(cfg.image)
            x0 = jnp.where(valid[..., None], x0, 0.0)
            loss_mask = mask * valid.astype(mask.dtype)
        x_t = jnp.where(mask[..., None] > 0.5, diffusion.q_sample(x0, logsnr, noise), x0)
    params = ModelParams(weights=weights, coords=state.coords, config=cfg)
    output = denoise(params, x_t, logsnr, coords=coords, prior=prior)
    target = noise if cfg.diffusion.prediction == "eps" else diffusion.v_target(x0, noise, logsnr)
    loss, _ = masked_loss(output, target, loss_mask, logsnr, cfg)
    return loss, {"loss": loss, "masked_fraction": jnp.mean(loss_mask)}


def _ema_update(state: TrainState, new_weights, new_step):
    tc = state.config.train
    copy = new_step <= tc.ema_start
    update = (new_step % tc.ema_every) == 0

    def leaf(ema, w):
        blended = tc.ema_decay * ema + (1.0 - tc.ema_decay) * w
        return jnp.where(copy, w, jnp.where(update, blended, ema))

    return jax.tree_util.tree_map(leaf, state.ema_weights, new_weights)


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
    metrics = dict(metrics, grad_norm=optax.tree.norm(grads), learning_rate=learning_rate_schedule(state.config.train)(state.step))
    new_state = state.replace(
        step=new_step,
        weights=weights,
        ema_weights=_ema_update(state, weights, new_step),
        opt_state=opt_state,
        key=key,
    )
    return new_state, metrics


def jit_train_step(**jit_kwargs):
    """`train_step` jitted with the state donated (rebind the returned state)."""
    return jax.jit(train_step, donate_argnums=(0,), **jit_kwargs)

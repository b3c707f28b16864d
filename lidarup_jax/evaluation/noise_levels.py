"""The denoiser's one-pass clean-image error against noise level (issue 29's diagnosis).

At log-SNR λ the truth's residual over the prior is noised on the generated pixels,
x_λ = α x0 + σ ε (known pixels stay clean, as in training), the network runs once, and its
clean-image estimate x̂0 (`lidarup_jax.diffusion.schedule.x0_from_output`, clipped so that the
prior + x̂0 stays in [-1, 1]) composed with the prior is scored like a prediction: masked depth
MAE in metres (generated pixels whose truth has a return). A denoiser whose error at high λ
(little noise) is above the prior's own error makes its prior worse at the last sampling steps:
its residual there is worse than predicting zero.

    errors = x0_error_by_noise(params, images, mask, logsnrs=(-5, 0, 5, 10), key=jax.random.key(0))
    errors[5.0]   # masked depth MAE [m] of prior + x̂0 at λ = 5
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from lidarup_jax.diffusion import schedule
from lidarup_jax.diffusion.prior import compose, compute_prior, residual, residual_clip
from lidarup_jax.diffusion.validity import add_validity
from lidarup_jax.geometry.projection import denormalize, validity_threshold
from lidarup_jax.model.denoiser import denoise
from lidarup_jax.model.params import ModelParams

__all__ = ["masked_depth_mae_m", "x0_error_by_noise"]


def masked_depth_mae_m(pred, gt, mask, spec) -> float:
    """Mean |depth error| [m] over generated pixels (``mask`` (B, H, W) > 0.5) whose truth has a
    return; a predicted pixel without a return counts as 0 m (as the ``masked`` protocol). Depth in
    metres is `lidarup_jax.geometry.projection.denormalize`'s."""
    pred, gt = np.asarray(pred, np.float32), np.asarray(gt, np.float32)
    counted = (np.asarray(mask) > 0.5) & (gt[..., 0] > validity_threshold(spec))
    return float(np.abs(denormalize(pred[..., :2], spec)[0] - denormalize(gt[..., :2], spec)[0])[counted].mean())


@jax.jit
def _x0_at(params: ModelParams, images, mask, logsnr, noise):
    cfg = params.config
    truth = images
    if cfg.model.validity_channel:  # scored without drops: the depth of every generated surface
        images = add_validity(images, cfg.image)
    prior = compute_prior(cfg.model.prior, images, mask, cfg.image)
    x0 = residual(images, prior)
    lam = jnp.full((images.shape[0],), logsnr, jnp.float32)
    x_t = jnp.where(mask[..., None] > 0.5, schedule.q_sample(x0, lam, noise), x0)
    out = denoise(params, x_t, lam, prior=prior)
    x0_hat = schedule.x0_from_output(out, x_t, lam, cfg.diffusion.prediction, residual_clip(prior, True))
    pred = compose(x0_hat, prior, clamp=True)[..., :2]
    return jnp.where(mask[..., None] > 0.5, pred, truth)


def x0_error_by_noise(params: ModelParams, images, mask, logsnrs, key, batch_size: int = 2) -> dict:
    """{λ: masked depth MAE [m] of prior + x̂0} for a diffusion model on dense ``images``.

    Args:
      params: a conditional diffusion model; images: (N, H, W, 2) normalised dense truth;
      mask: (N, H, W) 1 on the generated pixels; logsnrs: the λ values; key: PRNG key of the
      noise (one draw per λ and batch, the same for every model given the same key).
    """
    images = jnp.asarray(images, jnp.float32)
    mask = jnp.asarray(mask, jnp.float32)
    out = {}
    for i, lam in enumerate(logsnrs):
        preds = []
        for start in range(0, images.shape[0], batch_size):
            x, m = images[start:start + batch_size], mask[start:start + batch_size]
            noise = jax.random.normal(jax.random.fold_in(jax.random.fold_in(key, i), start),
                                      x.shape[:3] + (params.config.model.data_channels,), jnp.float32)
            preds.append(np.asarray(_x0_at(params, x, m, jnp.float32(lam), noise)))
        out[float(lam)] = masked_depth_mae_m(np.concatenate(preds), images, mask, params.config.image)
    return out

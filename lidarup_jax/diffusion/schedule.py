"""Continuous-time Gaussian diffusion (VDM-style), as pure `jax.numpy` functions.

Notation: t in [0, 1] is diffusion time (t = 0 clean, t = 1 noise), lambda = log-SNR,
alpha = sqrt(sigmoid(lambda)), sigma = sqrt(sigmoid(-lambda)), x_t = alpha * x0 + sigma * eps.
All functions broadcast: a per-sample quantity of shape (B,) is expanded against images of
shape (B, H, W, C) with `expand_to`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from lidarup_jax.checks import positive_int
from lidarup_jax.model.config import DiffusionConfig

__all__ = [
    "logsnr_schedule",
    "alpha_sigma",
    "expand_to",
    "q_sample",
    "q_sample_from",
    "min_snr_weight",
    "loss_weight",
    "v_target",
    "eps_from_output",
    "predict_x0",
    "ancestral_step",
    "ddim_step",
    "reverse_step",
    "time_grid",
]


def logsnr_schedule(t, cfg: DiffusionConfig = DiffusionConfig()):
    """Cosine log-SNR schedule: lambda(t) = -2 log tan(t_min + t (t_max - t_min)).

    Args:
      t: array of times in [0, 1], any shape.
    Returns:
      lambda(t), same shape, in [logsnr_min, logsnr_max]; lambda(0) = logsnr_max.
    """
    t = jnp.asarray(t, jnp.float32)
    t_min, t_max = cfg.t_min, cfg.t_max
    return -2.0 * jnp.log(jnp.tan(t_min + t * (t_max - t_min)))


def alpha_sigma(logsnr):
    """(alpha, sigma) = (sqrt(sigmoid(lambda)), sqrt(sigmoid(-lambda))); alpha^2 + sigma^2 = 1."""
    logsnr = jnp.asarray(logsnr, jnp.float32)
    return jnp.sqrt(jax.nn.sigmoid(logsnr)), jnp.sqrt(jax.nn.sigmoid(-logsnr))


def expand_to(v, x):
    """Reshape a per-sample array v of shape (B,) (or scalar) to broadcast against x (B, ...)."""
    v = jnp.asarray(v)
    if v.ndim == 0:
        return v
    return v.reshape(v.shape + (1,) * (x.ndim - v.ndim))


def q_sample(x0, logsnr, noise):
    """Forward process q(x_t | x_0): alpha * x0 + sigma * noise.

    Args:
      x0: (B, H, W, C) clean images; logsnr: (B,) or scalar; noise: like x0.
    """
    alpha, sigma = alpha_sigma(logsnr)
    return expand_to(alpha, x0) * x0 + expand_to(sigma, x0) * noise


def q_sample_from(x_s, logsnr_s, logsnr_t, noise):
    """Forward transition q(x_t | x_s) for t > s (lambda_t < lambda_s), used by RePaint.

    x_t = (alpha_t / alpha_s) x_s + sigma_t * sqrt(-expm1(lambda_t - lambda_s)) * noise.
    """
    alpha_s, _ = alpha_sigma(logsnr_s)
    alpha_t, sigma_t = alpha_sigma(logsnr_t)
    scale = alpha_t / alpha_s
    std = sigma_t * jnp.sqrt(-jnp.expm1(jnp.asarray(logsnr_t) - jnp.asarray(logsnr_s)))
    return expand_to(scale, x_s) * x_s + expand_to(std, x_s) * noise


def min_snr_weight(logsnr, gamma: float | None = 5.0):
    """Min-SNR-gamma loss weight for the epsilon objective: min(SNR, gamma) / SNR.

    Written as min(1, gamma * exp(-lambda)), which is the same value without overflow.
    `gamma=None` returns ones.
    """
    logsnr = jnp.asarray(logsnr, jnp.float32)
    if gamma is None:
        return jnp.ones_like(logsnr)
    return jnp.minimum(1.0, gamma * jnp.exp(-logsnr))


def loss_weight(logsnr, gamma: float | None, prediction: str = "eps"):
    """Per-sample weight of the squared error of the network output.

    * ``"eps"``: `min_snr_weight`, min(SNR, gamma) / SNR — in clean-image terms a weight of
      min(SNR, gamma), which vanishes at low SNR.
    * ``"v"``: (min(SNR, gamma) + 1) / (SNR + 1), i.e. 1 for SNR <= gamma and
      (gamma + 1) sigmoid(-lambda) above — in clean-image terms min(SNR, gamma) + 1, so the
      low-SNR clean-image estimate (the first sampling step) is trained too.
    * ``"x0"``: ones — the clean-image error counts alike at every noise level.
    `gamma=None`: ones (the unweighted objective of that parameterisation).
    """
    if prediction == "eps":
        return min_snr_weight(logsnr, gamma)
    if prediction == "x0":
        return jnp.ones_like(jnp.asarray(logsnr, jnp.float32))
    if prediction != "v":
        raise ValueError(f"unknown prediction {prediction!r}")
    logsnr = jnp.asarray(logsnr, jnp.float32)
    if gamma is None:
        return jnp.ones_like(logsnr)
    return jnp.where(logsnr <= np.log(gamma), 1.0, (gamma + 1.0) * jax.nn.sigmoid(-logsnr))


def v_target(x0, noise, logsnr):
    """v = alpha * eps - sigma * x0, the target of a v-prediction network (like x0)."""
    alpha, sigma = alpha_sigma(logsnr)
    return expand_to(alpha, x0) * noise - expand_to(sigma, x0) * x0


def eps_from_output(output, x_t, logsnr, prediction: str = "eps"):
    """The noise estimate from the network output: itself for "eps", sigma x_t + alpha v for
    "v", (x_t - alpha x0_hat) / sigma for "x0" (the network outputs the clean image)."""
    if prediction == "eps":
        return output
    alpha, sigma = alpha_sigma(logsnr)
    if prediction == "x0":
        return (x_t - expand_to(alpha, x_t) * output) / expand_to(sigma, x_t)
    if prediction != "v":
        raise ValueError(f"unknown prediction {prediction!r}")
    return expand_to(sigma, x_t) * x_t + expand_to(alpha, x_t) * output


def x0_from_output(output, x_t, logsnr, prediction: str = "eps", clip=False):
    """The clean-image estimate x0_hat from the network output (shapes (B, H, W, C), logsnr
    (B,)): the output itself for "x0", alpha x_t - sigma v for "v", (x_t - sigma eps) / alpha
    for "eps"; ``clip`` as in `predict_x0`."""
    if prediction == "x0":
        x0 = output
    elif prediction == "v":
        alpha, sigma = alpha_sigma(logsnr)
        x0 = expand_to(alpha, x_t) * x_t - expand_to(sigma, x_t) * output
    else:
        return predict_x0(x_t, logsnr, eps_from_output(output, x_t, logsnr, prediction), clip)
    if isinstance(clip, tuple):
        return jnp.clip(x0, clip[0], clip[1])
    return jnp.clip(x0, -1.0, 1.0) if clip else x0


def predict_x0(x_t, logsnr_t, eps_hat, clip=True):
    """x0_hat = (x_t - sigma_t * eps_hat) / alpha_t, optionally clamped.

    ``clip``: True clamps to [-1, 1]; a pair (lo, hi) of arrays broadcastable to x_t clamps to
    that range (a residual model clamps prior + x0 to [-1, 1], i.e. x0 to [-1 - prior, 1 - prior]);
    False leaves x0 unclamped.
    """
    alpha_t, sigma_t = alpha_sigma(logsnr_t)
    x0 = (x_t - expand_to(sigma_t, x_t) * eps_hat) / expand_to(alpha_t, x_t)
    if isinstance(clip, tuple):
        return jnp.clip(x0, clip[0], clip[1])
    return jnp.clip(x0, -1.0, 1.0) if clip else x0


def ancestral_step(x_t, eps_hat, logsnr_t, logsnr_s, noise, clip=True):
    """One ancestral step of p(x_s | x_t), s < t (lambda_s > lambda_t).

    c = -expm1(lambda_t - lambda_s); mean = alpha_s (x_t (1 - c) / alpha_t + c x0_hat);
    std = sigma_s sqrt(c) (R2DM's form; the Fast-LiDAR fork writes sqrt(sigma_s^2 c), which
    differs in the last bit on some steps). As in the original code the noise is always added
    (the final step to t = 0 adds std = sigma(15) ~ 5.5e-4). Checked against both codes'
    recorded steps to a few float32 ulps (tests/test_sampling_parity.py).

    Args:
      x_t: (B, H, W, C); eps_hat: network output, like x_t; logsnr_t, logsnr_s: (B,) or scalars;
      noise: standard normal, like x_t.
    Returns:
      x_s, like x_t.
    """
    x0 = predict_x0(x_t, logsnr_t, eps_hat, clip)
    alpha_t, _ = alpha_sigma(logsnr_t)
    alpha_s, sigma_s = alpha_sigma(logsnr_s)
    c = -jnp.expm1(jnp.asarray(logsnr_t) - jnp.asarray(logsnr_s))
    mean = expand_to(alpha_s, x_t) * (x_t * expand_to((1.0 - c) / alpha_t, x_t) + expand_to(c, x_t) * x0)
    std = expand_to(sigma_s * jnp.sqrt(c), x_t)
    return mean + std * noise


def ddim_step(x_t, eps_hat, logsnr_t, logsnr_s, noise=None, clip=True):
    """Deterministic DDIM step: x_s = alpha_s x0_hat + sigma_s eps', eps' recomputed from the
    (clamped) x0_hat. `noise` is ignored (kept so both steps share one signature)."""
    del noise
    x0 = predict_x0(x_t, logsnr_t, eps_hat, clip)
    alpha_t, sigma_t = alpha_sigma(logsnr_t)
    alpha_s, sigma_s = alpha_sigma(logsnr_s)
    eps = (x_t - expand_to(alpha_t, x_t) * x0) / expand_to(sigma_t, x_t)
    return expand_to(alpha_s, x_t) * x0 + expand_to(sigma_s, x_t) * eps


def reverse_step(cfg: DiffusionConfig):
    """The configured reverse step function (`ancestral_step` or `ddim_step`)."""
    return {"ancestral": ancestral_step, "ddim": ddim_step}[cfg.sampler]


def time_grid(steps: int) -> np.ndarray:
    """(steps + 1,) float32 times linspace(1, 0, steps + 1); step i goes t[i] -> t[i + 1]."""
    steps = positive_int(steps, "steps", where="time_grid")
    return np.linspace(1.0, 0.0, steps + 1, dtype=np.float32)

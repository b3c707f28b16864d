"""A supervised one-pass upsampler: the paper's group II (LiDAR-SR / ILN style), as a residual over `fill`.

The same Efficient U-Net as the diffusion model (`lidarup_jax.model`), trained with an L1 loss
to output the dense image directly, in ONE network evaluation: no noise, no sampling loop. The
U-Net's time input is a constant (``RegressionSettings.log_snr``), so its time embedding is a
fixed bias. Inputs and outputs, per pixel:

* ``x`` (3 data channels): the known pixels (depth, reflectance; 0 where generated) and the
  mask (+1 generated, −1 known);
* ``prior`` (3 channels, the residual model's second input): `lidarup_jax.diffusion.prior.column_fill` of
  the known pixels (validity-aware linear interpolation, method ``fill``) and its validity
  (+1 valid, −1 no return);
* output (3 channels): a depth and a reflectance residual added to ``fill`` (normalised
  domain), and a validity logit added to ``validity_prior_logit`` × fill's validity.

The network's last convolution starts at zero, so an untrained model reproduces ``fill``
exactly (and says "no return" exactly where fill does). Where the validity probability is
below ``drop_threshold`` the prediction is "no return" (−1, −1), which is what the ``seed``
protocol rewards on ray drop; ``drop_threshold = 0`` keeps every pixel fill-like, which is what
``masked`` rewards (it only scores pixels whose truth has a return). Known rows are copied bit
for bit. Images follow the project's conventions: (B, H, W, 2) NHWC, normalised log-depth and
reflectance in [−1, 1], invalid = −1 (as `lidarup_jax.diffusion.sampling.upsample`'s output).

    config = regression_config("tiny")
    state = init_regression_state(config, jax.random.key(0))
    state, aux = regression_train_step(state, images, RegressionSettings())  # images: (N, H, W, 2) train scans
    dense = predict(state.model_params(), sparse_img, ratio=4)               # (B, H, W, 2)

Loss (`regression_loss`), over the generated pixels of a batch: depth L1 on pixels whose truth
has a return (in metres / ``depth_scale_m`` for ``depth_loss="metric"``, the unit the depth
MAE is reported in; or in the normalised log domain for ``"log"``), reflectance L1 on the same
pixels ([0, 1] scale), and binary cross-entropy of the validity logit on every generated pixel
(target: the truth has a return), weighted by ``validity_weight``.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax

from lidarup_jax.diffusion.prior import column_fill
from lidarup_jax.diffusion.training import TrainState, depth_metres, init_train_state, make_optimizer
from lidarup_jax.geometry.projection import row_is_kept, validity_threshold
from lidarup_jax.model.config import Config, load_config
from lidarup_jax.model.denoiser import denoise, init_params
from lidarup_jax.model.params import ModelParams

__all__ = [
    "DEPTH_LOSSES",
    "RegressionSettings",
    "regression_config",
    "is_regression_model",
    "row_mask",
    "network_inputs",
    "forward",
    "decode",
    "regression_loss",
    "draw_batch",
    "init_regression_state",
    "regression_train_step",
    "predict_dense",
    "predict_readings",
    "predict",
]

DEPTH_LOSSES = ("metric", "log")
_DATA_CHANNELS = 3  # depth, reflectance, validity logit


@dataclasses.dataclass(frozen=True)
class RegressionSettings:
    """Static settings of the regression model's loss, inputs and decoding (hashable).

    Attributes:
      ratio: row factor r of the training thinning (kept rows r0, r0 + r, ...).
      row_offsets: the offsets r0 drawn in training; None (default): every offset 0..ratio-1
        (``ratio``× the data).
      crop_width: azimuth crop of the training batches (columns); None: full width.
      flip: mirror half of the training crops left-right.
      batch_size: training crops per step.
      log_snr: the constant time input of the U-Net.
      depth_loss: ``"metric"`` (L1 in metres / depth_scale_m) or ``"log"`` (normalised domain).
      depth_scale_m: metres per loss unit of the metric depth loss.
      reflectance_weight, validity_weight: weights of the reflectance L1 and validity BCE.
      validity_prior_logit: logit given to fill's validity (±), to which the network adds.
      drop_threshold: validity probability under which a generated pixel is "no return".
    """

    ratio: int = 4
    row_offsets: tuple[int, ...] | None = None
    crop_width: int | None = 256
    flip: bool = True
    batch_size: int = 8
    log_snr: float = 0.0
    depth_loss: str = "metric"
    depth_scale_m: float = 10.0
    reflectance_weight: float = 1.0
    validity_weight: float = 0.1
    validity_prior_logit: float = 4.0
    drop_threshold: float = 0.5

    def __post_init__(self):
        if isinstance(self.ratio, bool) or int(self.ratio) != self.ratio or self.ratio < 1:
            raise ValueError(f"RegressionSettings: ratio must be a positive integer, got {self.ratio!r}")
        offsets = range(int(self.ratio)) if self.row_offsets is None else self.row_offsets
        object.__setattr__(self, "row_offsets", tuple(int(r) for r in offsets))
        if not self.row_offsets or any(not 0 <= r < self.ratio for r in self.row_offsets):
            raise ValueError(f"RegressionSettings: row_offsets must lie in [0, {self.ratio}), got {self.row_offsets}")
        if self.depth_loss not in DEPTH_LOSSES:
            raise ValueError(f"RegressionSettings: unknown depth_loss {self.depth_loss!r}; known: {DEPTH_LOSSES}")
        if self.crop_width is not None and self.crop_width < 1:
            raise ValueError(f"RegressionSettings: crop_width must be >= 1 or None, got {self.crop_width}")
        if self.batch_size < 1 or self.depth_scale_m <= 0:
            raise ValueError("RegressionSettings: batch_size and depth_scale_m must be positive")
        if not 0.0 <= self.drop_threshold <= 1.0:
            raise ValueError(f"RegressionSettings: drop_threshold must lie in [0, 1], got {self.drop_threshold}")


def regression_config(base: str | Config = "tiny", *, base_channels: int | None = None, **train_overrides) -> Config:
    """The regression network's `Config`: ``base``'s image and U-Net with 3 data channels and the
    ``column_fill`` prior input; ``base_channels`` widens it; ``train_overrides`` replace
    `TrainConfig` fields (learning_rate, total_steps, warmup_steps, batch_size, ...)."""
    cfg = load_config(base) if isinstance(base, str) else base
    model = dataclasses.replace(cfg.model, data_channels=_DATA_CHANNELS, prior="column_fill", validity_channel=False)
    if base_channels is not None:
        model = dataclasses.replace(model, base_channels=int(base_channels))
    train = dataclasses.replace(cfg.train, **train_overrides) if train_overrides else cfg.train
    return dataclasses.replace(cfg, name=f"regress-{cfg.name}", model=model, train=train)


def is_regression_model(params: ModelParams) -> bool:
    """Whether ``params`` is a regression model (3 data channels, column_fill prior, and not a
    diffusion model's validity channel)."""
    m = params.config.model
    return m.data_channels == _DATA_CHANNELS and m.prior == "column_fill" and not m.validity_channel


def row_mask(height: int, ratio: int, offset=0):
    """(H,) float32 (or (B, H) for a (B,) ``offset``): 1 on generated rows, i.e. (i − r0) mod r != 0
    (`lidarup_jax.geometry.projection.row_is_kept` shifted by the offset r0)."""
    rows = jnp.arange(height) - jnp.asarray(offset)[..., None]
    return (~row_is_kept(rows, jnp.asarray(ratio))).astype(jnp.float32)


def network_inputs(known, mask, spec):
    """The network's (x, prior, fill) for a dense image whose generated pixels are unknown.

    Args:
      known: (B, H, W, 2) normalised image; values under ``mask = 1`` are ignored.
      mask: (B, H, W) 1 = generated.
      spec: ImageSpec (validity threshold).
    Returns:
      x (B, H, W, 3), prior (B, H, W, 3), fill (B, H, W, 2) = `column_fill(known, mask)`.
    """
    known = jnp.asarray(known, jnp.float32)
    mask = jnp.asarray(mask, jnp.float32)
    fill = column_fill(known, mask, spec)
    gen = mask[..., None]
    x = jnp.concatenate([known * (1.0 - gen), 2.0 * gen - 1.0], axis=-1)
    valid = jnp.where(fill[..., :1] > validity_threshold(spec), 1.0, -1.0)
    return x, jnp.concatenate([fill, valid], axis=-1), fill


def forward(params: ModelParams, known, mask, settings: RegressionSettings = RegressionSettings(), *, coords=None):
    """One network pass: (fill (B,H,W,2), raw output (B,H,W,3), prior (B,H,W,3))."""
    x, prior, fill = network_inputs(known, mask, params.config.image)
    log_snr = jnp.full((x.shape[0],), settings.log_snr, jnp.float32)
    out = denoise(params, x, log_snr, coords=coords, prior=prior)
    return fill, out, prior


def decode(fill, out, prior, settings: RegressionSettings = RegressionSettings()):
    """Residual output -> (image (B,H,W,2) in [−1, 1] before dropping, validity logit (B,H,W))."""
    image = jnp.clip(fill + out[..., :2], -1.0, 1.0)
    logit = out[..., 2] + settings.validity_prior_logit * prior[..., 2]
    return image, logit


def regression_loss(weights, coords, config: Config, images, mask, settings: RegressionSettings = RegressionSettings()):
    """Loss of one batch and its parts.

    Args:
      weights: U-Net weights; coords: (H, W, 2) ray angles of ``images`` (radians).
      config: static regression `Config`; images: (B, H, W, 2) dense ground truth.
      mask: (B, H, W) 1 on generated pixels.
    Returns:
      (loss scalar, {"depth", "reflectance", "validity", "depth_mae_m"}).
    """
    spec = config.image
    params = ModelParams(weights=weights, coords=coords, config=config)
    fill, out, prior = forward(params, images, mask, settings, coords=coords)
    pred, logit = decode(fill, out, prior, settings)
    gen = jnp.asarray(mask, jnp.float32)
    true_valid = (images[..., 0] > validity_threshold(spec)).astype(jnp.float32)
    w = gen * true_valid
    n_valid = jnp.maximum(w.sum(), 1.0)
    err_m = jnp.abs(depth_metres(pred[..., 0], spec) - depth_metres(images[..., 0], spec))
    if settings.depth_loss == "metric":
        depth = (err_m * w).sum() / n_valid / settings.depth_scale_m
    else:
        depth = (jnp.abs(pred[..., 0] - images[..., 0]) * w).sum() / n_valid
    refl = (0.5 * jnp.abs(pred[..., 1] - images[..., 1]) * w).sum() / n_valid
    bce = optax.sigmoid_binary_cross_entropy(logit, true_valid)
    validity = (bce * gen).sum() / jnp.maximum(gen.sum(), 1.0)
    loss = depth + settings.reflectance_weight * refl + settings.validity_weight * validity
    aux = {"depth": depth, "reflectance": refl, "validity": validity, "depth_mae_m": (err_m * w).sum() / n_valid}
    return loss, aux


def draw_batch(key, images, coords, settings: RegressionSettings = RegressionSettings()):
    """One training batch from the dense scans: scans, row offsets, one azimuth crop, flips.

    Args:
      images: (N, H, W, 2) dense scans; coords: (H, W, 2) their ray angles.
    Returns:
      batch (B, H, Wc, 2), coords (H, Wc, 2), mask (B, H, Wc) with 1 on the rows the offset
      r0 of each sample leaves out. The crop offset is shared by the batch (the U-Net takes one
      angle table per call); each sample draws its scan, r0 and flip.
    """
    k_scan, k_off, k_crop, k_flip = jax.random.split(key, 4)
    b = settings.batch_size
    n, h, w, _ = images.shape
    batch = images[jax.random.randint(k_scan, (b,), 0, n)]
    offsets = jnp.asarray(settings.row_offsets)[jax.random.randint(k_off, (b,), 0, len(settings.row_offsets))]
    if settings.crop_width is not None and settings.crop_width < w:
        cols = (jax.random.randint(k_crop, (), 0, w) + jnp.arange(settings.crop_width)) % w
        batch, coords = jnp.take(batch, cols, axis=2), jnp.take(coords, cols, axis=1)
    if settings.flip:
        flip = jax.random.bernoulli(k_flip, 0.5, (b,))[:, None, None, None]
        batch = jnp.where(flip, batch[:, :, ::-1], batch)
    mask = jnp.broadcast_to(row_mask(h, settings.ratio, offsets)[:, :, None], batch.shape[:3])
    return batch, coords, mask


def init_regression_state(config: Config, key) -> TrainState:
    """Fresh `TrainState` (weights, EMA, AdamW state with `config.train`'s schedule)."""
    if config.model.data_channels != _DATA_CHANNELS or config.model.prior != "column_fill":
        raise ValueError("init_regression_state: config is not a regression config (use regression_config)")
    k_params, k_state = jax.random.split(key)
    return init_train_state(config, k_state, params=init_params(config, k_params))


def _ema(state: TrainState, weights):
    cfg = state.config.train
    decay = jnp.where(state.step >= cfg.ema_start, cfg.ema_decay, 0.0)
    return jax.tree_util.tree_map(lambda e, p: decay * e + (1.0 - decay) * p, state.ema_weights, weights)


@functools.partial(jax.jit, static_argnames=("settings",), donate_argnums=(0,))
def regression_train_step(state: TrainState, images, settings: RegressionSettings = RegressionSettings()):
    """One AdamW step on a batch drawn from ``images`` (N, H, W, 2) with ``state.key``.

    Returns (new state, {"loss", "depth", "reflectance", "validity", "depth_mae_m", "grad_norm"}).
    Deterministic given the state: a run resumed from a checkpoint repeats the same steps.
    """
    key, k_batch = jax.random.split(state.key)
    batch, coords, mask = draw_batch(k_batch, images, state.coords, settings)
    grad_fn = jax.value_and_grad(regression_loss, has_aux=True)
    (loss, aux), grads = grad_fn(state.weights, coords, state.config, batch, mask, settings)
    updates, opt_state = make_optimizer(state.config.train).update(grads, state.opt_state, state.weights)
    weights = optax.apply_updates(state.weights, updates)
    new = state.replace(step=state.step + 1, weights=weights, ema_weights=_ema(state, weights), opt_state=opt_state, key=key)
    return new, {"loss": loss, "grad_norm": optax.tree.norm(grads), **aux}


def _logit(p: float) -> float:
    return math.log(p) - math.log1p(-p) if p < 1.0 else math.inf


@functools.partial(jax.jit, static_argnames=("settings", "thresholds"))
def _predict_masked(params: ModelParams, known, mask, settings: RegressionSettings, thresholds: tuple[float, ...]):
    """One network pass, read at each drop threshold: a tuple of (B, H, W, 2) images."""
    fill, out, prior = forward(params, known, mask, settings)
    image, logit = decode(fill, out, prior, settings)
    generated = mask[..., None] > 0.5
    known = jnp.asarray(known, jnp.float32)
    readings = []
    for threshold in thresholds:
        read = jnp.where((logit < _logit(threshold))[..., None], -1.0, image) if threshold > 0.0 else image
        readings.append(jnp.where(generated, read, known))
    return tuple(readings)


def _checked(params, image, mask, where: str):
    if not isinstance(params, ModelParams) or not is_regression_model(params):
        raise ValueError(f"{where}: params is not a regression model (3 data channels, column_fill prior)")
    image = jnp.asarray(image, jnp.float32)
    if image.ndim != 4 or image.shape[-1] != 2:
        raise ValueError(f"{where}: image must be (B, H, W, 2), got {tuple(image.shape)}")
    return image, jnp.broadcast_to(jnp.asarray(mask, jnp.float32), image.shape[:3])


def predict_dense(params: ModelParams, image, mask, settings: RegressionSettings = RegressionSettings()):
    """Fill the pixels where ``mask`` is 1 of (B, H, W, 2) ``image`` in one pass; known ones are kept.

    Args:
      params: a regression model (`is_regression_model`); image: (B, H, W, 2) normalised;
      mask: (B, H, W) or (H, W), 1 = generate; settings: ``drop_threshold`` etc.
    Returns:
      (B, H, W, 2) float32 normalised image, invalid = −1.
    """
    image, mask = _checked(params, image, mask, "predict_dense")
    return _predict_masked(params, image, mask, settings, (settings.drop_threshold,))[0]


def predict_readings(params: ModelParams, image, mask, thresholds, settings: RegressionSettings = RegressionSettings()):
    """`predict_dense` at several drop thresholds from ONE network pass: a tuple of (B, H, W, 2)
    images, one per threshold in ``thresholds`` (0 = never drop); ``settings.drop_threshold`` is
    not used."""
    thresholds = tuple(float(t) for t in thresholds)
    if not thresholds or any(not 0.0 <= t <= 1.0 for t in thresholds):
        raise ValueError(f"predict_readings: thresholds must be a non-empty list in [0, 1], got {thresholds}")
    image, mask = _checked(params, image, mask, "predict_readings")
    return _predict_masked(params, image, mask, settings, thresholds)


def predict(params: ModelParams, sparse_img, ratio: int = 4, *, settings: RegressionSettings | None = None, offset: int = 0):
    """Upsample sparse scans in rows by ``ratio`` in one network pass.

    Args:
      params: a regression model (from `restore_params` of a ``experiments.regress`` run).
      sparse_img: (h, W, 2) or (B, h, W, 2) normalised sparse rows (as `sampling.upsample`);
        they become dense rows offset, offset + r, ... of an (h·r, W) image.
      ratio: row factor r; settings: decoding (default: ``RegressionSettings(ratio=ratio)``);
      offset: the dense row of the first sparse row (0 as `sampling.upsample`).
    Returns:
      (h·r, W, 2) or (B, h·r, W, 2) float32; the known rows equal the input bit for bit.
    """
    x = np.asarray(sparse_img, np.float32) if not isinstance(sparse_img, jax.Array) else sparse_img
    single = x.ndim == 3
    x = jnp.asarray(x)[None] if single else jnp.asarray(x)
    if x.ndim != 4 or x.shape[-1] != 2:
        raise ValueError(f"predict: sparse_img must be (h, W, 2) or (B, h, W, 2), got {tuple(x.shape)}")
    if isinstance(ratio, bool) or int(ratio) != ratio or ratio < 1 or not 0 <= offset < ratio:
        raise ValueError(f"predict: need a positive integer ratio and 0 <= offset < ratio, got {ratio!r}, {offset!r}")
    height = x.shape[1] * int(ratio)
    spec = params.config.image
    if (height, x.shape[2]) != (spec.height, spec.width):
        raise ValueError(f"predict: {x.shape[1]} rows x {ratio} = {height}x{x.shape[2]}, the model's image is {spec.height}x{spec.width}")
    rows = (jnp.arange(x.shape[1]) * int(ratio) + int(offset))
    dense = jnp.full((x.shape[0], height, x.shape[2], 2), -1.0, jnp.float32).at[:, rows].set(x)
    settings = RegressionSettings(ratio=int(ratio)) if settings is None else settings
    out = predict_dense(params, dense, row_mask(height, int(ratio), offset)[None, :, None], settings)
    return out[0] if single else out

"""The denoiser as pure functions over `ModelParams`.

    params = init_params(load_config("c"), jax.random.key(0))    # 31,099,650 weights, ~1 s
    eps = denoise(params, x_t, log_snr)                           # (B,H,W,2), jittable

Sampling runs evaluate the network many times on the same ray-angle table; the in_conv
contribution of the coordinate features is then computed once:

    term = precompute_coord_term(params)                          # (1,H,W,C_0), outside the loop
    eps = denoise_cached(params, term, x_t, log_snr)              # == denoise(params, x_t, log_snr)

and so are the Winograd planes of the wide 3x3 kernels, which lets the CPU take Winograd on
layers where transforming the kernel on every call would cost more than it saves:

    planes = precompute_winograd_planes(params)                   # outside the loop
    eps = denoise_cached(params, term, x_t, log_snr, winograd_planes=planes)  # == up to ~1e-5

Both functions are pure; pass ``params`` (and ``term``) as jit arguments, never close over them.
"""

from __future__ import annotations

import functools
import math
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np

from lidarup_jax.geometry.projection import ray_angles
from lidarup_jax.model.config import Config, ModelConfig
from lidarup_jax.model.params import ModelParams, nest_flat_dict
from lidarup_jax.model.cpu_conv import WINOGRAD_COLLECTION, winograd_planes_tree
from lidarup_jax.model.unet import EfficientUNet, level_channels

__all__ = [
    "build_unet",
    "init_params",
    "init_weights",
    "weight_shapes",
    "denoise",
    "precompute_coord_term",
    "precompute_winograd_planes",
    "denoise_cached",
]

# Modules whose kernel and bias start at zero (R2DM's `zero_out`).
_ZERO_INIT = ("conv2", "out_conv", "out_proj")


@functools.lru_cache(maxsize=32)
def build_unet(model_cfg: ModelConfig, height: int, width: int) -> EfficientUNet:
    """The Linen module for a model config and full image size (height, width)."""
    return EfficientUNet(model_cfg, height, width)


def _unet(config: Config) -> EfficientUNet:
    return build_unet(config.model, config.image.height, config.image.width)


def weight_shapes(config: Config) -> dict:
    """Nested dict of `jax.ShapeDtypeStruct` of the U-Net weights (no compute, no compile).

    Parameter shapes do not depend on the spatial size beyond the Fourier feature count (fixed
    by ``config.image``), so the module is traced abstractly at the smallest valid size.
    """
    return _weight_shapes(config.model, config.image.height, config.image.width)


@functools.lru_cache(maxsize=32)
def _weight_shapes(model_cfg: ModelConfig, height: int, width: int):
    unet = build_unet(model_cfg, height, width)
    s = 2 ** (model_cfg.num_levels - 1)
    x = jax.ShapeDtypeStruct((1, s, s, model_cfg.input_channels), jnp.float32)
    t = jax.ShapeDtypeStruct((1,), jnp.float32)
    c = jax.ShapeDtypeStruct((s, s, 2), jnp.float32)
    shapes = jax.eval_shape(unet.init, jax.ShapeDtypeStruct((2,), jnp.uint32), x, t, c)
    return shapes["params"]


def _seed_words(key) -> list[int]:
    key = jnp.asarray(key) if not isinstance(key, jax.Array) else key
    if jnp.issubdtype(key.dtype, jax.dtypes.prng_key):
        key = jax.random.key_data(key)
    return [int(v) for v in np.asarray(key).ravel()]


def init_weights(config: Config, key) -> dict:
    """Fresh U-Net weights (nested dict of float32 arrays), R2DM / PyTorch-default init.

    * conv and dense kernels and biases: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) (PyTorch default);
    * attention qkv kernel: Glorot uniform, qkv bias 0 (``nn.MultiheadAttention``);
    * GroupNorm scale 1, bias 0;
    * zero: every residual block's ``conv2``, the attention ``out_proj`` and ``out_conv``.

    The leaves are drawn directly with numpy from a generator seeded by ``key`` (deterministic
    per key), which avoids compiling ``model.init`` for a 31 M-parameter network.
    """
    shapes = weight_shapes(config)
    rng = np.random.default_rng(_seed_words(key))
    flat = jax.tree_util.tree_flatten_with_path(shapes)[0]
    # kernel shapes by module path, to give biases their fan-in
    kernels = {tuple(_names(p))[:-1]: s.shape for p, s in flat if _names(p)[-1] == "kernel"}
    leaves = {}
    for path, sd in flat:
        names = _names(path)
        module, leaf = names[-2], names[-1]
        shape = sd.shape
        if module.startswith("norm"):
            arr = np.ones(shape, np.float32) if leaf == "scale" else np.zeros(shape, np.float32)
        elif module in _ZERO_INIT or (module == "qkv" and leaf == "bias"):
            arr = np.zeros(shape, np.float32)
        else:
            kshape = shape if leaf == "kernel" else kernels[tuple(names[:-1])]
            fan_in = int(np.prod(kshape[:-1]))
            if module == "qkv":
                bound = math.sqrt(6.0 / (fan_in + kshape[-1]))
            else:
                bound = 1.0 / math.sqrt(fan_in)
            arr = (rng.random(shape, dtype=np.float32) * np.float32(2 * bound) - np.float32(bound)).astype(np.float32)
        leaves[tuple(names)] = arr
    return nest_flat_dict({k: jnp.asarray(v) for k, v in leaves.items()})


def init_params(config: Config, key) -> ModelParams:
    """Freshly initialised `ModelParams` for ``config``; coords = ``ray_angles(config.image)``."""
    if not isinstance(config, Config):
        raise ValueError(f"init_params: expected a Config, got {type(config).__name__}")
    return ModelParams(weights=init_weights(config, key), coords=jnp.asarray(ray_angles(config.image)), config=config)


def _names(path) -> list[str]:
    return [str(getattr(p, "key", p)) for p in path]


# --------------------------------------------------------------------------- forward
def _check_coords(params: ModelParams, coords, height: int, width: int):
    coords = params.coords if coords is None else coords
    if tuple(coords.shape) != (height, width, 2):
        raise ValueError(
            f"denoise: coords must have shape ({height}, {width}, 2) to match x, got {tuple(coords.shape)}"
            + (" (pass coords= for crops)" if coords is params.coords else "")
        )
    return jnp.asarray(coords, jnp.float32)


def _check_inputs(params: ModelParams, x, log_snr):
    if not isinstance(params, ModelParams):
        raise ValueError(f"denoise: params must be ModelParams, got {type(params).__name__}")
    mcfg = params.config.model
    x = jnp.asarray(x)
    if x.ndim != 4:
        raise ValueError(f"denoise: x must be (B, H, W, C) NHWC, got shape {tuple(x.shape)}")
    b, h, w, c = x.shape
    if c != mcfg.data_channels:
        raise ValueError(f"denoise: x has {c} channels, the model expects {mcfg.data_channels} (NHWC layout)")
    f = 2 ** (mcfg.num_levels - 1)
    if h % f or w % f:
        raise ValueError(f"denoise: x's height and width ({h}x{w}) must be divisible by {f}")
    log_snr = jnp.asarray(log_snr, jnp.float32)
    if log_snr.ndim == 0:
        log_snr = jnp.broadcast_to(log_snr, (b,))
    if log_snr.shape != (b,):
        raise ValueError(f"denoise: log_snr must have shape ({b},) (one per sample), got {tuple(log_snr.shape)}")
    return x.astype(jnp.float32), log_snr


def _with_prior(params: ModelParams, x, prior):
    """x ++ prior along channels for a residual model; x unchanged for a plain one."""
    name = params.config.model.prior
    if name == "none":
        if prior is not None:
            raise ValueError("denoise: prior= given but the model's config has prior='none'")
        return x
    if prior is None:
        raise ValueError(f"denoise: the model was trained with prior={name!r}; pass prior= (see lidarup_jax.diffusion.prior)")
    prior = jnp.asarray(prior, jnp.float32)
    if prior.shape != x.shape:
        raise ValueError(f"denoise: prior must have x's shape {tuple(x.shape)}, got {tuple(prior.shape)}")
    return jnp.concatenate([x, prior], axis=-1)


def precompute_coord_term(params: ModelParams, coords: Optional[jax.Array] = None) -> jax.Array:
    """in_conv's coordinate-feature contribution plus bias, to reuse across network calls.

    Args:
      params: the model.
      coords: (H, W, 2) radians; default ``params.coords``.
    Returns:
      (1, H, W, C_0) float32 (or (1, 1, 1, C_0) without coordinate encoding).
    """
    if coords is None:
        coords = params.coords
    coords = jnp.asarray(coords, jnp.float32)
    if coords.ndim != 3 or coords.shape[-1] != 2:
        raise ValueError(f"precompute_coord_term: coords must be (H, W, 2), got {tuple(coords.shape)}")
    unet = _unet(params.config)
    return unet.apply({"params": params.weights}, coords, method=EfficientUNet.coord_term)


def precompute_winograd_planes(params: ModelParams) -> dict:
    """The F(4x4, 3x3) planes of the model's 3x3 kernels with 128+ channels (float32 compute), to
    reuse across the network calls of a sampling run (`denoise_cached`'s ``winograd_planes``).

    Returns:
      A nested dict mirroring ``params.weights`` with a (36, C, O) float32 ``planes`` leaf per such
      conv (config c: 420 MB); ``{}`` for bfloat16 compute, which never takes Winograd, and for
      ``conv_kernels="xla"``, which never reads them.
    """
    if params.config.model.compute_dtype != "float32" or params.config.model.conv_kernels == "xla":
        return {}
    return winograd_planes_tree(params.weights)


def denoise_cached(
    params: ModelParams,
    coord_term: jax.Array,
    x: jax.Array,
    log_snr: jax.Array,
    *,
    prior: Optional[jax.Array] = None,
    winograd_planes: Optional[dict] = None,
) -> jax.Array:
    """`denoise` with the coordinate term from `precompute_coord_term` (same H, W as x) and,
    optionally, the kernel planes from `precompute_winograd_planes` (the same result up to
    float32 rounding, ~1e-5 of the output's magnitude; faster on CPU)."""
    x, log_snr = _check_inputs(params, x, log_snr)
    _, h, w, _ = x.shape
    c0 = level_channels(params.config.model)[0]
    if coord_term.ndim != 4 or coord_term.shape[0] != 1 or coord_term.shape[-1] != c0 or (
        coord_term.shape[1:3] not in ((h, w), (1, 1))
    ):
        raise ValueError(
            f"denoise_cached: coord_term must be (1, {h}, {w}, {c0}) from precompute_coord_term, "
            f"got {tuple(coord_term.shape)}"
        )
    x = _with_prior(params, x, prior)
    unet = _unet(params.config)
    variables = {"params": params.weights}
    if winograd_planes:
        variables[WINOGRAD_COLLECTION] = winograd_planes
    return unet.apply(variables, x, log_snr, coord_term, method=EfficientUNet.forward_with_coord_term)


def denoise(
    params: ModelParams,
    x: jax.Array,
    log_snr: jax.Array,
    *,
    coords: Optional[jax.Array] = None,
    prior: Optional[jax.Array] = None,
) -> jax.Array:
    """The network output for a noisy image: the noise eps, or v for ``prediction="v"``
    (`lidarup_jax.diffusion.schedule.eps_from_output` turns either into a noise estimate).

    Args:
      params: `ModelParams` (weights, ray-angle table, static config).
      x: (B, H, W, C) float32 NHWC noisy image, C = ``config.model.data_channels``.
      log_snr: (B,) log-SNR lambda of each sample (a scalar is broadcast).
      coords: optional (H, W, 2) ray angles in radians for x (e.g. an azimuth crop of
        ``params.coords``); default ``params.coords``, which then must match x's H, W.
      prior: (B, H, W, C) prior image (`lidarup_jax.diffusion.prior.compute_prior`), required exactly
        when ``config.model.prior != "none"``; x is then the noisy *residual* image - prior.
    Returns:
      (B, H, W, C) float32 eps (or v).
    Raises:
      ValueError: wrong rank, channel count, size or log_snr shape.
    """
    x, log_snr = _check_inputs(params, x, log_snr)
    coords = _check_coords(params, coords, x.shape[1], x.shape[2])
    x = _with_prior(params, x, prior)
    unet = _unet(params.config)
    return unet.apply({"params": params.weights}, x, log_snr, coords)

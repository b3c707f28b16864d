"""R2DM's Efficient U-Net ("config H") as a Flax Linen module, NHWC.

Structure (SPEC.md, "Network: R2DM Efficient U-Net"); with L levels, C_0 = base_channels and
C_k = base_channels * channel_multipliers[k-1]:

    x (B,H,W,D) ++ fourier(coords) ──in_conv──> C_0
    down_0 .. down_{L-1}:  [conv3x3 C_{k}→C_{k+1}, FIR↓2 (k > 0)] → N_k res blocks → [attention]
    up_{L-1} .. up_0:      N_k res blocks (first maps in→out) → [attention] → [FIR↑2, conv3x3] (k > 0)
                           N_k = ``ModelConfig.blocks_per_level[k]`` (R2DM: the same count for a
                           level's down and up block)
                           input of up_k (k < L-1) is [upsampled path, skip from down_k]
    out_conv (zero-init) → eps (B,H,W,D)

Conventions:
  * Every conv and every resampling pads circularly along the width (azimuth wraps around) and
    with zeros along the height (``ModelConfig.circular_padding=False``: zeros on both axes).
  * GroupNorm with ``num_groups`` groups and ``gn_eps``; AdaGN = GroupNorm without affine, then
    ``h * (1 + scale) + shift`` with ``[scale, shift] = Dense(SiLU(temb))``.
  * Residual and attention outputs are multiplied by 1/sqrt(2) (R2DM's ``scale`` buffer).
  * Zero-initialised: each residual block's second conv, the attention output projection and
    ``out_conv``.
  * ``compute_dtype="bfloat16"``: convs / matmuls / elementwise run in bf16 (parameters stay
    float32 and are cast on use); GroupNorm statistics and the attention softmax are computed in
    float32; the output is float32.

Parameter tree (Flax layout; kernels HWIO for convs, (in, out) for dense):
    time_mlp_in, time_mlp_out                       Dense
    in_conv                                         {kernel (3,3,D+F,C_0), bias}
    down_k / up_k:
        down_conv / up_conv                         Conv3x3 (only where the block resamples)
        res_i: norm1 {scale, bias}, conv1, adagn (Dense temb→2*out), conv2, [skip (1x1)]
        attn:  norm {scale, bias}, qkv (Dense C→3C, [q, k, v]), out_proj (Dense C→C)
    out_conv

Precomputing the coordinate features
------------------------------------
The Fourier features depend only on the (fixed) ray-angle table, and a convolution is linear,
so ``in_conv([x, f]) = conv(x, K[..., :D, :]) + (conv(f, K[..., D:, :]) + b)``. The second
term, ``coord_term``, is the same for every call of a sampling run:

    term = model.apply(v, coords, method=EfficientUNet.coord_term)      # (1, H, W, C_0) f32
    eps  = model.apply(v, x, log_snr, term, method=EfficientUNet.forward_with_coord_term)

``model.apply(v, x, log_snr, coords)`` is exactly those two calls. `lidarup_jax.model.denoiser` wraps
this as ``precompute_coord_term`` / ``denoise_cached``.

Performance notes (XLA CPU, which lowers convs, dots and reductions to YNNPACK fusions)
---------------------------------------------------------------------------------------
* Convs are `lidarup_jax.model.cpu_conv.conv2d`: NHWC/HWIO, circular columns concatenated
  inside the fused pass that produces the conv input; on CPU, Winograd F(4x4, 3x3) and custom
  kernel / input gradients picked by layer shape (`lidarup_jax.model.cpu_conv`,
  `lidarup_jax.model.winograd`). ``ModelConfig.conv_kernels="xla"`` gives every conv XLA's plain
  convolution and plain autodiff instead (the same network up to float32 rounding).
* GroupNorm statistics come from per-channel sums of x and x^2 (no centred copy), combined per
  group with one-hot matmuls (see `group_norm_stats`); a conv's bias is folded into the
  AdaGN statistics instead of being added to the conv output in a separate pass.
* FIR resampling is strided slicing + multiply-adds (a fused elementwise pass), not a conv.
* Attention uses one (3, B, heads, N, d) transpose so both matmuls contract minor dims.
On a 2-core CPU the config-H forward spends ~85 % of its time in the 3x3 convs.
"""

from __future__ import annotations

import functools
import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn
from jax import lax

from lidarup_jax.model.config import ModelConfig
from lidarup_jax.model.cpu_conv import WINOGRAD_COLLECTION, conv2d, cotangent_materialized, pad_axis

__all__ = [
    "EfficientUNet",
    "fourier_features",
    "num_fourier_features",
    "timestep_embedding",
    "fir_downsample",
    "fir_upsample",
    "group_norm",
    "group_norm_stats",
]

RESIDUAL_SCALE = float(np.float32(1.0 / np.sqrt(2.0)))


# ----------------------------------------------------------------------------- initialisers
def torch_uniform_init(fan_in: int):
    """PyTorch's default Conv/Linear init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) (kernel and bias)."""
    bound = 1.0 / math.sqrt(max(fan_in, 1))

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def xavier_uniform_init(fan_in: int, fan_out: int):
    """Glorot-uniform (PyTorch ``nn.MultiheadAttention.in_proj_weight``)."""
    bound = math.sqrt(6.0 / (fan_in + fan_out))

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


# ----------------------------------------------------------------------------- pure ops
def num_fourier_features(height: int, width: int) -> tuple[int, int]:
    """(L_h, L_w) = (ceil(log2 H), ceil(log2 W)): frequencies per angle of the encoding."""
    return int(math.ceil(math.log2(height))), int(math.ceil(math.log2(width)))


def fourier_features(coords: jax.Array, num_h: int, num_w: int) -> jax.Array:
    """R2DM's Fourier features of the ray-angle table.

    Args:
      coords: (..., 2) angles in radians, [..., 0] elevation, [..., 1] azimuth.
      num_h, num_w: L_h, L_w (see `num_fourier_features`).

    Returns:
      (..., 2 * (L_h + L_w)) float32: [sin of all, cos of all] of
      (elevation * 2^k for k < L_h, then azimuth * 2^k for k < L_w); no pi, zero phase.
    """
    coords = jnp.asarray(coords, jnp.float32)
    fh = jnp.exp2(jnp.arange(num_h, dtype=jnp.float32))
    fw = jnp.exp2(jnp.arange(num_w, dtype=jnp.float32))
    ang = jnp.concatenate([coords[..., :1] * fh, coords[..., 1:2] * fw], axis=-1)
    return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], axis=-1)


def timestep_embedding(log_snr: jax.Array, channels: int, max_period: float = 10_000.0) -> jax.Array:
    """Sinusoidal embedding (B,) -> (B, channels) float32: [sin(l*f_k), cos(l*f_k)],
    f_k = exp(-ln(max_period) * k / (channels/2 - 1)), k < channels/2."""
    half = channels // 2
    k = jnp.arange(half, dtype=jnp.float32)
    freqs = jnp.exp(-math.log(max_period) / (half - 1) * k)
    arg = jnp.asarray(log_snr, jnp.float32)[:, None] * freqs[None, :]
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


def _fir_down_axis(x: jax.Array, axis: int, circular: bool) -> jax.Array:
    # pad 1 both sides, [1,3,3,1]/8 at stride 2: out[i] = (p[2i] + 3 p[2i+1] + 3 p[2i+2] + p[2i+3]) / 8
    n = x.shape[axis]
    if n % 2:
        raise ValueError(f"fir_downsample: axis {axis} has odd size {n}")
    p = pad_axis(x, axis, 1, 1, circular)
    taps = [lax.slice_in_dim(p, s, s + n - 1, stride=2, axis=axis) for s in range(4)]
    return (taps[0] + taps[3]) * 0.125 + (taps[1] + taps[2]) * 0.375


def _fir_up_axis(x: jax.Array, axis: int, circular: bool) -> jax.Array:
    # zero-insertion, pad (2, 1), 2*[1,3,3,1]/8: out[2i] = (x[i-1] + 3 x[i]) / 4, out[2i+1] = (3 x[i] + x[i+1]) / 4
    n = x.shape[axis]
    p = pad_axis(x, axis, 1, 1, circular)
    prev = lax.slice_in_dim(p, 0, n, axis=axis)
    nxt = lax.slice_in_dim(p, 2, n + 2, axis=axis)
    x75 = x * 0.75
    even = prev * 0.25 + x75
    odd = x75 + nxt * 0.25
    y = jnp.stack([even, odd], axis=axis + 1)
    shape = list(x.shape)
    shape[axis] = 2 * n
    return y.reshape(shape)


def fir_downsample(x: jax.Array, circular: bool = True) -> jax.Array:
    """(B,H,W,C) -> (B,H/2,W/2,C): separable [1,3,3,1]/8 low-pass at stride 2, padding 1 on each
    side first (zeros along H, circular along W when ``circular``)."""
    x = _fir_down_axis(x, 1, False)
    return _fir_down_axis(x, 2, circular)


def fir_upsample(x: jax.Array, circular: bool = True) -> jax.Array:
    """(B,H,W,C) -> (B,2H,2W,C): x2 zero-insertion, pad (2 before, 1 after), separable
    2*[1,3,3,1]/8 per axis; the padding is taken from the low-resolution tensor (zeros along
    H, circular along W when ``circular``)."""
    x = _fir_up_axis(x, 1, False)
    return _fir_up_axis(x, 2, circular)


def _group_onehot(channels: int, num_groups: int) -> np.ndarray:
    """(C, G) float32 matrix with A[c, g] = 1 when channel c is in group g."""
    return np.eye(num_groups, dtype=np.float32).repeat(channels // num_groups, axis=0)


def group_norm_stats(x: jax.Array, num_groups: int, eps: float, bias: jax.Array | None = None):
    """Per-channel (mean, 1/std) of GroupNorm over (H, W, C/G), for ``x + bias``.

    Built for XLA CPU: two per-channel reductions over (H, W) (sums of x and x^2, read straight
    from x: no centred copy), then the group statistics from the law of total variance,
    ``var_g = mean_c(var_c) + mean_c((mu_c + bias_c - mean_g)^2)``, on (B, C) vectors. Groups
    are gathered and scattered with tiny one-hot matmuls rather than reshapes: a reshape of the
    statistics fused into the normalising pass makes XLA's loop emitter do index arithmetic per
    pixel (measured 6x slower for that pass). ``bias`` (per channel) lets a conv's bias stay out
    of the materialised conv output.

    Args:
      x: (B, H, W, C); bias: optional (C,).
    Returns:
      mean, rstd: (B, 1, 1, C) float32, so that GroupNorm(x + bias) = (x + bias - mean) * rstd.
    """
    b, h, w, c = x.shape
    cg = c // num_groups
    onehot = jnp.asarray(_group_onehot(c, num_groups))  # (C, G)
    hi = lax.Precision.HIGHEST
    xf = x.astype(jnp.float32)
    n = h * w
    mu = jnp.sum(xf, axis=(1, 2)) / n  # (B, C)
    var_c = jnp.maximum(jnp.sum(jnp.square(xf), axis=(1, 2)) / n - jnp.square(mu), 0.0)
    if bias is not None:
        mu = mu + bias.astype(jnp.float32)
    mean_c = jnp.dot(jnp.dot(mu, onehot, precision=hi) / cg, onehot.T, precision=hi)
    var_g = jnp.dot(var_c + jnp.square(mu - mean_c), onehot, precision=hi) / cg
    rstd_c = jnp.dot(lax.rsqrt(var_g + eps), onehot.T, precision=hi)
    return mean_c[:, None, None, :], rstd_c[:, None, None, :]


def group_norm(x: jax.Array, num_groups: int, eps: float, bias: jax.Array | None = None) -> jax.Array:
    """GroupNorm without affine of ``x (+ bias)`` over (H, W, C/G) per sample, float32 out."""
    mean, rstd = group_norm_stats(x, num_groups, eps, bias)
    xf = x.astype(jnp.float32)
    if bias is not None:
        xf = xf + bias.astype(jnp.float32)
    return (xf - mean) * rstd


# ----------------------------------------------------------------------------- modules
class Conv(nn.Module):
    """k x k conv with R2DM padding. Params: kernel (k,k,in,out), bias (out,); optionally the
    kernel's Winograd planes in the `WINOGRAD_COLLECTION` collection (`winograd_planes_tree`).
    ``kernels``: `conv2d`'s choice ("auto" or "xla", ``ModelConfig.conv_kernels``)."""

    features: int
    kernel_size: int = 3
    zero_init: bool = False
    circular: bool = True
    dtype: Any = jnp.float32
    kernels: str = "auto"

    @nn.compact
    def __call__(self, x, defer_bias: bool = False):
        """-> conv(x) + bias, or ``(conv(x), bias)`` with ``defer_bias`` (for the caller to fuse)."""
        cin = x.shape[-1]
        fan_in = cin * self.kernel_size**2
        init = nn.initializers.zeros if self.zero_init else torch_uniform_init(fan_in)
        kernel = self.param("kernel", init, (self.kernel_size, self.kernel_size, cin, self.features))
        bias = self.param("bias", init, (self.features,))
        planes = self.get_variable(WINOGRAD_COLLECTION, "planes") if self.has_variable(WINOGRAD_COLLECTION, "planes") else None
        y = conv2d(x.astype(self.dtype), kernel.astype(self.dtype), None, self.circular, planes=planes, kernels=self.kernels)
        if defer_bias:
            return y, bias
        return y + bias.astype(self.dtype)


class Dense(nn.Module):
    """y = x @ kernel + bias. Params: kernel (in, out), bias (out,)."""

    features: int
    zero_init: bool = False
    dtype: Any = jnp.float32
    xavier: bool = False

    @nn.compact
    def __call__(self, x):
        cin = x.shape[-1]
        if self.zero_init:
            kinit = binit = nn.initializers.zeros
        elif self.xavier:
            kinit, binit = xavier_uniform_init(cin, self.features), nn.initializers.zeros
        else:
            kinit = binit = torch_uniform_init(cin)
        kernel = self.param("kernel", kinit, (cin, self.features))
        bias = self.param("bias", binit, (self.features,))
        return jnp.dot(x.astype(self.dtype), kernel.astype(self.dtype)) + bias.astype(self.dtype)


class GroupNorm(nn.Module):
    """GroupNorm with affine. Params: scale (C,) = 1, bias (C,) = 0."""

    num_groups: int
    eps: float
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x):
        c = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (c,))
        bias = self.param("bias", nn.initializers.zeros, (c,))
        mean, rstd = group_norm_stats(x, self.num_groups, self.eps)
        gain = rstd * scale
        return (x.astype(jnp.float32) * gain + (bias - mean * gain)).astype(self.dtype)


class ResBlock(nn.Module):
    """GN → SiLU → conv3x3 → AdaGN(temb) → SiLU → conv3x3 (zero-init); (skip + h) / sqrt(2)."""

    features: int
    cfg: ModelConfig

    @nn.compact
    def __call__(self, x, temb):
        cfg, dt = self.cfg, _dtype(self.cfg)
        h = GroupNorm(cfg.num_groups, cfg.gn_eps, dtype=jnp.float32, name="norm1")(x)
        h = nn.silu(h.astype(dt))
        conv = functools.partial(Conv, circular=cfg.circular_padding, dtype=dt, kernels=cfg.conv_kernels)
        h, b1 = conv(self.features, 3, name="conv1")(h, defer_bias=True)
        mod = Dense(2 * self.features, dtype=jnp.float32, name="adagn")(nn.silu(temb))
        scale, shift = mod[:, None, None, : self.features], mod[:, None, None, self.features :]
        # AdaGN of (conv1 + bias): statistics with the bias folded in analytically, one fused pass
        mean, rstd = group_norm_stats(h, cfg.num_groups, cfg.gn_eps, bias=b1)
        gain = rstd * (1.0 + scale)
        h = h.astype(jnp.float32) * gain + ((b1 - mean) * gain + shift)
        h = nn.silu(h.astype(dt))
        h = conv(self.features, 3, zero_init=True, name="conv2")(h)
        if x.shape[-1] != self.features:
            x = conv(self.features, 1, name="skip")(x)
        out = (x.astype(dt) + h) * RESIDUAL_SCALE
        return cotangent_materialized(out) if cfg.conv_kernels == "auto" else out


class SelfAttention(nn.Module):
    """GN → multi-head self-attention over all H*W positions → (x + attn) / sqrt(2)."""

    cfg: ModelConfig

    @nn.compact
    def __call__(self, x):
        cfg, dt = self.cfg, _dtype(self.cfg)
        b, hh, ww, c = x.shape
        heads = cfg.num_heads
        d = c // heads
        h = GroupNorm(cfg.num_groups, cfg.gn_eps, dtype=dt, name="norm")(x)
        qkv = Dense(3 * c, dtype=dt, xavier=True, name="qkv")(h.reshape(b, hh * ww, c))
        n = hh * ww
        # one transpose to (3, B, heads, N, d): both attention matmuls then contract minor dims
        q, k, v = qkv.reshape(b, n, 3, heads, d).transpose(2, 0, 3, 1, 4)
        logits = jnp.einsum("bhqd,bhkd->bhqk", q * (1.0 / math.sqrt(d)), k, preferred_element_type=jnp.float32)
        w = jax.nn.softmax(logits, axis=-1).astype(dt)
        a = jnp.einsum("bhqk,bhkd->bhqd", w, v).transpose(0, 2, 1, 3).reshape(b, n, c)
        a = Dense(c, zero_init=True, dtype=dt, name="out_proj")(a)
        return (x.astype(dt) + a.reshape(b, hh, ww, c)) * RESIDUAL_SCALE


class InConv(nn.Module):
    """in_conv, split into a data part and a coordinate-feature part (it is linear).

    Params: kernel (3,3,D+F,C_0) with the D data channels first, bias (C_0,)."""

    features: int
    in_features: int
    data_channels: int
    circular: bool = True
    dtype: Any = jnp.float32
    kernels: str = "auto"

    def setup(self):
        fan_in = 9 * self.in_features
        shape = (3, 3, self.in_features, self.features)
        self.kernel = self.param("kernel", torch_uniform_init(fan_in), shape)
        self.bias = self.param("bias", torch_uniform_init(fan_in), (self.features,))

    def data_part(self, x):
        k = self.kernel[:, :, : self.data_channels, :]
        return conv2d(x.astype(self.dtype), k.astype(self.dtype), None, self.circular, kernels=self.kernels)

    def coord_part(self, feats):
        """feats (1,H,W,F) or None -> conv(feats) + bias, float32."""
        bias = self.bias.astype(jnp.float32)
        if feats is None:
            return bias[None, None, None, :]
        return conv2d(feats, self.kernel[:, :, self.data_channels :, :], bias, self.circular, kernels=self.kernels)


class Block(nn.Module):
    """One U-Net level: [conv3x3 + FIR down] → ``num_blocks`` res blocks → [attention] → [FIR up + conv3x3]."""

    features: int
    cfg: ModelConfig
    num_blocks: int = 1
    down: bool = False
    up: bool = False
    attention: bool = False

    @nn.compact
    def __call__(self, h, temb):
        cfg, dt = self.cfg, _dtype(self.cfg)
        circ = cfg.circular_padding
        if self.down:
            h = Conv(self.features, 3, circular=circ, dtype=dt, kernels=cfg.conv_kernels, name="down_conv")(h)
            h = fir_downsample(h, circ)
        for i in range(self.num_blocks):
            h = ResBlock(self.features, cfg, name=f"res_{i}")(h, temb)
        if self.attention:
            h = SelfAttention(cfg, name="attn")(h)
        if self.up:
            h = fir_upsample(h, circ)
            h = Conv(self.features, 3, circular=circ, dtype=dt, kernels=cfg.conv_kernels, name="up_conv")(h)
        return h


def _dtype(cfg: ModelConfig):
    return jnp.bfloat16 if cfg.compute_dtype == "bfloat16" else jnp.float32


def level_channels(cfg: ModelConfig) -> list[int]:
    """[C_0, C_1, ..., C_L]: in_conv width, then each level's width."""
    return [cfg.base_channels] + [cfg.base_channels * m for m in cfg.channel_multipliers]


class EfficientUNet(nn.Module):
    """R2DM Efficient U-Net.

    Attributes:
      config: the `ModelConfig` (size, depth, attention levels, dtype, padding).
      height, width: the full image size; they fix the Fourier feature counts
        L_h = ceil(log2 height), L_w = ceil(log2 width) (inputs may be crops of that image).

    Call: ``(x (B,H,W,D) float32, log_snr (B,), coords (H,W,2) radians) -> eps (B,H,W,D) float32``,
    H and W divisible by 2^(L-1).
    """

    config: ModelConfig
    height: int
    width: int

    @property
    def num_coord_channels(self) -> int:
        if self.config.coord_encoding == "none":
            return 0
        return 2 * sum(num_fourier_features(self.height, self.width))

    def setup(self):
        cfg = self.config
        dt = _dtype(cfg)
        ch = level_channels(cfg)
        levels = cfg.num_levels
        temb_ch = cfg.time_embedding_channels
        blocks = cfg.blocks_per_level
        self.time_mlp_in = Dense(temb_ch)
        self.time_mlp_out = Dense(temb_ch)
        cin = cfg.input_channels + self.num_coord_channels
        self.in_conv = InConv(ch[0], cin, cfg.input_channels, cfg.circular_padding, dt, kernels=cfg.conv_kernels)
        self.down = [
            Block(ch[k + 1], cfg, blocks[k], down=k > 0, attention=cfg.attention_levels[k])
            for k in range(levels)
        ]
        self.up = [
            Block(ch[k], cfg, blocks[k], up=k > 0, attention=cfg.attention_levels[k]) for k in range(levels)
        ]
        self.out_conv = Conv(cfg.data_channels, 3, zero_init=True, circular=cfg.circular_padding, dtype=dt,
                             kernels=cfg.conv_kernels)

    def coord_term(self, coords: jax.Array) -> jax.Array:
        """in_conv's contribution of the coordinate features plus its bias.

        Args:
          coords: (H, W, 2) ray angles in radians.
        Returns:
          (1, H, W, C_0) float32 (``(1, 1, 1, C_0)``, the bias, when coord_encoding is "none").
        """
        if self.config.coord_encoding == "none":
            return self.in_conv.coord_part(None)
        lh, lw = num_fourier_features(self.height, self.width)
        return self.in_conv.coord_part(fourier_features(coords, lh, lw)[None])

    def forward_with_coord_term(self, x: jax.Array, log_snr: jax.Array, coord_term: jax.Array) -> jax.Array:
        """The network with in_conv's coordinate part given (see `coord_term`): -> eps (B,H,W,D) f32."""
        cfg = self.config
        dt = _dtype(cfg)
        temb = timestep_embedding(log_snr, cfg.base_channels)
        temb = self.time_mlp_out(nn.silu(self.time_mlp_in(temb)))
        h = self.in_conv.data_part(x) + coord_term.astype(dt)
        skips = []
        for k_ in range(cfg.num_levels):
            h = self.down[k_](h, temb)
            skips.append(h)
        for k_ in reversed(range(cfg.num_levels)):
            if k_ < cfg.num_levels - 1:
                h = jnp.concatenate([h, skips[k_]], axis=-1)
            h = self.up[k_](h, temb)
        return self.out_conv(h).astype(jnp.float32)

    def __call__(self, x: jax.Array, log_snr: jax.Array, coords: jax.Array) -> jax.Array:
        return self.forward_with_coord_term(x, log_snr, self.coord_term(coords))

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
* Convs are ``lax.conv_general_dilated`` NHWC/HWIO; zero padding along H is the conv's own
  padding, the circular columns along W are concatenated inside the (fused) normalise + SiLU
  pass that produces the conv input, so they cost no extra pass.
* On CPU a conv's kernel gradient is what `kernel_grad_method` picks by shape: Winograd
  F(4x4, 3x3) (`winograd_kernel_grad3x3`) for float32 3x3 convs with 32+ channels on 4,096+
  pixels, else one matmul per tap where `kernel_grad_by_taps_pays` says that beats XLA's own
  (a conv with dy as a B·H·W-sized kernel, 11-80 GFLOP/s on such layers), else XLA's. Taps
  took the config-c training step at batch 1 from 14.3-15.5 s to 7.9-8.1 s, Winograd then
  from 10.6-11.6 s to 8.2-8.9 s on a slower day (2-core AMD EPYC, the same loss). The input
  gradient is always XLA's; accelerators keep XLA's for both.
* On CPU, float32 3x3 convs with 128+ channels on 4,096+ pixels run as
  Winograd F(4x4, 3x3) (`winograd_tile`, `winograd_conv3x3`): 2.25 instead of 9 multiply-adds
  per output and channel pair, for ~1e-5 relative rounding; config c's forward at batch 1
  1.81-1.83 s -> 1.58-1.76 s. Training takes the same forward (config c's step ~8 % faster,
  compile 38 -> 51 s, once the kernel transform became one matmul, `winograd_kernel_planes`).
  The samplers transform those kernels into Winograd planes once per run, outside the scan
  (`winograd_planes_tree`; XLA does not hoist the transforms itself), and then also take
  Winograd on 1,024+ pixels (config c's 8x128 level at batch 1): 8-step sampling 11.2 -> 10.5 s.
* GroupNorm statistics come from per-channel sums of x and x^2 (no centred copy), combined per
  group with one-hot matmuls (see `group_norm_stats`); a conv's bias is folded into the
  AdaGN statistics instead of being added to the conv output in a separate pass.
* FIR resampling is strided slicing + multiply-adds (a fused elementwise pass), not a conv.
* Attention uses one (3, B, heads, N, d) transpose so both matmuls contract minor dims.
On a 2-core CPU the config-H forward spends ~85 % of its time in the 3x3 convs.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import linen as nn
from jax import lax

from lidarup_jax.model.config import ModelConfig

__all__ = [
    "EfficientUNet",
    "fourier_features",
    "num_fourier_features",
    "timestep_embedding",
    "fir_downsample",
    "fir_upsample",
    "conv2d",
    "group_norm",
    "group_norm_stats",
    "winograd_kernel_planes",
    "winograd_planes_tree",
    "WINOGRAD_COLLECTION",
]

RESIDUAL_SCALE = float(np.float32(1.0 / np.sqrt(2.0)))
_DN = ("NHWC", "HWIO", "NHWC")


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


def _pad_axis(x: jax.Array, axis: int, before: int, after: int, circular: bool) -> jax.Array:
    """Pad one axis: circular (wrap) or with zeros."""
    if before == 0 and after == 0:
        return x
    if circular:
        n = x.shape[axis]
        parts = []
        if before:
            parts.append(lax.slice_in_dim(x, n - before, n, axis=axis))
        parts.append(x)
        if after:
            parts.append(lax.slice_in_dim(x, 0, after, axis=axis))
        return jnp.concatenate(parts, axis=axis)
    pads = [(0, 0)] * x.ndim
    pads[axis] = (before, after)
    return jnp.pad(x, pads)


# Winograd F(m, 3) transforms (Lavin & Gray 2016): a 3-tap correlation y = A^T [(G g) * (B^T d)]
# over an (m + 2)-tap input tile d gives m outputs; applied along H and then W for 3x3 kernels.
# Integer B^T and A^T (points 0, +-1, +-2 for m = 4), so the input and output transforms are
# exact adds and small-integer multiplies; only G carries fractions.
_WINOGRAD = {
    2: (np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]], np.float64),
        np.array([[1, 0, 0], [1 / 2, 1 / 2, 1 / 2], [1 / 2, -1 / 2, 1 / 2], [0, 0, 1]], np.float64),
        np.array([[1, 1, 1, 0], [0, 1, -1, -1]], np.float64)),
    4: (np.array([[4, 0, -5, 0, 1, 0], [0, -4, -4, 1, 1, 0], [0, 4, -4, -1, 1, 0],
                  [0, -2, -1, 2, 1, 0], [0, 2, -1, -2, 1, 0], [0, 4, 0, -5, 0, 1]], np.float64),
        np.array([[1 / 4, 0, 0], [-1 / 6, -1 / 6, -1 / 6], [-1 / 6, 1 / 6, -1 / 6],
                  [1 / 24, 1 / 12, 1 / 6], [1 / 24, -1 / 12, 1 / 6], [0, 0, 1]], np.float64),
        np.array([[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0], [0, 1, -1, 8, -8, 1]], np.float64)),
}  # fmt: skip


def _weighted_sum(coefficients, terms):
    """sum_i c_i * t_i over the non-zero c_i (unit coefficients add or subtract)."""
    total = None
    for c, t in zip(coefficients, terms):
        if c == 0:
            continue
        term = t if c == 1 else (-t if c == -1 else t * float(c))
        total = term if total is None else total + term
    return total


def _winograd_input_planes(xp: jax.Array, m: int) -> jax.Array:
    """The transformed input tiles V = B^T d B of F(m x m, 3 x 3): (B, H + 2, W + 2, C) padded
    image -> ((m + 2)^2, B * H/m * W/m, C), planes in row-major (r, q) order, tiles in (B, H/m,
    W/m) order.

    Rows first: each band of m output rows reads the m + 2 image rows from m * t on (its own m
    rows and the next band's first two, two non-overlapping views of the image padded to
    (H/m + 1) * m rows), and B^T contracts them as one batched matmul over the B * H/m bands.
    The matmul materialises the row transform; the columns are then weighted sums of its
    strided views. Written as (m + 2)^2 sums over 6 x 6 strided views of the image instead, XLA
    CPU fuses each plane's sum separately and re-reads the image about 16 times (per layer,
    2-core AMD EPYC, the whole Winograd conv, ms: 1x16x256 512->256 35.2 -> 25.9; 256->256
    14.4 -> 13.2; 1x32x512 128->128 25.1 -> 23.9).
    """
    n = m + 2
    b, hp, wp, c = xp.shape
    h, w = hp - 2, wp - 2
    if h % m or w % m:
        raise ValueError(f"Winograd F({m}, 3): needs H and W divisible by {m}; got the padded input {xp.shape}")
    th, tw = h // m, w // m
    bt = _WINOGRAD[m][0]
    bands = jnp.pad(xp, ((0, 0), (0, m - 2), (0, 0), (0, 0))).reshape(b, th + 1, m, wp, c)
    windows = jnp.concatenate([bands[:, :th], bands[:, 1:, :2]], axis=2).reshape(b * th, n, wp * c)  # rows m*t .. m*t + m + 1
    rows = lax.dot_general(jnp.broadcast_to(jnp.asarray(bt, xp.dtype), (b * th, n, n)), windows, (((2,), (1,)), ((0,), (0,))),
                           preferred_element_type=jnp.float32).astype(xp.dtype).reshape(b * th, n, wp, c)  # (bands, r, W + 2, C)
    cols = [lax.slice(rows, (0, 0, j, 0), (b * th, n, j + m * (tw - 1) + 1, c), (1, 1, m, 1)) for j in range(n)]
    planes = jnp.stack([_weighted_sum(bt[q], cols) for q in range(n)], axis=2)  # (bands, r, q, tw, C)
    return planes.reshape(b, th, n * n, tw, c).transpose(2, 0, 1, 3, 4).reshape(n * n, b * th * tw, c)


def _kernel_transform(m: int) -> np.ndarray:
    """kron(G, G), ((m + 2)^2, 9): G k G^T of every (C, O) pair as one matmul on the kernel viewed
    as (9, C * O), and its transpose G^T dU G back. No transposes of the (large) kernel, which an
    einsum over both kernel axes costs (2-core AMD EPYC: planes of 512 x 512 channels 70.7 ms
    against 11.2; the kernel gradient's G^T dU G 23.5 ms against 2.5)."""
    g = _WINOGRAD[m][1]
    return np.kron(g, g)


def winograd_kernel_planes(kernel: jax.Array, m: int) -> jax.Array:
    """The Winograd-domain kernel G k G^T of F(m x m, 3 x 3): (3, 3, C, O) HWIO -> ((m + 2)^2, C, O),
    planes in row-major (r, q) order; what `winograd_conv3x3` multiplies the input tiles by."""
    if kernel.shape[:2] != (3, 3):
        raise ValueError(f"winograd_kernel_planes: needs a 3x3 kernel; got {kernel.shape}")
    n = m + 2
    planes = jnp.matmul(jnp.asarray(_kernel_transform(m), kernel.dtype), kernel.reshape(9, -1), precision=lax.Precision.HIGHEST)
    return planes.reshape(n * n, kernel.shape[2], kernel.shape[3])


def winograd_conv3x3(xp: jax.Array, kernel: jax.Array | None, m: int, planes: jax.Array | None = None) -> jax.Array:
    """'Valid' 3x3 correlation of an already padded image by Winograd F(m x m, 3 x 3).

    Args:
      xp: (B, H + 2, W + 2, C) padded input; H and W divisible by m.
      kernel: (3, 3, C, O) HWIO, or None when ``planes`` is given.
      m: output tile size, 2 or 4.
      planes: optional ``winograd_kernel_planes(kernel, m)``, ((m + 2)^2, C, O): transformed once
        outside a sampling loop instead of on every call.
    Returns:
      (B, H, W, O), ``lax.conv_general_dilated(xp, kernel, (1, 1), 'VALID')`` up to rounding
      (float32: ~1e-6 (m = 2) / ~1e-5 (m = 4) of the output's largest magnitude).

    The (m + 2)^2 transformed input planes, (n^2, B * H/m * W/m, C) with n = m + 2, are
    `_winograd_input_planes`; the products are n^2 batched matmuls against the
    transformed kernel (n^2, C, O); the output transform is a second fused pass. Per output
    pixel that is (n/m)^2 = 4 (m = 2) or 2.25 (m = 4) multiply-adds per (C, O) pair instead of 9.
    """
    at = _WINOGRAD[m][2]
    n = m + 2
    b, hp, wp, c = xp.shape
    if planes is None:
        planes = winograd_kernel_planes(kernel, m)
    if planes.shape[:2] != (n * n, c):
        raise ValueError(f"winograd_conv3x3: F({m}, 3) kernel planes must be ({n * n}, {c}, O); got {planes.shape}")
    h, w, o = hp - 2, wp - 2, planes.shape[-1]
    tile_planes = _winograd_input_planes(xp, m)
    th, tw = h // m, w // m
    prod = lax.dot_general(tile_planes, planes, (((2,), (1,)), ((0,), (0,)))).reshape(n, n, b, th, tw, o)
    along_h = [_weighted_sum(at[p], [prod[r] for r in range(n)]) for p in range(m)]  # along_h[p]: (n, B, th, tw, O)
    out = [jnp.stack([_weighted_sum(at[q], [along_h[p][r] for r in range(n)]) for q in range(m)], axis=3) for p in range(m)]
    return jnp.stack(out, axis=2).reshape(b, h, w, o)  # (B, th, m, tw, m, O) -> (B, H, W, O)


def winograd_kernel_grad3x3(xp: jax.Array, dy: jax.Array, m: int) -> jax.Array:
    """Kernel gradient of the 'valid' 3x3 correlation of a padded image, by Winograd F(m x m, 3 x 3).

    Args:
      xp: (B, H + 2, W + 2, C) padded input; H and W divisible by m.
      dy: (B, H, W, O) cotangent of the output.
      m: output tile size, 2 or 4.
    Returns:
      (3, 3, C, O) float32: sum over pixels p of xp[p + (i, j)]^T dy[p], up to rounding
      (float32, against a float64 sum: ~1e-6 (m = 2) / ~1e-5 (m = 4) of its largest magnitude).

    The transpose of `winograd_conv3x3`'s products, written out instead of left to autodiff:
    with V = B^T d B the transformed input tiles and dM = A dY A^T the transformed output
    cotangent tiles, the transformed kernel's gradient is dU = sum over tiles of V dM (per (C, O)
    pair, elementwise over the (m + 2)^2 planes), one batched matmul contracting the tiles, and
    the kernel's is G^T dU G. The input tiles are `_winograd_input_planes`, as in the forward.
    dy's transform never transposes dy: A^T contracts the rows of each band of m image rows as
    a batched matmul over the B * H/m bands, on dy's own layout, and the columns are weighted
    sums of strided views of that product. (A transposed view of dy, as this had before, let
    XLA CPU fuse dy's whole producer chain, GroupNorm and SiLU backward and the residual sums,
    into a scalar transposing copy: 38-100 ms per config c level-1 layer, against 3-6 ms for
    the transposed product now.) Per pixel that is
    (m + 2)^2 / m^2 = 2.25 (m = 4) multiply-adds per (C, O) pair instead of the 9 of one matmul
    per tap, on 2.25x copies of x and dy instead of 9 shifted copies of x.
    """
    at = _WINOGRAD[m][2]
    n = m + 2
    b, h, w, o = dy.shape
    c = xp.shape[-1]
    if xp.shape[:3] != (b, h + 2, w + 2):
        raise ValueError(f"winograd_kernel_grad3x3: the padded input {xp.shape} does not match dy {dy.shape}")
    planes = _winograd_input_planes(xp, m)
    num_tiles = b * (h // m) * (w // m)
    f32 = jnp.float32
    th, tw = h // m, w // m
    row_transform = jnp.broadcast_to(jnp.asarray(at.T, dy.dtype), (b * th, n, m))  # (bands, r, p)
    dy_rows = lax.dot_general(row_transform, dy.reshape(b * th, m, w * o), (((2,), (1,)), ((0,), (0,))),
                              preferred_element_type=f32).reshape(b * th, n, tw, m, o)  # (bands, r, tw, q, O)
    cols = [dy_rows[:, :, :, q, :] for q in range(m)]
    dm = jnp.stack([_weighted_sum(at[:, s], cols) for s in range(n)])  # (s, bands, r, tw, O)
    dm = dm.transpose(2, 0, 1, 3, 4).reshape(n * n, num_tiles, o)  # planes (r, s) row-major, as V's
    du = lax.dot_general(planes, dm, (((1,), (1,)), ((0,), (0,))), preferred_element_type=f32)  # (n^2, C, O)
    dk = jnp.matmul(jnp.asarray(_kernel_transform(m).T, f32), du.reshape(n * n, c * o), precision=lax.Precision.HIGHEST)
    return dk.reshape(3, 3, c, o)


def winograd_tile(batch: int, height: int, width: int, cin: int, cout: int, planes_ready: bool = False) -> int:
    """The Winograd output tile (4) for a float32 3x3 'same' conv of a (batch, height, width,
    cin) image to cout channels on CPU, or 0 for XLA's direct conv (static shapes, so a pure
    rule, like `kernel_grad_method`). ``planes_ready``: the kernel's Winograd planes were
    transformed beforehand (`winograd_kernel_planes`, once per sampling run, see
    `winograd_planes_tree`), so a call pays only the tile transforms and the products.

    F(4x4, 3x3) where both channel counts are 128+ and the image has 4,096+ pixels per batch,
    or 1,024+ pixels with the planes ready. Measured on a 2-core AMD EPYC (float32, jax 0.10.2):
    * the whole forward, kernels transformed per call (medians of 5): config c's levels 2 and 3
      at batch 1, 1.81 -> 1.58 s and 1.83 -> 1.76 s in two runs; batch 4 (level 4 qualifies
      too): 7.57 -> 6.77 s. F(4, 3) on the 64-channel level 1 made it slower (1.86 s); F(2, 3)
      on levels 2-4 gained less (1.74 s).
    * per layer, ms XLA / Winograd transforming the kernel per call / Winograd with the planes
      ready (medians of 9), with the kernel transform as an einsum: 1x8x128 512->512: 29.5 /
      94.5 / 17.3; 1x8x128 256->512: 14.1 / 41.3 / 9.0; 1x16x256 256->256: 27.4 / 25.7 / 14.3;
      1x16x256 512->256: 58.5 / 60.2 / 27.3; 1x32x512 128->128: 29.1 / 33.0 / 27.9; 1x64x1024
      64->64: 33.3 / 53.3 / 51.2 (64 channels stay direct). With the transform as one matmul
      (`winograd_kernel_planes`), in a later run: 1x8x128 512->512 31.2 / 28.9 / 16.3 (the
      per-call rule still leaves 1,024 pixels to XLA); 1x16x256 256->256 29.6 / 15.3 / 14.2.
    """
    pixels = 1024 if planes_ready else 4096
    if min(cin, cout) >= 128 and batch * height * width >= pixels and height % 4 == 0 and width % 4 == 0:
        return 4
    return 0


def kernel_grad_method(batch: int, height: int, width: int, cin: int, cout: int, winograd: bool = True) -> str:
    """How `conv2d` computes, on CPU, the kernel gradient of a 'same' conv of a (batch, height,
    width, cin) image to cout channels: "winograd" (`winograd_kernel_grad3x3`, F(4x4, 3x3)),
    "taps" (`_kernel_grad_by_taps`) or "xla" (XLA's own). ``winograd``: whether the layer may
    take it at all (a float32 3x3 conv). Static shapes, so a pure rule: the same network always
    gets the same gradient code, and a resumed run stays bit-identical.

    Winograd where both channel counts are 32+ on 4,096+ pixels per batch (and H, W divisible by
    4); measured per layer on a 2-core AMD EPYC (float32, jax 0.10.2, medians of 7; ms taps /
    Winograd): 1x64x1024 64->64: 153 / 72; 1x64x1024 128->64: 221 / 142; 1x32x512 128->128:
    80 / 45; 1x16x256 256->256: 55 / 25; 8x32x512 32->32: 94 / 73; 8x64x128 32->32: 66 / 35
    (XLA 62); 1x32x512 64->64: 33 / 15. Not on config c's 1x8x128 512->512 (1,024 pixels):
    53 / 59. With 16 channels XLA's stays faster (8x64x128 16->16: XLA 6.6, Winograd 12.8).
    Elsewhere, the tap matmuls where `kernel_grad_by_taps_pays`, else XLA's.
    """
    if winograd and min(cin, cout) >= 32 and batch * height * width >= 4096 and height % 4 == 0 and width % 4 == 0:
        return "winograd"
    return "taps" if kernel_grad_by_taps_pays(batch, height, width, cin, cout) else "xla"


def kernel_grad_by_taps_pays(batch: int, height: int, width: int, cin: int, cout: int) -> bool:
    """Whether, on CPU, `_kernel_grad_by_taps` beats XLA's own kernel gradient for a 3x3 conv of
    a (batch, height, width, cin) image to cout channels (static shapes, so a pure rule: the
    same network always gets the same gradient code, and a resumed run stays bit-identical).

    Measured per layer on a 2-core AMD EPYC (float32, jax 0.10.2, medians of 5; ms XLA / taps):
    XLA's is slow for wide images with 32+ channels (1x64x1024 64->64: 433 / 110; 8x32x512
    32->32: 226 / 80; 1x32x512 64->64: 32 / 26) and behind at 128+ channels (1x16x256 256->256:
    59 / 40; 1x8x128 512->512: 69 / 38); it wins with 16 channels (8x64x128 16->16: 7.4 / 11;
    8x64x1024 16->16: 75 / 120) and on narrow crops (8x64x128 32->32: 34 / 41; 8x16x32
    128->32: 7.0 / 8.3). ``batch`` and ``height`` did not move the choice.
    """
    narrow = min(cin, cout)
    return narrow >= 32 and (width >= 256 or narrow >= 128)


def _plain_conv(x, kernel, padding):
    return lax.conv_general_dilated(x, kernel, (1, 1), padding, dimension_numbers=_DN)


def _pad_hw(x, padding):
    """Zero-pad (B, H, W, C) by the conv's ((top, bottom), (left, right))."""
    return jnp.pad(x, ((0, 0), tuple(padding[0]), tuple(padding[1]), (0, 0)))


def _winograd_on_cpu(x: jax.Array, kernel: jax.Array, padding: tuple, tile: int, planes: jax.Array | None = None) -> jax.Array:
    """Winograd F(tile, 3) on CPU (from ``planes`` when given), XLA's conv on other backends
    (`lax.platform_dependent` picks at lowering)."""
    return lax.platform_dependent(
        x, kernel, planes, cpu=lambda x, k, p: winograd_conv3x3(_pad_hw(x, padding), k, tile, planes=p),
        default=lambda x, k, p: _plain_conv(x, k, padding))


def _conv_cpu_primal(x: jax.Array, kernel: jax.Array, padding: tuple, tile: int, kernel_grad: str) -> jax.Array:
    """Stride-1 conv (NHWC x HWIO, explicit ``padding``) with the CPU choices of `conv2d`: by
    Winograd F(tile, 3) where ``tile`` > 0 (on CPU only; `lax.platform_dependent` picks at
    lowering, other backends keep XLA's conv), differentiated or not; under differentiation,
    the input gradient by Winograd too where ``tile`` > 0 (else XLA's) and the kernel gradient
    by ``kernel_grad`` (`kernel_grad_method`)."""
    if not tile:
        return _plain_conv(x, kernel, padding)
    return _winograd_on_cpu(x, kernel, padding, tile)


_conv_cpu = jax.custom_vjp(_conv_cpu_primal, nondiff_argnums=(2, 3, 4))


def _conv_cpu_fwd(x, kernel, padding, tile, kernel_grad):
    """The forward under differentiation: the same conv as undifferentiated, so Winograd where
    ``tile`` > 0. Config c's training step at batch 1 (2-core AMD EPYC, one process, alternated,
    medians of 5): 7.07 s with XLA's conv here, 6.42 s with Winograd here and for the input
    gradient; in a second pair, 5.87 s with Winograd here only and 5.82 s with both (1 % for
    another 19 s of compile, so the input gradient stayed XLA's then). Compile 38 -> 51 s; the
    same losses to 5 digits. (With the kernel planes still transformed by an einsum, Winograd
    here gained nothing: 9.93 / 9.72 s against 10.04 s.) With `_winograd_input_planes` the input
    gradient pays as well, see `_input_grad_by_winograd`."""
    return _conv_cpu_primal(x, kernel, padding, tile, kernel_grad), (x, kernel)


def _kernel_grad_by_taps(x, dy, kernel, padding):
    """(kh, kw, C, O) kernel gradient: for each tap (i, j), the input window shifted by (i, j) as
    an (N, C) matrix, transposed, times dy as (N, O), N = B·H·W (float32 accumulation)."""
    kh, kw, cin, cout = kernel.shape
    b, h, w, _ = dy.shape
    xp = _pad_hw(x, padding)
    dy_rows = dy.reshape(b * h * w, cout)
    taps = [jnp.matmul(xp[:, i:i + h, j:j + w, :].reshape(b * h * w, cin).T, dy_rows, preferred_element_type=jnp.float32)
            for i in range(kh) for j in range(kw)]  # fmt: skip
    return jnp.stack(taps).reshape(kh, kw, cin, cout).astype(kernel.dtype)


def _input_grad_by_xla(x, dy, kernel, padding):
    """The input gradient XLA derives from the conv (its own transposed conv)."""
    _, x_vjp = jax.vjp(lambda x_: _plain_conv(x_, kernel, padding), x)
    return x_vjp(dy)[0]


def _kernel_grad_by_xla(x, dy, kernel, padding):
    """The kernel gradient XLA derives from the conv (cuDNN's / the TPU's on accelerators)."""
    _, k_vjp = jax.vjp(lambda k: _plain_conv(x, k, padding), kernel)
    return k_vjp(dy)[0]


def _kernel_grad_by_winograd(x, dy, kernel, padding):
    """(3, 3, C, O) kernel gradient by `winograd_kernel_grad3x3`, F(4x4, 3x3)."""
    return winograd_kernel_grad3x3(_pad_hw(x, padding), dy, 4).astype(kernel.dtype)


def _input_grad_by_winograd(dy, kernel, padding, x_shape, tile):
    """The input gradient, of shape ``x_shape`` (B, H, W, C), of a stride-1 3x3 conv with
    explicit ``padding``, from dy (B, H', W', O): the 'valid' correlation of dy, padded by
    2 - padding on each side, with the kernel flipped in space and its channels swapped, by
    Winograd F(tile, 3). The width is padded up to a multiple of ``tile`` and cut back
    (circular layers differentiate an input already 2 columns wider than dy). The flipped
    kernel's planes are one small matmul per call. Config c's training step at batch 1 (2-core
    AMD EPYC, one process, alternated, medians of 5): 4.92 s with XLA's input gradient, 4.72 s
    with this where the forward takes Winograd; compile 36 -> 42 s; the same losses to 5
    digits."""
    (pt, pb), (pl, pr) = padding
    h, w = x_shape[1], x_shape[2]
    extra = -w % tile
    dyp = jnp.pad(dy, ((0, 0), (2 - pt, 2 - pb), (2 - pl, 2 - pr + extra), (0, 0)))
    flipped = kernel[::-1, ::-1].transpose(0, 1, 3, 2)
    return winograd_conv3x3(dyp, flipped, tile)[:, :h, :w, :]


def materialized_on_cpu(x: jax.Array) -> jax.Array:
    """``x``, computed once into a buffer of its own before its consumers read it, on CPU; the
    identity on other backends (`lax.platform_dependent`) and for empty arrays.

    XLA CPU fuses cheap elementwise producers into every consumer that can take them, so a
    value read by several fusions is recomputed in each from everything it is summed from.
    Training's cotangents are such values: a conv's dy feeds its input gradient, its kernel
    gradient and its bias gradient, and the gradient of a ResBlock's output flows on through
    the skip path into the next block's. Left to XLA, one config c level-1 kernel gradient's dy
    operand recomputed the residual gradient chain of its whole level from 31 arrays (47 ms,
    against about 3 ms to read one). A conditional is a fusion boundary: this is a `lax.cond`
    on a runtime predicate (x's first element equals itself; false only for NaN) whose two
    branches both return ``x`` (one as ``x * 1.0``), so the value is the same either way. `lax.optimization_barrier`
    does not do this: XLA CPU drops it before fusion."""
    if x.size == 0:
        return x

    def on_cpu(a):
        first = a[(0,) * a.ndim]
        # both branches return a; JAX prunes a cond whose branches all forward their operand, hence * 1.0
        return lax.cond(first == first, lambda v: v, lambda v: v * 1.0, a)

    return lax.platform_dependent(x, cpu=on_cpu, default=lambda a: a)


_KERNEL_GRADS = {"taps": _kernel_grad_by_taps, "winograd": _kernel_grad_by_winograd}


def _conv_cpu_bwd(padding, tile, kernel_grad, residuals, dy):
    """Input gradient: by Winograd (`_input_grad_by_winograd`) on CPU where the forward takes it
    (``tile`` > 0), else XLA's own transpose of the conv (as fast as XLA's forward conv on CPU).
    Kernel gradient: ``kernel_grad`` ("taps", "winograd") on CPU and XLA's elsewhere
    (`lax.platform_dependent` picks at lowering); "xla", XLA's everywhere. dy is
    `materialized_on_cpu` first, so the three gradients read it rather than each recomputing it."""
    x, kernel = residuals
    dy = materialized_on_cpu(dy)
    if tile:
        dx = lax.platform_dependent(x, dy, kernel, cpu=lambda x_, d, k: _input_grad_by_winograd(d, k, padding, x_.shape, tile),
                                    default=lambda *a: _input_grad_by_xla(*a, padding))
    else:
        dx = _input_grad_by_xla(x, dy, kernel, padding)
    if kernel_grad == "xla":
        dkernel = _kernel_grad_by_xla(x, dy, kernel, padding)
    else:
        on_cpu = _KERNEL_GRADS[kernel_grad]
        dkernel = lax.platform_dependent(x, dy, kernel, cpu=lambda *a: on_cpu(*a, padding),
                                         default=lambda *a: _kernel_grad_by_xla(*a, padding))
    return dx, dkernel


_conv_cpu.defvjp(_conv_cpu_fwd, _conv_cpu_bwd)


def conv2d(x: jax.Array, kernel: jax.Array, bias: jax.Array | None, circular: bool,
           planes: jax.Array | None = None) -> jax.Array:
    """Stride-1 'same' conv, NHWC x HWIO (odd kernel sizes).

    Zeros along the height; circular (``circular=True``) or zeros along the width. A 1x1
    kernel is a plain matmul. On CPU, layers get the kernel gradient `kernel_grad_method` picks
    and, where `winograd_tile` says so, the Winograd forward and input gradient (`_conv_cpu`);
    the result is the same conv up to float32 rounding. ``planes``: optional
    ``winograd_kernel_planes(kernel, 4)`` computed beforehand (sampling loops,
    `winograd_planes_tree`); used where `winograd_tile` with ``planes_ready`` picks Winograd on
    CPU, ignored elsewhere (and on other backends).
    """
    kh, kw = kernel.shape[:2]
    if kh == 1 and kw == 1:
        # one (B*H*W, C) matmul: its kernel gradient contracts x and dy on their own layouts.
        # (An einsum over (B, H, W, C) transposed dy there, and XLA CPU fused dy's producers into
        # that transposing copy: 256 ms of config c's training step on the four up-level skips.)
        b, h, w, c = x.shape
        y = jnp.matmul(x.reshape(b * h * w, c), kernel[0, 0]).reshape(b, h, w, kernel.shape[3])
    else:
        ph, pw = kh // 2, kw // 2
        if circular:
            x = _pad_axis(x, 2, pw, pw, True)
            padding = ((ph, ph), (0, 0))
        else:
            padding = ((ph, ph), (pw, pw))
        out_h = x.shape[1] + sum(padding[0]) - kh + 1
        out_w = x.shape[2] + sum(padding[1]) - kw + 1
        shape = (x.shape[0], out_h, out_w, kernel.shape[2], kernel.shape[3])
        float32_3x3 = (kh, kw) == (3, 3) and x.dtype == jnp.float32
        kernel_grad = kernel_grad_method(*shape, winograd=float32_3x3)
        ready = planes is not None and float32_3x3
        if ready and planes.shape != (36,) + kernel.shape[2:]:
            raise ValueError(f"conv2d: Winograd planes {planes.shape} do not belong to the kernel {kernel.shape} "
                             "(expected winograd_kernel_planes(kernel, 4))")
        tile = winograd_tile(*shape, planes_ready=ready) if float32_3x3 else 0
        if ready and tile:  # plain autodiff: the planes are a function of the kernel computed outside
            y = _winograd_on_cpu(x, kernel, padding, tile, planes)
        elif kernel_grad != "xla" or tile:
            y = _conv_cpu(x, kernel, padding, tile, kernel_grad)
        else:  # XLA's conv, and plain autodiff
            y = _plain_conv(x, kernel, padding)
    if bias is not None:
        y = y + bias
    return y


def _fir_down_axis(x: jax.Array, axis: int, circular: bool) -> jax.Array:
    # pad 1 both sides, [1,3,3,1]/8 at stride 2: out[i] = (p[2i] + 3 p[2i+1] + 3 p[2i+2] + p[2i+3]) / 8
    n = x.shape[axis]
    if n % 2:
        raise ValueError(f"fir_downsample: axis {axis} has odd size {n}")
    p = _pad_axis(x, axis, 1, 1, circular)
    taps = [lax.slice_in_dim(p, s, s + n - 1, stride=2, axis=axis) for s in range(4)]
    return (taps[0] + taps[3]) * 0.125 + (taps[1] + taps[2]) * 0.375


def _fir_up_axis(x: jax.Array, axis: int, circular: bool) -> jax.Array:
    # zero-insertion, pad (2, 1), 2*[1,3,3,1]/8: out[2i] = (x[i-1] + 3 x[i]) / 4, out[2i+1] = (3 x[i] + x[i+1]) / 4
    n = x.shape[axis]
    p = _pad_axis(x, axis, 1, 1, circular)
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
WINOGRAD_COLLECTION = "winograd"


def winograd_planes_tree(weights: dict, min_channels: int = 128) -> dict:
    """F(4x4, 3x3) kernel planes of every 3x3 conv kernel with min(C, O) >= ``min_channels``, as a
    Flax variable collection (`WINOGRAD_COLLECTION`) mirroring ``weights``:
    ``{..., "res_0": {"conv1": {"planes": (36, C, O)}}}``.

    Sampling applies the network to the same weights at every step; transforming the kernels
    once, outside the loop, lets layers take Winograd where per-call transforms cost more than
    they save (see `winograd_tile`). XLA does not hoist those transforms out of the scan by
    itself. Memory: 4x those kernels (config c: 26.2 M of its 31.1 M weights, 420 MB of
    planes). Layers the CPU rule does not pick, and every layer on other backends, leave their
    planes unused (removed by XLA).
    """
    out = {}
    for name, sub in weights.items():
        if not isinstance(sub, dict):
            continue
        kernel = sub.get("kernel")
        if name != "in_conv" and kernel is not None and kernel.ndim == 4 and kernel.shape[:2] == (3, 3) and (
            min(kernel.shape[2:]) >= min_channels
        ):
            out[name] = {"planes": winograd_kernel_planes(jnp.asarray(kernel, jnp.float32), 4)}
        else:
            nested = winograd_planes_tree(sub, min_channels)
            if nested:
                out[name] = nested
    return out


class Conv(nn.Module):
    """k x k conv with R2DM padding. Params: kernel (k,k,in,out), bias (out,); optionally the
    kernel's Winograd planes in the `WINOGRAD_COLLECTION` collection (`winograd_planes_tree`)."""

    features: int
    kernel_size: int = 3
    zero_init: bool = False
    circular: bool = True
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x, defer_bias: bool = False):
        """-> conv(x) + bias, or ``(conv(x), bias)`` with ``defer_bias`` (for the caller to fuse)."""
        cin = x.shape[-1]
        fan_in = cin * self.kernel_size**2
        init = nn.initializers.zeros if self.zero_init else torch_uniform_init(fan_in)
        kernel = self.param("kernel", init, (self.kernel_size, self.kernel_size, cin, self.features))
        bias = self.param("bias", init, (self.features,))
        planes = self.get_variable(WINOGRAD_COLLECTION, "planes") if self.has_variable(WINOGRAD_COLLECTION, "planes") else None
        y = conv2d(x.astype(self.dtype), kernel.astype(self.dtype), None, self.circular, planes=planes)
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
        h, b1 = Conv(self.features, 3, circular=cfg.circular_padding, dtype=dt, name="conv1")(h, defer_bias=True)
        mod = Dense(2 * self.features, dtype=jnp.float32, name="adagn")(nn.silu(temb))
        scale, shift = mod[:, None, None, : self.features], mod[:, None, None, self.features :]
        # AdaGN of (conv1 + bias): statistics with the bias folded in analytically, one fused pass
        mean, rstd = group_norm_stats(h, cfg.num_groups, cfg.gn_eps, bias=b1)
        gain = rstd * (1.0 + scale)
        h = h.astype(jnp.float32) * gain + ((b1 - mean) * gain + shift)
        h = nn.silu(h.astype(dt))
        h = Conv(self.features, 3, zero_init=True, circular=cfg.circular_padding, dtype=dt, name="conv2")(h)
        if x.shape[-1] != self.features:
            x = Conv(self.features, 1, circular=cfg.circular_padding, dtype=dt, name="skip")(x)
        return _cotangent_materialized((x.astype(dt) + h) * RESIDUAL_SCALE)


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

    def setup(self):
        fan_in = 9 * self.in_features
        shape = (3, 3, self.in_features, self.features)
        self.kernel = self.param("kernel", torch_uniform_init(fan_in), shape)
        self.bias = self.param("bias", torch_uniform_init(fan_in), (self.features,))

    def data_part(self, x):
        k = self.kernel[:, :, : self.data_channels, :]
        return conv2d(x.astype(self.dtype), k.astype(self.dtype), None, self.circular)

    def coord_part(self, feats):
        """feats (1,H,W,F) or None -> conv(feats) + bias, float32."""
        bias = self.bias.astype(jnp.float32)
        if feats is None:
            return bias[None, None, None, :]
        return conv2d(feats, self.kernel[:, :, self.data_channels :, :], bias, self.circular)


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
            h = Conv(self.features, 3, circular=circ, dtype=dt, name="down_conv")(h)
            h = fir_downsample(h, circ)
        for i in range(self.num_blocks):
            h = ResBlock(self.features, cfg, name=f"res_{i}")(h, temb)
        if self.attention:
            h = SelfAttention(cfg, name="attn")(h)
        if self.up:
            h = fir_upsample(h, circ)
            h = Conv(self.features, 3, circular=circ, dtype=dt, name="up_conv")(h)
        return h


@jax.custom_vjp
def _cotangent_materialized(x: jax.Array) -> jax.Array:
    """The identity, whose cotangent is `materialized_on_cpu`: on a ResBlock's output, the gradient
    flowing back into the block (and on through its skip path) is computed once, not once per
    consumer."""
    return x


_cotangent_materialized.defvjp(lambda x: (x, None), lambda _, g: (materialized_on_cpu(g),))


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
        self.in_conv = InConv(ch[0], cin, cfg.input_channels, cfg.circular_padding, dt)
        self.down = [
            Block(ch[k + 1], cfg, blocks[k], down=k > 0, attention=cfg.attention_levels[k])
            for k in range(levels)
        ]
        self.up = [
            Block(ch[k], cfg, blocks[k], up=k > 0, attention=cfg.attention_levels[k]) for k in range(levels)
        ]
        self.out_conv = Conv(cfg.data_channels, 3, zero_init=True, circular=cfg.circular_padding, dtype=dt)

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

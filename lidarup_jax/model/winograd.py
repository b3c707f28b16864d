"""Winograd F(m x m, 3 x 3) for 3x3 convolutions (Lavin & Gray 2016): the forward correlation,
its kernel gradient and the kernel transform, as pure ``jnp`` / ``lax`` functions.

Shape rules (every function here; float32 unless said):
  * images NHWC: ``xp`` (B, H + 2, W + 2, C) is an image *already padded* by one pixel on each
    side (the caller chooses zeros or circular columns); the output and its cotangent ``dy`` are
    (B, H, W, O), the 'valid' correlation's size. H and W must be divisible by the tile size m
    (2 or 4 output pixels per tile side); other sizes raise a ValueError.
  * kernels HWIO (3, 3, C, O); their Winograd planes ((m + 2)^2, C, O), one (C, O) matrix per
    point of the (m + 2) x (m + 2) transformed tile, in row-major (r, q) order.
  * tiles: B * H/m * W/m of them, in (B, H/m, W/m) order.
  * cost, in multiply-adds per output pixel and (C, O) pair: (m + 2)^2 / m^2 = 4 (m = 2) or
    2.25 (m = 4), against 9 for the direct conv; rounding relative to the output's largest
    magnitude: ~1e-6 (m = 2) / ~1e-5 (m = 4) in float32.
  * timings in the docstrings are milliseconds per layer on a 2-core AMD EPYC (float32,
    jax 0.10.2), written (B)x(H)x(W) C->O.

Which layers take these kernels, and their custom VJP, is `lidarup_jax.model.cpu_conv`.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

__all__ = ["winograd_kernel_planes", "winograd_conv3x3", "winograd_kernel_grad3x3"]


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
    """sum_i c_i * t_i over the non-zero c_i (unit coefficients add or subtract); ``terms`` are
    arrays of one shape, the result has that shape (None when every c_i is 0)."""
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

"""The U-Net's convolution, `conv2d`, and the CPU kernels it picks by layer shape.

`conv2d` is a stride-1 'same' conv with R2DM's padding (zeros along H, circular or zeros along
W). With ``kernels="auto"`` it takes, on CPU backends only (`lax.platform_dependent` picks at
lowering; accelerators keep XLA's conv and XLA's gradients), the kernels below; with
``kernels="xla"`` (``ModelConfig.conv_kernels``) it is XLA's plain ``lax.conv_general_dilated``
with plain autodiff everywhere. Both give the same conv up to float32 rounding.

Shape rules and units (every function here):
  * x (B, H, W, C) NHWC; kernel (kh, kw, C, O) HWIO, odd kh and kw; bias (O,); the output and
    its cotangent dy (B, H', W', O), with H' = H + top + bottom - kh + 1 (likewise W').
  * ``padding`` ((top, bottom), (left, right)), in pixels, is the zero padding the conv adds
    itself; `conv2d` concatenates circular columns first and then pads only along H.
  * Winograd planes ((m + 2)^2, C, O) = (36, C, O) for the F(4x4, 3x3) the network uses
    (`lidarup_jax.model.winograd`).
  * the rules (`winograd_tile`, `kernel_grad_method`, `kernel_grad_by_taps_pays`) take the static
    shape (batch, height, width, cin, cout) of a layer, height and width those of its output
    (= its input's for a 'same' conv), and count "pixels" per batch, B * H * W; being pure
    functions of those, the same network always gets the same code and a resumed run stays
    bit-identical.
  * timings are per layer in ms, or per forward / training step in s, on a 2-core AMD EPYC
    (float32, jax 0.10.2), layers written (B)x(H)x(W) C->O.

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
  gradient is Winograd where the forward is (`_input_grad_by_winograd`), else XLA's.
* On CPU, float32 3x3 convs with 128+ channels on 4,096+ pixels run as
  Winograd F(4x4, 3x3) (`winograd_tile`, `winograd_conv3x3`): 2.25 instead of 9 multiply-adds
  per output and channel pair, for ~1e-5 relative rounding; config c's forward at batch 1
  1.81-1.83 s -> 1.58-1.76 s. Training takes the same forward (config c's step ~8 % faster,
  compile 38 -> 51 s, once the kernel transform became one matmul, `winograd_kernel_planes`).
  The samplers transform those kernels into Winograd planes once per run, outside the scan
  (`winograd_planes_tree`; XLA does not hoist the transforms itself), and then also take
  Winograd on 1,024+ pixels (config c's 8x128 level at batch 1): 8-step sampling 11.2 -> 10.5 s.
* 1x1 convs are one (B·H·W, C) matmul, and every CPU gradient reads dy as it lies: a transposed
  dy lets XLA CPU fuse dy's whole producer chain into a slow transposing copy.
* Training's cotangents are computed once (`materialized_on_cpu`, `cotangent_materialized`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from lidarup_jax.checks import one_of
from lidarup_jax.model.winograd import winograd_conv3x3, winograd_kernel_grad3x3, winograd_kernel_planes

__all__ = [
    "conv2d",
    "CONV_KERNELS",
    "pad_axis",
    "winograd_tile",
    "kernel_grad_method",
    "kernel_grad_by_taps_pays",
    "materialized_on_cpu",
    "cotangent_materialized",
    "winograd_planes_tree",
    "WINOGRAD_COLLECTION",
]

_DN = ("NHWC", "HWIO", "NHWC")
CONV_KERNELS = ("auto", "xla")  # conv2d's ``kernels`` (ModelConfig.conv_kernels)


def pad_axis(x: jax.Array, axis: int, before: int, after: int, circular: bool) -> jax.Array:
    """Pad one axis of ``x`` by ``before`` / ``after`` elements: circular (wrap, taken from the
    other end) or with zeros; the other axes are unchanged."""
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
    """XLA's conv: x (B, H, W, C), kernel (kh, kw, C, O), explicit zero ``padding`` -> (B, H', W', O)."""
    return lax.conv_general_dilated(x, kernel, (1, 1), padding, dimension_numbers=_DN)


def _pad_hw(x, padding):
    """Zero-pad (B, H, W, C) by the conv's ((top, bottom), (left, right)) pixels:
    -> (B, H + top + bottom, W + left + right, C)."""
    return jnp.pad(x, ((0, 0), tuple(padding[0]), tuple(padding[1]), (0, 0)))


def _winograd_on_cpu(x: jax.Array, kernel: jax.Array, padding: tuple, tile: int, planes: jax.Array | None = None) -> jax.Array:
    """x (B, H, W, C) * kernel (3, 3, C, O) with explicit zero ``padding`` -> (B, H', W', O):
    Winograd F(tile, 3) on CPU (from ``planes`` ((tile + 2)^2, C, O) when given; H' and W'
    divisible by ``tile``), XLA's conv on other backends (`lax.platform_dependent` picks at
    lowering)."""
    return lax.platform_dependent(
        x, kernel, planes, cpu=lambda x, k, p: winograd_conv3x3(_pad_hw(x, padding), k, tile, planes=p),
        default=lambda x, k, p: _plain_conv(x, k, padding))


def _conv_cpu_primal(x: jax.Array, kernel: jax.Array, padding: tuple, tile: int, kernel_grad: str) -> jax.Array:
    """Stride-1 conv, x (B, H, W, C) * kernel (kh, kw, C, O) with explicit zero ``padding`` ->
    (B, H', W', O), with the CPU choices of `conv2d` (a `jax.custom_vjp`, `_conv_cpu`): by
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
    ``tile`` > 0; the residuals are (x, kernel), no copy of the output. Config c's training
    step at batch 1 (2-core AMD EPYC, one process, alternated, medians of 5): 7.07 s with XLA's
    conv here, 6.42 s with Winograd here and for the input gradient; in a second pair, 5.87 s
    with Winograd here only and 5.82 s with both (1 % for another 19 s of compile, so the input
    gradient stayed XLA's then). Compile 38 -> 51 s; the same losses to 5 digits. (With the
    kernel planes still transformed by an einsum, Winograd here gained nothing: 9.93 / 9.72 s
    against 10.04 s.) With `lidarup_jax.model.winograd`'s input-tile transform the input
    gradient pays as well, see `_input_grad_by_winograd`."""
    return _conv_cpu_primal(x, kernel, padding, tile, kernel_grad), (x, kernel)


def _kernel_grad_by_taps(x, dy, kernel, padding):
    """(kh, kw, C, O) kernel gradient of the conv of x (B, H, W, C) with explicit zero
    ``padding``, from dy (B, H', W', O): for each tap (i, j), the padded input window shifted by
    (i, j) as an (N, C) matrix, transposed, times dy as (N, O), N = B·H'·W' (float32
    accumulation, cast to the kernel's dtype)."""
    kh, kw, cin, cout = kernel.shape
    b, h, w, _ = dy.shape
    xp = _pad_hw(x, padding)
    dy_rows = dy.reshape(b * h * w, cout)
    taps = [jnp.matmul(xp[:, i:i + h, j:j + w, :].reshape(b * h * w, cin).T, dy_rows, preferred_element_type=jnp.float32)
            for i in range(kh) for j in range(kw)]  # fmt: skip
    return jnp.stack(taps).reshape(kh, kw, cin, cout).astype(kernel.dtype)


def _input_grad_by_xla(x, dy, kernel, padding):
    """(B, H, W, C), x's gradient from dy (B, H', W', O): the one XLA derives from the conv (its own
    transposed conv)."""
    _, x_vjp = jax.vjp(lambda x_: _plain_conv(x_, kernel, padding), x)
    return x_vjp(dy)[0]


def _kernel_grad_by_xla(x, dy, kernel, padding):
    """(kh, kw, C, O), the kernel's gradient from dy (B, H', W', O): the one XLA derives from the
    conv (cuDNN's / the TPU's on accelerators)."""
    _, k_vjp = jax.vjp(lambda k: _plain_conv(x, k, padding), kernel)
    return k_vjp(dy)[0]


def _kernel_grad_by_winograd(x, dy, kernel, padding):
    """(3, 3, C, O) kernel gradient of the conv of x (B, H, W, C) with explicit zero ``padding``,
    from dy (B, H', W', O), H' and W' divisible by 4: `winograd_kernel_grad3x3`, F(4x4, 3x3)."""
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


def _same_padding(x: jax.Array, kh: int, kw: int, circular: bool):
    """(x, padding) for a 'same' (kh, kw) conv of x (B, H, W, C): circular columns concatenated
    along W when ``circular`` (x becomes (B, H, W + kw - 1, C)), and the zero padding
    ((top, bottom), (left, right)) in pixels the conv then adds itself."""
    ph, pw = kh // 2, kw // 2
    if circular:
        return pad_axis(x, 2, pw, pw, True), ((ph, ph), (0, 0))
    return x, ((ph, ph), (pw, pw))


def _conv_by_rule(x: jax.Array, kernel: jax.Array, padding: tuple, planes: jax.Array | None) -> jax.Array:
    """`conv2d`'s "auto" kxk conv of x (B, H, W, C) with explicit zero ``padding`` -> (B, H', W', O):
    the kernel gradient `kernel_grad_method` picks and, where `winograd_tile` says so, the
    Winograd forward and input gradient (`_conv_cpu`); with ready ``planes`` (36, C, O), plain
    autodiff through `_winograd_on_cpu` (the planes are a function of the kernel computed
    outside); XLA's conv and plain autodiff where no rule applies."""
    kh, kw = kernel.shape[:2]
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
    if ready and tile:
        return _winograd_on_cpu(x, kernel, padding, tile, planes)
    if kernel_grad != "xla" or tile:
        return _conv_cpu(x, kernel, padding, tile, kernel_grad)
    return _plain_conv(x, kernel, padding)  # XLA's conv, and plain autodiff


def conv2d(x: jax.Array, kernel: jax.Array, bias: jax.Array | None, circular: bool,
           planes: jax.Array | None = None, kernels: str = "auto") -> jax.Array:
    """Stride-1 'same' conv, NHWC x HWIO (odd kernel sizes).

    Args:
      x: (B, H, W, C).
      kernel: (kh, kw, C, O) HWIO, kh and kw odd.
      bias: (O,) or None.
      circular: circular padding along the width (azimuth wraps around), else zeros; the
        height is always zero-padded.
      planes: optional ``winograd_kernel_planes(kernel, 4)``, (36, C, O), computed beforehand
        (sampling loops, `winograd_planes_tree`); used where `winograd_tile` with
        ``planes_ready`` picks Winograd on CPU, ignored elsewhere (on other backends, and with
        ``kernels="xla"``).
      kernels: "auto": on CPU, a 1x1 kernel is one (B·H·W, C) matmul and kxk layers get the
        kernel gradient `kernel_grad_method` picks and, where `winograd_tile` says so, the
        Winograd forward and input gradient (`_conv_cpu`); accelerators keep XLA's conv.
        "xla": XLA's ``lax.conv_general_dilated`` for every kernel size and plain autodiff, on
        every backend (``ModelConfig.conv_kernels``).
    Returns:
      (B, H, W, O), in the dtype of ``x`` and ``kernel``; the two choices of ``kernels`` give the
      same conv up to float32 rounding.
    """
    one_of(kernels, CONV_KERNELS, "kernels", where="conv2d")
    kh, kw = kernel.shape[:2]
    if kernels == "auto" and kh == 1 and kw == 1:
        # one (B*H*W, C) matmul: its kernel gradient contracts x and dy on their own layouts.
        # (An einsum over (B, H, W, C) transposed dy there, and XLA CPU fused dy's producers into
        # that transposing copy: 256 ms of config c's training step on the four up-level skips.)
        b, h, w, c = x.shape
        y = jnp.matmul(x.reshape(b * h * w, c), kernel[0, 0]).reshape(b, h, w, kernel.shape[3])
    else:
        x, padding = _same_padding(x, kh, kw, circular)
        y = _plain_conv(x, kernel, padding) if kernels == "xla" else _conv_by_rule(x, kernel, padding, planes)
    if bias is not None:
        y = y + bias
    return y


@jax.custom_vjp
def cotangent_materialized(x: jax.Array) -> jax.Array:
    """The identity (any shape), whose cotangent is `materialized_on_cpu`: on a ResBlock's output,
    the gradient flowing back into the block (and on through its skip path) is computed once, not
    once per consumer."""
    return x


cotangent_materialized.defvjp(lambda x: (x, None), lambda _, g: (materialized_on_cpu(g),))


# Flax variable collection of the precomputed kernel planes (`winograd_planes_tree`).
WINOGRAD_COLLECTION = "winograd"


def winograd_planes_tree(weights: dict, min_channels: int = 128) -> dict:
    """F(4x4, 3x3) kernel planes of every 3x3 conv kernel with min(C, O) >= ``min_channels``, as a
    Flax variable collection (`WINOGRAD_COLLECTION`) mirroring ``weights``:
    ``{..., "res_0": {"conv1": {"planes": (36, C, O)}}}``.

    Sampling applies the network to the same weights at every step; transforming the kernels
    once, outside the loop, lets layers take Winograd where per-call transforms cost more than
    they save (see `winograd_tile`). XLA does not hoist those transforms out of the scan by
    itself. Memory: 4x those kernels (config c: 26.2 M of its 31.1 M weights, 420 MB of
    planes). Layers the CPU rule does not pick, every layer on other backends and every layer of
    a ``conv_kernels="xla"`` network leave their planes unused (removed by XLA inside a jit).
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

"""The U-Net's building blocks against direct numpy transcriptions of SPEC.md."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax.model import unet
from lidarup_jax.model.config import Config, ImageSpec, ModelConfig
from lidarup_jax.model.denoiser import build_unet, init_weights

RNG = np.random.default_rng(0)


# --------------------------------------------------------------------------- numpy references
def np_pad(x, axis, before, after, circular):
    pads = [(0, 0)] * x.ndim
    pads[axis] = (before, after)
    return np.pad(x, pads, mode="wrap" if circular else "constant")


def np_fir_axis(x, axis, taps):
    """Valid 1-D correlation along `axis`."""
    n = x.shape[axis] - len(taps) + 1
    out = 0
    for k, t in enumerate(taps):
        out = out + t * np.take(x, np.arange(k, k + n), axis=axis)
    return out


def np_resample(x, up, down, circular_w=True):
    """R2DM Resample as the spec words it: x (B,H,W,C); pad on the low-res tensor, zeros along
    H, circular along W; zero-insertion for up; separable [1,3,3,1]/8 (x up per axis)."""
    taps = np.array([1, 3, 3, 1], np.float64) / 8 * up
    if up > 1:
        # zero-insertion, then pad 2 before / 1 after (values from the low-res tensor)
        for axis, circ in ((1, False), (2, circular_w)):
            xp = np_pad(x, axis, 1, 1, circ)
            shape = list(xp.shape)
            shape[axis] *= 2
            z = np.zeros(shape)
            idx = [slice(None)] * 4
            idx[axis] = slice(0, None, 2)
            z[tuple(idx)] = xp
            # z = [p_-1, 0, x0, 0, ..., x_{n-1}, 0, p_n, 0]; keep [x_{-1}, 0, x0, ..., 0, x_n]
            idx[axis] = slice(0, shape[axis] - 1)
            x = np_fir_axis(z[tuple(idx)], axis, taps)
        return x
    for axis, circ in ((1, False), (2, circular_w)):
        xp = np_pad(x, axis, 1, 1, circ)
        y = np_fir_axis(xp, axis, taps)
        idx = [slice(None)] * 4
        idx[axis] = slice(0, None, down)
        x = y[tuple(idx)]
    return x


def np_conv(x, k, b, circular):
    """'same' conv NHWC x HWIO: zeros along H, circular or zeros along W."""
    kh, kw = k.shape[:2]
    xp = np_pad(np_pad(x, 1, kh // 2, kh // 2, False), 2, kw // 2, kw // 2, circular)
    h, w = x.shape[1:3]
    out = np.zeros(x.shape[:3] + (k.shape[3],))
    for dy in range(kh):
        for dx in range(kw):
            out += np.einsum("bhwc,cd->bhwd", xp[:, dy : dy + h, dx : dx + w], k[dy, dx])
    return out + b


# --------------------------------------------------------------------------- encodings
def test_fourier_features_order_and_count():
    lh, lw = unet.num_fourier_features(64, 1024)
    assert (lh, lw) == (6, 10)
    assert unet.num_fourier_features(32, 512) == (5, 9)
    assert unet.num_fourier_features(48, 1000) == (6, 10)  # ceil
    coords = np.array([[[0.3, -1.2]]], np.float32)
    f = np.asarray(unet.fourier_features(coords, lh, lw))[0, 0]
    assert f.shape == (32,)
    e, a = (float(v) for v in coords[0, 0])  # the float32 values, exactly
    ang = np.concatenate([e * 2.0 ** np.arange(6), a * 2.0 ** np.arange(10)])
    np.testing.assert_allclose(f, np.concatenate([np.sin(ang), np.cos(ang)]), atol=2e-5)


def test_timestep_embedding_matches_formula():
    lam = np.array([-15.0, 0.5, 7.25], np.float32)
    e = np.asarray(unet.timestep_embedding(lam, 64))
    k = np.arange(32)
    f = np.exp(-math.log(1e4) * k / 31)
    np.testing.assert_allclose(e, np.concatenate([np.sin(lam[:, None] * f), np.cos(lam[:, None] * f)], -1), atol=1e-5)


# --------------------------------------------------------------------------- ops
@pytest.mark.parametrize("circular", [True, False])
@pytest.mark.parametrize("name, size, up, down", [("fir_downsample", (8, 16), 1, 2), ("fir_upsample", (4, 8), 2, 1)])
def test_fir_resampling_matches_reference(name, size, up, down, circular):
    x = RNG.normal(size=(2, *size, 3)).astype(np.float32)
    got = np.asarray(getattr(unet, name)(jnp.asarray(x), circular))
    assert got.shape == (2, size[0] * up // down, size[1] * up // down, 3)
    np.testing.assert_allclose(got, np_resample(x, up, down, circular), atol=1e-6)


def test_resampling_wraps_width_not_height():
    x = np.zeros((1, 8, 16, 1), np.float32)
    x[0, 0, 0, 0] = 1.0  # top-left corner
    down = np.asarray(unet.fir_downsample(jnp.asarray(x)))[0, :, :, 0]
    assert down[0, -1] > 0  # leaks into the last column (azimuth wraps) ...
    assert down[-1, 0] == 0  # ... but not into the last row
    up = np.asarray(unet.fir_upsample(jnp.asarray(x)))[0, :, :, 0]
    assert up[0, -1] > 0 and up[-1, 0] == 0
    # a constant image stays constant away from the top/bottom edge (DC gain 1)
    c = np.asarray(unet.fir_upsample(jnp.ones((1, 4, 8, 1))))[0, 2:-2, :, 0]
    np.testing.assert_allclose(c, 1.0, atol=1e-6)


@pytest.mark.parametrize("circular", [True, False])
@pytest.mark.parametrize("ksize", [1, 3])
def test_conv2d_padding(circular, ksize):
    x = RNG.normal(size=(2, 5, 8, 3)).astype(np.float32)
    k = RNG.normal(size=(ksize, ksize, 3, 4)).astype(np.float32)
    b = RNG.normal(size=(4,)).astype(np.float32)
    got = np.asarray(unet.conv2d(jnp.asarray(x), jnp.asarray(k), jnp.asarray(b), circular))
    np.testing.assert_allclose(got, np_conv(x, k, b, circular), atol=1e-4)


@pytest.mark.parametrize("circular", [True, False])
@pytest.mark.parametrize("shape, dtype, tol", [
    ((2, 6, 8, 3, 5), "float32", 1e-5),        # XLA's kernel gradient (the rule says no)
    ((1, 4, 256, 32, 32), "float32", 1e-5),    # the tap-matmul kernel gradient
    ((1, 8, 512, 32, 32), "float32", 5e-5),    # the Winograd F(4, 3) kernel gradient
    ((1, 4, 256, 32, 32), "bfloat16", 2e-2),
])  # fmt: skip
def test_conv2d_gradients_match_the_plain_conv(circular, shape, dtype, tol):
    """conv2d's gradients (through jit) are the ones autodiff of the plain padded `lax` conv
    gives, for each of `kernel_grad_method`'s choices, and its forward is the plain conv's."""
    b, h, w, cin, cout = shape
    x = jnp.asarray(RNG.normal(size=(b, h, w, cin)), dtype)
    k = jnp.asarray(RNG.normal(size=(3, 3, cin, cout)), dtype)
    dy = jnp.asarray(RNG.normal(size=(b, h, w, cout)), dtype)

    def plain(x, k):
        xp = jnp.concatenate([x[:, :, -1:], x, x[:, :, :1]], axis=2) if circular else jnp.pad(x, ((0, 0), (0, 0), (1, 1), (0, 0)))
        return jax.lax.conv_general_dilated(xp, k, (1, 1), ((1, 1), (0, 0)), dimension_numbers=("NHWC", "HWIO", "NHWC"))

    ours = jax.jit(lambda x, k: jax.vjp(lambda a, b: unet.conv2d(a, b, None, circular), x, k)[1](dy))(x, k)
    ref = jax.vjp(plain, x, k)[1](dy)
    for got, want in zip(ours, ref):
        assert got.dtype == want.dtype and got.shape == want.shape
        want = np.asarray(want, np.float32)
        np.testing.assert_allclose(np.asarray(got, np.float32), want, atol=tol * np.abs(want).max(), rtol=0)
    np.testing.assert_allclose(np.asarray(unet.conv2d(x, k, None, circular), np.float32), np.asarray(plain(x, k), np.float32), atol=0, rtol=0)


def test_kernel_gradient_method_is_chosen_by_shape():
    """Winograd where both channel counts are 32+ on 4,096+ pixels of a float32 3x3 conv, tap
    matmuls where they were measured faster than XLA's, XLA's elsewhere (16-channel layers, the
    2-channel out_conv)."""
    method = unet.kernel_grad_method
    assert method(1, 64, 1024, 64, 64) == method(8, 32, 512, 32, 32) == method(8, 64, 128, 32, 32) == "winograd"
    assert method(1, 8, 128, 512, 512) == "taps"  # 1,024 pixels
    assert method(1, 64, 1024, 64, 64, winograd=False) == "taps"  # bfloat16, or not 3x3
    assert method(1, 64, 1022, 64, 64) == "taps"  # width not divisible by 4
    assert method(8, 64, 128, 16, 16) == method(8, 64, 1024, 16, 16) == "xla"
    assert method(8, 64, 128, 32, 32, winograd=False) == "xla"
    assert method(1, 64, 1024, 64, 2) == "xla"  # out_conv: 2 output channels
    pays = unet.kernel_grad_by_taps_pays
    assert pays(1, 64, 1024, 64, 64) and pays(1, 8, 128, 512, 512) and pays(8, 32, 512, 32, 32)
    assert not pays(8, 64, 128, 16, 16) and not pays(8, 64, 1024, 16, 16) and not pays(8, 64, 128, 32, 32)

    def kernel_grad_hlo(shape):
        b, h, w, cin, cout = shape
        x, dy = jnp.ones((b, h, w, cin)), jnp.ones((b, h, w, cout))
        grad = jax.jit(lambda k: jax.vjp(lambda k_: unet.conv2d(x, k_, None, True), k)[1](dy)[0])
        return grad.lower(jnp.ones((3, 3, cin, cout))).as_text()

    assert "convolution" not in kernel_grad_hlo((1, 2, 256, 32, 32))  # tap matmuls on CPU
    assert "convolution" not in kernel_grad_hlo((1, 16, 256, 32, 32))  # Winograd on CPU
    assert "convolution" in kernel_grad_hlo((1, 2, 16, 8, 8))  # XLA's: a conv with dy as kernel


@pytest.mark.parametrize("m, tol", [(2, 2e-6), (4, 3e-5)])
def test_winograd_kernel_gradient_is_the_tap_sum(m, tol):
    """`winograd_kernel_grad3x3` is the 3x3 'valid' correlation's kernel gradient (a float64
    sum over pixels of each tap's window times dy), and refuses sizes its tiles do not divide."""
    xp = RNG.normal(size=(2, 8 + 2, 12 + 2, 5))
    dy = RNG.normal(size=(2, 8, 12, 7))
    want = np.stack([np.einsum("bhwc,bhwo->co", xp[:, i:i + 8, j:j + 12], dy) for i in range(3) for j in range(3)]).reshape(3, 3, 5, 7)
    got = jax.jit(unet.winograd_kernel_grad3x3, static_argnums=2)(jnp.asarray(xp, jnp.float32), jnp.asarray(dy, jnp.float32), m)
    assert got.shape == (3, 3, 5, 7) and got.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=tol * np.abs(want).max())
    with pytest.raises(ValueError, match="divisible"):
        unet.winograd_kernel_grad3x3(jnp.zeros((1, 8 + 2, 10 + 2, 5)), jnp.zeros((1, 8, 10, 7)), 4)
    with pytest.raises(ValueError, match="does not match"):
        unet.winograd_kernel_grad3x3(jnp.zeros((1, 8 + 2, 12 + 2, 5)), jnp.zeros((1, 8, 8, 7)), 4)


def _dot_forms_reading(fn, args, which):
    """How each equation of ``fn``'s jaxpr that reads ``args[which]`` (or a reshape of it) uses
    it: (primitive name,), or ("dot", batch dims, contracting dims, rank) of that operand."""
    jaxpr = jax.make_jaxpr(fn)(*args).jaxpr
    views, uses = {jaxpr.invars[which]}, []
    for eqn in jaxpr.eqns:
        operands = [v for v in eqn.invars if type(v).__name__ != "Literal"]
        if eqn.primitive.name == "reshape" and operands[0] in views:
            views.add(eqn.outvars[0])
        elif eqn.primitive.name == "dot_general":
            (contract, batch) = eqn.params["dimension_numbers"]
            for side, v in enumerate(eqn.invars[:2]):
                if v in views:
                    uses.append(("dot", tuple(batch[side]), tuple(contract[side]), v.aval.ndim))
        elif any(v in views for v in operands):
            uses.append((eqn.primitive.name,))
    return uses


def test_kernel_gradients_read_dy_in_its_own_layout():
    """The CPU kernel gradients (Winograd 3x3, 1x1 matmul) read dy as it lies: no transpose of
    dy, and every matmul on it contracts a single dy axis that needs no reordering (the last,
    or the one right after the leading batch axes). A transposed dy lets XLA CPU fuse dy's
    whole producer chain into a scalar transposing copy (config c's training step: 6.09 s ->
    5.50 s without those copies)."""
    def canonical(use):
        if use[0] != "dot":
            return False
        _, batch, contract, ndim = use
        return len(contract) == 1 and batch == tuple(range(len(batch))) and contract[0] in (len(batch), ndim - 1)

    xp, dy = jnp.zeros((1, 10, 66, 32)), jnp.zeros((1, 8, 64, 16))
    uses = _dot_forms_reading(lambda xp, dy: unet.winograd_kernel_grad3x3(xp, dy, 4), (xp, dy), 1)
    assert uses and all(canonical(u) for u in uses), uses
    x, k, dy = jnp.zeros((2, 8, 64, 16)), jnp.zeros((1, 1, 16, 8)), jnp.zeros((2, 8, 64, 8))
    uses = _dot_forms_reading(lambda x, k, dy: jax.vjp(lambda a, c: unet.conv2d(a, c, None, True), x, k)[1](dy), (x, k, dy), 2)
    assert len(uses) == 2 and all(canonical(u) for u in uses), uses  # dx and the kernel gradient
    # the checker itself: a contraction over dy's (B, H, W), as a 4-D einsum's gradient has, is not canonical
    four_d = _dot_forms_reading(lambda x, dy: jax.lax.dot_general(x, dy, (((0, 1, 2), (0, 1, 2)), ((), ()))), (x, dy), 1)
    assert four_d == [("dot", (), (0, 1, 2), 4)] and not canonical(four_d[0])
    assert _dot_forms_reading(lambda dy: dy.reshape(2, 8, 16, 4, 8).transpose(0, 2, 1, 3, 4), (dy,), 0) == [("transpose",)]


def test_materialized_on_cpu_is_the_identity_behind_a_fusion_boundary():
    """`materialized_on_cpu` returns its input bit for bit (a NaN first element, the other branch,
    and empty arrays included), as one conditional in the compiled CPU program and as nothing on
    GPUs; conv2d's gradients and a ResBlock's input gradient materialise their cotangents that
    way (config c's training step: 4.65 -> 4.32 s)."""
    x = jnp.asarray(RNG.normal(size=(2, 4, 8, 3)), jnp.float32)
    ident = jax.jit(unet.materialized_on_cpu)
    np.testing.assert_array_equal(np.asarray(ident(x)), np.asarray(x))
    nan_first = x.at[0, 0, 0, 0].set(jnp.nan)
    np.testing.assert_array_equal(np.asarray(ident(nan_first)), np.asarray(nan_first))
    assert ident(jnp.zeros((0, 3))).shape == (0, 3)
    two_readers = jax.jit(lambda a: (lambda m: (m.sum(), m * 2.0))(unet.materialized_on_cpu(a * a + a)))
    assert two_readers.lower(x).compile().as_text().count(" conditional(") == 1
    assert "compare" not in two_readers.trace(x).lower(lowering_platforms=("cuda",)).as_text()  # no runtime predicate

    xc = jnp.asarray(RNG.normal(size=(1, 8, 256, 32)), jnp.float32)  # the tap-matmul kernel gradient
    kc = jnp.asarray(RNG.normal(size=(3, 3, 32, 32)), jnp.float32)
    conv_grads = jax.jit(lambda x, k, dy: jax.vjp(lambda a, b: unet.conv2d(a, b, None, True), x, k)[1](dy))
    assert " conditional(" in conv_grads.lower(xc, kc, xc).compile().as_text()  # dy, once for dx and the kernel gradient

    block = unet.ResBlock(32, MICRO)
    temb = jnp.zeros((1, MICRO.time_embedding_channels))
    v = block.init(jax.random.key(0), xc, temb)
    grad_in = jax.jit(lambda v, h: jax.grad(lambda h: jnp.sum(block.apply(v, h, temb) ** 2))(h))
    assert grad_in.lower(v, xc).compile().as_text().count(" conditional(") == 3  # the block's output cotangent, both convs' dy


def test_kernel_gradient_by_taps_matches_xla():
    """`_kernel_grad_by_taps` is XLA's kernel gradient, for a non-square kernel and asymmetric
    padding too."""
    x = jnp.asarray(RNG.normal(size=(2, 5, 7, 4)), jnp.float32)
    for kh, kw, padding in ((3, 3, ((1, 1), (0, 0))), (3, 5, ((1, 1), (2, 2))), (1, 3, ((0, 0), (1, 1)))):
        k = jnp.asarray(RNG.normal(size=(kh, kw, 4, 6)), jnp.float32)
        out_w = 7 + sum(padding[1]) - kw + 1
        dy = jnp.asarray(RNG.normal(size=(2, 5, out_w, 6)), jnp.float32)
        got = unet._kernel_grad_by_taps(x, dy, k, padding)
        want = unet._kernel_grad_by_xla(x, dy, k, padding)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5 * float(np.abs(want).max()))


@pytest.mark.parametrize("m, tol", [(2, 2e-6), (4, 2e-5)])
def test_winograd_conv3x3_is_the_valid_correlation(m, tol):
    """Winograd F(m, 3) gives lax's 'valid' 3x3 correlation of the padded image, and refuses
    sizes its tiles do not divide."""
    xp = jnp.asarray(RNG.normal(size=(2, 8 + 2, 12 + 2, 5)), jnp.float32)
    k = jnp.asarray(RNG.normal(size=(3, 3, 5, 7)), jnp.float32)
    want = np.asarray(jax.lax.conv_general_dilated(xp, k, (1, 1), "VALID", dimension_numbers=("NHWC", "HWIO", "NHWC")))
    got = np.asarray(jax.jit(unet.winograd_conv3x3, static_argnums=2)(xp, k, m))
    np.testing.assert_allclose(got, want, rtol=0, atol=tol * np.abs(want).max())
    with pytest.raises(ValueError, match="divisible"):
        unet.winograd_conv3x3(jnp.zeros((1, 8 + 2, 10 + 2, 5)), k, 4)


@pytest.mark.parametrize("circular", [True, False])
def test_winograd_is_chosen_by_shape_and_keeps_conv2d_and_its_gradients(circular):
    """conv2d takes Winograd F(4, 3) on CPU for float32 convs with 128+ channels on 4,096+
    pixels (and divisible sizes), differentiated or not, for the forward and both gradients,
    and XLA's conv elsewhere (bfloat16 included); the result and both gradients stay those of
    the plain conv, with circular and with zero padding along the width."""
    tile = unet.winograd_tile
    assert tile(1, 32, 512, 128, 128) == 4 and tile(1, 16, 256, 256, 256) == 4 and tile(4, 8, 128, 512, 512) == 4
    assert tile(1, 64, 1024, 64, 64) == 0 and tile(1, 8, 128, 512, 512) == 0 and tile(1, 32, 510, 128, 128) == 0

    x = jnp.asarray(RNG.normal(size=(1, 8, 512, 128)), jnp.float32)
    k = jnp.asarray(RNG.normal(size=(3, 3, 128, 128)) / 30, jnp.float32)
    dy = jnp.asarray(RNG.normal(size=(1, 8, 512, 128)), jnp.float32)

    def plain(x, k):
        xp = jnp.concatenate([x[:, :, -1:], x, x[:, :, :1]], axis=2) if circular else jnp.pad(x, ((0, 0), (0, 0), (1, 1), (0, 0)))
        return jax.lax.conv_general_dilated(xp, k, (1, 1), ((1, 1), (0, 0)), dimension_numbers=("NHWC", "HWIO", "NHWC"))

    forward = jax.jit(lambda x, k: unet.conv2d(x, k, None, circular))
    assert "convolution" not in forward.lower(x, k).as_text()  # Winograd on CPU
    assert "convolution" in forward.lower(x.astype(jnp.bfloat16), k.astype(jnp.bfloat16)).as_text()
    want = np.asarray(plain(x, k))
    np.testing.assert_allclose(np.asarray(forward(x, k)), want, rtol=0, atol=2e-5 * np.abs(want).max())
    primal, vjp = jax.vjp(lambda a, b: unet.conv2d(a, b, None, circular), x, k)
    np.testing.assert_array_equal(np.asarray(primal), np.asarray(forward(x, k)))  # training: the same Winograd forward
    grads = jax.jit(lambda x, k, dy: jax.vjp(lambda a, b: unet.conv2d(a, b, None, circular), x, k)[1](dy))
    assert "convolution" not in grads.lower(x, k, dy).as_text()  # Winograd input and kernel gradients
    ours = grads(x, k, dy)
    for got, ref in zip(ours, jax.vjp(plain, x, k)[1](dy)):
        ref = np.asarray(ref)
        np.testing.assert_allclose(np.asarray(got), ref, rtol=0, atol=2e-5 * np.abs(ref).max())  # F(4, 3) rounding


def test_group_norm_matches_numpy():
    x = (RNG.normal(size=(2, 4, 6, 16)) * 3 + 2).astype(np.float32)
    got = np.asarray(unet.group_norm(jnp.asarray(x), 4, 1e-6))
    g = x.reshape(2, 24, 4, 4).astype(np.float64)
    ref = (g - g.mean(axis=(1, 3), keepdims=True)) / np.sqrt(g.var(axis=(1, 3), keepdims=True) + 1e-6)
    np.testing.assert_allclose(got, ref.reshape(x.shape), atol=1e-4)


# --------------------------------------------------------------------------- module
MICRO = ModelConfig(base_channels=8, channel_multipliers=(1, 2), num_res_blocks=1, attention_levels=(False, True), num_groups=4, num_heads=2)


_JITTED = {}


def _apply(m, v, *args, method=None):
    """Jitted ``m.apply`` (one compilation per module and method)."""
    key = (m, method)
    if key not in _JITTED:
        _JITTED[key] = jax.jit(lambda v, *a: m.apply(v, *a, method=method))
    return _JITTED[key](v, *args)


def _init(cfg, h=8, w=32, perturb=True):
    """Module, variables (drawn by `init_weights`, which mirrors the module's initialisers
    without compiling `init`), and inputs."""
    m = build_unet(cfg, h, w)  # cached: equal configs share one module (and compilation)
    x = jnp.asarray(RNG.normal(size=(2, h, w, cfg.data_channels)).astype(np.float32))
    lam = jnp.array([-3.0, 4.0])
    coords = jnp.asarray(RNG.uniform(-1, 1, size=(h, w, 2)).astype(np.float32))
    v = {"params": init_weights(Config(image=ImageSpec(height=h, width=w), model=cfg), jax.random.key(0))}
    if perturb:  # make the zero-initialised layers non-zero so every path shows in the output
        v = jax.tree_util.tree_map(lambda p: jnp.asarray(p + 0.05 * np.sin(np.arange(p.size, dtype=np.float32).reshape(p.shape))), v)
    return m, v, x, lam, coords


@pytest.fixture(scope="module")
def micro():
    return _init(MICRO)


def test_module_init_zero_layers_and_param_layout():
    m, v, x, lam, coords = _init(MICRO, perturb=False)
    p = v["params"]
    assert p["in_conv"]["kernel"].shape == (3, 3, 2 + 2 * (3 + 5), 8)
    for leaf in ("kernel", "bias"):
        assert not np.any(p["out_conv"][leaf])
        assert not np.any(p["down_0"]["res_0"]["conv2"][leaf])
        assert not np.any(p["up_1"]["attn"]["out_proj"][leaf])
    assert np.any(p["down_0"]["res_0"]["conv1"]["kernel"])
    assert set(p["up_1"]) == {"res_0", "attn", "up_conv"}
    assert set(p["down_1"]) == {"down_conv", "res_0", "attn"}
    assert "skip" in p["up_0"]["res_0"]  # (16 + 8) -> 8 channels
    out = _apply(m, v, x, lam, coords)
    assert out.shape == x.shape and not np.any(np.asarray(out))  # zero-init output conv


def test_coord_term_split_is_exact(micro):
    m, v, x, lam, coords = micro
    full = _apply(m, v, x, lam, coords)
    term = _apply(m, v, coords, method=unet.EfficientUNet.coord_term)
    assert term.shape == (1, 8, 32, 8)
    cached = _apply(m, v, x, lam, term, method=unet.EfficientUNet.forward_with_coord_term)
    np.testing.assert_allclose(np.asarray(cached), np.asarray(full), atol=1e-6)
    # the split in_conv equals one conv over [x, fourier(coords)]
    p = v["params"]["in_conv"]
    feats = unet.fourier_features(coords, 3, 5)
    inp = jnp.concatenate([x, jnp.broadcast_to(feats, x.shape[:3] + feats.shape[-1:])], -1)
    direct = unet.conv2d(inp, p["kernel"], p["bias"], True)
    split = m.apply(v, x, method=lambda mod, x: mod.in_conv.data_part(x)) + term
    np.testing.assert_allclose(np.asarray(split), np.asarray(direct), atol=1e-5)


def test_bfloat16_compute_keeps_float32_params_and_output(micro):
    m32, v, x, lam, coords = micro
    m16 = build_unet(dataclasses.replace(MICRO, compute_dtype="bfloat16"), 8, 32)
    out16 = _apply(m16, v, x, lam, coords)
    out32 = _apply(m32, v, x, lam, coords)
    assert out16.dtype == jnp.float32
    assert all(p.dtype == jnp.float32 for p in jax.tree_util.tree_leaves(v))
    err = float(jnp.max(jnp.abs(out16 - out32)))
    assert 0 < err < 0.05 * float(jnp.max(jnp.abs(out32)))


def test_no_coordinate_encoding():
    m, v, x, lam, coords = _init(dataclasses.replace(MICRO, coord_encoding="none"))
    assert v["params"]["in_conv"]["kernel"].shape[2] == 2
    out = _apply(m, v, x, lam, coords)
    out2 = _apply(m, v, x, lam, coords + 1.0)  # coords are ignored
    np.testing.assert_array_equal(np.asarray(out), np.asarray(out2))


def test_per_level_residual_blocks_down_and_up():
    """num_res_blocks=(1, 2): level k's down and up block both get blocks_per_level[k] blocks
    (R2DM's per-level list); an int means the same count everywhere."""
    cfg = dataclasses.replace(MICRO, num_res_blocks=(1, 2))
    assert cfg.blocks_per_level == (1, 2) and MICRO.blocks_per_level == (1, 1)
    m, v, x, lam, coords = _init(cfg)
    p = v["params"]
    res = {name: sorted(k for k in p[name] if k.startswith("res_")) for name in ("down_0", "down_1", "up_0", "up_1")}
    assert res == {"down_0": ["res_0"], "down_1": ["res_0", "res_1"], "up_0": ["res_0"], "up_1": ["res_0", "res_1"]}
    out = _apply(m, v, x, lam, coords)
    assert out.shape == x.shape and np.all(np.isfinite(np.asarray(out)))
    # the second block of level 1 is used: perturbing it changes the output
    v2 = jax.tree_util.tree_map(lambda a: a, v)
    v2["params"]["down_1"]["res_1"]["conv2"]["kernel"] = v["params"]["down_1"]["res_1"]["conv2"]["kernel"] * 2.0
    assert np.abs(np.asarray(_apply(m, v2, x, lam, coords)) - np.asarray(out)).max() > 1e-4


def test_time_embedding_width():
    cfg = dataclasses.replace(MICRO, temb_channels=24)
    _, v, *_ = _init(cfg, perturb=False)
    p = v["params"]
    assert p["time_mlp_in"]["kernel"].shape == (8, 24) and p["time_mlp_out"]["kernel"].shape == (24, 24)
    assert p["down_0"]["res_0"]["adagn"]["kernel"].shape == (24, 16)
    assert MICRO.time_embedding_channels == 32  # R2DM's default: 4 * base_channels


def test_winograd_kernel_planes_are_g_k_gt():
    """The F(4, 3) planes are G k G^T per (C, O) pair, in row-major (r, q) plane order; a
    conv with them given is the conv that transforms the kernel itself."""
    k = RNG.normal(size=(3, 3, 5, 7))
    g = unet._WINOGRAD[4][1]
    want = np.einsum("ri,ijco,qj->rqco", g, k, g).reshape(36, 5, 7)
    got = np.asarray(unet.winograd_kernel_planes(jnp.asarray(k, jnp.float32), 4))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6 * np.abs(want).max())
    xp = jnp.asarray(RNG.normal(size=(2, 8 + 2, 12 + 2, 5)), jnp.float32)
    kf = jnp.asarray(k, jnp.float32)
    with_planes = unet.winograd_conv3x3(xp, None, 4, planes=unet.winograd_kernel_planes(kf, 4))
    np.testing.assert_allclose(np.asarray(with_planes), np.asarray(unet.winograd_conv3x3(xp, kf, 4)), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="planes"):
        unet.winograd_conv3x3(xp, None, 4, planes=jnp.zeros((36, 4, 7)))
    with pytest.raises(ValueError, match="3x3"):
        unet.winograd_kernel_planes(jnp.zeros((1, 1, 5, 7)), 4)


def test_winograd_planes_tree_mirrors_the_wide_3x3_kernels():
    """The planes collection has a (36, C, O) leaf for exactly the 3x3 kernels with 128+
    channels on both sides, at their module paths; in_conv, narrow, 1x1 and dense layers get none."""
    w = {"in_conv": {"kernel": jnp.zeros((3, 3, 130, 128)), "bias": jnp.zeros(128)},
         "down_1": {"res_0": {"conv1": {"kernel": jnp.ones((3, 3, 128, 256)), "bias": jnp.zeros(256)},
                              "conv2": {"kernel": jnp.zeros((3, 3, 64, 256)), "bias": jnp.zeros(256)},
                              "skip": {"kernel": jnp.zeros((1, 1, 128, 256)), "bias": jnp.zeros(256)},
                              "adagn": {"kernel": jnp.zeros((512, 512)), "bias": jnp.zeros(512)}}}}
    tree = unet.winograd_planes_tree(w)
    assert jax.tree_util.tree_structure(tree) == jax.tree_util.tree_structure({"down_1": {"res_0": {"conv1": {"planes": 0}}}})
    planes = np.asarray(tree["down_1"]["res_0"]["conv1"]["planes"])
    assert planes.shape == (36, 128, 256)
    np.testing.assert_allclose(planes, np.asarray(unet.winograd_kernel_planes(jnp.ones((3, 3, 128, 256)), 4)))
    assert unet.winograd_planes_tree(w, min_channels=512) == {}


def test_conv2d_with_ready_planes_takes_winograd_on_smaller_images():
    """With the planes given, conv2d takes Winograd on 1,024+ pixels (without them, 4,096+),
    equals the plain conv, keeps XLA's conv for bfloat16 and refuses planes of another kernel."""
    tile = unet.winograd_tile
    assert tile(1, 8, 128, 512, 512, planes_ready=True) == 4 and tile(1, 8, 128, 512, 512) == 0
    assert tile(1, 8, 64, 512, 512, planes_ready=True) == 0 and tile(1, 8, 128, 64, 64, planes_ready=True) == 0
    x = jnp.asarray(RNG.normal(size=(1, 8, 128, 128)), jnp.float32)
    k = jnp.asarray(RNG.normal(size=(3, 3, 128, 128)) / 30, jnp.float32)
    planes = unet.winograd_kernel_planes(k, 4)
    with_planes = jax.jit(lambda x, k, p: unet.conv2d(x, k, None, True, planes=p))
    assert "convolution" not in with_planes.lower(x, k, planes).as_text()
    assert "convolution" in jax.jit(lambda x, k: unet.conv2d(x, k, None, True)).lower(x, k).as_text()
    want = np_conv(np.asarray(x, np.float64), np.asarray(k, np.float64), 0.0, True)
    np.testing.assert_allclose(np.asarray(with_planes(x, k, planes)), want, rtol=0, atol=2e-5 * np.abs(want).max())
    bf16 = jax.jit(lambda x, k, p: unet.conv2d(x, k, None, True, planes=p))
    assert "convolution" in bf16.lower(x.astype(jnp.bfloat16), k.astype(jnp.bfloat16), planes).as_text()
    with pytest.raises(ValueError, match="do not belong"):
        unet.conv2d(x, k, None, True, planes=planes[:, :64])

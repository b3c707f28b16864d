"""The CPU conv kernels (`lidarup_jax.model.cpu_conv`, `lidarup_jax.model.winograd`): Winograd
F(4x4, 3x3), the kernel and input gradients, materialised cotangents, kernel planes, the custom
VJP and the rules that pick them, against XLA's plain conv and direct numpy sums; and the
``conv_kernels="xla"`` switch, which must give the same network."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax.model import cpu_conv, winograd
from lidarup_jax.model.checkpoint import default_checkpoint_path, read_meta
from lidarup_jax.model.config import Config, ImageSpec, ModelConfig, config_from_dict, config_to_dict
from lidarup_jax.model.denoiser import build_unet, init_weights

RNG = np.random.default_rng(1)
_DN = ("NHWC", "HWIO", "NHWC")


def np_conv(x, k, b, circular):
    """'same' conv NHWC x HWIO in float64: zeros along H, circular or zeros along W."""
    kh, kw = k.shape[:2]
    xp = np.pad(x, ((0, 0), (kh // 2, kh // 2), (0, 0), (0, 0)))
    xp = np.pad(xp, ((0, 0), (0, 0), (kw // 2, kw // 2), (0, 0)), mode="wrap" if circular else "constant")
    h, w = x.shape[1:3]
    out = np.zeros(x.shape[:3] + (k.shape[3],))
    for dy in range(kh):
        for dx in range(kw):
            out += np.einsum("bhwc,cd->bhwd", xp[:, dy : dy + h, dx : dx + w], k[dy, dx])
    return out + b


def plain_conv(x, k, circular):
    """XLA's conv of x (B, H, W, C) with R2DM's 'same' 3x3 padding, for autodiff references."""
    xp = jnp.concatenate([x[:, :, -1:], x, x[:, :, :1]], axis=2) if circular else jnp.pad(x, ((0, 0), (0, 0), (1, 1), (0, 0)))
    return jax.lax.conv_general_dilated(xp, k, (1, 1), ((1, 1), (0, 0)), dimension_numbers=_DN)


# --------------------------------------------------------------------------- kernels and rules
@pytest.mark.parametrize("circular", [True, False])
@pytest.mark.parametrize("ksize", [1, 3])
def test_conv2d_padding(circular, ksize):
    x = RNG.normal(size=(2, 5, 8, 3)).astype(np.float32)
    k = RNG.normal(size=(ksize, ksize, 3, 4)).astype(np.float32)
    b = RNG.normal(size=(4,)).astype(np.float32)
    got = np.asarray(cpu_conv.conv2d(jnp.asarray(x), jnp.asarray(k), jnp.asarray(b), circular))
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
        return plain_conv(x, k, circular)

    ours = jax.jit(lambda x, k: jax.vjp(lambda a, b: cpu_conv.conv2d(a, b, None, circular), x, k)[1](dy))(x, k)
    ref = jax.vjp(plain, x, k)[1](dy)
    for got, want in zip(ours, ref):
        assert got.dtype == want.dtype and got.shape == want.shape
        want = np.asarray(want, np.float32)
        np.testing.assert_allclose(np.asarray(got, np.float32), want, atol=tol * np.abs(want).max(), rtol=0)
    np.testing.assert_allclose(np.asarray(cpu_conv.conv2d(x, k, None, circular), np.float32), np.asarray(plain(x, k), np.float32), atol=0, rtol=0)


def test_kernel_gradient_method_is_chosen_by_shape():
    """Winograd where both channel counts are 32+ on 4,096+ pixels of a float32 3x3 conv, tap
    matmuls where they were measured faster than XLA's, XLA's elsewhere (16-channel layers, the
    2-channel out_conv)."""
    method = cpu_conv.kernel_grad_method
    assert method(1, 64, 1024, 64, 64) == method(8, 32, 512, 32, 32) == method(8, 64, 128, 32, 32) == "winograd"
    assert method(1, 8, 128, 512, 512) == "taps"  # 1,024 pixels
    assert method(1, 64, 1024, 64, 64, winograd=False) == "taps"  # bfloat16, or not 3x3
    assert method(1, 64, 1022, 64, 64) == "taps"  # width not divisible by 4
    assert method(8, 64, 128, 16, 16) == method(8, 64, 1024, 16, 16) == "xla"
    assert method(8, 64, 128, 32, 32, winograd=False) == "xla"
    assert method(1, 64, 1024, 64, 2) == "xla"  # out_conv: 2 output channels
    pays = cpu_conv.kernel_grad_by_taps_pays
    assert pays(1, 64, 1024, 64, 64) and pays(1, 8, 128, 512, 512) and pays(8, 32, 512, 32, 32)
    assert not pays(8, 64, 128, 16, 16) and not pays(8, 64, 1024, 16, 16) and not pays(8, 64, 128, 32, 32)

    def kernel_grad_hlo(shape):
        b, h, w, cin, cout = shape
        x, dy = jnp.ones((b, h, w, cin)), jnp.ones((b, h, w, cout))
        grad = jax.jit(lambda k: jax.vjp(lambda k_: cpu_conv.conv2d(x, k_, None, True), k)[1](dy)[0])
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
    got = jax.jit(winograd.winograd_kernel_grad3x3, static_argnums=2)(jnp.asarray(xp, jnp.float32), jnp.asarray(dy, jnp.float32), m)
    assert got.shape == (3, 3, 5, 7) and got.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=tol * np.abs(want).max())
    with pytest.raises(ValueError, match="divisible"):
        winograd.winograd_kernel_grad3x3(jnp.zeros((1, 8 + 2, 10 + 2, 5)), jnp.zeros((1, 8, 10, 7)), 4)
    with pytest.raises(ValueError, match="does not match"):
        winograd.winograd_kernel_grad3x3(jnp.zeros((1, 8 + 2, 12 + 2, 5)), jnp.zeros((1, 8, 8, 7)), 4)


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
    uses = _dot_forms_reading(lambda xp, dy: winograd.winograd_kernel_grad3x3(xp, dy, 4), (xp, dy), 1)
    assert uses and all(canonical(u) for u in uses), uses
    x, k, dy = jnp.zeros((2, 8, 64, 16)), jnp.zeros((1, 1, 16, 8)), jnp.zeros((2, 8, 64, 8))
    uses = _dot_forms_reading(lambda x, k, dy: jax.vjp(lambda a, c: cpu_conv.conv2d(a, c, None, True), x, k)[1](dy), (x, k, dy), 2)
    assert len(uses) == 2 and all(canonical(u) for u in uses), uses  # dx and the kernel gradient
    # the checker itself: a contraction over dy's (B, H, W), as a 4-D einsum's gradient has, is not canonical
    four_d = _dot_forms_reading(lambda x, dy: jax.lax.dot_general(x, dy, (((0, 1, 2), (0, 1, 2)), ((), ()))), (x, dy), 1)
    assert four_d == [("dot", (), (0, 1, 2), 4)] and not canonical(four_d[0])
    assert _dot_forms_reading(lambda dy: dy.reshape(2, 8, 16, 4, 8).transpose(0, 2, 1, 3, 4), (dy,), 0) == [("transpose",)]


def test_materialized_on_cpu_is_the_identity_behind_a_fusion_boundary():
    """`materialized_on_cpu` returns its input bit for bit (a NaN first element, the other branch,
    and empty arrays included), as one conditional in the compiled CPU program and as nothing on
    GPUs; conv2d's gradients and `cotangent_materialized` (on each ResBlock's output, see
    tests/model/test_cpu_conv.py) materialise their cotangents that way (config c's training step:
    4.65 -> 4.32 s)."""
    x = jnp.asarray(RNG.normal(size=(2, 4, 8, 3)), jnp.float32)
    ident = jax.jit(cpu_conv.materialized_on_cpu)
    np.testing.assert_array_equal(np.asarray(ident(x)), np.asarray(x))
    nan_first = x.at[0, 0, 0, 0].set(jnp.nan)
    np.testing.assert_array_equal(np.asarray(ident(nan_first)), np.asarray(nan_first))
    assert ident(jnp.zeros((0, 3))).shape == (0, 3)
    two_readers = jax.jit(lambda a: (lambda m: (m.sum(), m * 2.0))(cpu_conv.materialized_on_cpu(a * a + a)))
    assert two_readers.lower(x).compile().as_text().count(" conditional(") == 1
    assert "compare" not in two_readers.trace(x).lower(lowering_platforms=("cuda",)).as_text()  # no runtime predicate

    xc = jnp.asarray(RNG.normal(size=(1, 8, 256, 32)), jnp.float32)  # the tap-matmul kernel gradient
    kc = jnp.asarray(RNG.normal(size=(3, 3, 32, 32)), jnp.float32)
    conv_grads = jax.jit(lambda x, k, dy: jax.vjp(lambda a, b: cpu_conv.conv2d(a, b, None, True), x, k)[1](dy))
    assert " conditional(" in conv_grads.lower(xc, kc, xc).compile().as_text()  # dy, once for dx and the kernel gradient
    ident_vjp = jax.jit(lambda a, g: jax.vjp(cpu_conv.cotangent_materialized, a)[1](g)[0])
    np.testing.assert_array_equal(np.asarray(ident_vjp(x, x * 3.0)), np.asarray(x * 3.0))  # the identity, both ways
    assert ident_vjp.lower(x, x).compile().as_text().count(" conditional(") == 1


def test_kernel_gradient_by_taps_matches_xla():
    """`_kernel_grad_by_taps` is XLA's kernel gradient, for a non-square kernel and asymmetric
    padding too."""
    x = jnp.asarray(RNG.normal(size=(2, 5, 7, 4)), jnp.float32)
    for kh, kw, padding in ((3, 3, ((1, 1), (0, 0))), (3, 5, ((1, 1), (2, 2))), (1, 3, ((0, 0), (1, 1)))):
        k = jnp.asarray(RNG.normal(size=(kh, kw, 4, 6)), jnp.float32)
        out_w = 7 + sum(padding[1]) - kw + 1
        dy = jnp.asarray(RNG.normal(size=(2, 5, out_w, 6)), jnp.float32)
        got = cpu_conv._kernel_grad_by_taps(x, dy, k, padding)
        want = cpu_conv._kernel_grad_by_xla(x, dy, k, padding)
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5 * float(np.abs(want).max()))


@pytest.mark.parametrize("m, tol", [(2, 2e-6), (4, 2e-5)])
def test_winograd_conv3x3_is_the_valid_correlation(m, tol):
    """Winograd F(m, 3) gives lax's 'valid' 3x3 correlation of the padded image, and refuses
    sizes its tiles do not divide."""
    xp = jnp.asarray(RNG.normal(size=(2, 8 + 2, 12 + 2, 5)), jnp.float32)
    k = jnp.asarray(RNG.normal(size=(3, 3, 5, 7)), jnp.float32)
    want = np.asarray(jax.lax.conv_general_dilated(xp, k, (1, 1), "VALID", dimension_numbers=_DN))
    got = np.asarray(jax.jit(winograd.winograd_conv3x3, static_argnums=2)(xp, k, m))
    np.testing.assert_allclose(got, want, rtol=0, atol=tol * np.abs(want).max())
    with pytest.raises(ValueError, match="divisible"):
        winograd.winograd_conv3x3(jnp.zeros((1, 8 + 2, 10 + 2, 5)), k, 4)


@pytest.mark.parametrize("circular", [True, False])
def test_winograd_is_chosen_by_shape_and_keeps_conv2d_and_its_gradients(circular):
    """conv2d takes Winograd F(4, 3) on CPU for float32 convs with 128+ channels on 4,096+
    pixels (and divisible sizes), differentiated or not, for the forward and both gradients,
    and XLA's conv elsewhere (bfloat16 included); the result and both gradients stay those of
    the plain conv, with circular and with zero padding along the width."""
    tile = cpu_conv.winograd_tile
    assert tile(1, 32, 512, 128, 128) == 4 and tile(1, 16, 256, 256, 256) == 4 and tile(4, 8, 128, 512, 512) == 4
    assert tile(1, 64, 1024, 64, 64) == 0 and tile(1, 8, 128, 512, 512) == 0 and tile(1, 32, 510, 128, 128) == 0

    x = jnp.asarray(RNG.normal(size=(1, 8, 512, 128)), jnp.float32)
    k = jnp.asarray(RNG.normal(size=(3, 3, 128, 128)) / 30, jnp.float32)
    dy = jnp.asarray(RNG.normal(size=(1, 8, 512, 128)), jnp.float32)

    def plain(x, k):
        return plain_conv(x, k, circular)

    forward = jax.jit(lambda x, k: cpu_conv.conv2d(x, k, None, circular))
    assert "convolution" not in forward.lower(x, k).as_text()  # Winograd on CPU
    assert "convolution" in forward.lower(x.astype(jnp.bfloat16), k.astype(jnp.bfloat16)).as_text()
    want = np.asarray(plain(x, k))
    np.testing.assert_allclose(np.asarray(forward(x, k)), want, rtol=0, atol=2e-5 * np.abs(want).max())
    primal, vjp = jax.vjp(lambda a, b: cpu_conv.conv2d(a, b, None, circular), x, k)
    np.testing.assert_array_equal(np.asarray(primal), np.asarray(forward(x, k)))  # training: the same Winograd forward
    grads = jax.jit(lambda x, k, dy: jax.vjp(lambda a, b: cpu_conv.conv2d(a, b, None, circular), x, k)[1](dy))
    assert "convolution" not in grads.lower(x, k, dy).as_text()  # Winograd input and kernel gradients
    ours = grads(x, k, dy)
    for got, ref in zip(ours, jax.vjp(plain, x, k)[1](dy)):
        ref = np.asarray(ref)
        np.testing.assert_allclose(np.asarray(got), ref, rtol=0, atol=2e-5 * np.abs(ref).max())  # F(4, 3) rounding



def test_winograd_kernel_planes_are_g_k_gt():
    """The F(4, 3) planes are G k G^T per (C, O) pair, in row-major (r, q) plane order; a
    conv with them given is the conv that transforms the kernel itself."""
    k = RNG.normal(size=(3, 3, 5, 7))
    g = winograd._WINOGRAD[4][1]
    want = np.einsum("ri,ijco,qj->rqco", g, k, g).reshape(36, 5, 7)
    got = np.asarray(winograd.winograd_kernel_planes(jnp.asarray(k, jnp.float32), 4))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-6 * np.abs(want).max())
    xp = jnp.asarray(RNG.normal(size=(2, 8 + 2, 12 + 2, 5)), jnp.float32)
    kf = jnp.asarray(k, jnp.float32)
    with_planes = winograd.winograd_conv3x3(xp, None, 4, planes=winograd.winograd_kernel_planes(kf, 4))
    np.testing.assert_allclose(np.asarray(with_planes), np.asarray(winograd.winograd_conv3x3(xp, kf, 4)), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="planes"):
        winograd.winograd_conv3x3(xp, None, 4, planes=jnp.zeros((36, 4, 7)))
    with pytest.raises(ValueError, match="3x3"):
        winograd.winograd_kernel_planes(jnp.zeros((1, 1, 5, 7)), 4)


def test_winograd_planes_tree_mirrors_the_wide_3x3_kernels():
    """The planes collection has a (36, C, O) leaf for exactly the 3x3 kernels with 128+
    channels on both sides, at their module paths; in_conv, narrow, 1x1 and dense layers get none."""
    w = {"in_conv": {"kernel": jnp.zeros((3, 3, 130, 128)), "bias": jnp.zeros(128)},
         "down_1": {"res_0": {"conv1": {"kernel": jnp.ones((3, 3, 128, 256)), "bias": jnp.zeros(256)},
                              "conv2": {"kernel": jnp.zeros((3, 3, 64, 256)), "bias": jnp.zeros(256)},
                              "skip": {"kernel": jnp.zeros((1, 1, 128, 256)), "bias": jnp.zeros(256)},
                              "adagn": {"kernel": jnp.zeros((512, 512)), "bias": jnp.zeros(512)}}}}
    tree = cpu_conv.winograd_planes_tree(w)
    assert jax.tree_util.tree_structure(tree) == jax.tree_util.tree_structure({"down_1": {"res_0": {"conv1": {"planes": 0}}}})
    planes = np.asarray(tree["down_1"]["res_0"]["conv1"]["planes"])
    assert planes.shape == (36, 128, 256)
    np.testing.assert_allclose(planes, np.asarray(winograd.winograd_kernel_planes(jnp.ones((3, 3, 128, 256)), 4)))
    assert cpu_conv.winograd_planes_tree(w, min_channels=512) == {}


def test_conv2d_with_ready_planes_takes_winograd_on_smaller_images():
    """With the planes given, conv2d takes Winograd on 1,024+ pixels (without them, 4,096+),
    equals the plain conv, keeps XLA's conv for bfloat16 and refuses planes of another kernel."""
    tile = cpu_conv.winograd_tile
    assert tile(1, 8, 128, 512, 512, planes_ready=True) == 4 and tile(1, 8, 128, 512, 512) == 0
    assert tile(1, 8, 64, 512, 512, planes_ready=True) == 0 and tile(1, 8, 128, 64, 64, planes_ready=True) == 0
    x = jnp.asarray(RNG.normal(size=(1, 8, 128, 128)), jnp.float32)
    k = jnp.asarray(RNG.normal(size=(3, 3, 128, 128)) / 30, jnp.float32)
    planes = winograd.winograd_kernel_planes(k, 4)
    with_planes = jax.jit(lambda x, k, p: cpu_conv.conv2d(x, k, None, True, planes=p))
    assert "convolution" not in with_planes.lower(x, k, planes).as_text()
    assert "convolution" in jax.jit(lambda x, k: cpu_conv.conv2d(x, k, None, True)).lower(x, k).as_text()
    want = np_conv(np.asarray(x, np.float64), np.asarray(k, np.float64), 0.0, True)
    np.testing.assert_allclose(np.asarray(with_planes(x, k, planes)), want, rtol=0, atol=2e-5 * np.abs(want).max())
    bf16 = jax.jit(lambda x, k, p: cpu_conv.conv2d(x, k, None, True, planes=p))
    assert "convolution" in bf16.lower(x.astype(jnp.bfloat16), k.astype(jnp.bfloat16), planes).as_text()
    with pytest.raises(ValueError, match="do not belong"):
        cpu_conv.conv2d(x, k, None, True, planes=planes[:, :64])


# --------------------------------------------------------------------------- the "xla" switch
def test_conv2d_xla_kernels_are_the_plain_lax_conv():
    """``kernels="xla"``: every kernel size (1x1 included) is XLA's conv, with plain autodiff (no
    Winograd, no tap matmuls, no materialised dy) and ready planes ignored; the values are the
    "auto" ones up to float32 rounding; other values are refused."""
    x = jnp.asarray(RNG.normal(size=(1, 8, 512, 128)), jnp.float32)
    k = jnp.asarray(RNG.normal(size=(3, 3, 128, 128)) / 30, jnp.float32)
    planes = winograd.winograd_kernel_planes(k, 4)

    def forward_and_grads(kernels):
        """x, k -> (conv2d(x, k), its input gradient, its kernel gradient), dy = x."""
        def run(x, k):
            y, vjp = jax.vjp(lambda a, b: cpu_conv.conv2d(a, b, None, True, kernels=kernels), x, k)
            return (y, *vjp(x))
        return jax.jit(run)

    auto, xla = forward_and_grads("auto"), forward_and_grads("xla")
    one = k[1:2, 1:2]
    assert "convolution" not in auto.lower(x, k).as_text()  # Winograd forward and both gradients
    assert "convolution" not in auto.lower(x, one).as_text()  # the 1x1 conv is a matmul
    for kern in (k, one):
        assert "convolution" in xla.lower(x, kern).as_text() and " conditional(" not in xla.lower(x, kern).compile().as_text()
    with_planes = jax.jit(lambda x, k, p: cpu_conv.conv2d(x, k, None, True, planes=p, kernels="xla"))
    assert "convolution" in with_planes.lower(x, k, planes).as_text()
    for kern in (k, one):
        for got, want in zip(xla(x, kern), auto(x, kern)):
            want = np.asarray(want)
            np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=2e-5 * np.abs(want).max())
    np.testing.assert_allclose(np.asarray(with_planes(x, k, planes)), np.asarray(plain_conv(x, k, True)), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="unknown kernels 'cudnn'"):
        cpu_conv.conv2d(x, k, None, True, kernels="cudnn")


# a small network that takes every CPU kernel at batch 4: Winograd kernel gradients at 32 channels
# on 16x256 (16,384 pixels), the Winograd forward and input gradient at 128 channels on 8x128 (4,096)
# (no attention: it has no convs, and compiling it costs seconds)
SWITCH = ModelConfig(base_channels=32, channel_multipliers=(1, 4), num_res_blocks=1, attention_levels=(False, False),
                     num_heads=4, prior="column_fill")  # fmt: skip


def test_xla_switch_gives_the_same_network_and_gradients():
    """``ModelConfig(conv_kernels="xla")`` has the same parameter tree as the default, and the
    same forward output and gradients (weights and input) up to float32 rounding, with none of
    the CPU kernels in its compiled program (the default has its conditionals)."""
    h, w = 16, 256
    nets = {kern: build_unet(dataclasses.replace(SWITCH, conv_kernels=kern), h, w) for kern in ("auto", "xla")}
    weights = init_weights(Config(image=ImageSpec(height=h, width=w), model=SWITCH), jax.random.key(0))
    # perturbed, so that the zero-initialised layers are not: every path shows in the output and gradients
    weights = jax.tree_util.tree_map(lambda p: p + 0.05 * jnp.sin(jnp.arange(p.size, dtype=jnp.float32)).reshape(p.shape),
                                     weights)
    x = jnp.asarray(RNG.normal(size=(4, h, w, SWITCH.input_channels)), jnp.float32)
    lam = jnp.array([-3.0, 0.0, 2.0, 5.0])
    coords = jnp.asarray(RNG.uniform(-1, 1, size=(h, w, 2)), jnp.float32)
    r = jnp.asarray(RNG.normal(size=(4, h, w, SWITCH.data_channels)), jnp.float32)
    out, grads = {}, {}
    for kern, net in nets.items():
        assert jax.tree_util.tree_structure(jax.eval_shape(net.init, jax.random.key(0), x, lam, coords)["params"]) == (
            jax.tree_util.tree_structure(weights))

        def loss(p, x_, net=net):
            y = net.apply({"params": p}, x_, lam, coords)
            return jnp.sum(y * r), y

        step = jax.jit(jax.value_and_grad(loss, argnums=(0, 1), has_aux=True)).lower(weights, x).compile()
        assert (" conditional(" in step.as_text()) == (kern == "auto")
        (_, out[kern]), grads[kern] = step(weights, x)
    want = np.asarray(out["xla"])
    np.testing.assert_allclose(np.asarray(out["auto"]), want, rtol=0, atol=1e-5 * np.abs(want).max())
    leaves = jax.tree_util.tree_leaves_with_path(grads["xla"])
    for (path, want), got in zip(leaves, jax.tree_util.tree_leaves(grads["auto"])):
        want = np.asarray(want)
        np.testing.assert_allclose(np.asarray(got), want, rtol=0, atol=1e-4 * np.abs(want).max(),
                                   err_msg=jax.tree_util.keystr(path))


def test_conv_kernels_config_field():
    """"auto" by default, so a config stored before the field existed (the shipped checkpoints')
    loads with today's kernels; "xla" round-trips; other values are refused."""
    stored = read_meta(default_checkpoint_path(model="regression"))["config"]  # written before conv_kernels existed
    assert "conv_kernels" not in stored["model"]
    assert config_from_dict(stored).model.conv_kernels == "auto"
    cfg = Config(model=dataclasses.replace(SWITCH, conv_kernels="xla"))
    assert config_from_dict(config_to_dict(cfg)) == cfg
    with pytest.raises(ValueError, match="conv_kernels"):
        ModelConfig(conv_kernels="winograd")


def test_no_winograd_planes_are_computed_for_the_xla_switch():
    import dataclasses

    from helpers import micro_config
    from lidarup_jax.model.denoiser import init_params, precompute_winograd_planes

    from lidarup_jax.model.config import ModelConfig

    wide = ModelConfig(base_channels=128, channel_multipliers=(1,), num_res_blocks=1, attention_levels=(False,))
    cfg = dataclasses.replace(micro_config("c"), model=wide)
    assert precompute_winograd_planes(init_params(cfg, jax.random.key(0)))  # 128-channel 3x3 convs: planes
    xla = dataclasses.replace(cfg, model=dataclasses.replace(wide, conv_kernels="xla"))
    assert precompute_winograd_planes(init_params(xla, jax.random.key(0))) == {}

"""The U-Net's building blocks against direct numpy transcriptions of SPEC.md (its convolution
kernels: tests/model/test_cpu_conv.py)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax.model import cpu_conv, unet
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
    direct = cpu_conv.conv2d(inp, p["kernel"], p["bias"], True)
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


def test_res_block_materialises_its_cotangents_unless_xla_kernels():
    """A ResBlock's input gradient materialises the block's output cotangent and both convs' dy
    (`cpu_conv.materialized_on_cpu`: one conditional each in the compiled CPU program); with
    ``conv_kernels="xla"`` none, and the same gradient up to float32 rounding."""
    x = jnp.asarray(RNG.normal(size=(1, 8, 256, 32)), jnp.float32)  # the tap-matmul kernel gradient
    temb = jnp.zeros((1, MICRO.time_embedding_channels))
    grads = {}
    for kernels, conditionals in (("auto", 3), ("xla", 0)):
        block = unet.ResBlock(32, dataclasses.replace(MICRO, conv_kernels=kernels))
        v = block.init(jax.random.key(0), x, temb)
        grad_in = jax.jit(lambda v, h, block=block: jax.grad(lambda h: jnp.sum(block.apply(v, h, temb) ** 2))(h))
        compiled = grad_in.lower(v, x).compile()
        assert compiled.as_text().count(" conditional(") == conditionals, kernels
        grads[kernels] = np.asarray(compiled(v, x))
    np.testing.assert_allclose(grads["auto"], grads["xla"], rtol=0, atol=1e-5 * np.abs(grads["xla"]).max())

"""init_params / denoise: parameter count, init rules, shapes, invariances, errors."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax.model.config import Config, ImageSpec, ModelConfig, load_config
from lidarup_jax.model.denoiser import (
    build_unet,
    denoise,
    denoise_cached,
    init_params,
    precompute_coord_term,
    precompute_winograd_planes,
    weight_shapes,
)
from lidarup_jax.model.params import ModelParams, count_parameters
from lidarup_jax.geometry.projection import ray_angles

from helpers import micro_config

SMALL = Config(
    name="small",
    image=ImageSpec(height=16, width=64),
    model=ModelConfig(base_channels=8, channel_multipliers=(1, 2), num_res_blocks=1, attention_levels=(False, True), num_groups=4, num_heads=2),
)
# one level, attention there, a skip conv in up_0 (16 -> 8): every module kind, cheapest compile
ONE_LEVEL = Config(
    name="one-level",
    image=ImageSpec(height=4, width=8),
    model=ModelConfig(base_channels=8, channel_multipliers=(2,), num_res_blocks=1, attention_levels=(True,), num_groups=4, num_heads=2),
)


def _perturbed(params: ModelParams) -> ModelParams:
    """Zero-initialised layers made non-zero so every layer shows in the output."""
    return params.replace_weights(
        jax.tree_util.tree_map(lambda w: jnp.asarray(w + 0.03 * np.cos(np.arange(w.size, dtype=np.float32).reshape(w.shape))), params.weights)
    )


@pytest.fixture(scope="module")
def small():
    return init_params(SMALL, jax.random.key(0))


@pytest.fixture(scope="module")
def small_live(small):
    return _perturbed(small)


@pytest.fixture(scope="module")
def jdenoise():
    return jax.jit(denoise)


def _inputs(cfg, batch=2, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(batch, cfg.image.height, cfg.image.width, cfg.model.data_channels)).astype(np.float32)
    return jnp.asarray(x), jnp.asarray(rng.uniform(-10, 10, size=(batch,)).astype(np.float32))


def _leaves(weights):
    return {"/".join(str(getattr(k, "key", k)) for k in path): np.asarray(v) for path, v in jax.tree_util.tree_flatten_with_path(weights)[0]}


def test_config_c_has_r2dm_parameter_count():
    params = init_params(load_config("c"), jax.random.key(0))
    assert count_parameters(params) == 31_099_650
    assert params.coords.shape == (64, 1024, 2)
    np.testing.assert_array_equal(np.asarray(params.coords), ray_angles(params.config.image))
    assert params.weights["in_conv"]["kernel"].shape == (3, 3, 34, 64)
    assert all(v.dtype == jnp.float32 for v in jax.tree_util.tree_leaves(params.weights))


def test_tiny_config_inits():
    cfg = load_config("tiny")
    params = init_params(cfg, jax.random.key(1))
    assert count_parameters(params) > 0
    assert params.config == cfg
    # the image (2) + the column-fill prior (2) + 32 Fourier coordinate features
    assert cfg.model.prior == "column_fill"
    assert params.weights["in_conv"]["kernel"].shape == (3, 3, 36, 16)


def test_init_rules(small):
    leaves = _leaves(small.weights)
    for name, v in leaves.items():
        if any(f"{z}/" in name for z in ("conv2", "out_conv", "out_proj")) or name.endswith("qkv/bias"):
            assert not np.any(v), name
        elif "norm" in name:
            np.testing.assert_array_equal(v, 1.0 if name.endswith("scale") else 0.0, err_msg=name)
        else:
            assert np.std(v) > 0, name
    # PyTorch default bound 1/sqrt(fan_in) for a conv: in_conv fan_in = 9 * (2 + 2 * (4 + 6))
    k = leaves["in_conv/kernel"]
    bound = 1 / np.sqrt(9 * k.shape[2])
    assert np.abs(k).max() <= bound and np.abs(k).max() > 0.9 * bound


def test_init_is_deterministic_per_key(small):
    again = init_params(SMALL, jax.random.key(0))
    other = init_params(SMALL, jax.random.key(1))
    a, b, c = _leaves(small.weights), _leaves(again.weights), _leaves(other.weights)
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert not np.array_equal(a["in_conv/kernel"], c["in_conv/kernel"])
    # legacy uint32 keys work too
    init_params(SMALL, jax.random.PRNGKey(0))


def test_direct_init_matches_module_init_structure():
    """init_params draws leaves directly; the Linen module's own init gives the same tree,
    with the same zero / one leaves."""
    params = init_params(ONE_LEVEL, jax.random.key(0))
    unet = build_unet(ONE_LEVEL.model, 4, 8)
    x, lam = _inputs(ONE_LEVEL, 1)
    v = jax.jit(unet.init)(jax.random.key(0, impl="rbg"), x, lam, params.coords)["params"]
    assert "skip" in v["up_0"]["res_0"] and "attn" in v["down_0"] and "attn" in v["up_0"]
    ours, theirs = _leaves(params.weights), _leaves(v)
    assert ours.keys() == theirs.keys()
    for k in ours:
        assert ours[k].shape == theirs[k].shape, k
        if not np.any(ours[k]):
            assert not np.any(theirs[k]), k
        if np.all(ours[k] == 1):
            assert np.all(theirs[k] == 1), k
    assert jax.tree_util.tree_map(lambda s: s.shape, weight_shapes(ONE_LEVEL)) == jax.tree_util.tree_map(jnp.shape, v)


def test_output_shape_and_zero_at_init(small, jdenoise):
    x, lam = _inputs(SMALL)
    eps = jdenoise(small, x, lam)
    assert eps.shape == x.shape and eps.dtype == jnp.float32
    assert not np.any(np.asarray(eps))  # zero-initialised out_conv


def test_cached_coord_term_equals_denoise(small_live, jdenoise):
    x, lam = _inputs(SMALL)
    eps = jdenoise(small_live, x, lam)
    assert float(jnp.std(eps)) > 0
    term = jax.jit(precompute_coord_term)(small_live)
    assert term.shape == (1, 16, 64, 8)
    eps2 = jax.jit(denoise_cached)(small_live, term, x, lam)
    np.testing.assert_allclose(np.asarray(eps2), np.asarray(eps), atol=1e-6)


# one 128-channel level on 32x32 = 1,024 pixels: Winograd only with the planes transformed beforehand
WIDE = Config(
    name="wide",
    image=ImageSpec(height=32, width=32),
    model=ModelConfig(base_channels=128, channel_multipliers=(1,), num_res_blocks=1, attention_levels=(False,)),
)


def test_winograd_planes_give_the_same_network():
    """`denoise_cached` with the precomputed Winograd planes (what the samplers pass) gives the
    network's output up to float32 rounding, takes Winograd on the wide 3x3 convs (no conv left
    there in the lowered program) and gets no planes in bfloat16 compute."""
    params = _perturbed(init_params(WIDE, jax.random.key(1)))
    planes = jax.jit(precompute_winograd_planes)(params)
    assert sorted(jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(planes)[0]) == [
        f"['{blk}']['res_0']['{conv}']['planes']" for blk in ("down_0", "up_0") for conv in ("conv1", "conv2")]
    x, lam = _inputs(WIDE, batch=1)
    term = precompute_coord_term(params)
    plain = jax.jit(denoise_cached)
    fast = jax.jit(lambda p, t, x, l, w: denoise_cached(p, t, x, l, winograd_planes=w))
    want = np.asarray(plain(params, term, x, lam))
    assert float(np.std(want)) > 0
    np.testing.assert_allclose(np.asarray(fast(params, term, x, lam, planes)), want, rtol=0, atol=3e-5 * np.abs(want).max())
    convs = [fn.lower(*args).as_text().count("stablehlo.convolution") for fn, args in
             ((plain, (params, term, x, lam)), (fast, (params, term, x, lam, planes)))]
    assert convs[0] - convs[1] == 4, convs
    bf16 = dataclasses.replace(WIDE, model=dataclasses.replace(WIDE.model, compute_dtype="bfloat16"))
    assert precompute_winograd_planes(params.replace(config=bf16)) == {}


def test_width_roll_equivariance(small_live, jdenoise):
    """Circular padding everywhere: rolling the image *and* its ray angles by a multiple of the
    total downsampling (2 here) rolls the output. Rolling the image alone is not an
    equivariance (the coordinate features pin the azimuth)."""
    x, lam = _inputs(SMALL)
    shift = 6
    eps = np.asarray(jdenoise(small_live, x, lam))
    rolled = small_live.replace(coords=jnp.roll(small_live.coords, shift, axis=1))
    eps_r = np.asarray(jdenoise(rolled, jnp.roll(x, shift, axis=2), lam))
    np.testing.assert_allclose(eps_r, np.roll(eps, shift, axis=2), atol=1e-5)
    eps_x_only = np.asarray(jdenoise(small_live, jnp.roll(x, shift, axis=2), lam))
    assert np.abs(eps_x_only - np.roll(eps, shift, axis=2)).max() > 1e-3


def test_crop_coords(small_live, jdenoise):
    """Azimuth crops (training) pass their slice of the angle table."""
    x, lam = _inputs(SMALL)
    crop = x[:, :, 16:48]
    eps = jdenoise(small_live, crop, lam, coords=small_live.coords[:, 16:48])
    assert eps.shape == crop.shape


def test_bfloat16_mode_runs(small_live, jdenoise):
    cfg = dataclasses.replace(SMALL, model=dataclasses.replace(SMALL.model, compute_dtype="bfloat16"))
    p16 = ModelParams(weights=small_live.weights, coords=small_live.coords, config=cfg)
    x, lam = _inputs(SMALL)
    eps16 = jax.jit(denoise)(p16, x, lam)
    eps32 = jdenoise(small_live, x, lam)
    assert eps16.dtype == jnp.float32 and eps16.shape == x.shape
    assert np.all(np.isfinite(np.asarray(eps16)))
    assert float(jnp.max(jnp.abs(eps16 - eps32))) < 0.05 * float(jnp.max(jnp.abs(eps32)))


def test_bad_inputs_raise(small):
    x, lam = _inputs(SMALL)
    with pytest.raises(ValueError, match="channels"):
        denoise(small, x[..., :1], lam)
    with pytest.raises(ValueError, match="NHWC"):
        denoise(small, x[0], lam)
    with pytest.raises(ValueError, match="log_snr"):
        denoise(small, x, lam[:1])
    with pytest.raises(ValueError, match="divisible"):
        denoise(small, x[:, :, :63], lam)
    with pytest.raises(ValueError, match="coords"):
        denoise(small, x[:, :, :32], lam)
    with pytest.raises(ValueError, match="coord_term"):
        denoise_cached(small, jnp.zeros((1, 8, 8, 8)), x, lam)
    with pytest.raises(ValueError, match="Config"):
        init_params(SMALL.model, jax.random.key(0))


def test_residual_model_takes_the_prior_as_extra_input_channels():
    import dataclasses

    from lidarup_jax.model.denoiser import denoise

    cfg = micro_config("c")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, prior="column_fill"))
    params = init_params(cfg, jax.random.key(0))
    params = params.replace(weights=jax.tree_util.tree_map(lambda w: w + 0.01, params.weights))
    kernel = params.weights["in_conv"]["kernel"]
    plain = init_params(micro_config("c"), jax.random.key(0)).weights["in_conv"]["kernel"]
    assert kernel.shape[2] == plain.shape[2] + 2  # image (2) + prior (2) + coordinate features
    x = jnp.zeros((1, 16, 64, 2))
    a = denoise(params, x, 0.0, prior=jnp.zeros_like(x))
    b = denoise(params, x, 0.0, prior=jnp.full_like(x, 0.5))
    assert a.shape == (1, 16, 64, 2) and not np.allclose(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="pass prior="):
        denoise(params, x, 0.0)
    with pytest.raises(ValueError, match="prior must have"):
        denoise(params, x, 0.0, prior=jnp.zeros((1, 16, 64, 1)))
    with pytest.raises(ValueError, match="prior='none'"):
        denoise(init_params(micro_config("c"), jax.random.key(0)), x, 0.0, prior=x)

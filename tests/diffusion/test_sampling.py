"""upsample / inpaint / repaint: known pixels kept exactly, one trace, clear errors."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax.diffusion import sampling
from lidarup_jax.model.denoiser import init_params

from helpers import micro_config


def _sparse(batch, rows=4, width=64, seed=0):
    rng = np.random.default_rng(seed)
    img = rng.uniform(-1, 1, (batch, rows, width, 2)).astype(np.float32)
    img[:, :, :5] = -1.0  # invalid pixels
    return img


def test_upsample_keeps_known_rows_bit_for_bit(micro_params):
    sparse = _sparse(2)
    out = np.asarray(sampling.upsample(micro_params, sparse, steps=3))
    assert out.shape == (2, 16, 64, 2) and out.dtype == np.float32
    np.testing.assert_array_equal(out[:, ::4], sparse)
    assert np.all(np.isfinite(out))
    # generated rows are in range (x0 is clamped; final noise is tiny) and not the known value
    gen = out[:, 1::4]
    assert np.abs(gen).max() < 1.05
    single = np.asarray(sampling.upsample(micro_params, sparse[0], steps=3))
    assert single.shape == (16, 64, 2)
    np.testing.assert_array_equal(single[::4], sparse[0])


def test_upsample_ratio_from_shape_and_explicit(micro_params):
    sparse2 = _sparse(1, rows=8)
    out = np.asarray(sampling.upsample(micro_params, sparse2, steps=2, ratio=2))
    np.testing.assert_array_equal(out[:, ::2], sparse2)
    with pytest.raises(ValueError, match="cannot fill"):
        sampling.upsample(micro_params, sparse2, steps=2, ratio=4)


def test_keys_are_explicit_and_deterministic(micro_params):
    sparse = _sparse(1)
    a = sampling.upsample(micro_params, sparse, steps=2, key=jax.random.key(1))
    b = sampling.upsample(micro_params, sparse, steps=2, key=jax.random.key(1))
    c = sampling.upsample(micro_params, sparse, steps=2, key=jax.random.key(2))
    d = sampling.upsample(micro_params, sparse, steps=2)  # documented default key
    e = sampling.upsample(micro_params, sparse, steps=2, key=jax.random.key(sampling.DEFAULT_KEY_SEED))
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.array_equal(np.asarray(a), np.asarray(c))
    np.testing.assert_array_equal(np.asarray(d), np.asarray(e))


def test_no_retrace_on_second_call(micro_params):
    sparse = _sparse(3)
    sampling.sample_inpaint.clear_cache()
    sampling.upsample(micro_params, sparse, steps=2, key=jax.random.key(0))
    sampling.upsample(micro_params, sparse + 0.0, steps=2, key=jax.random.key(5))
    assert sampling.sample_inpaint._cache_size() == 1


def test_traced_once_with_chex(micro_params):
    traced = jax.jit(chex.assert_max_traces(sampling.sample_inpaint.__wrapped__, n=1), static_argnames=("steps",))
    dense = jnp.zeros((1, 16, 64, 2))
    mask = jnp.ones((1, 16, 64))
    traced(micro_params, dense, mask, sampling.per_sample_keys(jax.random.key(0), 1), steps=2)
    traced(micro_params, dense + 0.5, mask, sampling.per_sample_keys(jax.random.key(1), 1), steps=2)


def test_inpaint_arbitrary_mask(micro_params):
    rng = np.random.default_rng(3)
    image = rng.uniform(-1, 1, (16, 64, 2)).astype(np.float32)
    mask = (rng.uniform(size=(16, 64)) < 0.3).astype(np.float32)
    out = np.asarray(sampling.inpaint(micro_params, image, mask, steps=2))
    keep = mask == 0
    np.testing.assert_array_equal(out[keep], image[keep])
    assert not np.allclose(out[~keep], image[~keep])


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.zeros((4, 64)), "expected shape"),
        (np.zeros((1, 4, 64, 3)), "channels"),
        (np.zeros((1, 4, 32, 2)), "width"),
        (np.full((1, 4, 64, 2), np.nan), "NaN"),
        (np.full((1, 4, 64, 2), 5.0), "normalised"),
        (np.zeros((1, 3, 64, 2)), "rows"),
    ],
)
def test_bad_inputs_get_clear_errors(micro_params, bad, match):
    with pytest.raises(ValueError, match=match):
        sampling.upsample(micro_params, bad.astype(np.float32), steps=2)


def test_bad_steps(micro_params):
    for steps in (0, -1, 2.5):
        with pytest.raises(ValueError, match="steps"):
            sampling.upsample(micro_params, _sparse(1), steps=steps)


def test_repaint_schedule_counts():
    t_from, t_to = sampling.repaint_schedule(32, 10, 1)
    assert int(np.sum(t_to < t_from)) == 311  # network evaluations
    assert t_from[0] == 1.0 and t_to[-1] == 0.0
    t_from, t_to = sampling.repaint_schedule(8, 1, 1)
    assert int(np.sum(t_to < t_from)) == 8 and np.all(t_to < t_from)


def test_repaint_keeps_known_rows():
    params = init_params(micro_config("r2dm"), jax.random.key(0))
    sparse = _sparse(1)
    out = np.asarray(sampling.repaint(params, sparse, steps=3, resamples=2))
    np.testing.assert_array_equal(out[:, ::4], sparse)
    assert np.all(np.isfinite(out))


def test_results_do_not_depend_on_batching(micro_params):
    sparse = _sparse(3, seed=4)
    key = jax.random.key(9)
    full = np.asarray(sampling.upsample(micro_params, sparse, steps=2, key=key))
    keys = sampling.per_sample_keys(key, 3)
    one = np.asarray(sampling.upsample(micro_params, sparse[2:3], steps=2, key=keys[2:3]))
    np.testing.assert_allclose(one[0], full[2], atol=1e-5)
    legacy = np.asarray(sampling.upsample(micro_params, sparse, steps=2, key=jax.random.key_data(key)))
    np.testing.assert_array_equal(legacy, full)


def test_samples_and_uncertainty_filter(micro_params):
    sparse = _sparse(2, seed=5)
    samples = sampling.upsample_samples(micro_params, sparse, steps=2, num_samples=3)
    assert samples.shape == (3, 2, 16, 64, 2)
    np.testing.assert_array_equal(np.asarray(samples[:, :, ::4]), np.broadcast_to(sparse, (3,) + sparse.shape))
    assert not np.allclose(np.asarray(samples[0]), np.asarray(samples[1]))
    summary = sampling.summarize_samples(samples, micro_params.config.image)
    std = np.asarray(summary["depth_std_m"])
    assert np.all(std[:, ::4] == 0) and std.max() > 0
    filtered, dropped = sampling.filter_uncertain(summary["mean"], summary["depth_std_m"], max_std_m=float(np.median(std[std > 0])), max_relative_std=None)
    dropped = np.asarray(dropped)
    assert 0 < dropped.mean() < 1 and not dropped[:, ::4].any()
    assert np.all(np.asarray(filtered)[dropped] == -1.0)


@pytest.fixture(scope="module")
def residual_params():
    import dataclasses

    cfg = micro_config("c")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, prior="column_fill"))
    params = init_params(cfg, jax.random.key(1))
    return params.replace(weights=jax.tree_util.tree_map(lambda w: w + 0.01 * jnp.sin(jnp.arange(w.size).reshape(w.shape)), params.weights))


def test_residual_model_keeps_known_rows_stays_in_range_and_is_batch_independent(residual_params):
    sparse = _sparse(2)
    sparse[:, :, 5:] = np.clip(sparse[:, :, 5:], -0.9, 0.9)
    out = np.asarray(sampling.upsample(residual_params, sparse, steps=4))
    np.testing.assert_array_equal(out[:, ::4], sparse)
    assert np.all(np.isfinite(out)) and np.abs(out).max() <= 1.0
    again = np.asarray(sampling.upsample(residual_params, sparse, steps=4))
    np.testing.assert_array_equal(out, again)
    one = np.asarray(sampling.upsample(residual_params, sparse[1:], steps=4, key=jax.random.fold_in(jax.random.key(0), 1)[None]))
    np.testing.assert_allclose(one[0], out[1], atol=1e-5)


@pytest.mark.parametrize("prediction", ["eps", "v"])
@pytest.mark.parametrize("prior", ["none", "column_fill"])
def test_a_perfect_denoiser_reconstructs_the_target(monkeypatch, prediction, prior):
    """With a denoiser that knows the clean image (a point-mass data distribution), the
    8-step sampler must return it: checks the loop, the parameterisation and the residual."""
    import dataclasses

    from lidarup_jax.diffusion import schedule as diffusion
    from lidarup_jax.model.config import DiffusionConfig
    from lidarup_jax.diffusion.prior import column_fill

    cfg = micro_config("c")
    cfg = dataclasses.replace(
        cfg, name=f"oracle-{prediction}-{prior}", model=dataclasses.replace(cfg.model, prior=prior),
        diffusion=DiffusionConfig(prediction=prediction),
    )
    params = init_params(cfg, jax.random.key(0))
    rng = np.random.default_rng(5)
    gt = rng.uniform(-0.8, 0.8, (2, 16, 64, 2)).astype(np.float32)
    mask = np.broadcast_to((np.arange(16) % 4 != 0)[None, :, None], (2, 16, 64)).astype(np.float32)
    clean = gt - np.asarray(column_fill(gt, mask, cfg.image)) if prior == "column_fill" else gt

    def oracle(params_, coord_term, x, log_snr, *, prior=None, winograd_planes=None):
        alpha, sigma = diffusion.alpha_sigma(log_snr)
        a, s = diffusion.expand_to(alpha, x), diffusion.expand_to(sigma, x)
        eps = (x - a * clean) / s
        return eps if prediction == "eps" else a * eps - s * clean

    monkeypatch.setattr(sampling, "denoise_cached", oracle)
    out = np.asarray(sampling.sample_inpaint(params, jnp.asarray(gt), jnp.asarray(mask), sampling.per_sample_keys(None, 2), steps=8))
    np.testing.assert_allclose(out, gt, atol=3e-3)


# --------------------------------------------------------------------------------------------
# The noise seam, trajectories and the final clamp
# --------------------------------------------------------------------------------------------


def _key_draws(keys, counters, shape):
    """(len(counters), B, *shape): the documented default draws normal(fold_in(keys[b], c))."""
    return jnp.stack([jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, c), shape))(keys) for c in counters])


def test_noises_replace_the_key_draws_in_the_documented_order(micro_params):
    dense, mask, _, _ = sampling._dense_from_sparse(micro_params, _sparse(2, seed=7), None)
    keys = sampling.per_sample_keys(jax.random.key(3), 2)
    want = sampling.sample_inpaint(micro_params, dense, mask, keys, steps=3)
    noises = _key_draws(keys, range(4), dense.shape[1:])  # [initial, step 0, step 1, step 2]
    got = sampling.sample_inpaint(micro_params, dense, mask, None, steps=3, noises=noises)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=1e-6)  # XLA fuses differently: ulps
    other = sampling.sample_inpaint(micro_params, dense, mask, None, steps=3, noises=noises[::-1])
    assert not np.array_equal(np.asarray(other), np.asarray(want))
    with pytest.raises(ValueError, match=r"noises: expected shape \(4, 2, 16, 64, 2\)"):
        sampling.sample_inpaint(micro_params, dense, mask, None, steps=3, noises=noises[:3])


def test_repaint_noises_follow_repaint_draw_index():
    params = init_params(micro_config("r2dm"), jax.random.key(0))
    dense, mask, _, _ = sampling._dense_from_sparse(params, _sparse(1, seed=8), None)
    keys = sampling.per_sample_keys(jax.random.key(4), 1)
    want = sampling.sample_repaint(params, dense, mask, keys, steps=3, resamples=2, jump=1)
    # the default: transition c (1-based) draws fold_in(key, 2c) for its step, 2c + 1 for the known part
    step_index, known_index = sampling.repaint_draw_index(3, 2, 1)
    assert 1 + len(step_index) + int(np.sum(known_index >= 0)) == 13  # 1 + 2 x 5 reverse + 2 forward
    noises = np.zeros((13,) + dense.shape, np.float32)
    noises[0] = _key_draws(keys, [0], dense.shape[1:])[0]
    for c, (i, j) in enumerate(zip(step_index, known_index), start=1):
        noises[i] = _key_draws(keys, [2 * c], dense.shape[1:])[0]
        if j >= 0:
            noises[j] = _key_draws(keys, [2 * c + 1], dense.shape[1:])[0]
    got = sampling.sample_repaint(params, dense, mask, None, steps=3, resamples=2, jump=1, noises=jnp.asarray(noises))
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="noises: expected shape"):
        sampling.sample_repaint(params, dense, mask, None, steps=3, resamples=2, jump=1, noises=jnp.asarray(noises[1:]))


def test_trajectory_is_off_by_default_and_ends_at_the_sample(micro_params):
    import dataclasses

    from lidarup_jax.model.config import DiffusionConfig

    cfg = dataclasses.replace(micro_params.config, diffusion=DiffusionConfig(clamp_output=False))
    params = micro_params.replace(config=cfg)
    dense, mask, _, _ = sampling._dense_from_sparse(params, _sparse(1), None)
    keys = sampling.per_sample_keys(None, 1)
    plain = sampling.sample_inpaint(params, dense, mask, keys, steps=3)
    out, traj = sampling.sample_inpaint(params, dense, mask, keys, steps=3, return_trajectory=True)
    assert isinstance(plain, jax.Array) and traj.shape == (3,) + dense.shape
    np.testing.assert_array_equal(np.asarray(out), np.asarray(plain))
    np.testing.assert_array_equal(np.asarray(traj[-1]), np.asarray(out))
    np.testing.assert_array_equal(np.asarray(traj[:, :, ::4]), np.broadcast_to(np.asarray(dense[:, ::4]), (3, 1, 4, 64, 2)))
    assert not np.allclose(np.asarray(traj[0]), np.asarray(traj[1]))


def _oracle_at_the_bounds(monkeypatch, name, unconditional=False):
    """A model whose denoiser knows a clean image at exactly +-1, so that the last step's
    noise pushes about half the generated pixels out of [-1, 1]."""
    import dataclasses

    from lidarup_jax.diffusion import schedule as diffusion

    cfg = micro_config("r2dm" if unconditional else "c")
    params = init_params(dataclasses.replace(cfg, name=name), jax.random.key(0))
    clean = jnp.asarray(np.where(np.random.default_rng(1).uniform(size=(1, 16, 64, 2)) < 0.5, -1.0, 1.0), jnp.float32)

    def oracle(params_, coord_term, x, log_snr, *, prior=None, winograd_planes=None):
        alpha, sigma = diffusion.alpha_sigma(log_snr)
        return (x - diffusion.expand_to(alpha, x) * clean) / diffusion.expand_to(sigma, x)

    monkeypatch.setattr(sampling, "denoise_cached", oracle)
    return params


@pytest.mark.parametrize("clamp", [True, False])
def test_final_clamp_keeps_known_pixels(monkeypatch, clamp):
    import dataclasses

    params = _oracle_at_the_bounds(monkeypatch, f"oracle-bounds-{clamp}")
    params = params.replace(config=dataclasses.replace(params.config, diffusion=dataclasses.replace(params.config.diffusion, clamp_output=clamp)))
    mask = jnp.asarray(np.broadcast_to((np.arange(16) % 4 != 0)[None, :, None], (1, 16, 64)), jnp.float32)
    x_known = jnp.full((1, 16, 64, 2), 1.5)  # out of range on purpose: the clamp must not touch it
    out = np.asarray(sampling.sample_inpaint(params, x_known, mask, sampling.per_sample_keys(None, 1), steps=4))
    np.testing.assert_array_equal(out[:, ::4], 1.5)
    gen = out[:, np.arange(16) % 4 != 0]
    assert np.abs(gen).max() <= 1.0 if clamp else np.abs(gen).max() > 1.0
    np.testing.assert_allclose(np.abs(gen), 1.0, atol=3e-3)


@pytest.mark.parametrize("clamp", [True, False])
def test_repaint_final_clamp_and_r2dm_known_pixels(monkeypatch, clamp):
    import dataclasses

    params = _oracle_at_the_bounds(monkeypatch, f"oracle-bounds-repaint-{clamp}", unconditional=True)
    params = params.replace(config=dataclasses.replace(params.config, diffusion=dataclasses.replace(params.config.diffusion, clamp_output=clamp)))
    sparse = _sparse(1, seed=2)
    dense, mask, _, _ = sampling._dense_from_sparse(params, sparse, None)
    keys = sampling.per_sample_keys(None, 1)
    exact = np.asarray(sampling.sample_repaint(params, dense, mask, keys, steps=3, resamples=2, jump=1))
    r2dm = np.asarray(sampling.sample_repaint(params, dense, mask, keys, steps=3, resamples=2, jump=1, exact_known=False))
    np.testing.assert_array_equal(exact[:, ::4], sparse)  # the default: known rows exactly
    np.testing.assert_array_equal(exact[:, 1::4], r2dm[:, 1::4])
    off = np.abs(r2dm[:, ::4] - sparse).max()  # R2DM: noised to lambda = 15, sigma ~ 5.5e-4
    assert 1e-4 < off < 5e-3
    gen = exact[:, np.arange(16) % 4 != 0]
    assert np.abs(gen).max() <= 1.0 if clamp else np.abs(gen).max() > 1.0


def test_samplers_transform_the_wide_kernels_once_outside_the_loop():
    """Both samplers hand the precomputed Winograd planes (`precompute_winograd_planes`) to every
    network call: a one-level 128-channel model on 32x32 (1,024 pixels, Winograd only with the
    planes ready) keeps no 3x3 conv of its residual blocks in the compiled program, only
    in_conv's two and out_conv's (`tests/model/test_model.py` checks the network's values)."""
    from lidarup_jax.model.config import Config, ImageSpec, ModelConfig

    cfg = Config(name="wide", image=ImageSpec(height=32, width=32),
                 model=ModelConfig(base_channels=128, channel_multipliers=(1,), num_res_blocks=1, attention_levels=(False,)))
    params = init_params(cfg, jax.random.key(2))
    dense = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (1, 32, 32, 2)), jnp.float32)
    mask = jnp.asarray(np.arange(32) % 4 != 0, jnp.float32)[None, :, None] * jnp.ones((1, 32, 32))
    keys = sampling.per_sample_keys(None, 1)
    inpaint = jax.jit(lambda p, d, m, k: sampling.sample_inpaint(p, d, m, k, steps=2))
    repaint = jax.jit(lambda p, d, m, k: sampling.sample_repaint(p, d, m, k, steps=2, resamples=2, jump=1))
    for run in (inpaint, repaint):
        hlo = run.lower(params, dense, mask, keys).compile().as_text()
        assert hlo.count(" convolution(") == 3, hlo.count(" convolution(")
    out = np.asarray(inpaint(params, dense, mask, keys))
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(out[:, ::4], np.asarray(dense)[:, ::4])


@pytest.mark.parametrize("sampler", ["ddim", "ancestral"])
def test_untrained_x0_residual_model_samples_its_prior(sampler):
    """An x0-predicting residual model starts as its prior: its zero-initialised last layer
    outputs a residual of 0 at every step, so the sample is fill up to what the last step to
    log-SNR 15 leaves: sigma(15) ~ 5.5e-4 times its noise (estimate)."""
    import dataclasses

    from lidarup_jax.diffusion.prior import column_fill

    cfg = micro_config("c")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, prior="column_fill"),
                              diffusion=dataclasses.replace(cfg.diffusion, prediction="x0", sampler=sampler))
    params = init_params(cfg, jax.random.key(0))
    dense = jax.random.uniform(jax.random.key(4), (2, 16, 64, 2), minval=-0.5, maxval=0.9)
    mask = jnp.broadcast_to((jnp.arange(16) % 4 != 0)[None, :, None], (2, 16, 64)).astype(jnp.float32)
    out = sampling.inpaint(params, dense, mask, steps=4, key=jax.random.key(1))
    np.testing.assert_allclose(np.asarray(out), np.asarray(column_fill(dense, mask, cfg.image)), atol=3e-3)
    assert not np.allclose(np.asarray(out), np.asarray(dense), atol=1e-2)  # the generated rows are fill, not the truth

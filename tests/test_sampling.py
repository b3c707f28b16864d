"""upsample / inpaint / repaint: known pixels kept exactly, one trace, clear errors."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax import sampling
from lidarup_jax.model import init_params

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

    from lidarup_jax import diffusion
    from lidarup_jax.config import DiffusionConfig
    from lidarup_jax.prior import column_fill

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

    def oracle(params_, coord_term, x, log_snr, *, prior=None):
        alpha, sigma = diffusion.alpha_sigma(log_snr)
        a, s = diffusion.expand_to(alpha, x), diffusion.expand_to(sigma, x)
        eps = (x - a * clean) / s
        return eps if prediction == "eps" else a * eps - s * clean

    monkeypatch.setattr(sampling, "denoise_cached", oracle)
    out = np.asarray(sampling.sample_inpaint(params, jnp.asarray(gt), jnp.asarray(mask), sampling.per_sample_keys(None, 2), steps=8))
    np.testing.assert_allclose(out, gt, atol=3e-3)

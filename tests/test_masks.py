"""Mask families: shapes, statistics, determinism, jit/vmap."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax import masks
from lidarup_jax.config import MaskConfig, load_config


def test_upsample_mask_keeps_every_kth_row():
    for k in (2, 4, 8):
        m = np.asarray(masks.upsample_mask(64, 16, k))
        kept = np.where(m[:, 0] == 0)[0]
        np.testing.assert_array_equal(kept, np.arange(0, 64, k))
        assert np.all(m == m[:, :1]), "upsampling masks whole rows"
    assert float(masks.upsample_mask(64, 16, 4).mean()) == 0.75  # 16 of 64 rows kept


def test_random_upsample_draws_all_factors():
    keys = jax.random.split(jax.random.key(0), 64)
    ms = jax.vmap(lambda k: masks.random_upsample_mask(k, 64, 8, (2, 4, 8)))(keys)
    fracs = set(np.round(np.asarray(ms.mean(axis=(1, 2))), 4).tolist())
    assert fracs == {0.5, 0.75, 0.875}


def test_simple_lines_statistics():
    keys = jax.random.split(jax.random.key(1), 400)
    ms = jax.vmap(lambda k: masks.simple_lines_mask(k, 64, 32, (0.1, 0.8)))(keys)
    ms = np.asarray(ms)
    assert np.all(ms == ms[:, :, :1]), "simple lines are whole rows"
    # E[p] = 0.45 for p ~ U(0.1, 0.8)
    assert abs(ms.mean() - 0.45) < 0.03
    per = ms.mean(axis=(1, 2))
    assert per.min() > 0.0 and per.max() < 1.0


def test_pepper_statistics():
    keys = jax.random.split(jax.random.key(2), 200)
    ms = np.asarray(jax.vmap(lambda k: masks.pepper_mask(k, 32, 32, (0.1, 0.8)))(keys))
    assert abs(ms.mean() - 0.45) < 0.03
    # not row-structured: rows within one mask differ
    assert np.mean([np.any(m != m[:, :1]) for m in ms]) > 0.99


def test_jitter_lines_are_connected_walks():
    keys = jax.random.split(jax.random.key(3), 100)
    ms = np.asarray(jax.vmap(lambda k: masks.jitter_lines_mask(k, 64, 256))(keys))
    frac = ms.mean()
    assert 0.1 < frac < 0.8
    # Lines drift: some masked row differs across columns (not straight rows).
    assert np.mean([np.any(m != m[:, :1]) for m in ms]) > 0.9
    # Every column of every mask has about the same number of masked pixels as its neighbours
    # (lines are continuous across columns): neighbouring columns differ by few pixels.
    diffs = np.abs(np.diff(ms, axis=2)).sum(axis=1)  # (B, W-1)
    assert np.median(diffs) <= 2


def test_mask_values_are_binary_and_deterministic():
    cfg = load_config("f").masks
    f = jax.jit(masks.sample_masks, static_argnums=(1, 2, 3, 4))
    a = f(jax.random.key(7), cfg, 8, 64, 64)
    b = f(jax.random.key(7), cfg, 8, 64, 64)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert set(np.unique(np.asarray(a)).tolist()) <= {0.0, 1.0}
    assert a.shape == (8, 64, 64) and a.dtype == jnp.float32


def test_per_batch_mixing_uses_one_family():
    cfg = MaskConfig(families=("simple", "upsample"), upsample_factors=(4,), mixing="per_batch")
    for seed in range(6):
        ms = np.asarray(masks.sample_masks(jax.random.key(seed), cfg, 16, 64, 8))
        is_upsample = [np.array_equal(m, np.asarray(masks.upsample_mask(64, 8, 4))) for m in ms]
        assert all(is_upsample) or not any(is_upsample)


def test_unconditional_masks_everything():
    cfg = load_config("r2dm").masks
    assert float(masks.sample_masks(jax.random.key(0), cfg, 2, 8, 8).min()) == 1.0


def test_unknown_family_rejected():
    with pytest.raises(ValueError, match="unknown mask family"):
        MaskConfig(families=("stripes",))

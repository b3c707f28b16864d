"""Sampling keys and the generated mask: the documented derivation, bit for bit."""

import jax
import numpy as np
import pytest

from lidarup_jax import evaluation
from lidarup_jax.diffusion.masks import upsample_mask


def _documented_key(seed, tag, scan, sample):
    """fold_in(fold_in(fold_in(key(seed), tag), scan), sample): the derivation the evaluation
    has always used (its results and the README's numbers depend on it)."""
    key = jax.random.fold_in(jax.random.key(seed), tag)
    return jax.random.fold_in(jax.random.fold_in(key, scan), sample)


@pytest.mark.parametrize("seed, method, tag", [(0, "ours", 1), (7, "ours", 1), (3, "r2dm", 2)])
def test_keys_are_the_documented_fold_in_chain(seed, method, tag):
    scans, k = [0, 1, 5, 1000, 2**31 - 1], 3
    got = jax.random.key_data(evaluation.scan_keys(seed, method, scans, k))
    assert got.shape[:2] == (len(scans), k)
    for b, scan in enumerate(scans):
        for j in range(k):
            want = jax.random.key_data(_documented_key(seed, tag, scan, j))
            np.testing.assert_array_equal(got[b, j], want)
            np.testing.assert_array_equal(jax.random.key_data(evaluation.sample_key(seed, method, scan, j)), want)


def test_keys_reject_a_method_that_is_not_sampled():
    with pytest.raises(ValueError, match="not a sampled method"):
        evaluation.sample_key(0, "bilinear", 0)


@pytest.mark.parametrize("height, ratio", [(16, 4), (12, 3), (8, 1), (7, 2)])
def test_generated_mask_is_the_training_upsample_mask(height, ratio):
    got = evaluation.generated_mask(height, 5, ratio)
    assert got.dtype == bool and got.shape == (height, 5)
    np.testing.assert_array_equal(got, np.asarray(upsample_mask(height, 5, ratio)) > 0.5)
    np.testing.assert_array_equal(got[:, 0], np.arange(height) % ratio != 0)
    with pytest.raises(ValueError, match="generated_mask: ratio must be a positive integer"):
        evaluation.generated_mask(height, 5, 0)

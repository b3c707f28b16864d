"""Shared fixtures: a micro model that compiles and runs in seconds on 2 CPU cores."""

import jax
import pytest

from helpers import micro_config


@pytest.fixture(scope="session")
def micro_params():
    from lidarup_jax.model.denoiser import init_params

    params = init_params(micro_config("c"), jax.random.key(0))
    # Give the zero-initialised output layers weights so samples depend on the network.
    return params.replace(weights=jax.tree_util.tree_map(lambda w: w + 0.01 * jax.numpy.cos(jax.numpy.arange(w.size).reshape(w.shape)), params.weights))

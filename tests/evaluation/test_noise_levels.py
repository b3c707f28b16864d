"""`lidarup_jax.evaluation.noise_levels`: x̂0 error against noise level."""

import dataclasses

import jax
import numpy as np
import pytest

from helpers import micro_config
from lidarup_jax.diffusion.prior import column_fill
from lidarup_jax.evaluation.noise_levels import masked_depth_mae_m, x0_error_by_noise
from lidarup_jax.model.denoiser import init_params


def _x0_model():
    cfg = micro_config("c")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, prior="column_fill"),
                              diffusion=dataclasses.replace(cfg.diffusion, prediction="x0"))  # fmt: skip
    return init_params(cfg, jax.random.key(0))


def _scans(cfg, n=2):
    rng = np.random.default_rng(1)
    depth = rng.uniform(-0.3, 0.9, (n, cfg.image.height, cfg.image.width)).astype(np.float32)
    images = np.stack([depth, np.full_like(depth, 0.1)], axis=-1)
    mask = np.broadcast_to((np.arange(cfg.image.height) % 4 != 0)[None, :, None], images.shape[:3]).astype(np.float32)
    return images, mask


def test_an_untrained_x0_residual_model_scores_its_prior_at_every_noise_level():
    params = _x0_model()
    images, mask = _scans(params.config)
    fill = masked_depth_mae_m(column_fill(images, mask, params.config.image), images, mask, params.config.image)
    errors = x0_error_by_noise(params, images, mask, (-8.0, 0.0, 8.0), jax.random.key(0))
    assert set(errors) == {-8.0, 0.0, 8.0}
    for value in errors.values():
        assert value == pytest.approx(fill, rel=1e-5)


def test_a_model_that_copies_its_input_is_exact_at_low_noise():
    """An eps model whose output is 0 predicts x̂0 = x_t / alpha: near the truth at high log-SNR,
    far from it at low log-SNR."""
    cfg = micro_config("c")
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, prior="column_fill"))
    params = init_params(cfg, jax.random.key(0))
    images, mask = _scans(cfg)
    errors = x0_error_by_noise(params, images, mask, (-4.0, 12.0), jax.random.key(0))
    assert errors[12.0] < 0.2 and errors[-4.0] > 5 * errors[12.0]

"""`lidarup_jax.diffusion.validity` and a diffusion model with a validity channel end to end."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import micro_config
from lidarup_jax.diffusion import sampling, training
from lidarup_jax.diffusion.prior import column_fill
from lidarup_jax.diffusion.validity import add_validity, read_generated, read_validity
from lidarup_jax.model.config import ModelConfig
from lidarup_jax.model.denoiser import init_params
from lidarup_jax.regression import is_regression_model


def _validity_config():
    cfg = micro_config("c")
    return dataclasses.replace(
        cfg,
        model=dataclasses.replace(cfg.model, data_channels=3, prior="column_fill", validity_channel=True),
        diffusion=dataclasses.replace(cfg.diffusion, prediction="x0", sampler="ddim"),
        train=dataclasses.replace(cfg.train, objective="l1_x0", ignore_ray_drop=True),
    )


def _scans(cfg, drop=0.2, seed=0):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(-0.3, 0.9, (2, cfg.image.height, cfg.image.width)).astype(np.float32)
    depth[rng.random(depth.shape) < drop] = -1.0
    images = np.stack([depth, np.where(depth > -1, 0.2, -1.0)], axis=-1).astype(np.float32)
    mask = np.broadcast_to((np.arange(cfg.image.height) % 4 != 0)[None, :, None], images.shape[:3]).astype(np.float32)
    return images, mask


def test_add_and_read_validity():
    img = jnp.array([[[[0.5, 0.1], [-1.0, -1.0]]]])
    v = add_validity(img, micro_config("c").image)
    np.testing.assert_array_equal(v[..., 2], [[[1.0, -1.0]]])
    three = jnp.array([[[[0.5, 0.1, -0.2], [0.3, 0.4, 0.7]]]])
    np.testing.assert_allclose(read_validity(three, "drop"), np.float32([[[[-1.0, -1.0], [0.3, 0.4]]]]), atol=0)
    np.testing.assert_array_equal(read_validity(three, "keep"), three[..., :2])
    with pytest.raises(ValueError, match="reading"):
        read_validity(three, "maybe")


def test_validity_channel_needs_three_channels_and_a_prior():
    with pytest.raises(ValueError, match="validity_channel"):
        ModelConfig(validity_channel=True)
    with pytest.raises(ValueError, match="validity_channel"):
        ModelConfig(validity_channel=True, data_channels=3)


def test_untrained_validity_model_samples_fill_and_reads_both_ways():
    """Zero-initialised: the sample is fill, and fill's own validity (empty where it has no valid
    neighbour) is what "drop" reads; the known rows are the input bit for bit; the model takes and
    returns two-channel images, and is not mistaken for a regression model."""
    cfg = _validity_config()
    params = init_params(cfg, jax.random.key(0))
    assert not is_regression_model(params) and params.config.model.image_channels == 2
    images, mask = _scans(cfg)
    fill = np.asarray(column_fill(images, mask, cfg.image))
    keys = sampling.per_sample_keys(jax.random.key(1), 2)
    drop = np.asarray(sampling.sample_inpaint(params, images, mask, keys, steps=3))
    keep = np.asarray(sampling.sample_inpaint(params, images, mask, keys, steps=3, reading="keep"))
    assert drop.shape == images.shape
    np.testing.assert_allclose(keep, fill, atol=3e-3)
    np.testing.assert_allclose(drop, fill, atol=3e-3)  # fill's empty pixels are its validity -1
    known = mask < 0.5
    np.testing.assert_array_equal(drop[known], images[known])
    out = sampling.inpaint(params, images, mask, steps=2)
    assert out.shape == images.shape


def test_validity_term_trains_toward_the_true_returns():
    """The loss of a validity model adds half the validity error over every generated pixel:
    the untrained model (fill's validity) pays for each pixel fill says has a return where the
    truth has none; the mse objective is refused."""
    cfg = _validity_config()
    params = init_params(cfg, jax.random.key(0))
    images, mask = _scans(cfg, drop=0.3)
    t, noise = jnp.array([0.5, 1.0]), jax.random.normal(jax.random.key(2), images.shape[:3] + (3,))
    loss, aux = training.diffusion_loss(params.weights, params.coords, cfg, images, mask, t, noise)
    plain = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, data_channels=2, validity_channel=False))
    plain_params = init_params(plain, jax.random.key(0))
    surface_loss, _ = training.diffusion_loss(plain_params.weights, plain_params.coords, plain, images, mask, t, noise[..., :2])
    fill = np.asarray(column_fill(images, mask, cfg.image))
    wrong = ((fill[..., 0] > -1.0 + 1e-6) != (images[..., 0] > -1.0 + 1e-6)) & (mask > 0.5)
    expected_v = np.mean(wrong.sum(axis=(1, 2)) / mask.sum(axis=(1, 2)))
    np.testing.assert_allclose(float(loss) - float(surface_loss), expected_v, rtol=1e-4, atol=1e-6)
    assert aux["x0"].shape[-1] == 3
    mse = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, objective="mse"))
    with pytest.raises(ValueError, match="l1_x0"):
        training.diffusion_loss(params.weights, params.coords, mse, images, mask, t, noise)


def test_evaluation_scores_both_readings_of_a_validity_model():
    """``keep_reading`` adds ``ours@N/keep``: for a validity model that differs from the drop
    reading exactly where the model says "no return"."""
    from lidarup_jax.data import sources
    from lidarup_jax.evaluation import EvalSettings, evaluate

    cfg = _validity_config()
    params = init_params(cfg, jax.random.key(0))
    # give the validity output a negative bias: the model then drops every generated pixel
    w = params.weights
    w = {**w, "out_conv": {**w["out_conv"], "bias": w["out_conv"]["bias"].at[2].set(-3.0)}}
    params = params.replace(weights=w)
    src = sources.SyntheticSource(2, seed=3, image_spec=cfg.image)
    settings = EvalSettings(methods=("ours",), steps=(2,), keep_reading=True, point_metrics=False, batch_size=2)
    res = evaluate(src, settings, params=params, progress=False).results["methods"]
    drop, keep = res["ours@2"]["masked"], res["ours@2/keep"]["masked"]
    assert keep["depth_mae_m"] < drop["depth_mae_m"]  # every dropped pixel costs its whole depth


def test_raw_reading_is_both_readings_from_one_chain():
    cfg = _validity_config()
    params = init_params(cfg, jax.random.key(0))
    w = params.weights
    params = params.replace(weights={**w, "out_conv": {**w["out_conv"], "bias": w["out_conv"]["bias"].at[2].set(-0.5)}})
    images, mask = _scans(cfg)
    keys = sampling.per_sample_keys(jax.random.key(1), 2)
    raw = sampling.sample_inpaint(params, images, mask, keys, steps=2, reading="raw")
    assert raw.shape[-1] == 3
    gen = mask[..., None] > 0.5
    for reading in ("drop", "keep"):
        direct = sampling.sample_inpaint(params, images, mask, keys, steps=2, reading=reading)
        np.testing.assert_array_equal(np.asarray(jnp.where(gen, read_validity(raw, reading), images)), np.asarray(direct))
        np.testing.assert_array_equal(np.asarray(read_generated(raw, images, mask > 0.5, reading)), np.asarray(direct))


def test_read_generated_keeps_known_pixels_and_passes_two_channels_through():
    known = jnp.full((1, 2, 3, 2), 0.25)
    raw = jnp.stack([jnp.full((1, 2, 3), 0.5), jnp.full((1, 2, 3), 0.5), jnp.array([[[1.0, -1.0, 1.0]] * 2])], axis=-1)
    generate = jnp.array([[[True, True, False], [False, False, False]]])
    drop = np.asarray(read_generated(raw, known, generate, "drop"))
    np.testing.assert_array_equal(drop[0, 0, :, 0], [0.5, -1.0, 0.25])  # generated: read; known: kept
    np.testing.assert_array_equal(drop[0, 1], np.full((3, 2), 0.25))
    np.testing.assert_array_equal(np.asarray(read_generated(raw, known, generate[..., None], "keep"))[0, 0, :, 0], [0.5, 0.5, 0.25])
    two = raw[..., :2]
    assert read_generated(two, known, generate, "drop") is two  # a model without a validity channel: one reading
    with pytest.raises(ValueError, match="unknown validity reading"):
        read_generated(raw, known, generate, "sometimes")

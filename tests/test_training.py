"""Masked loss, optimiser schedule, EMA and the jitted training step."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax import training
from lidarup_jax.config import TrainConfig

from helpers import micro_config


def _images(batch, seed=0, height=16, width=64):
    rng = np.random.default_rng(seed)
    rows = np.linspace(-0.6, 0.6, height)[None, :, None, None]
    cols = 0.2 * np.sin(np.linspace(0, 2 * np.pi, width))[None, None, :, None]
    base = np.broadcast_to(rows + cols, (batch, height, width, 2)).copy()
    return jnp.asarray(np.clip(base + 0.02 * rng.standard_normal(base.shape), -1, 1), jnp.float32)


def test_loss_has_zero_gradient_on_known_pixels():
    cfg = micro_config("c")
    key = jax.random.key(0)
    eps_hat = jax.random.normal(key, (2, 16, 64, 2))
    noise = jax.random.normal(jax.random.key(1), eps_hat.shape)
    mask = jnp.broadcast_to((jnp.arange(16) % 4 != 0)[None, :, None], (2, 16, 64)).astype(jnp.float32)
    logsnr = jnp.array([-3.0, 4.0])
    grad = jax.grad(lambda e: training.masked_loss(e, noise, mask, logsnr, cfg)[0])(eps_hat)
    grad = np.asarray(grad)
    assert np.all(grad[:, ::4] == 0.0), "known rows must get exactly zero gradient"
    assert np.all(np.abs(grad[:, 1::4]) > 0)


def test_loss_values_and_weight_modes():
    cfg = micro_config("c")
    eps_hat = jnp.ones((2, 4, 8, 2))
    noise = jnp.zeros_like(eps_hat)
    mask = jnp.zeros((2, 4, 8)).at[0, 0, 0].set(1.0).at[1].set(1.0)
    logsnr = jnp.array([0.0, jnp.log(10.0)])  # weights: min(1,5)/1 = 1 and 5/10 = 0.5
    loss, per_sample = training.masked_loss(eps_hat, noise, mask, logsnr, cfg)
    np.testing.assert_allclose(np.asarray(per_sample), [2.0, 2.0], rtol=1e-6)  # 2 channels x 1^2
    assert float(loss) == pytest.approx(2.0 * 0.75, rel=1e-5)  # mean(loss) * mean(weight)
    per = dataclasses.replace(cfg, diffusion=dataclasses.replace(cfg.diffusion, weight_mode="per_sample"))
    loss_ps, _ = training.masked_loss(eps_hat, noise, mask, logsnr, per)
    assert float(loss_ps) == pytest.approx((2.0 * 1 + 2.0 * 0.5) / 2, rel=1e-5)


def test_schedule_warmup_and_cosine():
    sched = training.learning_rate_schedule(TrainConfig())
    assert float(sched(0)) == 0.0
    assert float(sched(5_000)) == pytest.approx(5e-5, rel=1e-4)
    assert float(sched(10_000)) == pytest.approx(1e-4, rel=1e-4)
    assert float(sched(155_000)) == pytest.approx(5e-5, rel=1e-3)
    assert float(sched(300_000)) == pytest.approx(0.0, abs=1e-9)


def test_ema_copies_then_averages():
    cfg = micro_config("c", ema_start=2, ema_every=2, ema_decay=0.5)
    state = training.init_train_state(cfg, jax.random.key(0))
    step = training.jit_train_step()
    images = _images(4)
    for _ in range(2):
        state, _ = step(state, images)
    leaves = lambda t: np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(t)])
    np.testing.assert_array_equal(leaves(state.ema_weights), leaves(state.weights))  # copied up to ema_start
    ema_before, w_before = leaves(state.ema_weights), leaves(state.weights)
    state, _ = step(state, images)  # step 3: odd, no update
    np.testing.assert_array_equal(leaves(state.ema_weights), ema_before)
    state, _ = step(state, images)  # step 4: update with decay 0.5
    np.testing.assert_allclose(leaves(state.ema_weights), 0.5 * ema_before + 0.5 * leaves(state.weights), rtol=1e-5, atol=1e-7)
    assert int(state.step) == 4


def test_tiny_model_overfits_one_batch():
    cfg = micro_config("c", learning_rate=3e-3, warmup_steps=5, total_steps=1000)
    state = training.init_train_state(cfg, jax.random.key(0))
    step = training.jit_train_step()
    images = _images(4)
    # evaluate the loss at fixed noise/masks to see learning, not sampling noise
    eval_key = jax.random.key(123)
    loss0 = float(training.loss_and_metrics(state.weights, state, images, eval_key)[0])
    for _ in range(80):
        state, metrics = step(state, images)
    loss1 = float(training.loss_and_metrics(state.weights, state, images, eval_key)[0])
    assert np.isfinite(loss1)
    assert loss1 < 0.5 * loss0, f"loss did not fall clearly: {loss0:.4f} -> {loss1:.4f}"


def test_step_donates_state_and_is_deterministic():
    cfg = micro_config("c")
    images = _images(4)
    step = training.jit_train_step()
    s1 = training.init_train_state(cfg, jax.random.key(0))
    s2 = training.init_train_state(cfg, jax.random.key(0))
    old_leaf = jax.tree_util.tree_leaves(s1.weights)[0]
    s1, m1 = step(s1, images)
    s2, m2 = step(s2, images)
    assert old_leaf.is_deleted(), "the old state's buffers are donated"
    assert float(m1["loss"]) == float(m2["loss"])


def test_crop_training_uses_cropped_coords():
    cfg = micro_config("c", crop_width=16)
    state = training.init_train_state(cfg, jax.random.key(0))
    state, metrics = training.jit_train_step()(state, _images(4))
    assert np.isfinite(float(metrics["loss"]))
    imgs = jnp.arange(64, dtype=jnp.float32)[None, None, :, None] * jnp.ones((1, 2, 64, 1))
    coords = jnp.broadcast_to(jnp.arange(64, dtype=jnp.float32)[None, :, None], (2, 64, 2))
    ci, cc = training.random_azimuth_crop(jax.random.key(3), imgs, coords, 16)
    np.testing.assert_array_equal(np.asarray(ci[0, 0, :, 0]), np.asarray(cc[0, :, 0]))


def test_unconditional_loss_covers_valid_pixels():
    cfg = micro_config("r2dm")
    state = training.init_train_state(cfg, jax.random.key(0))
    images = _images(4).at[:, :, :10].set(-1.0)
    _, metrics = training.loss_and_metrics(state.weights, state, images, jax.random.key(0))
    assert float(metrics["masked_fraction"]) == pytest.approx(54 / 64)


@pytest.mark.parametrize("prediction", ["eps", "v"])
def test_residual_model_learns(prediction):
    from lidarup_jax.config import DiffusionConfig

    cfg = micro_config("c", learning_rate=3e-3, warmup_steps=5, total_steps=1000)
    cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, prior="column_fill"), diffusion=DiffusionConfig(prediction=prediction))
    state = training.init_train_state(cfg, jax.random.key(0))
    images = _images(4)
    eval_key = jax.random.key(7)
    loss0 = float(training.loss_and_metrics(state.weights, state, images, eval_key)[0])
    step = training.jit_train_step()
    for _ in range(60):
        state, _ = step(state, images)
    loss1 = float(training.loss_and_metrics(state.weights, state, images, eval_key)[0])
    assert np.isfinite(loss1) and loss1 < 0.7 * loss0, f"{loss0:.4f} -> {loss1:.4f}"


def test_prior_needs_conditional_training():
    cfg = micro_config("r2dm")
    with pytest.raises(ValueError, match="prior needs conditional"):
        dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, prior="column_fill"))


def test_ignore_ray_drop_takes_invalid_truth_out_of_the_loss():
    from lidarup_jax.config import DiffusionConfig, TrainConfig
    from lidarup_jax.projection import validity_threshold

    base_cfg = micro_config("c")
    model = dataclasses.replace(base_cfg.model, prior="column_fill")
    images = np.asarray(_images(2)).copy()
    images[:, 1:4, :10] = -1.0  # ray drop in generated rows
    other = images.copy()
    other[:, 1:4, :10] = -0.9999  # also invalid (below the validity threshold), a different value
    assert -0.9999 < validity_threshold(base_cfg.image)
    key = jax.random.key(3)

    def loss(ignore, imgs):
        cfg = dataclasses.replace(base_cfg, model=model, diffusion=DiffusionConfig(prediction="v"),
                                  train=dataclasses.replace(base_cfg.train, ignore_ray_drop=ignore))
        state = training.init_train_state(cfg, jax.random.key(0))
        return float(training.loss_and_metrics(state.weights, state, jnp.asarray(imgs), key)[0])

    # ignored: the dropped pixels are neither targets nor inputs, so their stored value is irrelevant
    assert loss(True, images) == loss(True, other)
    assert loss(False, images) != loss(False, other)
    with pytest.raises(ValueError, match="ignore_ray_drop needs a prior"):
        micro_config("c", ignore_ray_drop=True)

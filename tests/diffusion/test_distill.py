"""Progressive distillation: the target is the real sampler's two steps, the loss trains, grids halve."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from helpers import micro_config
from lidarup_jax.diffusion import distill, sampling
from lidarup_jax.diffusion import schedule as diffusion
from lidarup_jax.diffusion.masks import upsample_mask
from lidarup_jax.diffusion.prior import compute_prior, residual_clip
from lidarup_jax.model.config import DiffusionConfig, ModelConfig
from lidarup_jax.model.denoiser import init_params


@pytest.fixture(scope="module")
def teacher():
    """A micro residual v-prediction DDIM model (the shipped recipe) with non-trivial output layers."""
    cfg = micro_config("c")
    model = ModelConfig(base_channels=4, channel_multipliers=(1,), num_res_blocks=1, attention_levels=(False,),
                        num_groups=2, prior="column_fill")  # few ops: fast to compile
    cfg = dataclasses.replace(cfg, model=model,
                              diffusion=DiffusionConfig(prediction="v", sampler="ddim"), sample_steps=4)
    params = init_params(cfg, jax.random.key(0))
    return params.replace(weights=jax.tree_util.tree_map(
        lambda w: w + 0.02 * jnp.cos(jnp.arange(w.size).reshape(w.shape)), params.weights))


def _batch(cfg, b=2, seed=1):
    h, w = cfg.image.height, cfg.image.width
    img = jax.random.uniform(jax.random.key(seed), (b, h, w, 2), minval=-0.6, maxval=0.9)
    img = img.at[:, 3, 5:9, :].set(-1.0)  # some ray drop
    mask = jnp.broadcast_to(upsample_mask(h, w, 4)[None], (b, h, w)).astype(jnp.float32)
    return img, mask


def test_stage_grids_halve_and_schedule():
    for n in (1, 2, 3, 4, 8):
        student, teacher = distill.stage_grids(n)
        assert student.shape == (n + 1,) and teacher.shape == (2 * n + 1,)
        np.testing.assert_array_equal(student, teacher[::2])  # bit for bit: the student runs the teacher's points
        np.testing.assert_array_equal(student, diffusion.time_grid(n))
    assert distill.stage_schedule(8, 1) == [(8, 4), (4, 2), (2, 1)]
    assert distill.stage_schedule(8, 2) == [(8, 4), (4, 2)]
    for bad in ((8, 3), (6, 2), (4, 4), (2, 4)):
        with pytest.raises(ValueError, match="stage_schedule"):
            distill.stage_schedule(*bad)
    with pytest.raises(ValueError, match="student_steps"):
        distill.stage_grids(0)


def test_target_is_two_steps_of_the_real_sampler(teacher):
    """At every student step i, the teacher's two steps from the sampler's state at t_2i give the
    sampler's own state at t_2i+2 (trajectory of sample_inpaint with the same draws)."""
    cfg = teacher.config
    n = 2  # the student's steps; the teacher samples 4
    img, mask = _batch(cfg)
    noises = jax.random.normal(jax.random.key(3), (2 * n + 1,) + img.shape)
    out, traj = sampling.sample_inpaint(teacher, img, mask, None, steps=2 * n, noises=noises, return_trajectory=True)
    _, grid = distill.stage_grids(n)
    lam = diffusion.logsnr_schedule(grid, cfg.diffusion)
    prior = jax.jit(compute_prior, static_argnums=(0, 3))(cfg.model.prior, img, mask, cfg.image)
    start = jax.jit(distill.noisy_inputs, static_argnums=0)(cfg, img, mask, jnp.ones((2,)), noises[0])
    known = start["known"]
    states = [start["x_t"]] + [traj[k] for k in range(2 * n)]
    b = img.shape[0]
    two_steps = jax.jit(distill.teacher_two_steps)

    @jax.jit
    def one_step(x_t, x_s, lam_t, lam_s, clip):
        x0 = distill.ddim_x0_target(x_t, x_s, lam_t, lam_s, clip)
        alpha_t, sigma_t = diffusion.alpha_sigma(lam_t)
        eps = (x_t - diffusion.expand_to(alpha_t, x0) * x0) / diffusion.expand_to(sigma_t, x0)
        return x0, diffusion.ddim_step(x_t, eps, lam_t, lam_s, clip=clip), distill.ddim_x0_target(x_t, x_s, lam_t, lam_s, False)

    for i in range(n):
        x_s = two_steps(teacher, states[2 * i], known, mask, prior, *(jnp.full((b,), lam[2 * i + k]) for k in range(3)))
        # the same arithmetic traced in another program: float32 rounding, amplified by 1/alpha at t = 1
        np.testing.assert_allclose(np.asarray(x_s), np.asarray(states[2 * i + 2]), rtol=1e-3, atol=1e-3)
        # the x0 target takes ONE DDIM step (the sampler's, clipped) from x_t to the teacher's x_s
        clip = residual_clip(prior, cfg.diffusion.clip_x0)
        lam_t, lam_s = jnp.full((b,), lam[2 * i]), jnp.full((b,), lam[2 * i + 2])
        x0, one, free = one_step(states[2 * i], x_s, lam_t, lam_s, clip)
        gen = np.asarray(mask)[..., None] > 0.5
        ok = np.asarray(free == x0)  # targets inside the clip range
        assert ok[np.broadcast_to(gen, ok.shape)].mean() > 0.9
        np.testing.assert_allclose(np.asarray(one)[ok & gen], np.asarray(x_s)[ok & gen], rtol=1e-3, atol=1e-3)
    # the sampler keeps the known rows bit for bit; the chain there is exactly the prior's residual 0
    keep = np.broadcast_to(np.asarray(mask)[..., None] < 0.5, img.shape)
    np.testing.assert_array_equal(np.asarray(out)[keep], np.asarray(img)[keep])
    assert np.all(np.asarray(known)[keep] == 0.0)


def test_loss_positive_and_one_step_lowers_it(teacher):
    cfg = distill.student_config(teacher.config, 2, learning_rate=1e-3, warmup_steps=0, total_steps=10,
                                 ema_start=0, ema_decay=0.5, ema_schedule="constant")
    assert cfg.sample_steps == 2 and cfg.model == teacher.config.model
    state = distill.init_student_state(teacher, cfg, jax.random.key(0))
    img, mask = _batch(cfg)
    index = jnp.array([0, 1])
    noise = jax.random.normal(jax.random.key(5), img.shape)
    loss_fn = lambda w: distill.distill_loss(w, teacher.weights, teacher.coords, cfg, img, mask, index, noise, student_steps=2)  # noqa: E731
    value_and_grad = jax.jit(jax.value_and_grad(loss_fn, has_aux=True))  # one compile for both evaluations
    (loss0, aux), grads = value_and_grad(state.weights)
    assert float(loss0) > 0.0  # a student equal to its teacher does not do two steps in one
    np.testing.assert_allclose(np.asarray(aux["weight"]), np.maximum(np.exp(np.asarray(
        diffusion.logsnr_schedule(jnp.array([1.0, 0.5]), cfg.diffusion))), 1.0), rtol=1e-6)
    norm = jnp.sqrt(sum(jnp.sum(jnp.square(g)) for g in jax.tree_util.tree_leaves(grads)))
    stepped = jax.tree_util.tree_map(lambda w, g: w - 2e-3 * g / norm, state.weights, grads)
    (loss1, _), _ = value_and_grad(stepped)
    assert float(loss1) < float(loss0)
    # the teacher's weights are untouched and not the student's buffers (the train step donates the state)
    assert all(x is not y for x, y in zip(jax.tree_util.tree_leaves(state.weights), jax.tree_util.tree_leaves(teacher.weights)))


def test_bad_inputs(teacher):
    cfg = teacher.config
    img, mask = _batch(cfg)
    noise = jnp.zeros_like(img)
    with pytest.raises(ValueError, match="distill_loss: mask"):
        distill.distill_loss(teacher.weights, teacher.weights, teacher.coords, cfg, img, mask[:, :-1], jnp.zeros(2, int), noise, student_steps=2)
    with pytest.raises(ValueError, match="distill_loss: coords"):
        distill.distill_loss(teacher.weights, teacher.weights, teacher.coords[:, :8], cfg, img, mask, jnp.zeros(2, int), noise, student_steps=2)
    with pytest.raises(ValueError, match="unknown weighting"):
        distill.distill_loss(teacher.weights, teacher.weights, teacher.coords, cfg, img, mask, jnp.zeros(2, int), noise,
                             student_steps=2, weighting="snr")
    ancestral = dataclasses.replace(cfg, diffusion=dataclasses.replace(cfg.diffusion, sampler="ancestral"))
    with pytest.raises(ValueError, match="init_student_state: the student's diffusion"):
        distill.init_student_state(teacher, ancestral, jax.random.key(0))
    with pytest.raises(ValueError, match="DDIM"):
        distill.init_student_state(teacher.replace(config=ancestral), ancestral, jax.random.key(0))
    with pytest.raises(ValueError, match="init_student_state: teacher"):
        distill.init_student_state(teacher.weights, cfg, jax.random.key(0))

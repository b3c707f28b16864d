"""Masked loss, optimiser schedule, EMA and the jitted training step."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lidarup_jax.diffusion import training
from lidarup_jax.model.config import TrainConfig

from helpers import micro_config


def _images(batch, seed=0, height=16, width=64):
    rng = np.random.default_rng(seed)
    rows = np.linspace(-0.6, 0.6, height)[None, :, None, None]
    cols = 0.2 * np.sin(np.linspace(0, 2 * np.pi, width))[None, None, :, None]
    base = np.broadcast_to(rows + cols, (batch, height, width, 2)).copy()
    return jnp.asarray(np.clip(base + 0.02 * rng.standard_normal(base.shape), -1, 1), jnp.float32)


def _upsample_mask(batch=2, height=16, width=64):
    """4x upsampling: rows 0, 4, 8, ... known (0), the others generated (1)."""
    return jnp.broadcast_to((jnp.arange(height) % 4 != 0)[None, :, None], (batch, height, width)).astype(jnp.float32)


@pytest.fixture(scope="module")
def jitted_loss_and_grad():
    """The real training loss, jitted as `train_step` differentiates it."""
    return jax.jit(jax.value_and_grad(training.diffusion_loss, has_aux=True), static_argnums=2)


def _perturbed_state(cfg, key=0):
    """A train state whose zero-initialised layers are not zero (so every input matters)."""
    state = training.init_train_state(cfg, jax.random.key(key))
    leaves, tree = jax.tree_util.tree_flatten(state.weights)
    keys = jax.random.split(jax.random.key(key + 1), len(leaves))
    leaves = [w + 0.05 * jax.random.normal(k, w.shape) for w, k in zip(leaves, keys)]
    weights = jax.tree_util.tree_unflatten(tree, leaves)
    return state.replace(weights=weights, ema_weights=jax.tree_util.tree_map(jnp.copy, weights))


@pytest.mark.parametrize("residual", [False, True])
def test_known_pixels_do_not_enter_the_loss(jitted_loss_and_grad, residual):
    """Through the real loss: the training blend keeps known pixels clean (x_t == x0 there), and
    changing the noise drawn for known pixels changes neither the loss nor any gradient,
    whereas the noise of one generated pixel changes both."""
    cfg = micro_config("c")
    if residual:  # the shipped recipe: residual on the column_fill prior, v-prediction
        from lidarup_jax.model.config import DiffusionConfig

        cfg = dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, prior="column_fill"), diffusion=DiffusionConfig(prediction="v"))
    state = _perturbed_state(cfg)
    images = _images(2)
    mask = _upsample_mask()
    t = jnp.array([0.3, 0.7])
    noise = jax.random.normal(jax.random.key(5), images.shape)
    known = np.asarray(mask) == 0
    (loss, aux), grads = jitted_loss_and_grad(state.weights, state.coords, cfg, images, mask, t, noise)
    x_t, x0 = np.asarray(aux["x_t"]), np.asarray(aux["x0"])
    np.testing.assert_array_equal(x_t[known], x0[known])
    if not residual:
        np.testing.assert_array_equal(x_t[known], np.asarray(images)[known])
    assert not np.allclose(x_t[~known], x0[~known])  # generated pixels are noised
    # other noise (and so another target) on every known pixel: nothing changes
    other = jnp.where(jnp.asarray(known)[..., None], 100.0 * jax.random.normal(jax.random.key(6), images.shape), noise)
    (loss2, aux2), grads2 = jitted_loss_and_grad(state.weights, state.coords, cfg, images, mask, t, other)
    np.testing.assert_array_equal(np.asarray(aux2["x_t"]), x_t)
    assert float(loss2) == float(loss)
    for g1, g2 in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(grads2)):
        np.testing.assert_array_equal(np.asarray(g1), np.asarray(g2))
    # the same kind of change on one generated pixel does change the loss and the gradients
    one = noise.at[0, 1, 7, 0].add(3.0)
    (loss3, _), grads3 = jitted_loss_and_grad(state.weights, state.coords, cfg, images, mask, t, one)
    assert float(loss3) != float(loss)
    assert any(not np.array_equal(np.asarray(a), np.asarray(b)) for a, b in zip(jax.tree_util.tree_leaves(grads), jax.tree_util.tree_leaves(grads3)))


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
    cfg = micro_config("c", ema_start=2, ema_every=2, ema_decay=0.5, ema_schedule="constant")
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


class _EmaPytorchRestated:
    """ema-pytorch 0.3.0's `EMA.update()` restated on plain floats (the fork calls it once
    after every optimiser step): a counter read before it is incremented, copies up to
    update_after_step, one more copy before the first average, then lerp with the ramped decay."""

    def __init__(self, beta, update_after_step, update_every):
        self.beta, self.after, self.every = beta, update_after_step, update_every
        self.step, self.initted, self.ema, self.decay = 0, False, None, None

    def update(self, w):
        step = self.step
        self.step += 1
        self.decay = None
        if step % self.every:
            return
        if step <= self.after:
            self.ema = w.copy()
            return
        if not self.initted:
            self.ema, self.initted = w.copy(), True
        epoch = max(self.step - self.after - 1, 0)
        self.decay = 0.0 if epoch <= 0 else min(self.beta, max(0.0, 1.0 - (1.0 + epoch) ** (-2.0 / 3.0)))
        self.ema = self.ema + (1.0 - self.decay) * (w - self.ema)


def test_ema_pytorch_schedule_matches_the_library():
    tc = TrainConfig(ema_decay=0.95, ema_start=23, ema_every=4)
    assert tc.ema_schedule == "ema_pytorch"  # the faithful default
    ref = _EmaPytorchRestated(tc.ema_decay, tc.ema_start, tc.ema_every)
    update = jax.jit(training.ema_update, static_argnums=3)
    rng = np.random.default_rng(0)
    w = rng.standard_normal(5)
    ema = {"w": jnp.asarray(w, jnp.float32)}
    decays = {}
    for step in range(1, 301):
        w = w + 0.1 * rng.standard_normal(5)  # the weights after optimiser step `step`
        ref.update(w)
        ema, decay = update(ema, {"w": jnp.asarray(w, jnp.float32)}, step, tc)
        np.testing.assert_allclose(np.asarray(ema["w"]), ref.ema, rtol=1e-5, atol=1e-6, err_msg=f"step {step}")
        if ref.decay is not None:
            decays[step] = ref.decay
            assert float(decay) == pytest.approx(ref.decay, rel=1e-6), step
    assert min(decays) == 25 and decays[25] == pytest.approx(1 - 2 ** (-2 / 3))  # first average: c = 24, e = 1
    assert max(decays.values()) == 0.95  # the ramp reaches ema_decay within 300 steps
    # the paper's settings (10k, every 10, 0.995): ~0.80 at the first average, 0.995 ~2.8k steps later
    paper = TrainConfig()
    rule = lambda n: [np.asarray(v).item() for v in training.ema_rule(paper, n)]
    assert rule(10_001) == [True, True, 0.0]  # c = 10000: the last plain copy
    assert rule(10_002)[0] is False  # untouched between every 10th call
    touch, copy, decay = rule(10_011)  # the first average (a copy, then a lerp with decay 0.80)
    assert touch and copy and decay == pytest.approx(1 - 11 ** (-2 / 3), rel=1e-6) and 0.79 < decay < 0.80
    assert rule(10_021)[2] == pytest.approx(1 - 21 ** (-2 / 3), rel=1e-6)
    assert rule(12_821)[2] < 0.995 and rule(12_831)[2] == pytest.approx(0.995)
    with pytest.raises(ValueError, match="ema_schedule"):
        TrainConfig(ema_schedule="karras")


def _leaves(tree):
    return np.concatenate([np.ravel(x) for x in jax.tree_util.tree_leaves(tree)])


# One short run shared by the tests below (one compilation): 7 jitted steps of a micro config
# with the faithful EMA schedule, warm-up and a random azimuth crop.
SHORT_RUN = dict(ema_start=2, ema_every=2, ema_decay=0.9, warmup_steps=4, crop_width=32)


def _run(cfg, steps):
    state = _perturbed_state(cfg)
    step = training.jit_train_step()
    history = [dict(w=_leaves(state.weights), ema=_leaves(state.ema_weights))]
    for _ in range(steps):
        state, metrics = step(state, _images(4))
        history.append(dict(w=_leaves(state.weights), ema=_leaves(state.ema_weights), **{k: float(v) for k, v in metrics.items()}))
    return state, history


@pytest.fixture(scope="module")
def short_run():
    return _run(micro_config("c", **SHORT_RUN), 7)


def test_train_step_uses_the_loss_seam(short_run):
    """`train_step`'s loss is `diffusion_loss` of `draw_training_inputs` with the step's key."""
    cfg = micro_config("c", **SHORT_RUN)
    state = _perturbed_state(cfg)
    _, k_step = jax.random.split(state.key)
    imgs, coords, mask, t, noise = training.draw_training_inputs(k_step, _images(4), state.coords, cfg)
    assert imgs.shape == (4, 16, 32, 2) and coords.shape == (16, 32, 2) and mask.shape == (4, 16, 32)
    loss, _ = jax.jit(training.diffusion_loss, static_argnums=2)(state.weights, coords, cfg, imgs, mask, t, noise)
    assert short_run[1][1]["loss"] == pytest.approx(float(loss), rel=1e-6)


def test_ema_pytorch_schedule_through_train_step(short_run):
    cfg = micro_config("c", **SHORT_RUN)
    assert cfg.train.ema_schedule == "ema_pytorch"
    h = short_run[1]  # h[n]: after step n
    np.testing.assert_array_equal(h[1]["ema"], h[1]["w"])  # step 1 (counter 0): copy
    np.testing.assert_array_equal(h[2]["ema"], h[1]["w"])  # step 2: untouched, still step 1's weights
    assert not np.array_equal(h[2]["ema"], h[2]["w"])
    np.testing.assert_array_equal(h[3]["ema"], h[3]["w"])  # step 3 (counter 2 = ema_start): copy
    np.testing.assert_array_equal(h[5]["ema"], h[5]["w"])  # step 5: first average = copy, then lerp with itself
    d = 1 - 5 ** (-2 / 3)  # step 7: counter 6, e = 4
    # logged every step, as the fork logs get_current_decay(): e = counter - ema_start = -2 .. 4
    assert [x["ema_decay"] for x in h[1:]] == pytest.approx([0, 0, 0] + [1 - n ** (-2 / 3) for n in (2, 3, 4, 5)], rel=1e-6)
    np.testing.assert_allclose(h[7]["ema"], h[6]["ema"] + (1 - d) * (h[7]["w"] - h[6]["ema"]), rtol=1e-5, atol=1e-7)


def test_first_optimizer_step_has_learning_rate_zero(short_run):
    """As the fork's LambdaLR warm-up: the first step uses lr = 0 (the weights do not move),
    the second lr = peak / warmup_steps."""
    h = short_run[1]
    assert h[1]["learning_rate"] == 0.0 and h[1]["grad_norm"] > 0
    np.testing.assert_array_equal(h[1]["w"], h[0]["w"])
    assert h[2]["learning_rate"] == pytest.approx(micro_config("c").train.learning_rate / 4, rel=1e-6)
    assert not np.array_equal(h[2]["w"], h[0]["w"])


def test_bfloat16_compute_keeps_float32_master_weights(short_run):
    """compute_dtype="bfloat16": convs/matmuls in bf16; weights, gradients, Adam moments and the
    loss stay float32; a few steps stay finite and close to the float32 run (same init, same draws)."""
    cfg32 = micro_config("c", **SHORT_RUN)
    cfg16 = dataclasses.replace(cfg32, model=dataclasses.replace(cfg32.model, compute_dtype="bfloat16"))
    state = _perturbed_state(cfg16)
    imgs, coords, mask, t, noise = training.draw_training_inputs(jax.random.key(2), _images(4), state.coords, cfg16)
    grad = jax.jit(jax.value_and_grad(training.diffusion_loss, has_aux=True), static_argnums=2)
    (loss, aux), grads = grad(state.weights, coords, cfg16, imgs, mask, t, noise)
    assert loss.dtype == jnp.float32 and aux["output"].dtype == jnp.float32 and aux["per_sample"].dtype == jnp.float32
    assert {x.dtype for x in jax.tree_util.tree_leaves(grads)} == {jnp.dtype(jnp.float32)}
    s16, h16 = _run(cfg16, 3)
    for n in (1, 2, 3):  # measured: loss 1e-5 to 1.3e-4 relative, gradient norm 2e-4 to 5e-3
        assert np.isfinite(h16[n]["loss"]) and h16[n]["loss"] == pytest.approx(short_run[1][n]["loss"], rel=1e-3)
        assert h16[n]["grad_norm"] == pytest.approx(short_run[1][n]["grad_norm"], rel=2e-2)
    for tree in (s16.weights, s16.ema_weights, s16.opt_state):
        floats = {x.dtype for x in jax.tree_util.tree_leaves(tree) if jnp.issubdtype(x.dtype, jnp.floating)}
        assert floats == {jnp.dtype(jnp.float32)}, floats


def test_tiny_model_overfits_one_batch():
    cfg = micro_config("c")  # the same compiled step as test_step_donates_state_and_is_deterministic
    state = training.init_train_state(cfg, jax.random.key(0))
    step = training.jit_train_step()
    images = _images(4)
    # evaluate the loss at fixed noise/masks to see learning, not sampling noise
    eval_key = jax.random.key(123)
    loss0 = float(training.loss_and_metrics(state.weights, state, images, eval_key)[0])
    for _ in range(60):  # measured: 0.37x the first loss after 40 steps, 0.19x after 60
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


@pytest.mark.parametrize("region", ["all", "valid"])
def test_unconditional_loss_region(region):
    """"all" (R2DM): every pixel and channel, per-sample loss = mean of the squared error over
    C*H*W; "valid": the valid pixels only, squared error summed over channels per pixel."""
    cfg = micro_config("r2dm", unconditional_loss=region)
    state = _perturbed_state(cfg)
    images = _images(4).at[:, :, :10].set(-1.0)  # 10 of 64 columns invalid
    _, metrics = training.loss_and_metrics(state.weights, state, images, jax.random.key(0))
    imgs, coords, mask, t, noise = training.draw_training_inputs(jax.random.key(0), images, state.coords, cfg)
    np.testing.assert_array_equal(np.asarray(mask), 1.0)  # unconditional: every pixel is generated
    loss, aux = training.diffusion_loss(state.weights, coords, cfg, imgs, mask, t, noise)
    sq = np.square(np.asarray(aux["output"], np.float64) - np.asarray(noise, np.float64))  # (B, H, W, C)
    if region == "all":
        assert float(metrics["masked_fraction"]) == 1.0
        want = sq.mean(axis=(1, 2, 3))
    else:
        assert float(metrics["masked_fraction"]) == pytest.approx(54 / 64)
        want = sq[:, :, 10:].sum(axis=(1, 2, 3)) / (16 * 54)
    np.testing.assert_allclose(np.asarray(aux["per_sample"]), want, rtol=1e-5)
    w = np.asarray(aux["weight"])
    assert float(loss) == pytest.approx(want.mean() * w.mean(), rel=1e-5)  # batch_mean weighting
    with pytest.raises(ValueError, match="unconditional_loss"):
        TrainConfig(unconditional_loss="masked")


@pytest.mark.parametrize("prediction", ["eps", "v"])
def test_residual_model_learns(prediction):
    from lidarup_jax.model.config import DiffusionConfig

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
    from lidarup_jax.model.config import DiffusionConfig
    from lidarup_jax.geometry.projection import validity_threshold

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


def _l1_config():
    cfg = micro_config("c")
    return dataclasses.replace(
        cfg,
        model=dataclasses.replace(cfg.model, prior="column_fill"),
        diffusion=dataclasses.replace(cfg.diffusion, prediction="x0"),
        train=dataclasses.replace(cfg.train, objective="l1_x0", ignore_ray_drop=True),
    )


def test_l1_x0_objective_is_the_metric_error_of_the_composed_estimate():
    """With a zero-initialised last layer the x0 model's estimate is the prior: its loss is
    fill's L1 error (metres / 10 plus half the reflectance error) on valid generated pixels."""
    from lidarup_jax.diffusion.prior import column_fill
    from lidarup_jax.model.denoiser import init_params

    cfg = _l1_config()
    params = init_params(cfg, jax.random.key(0))
    key = jax.random.key(1)
    depth = jax.random.uniform(key, (2, 16, 64), minval=-0.2, maxval=0.9)
    depth = jnp.where(jax.random.bernoulli(jax.random.fold_in(key, 1), 0.1, depth.shape), -1.0, depth)  # ray drop
    images = jnp.stack([depth, jnp.full_like(depth, 0.3)], axis=-1)
    mask = jnp.broadcast_to((jnp.arange(16) % 4 != 0)[None, :, None], (2, 16, 64)).astype(jnp.float32)
    t = jnp.array([0.2, 0.9])
    noise = jax.random.normal(jax.random.fold_in(key, 2), images.shape)
    loss, aux = training.diffusion_loss(params.weights, params.coords, cfg, images, mask, t, noise)
    fill = column_fill(images, mask, cfg.image)
    metres = lambda d: training.depth_metres(d, cfg.image)  # noqa: E731
    err = jnp.abs(metres(fill[..., 0]) - metres(images[..., 0])) / training.L1_DEPTH_SCALE_M + 0.5 * jnp.abs(fill[..., 1] - images[..., 1])
    w = mask * (images[..., 0] > -1.0 + 1e-6)
    expected = jnp.mean(jnp.sum(err * w, axis=(1, 2)) / jnp.sum(w, axis=(1, 2)))
    np.testing.assert_allclose(float(loss), float(expected), rtol=1e-5)
    np.testing.assert_array_equal(aux["weight"], np.ones(2))
    # the loss has a gradient (the zero-initialised layer is trained)
    grads = jax.grad(lambda w_: training.diffusion_loss(w_, params.coords, cfg, images, mask, t, noise)[0])(params.weights)
    assert float(sum(jnp.sum(jnp.abs(g)) for g in jax.tree_util.tree_leaves(grads))) > 0.0


def test_l1_x0_objective_rejects_an_unconditional_config():
    cfg = micro_config("r2dm", objective="l1_x0")
    from lidarup_jax.model.denoiser import init_params

    params = init_params(cfg, jax.random.key(0))
    images = jnp.zeros((1, 16, 64, 2))
    with pytest.raises(ValueError, match="pixel loss mask"):
        training.diffusion_loss(params.weights, params.coords, cfg, images, jnp.ones((1, 16, 64)), jnp.array([0.5]), images)


def test_unknown_objective_is_refused():
    with pytest.raises(ValueError, match="objective"):
        TrainConfig(objective="l2")


def test_high_noise_fraction_puts_that_share_of_times_at_one():
    cfg = TrainConfig(high_noise_fraction=0.5)
    t = np.asarray(training.draw_times(jax.random.key(0), 4000, cfg))
    assert 0.45 < np.mean(t == 1.0) < 0.55 and np.all((t >= 0) & (t <= 1))
    plain = np.asarray(training.draw_times(jax.random.key(0), 4000, TrainConfig()))
    assert np.all(plain < 1.0) and abs(plain.mean() - 0.5) < 0.02
    with pytest.raises(ValueError, match="high_noise_fraction"):
        TrainConfig(high_noise_fraction=1.5)

"""Progressive distillation (Salimans & Ho 2022) of the conditional inpainting sampler.

A student with N steps learns to do in ONE DDIM step from t_i to t_{i+1} of `time_grid(N)` what its
teacher does in TWO steps of `time_grid(2N)` (t_{2i} -> t_{2i+1} -> t_{2i+2}; the grids share
their points: ``time_grid(2N)[2i] == time_grid(N)[i]`` exactly). The teacher's two steps are the
body of `diffusion.sampling.sample_inpaint`, re-traced here from the same pieces: the residual over
the config's prior (`diffusion.prior`), `model.denoiser.denoise_cached`, `schedule.eps_from_output`,
the configured reverse step (DDIM) with the residual x̂₀ clip, and the known pixels blended back
exactly after each step. Distilling is therefore specific to this sampler: a student checkpoint
with ``config.sample_steps = N`` is sampled by the unchanged ``upsample(params, sparse, steps=N)``.

The target (the paper's x-space form): the x̃₀ that takes the student's DDIM step from x_t to the
teacher's x_{t-2Δ},

    x̃₀ = (x_s − (σ_s/σ_t) x_t) / (α_s − σ_s α_t / σ_t),

clamped to the residual clip range (the sampler clamps the student's x̂₀ there anyway, and since
the DDIM step is increasing in x̂₀ per pixel the clamped x̃₀ is the closest reachable target).
The loss is the squared error of the student's unclamped x̂₀ against x̃₀, summed over channels,
averaged over the generated (mask = 1) pixels of each sample, with the paper's truncated-SNR
weight max(SNR_t, 1) = max(exp(λ_t), 1) ("truncated SNR weighting", i.e. max(|x − x̂|², |ε − ε̂|²)),
then averaged over the batch.

Inputs x_t at the student's grid points are drawn from q(x_t | x₀) with x₀ the residual of the
ground truth (as `diffusion.training.diffusion_loss` forms it, including ``ignore_ray_drop``); at
t = 1 (the sampler's start) x_t is the pure noise the sampler starts from.

Every function is pure; the teacher's weights are an argument of `distill_train_step`, never a
constant of the trace. Shapes: images (B, H, W, C) NHWC float32 normalised to [-1, 1], masks
(B, H, W) with 1 = generate, coords (H, W, 2) radians.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import optax

from lidarup_jax.checks import positive_int
from lidarup_jax.diffusion import schedule as diffusion
from lidarup_jax.diffusion.prior import compute_prior, residual, residual_clip
from lidarup_jax.diffusion.training import (
    LOSS_EPS,
    TrainState,
    ema_update,
    init_train_state,
    learning_rate_schedule,
    make_optimizer,
)
from lidarup_jax.geometry.projection import validity_threshold
from lidarup_jax.model.config import Config
from lidarup_jax.model.denoiser import denoise_cached, precompute_coord_term
from lidarup_jax.model.params import ModelParams

__all__ = [
    "WEIGHTINGS",
    "stage_grids",
    "stage_schedule",
    "student_config",
    "init_student_state",
    "noisy_inputs",
    "teacher_two_steps",
    "ddim_x0_target",
    "distill_loss",
    "distill_train_step",
]

WEIGHTINGS = ("truncated_snr", "none")


def stage_grids(student_steps: int):
    """The time grids of one distillation stage.

    Args:
      student_steps: N, the student's step count (>= 1).
    Returns:
      (student_grid (N + 1,), teacher_grid (2N + 1,)) float32 `schedule.time_grid`s; the student's
      point i is the teacher's point 2i, bit for bit (ValueError otherwise).
    """
    n = positive_int(student_steps, "student_steps", where="stage_grids")
    student, teacher = diffusion.time_grid(n), diffusion.time_grid(2 * n)
    if not np.array_equal(student, teacher[::2]):
        raise ValueError(f"stage_grids: time_grid({n}) is not every other point of time_grid({2 * n})")
    return student, teacher


def stage_schedule(teacher_steps: int, final_steps: int) -> list[tuple[int, int]]:
    """The (teacher steps, student steps) of each stage from ``teacher_steps`` down to ``final_steps``.

    Both must be powers of two with final_steps < teacher_steps, e.g. (8, 1) -> [(8, 4), (4, 2), (2, 1)].
    """
    t = positive_int(teacher_steps, "teacher_steps", where="stage_schedule")
    f = positive_int(final_steps, "final_steps", where="stage_schedule")
    for name, v in (("teacher_steps", t), ("final_steps", f)):
        if v & (v - 1):
            raise ValueError(f"stage_schedule: {name} must be a power of two, got {v}")
    if f >= t:
        raise ValueError(f"stage_schedule: final_steps ({f}) must be below teacher_steps ({t})")
    stages = []
    while t > f:
        stages.append((t, t // 2))
        t //= 2
    return stages


def student_config(teacher: Config, student_steps: int, **train_overrides) -> Config:
    """The student's `Config`: the teacher's network, image, schedule and masks, with
    ``sample_steps = student_steps`` and ``train_overrides`` replacing `TrainConfig` fields."""
    n = positive_int(student_steps, "student_steps", where="student_config")
    train = dataclasses.replace(teacher.train, **train_overrides) if train_overrides else teacher.train
    return dataclasses.replace(teacher, sample_steps=n, train=train)


def init_student_state(teacher: ModelParams, config: Config, key) -> TrainState:
    """A `TrainState` whose weights (and EMA) start as the teacher's, for ``config`` (`student_config`)."""
    if not isinstance(teacher, ModelParams):
        raise ValueError(f"init_student_state: teacher must be ModelParams, got {type(teacher).__name__}")
    _check_same_model(teacher.config, config, "init_student_state")
    # own buffers: the train step donates the state, and the teacher's weights are passed beside it
    own = teacher.replace(weights=jax.tree_util.tree_map(jnp.copy, teacher.weights))
    return init_train_state(config, key, params=own)


def _check_same_model(teacher: Config, student: Config, where: str):
    for part in ("image", "model", "diffusion", "masks"):
        if getattr(teacher, part) != getattr(student, part):
            raise ValueError(f"{where}: the student's {part} settings differ from the teacher's")
    if teacher.masks.unconditional or teacher.model.data_channels != 2:
        raise ValueError(f"{where}: distillation needs a conditional model with 2 data channels (depth, reflectance)")
    if teacher.diffusion.sampler != "ddim":
        raise ValueError(f"{where}: progressive distillation needs the deterministic DDIM sampler, got {teacher.diffusion.sampler!r}")


def noisy_inputs(config: Config, images, mask, t, noise):
    """The chain state at time t (what the sampler holds there) and the residual arithmetic.

    Args:
      config: static `Config`; images: (B, H, W, C) ground truth; mask: (B, H, W) 1 = generate;
      t: (B,) times (1 = the sampler's start); noise: (B, H, W, C) standard normal.
    Returns:
      dict with ``prior`` (B, H, W, C) or None, ``known`` (B, H, W, C) the residual target of the
      known pixels (0 for a residual model), ``x_t`` (B, H, W, C): q(x_t | x₀) on the generated
      pixels (pure noise where t == 1), ``known`` elsewhere, and ``logsnr_t`` (B,).
    """
    prior = compute_prior(config.model.prior, images, mask, config.image)
    x0 = residual(images, prior)
    if config.train.ignore_ray_drop and prior is not None:  # as diffusion_loss: no return -> residual 0
        x0 = jnp.where((images[..., 0] > validity_threshold(config.image))[..., None], x0, 0.0)
    logsnr_t = diffusion.logsnr_schedule(t, config.diffusion)
    start = diffusion.expand_to(t >= 1.0, images)
    x_t = jnp.where(start, noise, diffusion.q_sample(x0, logsnr_t, noise))
    generate = mask[..., None] > 0.5
    known = residual(images, prior)  # the sampler's target_known: exactly 0 on known pixels with a prior
    return {"prior": prior, "known": known, "x_t": jnp.where(generate, x_t, known), "logsnr_t": logsnr_t}


def _sampler_step(params: ModelParams, coord_term, x, known, generate, prior, clip, logsnr_t, logsnr_s):
    """One step of `sampling.sample_inpaint`'s body for per-sample (B,) log-SNRs."""
    cfg = params.config.diffusion
    out = denoise_cached(params, coord_term, x, logsnr_t, prior=prior)
    eps = diffusion.eps_from_output(out, x, logsnr_t, cfg.prediction)
    x = diffusion.reverse_step(cfg)(x, eps, logsnr_t, logsnr_s, None, clip)
    return jnp.where(generate, x, known)


def teacher_two_steps(teacher: ModelParams, x_t, known, mask, prior, logsnr_t, logsnr_mid, logsnr_s):
    """Two teacher sampler steps t -> mid -> s, exactly as `sample_inpaint` takes them.

    Args:
      teacher: the teacher's bundle (coords of x's width: pass cropped coords for crops).
      x_t: (B, H, W, C) chain state (residual domain); known: (B, H, W, C) residual target of the
        known pixels; mask: (B, H, W) 1 = generate; prior: (B, H, W, C) or None;
      logsnr_t, logsnr_mid, logsnr_s: (B,) log-SNRs of the three times.
    Returns:
      (B, H, W, C) x_s after both steps and their blends.
    """
    generate = mask[..., None] > 0.5
    clip = residual_clip(prior, teacher.config.diffusion.clip_x0)
    coord_term = precompute_coord_term(teacher)

    def body(x, lams):  # one lax.scan over the two steps, like the sampler (and one network in the program)
        return _sampler_step(teacher, coord_term, x, known, generate, prior, clip, lams[0], lams[1]), None

    lams = (jnp.stack([logsnr_t, logsnr_mid]), jnp.stack([logsnr_mid, logsnr_s]))
    x_s, _ = jax.lax.scan(body, x_t, lams)
    return x_s


def ddim_x0_target(x_t, x_s, logsnr_t, logsnr_s, clip=False):
    """The x̂₀ with which one DDIM step (`schedule.ddim_step`) takes x_t to x_s.

    x̃₀ = (x_s − (σ_s/σ_t) x_t) / (α_s − σ_s α_t/σ_t); ``clip`` as for `schedule.predict_x0`
    (a pair of per-pixel bounds, True for [-1, 1], False for none). Shapes (B, H, W, C), (B,).
    """
    alpha_t, sigma_t = diffusion.alpha_sigma(logsnr_t)
    alpha_s, sigma_s = diffusion.alpha_sigma(logsnr_s)
    ratio = diffusion.expand_to(sigma_s / sigma_t, x_t)
    denom = diffusion.expand_to(alpha_s, x_t) - ratio * diffusion.expand_to(alpha_t, x_t)
    x0 = (x_s - ratio * x_t) / denom
    if isinstance(clip, tuple):
        return jnp.clip(x0, clip[0], clip[1])
    return jnp.clip(x0, -1.0, 1.0) if clip else x0


def _weight(logsnr, weighting: str):
    if weighting == "truncated_snr":
        return jnp.maximum(jnp.exp(logsnr), 1.0)
    if weighting == "none":
        return jnp.ones_like(logsnr)
    raise ValueError(f"distill_loss: unknown weighting {weighting!r}; known: {WEIGHTINGS}")


def _check_batch(images, mask, coords, where: str):
    if images.ndim != 4:
        raise ValueError(f"{where}: images must be (B, H, W, C), got shape {tuple(images.shape)}")
    if tuple(mask.shape) != tuple(images.shape[:3]):
        raise ValueError(f"{where}: mask must be (B, H, W) = {tuple(images.shape[:3])}, got {tuple(mask.shape)}")
    if tuple(coords.shape) != (images.shape[1], images.shape[2], 2):
        raise ValueError(f"{where}: coords must be ({images.shape[1]}, {images.shape[2]}, 2), got {tuple(coords.shape)}")


def distill_loss(weights, teacher_weights, coords, config: Config, images, mask, index, noise, *,
                 student_steps: int, weighting: str = "truncated_snr"):  # fmt: skip
    """The distillation loss for given draws (pure, deterministic, differentiable in ``weights``).

    Args:
      weights: student U-Net weights; teacher_weights: teacher U-Net weights (same config);
      coords: (H, W, 2) ray angles of ``images``; config: static `Config` (the student's);
      images: (B, H, W, C) ground truth; mask: (B, H, W) 1 = generate;
      index: (B,) int, the student step i in [0, N) of each sample (t_i -> t_{i+1});
      noise: (B, H, W, C) standard normal; student_steps: N (static); weighting: "truncated_snr"
        (max(SNR_t, 1)) or "none".
    Returns:
      (loss (), aux) with aux ``x_t``, ``x_s`` (the teacher's two-step result), ``target``
      (x̃₀, clamped), ``x0_student`` (unclamped), ``per_sample`` (B,) and ``weight`` (B,).
    """
    images, mask, coords = jnp.asarray(images, jnp.float32), jnp.asarray(mask, jnp.float32), jnp.asarray(coords, jnp.float32)
    _check_batch(images, mask, coords, "distill_loss")
    if weighting not in WEIGHTINGS:
        raise ValueError(f"distill_loss: unknown weighting {weighting!r}; known: {WEIGHTINGS}")
    student_grid, teacher_grid = stage_grids(student_steps)
    index = jnp.asarray(index, jnp.int32)
    lam_teacher = diffusion.logsnr_schedule(teacher_grid, config.diffusion)
    lam_t, lam_mid, lam_s = lam_teacher[2 * index], lam_teacher[2 * index + 1], lam_teacher[2 * index + 2]
    t = jnp.asarray(student_grid)[index]
    inputs = noisy_inputs(config, images, mask, t, noise)
    x_t, prior, known = inputs["x_t"], inputs["prior"], inputs["known"]
    teacher = ModelParams(weights=teacher_weights, coords=coords, config=config)
    x_s = jax.lax.stop_gradient(teacher_two_steps(teacher, x_t, known, mask, prior, lam_t, lam_mid, lam_s))
    clip = residual_clip(prior, config.diffusion.clip_x0)
    target = ddim_x0_target(x_t, x_s, lam_t, lam_s, clip)
    student = ModelParams(weights=weights, coords=coords, config=config)
    out = denoise_cached(student, precompute_coord_term(student), x_t, lam_t, prior=prior)
    eps = diffusion.eps_from_output(out, x_t, lam_t, config.diffusion.prediction)
    x0_student = diffusion.predict_x0(x_t, lam_t, eps, clip=False)
    err = jnp.sum(jnp.square(x0_student - target), axis=-1)  # (B, H, W)
    per_sample = jnp.sum(err * mask, axis=(1, 2)) / (jnp.sum(mask, axis=(1, 2)) + LOSS_EPS)
    weight = _weight(lam_t, weighting)
    loss = jnp.mean(per_sample * weight)
    aux = {"x_t": x_t, "x_s": x_s, "target": target, "x0_student": x0_student, "per_sample": per_sample, "weight": weight}
    return loss, aux


@partial(jax.jit, static_argnames=("student_steps", "weighting"), donate_argnums=(0,))
def distill_train_step(state: TrainState, teacher_weights, images, mask, coords, *, student_steps: int,
                       weighting: str = "truncated_snr"):  # fmt: skip
    """One AdamW step of the student (jitted; the state is donated: rebind it).

    The step's key (from ``state.key``) draws each sample's student step i (uniform over the N
    steps) and the noise; the data batch (images, mask, coords: crops, row offsets, flips) is the
    caller's. Deterministic given its inputs, so a resumed run repeats the same steps.

    Args:
      state: the student's `TrainState` (`init_student_state`); teacher_weights: the teacher's
        U-Net weights (an argument, never a constant of the trace); images (B, H, W, C),
        mask (B, H, W), coords (H, W, 2): the batch; student_steps: N (static); weighting: see
        `distill_loss`.
    Returns:
      (new state, metrics {"loss", "grad_norm", "learning_rate", "ema_decay"}).
    """
    key, k_index, k_noise = jax.random.split(state.key, 3)
    batch = images.shape[0]
    index = jax.random.randint(k_index, (batch,), 0, student_steps)
    noise = jax.random.normal(k_noise, images.shape, jnp.float32)

    def loss_fn(w):
        loss, _ = distill_loss(w, teacher_weights, coords, state.config, images, mask, index, noise,
                               student_steps=student_steps, weighting=weighting)  # fmt: skip
        return loss

    loss, grads = jax.value_and_grad(loss_fn)(state.weights)
    tc = state.config.train
    updates, opt_state = make_optimizer(tc).update(grads, state.opt_state, state.weights)
    weights = optax.apply_updates(state.weights, updates)
    step = state.step + 1
    ema_weights, ema_decay = ema_update(state.ema_weights, weights, step, tc)
    metrics = {"loss": loss, "grad_norm": optax.tree.norm(grads), "learning_rate": learning_rate_schedule(tc)(state.step),
               "ema_decay": ema_decay}  # fmt: skip
    return state.replace(step=step, weights=weights, ema_weights=ema_weights, opt_state=opt_state, key=key), metrics

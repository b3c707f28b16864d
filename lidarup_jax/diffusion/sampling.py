"""Sampling: conditional upsampling / inpainting and the RePaint baseline.

Each sampler is one `lax.scan` over the reverse steps inside one `jax.jit`, traced once per
(shapes, steps, config). Known pixels are blended back after every step
(x <- m * x + (1 - m) * x_known, done with `jnp.where` so they stay bit-exact), so the result's
known pixels equal the input exactly. For a residual model (``config.model.prior``) the chain runs
on image − prior (0 on the known pixels), the network also sees the prior, x̂₀ is clamped so that
prior + x̂₀ stays in [−1, 1], and the result is prior + x. The network output is converted to a
noise estimate by `diffusion.eps_from_output` (ε- or v-prediction).

Shapes: images are NHWC (B, H, W, C) float32 in the normalised range [-1, 1]
(see `lidarup_jax.geometry.projection.normalize`); masks are (B, H, W) with 1 = generate.

Keys come from `lidarup_jax.diffusion.keys` (re-exported: `per_sample_keys`, `DEFAULT_KEY_SEED`), the
summaries of K samples from `lidarup_jax.diffusion.summary` (re-exported: `summarize_samples`,
`filter_uncertain`) and the residual arithmetic from `lidarup_jax.diffusion.prior`.

Noise: by default every draw comes from the per-sample keys (`per_sample_keys`). Both jitted
samplers also take ``noises=``, an array holding every standard-normal draw in the order the
authors' code draws them, which replaces the keys (for parity checks against recorded runs,
or for a caller's own random numbers); ``None`` (the default) is an empty pytree, so the
default path compiles exactly as without the option. ``return_trajectory=True`` also returns
the state after every step. ``config.diffusion.clamp_output`` (default True, as the authors'
scripts) clamps the final sample to [-1, 1]; known pixels kept exactly are never touched by it.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from lidarup_jax.checks import positive_int
from lidarup_jax.diffusion import schedule as diffusion
from lidarup_jax.diffusion.keys import DEFAULT_KEY_SEED, per_sample_keys, sample_keys
from lidarup_jax.diffusion.masks import upsample_mask
from lidarup_jax.diffusion.prior import compose, compute_prior, residual, residual_clip
from lidarup_jax.diffusion.summary import filter_uncertain, summarize_samples
from lidarup_jax.diffusion.validity import add_validity, read_generated
from lidarup_jax.model.denoiser import denoise_cached, precompute_coord_term, precompute_winograd_planes
from lidarup_jax.model.params import ModelParams

__all__ = [
    "DEFAULT_KEY_SEED",
    "per_sample_keys",
    "upsample",
    "inpaint",
    "repaint",
    "repaint_schedule",
    "repaint_draw_index",
    "sample_inpaint",
    "sample_repaint",
    "validate_image",
    "upsample_samples",
    "summarize_samples",
    "filter_uncertain",
]

def _noise(keys, counter, shape):
    """Standard normal noise (B, *shape) with sample b drawn from fold_in(keys[b], counter)."""
    return jax.vmap(lambda k: jax.random.normal(jax.random.fold_in(k, counter), shape, jnp.float32))(keys)


def validate_image(image, name: str, channels: int, width: int | None = None):
    """Check an image batch (B, H, W, C) or single image (H, W, C); return (batched, was_single).

    Raises ValueError for wrong rank, channel count or width, non-finite values, or values
    outside the normalised range [-1, 1].
    """
    arr = jnp.asarray(image)
    if arr.ndim not in (3, 4):
        raise ValueError(f"{name}: expected shape (H, W, {channels}) or (B, H, W, {channels}), got {tuple(arr.shape)}")
    single = arr.ndim == 3
    if single:
        arr = arr[None]
    if arr.shape[-1] != channels:
        raise ValueError(f"{name}: expected {channels} channels (depth, reflectance) in the last axis, got shape {tuple(arr.shape)}")
    if width is not None and arr.shape[2] != width:
        raise ValueError(f"{name}: width {arr.shape[2]} does not match the model's {width} columns")
    if arr.shape[0] == 0 or arr.shape[1] == 0:
        raise ValueError(f"{name}: empty image batch {tuple(arr.shape)}")
    arr = arr.astype(jnp.float32)
    finite, lo, hi = jax.device_get((jnp.all(jnp.isfinite(arr)), jnp.min(arr), jnp.max(arr)))
    if not finite:
        raise ValueError(f"{name}: contains NaN or inf")
    if lo < -1.0 - 1e-5 or hi > 1.0 + 1e-5:
        raise ValueError(
            f"{name}: values must be normalised to [-1, 1] (got [{lo:.4g}, {hi:.4g}]); "
            "use lidarup_jax.geometry.projection.scan_to_image to make a range image from points"
        )
    return arr, single


def _validate_steps(steps, name: str = "steps", where: str = "sampling"):
    return positive_int(steps, name, where=where)


# --------------------------------------------------------------------------------------------
# Conditional sampler (the paper's method)
# --------------------------------------------------------------------------------------------


def _check_noises(noises, shape, what: str):
    """`noises` as float32 of exactly `shape` (a ValueError naming the expected layout if not)."""
    noises = jnp.asarray(noises)
    if tuple(noises.shape) != tuple(shape):
        raise ValueError(f"noises: expected shape {tuple(shape)} ({what}), got {tuple(noises.shape)}")
    if not jnp.issubdtype(noises.dtype, jnp.floating):
        raise ValueError(f"noises: expected a float array, got dtype {noises.dtype}")
    return noises.astype(jnp.float32)


@partial(jax.jit, static_argnames=("steps", "return_trajectory", "reading"))
def sample_inpaint(params: ModelParams, x_known, mask, keys, *, steps: int, noises=None, return_trajectory: bool = False,
                   reading: str = "drop"):  # fmt: skip
    """Jitted conditional reverse diffusion with in-loop mask blending.

    Args:
      params: the model bundle.
      x_known: (B, H, W, C) known image (values under mask = 1 are ignored).
      mask: (B, H, W) float/bool, 1 where pixels are generated.
      keys: (B,) per-sample PRNG keys (see `per_sample_keys`); unused (may be None) when
        `noises` is given.
      steps: reverse steps (static).
      noises: optional (steps + 1, B, H, W, C) standard-normal draws replacing the keys:
        ``noises[0]`` is the initial x_1 (used on the generated pixels) and ``noises[k + 1]``
        the noise of step k (t_k -> t_{k+1}), the order of the authors' `conditional_sample`.
      return_trajectory: also return the chain after every step (static; off by default).
      reading: for a model with a validity channel, "drop" (no return where it says so),
        "keep" (every surface): `lidarup_jax.diffusion.validity.read_validity` (static); or
        "raw": the (B, H, W, 3) sample with its validity channel, to read both ways from one chain.
    Returns:
      (B, H, W, C) float32 sample; pixels with mask = 0 equal x_known exactly. With
      `return_trajectory`, a pair (sample, trajectory) where trajectory (steps, B, H, W, C) is x
      after each step's blend, before the final clamp (for a residual model: image − prior).
    """
    cfg = params.config.diffusion
    x_image = x_known
    if params.config.model.validity_channel:  # the chain runs on (depth, reflectance, validity)
        x_known = add_validity(x_known, params.config.image)
    step_fn = diffusion.reverse_step(cfg)
    logsnr = diffusion.logsnr_schedule(diffusion.time_grid(steps), cfg)  # (steps + 1,)
    generate = mask[..., None] > 0.5  # (B, H, W, 1)
    shape = x_known.shape[1:]
    batch = x_known.shape[0]
    prior = compute_prior(params.config.model.prior, x_known, mask, params.config.image)
    # residual model: the chain runs on image - prior, which is exactly 0 on known pixels
    target_known, clip = residual(x_known, prior), residual_clip(prior, cfg.clip_x0)
    if noises is None:  # the default: draw k comes from fold_in(keys[b], k)
        first = _noise(keys, 0, shape)

        def draw(counter):
            return _noise(keys, counter, shape)

    else:
        noises = _check_noises(noises, (steps + 1,) + tuple(x_known.shape), "steps + 1 draws: initial, then one per step")
        first = noises[0]

        def draw(noise):
            return noise

    x = jnp.where(generate, first, target_known)
    # loop-invariant: computed once, outside the scan
    coord_term, planes = precompute_coord_term(params), precompute_winograd_planes(params)

    def body(x, inputs):
        logsnr_t, logsnr_s, step_noise = inputs
        out = denoise_cached(params, coord_term, x, jnp.full((batch,), logsnr_t), prior=prior, winograd_planes=planes)
        eps = diffusion.eps_from_output(out, x, logsnr_t, cfg.prediction)
        x = step_fn(x, eps, logsnr_t, logsnr_s, draw(step_noise), clip)
        x = jnp.where(generate, x, target_known)
        return x, (x if return_trajectory else None)

    # the per-step input is step k's key counter or its recorded draw (traced last, as before the seam)
    x, trajectory = jax.lax.scan(body, x, (logsnr[:-1], logsnr[1:], jnp.arange(1, steps + 1) if noises is None else noises[1:]))
    # known pixels: x_known exactly (no prior, no clamp: the last blend already put them there)
    x = jnp.where(generate, compose(x, prior, clamp=cfg.clamp_output), x_known)
    if reading != "raw":
        x = read_generated(x, x_image, generate, reading)
    return (x, trajectory) if return_trajectory else x


def inpaint(params: ModelParams, image, mask, steps: int = 8, *, key=None, reading: str = "drop"):
    """Fill the pixels where `mask` is 1, keeping the others exactly.

    Args:
      params: model bundle from `init_params` / `restore_params`.
      image: (H, W, 2) or (B, H, W, 2) normalised range image at the model's resolution.
      mask: (H, W) or (B, H, W), 1 = generate, 0 = keep (or a bool array).
      steps: reverse diffusion steps (the paper: 8).
      key: PRNG key (sample b uses fold_in(key, b)) or a (B,) array of per-sample keys;
        default `jax.random.key(DEFAULT_KEY_SEED)`.
      reading: as for `upsample` ("drop" or "keep"; only a validity-channel model reads it).
    Returns:
      An image of the input's shape.
    """
    steps = _validate_steps(steps, where="inpaint")
    spec = params.config.image
    x, single = validate_image(image, "image", params.config.model.image_channels, spec.width)
    if x.shape[1] != spec.height:
        raise ValueError(f"image: height {x.shape[1]} does not match the model's {spec.height} rows")
    m = jnp.asarray(mask)
    if m.ndim == 2:
        m = jnp.broadcast_to(m[None], x.shape[:3])
    if m.shape != x.shape[:3]:
        raise ValueError(f"mask: expected shape {x.shape[1:3]} or {x.shape[:3]}, got {tuple(m.shape)}")
    out = sample_inpaint(params, x, m.astype(jnp.float32), per_sample_keys(key, x.shape[0]), steps=steps, reading=reading)
    return out[0] if single else out


def _dense_from_sparse(params: ModelParams, sparse_img, ratio):
    spec = params.config.image
    x, single = validate_image(sparse_img, "sparse_img", params.config.model.image_channels, spec.width)
    rows = x.shape[1]
    if ratio is None:
        if spec.height % rows:
            raise ValueError(
                f"sparse_img: {rows} rows do not divide the model's {spec.height} rows; pass ratio= explicitly"
            )
        ratio = spec.height // rows
    ratio = positive_int(ratio, "ratio", where="upsample")
    if -(-spec.height // ratio) != rows:
        raise ValueError(
            f"sparse_img: {rows} rows at ratio {ratio} cannot fill {spec.height} rows (expected {-(-spec.height // ratio)} rows)"
        )
    dense = jnp.zeros((x.shape[0], spec.height, spec.width, x.shape[3]), jnp.float32).at[:, ::ratio].set(x)
    mask = jnp.broadcast_to(upsample_mask(spec.height, spec.width, ratio)[None], dense.shape[:3])
    return dense, mask, single, ratio


def upsample(params: ModelParams, sparse_img, steps: int = 8, *, key=None, ratio: int | None = None, reading: str = "drop"):
    """Upsample a sparse range image by an integer factor in rows.

    Args:
      params: model bundle (carries the static config: resolution, network, schedule).
      sparse_img: (H/r, W, 2) or (B, H/r, W, 2) normalised low-resolution scan (channels depth,
        reflectance in [-1, 1]; invalid pixels -1), where H, W are the model's resolution.
      steps: reverse diffusion steps (the paper: 8).
      key: PRNG key, default `jax.random.key(DEFAULT_KEY_SEED)`; sample b of a batch draws its
        noise from fold_in(key, b), so results do not depend on how scans are batched. A (B,)
        array of keys gives each sample its own.
      ratio: the row factor r (inferred from the shapes when None).
      reading: a model with a validity channel says "no return" where it expects none
        ("drop", the sensor's look) or keeps every surface ("keep", a dense image); others
        ignore it.
    Returns:
      (H, W, 2) or (B, H, W, 2); rows 0, r, 2r, ... equal the input bit for bit.
    """
    steps = _validate_steps(steps, where="upsample")
    dense, mask, single, _ = _dense_from_sparse(params, sparse_img, ratio)
    out = sample_inpaint(params, dense, mask, per_sample_keys(key, dense.shape[0]), steps=steps, reading=reading)
    return out[0] if single else out


# --------------------------------------------------------------------------------------------
# RePaint (R2DM's upsampling with an unconditional model: the paper's main baseline)
# --------------------------------------------------------------------------------------------


def repaint_schedule(steps: int = 32, resamples: int = 10, jump: int = 1):
    """The RePaint time schedule as transitions between levels of linspace(1, 0, steps + 1).

    Follows RePaint's jump schedule: going down one level at a time, and at every level but
    the start and the end, `resamples - 1` times jump `jump` levels up (re-noising) and come
    back down. With the defaults (32, 10, 1) there are 311 down transitions (network calls).

    Returns:
      (t_from, t_to) float32 arrays of equal length; a transition with t_to < t_from is a
      reverse (network) step, one with t_to > t_from a forward re-noising step.
    """
    steps, resamples, jump = (positive_int(v, n, where="repaint_schedule") for v, n in ((steps, "steps"), (resamples, "resamples"), (jump, "jump")))
    jumps = {j: resamples - 1 for j in range(0, steps - jump, jump)}
    level, levels = steps, []
    while level >= 1:
        level -= 1
        levels.append(level)
        if jumps.get(level, 0) > 0:
            jumps[level] -= 1
            for _ in range(jump):
                level += 1
                levels.append(level)
    levels.append(-1)
    t = (np.asarray(levels, np.float64) + 1.0) / steps  # level k <-> t = (k + 1) / steps
    return t[:-1].astype(np.float32), t[1:].astype(np.float32)


def repaint_draw_index(steps: int = 32, resamples: int = 10, jump: int = 1):
    """Where each transition of `repaint_schedule` takes its noise in a flat list of draws.

    The order is R2DM's `repaint` loop's (checked for jump = 1): draw 0 is the initial x_1;
    then, transition by transition, a reverse (network) step draws the known part's noise
    q(x_s | x_0) and then the ancestral step's noise, and a forward re-noising step draws one.
    There are 1 + 2 · (reverse steps) + (forward steps) draws in all (1 + 622 + 279 = 902
    for 32 × 10).

    Returns:
      (step_index, known_index): int32 arrays, one entry per transition; ``known_index`` is -1
      for forward steps, which draw only one.
    """
    t_from, t_to = repaint_schedule(steps, resamples, jump)
    step_index = np.zeros(t_from.shape, np.int32)
    known_index = np.full(t_from.shape, -1, np.int32)
    n = 1
    for i, down in enumerate(t_to < t_from):
        if down:
            known_index[i], step_index[i] = n, n + 1
            n += 2
        else:
            step_index[i] = n
            n += 1
    return step_index, known_index


@partial(jax.jit, static_argnames=("steps", "resamples", "jump", "exact_known", "return_trajectory"))
def sample_repaint(
    params: ModelParams, x_known, mask, keys, *, steps: int, resamples: int, jump: int,
    noises=None, exact_known: bool = True, return_trajectory: bool = False,
):
    """Jitted RePaint: unconditional reverse steps with the known part re-noised to the current
    level, plus forward re-noising jumps; one `lax.scan` over all transitions.

    Args:
      params, x_known, mask, keys: as `sample_inpaint` (mask: 1 = generate, the opposite of
        R2DM's `repaint`, whose mask is 1 on known pixels).
      steps, resamples, jump: the schedule (`repaint_schedule`; static).
      noises: optional (D, B, H, W, C) standard-normal draws replacing the keys, in R2DM's
        order (see `repaint_draw_index`; D = 1 + 2 · reverse steps + forward steps).
      exact_known: True (default): the known pixels of the result equal x_known exactly.
        False: return them as R2DM does, noised to the last level (logsnr_max, so about
        x_known + 5.5e-4 · noise) and, like everything else, clamped if clamp_output.
      return_trajectory: also return x after every transition (static; off by default).
    Returns:
      (B, H, W, C) float32, or with `return_trajectory` a pair (sample, trajectory) whose
      trajectory (T, B, H, W, C) holds x after each of the T transitions of `repaint_schedule`
      before the final clamp; its entries where t_to < t_from are R2DM's ``return_all[1:]``.
    """
    cfg = params.config.diffusion
    t_from, t_to = repaint_schedule(steps, resamples, jump)
    lam_from = diffusion.logsnr_schedule(t_from, cfg)
    lam_to = diffusion.logsnr_schedule(t_to, cfg)
    is_down = jnp.asarray(t_to < t_from)
    generate = mask[..., None] > 0.5
    batch = x_known.shape[0]
    shape = x_known.shape[1:]
    n = t_from.shape[0]
    if noises is None:  # the default: transition k draws fold_in(keys[b], 2k) and 2k + 1
        x = _noise(keys, 0, shape)

        def draw_step(counter):
            return _noise(keys, 2 * counter, shape)

        def draw_known(counter):
            return _noise(keys, 2 * counter + 1, shape)

    else:
        step_index, known_index = repaint_draw_index(steps, resamples, jump)
        total = 1 + int(np.sum(t_to < t_from)) * 2 + int(np.sum(t_to > t_from))
        noises = _check_noises(noises, (total,) + tuple(x_known.shape), "R2DM's draw order, see repaint_draw_index")
        x = noises[0]

        def draw_step(index):
            return noises[index[0]]

        def draw_known(index):
            return noises[index[1]]

    coord_term, planes = precompute_coord_term(params), precompute_winograd_planes(params)

    def down(x, lam_t, lam_s, source):
        out = denoise_cached(params, coord_term, x, jnp.full((batch,), lam_t), winograd_planes=planes)
        eps = diffusion.eps_from_output(out, x, lam_t, cfg.prediction)
        x_unknown = diffusion.ancestral_step(x, eps, lam_t, lam_s, draw_step(source), cfg.clip_x0)
        x_known_s = diffusion.q_sample(x_known, lam_s, draw_known(source))
        return jnp.where(generate, x_unknown, x_known_s)

    def up(x, lam_s, lam_t, source):
        return diffusion.q_sample_from(x, lam_s, lam_t, draw_step(source))

    def body(x, inputs):
        lam_a, lam_b, down_flag, source = inputs
        x = jax.lax.cond(down_flag, down, up, x, lam_a, lam_b, source)
        return x, (x if return_trajectory else None)

    if noises is None:
        sources = jnp.arange(1, n + 1)
    else:
        sources = (jnp.asarray(step_index), jnp.asarray(np.maximum(known_index, 0)))
    x, trajectory = jax.lax.scan(body, x, (lam_from, lam_to, is_down, sources))
    if cfg.clamp_output:
        x = jnp.clip(x, -1.0, 1.0)
    if exact_known:
        x = jnp.where(generate, x, x_known)
    return (x, trajectory) if return_trajectory else x


def repaint(
    params: ModelParams, sparse_img, steps: int = 32, resamples: int = 10, jump: int = 1, *, key=None, ratio=None,
    exact_known: bool = True,
):
    """R2DM-style upsampling with an unconditional model and RePaint.

    Args:
      params: an unconditional model bundle (config "r2dm" or a converted R2DM checkpoint).
      sparse_img: (H/r, W, 2) or (B, H/r, W, 2) normalised sparse scan, as for `upsample`.
      steps, resamples, jump: RePaint schedule (R2DM: 32, 10, 1 -> 311 network evaluations).
      exact_known: keep the known rows exactly (default); False returns them as R2DM does,
        noised to the last level (about ±2e-3 off the input).
    Returns:
      (H, W, 2) or (B, H, W, 2) with the known rows equal to the input exactly (by default).
    """
    steps = _validate_steps(steps, where="repaint")
    dense, mask, single, _ = _dense_from_sparse(params, sparse_img, ratio)
    out = sample_repaint(
        params, dense, mask, per_sample_keys(key, dense.shape[0]), steps=steps,
        resamples=_validate_steps(resamples, "resamples", "repaint"), jump=_validate_steps(jump, "jump", "repaint"),
        exact_known=bool(exact_known),
    )
    return out[0] if single else out


# --------------------------------------------------------------------------------------------
# Uncertainty from several samples
# --------------------------------------------------------------------------------------------


def upsample_samples(params: ModelParams, sparse_img, steps: int = 8, num_samples: int = 4, *, key=None, ratio=None,
                     reading: str = "drop"):  # fmt: skip
    """K independent upsampled samples of each scan, drawn in ONE batched sampler call.

    Args:
      sparse_img: (H/r, W, 2) or (B, H/r, W, 2) as for `upsample`; num_samples: K >= 1;
      reading: as for `upsample`.
    Returns:
      (K, B, H, W, 2) samples (B = 1 for a single image); known rows equal the input in all.
    """
    steps = _validate_steps(steps, where="upsample_samples")
    k = positive_int(num_samples, "num_samples", where="upsample_samples")
    dense, mask, _, _ = _dense_from_sparse(params, sparse_img, ratio)
    b = dense.shape[0]
    tiled = jnp.tile(dense, (k, 1, 1, 1))
    # sample j of scan b uses fold_in(fold_in(key, b), j) (`keys.sample_keys`): independent of K's batching
    keys = jnp.swapaxes(sample_keys(per_sample_keys(key, b), k), 0, 1).reshape(-1)  # (K * B,), sample-major
    out = sample_inpaint(params, tiled, jnp.tile(mask, (k, 1, 1)), keys, steps=steps, reading=reading)
    return out.reshape((k, b) + dense.shape[1:])

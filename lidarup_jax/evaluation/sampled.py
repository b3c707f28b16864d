"""The sampled methods' batched calls: our conditional model and R2DM's unconditional RePaint.

Both take the ground truth of a batch (only its kept rows are read), the scans' indices in the
source and a seed, and derive each sample's key with `lidarup_jax.evaluation.keys.scan_keys`;
the samplers draw each sample's noise from its own key only, so scan i of a batch equals
``sampling.upsample(params, sparse_i[None], N, key=sample_key(seed, "ours", i)[None])`` up to
float rounding of the batched network.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from lidarup_jax.checks import positive_int
from lidarup_jax.diffusion import sampling
from lidarup_jax.evaluation.inputs import known_and_mask
from lidarup_jax.evaluation.keys import scan_keys

__all__ = ["sample_ours", "sample_r2dm", "repaint_nfe"]


def _flat(known, mask, keys):
    """Repeat each scan K times (scan-major) to match the flattened (B·K,) keys."""
    k = keys.shape[1]
    return jnp.repeat(known, k, axis=0), jnp.repeat(mask, k, axis=0), keys.reshape(-1)


@functools.partial(jax.jit, static_argnames=("steps", "reading"))
def _ours_batch(params, known, mask, keys, *, steps: int, reading: str = "drop"):
    b, k = keys.shape
    x, m, kk = _flat(known, mask, keys)
    out = sampling.sample_inpaint(params, x, m, kk, steps=steps, reading=reading)  # each sample's noise: its own key
    return out.reshape((b, k) + out.shape[1:])  # (B, K, H, W, C): C = 3 for a raw validity-channel sample


@functools.partial(jax.jit, static_argnames=("steps", "resamples", "jump"))
def _r2dm_batch(params, known, mask, keys, *, steps: int, resamples: int, jump: int):
    b, k = keys.shape
    x, m, kk = _flat(known, mask, keys)
    out = sampling.sample_repaint(params, x, m, kk, steps=steps, resamples=resamples, jump=jump)
    return out.reshape((b, k) + known.shape[1:])


def _check_model(params, gt, where: str, what: str):
    spec = params.config.image
    if tuple(gt.shape[1:3]) != (spec.height, spec.width):
        raise ValueError(
            f"{where}: {what} model works on {spec.height}x{spec.width} images but the scans are "
            f"{gt.shape[1]}x{gt.shape[2]}; project the scans with the model's ImageSpec"
        )


def sample_ours(params, gt, scan_indices, steps: int, *, ratio: int, seed: int = 0, num_samples: int = 1,
                reading: str = "drop"):  # fmt: skip
    """Upsample rows 0, r, 2r, … of each ground-truth scan with the conditional model.

    Args:
      params: conditional `ModelParams`.
      gt: (B, H, W, 2) normalised ground-truth images (only the kept rows are read).
      scan_indices: (B,) ints, each scan's index in its source (keys; see the module docstring).
      steps: reverse steps; ratio: row factor; seed: base seed; num_samples: K;
      reading: "drop" or "keep" for a model with a validity channel (`sampling.upsample`), or
        "raw" for its (…, 3) samples with the validity channel (`validity.read_generated`).
    Returns:
      (B, K, H, W, 2) float32 numpy samples ((B, K, H, W, 3) raw); kept rows equal `gt` exactly.
    """
    gt = np.asarray(gt, np.float32)
    _check_model(params, gt, "sample_ours", "the 'ours'")
    steps = positive_int(steps, "steps", where="sample_ours")
    known, mask = known_and_mask(gt, ratio)
    keys = scan_keys(seed, "ours", scan_indices, num_samples)
    return np.asarray(_ours_batch(params, jnp.asarray(known), jnp.asarray(mask), keys, steps=steps, reading=reading))


def sample_r2dm(params, gt, scan_indices, *, ratio: int, seed: int = 0, steps: int = 32, resamples: int = 10, jump: int = 1):
    """R2DM's upsampling (unconditional model + RePaint) of each scan; (B, H, W, 2) numpy."""
    gt = np.asarray(gt, np.float32)
    _check_model(params, gt, "sample_r2dm", "the 'r2dm'")
    known, mask = known_and_mask(gt, ratio)
    keys = scan_keys(seed, "r2dm", scan_indices, 1)
    out = _r2dm_batch(params, jnp.asarray(known), jnp.asarray(mask), keys, steps=int(steps), resamples=int(resamples), jump=int(jump))
    return np.asarray(out)[:, 0]


def repaint_nfe(steps: int = 32, resamples: int = 10, jump: int = 1) -> int:
    """Network evaluations of a RePaint schedule (R2DM's 32 × 10, jump 1 → 311)."""
    t_from, t_to = sampling.repaint_schedule(steps, resamples, jump)
    return int(np.sum(t_to < t_from))

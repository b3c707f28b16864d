"""The one derivation of per-scan and per-sample PRNG keys, shared by the sampler, the evaluation
and the point-cloud API.

Scan ``i`` of a run with run key ``key`` uses ``fold_in(key, i)``; its sample ``k`` (of K) uses
``fold_in(fold_in(key, i), k)``. A result therefore depends only on (run key, scan index, sample
index): not on the batch a scan lands in, the padding of that batch, or the number of devices.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

DEFAULT_KEY_SEED = 0  # `key=None` means jax.random.key(DEFAULT_KEY_SEED): deterministic by default


def as_key(key):
    """A typed PRNG key from None (the default key 0), a typed key, or legacy uint32 key data."""
    if key is None:
        return jax.random.key(DEFAULT_KEY_SEED)
    if not jnp.issubdtype(key.dtype, jax.dtypes.prng_key):  # legacy uint32 key data, (2,) or (B, 2)
        key = jax.random.wrap_key_data(jnp.asarray(key, jnp.uint32))
    return key


def _indices(indices, where: str) -> np.ndarray:
    idx = np.asarray(indices, np.int64).reshape(-1)
    if idx.size == 0:
        raise ValueError(f"{where}: no scan indices")
    if np.any(idx < 0) or np.any(idx >= 2**31):
        raise ValueError(f"{where}: scan indices must lie in [0, 2**31), got {idx.min()}..{idx.max()}")
    return idx


def scan_keys(key, indices: Sequence[int]):
    """(len(indices),) keys: ``fold_in(key, i)`` for each scan index i (`key`: one key or None).

    The shape depends only on ``len(indices)``, so a long run (a recording, batch after batch)
    compiles this once rather than once per batch.
    """
    base = as_key(key)
    if base.ndim != 0:
        raise ValueError(f"scan_keys: need one key for the run, got a key array of shape {base.shape}")
    idx = _indices(indices, "scan_keys")
    return jax.vmap(lambda i: jax.random.fold_in(base, i))(jnp.asarray(idx, jnp.int32))


def per_sample_keys(key, batch: int):
    """(B,) keys for a batch: sample b uses ``fold_in(key, b)`` (= ``scan_keys(key, range(B))``).

    `key` may be one key (or None for the default) or already a (B,) key array, which is
    returned unchanged, so a caller can reproduce sample b alone by passing ``keys[b:b+1]``.
    """
    key = as_key(key)
    if key.ndim == 1:
        if key.shape[0] != batch:
            raise ValueError(f"per_sample_keys: got {key.shape[0]} per-sample keys for a batch of {batch}")
        return key
    return scan_keys(key, np.arange(batch))


def sample_keys(scan_key_array, num_samples: int):
    """(B, K) keys from (B,) per-scan keys: sample k of scan b uses ``fold_in(keys[b], k)``."""
    ks = jnp.arange(int(num_samples), dtype=jnp.uint32)
    return jax.vmap(lambda kb: jax.vmap(lambda k: jax.random.fold_in(kb, k))(ks))(scan_key_array)

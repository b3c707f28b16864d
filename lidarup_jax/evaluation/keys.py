"""Sampling keys of the evaluation: one key stream per sampled method, one key per scan and sample.

Every sample's key is derived from the seed, the method and the *scan's index in the source*::

    run key  = fold_in(key(seed), KEY_TAGS[method])
    scan i   = fold_in(run key, i)               (lidarup_jax.diffusion.keys.scan_keys)
    sample k = fold_in(scan key, k)              (lidarup_jax.diffusion.keys.sample_keys)

so a scan's result does not depend on the batch size, on which scans share its batch, or on
padding. The same key is used for every step count (common random numbers across ``ours@N``),
and sample 0 of the K uncertainty samples is the single-sample prediction itself.
"""

from __future__ import annotations

import jax

from lidarup_jax.diffusion import keys

__all__ = ["KEY_TAGS", "run_key", "sample_key", "scan_keys"]

KEY_TAGS = {"ours": 1, "r2dm": 2}  # sampled method -> the tag its key stream is folded with


def run_key(seed: int, method: str):
    """The key of one sampled method's whole run: ``fold_in(key(seed), KEY_TAGS[method])``."""
    if method not in KEY_TAGS:
        raise ValueError(f"run_key: {method!r} is not a sampled method; sampled: {tuple(KEY_TAGS)}")
    return jax.random.fold_in(jax.random.key(int(seed)), KEY_TAGS[method])


def scan_keys(seed: int, method: str, scan_indices, num_samples: int = 1):
    """(B, K) keys: ``sample_key(seed, method, scan_indices[b], k)`` for k < K."""
    return keys.sample_keys(keys.scan_keys(run_key(seed, method), scan_indices), num_samples)


def sample_key(seed: int, method: str, scan_index: int, sample_index: int = 0):
    """The PRNG key of one sample of one scan (see the module docstring)."""
    return scan_keys(seed, method, [int(scan_index)], int(sample_index) + 1)[0, int(sample_index)]

"""Data parallelism with `jax.sharding`, and multi-host start-up through `jax.distributed`.

One 1-D device mesh with axis "data" spans every device of every process. Batches are sharded
along "data"; parameters and optimiser state are replicated (`state_sharding` is the one seam
to change for sharding them later). The same jitted step runs on 1 CPU, 8 GPUs or many hosts:
XLA inserts the gradient all-reduce.

Multi-host: call `initialize_distributed(...)` before anything touches devices. Each process
feeds its own slice of the global batch (`process_batch_size`), and
`global_batch_from_local` assembles the global array.
"""

from __future__ import annotations

import os
from typing import Optional

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from lidarup_jax.checks import positive_int
from lidarup_jax.diffusion.sampling import _dense_from_sparse, _validate_steps, per_sample_keys, sample_inpaint

__all__ = [
    "DATA_AXIS",
    "initialize_distributed",
    "data_mesh",
    "batch_sharding",
    "replicated",
    "state_sharding",
    "check_batch_divisible",
    "process_batch_size",
    "global_batch_from_local",
    "place_state",
    "jit_sharded_train_step",
    "shard_batch_for_inference",
    "upsample_sharded",
    "is_main_process",
]

DATA_AXIS = "data"

# Environment variables read when flags are not given (besides JAX's own auto-detection of
# SLURM, Open MPI and Cloud TPU environments).
ENV_COORDINATOR = "LIDARUP_COORDINATOR_ADDRESS"
ENV_NUM_PROCESSES = "LIDARUP_NUM_PROCESSES"
ENV_PROCESS_ID = "LIDARUP_PROCESS_ID"


def initialize_distributed(
    coordinator_address: Optional[str] = None,
    num_processes: Optional[int] = None,
    process_id: Optional[int] = None,
    *,
    cpu_collectives: str = "gloo",
) -> bool:
    """Start JAX's distributed runtime when this is a multi-process run; return whether it did.

    Values come from the arguments, else from LIDARUP_COORDINATOR_ADDRESS /
    LIDARUP_NUM_PROCESSES / LIDARUP_PROCESS_ID, else JAX's auto-detection (SLURM, Open MPI,
    TPU pods) when it finds a cluster. A single process with nothing set does nothing.
    For CPU processes the cross-process collectives use `cpu_collectives` (gloo).
    """
    coordinator_address = coordinator_address or os.environ.get(ENV_COORDINATOR)
    if num_processes is None and os.environ.get(ENV_NUM_PROCESSES):
        num_processes = int(os.environ[ENV_NUM_PROCESSES])
    if process_id is None and os.environ.get(ENV_PROCESS_ID):
        process_id = int(os.environ[ENV_PROCESS_ID])
    cluster_env = any(v in os.environ for v in ("SLURM_JOB_ID", "OMPI_COMM_WORLD_SIZE", "TPU_WORKER_HOSTNAMES"))
    if coordinator_address is None and num_processes is None and not cluster_env:
        return False
    if num_processes is not None:
        positive_int(num_processes, "num_processes", where="initialize_distributed")
    if num_processes is not None and process_id is not None and not 0 <= process_id < num_processes:
        raise ValueError(f"process_id {process_id} is outside [0, {num_processes})")
    if num_processes == 1 and coordinator_address is None:
        return False
    try:
        jax.config.update("jax_cpu_collectives_implementation", cpu_collectives)
    except Exception:  # option absent in some versions; GPUs/TPUs do not need it
        pass
    jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes, process_id=process_id)
    return True


def is_main_process() -> bool:
    """True on process 0 (the one that logs and draws figures)."""
    return jax.process_index() == 0


def data_mesh(devices=None) -> Mesh:
    """1-D mesh over `devices` (default: all devices of all processes) with axis "data"."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (DATA_AXIS,))


def batch_sharding(mesh: Mesh) -> NamedSharding:
    """Leading (batch) axis split over "data"."""
    return NamedSharding(mesh, P(DATA_AXIS))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def state_sharding(state, mesh: Mesh):
    """Sharding of the train state: replicated everywhere (the seam for FSDP-style sharding)."""
    return jax.tree_util.tree_map(lambda _: replicated(mesh), state)


def check_batch_divisible(global_batch: int, mesh: Mesh) -> None:
    n = mesh.devices.size
    if global_batch % n:
        raise ValueError(
            f"global batch size {global_batch} does not divide over {n} devices; "
            f"use a multiple of {n} (e.g. {max(n, (global_batch // n) * n) or n})"
        )


def process_batch_size(global_batch: int, mesh: Mesh) -> int:
    """This process's share of the global batch (validated)."""
    check_batch_divisible(global_batch, mesh)
    return global_batch // jax.process_count()


def global_batch_from_local(local_batch, mesh: Mesh):
    """Assemble the global sharded array from this process's (B_local, ...) numpy batch."""
    return jax.make_array_from_process_local_data(batch_sharding(mesh), np.asarray(local_batch))


def _place_leaf(x, sharding):
    if jax.process_count() == 1:
        return jax.device_put(x, sharding)
    if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
        data = jax.make_array_from_process_local_data(sharding, np.asarray(jax.random.key_data(x)))
        return jax.jit(jax.random.wrap_key_data, out_shardings=sharding)(data)
    # Every process holds the same full value; assemble the global (replicated) array from it.
    return jax.make_array_from_process_local_data(sharding, np.asarray(x))


def place_state(state, mesh: Mesh):
    """Put the train state on the mesh with `state_sharding` (replicated). In a multi-process
    run every process must pass the same values (same seed or the same restored checkpoint)."""
    return jax.tree_util.tree_map(_place_leaf, state, state_sharding(state, mesh))


def jit_sharded_train_step(step_fn, state, mesh: Mesh):
    """`step_fn(state, images) -> (state, metrics)` jitted over the mesh, state donated.

    The state keeps its (replicated) sharding; metrics come back replicated.
    """
    s_sharding = state_sharding(state, mesh)
    return jax.jit(
        step_fn,
        in_shardings=(s_sharding, batch_sharding(mesh)),
        out_shardings=(s_sharding, replicated(mesh)),
        donate_argnums=(0,),
    )


def shard_batch_for_inference(x, mesh: Mesh):
    """Pad a (B, ...) batch to a multiple of the local device count and shard it.

    Returns (sharded array, B) — slice the result back to [:B].
    """
    x = jnp.asarray(x)
    n = mesh.devices.size
    b = x.shape[0]
    pad = (-b) % n
    if pad:
        x = jnp.concatenate([x, jnp.repeat(x[-1:], pad, axis=0)], axis=0)
    return jax.device_put(x, batch_sharding(mesh)), b


def upsample_sharded(params, sparse_img, steps: int = 8, *, key=None, ratio=None, mesh: Optional[Mesh] = None):
    """`upsample` of a batch spread over all local devices (for throughput).

    Args:
      params: ModelParams (replicated onto the devices); sparse_img: (B, H/r, W, 2).
      mesh: default a mesh over `jax.local_devices()`.
    Returns:
      (B, H, W, 2), equal (to float tolerance) to `upsample` on one device with the same key.
    """
    steps = _validate_steps(steps, where="upsample_sharded")
    mesh = data_mesh(jax.local_devices()) if mesh is None else mesh
    dense, mask, single, _ = _dense_from_sparse(params, sparse_img, ratio)
    dense_s, b = shard_batch_for_inference(dense, mesh)
    mask_s, _ = shard_batch_for_inference(mask, mesh)
    keys = per_sample_keys(key, b)
    pad = dense_s.shape[0] - b
    if pad:  # padding samples reuse the last key; their results are dropped
        keys = jnp.concatenate([keys, jnp.repeat(keys[-1:], pad, axis=0)])
    keys = jax.device_put(keys, batch_sharding(mesh))
    params_r = jax.device_put(params, replicated(mesh))
    out = sample_inpaint(params_r, dense_s, mask_s, keys, steps=steps)[:b]
    return out[0] if single else out

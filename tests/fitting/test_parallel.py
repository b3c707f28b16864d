"""Sharding helpers: sharded inference equals single-device inference; batch divisibility."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from lidarup_jax.fitting import parallel

REPO = Path(__file__).resolve().parents[2]

SCRIPT = textwrap.dedent(
    """
    import jax, numpy as np
    from helpers import micro_config
    from lidarup_jax.fitting import parallel
    from lidarup_jax.diffusion import sampling
    from lidarup_jax.model.denoiser import init_params
    assert jax.device_count() == 4, jax.devices()
    params = init_params(micro_config("c"), jax.random.key(0))
    params = params.replace(weights=jax.tree_util.tree_map(lambda w: w + 0.01, params.weights))
    sparse = np.random.default_rng(0).uniform(-1, 1, (3, 4, 64, 2)).astype(np.float32)
    key = jax.random.key(3)
    one = np.asarray(sampling.upsample(params, sparse, steps=2, key=key))
    out = parallel.upsample_sharded(params, sparse, steps=2, key=key)
    assert out.shape == one.shape, (out.shape, one.shape)
    np.testing.assert_allclose(np.asarray(out), one, atol=2e-4)  # float32 tolerance: different XLA partitions
    np.testing.assert_array_equal(np.asarray(out)[:, ::4], sparse)
    print("OK")
    """
)


def _run_on_4_cpu_devices(script: str):
    env = dict(os.environ, XLA_FLAGS=f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip(), JAX_PLATFORMS="cpu",
               PYTHONPATH=os.pathsep.join([str(REPO / "tests"), str(REPO)]))
    res = subprocess.run([sys.executable, "-c", script], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "OK" in res.stdout, res.stderr[-3000:]


def test_sharded_upsample_matches_single_device():
    _run_on_4_cpu_devices(SCRIPT)


DIVISIBILITY_SCRIPT = textwrap.dedent(
    """
    import jax, pytest
    from lidarup_jax.fitting import parallel
    mesh = parallel.data_mesh()
    assert mesh.devices.size == 4, jax.devices()
    parallel.check_batch_divisible(12, mesh)
    assert parallel.process_batch_size(8, mesh) == 8  # one process feeds the whole global batch
    for bad in (1, 5, 6):
        with pytest.raises(ValueError, match="global batch size %d does not divide over 4 devices" % bad):
            parallel.check_batch_divisible(bad, mesh)
    with pytest.raises(ValueError, match="does not divide"):
        parallel.process_batch_size(6, mesh)
    parallel.check_batch_divisible(5, parallel.data_mesh(jax.devices()[:1]))  # one device takes any batch
    print("OK")
    """
)


def test_batch_divisibility_error():
    """Run on 4 (forced) CPU devices, so that a batch that does not divide really is refused."""
    _run_on_4_cpu_devices(DIVISIBILITY_SCRIPT)


def test_single_process_needs_no_distributed_runtime(monkeypatch):
    for var in (parallel.ENV_COORDINATOR, parallel.ENV_NUM_PROCESSES, parallel.ENV_PROCESS_ID, "SLURM_JOB_ID", "OMPI_COMM_WORLD_SIZE"):
        monkeypatch.delenv(var, raising=False)
    assert parallel.initialize_distributed() is False
    with pytest.raises(ValueError, match="outside"):
        parallel.initialize_distributed("127.0.0.1:1", num_processes=2, process_id=5)

"""Shared fixtures: a micro model that compiles and runs in seconds on 2 CPU cores.

Test processes (and the subprocesses they start, which inherit the environment) compile with
LLVM's optimisation level 1 instead of XLA's default 2: the suite is dominated by compiling
micro networks, level 1 compiles them about 25 % faster, and the generated code runs as fast
(measured on a micro train step: 11 s vs 15 s to compile, 22 vs 23 ms per step). The level
changes how the machine code is optimised, not what it computes. An XLA_FLAGS that already
names a backend optimisation level is left alone.
"""

import os

if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --xla_backend_optimization_level=1".strip()

import jax  # noqa: E402  (after XLA_FLAGS: the backend reads them once)
import pytest  # noqa: E402

from helpers import micro_config


@pytest.fixture(scope="session")
def micro_params():
    from lidarup_jax.model.denoiser import init_params

    params = init_params(micro_config("c"), jax.random.key(0))
    # Give the zero-initialised output layers weights so samples depend on the network.
    return params.replace(weights=jax.tree_util.tree_map(lambda w: w + 0.01 * jax.numpy.cos(jax.numpy.arange(w.size).reshape(w.shape)), params.weights))


# Test files that take longest (seconds measured on 2 idle cores, 2026-12-21), run first: under
# pytest-xdist (`--dist loadfile --no-loadscope-reorder`, see pyproject.toml) each file stays on
# one worker, so starting the longest ones first keeps both workers busy to the end. Only the
# order changes; a file missing from the list runs after these, in collection order.
LONGEST_FIRST = (
    "diffusion/test_training.py",  # 180
    "fitting/test_campaign.py",  # 110 (subprocesses: start / stop / report)
    "experiments/test_train.py",  # 173
    "diffusion/test_sampling.py",  # 94
    "diffusion/test_sampling_parity.py",  # 65
    "test_regression.py",  # 61
    "r2dm/test_r2dm_import.py",  # 57
    "experiments/test_finetune.py",  # 51
    "apps/test_cli.py",  # 49
    "experiments/test_regress.py",  # 37
    "diffusion/test_masks.py",  # 36
    "experiments/test_distill.py",  # 33
    "model/test_cpu_conv.py",  # 60
    "model/test_unet.py",  # 30
    "evaluation/test_running.py",  # 27
    "model/test_model.py",  # 25
    "diffusion/test_training_parity.py",  # 25
)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    tests_dir = os.path.dirname(os.path.abspath(__file__))

    def file_rank(item):
        rel = os.path.relpath(str(item.path), tests_dir).replace(os.sep, "/")
        return rank.get(rel, len(rank))

    items.sort(key=file_rank)  # stable: the order within a file is kept

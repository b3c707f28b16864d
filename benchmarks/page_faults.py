"""Per-step wall time, kernel CPU time and minor page faults of the jitted training step, under
this process's glibc allocator settings: what `lidarup_jax.huge_pages` is for.

    python -m benchmarks.page_faults --config c --steps 6                      # the entry points' default
    LIDARUP_HUGE_PAGES=0 python -m benchmarks.page_faults --config c           # glibc's own defaults
    GLIBC_TUNABLES=glibc.malloc.hugetlb=1:glibc.malloc.arena_max=16 python -m benchmarks.page_faults   # huge pages only

Like the other entry points it restarts once with `huge_pages`' tunables unless they are set or
opted out, so the three lines above compare the settings (one process each; run them in turn,
more than once: these machines drift). Each step is timed around one call on one fixed batch of
random images (B, H, W, 2) at the config's full resolution, with ``getrusage`` before and after:
the kernel time and the faults are the whole process's, all threads. The median leaves out the
first step, which maps the heap. The peak resident memory is the process's, over its whole life.
"""

from __future__ import annotations

if __name__ == "__main__":  # before the heavy imports: the process may restart with glibc allocator tunables (huge_pages.py)
    from lidarup_jax.huge_pages import reexec_with_huge_pages

    reexec_with_huge_pages()

import argparse
import dataclasses
import os
import resource
import sys
import time

import numpy as np


@dataclasses.dataclass(frozen=True)
class StepUsage:
    """One step: wall time [s], kernel (system) CPU time [s], minor page faults."""

    wall_s: float
    kernel_s: float
    minor_faults: int


def measure_train_steps(config_name: str, *, steps: int, batch: int, width: int | None = None) -> list[StepUsage]:
    """`steps` calls of the jitted training step (state donated), each measured on its own."""
    import jax
    import jax.numpy as jnp

    from lidarup_jax.diffusion import training
    from lidarup_jax.model.config import load_config
    from lidarup_jax.model.denoiser import init_params

    config = load_config(config_name)
    if width is not None:
        config = dataclasses.replace(config, image=dataclasses.replace(config.image, width=width))
    spec = config.image
    images = jnp.asarray(np.random.default_rng(3).uniform(-1, 1, (batch, spec.height, spec.width, 2)), jnp.float32)
    state = training.init_train_state(config, jax.random.key(4), init_params(config, jax.random.key(0)))
    step = training.jit_train_step().lower(state, images).compile()
    usage = []
    for _ in range(steps):
        before, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        state, metrics = step(state, images)
        jax.block_until_ready(metrics["loss"])
        wall, after = time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF)
        usage.append(StepUsage(wall, after.ru_stime - before.ru_stime, after.ru_minflt - before.ru_minflt))
    return usage


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.page_faults", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", default="c", help="config name (default c)")
    p.add_argument("--steps", type=int, default=6, help="training steps to time, the first included (default 6)")
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--width", type=int, default=None, help="image width (default: the config's)")
    return p


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.steps < 2:
        raise SystemExit("benchmarks.page_faults: --steps must be at least 2 (the first step is left out of the median)")
    usage = measure_train_steps(args.config, steps=args.steps, batch=args.batch, width=args.width)
    print(f"config {args.config}, batch {args.batch}, training step; GLIBC_TUNABLES={os.environ.get('GLIBC_TUNABLES', '')}")
    print("| step | wall [s] | kernel [s] | minor faults |\n|--:|--:|--:|--:|")
    for i, u in enumerate(usage):
        print(f"| {i} | {u.wall_s:.3f} | {u.kernel_s:.3f} | {u.minor_faults:,} |")
    warm = usage[1:]
    print(f"median of steps 1-{len(usage) - 1}: wall {np.median([u.wall_s for u in warm]):.3f} s, kernel "
          f"{np.median([u.kernel_s for u in warm]):.3f} s, {int(np.median([u.minor_faults for u in warm])):,} faults; "
          f"peak resident memory {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20:.2f} GiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())

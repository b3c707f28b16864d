"""Sampling-speed benchmark: `python -m benchmarks.speed`.

Measures, for one config on the default JAX device:
  * cold and warm compile time of the 8-step sampler (two child processes sharing a fresh
    persistent compilation cache: the first fills it, the second reads it);
  * the network's FLOPs per forward (XLA cost analysis of one `denoise` call);
  * the machine's measured peak (a large float32 / bf16 matmul, in the same run);
  * steady-state latency (median over repeats after warm-up) of one forward and of `upsample`
    at each --steps, and of the RePaint baseline (311 network evaluations by default), at each
    --batch; FPS (= batch / latency), the FLOP floor (steps x FLOPs x batch / peak), achieved
    fraction of peak, scan overhead (steps-s latency / (steps x one forward));
  * peak memory (device allocator stats on GPU; process max RSS on CPU).

Examples::

    python -m benchmarks.speed --config c --steps 1 8 --batch 1 --no-repaint     # CPU, minutes
    python -m benchmarks.speed --config c --batch 1 32 --dtype float32 bfloat16 --json out.json  # GPU
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np


def _parser():
    p = argparse.ArgumentParser(prog="python -m benchmarks.speed", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--config", default="c", help="configuration name (default c = R2DM config H at 64x1024)")
    p.add_argument("--steps", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32, 64, 128], help="sampling steps to time")
    p.add_argument("--batch", type=int, nargs="+", default=[1, 4], help="batch sizes to time")
    p.add_argument("--dtype", nargs="+", default=["float32"], choices=["float32", "bfloat16"], help="compute dtypes")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats per measurement (median reported)")
    p.add_argument("--no-repaint", action="store_true", help="skip the RePaint baseline (311 evaluations)")
    p.add_argument("--repaint-steps", type=int, default=32)
    p.add_argument("--resamples", type=int, default=10)
    p.add_argument("--no-compile-check", action="store_true", help="skip the cold/warm compile measurement")
    p.add_argument("--json", default=None, help="write one JSON record per measurement to this path")
    p.add_argument("--child-compile", default=None, help=argparse.SUPPRESS)  # internal: cache dir
    return p


def _config(name: str, dtype: str):
    from lidarup_jax.config import load_config

    cfg = load_config(name)
    return dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, compute_dtype=dtype))


def _median_time(fn, repeats: int, warmup: int = 1):
    import jax

    for _ in range(warmup):
        jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def measure_peak_gflops(dtype: str = "float32", n: int | None = None, repeats: int = 5) -> float:
    """Measured matmul throughput in GFLOP/s (2 n^3 per n x n product)."""
    import jax
    import jax.numpy as jnp

    on_cpu = jax.default_backend() == "cpu"
    n = n or (4096 if on_cpu else 8192)
    dt = jnp.float32 if dtype == "float32" else jnp.bfloat16
    a = jax.random.normal(jax.random.key(0), (n, n), dt)
    b = jax.random.normal(jax.random.key(1), (n, n), dt)
    mm = jax.jit(lambda x, y: jnp.dot(x, y, preferred_element_type=dt, precision="highest" if dtype == "float32" else None))
    t = _median_time(lambda: mm(a, b), repeats, warmup=2)
    return 2.0 * n**3 / t / 1e9


def forward_flops(params, batch: int) -> float:
    """FLOPs of one network forward at `batch` from XLA's cost analysis."""
    import jax
    import jax.numpy as jnp

    from lidarup_jax.model import denoise

    spec = params.config.image
    x = jnp.zeros((batch, spec.height, spec.width, params.config.model.data_channels), jnp.float32)
    lam = jnp.zeros((batch,), jnp.float32)
    cost = jax.jit(denoise).lower(params, x, lam, prior=_prior_input(params, x)).compile().cost_analysis()
    if isinstance(cost, (list, tuple)):
        cost = cost[0]
    return float(cost.get("flops", float("nan")))


def _prior_input(params, x):
    """The prior argument of `denoise` for timing: None, or a stand-in image for residual models."""
    import jax.numpy as jnp

    return None if params.config.model.prior == "none" else jnp.zeros_like(x)


def _peak_memory_bytes():
    import jax

    dev = jax.devices()[0]
    stats = getattr(dev, "memory_stats", lambda: None)()
    if stats and "peak_bytes_in_use" in stats:
        return int(stats["peak_bytes_in_use"]), "device peak_bytes_in_use"
    return int(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss) * 1024, "process max RSS"


def _child_compile(cache_dir: str, config: str) -> None:
    """Child process: compile the 8-step sampler with a persistent cache, print seconds as JSON."""
    import jax

    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    import jax.numpy as jnp

    from lidarup_jax import sampling
    from lidarup_jax.model import init_params

    params = init_params(_config(config, "float32"), jax.random.key(0))
    spec = params.config.image
    dense = jnp.zeros((1, spec.height, spec.width, 2), jnp.float32)
    mask = jnp.ones((1, spec.height, spec.width), jnp.float32)
    keys = sampling.per_sample_keys(jax.random.key(0), 1)
    t0 = time.perf_counter()
    sampling.sample_inpaint.lower(params, dense, mask, keys, steps=8).compile()
    print(json.dumps({"compile_s": time.perf_counter() - t0}))


def measure_compile_times(config: str) -> dict:
    """Cold (empty persistent cache) and warm (cache filled) compile of the 8-step sampler."""
    out = {}
    with tempfile.TemporaryDirectory(prefix="lidarup-jax-cache-") as cache:
        for label in ("cold", "warm"):
            res = subprocess.run(
                [sys.executable, "-m", "benchmarks.speed", "--config", config, "--child-compile", cache],
                capture_output=True, text=True, check=False,
            )
            lines = [l for l in res.stdout.splitlines() if l.startswith("{")]
            if res.returncode or not lines:
                raise RuntimeError(f"compile child failed ({res.returncode}): {res.stderr[-2000:]}")
            out[f"{label}_compile_s"] = json.loads(lines[-1])["compile_s"]
    return out


def run(args) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from lidarup_jax import sampling
    from lidarup_jax.model import denoise, init_params
    from lidarup_jax.params import count_parameters

    device = jax.devices()[0]
    env = {
        "device": f"{device.platform}:{getattr(device, 'device_kind', '?')}",
        "num_devices": jax.device_count(),
        "jax": jax.__version__,
        "python": platform.python_version(),
        "host": platform.processor() or platform.machine(),
        "cpu_count": os.cpu_count(),
    }
    print(f"# lidarup-jax speed benchmark: config {args.config}, {env['device']}, jax {env['jax']}, python {env['python']}")
    records: list[dict] = []
    compile_info = {}
    if not args.no_compile_check:
        compile_info = measure_compile_times(args.config)
        print(f"compile of the 8-step sampler: cold {compile_info['cold_compile_s']:.2f} s, warm (persistent cache) {compile_info['warm_compile_s']:.2f} s")

    for dtype in args.dtype:
        params = init_params(_config(args.config, dtype), jax.random.key(0))
        spec = params.config.image
        peak = measure_peak_gflops(dtype)
        print(f"\n[{dtype}] parameters {count_parameters(params):,}; measured matmul peak {peak:.1f} GFLOP/s")
        for batch in args.batch:
            gflop = forward_flops(params, batch) / 1e9
            x = jax.random.normal(jax.random.key(1), (batch, spec.height, spec.width, 2), jnp.float32)
            lam = jnp.zeros((batch,), jnp.float32)
            fwd = jax.jit(denoise)
            prior = _prior_input(params, x)
            t_fwd = _median_time(lambda: fwd(params, x, lam, prior=prior), args.repeats)
            sparse = jnp.clip(x[:, :: params.config.eval_ratio], -1, 1)
            base = dict(env, config=args.config, dtype=dtype, batch=batch, gflop_per_forward=gflop / batch,
                        peak_gflops=peak, **compile_info)
            rec = dict(base, what="forward", steps=1, evaluations=1, median_s=t_fwd)
            records.append(rec)
            print(f"  batch {batch}: forward {gflop / batch:.1f} GFLOP/scan, {t_fwd:.3f} s "
                  f"({gflop / t_fwd:.1f} GFLOP/s = {gflop / t_fwd / peak:.0%} of peak)")
            print(f"    {'steps':>6} {'latency s':>10} {'scans/s':>8} {'floor s':>8} {'x floor':>8} {'% peak':>7} {'scan ovh':>8}")
            for steps in args.steps:
                key = jax.random.key(2)
                t = _median_time(lambda: sampling.upsample(params, sparse, steps=steps, key=key), args.repeats)
                floor = steps * gflop / peak
                rec = dict(base, what="upsample", steps=steps, evaluations=steps, median_s=t, scans_per_s=batch / t,
                           fps=batch / t, floor_s=floor, x_floor=t / floor, peak_fraction=floor / t, scan_overhead=t / (steps * t_fwd))
                records.append(rec)
                print(f"    {steps:>6} {t:>10.3f} {batch / t:>8.2f} {floor:>8.3f} {t / floor:>8.2f} {floor / t:>7.0%} {t / (steps * t_fwd):>8.3f}")
            if not args.no_repaint:
                from lidarup_jax.sampling import repaint_schedule

                t_from, t_to = repaint_schedule(args.repaint_steps, args.resamples, 1)
                evals = int(np.sum(t_to < t_from))
                t = _median_time(lambda: sampling.repaint(params, sparse, steps=args.repaint_steps, resamples=args.resamples),
                                 max(1, args.repeats - 2))
                floor = evals * gflop / peak
                records.append(dict(base, what="repaint", steps=args.repaint_steps, evaluations=evals, median_s=t,
                                    scans_per_s=batch / t, fps=batch / t, floor_s=floor, x_floor=t / floor, peak_fraction=floor / t))
                print(f"    RePaint ({evals} evaluations): {t:.3f} s ({batch / t:.3f} scans/s, {t / floor:.2f}x floor)")
    mem, mem_kind = _peak_memory_bytes()
    print(f"\npeak memory: {mem / 2**30:.2f} GiB ({mem_kind})")
    for r in records:
        r["peak_memory_bytes"] = mem
        r["peak_memory_kind"] = mem_kind
    if args.json:
        tmp = args.json + ".tmp"
        with open(tmp, "w") as f:
            json.dump(records, f, indent=1)
        os.replace(tmp, args.json)
        print(f"wrote {len(records)} records to {args.json}")
    return records


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.child_compile:
        _child_compile(args.child_compile, args.config)
        return 0
    from lidarup_jax.config import CONFIG_NAMES

    if args.config.lower() not in CONFIG_NAMES:
        print(f"unknown config {args.config!r}; known: {', '.join(CONFIG_NAMES)}", file=sys.stderr)
        return 2
    if any(s < 1 for s in args.steps) or any(b < 1 for b in args.batch):
        print("--steps and --batch values must be >= 1", file=sys.stderr)
        return 2
    run(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())

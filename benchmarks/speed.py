"""Sampling-speed benchmark: `python -m benchmarks.speed`.

Measures, for one config on the default JAX device:
  * cold and warm compile time of the 8-step sampler (two child processes sharing a fresh
    persistent compilation cache: the first fills it, the second reads it);
  * the network's FLOPs per forward (XLA cost analysis of one `denoise` call);
  * the machine's measured matmul peak in the same run: the best of several sizes (one size
    alone can sit well below the peak and flatter the "x floor" column);
  * steady-state latency (median over repeats after warm-up) of one forward and of `upsample`
    at each --steps, and of the RePaint baseline (311 network evaluations by default), at each
    --batch; FPS (= batch / latency), the FLOP floor (steps x FLOPs x batch / peak), achieved
    fraction of peak, scan overhead (steps-s latency / (steps x one forward)), and the compile
    time of each sampler (first call - steady latency);
  * peak memory (device allocator stats on GPU; process max RSS on CPU).

``--compare-torch`` instead times, in this one process and interleaved (A, B, C, A, B, C, ...;
medians), one forward and an 8-step conditional sample of ours (float32, and bfloat16 compute)
against the PyTorch twin of the same network (`benchmarks.torch_twin`, loaded with the same
weights and checked equal first): eager float32, channels-last float32 and channels-last under
bfloat16 autocast; then one training step (forward + backward + AdamW) of ours against the twin
eagerly. Needs ``torch``. ``--xla-sweep`` times a 3x3 convolution and one forward, float32 and
bfloat16, in one child process per set of ``XLA_FLAGS`` (`XLA_FLAG_SETS`).

Examples::

    python -m benchmarks.speed --config c --steps 1 8 --batch 1 --no-repaint     # CPU, minutes
    python -m benchmarks.speed --config c --batch 1 32 --dtype float32 bfloat16 --json out.json  # GPU
    python -m benchmarks.speed --compare-torch --repeats 3                          # vs PyTorch
    python -m benchmarks.speed --xla-sweep all --repeats 2                          # XLA CPU flags
"""

from __future__ import annotations

if __name__ == "__main__":  # before the heavy imports: the process may restart with glibc allocator tunables (huge_pages.py)
    from lidarup_jax.huge_pages import reexec_with_huge_pages

    reexec_with_huge_pages()

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time

import numpy as np

from benchmarks.common import Report, bench_config, environment, measure_peak, median_time, write_json
from benchmarks.compare_torch import compare_torch

# XLA CPU options that could route convolutions / matmuls to other kernel libraries (oneDNN uses
# AMX / AVX-512-BF16 where the CPU has them). Names come from jaxlib's own flag list.
XLA_FLAG_SETS = {
    "default": "",
    "onednn": "--xla_cpu_use_onednn=true",
    "onednn+custom-call": "--xla_cpu_use_onednn=true --xla_cpu_experimental_onednn_custom_call=true",
    "onednn-fusion": "--xla_cpu_experimental_onednn_fusion_type=dot,eltwise",
    "no-xnnpack": "--xla_cpu_use_xnnpack=false",
    "xnn-fusion": "--xla_cpu_experimental_xnn_fusion_type=dot,eltwise,reduce",
    "xnn-graph": "--xla_cpu_experimental_xnn_graph_fusion_mode=XNN_GRAPH_FUSION_MODE_GREEDY",
    "ynn-individual": "--xla_cpu_experimental_ynn_fusion_type=individual_dot,individual_convolution",
    "fast-math": "--xla_cpu_enable_fast_math=true",
    "max-isa-amx": "--xla_cpu_max_isa=AMX",
}


def _parser():
    p = argparse.ArgumentParser(prog="python -m benchmarks.speed", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--config", default="c", help="configuration name or .json file (default c = R2DM config H at 64x1024)")
    p.add_argument("--height", type=int, default=None, help="override the config's image height")
    p.add_argument("--width", type=int, default=None, help="override the config's image width")
    p.add_argument("--steps", type=int, nargs="+", default=[1, 2, 4, 8, 16, 32, 64, 128], help="sampling steps to time")
    p.add_argument("--batch", type=int, nargs="+", default=[1, 4], help="batch sizes to time (--compare-torch: the first)")
    p.add_argument("--dtype", nargs="+", default=["float32"], choices=["float32", "bfloat16"], help="compute dtypes")
    p.add_argument("--repeats", type=int, default=3, help="timed repeats per measurement (median reported)")
    p.add_argument("--no-repaint", action="store_true", help="skip the RePaint baseline (311 evaluations)")
    p.add_argument("--repaint-steps", type=int, default=32)
    p.add_argument("--resamples", type=int, default=10)
    p.add_argument("--no-compile-check", action="store_true", help="skip the cold/warm compile measurement")
    p.add_argument("--peak-sizes", type=int, nargs="+", default=None,
                   help="matmul sizes for the measured peak (default 1024-4096 on CPU, 4096-16384 on GPU)")
    p.add_argument("--json", default=None, help="write one JSON record per measurement to this path")
    p.add_argument("--markdown", default=None, help="also write the tables, as markdown, to this path")
    p.add_argument("--compare-torch", action="store_true", help="time ours against the PyTorch twin in this process")
    p.add_argument("--compare-steps", type=int, default=8, help="--compare-torch: sampling steps")
    p.add_argument("--train-batch", type=int, default=1, help="--compare-torch: batch of the training step (0: skip it)")
    p.add_argument("--torch-bf16", default="auto", choices=["auto", "on", "off"],
                   help="--compare-torch: time torch bfloat16 autocast (auto: only where a probe conv finds fast bf16 kernels)")
    p.add_argument("--torch-threads", type=int, default=0, help="--compare-torch: torch.set_num_threads (0: torch's default)")
    p.add_argument("--xla-sweep", nargs="+", default=None, metavar="NAME",
                   help=f"time conv + forward per XLA_FLAGS set, one child each: 'all' or names from {list(XLA_FLAG_SETS)}")
    p.add_argument("--child-compile", default=None, help=argparse.SUPPRESS)  # internal: cache dir
    p.add_argument("--child-sweep", action="store_true", help=argparse.SUPPRESS)  # internal: one flag set
    return p


def forward_flops(params, batch: int) -> float:
    """FLOPs of one network forward at `batch` from XLA's cost analysis."""
    import jax
    import jax.numpy as jnp

    from lidarup_jax.model.denoiser import denoise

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


def _child_compile(cache_dir: str, args) -> None:
    """Child process: compile the 8-step sampler with a persistent cache, print seconds as JSON."""
    import jax

    jax.config.update("jax_compilation_cache_dir", cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    import jax.numpy as jnp

    from lidarup_jax.diffusion import sampling
    from lidarup_jax.model.denoiser import init_params

    params = init_params(bench_config(args.config, "float32", args.height, args.width), jax.random.key(0))
    spec = params.config.image
    dense = jnp.zeros((1, spec.height, spec.width, 2), jnp.float32)
    mask = jnp.ones((1, spec.height, spec.width), jnp.float32)
    keys = sampling.per_sample_keys(jax.random.key(0), 1)
    t0 = time.perf_counter()
    sampling.sample_inpaint.lower(params, dense, mask, keys, steps=8).compile()
    print(json.dumps({"compile_s": time.perf_counter() - t0}))


def _size_args(args) -> list[str]:
    out = ["--config", args.config]
    for flag, value in (("--height", args.height), ("--width", args.width)):
        if value:
            out += [flag, str(value)]
    return out


def measure_compile_times(args) -> dict:
    """Cold (empty persistent cache) and warm (cache filled) compile of the 8-step sampler."""
    out = {}
    with tempfile.TemporaryDirectory(prefix="lidarup-jax-cache-") as cache:
        for label in ("cold", "warm"):
            res = subprocess.run([sys.executable, "-m", "benchmarks.speed", *_size_args(args), "--child-compile", cache],
                                 capture_output=True, text=True, check=False)
            lines = [l for l in res.stdout.splitlines() if l.startswith("{")]
            if res.returncode or not lines:
                raise RuntimeError(f"compile child failed ({res.returncode}): {res.stderr[-2000:]}")
            out[f"{label}_compile_s"] = json.loads(lines[-1])["compile_s"]
    return out


def _time_steps(args, params, sparse, base, gflop, peak, t_fwd, report, records):
    """The --steps rows of one (dtype, batch): latency, floor, overhead, compile (first call - latency)."""
    import jax

    from lidarup_jax.diffusion import sampling

    batch = sparse.shape[0]
    print(f"    {'steps':>6} {'latency s':>10} {'scans/s':>8} {'floor s':>8} {'x floor':>8} {'% peak':>7} "
          f"{'scan ovh':>8} {'compile s':>9}")
    for steps in args.steps:
        key = jax.random.key(2)
        t0 = time.perf_counter()
        jax.block_until_ready(sampling.upsample(params, sparse, steps=steps, key=key))
        first = time.perf_counter() - t0
        t = median_time(lambda: sampling.upsample(params, sparse, steps=steps, key=key), args.repeats, warmup=0)
        floor = steps * gflop / peak
        compile_s = max(first - t, 0.0)
        records.append(dict(base, what="upsample", steps=steps, evaluations=steps, median_s=t, scans_per_s=batch / t,
                            fps=batch / t, floor_s=floor, x_floor=t / floor, peak_fraction=floor / t,
                            scan_overhead=t / (steps * t_fwd), compile_s=compile_s))
        print(f"    {steps:>6} {t:>10.4f} {batch / t:>8.2f} {floor:>8.4f} {t / floor:>8.2f} {floor / t:>7.0%} "
              f"{t / (steps * t_fwd):>8.3f} {compile_s:>9.2f}")
        report.lines.append(f"| {base['dtype']} | {batch} | {steps} | {t * 1e3:.2f} | {batch / t:.2f} | "
                            f"{t / floor:.2f} | {t / (steps * t_fwd):.3f} | {compile_s:.1f} |")


def _time_repaint(args, params, sparse, base, gflop, peak, records):
    from lidarup_jax.diffusion import sampling

    t_from, t_to = sampling.repaint_schedule(args.repaint_steps, args.resamples, 1)
    evals = int(np.sum(t_to < t_from))
    t = median_time(lambda: sampling.repaint(params, sparse, steps=args.repaint_steps, resamples=args.resamples),
                     max(1, args.repeats - 2))
    floor = evals * gflop / peak
    records.append(dict(base, what="repaint", steps=args.repaint_steps, evaluations=evals, median_s=t,
                        scans_per_s=sparse.shape[0] / t, fps=sparse.shape[0] / t, floor_s=floor, x_floor=t / floor,
                        peak_fraction=floor / t))
    print(f"    RePaint ({evals} evaluations): {t:.3f} s ({sparse.shape[0] / t:.3f} scans/s, {t / floor:.2f}x floor)")


def run(args, report: Report) -> list[dict]:
    import jax
    import jax.numpy as jnp

    from lidarup_jax.model.denoiser import denoise, init_params
    from lidarup_jax.model.params import count_parameters

    env = environment()
    report(f"# lidarup-jax speed: config {args.config}, {env['device']}, jax {env['jax']}, python {env['python']}")
    report(f"host: {env['host']}; GLIBC_TUNABLES={env['glibc_tunables'] or '(unset)'}")
    records: list[dict] = []
    compile_info = {}
    if not args.no_compile_check:
        compile_info = measure_compile_times(args)
        report(f"\ncompile of the 8-step sampler, batch 1 float32: cold {compile_info['cold_compile_s']:.2f} s, "
               f"warm (persistent cache) {compile_info['warm_compile_s']:.2f} s")
    table = []
    for dtype in args.dtype:
        params = init_params(bench_config(args.config, dtype, args.height, args.width), jax.random.key(0))
        spec = params.config.image
        peak, by_size = measure_peak(dtype, args.peak_sizes)
        report(f"\n[{dtype}] {spec.height}x{spec.width}, parameters {count_parameters(params):,}; matmul peak "
               f"{peak:.1f} GFLOP/s (best of " + ", ".join(f"{n}²: {g:.0f}" for n, g in by_size.items()) + ")")
        for batch in args.batch:
            gflop = forward_flops(params, batch) / 1e9
            x = jax.random.normal(jax.random.key(1), (batch, spec.height, spec.width, 2), jnp.float32)
            lam = jnp.zeros((batch,), jnp.float32)
            fwd = jax.jit(denoise)
            prior = _prior_input(params, x)
            t_fwd = median_time(lambda: fwd(params, x, lam, prior=prior), args.repeats)
            sparse = jnp.clip(x[:, :: params.config.eval_ratio], -1, 1)
            base = dict(env, config=args.config, height=spec.height, width=spec.width, dtype=dtype, batch=batch,
                        gflop_per_forward=gflop / batch, peak_gflops=peak, **compile_info)
            records.append(dict(base, what="forward", steps=1, evaluations=1, median_s=t_fwd))
            report(f"  batch {batch}: forward {gflop / batch:.4g} GFLOP/scan, {t_fwd * 1e3:.2f} ms "
                   f"({gflop / t_fwd:.1f} GFLOP/s = {gflop / t_fwd / peak:.0%} of peak)")
            sub = Report()
            _time_steps(args, params, sparse, base, gflop, peak, t_fwd, sub, records)
            table += sub.lines
            if not args.no_repaint:
                _time_repaint(args, params, sparse, base, gflop, peak, records)
    report("\n| dtype | batch | steps | latency ms | scans/s | × floor | scan overhead | compile s |")
    report("|---|--:|--:|--:|--:|--:|--:|--:|")
    for line in table:
        report(line)
    report("\n(compile s = first call − steady latency; × floor = latency / (steps × FLOPs × batch / matmul peak))")
    mem, mem_kind = _peak_memory_bytes()
    report(f"\npeak memory: {mem / 2**30:.2f} GiB ({mem_kind})")
    for r in records:
        r["peak_memory_bytes"] = mem
        r["peak_memory_kind"] = mem_kind
    write_json(args.json, records)
    return records


# --------------------------------------------------------------------------------------------
# XLA CPU flag sweep (--xla-sweep): one child process per XLA_FLAGS value
# --------------------------------------------------------------------------------------------


def _child_sweep(args) -> None:
    """Child: conv 3x3 (1x64x1024x128 -> 128) GFLOP/s and one forward, float32 and bfloat16; JSON."""
    import jax
    import jax.numpy as jnp
    from jax import lax

    from lidarup_jax.model.denoiser import denoise, init_params

    out = {}
    for dtype in ("float32", "bfloat16"):
        dt = jnp.float32 if dtype == "float32" else jnp.bfloat16
        x = jax.random.normal(jax.random.key(0), (1, 64, 1024, 128), dt)
        k = jax.random.normal(jax.random.key(1), (3, 3, 128, 128), dt) * 0.03
        conv = jax.jit(lambda a, b: lax.conv_general_dilated(a, b, (1, 1), "SAME", dimension_numbers=("NHWC", "HWIO", "NHWC")))
        out[f"conv_{dtype}_gflops"] = 2 * 64 * 1024 * 128 * 128 * 9 / median_time(lambda: conv(x, k), args.repeats) / 1e9
        params = init_params(bench_config(args.config, dtype, args.height, args.width), jax.random.key(0))
        spec = params.config.image
        xi = jax.random.normal(jax.random.key(1), (1, spec.height, spec.width, 2), jnp.float32)
        lam = jnp.zeros((1,), jnp.float32)
        fwd = jax.jit(denoise)
        out[f"forward_{dtype}_s"] = median_time(lambda: fwd(params, xi, lam, prior=_prior_input(params, xi)), args.repeats)
    print(json.dumps(out))


def xla_sweep(args, report: Report) -> list[dict]:
    """Run `_child_sweep` under each chosen XLA_FLAGS set (the default set first and last)."""
    names = list(XLA_FLAG_SETS) if "all" in args.xla_sweep else list(args.xla_sweep)
    unknown = [n for n in names if n not in XLA_FLAG_SETS]
    if unknown:
        raise ValueError(f"--xla-sweep: unknown flag set(s) {unknown}; known: {list(XLA_FLAG_SETS)}")
    order = ["default"] + [n for n in names if n != "default"] + ["default"]
    env = environment()
    report(f"# XLA CPU flag sweep: config {args.config}, jax {env['jax']}; host: {env['host']}")
    report("\n| flag set | XLA_FLAGS | conv f32 GFLOP/s | conv bf16 GFLOP/s | forward f32 s | forward bf16 s |")
    report("|---|---|--:|--:|--:|--:|")
    records = []
    for name in order:
        flags = XLA_FLAG_SETS[name]
        child_env = dict(os.environ, XLA_FLAGS=(os.environ.get("XLA_FLAGS", "") + " " + flags).strip())
        res = subprocess.run([sys.executable, "-m", "benchmarks.speed", *_size_args(args), "--repeats", str(args.repeats),
                              "--child-sweep"], capture_output=True, text=True, check=False, env=child_env)
        lines = [l for l in res.stdout.splitlines() if l.startswith("{")]
        if res.returncode or not lines:
            err = (res.stderr.strip().splitlines() or ["?"])[-1][:120]
            report(f"| {name} | `{flags}` | failed: {err} | | | |")
            records.append(dict(env, what="xla_sweep", flag_set=name, xla_flags=flags, error=err))
            continue
        r = json.loads(lines[-1])
        report(f"| {name} | `{flags or '(none)'}` | {r['conv_float32_gflops']:.0f} | {r['conv_bfloat16_gflops']:.0f} | "
               f"{r['forward_float32_s']:.3f} | {r['forward_bfloat16_s']:.3f} |")
        records.append(dict(env, what="xla_sweep", flag_set=name, xla_flags=flags, **r))
    ok = [r for r in records if "error" not in r]
    if ok:
        base = float(np.median([r["forward_float32_s"] for r in ok if r["flag_set"] == "default"]))
        best = min(ok, key=lambda r: min(r["forward_float32_s"], r["forward_bfloat16_s"]))
        t_best = min(best["forward_float32_s"], best["forward_bfloat16_s"])
        report(f"\nbest forward: {t_best:.3f} s ({best['flag_set']}) = {base / t_best:.2f}× the default float32 "
               f"forward ({base:.3f} s); issue 16's bar for bfloat16 is ≥ 2×")
    write_json(args.json, records)
    return records


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    if args.child_compile:
        _child_compile(args.child_compile, args)
        return 0
    if args.child_sweep:
        _child_sweep(args)
        return 0
    from lidarup_jax.model.config import CONFIG_NAMES

    if args.config.lower() not in CONFIG_NAMES and not args.config.lower().endswith(".json"):
        print(f"unknown config {args.config!r}; known: {', '.join(CONFIG_NAMES)} (or a .json file)", file=sys.stderr)
        return 2
    if any(s < 1 for s in args.steps) or any(b < 1 for b in args.batch) or args.repeats < 1 or args.compare_steps < 1:
        print("--steps, --batch, --repeats and --compare-steps values must be >= 1", file=sys.stderr)
        return 2
    report = Report()
    try:
        if args.xla_sweep:
            xla_sweep(args, report)
        elif args.compare_torch:
            compare_torch(args, report)
        else:
            run(args, report)
    except ValueError as exc:
        print(f"benchmarks.speed: {exc}", file=sys.stderr)
        return 2
    report.write(args.markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())

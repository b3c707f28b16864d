"""Ours against the PyTorch twin, in one process (`python -m benchmarks.speed --compare-torch`).

Times, interleaved (A, B, C, A, B, C, ...; medians over ``--repeats`` rounds after one warm-up
round), one forward and a ``--compare-steps`` conditional sample of five variants of the same
network with the same weights: ours in float32 and with bfloat16 compute, and the PyTorch twin
(`benchmarks.torch_twin`) eager float32, channels-last float32 and channels-last under bfloat16
autocast; then one training step (forward + backward + AdamW + EMA) of ours (jit) against the twin
eagerly. Before timing, the twin's `denoise` output is compared with ours on random weights (every
layer non-zero). Prints markdown tables with the ratios. Needs ``torch``; on a GPU both run there.
"""

from __future__ import annotations

import dataclasses
import os
import time

import numpy as np

from benchmarks.common import Report, bench_config, environment, measure_peak, write_json

__all__ = ["compare_torch", "interleaved_medians"]


def interleaved_medians(fns: dict, repeats: int, pause_s: float = 0.05, warmup: bool = True) -> dict:
    """Median seconds of each zero-argument callable (each blocks until its work is done), timed
    round-robin: one warm-up round (unless ``warmup=False``), then `repeats` rounds of A, B, C, ...
    so that a change in the machine's load falls on every variant alike."""
    for fn in fns.values() if warmup else ():
        fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            time.sleep(pause_s)  # let the other runtime's worker threads go idle
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: float(np.median(v)) for name, v in times.items()}


def _torch_peak(torch, device, dtype, sizes) -> float:
    best = 0.0
    for n in sizes:
        a = torch.randn(n, n, device=device, dtype=dtype)
        b = torch.randn(n, n, device=device, dtype=dtype)
        sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
        for _ in range(2):
            a @ b
        sync()
        t0 = time.perf_counter()
        for _ in range(3):
            a @ b
        sync()
        best = max(best, 2.0 * n**3 * 3 / (time.perf_counter() - t0) / 1e9)
    return best


def _torch_conv_gflops(torch, device, dtype, repeats: int = 2) -> float:
    """GFLOP/s of a small 3x3 conv (1x128x16x128 -> 128, channels-last) in ``dtype``: a cheap probe
    of whether the CPU has fast kernels for that dtype before timing a whole network in it."""
    x = torch.randn(1, 128, 16, 128, device=device, dtype=dtype).contiguous(memory_format=torch.channels_last)
    w = torch.randn(128, 128, 3, 3, device=device, dtype=dtype).contiguous(memory_format=torch.channels_last) * 0.03
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    with torch.inference_mode():
        torch.nn.functional.conv2d(x, w, padding=1)
        sync()
        t0 = time.perf_counter()
        for _ in range(repeats):
            torch.nn.functional.conv2d(x, w, padding=1)
        sync()
    return 2 * 16 * 128 * 128 * 128 * 9 * repeats / (time.perf_counter() - t0) / 1e9


def _twin_setup(params, batch: int):
    """The twin variants and shared inputs: (torch, device, models, inputs dict)."""
    import copy

    import jax
    import torch

    from benchmarks import torch_twin

    device = torch.device("cuda" if jax.default_backend() == "gpu" and torch.cuda.is_available() else "cpu")
    eager = torch_twin.twin_from_params(params).to(device)
    cl = copy.deepcopy(eager).to(memory_format=torch.channels_last)
    spec = params.config.image
    rng = np.random.default_rng(1)
    x = rng.standard_normal((batch, spec.height, spec.width, 2)).astype(np.float32)
    known = np.clip(x, -1, 1)
    mask = np.broadcast_to((np.arange(spec.height) % params.config.eval_ratio != 0)[None, :, None],
                           (batch, spec.height, spec.width)).astype(np.float32)
    lam = np.full((batch,), -2.0, np.float32)

    def t(a, cl_format=False):
        out = torch.from_numpy(np.ascontiguousarray(a.transpose(0, 3, 1, 2) if a.ndim == 4 else a)).to(device)
        return out.contiguous(memory_format=torch.channels_last) if cl_format else out

    inputs = dict(x=x, known=known, mask=mask, lam=lam, x_t=t(x), x_cl=t(x, True), known_t=t(known),
                  known_cl=t(known, True), mask_t=t(mask), lam_t=torch.from_numpy(lam).to(device))
    return torch, device, {"eager": eager, "cl": cl}, inputs


def _parity(torch, fwd, params, models, inp, report: Report) -> float:
    """Max |twin - ours| of one float32 forward on the shared inputs (printed)."""
    import jax.numpy as jnp

    ours = np.asarray(fwd(params, jnp.asarray(inp["x"]), jnp.asarray(inp["lam"])))
    with torch.inference_mode():
        twin = models["eager"](inp["x_t"], inp["lam_t"]).cpu().numpy().transpose(0, 2, 3, 1)
    diff = float(np.max(np.abs(twin - ours)))
    report(f"twin parity (random weights, every layer non-zero): max |twin - ours| of denoise = {diff:.2e} "
           f"(max |ours| = {float(np.max(np.abs(ours))):.2f}); float32")
    return diff


def _compare_inference(args, params, report: Report, records: list, torch_bf16: bool):
    """Twin parity, then interleaved forward and sampler timings of the five variants (four
    without ``torch_bf16``)."""
    import jax
    import jax.numpy as jnp

    from benchmarks import torch_twin
    from lidarup_jax.diffusion import sampling
    from lidarup_jax.model.denoiser import denoise

    batch, steps = args.batch[0], args.compare_steps
    torch, device, models, inp = _twin_setup(params, batch)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    bf16 = params.replace(config=dataclasses.replace(
        params.config, model=dataclasses.replace(params.config.model, compute_dtype="bfloat16")))
    x, lam = jnp.asarray(inp["x"]), jnp.asarray(inp["lam"])
    fwd = jax.jit(denoise)
    diff = _parity(torch, fwd, params, models, inp, report)
    known, mask = jnp.asarray(inp["known"]), jnp.asarray(inp["mask"])
    keys = sampling.per_sample_keys(jax.random.key(2), batch)
    compiled = {}
    for name, p in (("f32", params), ("bf16", bf16)):
        t0 = time.perf_counter()
        compiled[name] = sampling.sample_inpaint.lower(p, known, mask, keys, steps=steps).compile()
        report(f"compile of our {steps}-step sampler ({name}): {time.perf_counter() - t0:.2f} s")
    autocast = lambda: torch.autocast(device.type, dtype=torch.bfloat16)  # noqa: E731
    dcfg = params.config.diffusion

    def twin_fwd(model, xin, amp=False):
        def fn():
            with torch.inference_mode(), (autocast() if amp else _null()):
                model(xin, inp["lam_t"])
            sync()
        return fn

    def twin_sample(model, kn, amp=False, fmt=torch.contiguous_format):
        def fn():
            with (autocast() if amp else _null()):
                torch_twin.twin_sample_inpaint(model, kn, inp["mask_t"], steps=steps, diffusion=dcfg, memory_format=fmt)
            sync()
        return fn

    block = jax.block_until_ready
    variants = {
        "ours, float32": (lambda: block(fwd(params, x, lam)),
                          lambda: block(compiled["f32"](params, known, mask, keys))),
        "ours, bfloat16 compute (JAX)": (lambda: block(fwd(bf16, x, lam)),
                                         lambda: block(compiled["bf16"](bf16, known, mask, keys))),
        "PyTorch twin, eager float32": (twin_fwd(models["eager"], inp["x_t"]),
                                        twin_sample(models["eager"], inp["known_t"])),
        "PyTorch twin, channels-last float32": (twin_fwd(models["cl"], inp["x_cl"]),
                                                twin_sample(models["cl"], inp["known_cl"], fmt=torch.channels_last)),
    }
    amp_name = "PyTorch twin, channels-last bfloat16 autocast"
    if torch_bf16:
        variants[amp_name] = (twin_fwd(models["cl"], inp["x_cl"], True),
                              twin_sample(models["cl"], inp["known_cl"], True, torch.channels_last))
    t_fwd = interleaved_medians({k: v[0] for k, v in variants.items()}, args.repeats)
    # no warm-up round for the samplers: ours is compiled ahead of time, the twin's kernels are warm
    t_smp = interleaved_medians({k: v[1] for k, v in variants.items()}, args.repeats, warmup=False)
    ref = "ours, float32"
    report(f"\n| batch {batch} | one forward s | ours f32 / it | {steps}-step sample s | ours f32 / it |")
    report("|---|--:|--:|--:|--:|")
    for name in variants:
        report(f"| {name} | {t_fwd[name]:.3f} | {t_fwd[ref] / t_fwd[name]:.2f}× | {t_smp[name]:.3f} | "
               f"{t_smp[ref] / t_smp[name]:.2f}× |")
        records.append(dict(what="compare", variant=name, batch=batch, steps=steps, forward_s=t_fwd[name],
                            sample_s=t_smp[name], twin_max_abs_diff=diff))
    cl_name = "PyTorch twin, channels-last float32"
    amp = (f"{t_smp[amp_name] / t_smp[ref]:.2f}× as fast as PyTorch bfloat16 autocast" if torch_bf16
           else "PyTorch bfloat16 autocast not timed (see above)")
    report(f"\n(ours f32 / it > 1: that variant is faster than ours.) {steps}-step sampling: ours float32 is "
           f"{t_smp[cl_name] / t_smp[ref]:.2f}× as fast as PyTorch channels-last float32 (target ≥ 1.2); {amp}; "
           f"our bfloat16 is {t_smp[ref] / t_smp['ours, bfloat16 compute (JAX)']:.2f}× our float32 (issue 16's bar: ≥ 2)")
    return torch, device, models, inp


class _null:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def _compare_training(args, params, twin_parts, report: Report, records: list):
    """One optimiser step of ours (jit, state donated) against the twin eagerly, interleaved."""
    import copy

    import jax
    import jax.numpy as jnp

    from benchmarks import torch_twin
    from lidarup_jax.diffusion import training

    torch, device, models, _ = twin_parts
    batch = args.train_batch
    spec = params.config.image
    rng = np.random.default_rng(3)
    images = rng.uniform(-1, 1, (batch, spec.height, spec.width, 2)).astype(np.float32)
    mask = np.broadcast_to((np.arange(spec.height) % params.config.eval_ratio != 0)[None, :, None],
                           (batch, spec.height, spec.width)).astype(np.float32)
    state = {"s": training.init_train_state(params.config, jax.random.key(4), params)}
    jimages = jnp.asarray(images)
    t0 = time.perf_counter()
    step = training.jit_train_step().lower(state["s"], jimages).compile()
    report(f"\ncompile of our training step (batch {batch}): {time.perf_counter() - t0:.2f} s")

    def ours():
        state["s"], metrics = step(state["s"], jimages)
        jax.block_until_ready(metrics["loss"])

    trainer = torch_twin.TwinTrainer(copy.deepcopy(models["eager"]), params.config)
    timg = torch.from_numpy(images.transpose(0, 3, 1, 2).copy()).to(device)
    tmask = torch.from_numpy(mask.copy()).to(device)
    t = interleaved_medians({"ours, float32 (jit)": ours,
                             "PyTorch twin, eager float32": lambda: float(trainer.step(timg, tmask))}, args.repeats)
    report(f"\n| training step, batch {batch} (forward + backward + AdamW + EMA) | s | ours / it |")
    report("|---|--:|--:|")
    for name, v in t.items():
        report(f"| {name} | {v:.3f} | {t['ours, float32 (jit)'] / v:.2f}× |")
        records.append(dict(what="compare_train", variant=name, batch=batch, median_s=v))
    report(f"\nours is {t['PyTorch twin, eager float32'] / t['ours, float32 (jit)']:.2f}× as fast as PyTorch eager "
           "for one training step (target ≥ 1.0)")


def compare_torch(args, report: Report) -> list[dict]:
    """--compare-torch: ours vs the PyTorch twin, same process, same weights."""
    import jax
    import torch

    from benchmarks import torch_twin
    from lidarup_jax.model.denoiser import init_params
    from lidarup_jax.model.params import count_parameters

    env = environment()
    if args.torch_threads:
        torch.set_num_threads(args.torch_threads)
    params = torch_twin.randomized_weights(init_params(bench_config(args.config, "float32", args.height, args.width),
                                                       jax.random.key(0)))
    spec = params.config.image
    report(f"# ours vs the PyTorch twin: config {args.config} ({count_parameters(params):,} weights), "
           f"{spec.height}x{spec.width}, {env['device']}")
    report(f"host: {env['host']}; jax {env['jax']}, torch {torch.__version__} ({torch.get_num_threads()} threads), "
           f"python {env['python']}; load average at the start {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores; "
           f"GLIBC_TUNABLES={env['glibc_tunables'] or '(unset)'}")
    sizes = args.peak_sizes or ((1024, 2048, 4096) if jax.default_backend() == "cpu" else (4096, 8192))
    peaks = {"JAX float32": measure_peak("float32", sizes)[0], "JAX bfloat16": measure_peak("bfloat16", sizes)[0]}
    tdev = torch.device("cuda" if jax.default_backend() == "gpu" and torch.cuda.is_available() else "cpu")
    probe = {dt: _torch_conv_gflops(torch, tdev, getattr(torch, dt)) for dt in ("float32", "bfloat16")}
    torch_bf16 = args.torch_bf16 == "on" or (args.torch_bf16 == "auto" and probe["bfloat16"] >= 0.5 * probe["float32"])
    peaks["torch float32"] = _torch_peak(torch, tdev, torch.float32, sizes)
    if torch_bf16:
        peaks["torch bfloat16"] = _torch_peak(torch, tdev, torch.bfloat16, sizes)
    report("matmul peak, best of " + "/".join(f"{n}²" for n in sizes) + ": "
           + ", ".join(f"{k} {v:.0f} GFLOP/s" for k, v in peaks.items()))
    report(f"torch 3x3 conv probe (1x128x16x128, channels-last): float32 {probe['float32']:.1f} GFLOP/s, "
           f"bfloat16 {probe['bfloat16']:.1f} GFLOP/s" + ("" if torch_bf16 else
           " -> bfloat16 autocast NOT timed: this CPU has no fast bfloat16 kernels for torch "
           "(oneDNN needs AVX512-BF16 / AMX; --torch-bf16 on forces it)"))
    records: list[dict] = [dict(env, what="peak", torch_conv_probe=probe, torch_bf16_timed=torch_bf16,
                                **{k.replace(" ", "_"): v for k, v in peaks.items()})]
    parts = _compare_inference(args, params, report, records, torch_bf16)
    if args.train_batch > 0:
        _compare_training(args, params, parts, report, records)
    report(f"\nload average (1/5/15 min) at the end: {' / '.join(f'{v:.1f}' for v in os.getloadavg())} "
           f"on {os.cpu_count()} cores")
    write_json(args.json, records)
    return records

"""What `benchmarks.speed` and `benchmarks.compare_torch` share: the report, the benchmark
config, timing (`median_time`), the measured matmul peak, the host description and JSON output.

Both import from here and `speed` dispatches to `compare_torch` (``--compare-torch``), so the
import graph has no cycle.
"""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time

import numpy as np

__all__ = ["Report", "bench_config", "median_time", "measure_peak_gflops", "measure_peak", "cpu_description",
           "environment", "write_json"]


class Report:
    """Lines printed as they come and kept, to be written as markdown at the end."""

    def __init__(self):
        self.lines: list[str] = []

    def __call__(self, line: str = "") -> None:
        print(line, flush=True)
        self.lines.append(line)

    def write(self, path: str | None) -> None:
        if path:
            with open(path, "w") as f:
                f.write("\n".join(self.lines) + "\n")
            print(f"wrote {path}")


def bench_config(name: str, dtype: str, height: int | None = None, width: int | None = None):
    """The config `name` with compute dtype `dtype` ("float32" / "bfloat16"); `height` / `width`
    override the image size (a new height drops a per-beam elevation table: linear rows)."""
    from lidarup_jax.model.config import load_config

    cfg = load_config(name)
    image = dataclasses.replace(cfg.image, height=height or cfg.image.height, width=width or cfg.image.width,
                                beam_elevations_deg=None if height else cfg.image.beam_elevations_deg)
    return dataclasses.replace(cfg, image=image, model=dataclasses.replace(cfg.model, compute_dtype=dtype))


def median_time(fn, repeats: int, warmup: int = 1) -> float:
    """Median seconds of `repeats` calls of the zero-argument `fn` (blocked until ready), after
    `warmup` untimed calls."""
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
    t = median_time(lambda: mm(a, b), repeats, warmup=2)
    return 2.0 * n**3 / t / 1e9


def measure_peak(dtype: str = "float32", sizes=None, repeats: int = 3) -> tuple[float, dict]:
    """(best GFLOP/s, {n: GFLOP/s}) over square matmuls of several sizes, in this process."""
    import jax

    sizes = sizes or ((1024, 2048, 3072, 4096) if jax.default_backend() == "cpu" else (4096, 8192, 16384))
    by_size = {n: measure_peak_gflops(dtype, n, repeats) for n in sizes}
    return max(by_size.values()), by_size


def cpu_description() -> str:
    """The CPU's model name and its matrix/bf16 features (from /proc/cpuinfo where readable)."""
    name, flags = platform.processor() or platform.machine(), set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    name = value.strip()
                elif key.strip() == "flags":
                    flags = set(value.split())
    except OSError:
        pass
    wanted = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
    have = [f for f in wanted if f in flags]
    return f"{name}, {os.cpu_count()} cores" + (f", {' '.join(have)}" if have else "") + (
        "; no AMX" if flags and "amx_bf16" not in flags else "")


def environment() -> dict:
    """The run's device, JAX / Python versions, host CPU and GLIBC_TUNABLES, for every record."""
    import jax

    device = jax.devices()[0]
    return {"device": f"{device.platform}:{getattr(device, 'device_kind', '?')}", "num_devices": jax.device_count(),
            "jax": jax.__version__, "python": platform.python_version(), "host": cpu_description(),
            "cpu_count": os.cpu_count(), "glibc_tunables": os.environ.get("GLIBC_TUNABLES", "")}


def write_json(path, records) -> None:
    """Write `records` (a list of dicts) as JSON to `path` atomically (nothing for path None)."""
    if path:
        tmp = path + ".tmp"
        with open(tmp, "w") as f:
            json.dump(records, f, indent=1)
        os.replace(tmp, path)
        print(f"wrote {len(records)} records to {path}")

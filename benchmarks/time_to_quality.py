"""Time to quality: seconds per scan of the teacher at 1/2/4/8 steps and the distilled students,
next to their validation depth error, and which of them reach the teacher's 8-step error.

    python -m benchmarks.time_to_quality --data-dir data/real              # the packaged teacher, val MAE computed here
    python -m benchmarks.time_to_quality --workdir runs/issue16/pd         # a distillation run's students
    python -m benchmarks.time_to_quality --student runs/issue16/student1   # one exported student

No student is packaged (the 1-step student was retired in issue 29: the packaged diffusion model's
own best step count on validation is 1, so distilling it has nothing to shorten); without
``--workdir`` or ``--student`` only the teacher is timed, at ``--teacher-steps``.

Timing: batch 1 at the model's full resolution, the jitted sampler (`sampling.sample_inpaint`,
what ``upsample`` calls), the median of ``--repeats`` calls, the first call's compile time printed
separately. The errors are the VAL part's depth MAE under both protocols (r0 = 0, ratio 4, seed 0):
read from ``WORKDIR/validate_val.json`` (`experiments.distill --validate`) or ``--results``, else
from the ``--student``'s metadata (an export copies that json's numbers), or computed on
``--data-dir``'s val scans (with none of these the errors are left blank). A row "reaches" the
reference when both its masked and seed depth MAE are at most the teacher's 8-step values. If
``torch`` imports, the PyTorch twin of the same network (`benchmarks.torch_twin`) runs the same
8-step DDIM loop (residual over the same prior) in float32 channels-last and under CPU bfloat16
autocast, in the same run, and the ratios are printed.
"""

from __future__ import annotations

if __name__ == "__main__":  # before the heavy imports: the process may restart with glibc allocator tunables (huge_pages.py)
    from lidarup_jax.huge_pages import reexec_with_huge_pages

    reexec_with_huge_pages()

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

__all__ = ["Row", "reaches", "time_to_quality", "format_table", "select_models", "main"]

REFERENCE = "teacher@8"


def reaches(row: dict, reference: dict) -> bool:
    """Whether ``row``'s masked and seed depth MAE are both at most ``reference``'s (NaN: no)."""
    pairs = [(row.get(k), reference.get(k)) for k in ("masked_m", "seed_m")]
    return all(a is not None and b is not None and np.isfinite(a) and a <= b for a, b in pairs)


Row = dict  # {"name", "steps", "seconds", "compile_s", "masked_m", "seed_m"}


def time_to_quality(rows: list[Row], reference: str = REFERENCE) -> dict:
    """The fastest row that reaches the reference's error, per family (teacher / student) and overall.

    Args:
      rows: dicts with ``name`` ("teacher@8", "student2@2", ...), ``seconds`` per scan and
        ``masked_m`` / ``seed_m`` val depth MAE.
      reference: the name of the row whose error is the target.
    Returns:
      ``{"reference": row, "teacher": row or None, "student": row or None, "speedup": float or None}``
      with speedup = teacher's time / student's time (both reaching the target).
    Raises ValueError when the reference row is missing.
    """
    by_name = {r["name"]: r for r in rows}
    if reference not in by_name:
        raise ValueError(f"time_to_quality: no {reference!r} row among {sorted(by_name)}")
    ref = by_name[reference]
    best = {}
    for family in ("teacher", "student"):
        ok = [r for r in rows if r["name"].startswith(family) and reaches(r, ref) and r.get("seconds") is not None]
        best[family] = min(ok, key=lambda r: r["seconds"]) if ok else None
    t, s = best["teacher"], best["student"]
    return {"reference": ref, **best, "speedup": (t["seconds"] / s["seconds"]) if t and s else None}


def format_table(rows: list[Row], reference: str = REFERENCE) -> str:
    """Markdown: one line per row (s/scan, compile, MAE, reaches), then the time-to-quality lines."""
    summary = time_to_quality(rows, reference)
    ref = summary["reference"]
    out = ["| model | steps | s / scan | compile s | val masked MAE [m] | val seed MAE [m] | reaches teacher@8 |",
           "|:--|--:|--:|--:|--:|--:|:-:|"]  # fmt: skip
    for r in rows:
        f = lambda v, d=3: "—" if v is None or not np.isfinite(v) else f"{v:.{d}f}"  # noqa: E731
        out.append(f"| {r['name']} | {r['steps']} | {f(r.get('seconds'))} | {f(r.get('compile_s'), 1)} | {f(r.get('masked_m'))} "
                   f"| {f(r.get('seed_m'))} | {'yes' if reaches(r, ref) else 'no'} |")  # fmt: skip
    out.append("")
    out.append(f"seconds per scan to reach the teacher's 8-step error (masked {ref['masked_m']:.3f} m, seed {ref['seed_m']:.3f} m):")
    for family in ("teacher", "student"):
        if not any(r["name"].startswith(family) for r in rows):
            continue  # no students timed (no --workdir / --student): no student line
        r = summary[family]
        out.append(f"  {family}: " + (f"{r['seconds']:.3f} s ({r['name']})" if r else "not reached"))
    if summary["speedup"]:
        out.append(f"  student speed-up at equal quality: {summary['speedup']:.2f}x")
    return "\n".join(out)


# --------------------------------------------------------------------------------------------
# Measurement
# --------------------------------------------------------------------------------------------


def _inputs(params, ratio: int):
    import jax.numpy as jnp

    from lidarup_jax.diffusion.masks import upsample_mask
    from lidarup_jax.diffusion.sampling import per_sample_keys

    spec = params.config.image
    rng = np.random.default_rng(0)
    dense = jnp.asarray(rng.uniform(-0.9, 0.9, (1, spec.height, spec.width, 2)).astype(np.float32))
    mask = jnp.asarray(upsample_mask(spec.height, spec.width, ratio)[None], jnp.float32)
    return dense, mask, per_sample_keys(None, 1)


def time_sampler(params, steps: int, repeats: int, ratio: int = 4) -> tuple[float, float]:
    """(median seconds per call, first-call seconds minus the median ≈ compile) of the jitted
    conditional sampler at batch 1."""
    import jax

    from lidarup_jax.diffusion.sampling import sample_inpaint

    dense, mask, keys = _inputs(params, ratio)
    t0 = time.perf_counter()
    jax.block_until_ready(sample_inpaint(params, dense, mask, keys, steps=steps))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(sample_inpaint(params, dense, mask, keys, steps=steps))
        times.append(time.perf_counter() - t0)
    med = float(np.median(times))
    return med, max(first - med, 0.0)


def time_torch_twin(params, steps: int, repeats: int, ratio: int = 4) -> dict:
    """Median seconds of the PyTorch twin's ``steps``-step DDIM (residual over the same prior, batch
    1): {"float32 channels-last": s, "bfloat16 autocast": s}; {} when torch is not importable."""
    try:
        import torch

        from benchmarks import torch_twin
    except ImportError:
        return {}
    import math

    from lidarup_jax.diffusion.prior import compute_prior

    dense, mask, _ = _inputs(params, ratio)
    prior = np.asarray(compute_prior(params.config.model.prior, dense, mask, params.config.image)) if params.config.model.prior != "none" else None
    model = torch_twin.twin_from_params(params).to(memory_format=torch.channels_last)
    dcfg = params.config.diffusion
    lam = torch_twin._schedule(steps, dcfg)
    nchw = lambda a: torch.from_numpy(np.ascontiguousarray(np.asarray(a).transpose(0, 3, 1, 2))).contiguous(memory_format=torch.channels_last)  # noqa: E731
    gen = torch.from_numpy(np.asarray(mask)[:, None] > 0.5).expand(1, 2, *mask.shape[1:])
    p = nchw(prior) if prior is not None else None
    lo, hi = (-1.0 - p, 1.0 - p) if p is not None else (-1.0, 1.0)
    known = torch.zeros_like(p) if p is not None else nchw(dense)
    noise = torch.randn(known.shape, generator=torch.Generator().manual_seed(0)).contiguous(memory_format=torch.channels_last)

    @torch.no_grad()
    def run(autocast: bool):
        x = torch.where(gen, noise, known)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            term = model.coord_term()
            for i in range(steps):
                a_t, s_t = math.sqrt(1 / (1 + math.exp(-lam[i]))), math.sqrt(1 / (1 + math.exp(lam[i])))
                a_s, s_s = math.sqrt(1 / (1 + math.exp(-lam[i + 1]))), math.sqrt(1 / (1 + math.exp(lam[i + 1])))
                inp = torch.cat([x, p], dim=1) if p is not None else x
                out = model(inp, x.new_full((1,), float(lam[i])), term).float()
                eps = s_t * x + a_t * out if dcfg.prediction == "v" else out
                x0 = torch.clamp((x - s_t * eps) / a_t, lo, hi) if dcfg.clip_x0 else (x - s_t * eps) / a_t
                x = torch.where(gen, a_s * x0 + s_s * ((x - a_t * x0) / s_t), known)
        return x

    out = {}
    for name, ac in (("float32 channels-last", False), ("bfloat16 autocast", True)):
        run(ac)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            run(ac)
            times.append(time.perf_counter() - t0)
        out[name] = float(np.median(times))
    return out


def _errors_from_json(path: Path) -> dict:
    res = json.loads(Path(path).read_text()).get("results", {})
    return {n: {"masked_m": r["masked"]["depth_mae_m"], "seed_m": r["seed"]["depth_mae_m"]} for n, r in res.items()}


def _errors_from_meta(meta: dict) -> dict:
    val = (meta.get("extra") or {}).get("val") or {}
    return {n: {"masked_m": r["masked"]["depth_mae_m"], "seed_m": r["seed"]["depth_mae_m"]} for n, r in val.items()}


def _parser():
    p = argparse.ArgumentParser(prog="python -m benchmarks.time_to_quality", description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)  # fmt: skip
    p.add_argument("--teacher", default=None, help="teacher checkpoint (default: the packaged diffusion model)")
    p.add_argument("--teacher-steps", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--workdir", default=None, help="an experiments.distill run: its students and validate_val.json")
    p.add_argument("--student", default=None, help="one student checkpoint (an experiments.distill --export bundle)")
    p.add_argument("--student-steps", type=int, nargs="+", default=[1, 2],
                   help="with --workdir: the stages student<N> timed at N steps")  # fmt: skip
    p.add_argument("--results", default=None, help="validate json with the val errors (default WORKDIR/validate_val.json)")
    p.add_argument("--data-dir", default=None, help="compute the val errors on this folder's val scans instead")
    p.add_argument("--repeats", type=int, default=5, help="timed calls per row (median)")
    p.add_argument("--no-torch", action="store_true", help="skip the PyTorch twin even if torch imports")
    p.add_argument("--json", default=None, help="write the rows and the summary here")
    return p


def select_models(args, teacher) -> tuple[dict, dict]:
    """({name: (params, steps)}, {name: {"masked_m", "seed_m"}}) for the parsed ``args``: the
    ``teacher`` at ``--teacher-steps``, plus a ``--workdir``'s stages or one ``--student``."""
    from lidarup_jax.model.checkpoint import list_steps, read_meta, restore_params

    models = {f"teacher@{s}": (teacher, s) for s in args.teacher_steps}
    errors = _errors_from_json(Path(args.results)) if args.results else {}
    if args.workdir:
        for n in args.student_steps:
            path = Path(args.workdir) / f"student{n}" / "checkpoints"
            if list_steps(path):
                models[f"student{n}@{n}"] = (restore_params(path), n)
        results = Path(args.results or Path(args.workdir) / "validate_val.json")
        if results.exists():
            errors = _errors_from_json(results)
    elif args.student:
        student = restore_params(Path(args.student))
        n = student.config.sample_steps
        models[f"student{n}@{n}"] = (student, n)
        if not args.results:
            errors = _errors_from_meta(read_meta(Path(args.student)))
    return models, errors


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    import jax

    from lidarup_jax.model.checkpoint import default_checkpoint_path, restore_params

    teacher = restore_params(args.teacher or default_checkpoint_path())
    models, errors = select_models(args, teacher)
    if args.data_dir:
        from experiments.distill import score_models
        from lidarup_jax.data.parts import load_part

        images, _ = load_part("val", args.data_dir, teacher.config.image)
        scored = score_models(models, images, point_metrics=False)
        errors = {n: {"masked_m": r["masked"]["depth_mae_m"], "seed_m": r["seed"]["depth_mae_m"]} for n, r in scored.items()}
    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}); batch 1, "
          f"{teacher.config.image.height}x{teacher.config.image.width}, config {teacher.config.name}; median of {args.repeats}", flush=True)
    rows = []
    for name, (params, steps) in models.items():
        seconds, compile_s = time_sampler(params, steps, args.repeats)
        rows.append({"name": name, "steps": steps, "seconds": seconds, "compile_s": compile_s,
                     "masked_m": errors.get(name, {}).get("masked_m", float("nan")),
                     "seed_m": errors.get(name, {}).get("seed_m", float("nan"))})  # fmt: skip
        print(f"  {name}: {seconds:.3f} s/scan (compile {compile_s:.1f} s)", flush=True)
    try:
        table = format_table(rows)
    except ValueError as exc:
        print(f"time_to_quality: {exc}", file=sys.stderr)
        return 2
    print(table)
    summary = time_to_quality(rows)
    twin = {} if args.no_torch else time_torch_twin(teacher, 8, args.repeats)
    if twin:
        ours8 = next(r["seconds"] for r in rows if r["name"] == "teacher@8")
        print("\nPyTorch twin, same network, 8 steps, batch 1 (same run):")
        for k, v in twin.items():
            line = f"  {k}: {v:.3f} s/scan; ours teacher@8 / twin = {ours8 / v:.2f}"
            if summary["student"]:
                line += f"; twin / our time-to-quality ({summary['student']['name']}) = {v / summary['student']['seconds']:.2f}x"
            print(line)
    elif not args.no_torch:
        print("\n(torch is not importable here: the PyTorch twin was not timed)")
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "summary": summary, "torch": twin}, indent=1, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())

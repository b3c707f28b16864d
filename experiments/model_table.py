"""Which model to use: accuracy on unseen real scans and time per scan of every packaged model.

    python -m experiments.gather_real --from ../shared/data/lidar --to data/real   # once
    python -m experiments.model_table --data-dir data/real     # writes docs/models.md, rewrites README's table

Entries (each as ``lidarup upsample`` runs it):

* ``diffusion`` — the shipped diffusion model (``default_checkpoint_path()``), at its own step count;
* ``diffusion/dense`` — ``--dense``: the same chain read without its predicted ray drop;
* ``diffusion/dense-mean`` — ``--dense --samples K`` (``--dense-samples``, default 4, the count
  chosen on validation): the mean of K such samples per pixel where most of them have a return
  (`lidarup_jax.diffusion.summary.summarize_samples`, rule "majority", what ``lidarup upsample``
  writes), the point estimate for the lowest ``masked`` error;
* ``regression`` — ``--model regression``: the one-pass regression model, "no return" where its
  validity probability is under 0.5 (`lidarup_jax.regression.predict`);
* ``fill`` — validity-aware linear interpolation (`lidarup_jax.diffusion.prior.column_fill`);
* ``bilinear`` — plain bilinear interpolation of the normalised image (the paper's baseline).

Accuracy: the ``test`` part of the scene split (``lidarup_jax/data/kitti_split.tsv``: whole
drives none of the models trained or were tuned on; ``--part val``: the validation part, which
chose the step and sample counts, its table written to ``--out`` only, never to the README),
thinned 4x at row offset 0, scored by
`lidarup_jax.evaluation.offsets.score_offsets` under both protocols (``masked``: generated
pixels whose truth has a return; ``seed``: every pixel) with point metrics. The diffusion model
samples with the keys ``experiments.evaluate`` gives method ``ours`` (seed 0), so every figure
is deterministic. Time: the library call on one 64 x 1024 scan, median of
``--repeats`` runs after a compiling call, on this machine's CPU (named from ``lscpu``).

The README's table sits between the markers ``<!-- model-table:start -->`` and
``<!-- model-table:end -->``; everything between them is replaced (`rewrite_between_markers`).
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

REPO = Path(__file__).resolve().parents[1]
START_MARKER = "<!-- model-table:start -->"
END_MARKER = "<!-- model-table:end -->"
COMMAND = "python -m experiments.model_table --data-dir data/real"
GATHER = "python -m experiments.gather_real --from ../shared/data/lidar --to data/real"
RATIO = 4
DENSE_SAMPLES = 4  # samples of the dense point estimate (chosen on validation: docs/QUALITY.md, issue 29)
ENTRIES = ("diffusion", "diffusion/dense", "diffusion/dense-mean", "regression", "regression/dense", "fill", "bilinear")


def labels(steps: dict, dense_samples: int = DENSE_SAMPLES) -> dict:
    """Row titles; ``steps``: the sampled entries' step counts (`_steps`); ``dense_samples``: K of
    the dense point estimate."""
    def n(e):
        return f"{steps[e]} step" + ("s" if steps[e] != 1 else "")

    return {"diffusion": f"diffusion (default), {n('diffusion')}", "diffusion/dense": f"diffusion `--dense`, {n('diffusion')}",
            "diffusion/dense-mean": f"diffusion `--dense --samples {dense_samples}`, {n('diffusion')}",
            "regression": "`--model regression` (one pass)", "regression/dense": "`--model regression --dense`",
            "fill": "`fill` (validity-aware linear)", "bilinear": "bilinear"}  # fmt: skip

# (protocol, metric, column title, format) of docs/models.md; README shows the first three
FULL_COLUMNS = (
    ("masked", "depth_mae_m", "masked depth MAE [m]", "{:.3f}"),
    ("seed", "depth_mae_m", "seed depth MAE [m]", "{:.3f}"),
    ("seed", "chamfer_mean_m", "seed Chamfer [m]", "{:.3f}"),
    ("masked", "depth_rmse_m", "masked depth RMSE [m]", "{:.3f}"),
    ("masked", "chamfer_mean_m", "masked Chamfer [m]", "{:.3f}"),
    ("masked", "voxel_tulip_f1", "masked voxel F1", "{:.3f}"),
    ("seed", "voxel_tulip_f1", "seed voxel F1", "{:.3f}"),
    ("masked", "reflectance_mae", "masked refl. MAE", "{:.4f}"),
    ("seed", "reflectance_mae", "seed refl. MAE", "{:.4f}"),
)


class MarkerError(ValueError):
    """The README lacks the table's markers (or has them out of order, or twice)."""


def rewrite_between_markers(text: str, block: str, start: str = START_MARKER, end: str = END_MARKER) -> str:
    """``text`` with everything between the ``start`` and ``end`` marker lines replaced by ``block``.

    The markers themselves stay; ``block`` is put on its own lines between them. Raises
    `MarkerError` unless each marker occurs exactly once, ``start`` before ``end``.
    """
    for m in (start, end):
        if text.count(m) != 1:
            raise MarkerError(f"expected the marker {m!r} exactly once, found it {text.count(m)} times")
    i, j = text.index(start), text.index(end)
    if j < i:
        raise MarkerError(f"the marker {end!r} comes before {start!r}")
    return text[: i + len(start)] + "\n" + block.strip("\n") + "\n" + text[j:]


def cpu_name() -> str:
    """'Model name' from lscpu, with the CPU count (platform.processor() where lscpu is missing)."""
    name = ""
    try:
        out = subprocess.run(["lscpu"], capture_output=True, text=True, check=False, timeout=10).stdout
        name = next((ln.split(":", 1)[1].strip() for ln in out.splitlines() if ln.startswith("Model name")), "")
    except (OSError, subprocess.SubprocessError):
        pass
    return f"{name or platform.processor() or 'unknown CPU'}, {os.cpu_count()} CPUs"


# --------------------------------------------------------------------------------------------
# The entries: one predict function for scoring, one library call for timing
# --------------------------------------------------------------------------------------------


def load_models(args) -> dict:
    from lidarup_jax.model.checkpoint import default_checkpoint_path, restore_params

    def load(path, model):
        return restore_params(Path(path) if path else default_checkpoint_path(model=model))

    return {"diffusion": load(args.checkpoint, "diffusion"), "regression": load(args.regress_checkpoint, "regression")}


def _steps(models) -> dict:
    """Each sampled model's own step count (its config's ``sample_steps``, as `lidarup upsample` uses)."""
    n = int(models["diffusion"].config.sample_steps)
    return {"diffusion": n, "diffusion/dense": n, "diffusion/dense-mean": n}


def make_predict(models: dict, spec, ratio: int = RATIO, dense_samples: int = DENSE_SAMPLES):
    """``predict(gt, mask, r0, scan_indices)`` for `score_offsets`: every entry's (B, H, W, 2) at
    row factor ``ratio`` (the dense point estimate over ``dense_samples`` samples)."""
    from lidarup_jax import regression
    from lidarup_jax.diffusion import sampling
    from lidarup_jax.diffusion.prior import column_fill
    from lidarup_jax.diffusion.summary import summarize_samples
    from lidarup_jax.diffusion.validity import read_generated
    from lidarup_jax.evaluation import scan_keys

    from experiments.regress import offset_interpolation

    steps = _steps(models)

    def diffusion_entries(gt, mask, keys):
        """K raw chains per scan (keys (B, K), as experiments.evaluate draws "ours"), read as the
        three diffusion entries: sample 0 with and without drops, and the ``--dense --samples K``
        point estimate (the K samples without drops, summarised as `lidarup upsample` writes them)."""
        b, k = keys.shape
        gt, mask = jnp.asarray(gt), jnp.asarray(mask)
        raw = sampling.sample_inpaint(models["diffusion"], jnp.repeat(gt, k, axis=0), jnp.repeat(mask, k, axis=0),
                                      keys.reshape(-1), steps=steps["diffusion"], reading="raw")  # fmt: skip
        raw = raw.reshape((b, k) + raw.shape[1:])
        known, generate = gt[:, None], mask[:, None] > 0.5
        keep = np.asarray(read_generated(raw, known, generate, "keep"))  # (B, K, H, W, 2)
        return {"diffusion": read_generated(raw[:, 0], known[:, 0], generate[:, 0], "drop"), "diffusion/dense": keep[:, 0],
                "diffusion/dense-mean": summarize_samples(np.moveaxis(keep, 1, 0), spec, rule="majority")["mean"]}  # fmt: skip

    def predict(gt, mask, r0, scan_indices):
        keys = scan_keys(0, "ours", list(scan_indices), dense_samples)
        settings = regression.RegressionSettings(ratio=ratio)
        dense = regression.RegressionSettings(ratio=ratio, drop_threshold=0.0)
        return {
            **diffusion_entries(gt, mask, keys),
            "regression": regression.predict_dense(models["regression"], gt, mask, settings),
            "regression/dense": regression.predict_dense(models["regression"], gt, mask, dense),
            "fill": column_fill(gt, mask, spec),
            "bilinear": offset_interpolation(jnp.asarray(gt), ratio, r0, "bilinear", spec),
        }

    return predict


def time_entries(models: dict, sparse: np.ndarray, repeats: int = 5, dense_samples: int = DENSE_SAMPLES) -> dict:
    """{entry: median seconds} of the library call on one (H/r, W, 2) sparse scan, after a compile."""
    import lidarup_jax as lj
    from lidarup_jax import regression
    from lidarup_jax.diffusion.prior import column_fill
    from lidarup_jax.diffusion.sampling import upsample_samples
    from lidarup_jax.diffusion.summary import summarize_samples
    from lidarup_jax.evaluation import baselines

    spec = models["diffusion"].config.image
    steps = _steps(models)
    h = sparse.shape[0] * RATIO
    mask = jnp.asarray((np.arange(h) % RATIO != 0)[None, :, None] * np.ones((1, h, sparse.shape[1]), np.float32))
    dense = jnp.full((1, h, sparse.shape[1], 2), -1.0).at[:, ::RATIO].set(sparse)
    fill = jax.jit(functools.partial(column_fill, spec=spec))
    calls = {
        "diffusion": lambda: lj.upsample(models["diffusion"], sparse, steps=steps["diffusion"]),
        "regression": lambda: regression.predict(models["regression"], sparse, ratio=RATIO),
        "fill": lambda: fill(dense, mask),
        "bilinear": lambda: baselines.interpolate_rows(sparse, RATIO, "bilinear", spec=spec),
    }
    out = {}
    calls["diffusion/dense"] = lambda: lj.upsample(models["diffusion"], sparse, steps=steps["diffusion"], reading="keep")
    calls["diffusion/dense-mean"] = lambda: summarize_samples(
        upsample_samples(models["diffusion"], sparse, steps=steps["diffusion"], num_samples=dense_samples, reading="keep"),
        spec, rule="majority")["mean"]  # fmt: skip
    calls["regression/dense"] = lambda: regression.predict(models["regression"], sparse, ratio=RATIO,
                                                           settings=regression.RegressionSettings(ratio=RATIO, drop_threshold=0.0))
    for name, call in calls.items():
        jax.block_until_ready(call())  # compile
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            jax.block_until_ready(call())
            times.append(time.perf_counter() - t)
        out[name] = statistics.median(times)
    return out


# --------------------------------------------------------------------------------------------
# Tables
# --------------------------------------------------------------------------------------------


def _seconds(s: float) -> str:
    return f"{s:.2f} s" if s >= 0.1 else f"{s * 1000:.1f} ms"


def readme_table(results: dict, times: dict, machine: str, n_scans: int, steps: dict, load: float,
                 dense_samples: int = DENSE_SAMPLES) -> str:  # fmt: skip
    """The README's block: the small table and the command under it."""
    names = labels(steps, dense_samples)
    lines = ["| model | masked depth MAE [m] | seed depth MAE [m] | Chamfer [m] | time per scan |",
             "|:--|--:|--:|--:|--:|"]  # fmt: skip
    for e in ENTRIES:
        cells = [fmt.format(results[e][p][k]) for p, k, _, fmt in FULL_COLUMNS[:3]]
        lines.append(f"| {names[e]} | " + " | ".join(cells) + f" | {_seconds(times[e])} |")
    lines += ["", f"{n_scans} real KITTI scans of drives no model saw (the split's `test` part), 4× (16 → 64 rows);",
              "`masked`: generated pixels whose truth has a return, `seed`: every pixel (the authors' code);",
              f"Chamfer over the whole cloud. Time: one 64×1024 scan on {machine} (load average {load:.1f}). Made by",
              "", "```bash", GATHER + "   # once: the split's scans",
              COMMAND.ljust(len(GATHER)) + "   # docs/models.md: every metric, the machine", "```"]  # fmt: skip
    return "\n".join(lines)


def models_markdown(results: dict, times: dict, machine: str, names: list, load: tuple, seconds: float,
                    repeats: int, steps: dict, part: str = "test", out_name: str = "OUT.md",
                    dense_samples: int = DENSE_SAMPLES) -> str:  # fmt: skip
    titles = labels(steps, dense_samples)
    if part == "test":
        where = ("`test` part of the scene split (`lidarup_jax/data/kitti_split.tsv`: whole KITTI drives no model was "
                 "trained or tuned on)")
        title, command, also = "on unseen real scans", COMMAND, "; it also rewrites the table in [README.md](../README.md)"
    else:
        where = f"`{part}` part of the scene split (`lidarup_jax/data/kitti_split.tsv`), the part that chose the settings"
        k = "" if dense_samples == DENSE_SAMPLES else f" --dense-samples {dense_samples}"
        title, command, also = f"on the {part} part", f"{COMMAND} --part {part} --out {out_name}{k}", ""
    head = "| model | " + " | ".join(t for _, _, t, _ in FULL_COLUMNS) + " | time per scan |"
    lines = [
        f"# Which model to use: every packaged model {title}",
        "",
        f"Generated by `{command}` (do not edit by hand{also}). The scans are the {where}: "
        + ", ".join(f"`{n}`" for n in names) + ".",
        "Each is thinned 4× (rows 0, 4, 8, … kept) and scored by `lidarup_jax.evaluation.offsets.score_offsets`;",
        "mean over scans. `masked`: generated pixels whose truth has a return (the paper's text); `seed`: every",
        "pixel, empty ones included (the authors' code). Point metrics (Chamfer: mean nearest-neighbour distance",
        "both ways; voxel F1 on 0.1 m voxels) on the generated rows' points (`masked`) or the whole cloud (`seed`).",
        "The diffusion model samples with seed 0 (the keys `experiments.evaluate` uses), so the accuracy",
        "columns are deterministic.",
        "",
        head,
        "|:--|" + "--:|" * (len(FULL_COLUMNS) + 1),
    ]
    for e in ENTRIES:
        cells = [fmt.format(results[e][p].get(k, float("nan"))) for p, k, _, fmt in FULL_COLUMNS]
        lines.append(f"| {titles[e]} | " + " | ".join(cells) + f" | {_seconds(times[e])} |")
    lines += [
        "",
        f"What each entry is, as `lidarup upsample` runs it: the default is the diffusion model at its own step count ({steps['diffusion']});",
        "`--model regression` is one network pass that leaves a pixel empty where it predicts no return",
        "(probability under 0.5); `--dense` keeps every generated point instead (a model with a validity output:",
        "the regression model, a diffusion model with a validity channel; the others are unchanged by it);",
        f"`--dense --samples {dense_samples}` is the mean of {dense_samples} such dense samples per pixel (the point estimate);",
        "`fill` and bilinear are interpolations (`python -m experiments.evaluate --methods fill bilinear`).",
        "",
        "## Time per scan",
        "",
        "The library call on one 64×1024 scan (`upsample(params, sparse, steps=…)`, `regression.predict`,",
        f"`column_fill` under `jit`, `baselines.interpolate_rows`), median of {repeats} runs after a compiling call,",
        f"float32, batch 1. Machine: {machine}; Python {platform.python_version()}, jax {jax.__version__};",
        f"load average at the start {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} (1 / 5 / 15 min: other jobs share",
        f"these cores, so times vary from run to run). The whole command took {seconds:.0f} s.",
        "",
    ]
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.model_table", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)  # fmt: skip
    p.add_argument("--data-dir", default="data/real", help="folder of the split's scans (experiments.gather_real --to)")
    p.add_argument("--checkpoint", default=None, help="diffusion model (default: the packaged one)")
    p.add_argument("--regress-checkpoint", default=None, help="regression model (default: the packaged one)")
    p.add_argument("--repeats", type=int, default=5, help="timed runs per model (the median is reported)")
    p.add_argument("--part", default="test", choices=("test", "val"),
                   help="the split part scored: test (docs/models.md, README) or val (what chose the settings; --out only)")
    p.add_argument("--out", default=None, help="the full table (default: docs/models.md for --part test)")
    p.add_argument("--dense-samples", type=int, default=DENSE_SAMPLES,
                   help="K of the dense point estimate (--dense --samples K); only the default may write README/models.md")
    p.add_argument("--readme", default=str(REPO / "README.md"), help="README whose marked table is rewritten ('' to skip)")
    return p


def main(argv=None) -> int:
    from lidarup_jax.data.parts import load_part
    from lidarup_jax.data.splits import SplitError
    from lidarup_jax.evaluation.offsets import score_offsets

    args = build_parser().parse_args(argv)
    t0, load = time.perf_counter(), os.getloadavg()
    if args.dense_samples < 2:
        print(f"error: --dense-samples must be >= 2, got {args.dense_samples}", file=sys.stderr)
        return 2
    if (args.part != "test" or args.dense_samples != DENSE_SAMPLES) and args.out is None:
        print(f"error: --part {args.part} / --dense-samples {args.dense_samples} need --out (docs/models.md holds the "
              f"test part with --dense-samples {DENSE_SAMPLES})", file=sys.stderr)
        return 2
    args.out = args.out or str(REPO / "docs/models.md")
    readme = Path(args.readme) if args.readme and args.part == "test" and args.dense_samples == DENSE_SAMPLES else None
    if readme is not None:  # fail before the slow part when the markers are missing
        rewrite_between_markers(readme.read_text(), "")
    models = load_models(args)
    spec = models["diffusion"].config.image
    for name, m in models.items():
        if m.config.image != spec:
            print(f"error: the {name} model's image geometry differs from the diffusion model's", file=sys.stderr)
            return 2
    try:
        images, names = load_part(args.part, args.data_dir, spec)
    except SplitError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"scoring {len(names)} {args.part} scans: {', '.join(names)}", file=sys.stderr)
    predict = make_predict(models, spec, dense_samples=args.dense_samples)
    results = score_offsets(predict, ENTRIES, images, spec, ratio=RATIO, offsets=(0,))
    print("timing one scan per model ...", file=sys.stderr)
    times = time_entries(models, images[0][::RATIO], repeats=args.repeats, dense_samples=args.dense_samples)
    machine, seconds = cpu_name(), time.perf_counter() - t0
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    steps = _steps(models)
    out.write_text(models_markdown(results, times, machine, names, load, seconds, args.repeats, steps, args.part, args.out,
                                   args.dense_samples))
    if args.part == "test":
        block = readme_table(results, times, machine, len(names), steps, load[0])
        if readme is not None:
            readme.write_text(rewrite_between_markers(readme.read_text(), block))
        print(block)
    else:
        print("\n".join(ln for ln in out.read_text().splitlines() if ln.startswith("|")))
    print(f"wrote {out}" + (f" and the table in {readme}" if readme else "") + f" ({seconds:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

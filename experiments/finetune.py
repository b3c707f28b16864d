"""Fine-tune the shipped model on your own dense scans, with a before / after table.

    python -m experiments.finetune --data-dir my_scans/ --out runs/finetune

What it does, on CPU by default:

1. lists the scans under ``--data-dir`` (KITTI-format ``.bin``, searched recursively, sorted by
   path) and keeps the last ``--holdout`` of them out of training;
2. scores the starting model (``--init-from``, default the shipped one) on the held-out
   scans at ``--ratio``× (the sparse inputs are the dense scans thinned to every r-th row) and
   ``--eval-steps`` steps, next to nearest / bilinear / validity-aware linear interpolation;
3. trains from those weights on the remaining scans, thinned the same way (optionally mixed
   with ``--mix-synthetic`` generated scans so that a handful of scans is not overfitted),
   checkpointing in ``OUT/checkpoints`` (an interrupted run resumes);
4. scores the result on the same held-out scans and writes ``OUT/finetune.md`` (the before /
   after table) and ``OUT/finetune.json``; ``lidarup upsample --checkpoint OUT/checkpoints``
   then uses the fine-tuned weights.

The scans must fit the model's range-image geometry (the shipped model: HDL-64E-like,
64 × 1024, +3° to −25°); for another beam layout train a model for it with
``python -m experiments.train --config my_sensor.json --data-dir ...``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

from experiments.common import experiment_parser, fit_or_exit, held_out_names, option_int
from experiments.train import training_pool
from lidarup_jax.data.sources import BinDirectorySource
from lidarup_jax.evaluation import EvalSettings, evaluate, to_jsonable
from lidarup_jax.fitting.fit import FitOptions, with_train_overrides
from lidarup_jax.model.checkpoint import CheckpointError, default_checkpoint_path, restore_params


def build_parser() -> argparse.ArgumentParser:
    p = experiment_parser("experiments.finetune", "Fine-tune a lidarup-jax model on a directory of dense scans and report before / after.")
    p.add_argument("--data-dir", required=True, help="directory of dense KITTI-format .bin scans")
    p.add_argument("--out", required=True, help="work directory: checkpoints, logs, finetune.md / .json")
    p.add_argument("--init-from", default=None, help="starting checkpoint (default: the shipped model)")
    p.add_argument("--holdout", type=int, default=2, help="last K scans (sorted by path) kept out of training")
    p.add_argument("--steps", type=int, default=600, help="optimiser steps")
    p.add_argument("--learning-rate", type=float, default=2e-4, help="peak learning rate (lower than from scratch)")
    p.add_argument("--batch-size", type=int, default=None, help="batch size (default: the model's config)")
    p.add_argument("--mix-synthetic", type=int, default=256, help="built-in synthetic scans mixed into training (0: none)")
    p.add_argument("--repeat-real", type=int, default=None, help="repeats of each training scan in the pool (default: about as many as --mix-synthetic)")
    p.add_argument("--ratio", type=int, default=None, help="row upsampling factor of the table (default: the model's)")
    p.add_argument("--eval-steps", type=int, default=8, help="sampling steps of the table")
    p.add_argument("--checkpoint-every", type=int, default=100, help="steps between checkpoints")
    p.add_argument("--seed", type=int, default=0, help="seed of training and sampling")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.add_argument("--no-sample-panels", dest="sample_panels", action="store_false",
                   help="do not draw a sample panel at each checkpoint (each costs a sampling run and ~2 s of matplotlib)")
    return p


_TABLE_METHODS = ("nearest", "bilinear", "fill")


def _score(params, source, ratio: int, steps: int, seed: int, progress: bool) -> dict:
    """Masked / seed depth and reflectance errors of `params` and the interpolations on `source`."""
    settings = EvalSettings(
        ratio=ratio, methods=_TABLE_METHODS + ("ours",), steps=(steps,), seed=seed, batch_size=2,
        point_metrics=False, example_scans=0,
    )  # fmt: skip
    out = evaluate(source, settings, params=params, progress=progress, log=lambda m: None)
    return out.results["methods"]


def _table(before: dict, after: dict, steps: int) -> str:
    rows = [("Nearest-neighbor", "nearest", before), ("Bilinear", "bilinear", before),
            ("Validity-aware linear", "fill", before), ("Ours, before fine-tuning", f"ours@{steps}", before),
            ("Ours, after fine-tuning", f"ours@{steps}", after)]  # fmt: skip
    lines = [
        "| Method | Depth MAE masked [m] | Depth MAE seed [m] | Depth RMSE masked [m] | Refl. MAE masked | MAE / bilinear (masked) |",
        "|:--|--:|--:|--:|--:|--:|",
    ]
    bil = before["bilinear"]["masked"]["depth_mae_m"]
    for label, key, res in rows:
        m, s = res[key]["masked"], res[key]["seed"]
        lines.append(
            f"| {label} | {m['depth_mae_m']:.3f} | {s['depth_mae_m']:.3f} | {m['depth_rmse_m']:.3f} | "
            f"{m['reflectance_mae']:.4f} | {m['depth_mae_m'] / bil:.2f} |"
        )
    return "\n".join(lines)


def _train(args, start_config, init_from: str, scans, held_out, repeat: int) -> dict:
    """`fit` from the `init_from` weights on `scans` (x `repeat`, + synthetic), in ``args.out``."""

    config = with_train_overrides(start_config, steps=args.steps, batch_size=args.batch_size)
    config = dataclasses.replace(config, train=dataclasses.replace(
        config.train, learning_rate=args.learning_rate, checkpoint_every=args.checkpoint_every,
        log_every=min(50, args.steps)))  # fmt: skip
    pool, extra = training_pool(scans, repeat_real=repeat, mix_synthetic=args.mix_synthetic, seed=args.seed)
    description = f"{len(scans)} .bin scans under {Path(args.data_dir)} ({len(held_out)} held out: {held_out_names(held_out.files)}){extra}"
    return fit_or_exit(config, pool, args.out, seed=args.seed, init_from=init_from, held_out=held_out,
                       description=description, options=FitOptions(eval_scans=0, progress=not args.quiet, sample_panels=args.sample_panels))  # fmt: skip


def run(args) -> dict:
    init_from = args.init_from or str(default_checkpoint_path())
    try:
        start = restore_params(init_from)
    except CheckpointError as exc:
        raise SystemExit(f"--init-from: {exc}")
    root = Path(args.data_dir)
    if not root.is_dir():
        raise SystemExit(f"--data-dir {root}: no such directory")
    try:
        scans = BinDirectorySource(root, start.config.image)
    except (FileNotFoundError, ValueError) as exc:
        raise SystemExit(f"--data-dir {root}: {exc}")
    if not 0 < args.holdout < len(scans):
        raise SystemExit(f"--holdout {args.holdout}: need 0 < K < {len(scans)} (the number of scans under {root})")
    option_int(args.steps, "--steps")
    held_out = scans.subset(range(len(scans) - args.holdout, len(scans)))
    n_train = len(scans) - args.holdout
    ratio = args.ratio or start.config.eval_ratio
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print(f"fine-tuning {init_from} on {n_train} scans under {root}; held out: "
          + ", ".join(Path(f).name for f in held_out.files))  # fmt: skip

    before = _score(start, held_out, ratio, args.eval_steps, args.seed, not args.quiet)
    repeat = args.repeat_real or max(1, round(max(args.mix_synthetic, 1) / n_train))
    summary = _train(args, start.config, init_from, scans.subset(range(n_train)), held_out, repeat)
    if "stopped_by_signal" in summary:  # preempted: the checkpoint is saved, a rerun resumes
        raise SystemExit(0)
    tuned = restore_params(out / "checkpoints")
    after = _score(tuned, held_out, ratio, args.eval_steps, args.seed, not args.quiet)

    table = _table(before, after, args.eval_steps)
    header = (
        f"# Fine-tuning on {root}\n\n"
        f"Start: `{init_from}`; {args.steps} steps at learning rate {args.learning_rate:g} on {n_train} scans "
        f"(x{repeat}) + {args.mix_synthetic} synthetic; held out: {', '.join(Path(f).name for f in held_out.files)}. "
        f"{ratio}x upsampling (every {ratio}th row kept), {args.eval_steps} sampling steps, seed {args.seed}.\n\n"
    )
    (out / "finetune.md").write_text(header + table + "\n")
    record = {"init_from": init_from, "data_dir": str(root), "held_out": [str(f) for f in held_out.files],
              "train_scans": n_train, "ratio": ratio, "eval_steps": args.eval_steps, "train": summary,
              "before": before, "after": after}  # fmt: skip
    (out / "finetune.json").write_text(json.dumps(to_jsonable(record), indent=2))
    print(header + table)
    print(f"\nwrote {out / 'finetune.md'}; use it: lidarup upsample SCAN.bin -o out/ --checkpoint {out / 'checkpoints'}")
    return record


def main(argv=None) -> int:
    run(build_parser().parse_args(argv))
    return 0


if __name__ == "__main__":
    sys.exit(main())

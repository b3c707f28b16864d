"""Train a conditional LiDAR-upsampling diffusion model.

Examples::

    # CPU smoke run on the built-in procedural scenes (about 15 minutes on 2 cores)
    python -m experiments.train --config tiny

    # the paper's headline model on a directory of KITTI-format .bin scans
    python -m experiments.train --config c --data-dir /data/kitti360/data_3d_raw --workdir runs/c

    # on a prepared TFDS dataset (see `python -m lidarup_jax.data.prepare`)
    python -m experiments.train --config c --dataset kitti360 --data-dir /data/tfds

    # the paper configs train without augmentation, as the authors' code does; with azimuth
    # roll + left-right flip and bfloat16 compute instead:
    python -m experiments.train --config c --data-dir DIR --augment roll,flip --precision bfloat16

A run resumes from the latest checkpoint in --workdir. SIGTERM (preemption) saves a
checkpoint before exiting. This script only parses the command line, applies its overrides
to the config and picks the data source; the loop is `lidarup_jax.fitting.fit.fit`.
"""

from __future__ import annotations

if __name__ == "__main__":  # before the heavy imports: the process may restart with glibc allocator tunables (huge_pages.py)
    from lidarup_jax.huge_pages import reexec_with_huge_pages

    reexec_with_huge_pages()

import argparse
import dataclasses
import sys

from experiments.common import experiment_parser, fit_or_exit, held_out_names, option_int
from lidarup_jax.data import sources
from lidarup_jax.data.scans import BadScanError
from lidarup_jax.data.pipeline import augment_names
from lidarup_jax.fitting import parallel
from lidarup_jax.fitting.fit import FitOptions, adapt_init_weights, with_train_overrides
from lidarup_jax.model.checkpoint import CheckpointError, restore_params
from lidarup_jax.model.config import CONFIG_NAMES, load_config

DATASETS = ("synthetic", "bin", "kitti360", "kitti_raw", "semantickitti", "synlidar")
_CACHE_MAX_SCANS = 4096  # .bin directories up to this size are projected once and kept in memory (512 KiB per scan)


def build_parser() -> argparse.ArgumentParser:
    p = experiment_parser("experiments.train", "Train a conditional diffusion model for LiDAR range-image upsampling.")
    p.add_argument("--config", default=None,
                   help=f"configuration name ({', '.join(CONFIG_NAMES)}) or a .json config file "
                   "(default: tiny, or the --init-from checkpoint's own config)")  # fmt: skip
    p.add_argument("--init-from", default=None, metavar="CKPT",
                   help="start from these weights (an inference checkpoint, e.g. lidarup_jax/assets/default_model) "
                   "instead of a fresh initialisation: fine-tuning")  # fmt: skip
    p.add_argument(
        "--dataset",
        default=None,
        choices=DATASETS,
        help="data source; default: 'bin' when --data-dir is given, else the built-in 'synthetic' scene generator",
    )
    p.add_argument("--data-dir", default=None, help="directory of KITTI .bin scans, or the prepared TFDS data dir")
    p.add_argument("--workdir", default=None, help="checkpoints and logs (default runs/<config>); resumes if it has checkpoints")
    p.add_argument("--steps", type=int, default=None, help="total optimiser steps (default: the config's)")
    p.add_argument("--batch-size", type=int, default=None, help="global batch size (default: the config's)")
    p.add_argument("--seed", type=int, default=0, help="seed of initialisation, masks, noise and data order")
    p.add_argument("--learning-rate", type=float, default=None, help="peak learning rate (default: the config's)")
    p.add_argument("--checkpoint-every", type=int, default=None, help="steps between checkpoints (default: the config's)")
    p.add_argument("--log-every", type=int, default=None, help="steps between log lines (default: the config's)")
    p.add_argument("--augment", default=None, metavar="LIST",
                   help="input augmentations, comma-separated from roll, flip, or 'none' (default: the config's "
                   "train.augment: none for the paper configs, as R2DM and the authors' code; roll,flip for tiny)")  # fmt: skip
    p.add_argument("--precision", default=None, choices=("float32", "bfloat16"),
                   help="network compute dtype (model.compute_dtype; weights, optimiser state and loss stay "
                   "float32); default: the config's")  # fmt: skip
    p.add_argument("--synthetic-scans", type=int, default=256,
                   help="size of the synthetic training pool (generated on first use, then cached in memory)")
    p.add_argument("--mix-synthetic", type=int, default=0, metavar="N",
                   help="with --data-dir: add N built-in synthetic scans to the training pool")  # fmt: skip
    p.add_argument("--repeat-real", type=int, default=1, metavar="R",
                   help="with --data-dir: repeat each scan R times in the pool (weights a few real scans against --mix-synthetic)")  # fmt: skip
    p.add_argument("--holdout", type=int, default=0, metavar="K",
                   help="with --data-dir (.bin): keep the last K files (sorted by path) out of training for the final score")  # fmt: skip
    p.add_argument("--eval-scans", type=int, default=4, help="held-out scans for the final 4x score (0: skip)")
    p.add_argument("--eval-steps", type=int, default=8, help="sampling steps for the final score")
    p.add_argument("--no-sample-panels", dest="sample_panels", action="store_false",
                   help="do not draw a sample panel at each checkpoint (each costs a sampling run and ~2 s of matplotlib)")
    p.add_argument("--skip-bad", action="store_true", help="skip and count unreadable scans instead of stopping")
    p.add_argument("--num-threads", type=int, default=2, help="input-pipeline threads")
    g = p.add_argument_group("multi-host (JAX distributed runtime; see README)")
    g.add_argument("--coordinator-address", default=None, help="host:port of process 0 (or LIDARUP_COORDINATOR_ADDRESS)")
    g.add_argument("--num-processes", type=int, default=None, help="number of processes (or LIDARUP_NUM_PROCESSES)")
    g.add_argument("--process-id", type=int, default=None, help="this process's index (or LIDARUP_PROCESS_ID)")
    return p


def _override_train(config, args):
    """The config with the command line's training overrides (--steps, --augment, --precision, ...)."""
    if getattr(args, "precision", None) is not None and args.precision != config.model.compute_dtype:
        config = dataclasses.replace(config, model=dataclasses.replace(config.model, compute_dtype=args.precision))
    changes = {}
    if getattr(args, "augment", None) is not None:
        try:
            changes["augment"] = augment_names(args.augment)
        except ValueError as exc:
            raise SystemExit(f"--augment: {exc}")
    steps, batch_size = option_int(args.steps, "--steps"), option_int(args.batch_size, "--batch-size")
    config = with_train_overrides(config, steps=steps, batch_size=batch_size)
    for field_name, value in (
        ("learning_rate", args.learning_rate),
        ("checkpoint_every", args.checkpoint_every),
        ("log_every", args.log_every),
    ):
        if value is not None:
            changes[field_name] = value
    return dataclasses.replace(config, train=dataclasses.replace(config.train, **changes)) if changes else config


def training_pool(scans, *, repeat_real: int = 1, mix_synthetic: int = 0, seed: int = 0):
    """(source, description suffix): real `scans` (a BinDirectorySource; kept in memory when
    small), each repeated `repeat_real` times, plus `mix_synthetic` built-in synthetic scans."""
    train = sources.CachedSource(scans) if len(scans) <= _CACHE_MAX_SCANS else scans
    if repeat_real <= 1 and mix_synthetic <= 0:
        return train, ""
    parts = [(train, max(1, repeat_real))]
    if mix_synthetic <= 0:
        return sources.MixedSource(parts), f" x{repeat_real}"
    synthetic = sources.SyntheticSource(mix_synthetic, seed=1 + seed, image_spec=scans.image_spec)
    parts.append((sources.CachedSource(synthetic), 1))
    return sources.MixedSource(parts), f" x{max(1, repeat_real)} + {mix_synthetic} built-in synthetic scans"


def build_source(args, config):
    """The training source and a description (and a held-out eval source or None)."""
    on_error = "skip" if args.skip_bad else "raise"
    dataset = args.dataset or ("bin" if args.data_dir else "synthetic")
    if dataset != "bin" and (args.holdout or args.mix_synthetic or args.repeat_real != 1):
        raise SystemExit("--holdout, --mix-synthetic and --repeat-real need --data-dir with .bin scans")
    if dataset == "synthetic":
        train = sources.CachedSource(sources.SyntheticSource(args.synthetic_scans, seed=1 + args.seed, image_spec=config.image))
        held_out = sources.SyntheticSource(max(args.eval_scans, 1), seed=1_000 + args.seed, image_spec=config.image)
        return train, f"built-in synthetic scenes ({args.synthetic_scans} scans, cached)", held_out
    if args.data_dir is None:
        raise SystemExit(f"--dataset {dataset} needs --data-dir")
    if dataset == "bin":
        src = sources.BinDirectorySource(args.data_dir, config.image, on_error=on_error)
        held_out = None
        if args.holdout:
            if not 0 < args.holdout < len(src):
                raise SystemExit(f"--holdout {args.holdout}: need 0 < K < {len(src)} (the number of scans under {args.data_dir})")
            n_train = len(src) - args.holdout
            held_out = src.subset(range(n_train, len(src)))
            src = src.subset(range(n_train))
        description = f"{len(src)} .bin scans under {args.data_dir}"
        if held_out is not None:
            description += f" ({len(held_out)} held out: {held_out_names(held_out.files)})"
        train, extra = training_pool(src, repeat_real=args.repeat_real, mix_synthetic=args.mix_synthetic, seed=args.seed)
        return train, description + extra, held_out
    from lidarup_jax.data.datasets import TfdsSource  # imports tensorflow_datasets: only for --dataset

    src = TfdsSource(dataset, args.data_dir, "train", on_error=on_error)
    try:
        held_out = TfdsSource(dataset, args.data_dir, "test", on_error=on_error)
    except (FileNotFoundError, KeyError, ValueError):  # a dataset without a test split
        held_out = None
    if held_out is not None and len(held_out) == 0:
        held_out = None
    return src, f"{dataset} train split ({len(src)} scans) from {args.data_dir}", held_out


def _resolve_config(args):
    """--config (default tiny, or the --init-from checkpoint's own config) with the command
    line's overrides, checked against the --init-from weights."""
    init_params = None
    if args.init_from is not None:
        try:
            init_params = restore_params(args.init_from)
        except CheckpointError as exc:
            raise SystemExit(f"--init-from: {exc}")
    try:
        base_config = load_config(args.config or "tiny") if (args.config or init_params is None) else init_params.config
        config = _override_train(base_config, args)
    except ValueError as exc:
        raise SystemExit(str(exc))
    if init_params is not None:
        try:
            adapt_init_weights(config, init_params, f"--init-from {args.init_from}")
        except ValueError as exc:
            raise SystemExit(f"{exc}; leave --config out to fine-tune with the checkpoint's own config")
    return config


def run(args) -> dict:
    """Train as the command line says (`lidarup_jax.fitting.fit.fit`); errors become one-line exits."""
    config = _resolve_config(args)
    parallel.initialize_distributed(args.coordinator_address, args.num_processes, args.process_id)
    try:
        source, description, held_out = build_source(args, config)
    except BadScanError as exc:  # the library's hint names its keyword; this command's flag is --skip-bad
        raise SystemExit(str(exc).replace("use on_error='skip'", "pass --skip-bad"))
    try:
        options = FitOptions(num_threads=args.num_threads, eval_scans=args.eval_scans, eval_steps=args.eval_steps,
                             sample_panels=args.sample_panels)
    except ValueError as exc:
        raise SystemExit(str(exc))
    return fit_or_exit(config, source, args.workdir or f"runs/{config.name}", seed=args.seed, init_from=args.init_from,
                       held_out=held_out, description=description, options=options)  # fmt: skip


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    run(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())

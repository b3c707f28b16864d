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
checkpoint before exiting.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import time
from pathlib import Path

DATASETS = ("synthetic", "bin", "kitti360", "kitti_raw", "semantickitti", "synlidar")
_CACHE_MAX_SCANS = 4096  # .bin directories up to this size are projected once and kept in memory (512 KiB per scan)


def build_parser() -> argparse.ArgumentParser:
    from lidarup_jax.config import CONFIG_NAMES

    p = argparse.ArgumentParser(
        prog="python -m experiments.train",
        description="Train a conditional diffusion model for LiDAR range-image upsampling.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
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
    p.add_argument("--synthetic-scans", type=int, default=1024, help="size of the synthetic training pool (cached in memory)")
    p.add_argument("--mix-synthetic", type=int, default=0, metavar="N",
                   help="with --data-dir: add N built-in synthetic scans to the training pool")  # fmt: skip
    p.add_argument("--repeat-real", type=int, default=1, metavar="R",
                   help="with --data-dir: repeat each scan R times in the pool (weights a few real scans against --mix-synthetic)")  # fmt: skip
    p.add_argument("--holdout", type=int, default=0, metavar="K",
                   help="with --data-dir (.bin): keep the last K files (sorted by path) out of training for the final score")  # fmt: skip
    p.add_argument("--eval-scans", type=int, default=4, help="held-out scans for the final 4x score (0: skip)")
    p.add_argument("--eval-steps", type=int, default=8, help="sampling steps for the final score")
    p.add_argument("--skip-bad", action="store_true", help="skip and count unreadable scans instead of stopping")
    p.add_argument("--num-threads", type=int, default=2, help="input-pipeline threads")
    g = p.add_argument_group("multi-host (JAX distributed runtime; see README)")
    g.add_argument("--coordinator-address", default=None, help="host:port of process 0 (or LIDARUP_COORDINATOR_ADDRESS)")
    g.add_argument("--num-processes", type=int, default=None, help="number of processes (or LIDARUP_NUM_PROCESSES)")
    g.add_argument("--process-id", type=int, default=None, help="this process's index (or LIDARUP_PROCESS_ID)")
    return p


def _override_train(config, args):
    """The config with the command line's training overrides (--steps, --augment, --precision, ...)."""
    from lidarup_jax.data.pipeline import augment_names

    if getattr(args, "precision", None) is not None and args.precision != config.model.compute_dtype:
        config = dataclasses.replace(config, model=dataclasses.replace(config.model, compute_dtype=args.precision))
    changes = {}
    if getattr(args, "augment", None) is not None:
        try:
            changes["augment"] = augment_names(args.augment)
        except ValueError as exc:
            raise SystemExit(f"--augment: {exc}")
    if args.steps is not None:
        if args.steps < 1:
            raise SystemExit("--steps must be >= 1")
        changes["total_steps"] = args.steps
        if config.train.warmup_steps >= args.steps:
            changes["warmup_steps"] = max(0, args.steps // 10)
            changes["ema_start"] = min(config.train.ema_start, max(0, args.steps // 10))
    for field_name, value in (
        ("batch_size", args.batch_size),
        ("learning_rate", args.learning_rate),
        ("checkpoint_every", args.checkpoint_every),
        ("log_every", args.log_every),
    ):
        if value is not None:
            changes[field_name] = value
    return dataclasses.replace(config, train=dataclasses.replace(config.train, **changes)) if changes else config


def build_source(args, config):
    """The training source and a description (and a held-out eval source or None)."""
    from lidarup_jax.data import sources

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
            names = ", ".join(Path(f).name for f in held_out.files[:4]) + (" ..." if len(held_out) > 4 else "")
            description += f" ({len(held_out)} held out: {names})"
        train = sources.CachedSource(src) if len(src) <= _CACHE_MAX_SCANS else src
        if args.repeat_real > 1 or args.mix_synthetic > 0:
            parts = [(train, max(1, args.repeat_real))]
            if args.mix_synthetic > 0:
                synthetic = sources.SyntheticSource(args.mix_synthetic, seed=1 + args.seed, image_spec=config.image)
                parts.append((sources.CachedSource(synthetic), 1))
                description += f" x{max(1, args.repeat_real)} + {args.mix_synthetic} built-in synthetic scans"
            else:
                description += f" x{args.repeat_real}"
            train = sources.MixedSource(parts)
        return train, description, held_out
    src = sources.TfdsSource(dataset, args.data_dir, "train", on_error=on_error)
    try:
        held_out = sources.TfdsSource(dataset, args.data_dir, "test", on_error=on_error)
    except (FileNotFoundError, KeyError, ValueError):  # a dataset without a test split
        held_out = None
    if held_out is not None and len(held_out) == 0:
        held_out = None
    return src, f"{dataset} train split ({len(src)} scans) from {args.data_dir}", held_out


def _final_score(params, held_out, args, log):
    """4x upsampling score of the trained model vs bilinear interpolation (masked protocol)."""
    import jax
    import numpy as np

    from lidarup_jax import baselines, metrics
    from lidarup_jax.sampling import upsample

    n = min(args.eval_scans, len(held_out))
    gt = np.stack([held_out[i]["image"] for i in range(n)])
    ratio = params.config.eval_ratio
    sparse = gt[:, ::ratio]
    t0 = time.perf_counter()
    ours = np.asarray(upsample(params, sparse, steps=args.eval_steps, key=jax.random.key(args.seed)))
    t_ours = time.perf_counter() - t0
    bil = np.asarray(baselines.interpolate_rows(sparse, ratio, "bilinear"))
    mask = np.broadcast_to((np.arange(gt.shape[1]) % ratio != 0)[None, :, None], gt.shape[:3])
    spec = params.config.image

    def score(pred):
        m = metrics.image_errors(pred, gt, mask, spec, protocol="masked")
        return {k.split("/", 1)[1]: float(v) for k, v in m.items()}

    m_ours, m_bil = score(ours), score(bil)
    log(
        f"4x upsampling on {n} held-out scans (protocol 'masked', {args.eval_steps} steps, {t_ours:.1f} s): "
        f"depth MAE ours {m_ours['depth_mae_m']:.3f} m vs bilinear {m_bil['depth_mae_m']:.3f} m "
        f"(ratio {m_ours['depth_mae_m'] / max(m_bil['depth_mae_m'], 1e-12):.2f}); "
        f"reflectance MAE ours {m_ours['reflectance_mae']:.4f} vs bilinear {m_bil['reflectance_mae']:.4f}"
    )
    return {"ours": m_ours, "bilinear": m_bil, "scans": n, "steps": args.eval_steps}


def _sample_panel(params, image, args):
    """Figure: sparse input, bilinear, ours (8 steps) and ground truth for one scan."""
    import jax
    import numpy as np

    from lidarup_jax import baselines, viz
    from lidarup_jax.sampling import upsample

    ratio = params.config.eval_ratio
    sparse = image[None, ::ratio]
    ours = np.asarray(upsample(params, sparse, steps=args.eval_steps, key=jax.random.key(args.seed)))[0]
    bil = np.asarray(baselines.interpolate_rows(sparse, ratio, "bilinear"))[0]
    shown_input = np.full_like(image, -1.0)
    shown_input[::ratio] = image[::ratio]
    panels = {f"input (every {ratio}th row)": shown_input, "bilinear": bil, f"ours ({args.eval_steps} steps)": ours, "ground truth": image}
    return viz.range_image_panel(panels, params.config.image)


def run(args) -> dict:
    import jax
    import numpy as np
    from tqdm import tqdm

    from lidarup_jax import parallel
    from lidarup_jax.checkpoint import CheckpointError, TrainCheckpointer
    from lidarup_jax.config import load_config
    from lidarup_jax.data.pipeline import make_train_iterator
    from lidarup_jax.training import init_train_state, train_step

    init_params = None
    if args.init_from is not None:
        from lidarup_jax.checkpoint import CheckpointError, restore_params

        try:
            init_params = restore_params(args.init_from)
        except CheckpointError as exc:
            raise SystemExit(f"--init-from: {exc}")
    try:
        base_config = load_config(args.config or "tiny") if (args.config or init_params is None) else init_params.config
        config = _override_train(base_config, args)
    except ValueError as exc:
        raise SystemExit(str(exc))
    same_net = init_params is not None and dataclasses.replace(
        init_params.config.model, compute_dtype=config.model.compute_dtype) == config.model  # fmt: skip
    if init_params is not None and (not same_net or init_params.config.image != config.image):
        raise SystemExit(
            f"--init-from {args.init_from}: its network / image geometry ({init_params.config.name!r}) differs from "
            f"config {config.name!r}; leave --config out to fine-tune with the checkpoint's own config"
        )
    if init_params is not None and init_params.config.model != config.model:  # only --precision differs
        init_params = init_params.replace(config=dataclasses.replace(init_params.config, model=config.model))
    parallel.initialize_distributed(args.coordinator_address, args.num_processes, args.process_id)
    main_process = parallel.is_main_process()
    mesh = parallel.data_mesh()
    try:
        local_batch = parallel.process_batch_size(config.train.batch_size, mesh)
    except ValueError as exc:
        raise SystemExit(str(exc))
    workdir = Path(args.workdir or f"runs/{config.name}")
    workdir.mkdir(parents=True, exist_ok=True)

    def log(msg):
        if main_process:
            tqdm.write(msg)

    from lidarup_jax.metrics_log import MetricsWriter

    source, description, held_out = build_source(args, config)
    writer = MetricsWriter(workdir / "logs", enabled=main_process)
    panel_scan = (held_out if held_out is not None else source)[0]["image"] if jax.process_count() == 1 else None
    tc = config.train
    log(f"config {config.name!r}: {config.image.height}x{config.image.width}, base {config.model.base_channels}, "
        f"batch {tc.batch_size}, {tc.total_steps} steps, {config.model.compute_dtype} compute, "
        f"augment {','.join(tc.augment) or 'none'}; data: {description}; workdir {workdir}; "
        f"{mesh.devices.size} device(s) in {jax.process_count()} process(es)")

    state = init_train_state(config, jax.random.key(args.seed), params=init_params)
    if init_params is not None:
        log(f"initialised from {args.init_from}")
    iterator = make_train_iterator(
        source,
        batch_size=local_batch,
        seed=args.seed,
        num_threads=args.num_threads,
        shard_index=jax.process_index(),
        shard_count=jax.process_count(),
        augment=tc.augment,
    )
    ckpt = TrainCheckpointer(workdir / "checkpoints", keep=tc.keep_checkpoints)
    try:
        restored = ckpt.restore_latest(state, log=log)
    except CheckpointError as exc:
        raise SystemExit(f"error: {exc}")
    if restored is not None:
        state, data_state, step = restored
        if data_state is not None:
            iterator.set_state(data_state)
        log(f"resumed from step {step} in {ckpt.directory}")
    start_step = int(state.step)
    state = parallel.place_state(state, mesh)

    stop = {"signal": None}

    def on_signal(signum, frame):
        stop["signal"] = signum

    previous = signal.signal(signal.SIGTERM, on_signal)
    step_fn = parallel.jit_sharded_train_step(train_step, state, mesh)
    losses, step_times = [], []
    t_start = time.perf_counter()
    try:
        with tqdm(
            total=tc.total_steps, initial=start_step, desc="train", unit="step", dynamic_ncols=True, file=sys.stdout,
            disable=not main_process, mininterval=1.0 if sys.stdout.isatty() else 15.0,
        ) as bar:
            step = start_step
            while step < tc.total_steps:
                batch = next(iterator)
                t0 = time.perf_counter()
                state, metrics = step_fn(state, parallel.global_batch_from_local(batch["image"], mesh))
                loss = float(metrics["loss"])  # blocks: step time is honest
                step_times.append(time.perf_counter() - t0)
                step += 1
                if not math.isfinite(loss):
                    raise SystemExit(f"loss became {loss} at step {step}; last good checkpoint in {ckpt.directory}")
                losses.append(loss)
                bar.update(1)
                bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
                if main_process and (step % tc.log_every == 0 or step == tc.total_steps):
                    rec = {k: float(v) for k, v in metrics.items()}
                    rec["step_time_s"] = float(np.median(step_times[-tc.log_every:]))
                    writer.scalars(step, rec)
                if step % tc.checkpoint_every == 0 or step == tc.total_steps or stop["signal"] is not None:
                    ckpt.save(state, data_state=iterator.get_state(), metrics={"loss": loss})
                    if panel_scan is not None and main_process and stop["signal"] is None:
                        writer.figure(step, "samples", _sample_panel(state.model_params(ema=True), panel_scan, args))
                if stop["signal"] is not None:
                    log(f"received signal {stop['signal']}: checkpoint saved at step {step}; exiting")
                    ckpt.close()
                    writer.close()
                    raise SystemExit(0)
    finally:
        signal.signal(signal.SIGTERM, previous)
    ckpt.close()
    writer.close()
    wall = time.perf_counter() - t_start
    summary = {"config": config.name, "workdir": str(workdir), "checkpoint": str(ckpt.directory), "final_step": int(state.step)}
    log("")
    log(f"done: {int(state.step)} steps in {wall / 60:.1f} min; checkpoint (EMA weights) in {ckpt.directory}")
    if losses:
        k = max(1, len(losses) // 10)
        first, last = float(np.mean(losses[:k])), float(np.mean(losses[-k:]))
        steady = step_times[1:] or step_times
        summary.update(loss_first=first, loss_last=last, median_step_s=float(np.median(steady)))
        log(f"loss fell from {first:.4f} (first {k} steps) to {last:.4f} (last {k} steps); "
            f"median step time {np.median(steady):.3f} s at batch {tc.batch_size}")
    if held_out is not None and args.eval_scans > 0 and main_process:
        summary["score"] = _final_score(state.model_params(ema=True), held_out, args, log)
    log(f"TensorBoard logs and sample panels: {workdir / 'logs'} (tensorboard --logdir {workdir / 'logs'})")
    log(f"use it: lidarup upsample SCAN.bin -o out/ --checkpoint {ckpt.directory}")
    if main_process:
        (workdir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    run(args)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Train and validate the one-pass regression upsampler (`lidarup_jax.regression`) on the scene split.

    # train on the split's TRAIN scans (gathered with experiments.gather_real), resumable
    python -m experiments.regress --data-dir data/real --workdir runs/issue14/regress --steps 3000

    # score the newest checkpoint (or --checkpoint DIR) on the VAL scans, both protocols,
    # every row offset of the 4x thinning, next to fill / nearest / bilinear
    python -m experiments.regress --data-dir data/real --workdir runs/issue14/regress --validate --offsets 0 1 2 3

    # export the EMA weights of a checkpoint as a small inference bundle (restore_params reads it)
    python -m experiments.regress --workdir runs/issue14/regress --export runs/issue14/regress_best

Training draws, per step, ``--batch-size`` crops of ``--crop-width`` columns from the train
scans, each with a random row offset r0 of the thinning and a random left-right flip; the
batch shares one azimuth offset. Checkpoints (``WORKDIR/checkpoints``, orbax, atomic) hold the
weights, their EMA, the optimiser state and the PRNG key, so an interrupted run continues with
exactly the steps it would have taken; the settings are stored with them and a resumed run
must use the same ones. Every ``--checkpoint-every`` steps the EMA model is scored on the VAL
scans (depth MAE, offset 0, no point metrics) and a line is appended to
``WORKDIR/metrics.jsonl`` with the steps, the process CPU minutes and the two protocols' depth
MAE, for a curve. ``--validate`` writes ``WORKDIR/validate_<part>_<step>.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from lidarup_jax import regression
from lidarup_jax.data.parts import load_part
from lidarup_jax.diffusion import sampling
from lidarup_jax.diffusion.prior import column_fill
from lidarup_jax.diffusion.training import init_train_state
from lidarup_jax.evaluation import baselines, scan_keys
from lidarup_jax.evaluation.offsets import score_offsets, table_markdown
from lidarup_jax.model.checkpoint import (
    CheckpointError,
    TrainCheckpointer,
    default_checkpoint_path,
    read_meta,
    restore_params,
    save_checkpoint,
)
from lidarup_jax.model.config import load_config
from lidarup_jax.regression import (
    RegressionSettings,
    init_regression_state,
    is_regression_model,
    regression_config,
    regression_train_step,
)

from experiments.run_checks import RunError, check_resume, dispatch

ENTRY_CHOICES = ("nearest", "bilinear", "fill", "regress", "regress/keep", "ours@8")
_Fail = RunError


# --------------------------------------------------------------------------------------------
# Scoring (the evaluation module's accumulators, at any row offset of the thinning)
# --------------------------------------------------------------------------------------------


def offset_interpolation(gt, ratio: int, offset: int, method: str, spec):
    """nearest / bilinear from rows offset, offset + r, ... of (B, H, W, 2) ``gt``; rows above
    the first known row copy it (as rows below the last one do in `baselines.interpolate_rows`)."""
    out = baselines.interpolate_rows(gt[:, offset::ratio], ratio, method, spec=spec)
    return out[:, np.clip(np.arange(gt.shape[1]) - offset, 0, None)]


def _predictions(entries, params, gt, mask, offset, *, spec, ratio, drop_threshold, scan_indices, shipped):
    preds = {}
    wanted = [n for n in entries if n.startswith("regress")]
    if wanted:  # every regression reading from one network pass
        thresholds = [0.0 if n == "regress/keep" else drop_threshold for n in wanted]
        settings = regression.RegressionSettings(ratio=ratio)
        preds.update(zip(wanted, regression.predict_readings(params, gt, mask, thresholds, settings)))
    for name in entries:
        if name in ("nearest", "bilinear"):
            preds[name] = offset_interpolation(jnp.asarray(gt), ratio, offset, name, spec)
        elif name == "fill":
            preds[name] = column_fill(gt, mask, spec)
        elif name.startswith("regress"):
            continue  # above
        else:  # ours@8: the shipped diffusion model, keys as experiments.evaluate draws them
            keys = scan_keys(0, "ours", list(scan_indices))[:, 0]
            preds[name] = sampling.inpaint(shipped, gt, mask, steps=8, key=keys)
    return preds


def score_part(params, images, names, *, ratio=4, offsets=(0,), entries=ENTRY_CHOICES[:5], point_metrics=True,
               drop_threshold=0.5, batch_size=2) -> dict:  # fmt: skip
    """Score entries on dense ``images`` (N, H, W, 2) at each row offset; the mean over offsets.

    Returns ``{entry: {"masked": {...}, "seed": {...}, "per_offset": {r0: {"masked", "seed"}}}}``
    with `lidarup_jax.evaluation.entry_result`'s metrics (the top level is the mean over offsets).
    """
    shipped = None
    if "ours@8" in entries:
        shipped = restore_params(default_checkpoint_path())
    model = params if params is not None else shipped
    spec = model.config.image if model is not None else load_config("tiny").image

    def predict(gt, mask, r0, scan_indices):
        return _predictions(entries, params, gt, mask, r0, spec=spec, ratio=ratio, drop_threshold=drop_threshold,
                            scan_indices=scan_indices, shipped=shipped)  # fmt: skip

    return score_offsets(predict, entries, images, spec, ratio=ratio, offsets=offsets, point_metrics=point_metrics,
                         batch_size=batch_size)  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.regress",
        description="Train / validate the one-pass regression upsampler (residual over fill, validity head).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--data-dir", default="data/real", help="folder with the split's scans (experiments.gather_real --to)")
    p.add_argument("--split", default=None, help="split file (default: the packaged kitti_split.tsv)")
    p.add_argument("--workdir", required=True, help="run directory: checkpoints/, metrics.jsonl, validate_*.json")
    p.add_argument("--steps", type=int, default=3000, help="training steps (the end of the cosine schedule)")
    p.add_argument("--config", default="tiny", help="base config of the U-Net and image (lidarup_jax.model.config.load_config)")
    p.add_argument("--base-channels", type=int, default=None, help="override the U-Net's base width")
    p.add_argument("--lr", type=float, default=2e-3, help="peak learning rate (AdamW, warm-up + cosine)")
    p.add_argument("--warmup", type=int, default=100, help="warm-up steps")
    p.add_argument("--ema-decay", type=float, default=0.995, help="EMA decay of the weights (per step; the EMA is what is scored)")
    p.add_argument("--batch-size", type=int, default=8, help="crops per step")
    p.add_argument("--crop-width", type=int, default=256, help="azimuth crop width (columns); 0: full width")
    p.add_argument("--offsets", type=int, nargs="+", default=None,
                   help="row offsets r0 of the thinning: trained on (default 0..r-1); with --validate: scored (default 0)")  # fmt: skip
    p.add_argument("--no-flip", action="store_true", help="no left-right flips in training")
    p.add_argument("--depth-loss", default="metric", choices=("metric", "log"), help="depth L1 in metres or in the normalised domain")
    p.add_argument("--validity-weight", type=float, default=0.1, help="weight of the ray-drop (validity) BCE")
    p.add_argument("--ratio", type=int, default=4, help="row upsampling factor")
    p.add_argument("--train-scans", type=int, default=None,
                   help="train on only this many of the train part's scans, spread over its scenes (data-amount curves)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the initialisation and batches")
    p.add_argument("--init-from", default=None,
                   help="start from these weights (a regression checkpoint or run's checkpoints/) with a fresh optimiser and schedule")  # fmt: skip
    p.add_argument("--checkpoint-every", type=int, default=250, help="steps between checkpoints (and quick val scores)")
    p.add_argument("--keep", type=int, default=3, help="recent checkpoints to keep (plus the best on val)")
    p.add_argument("--log-every", type=int, default=25, help="steps between loss lines")
    p.add_argument("--stop-at", type=int, default=None,
                   help="stop after this step (checkpointed) and leave the rest of --steps for a later, resumed call")  # fmt: skip
    p.add_argument("--validate", action="store_true", help="score a checkpoint instead of training")
    p.add_argument("--part", default="val", choices=("train", "val", "test"), help="part scored by --validate")
    p.add_argument("--checkpoint", default=None, help="checkpoint to score / export (default: WORKDIR/checkpoints, newest)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step to score / export (default: newest)")
    p.add_argument("--entries", nargs="+", default=["nearest", "bilinear", "fill", "regress", "regress/keep"],
                   choices=ENTRY_CHOICES, help="what --validate scores")  # fmt: skip
    p.add_argument("--drop-threshold", type=float, default=0.5, help="validity probability under which 'regress' says no return")
    p.add_argument("--no-point-metrics", action="store_true", help="--validate without Chamfer / voxel F1")
    p.add_argument("--export", default=None, help="write the checkpoint's EMA weights as an inference bundle here")
    return p


def _settings(args, *, offsets=None):
    r = args.ratio
    return RegressionSettings(
        ratio=r, row_offsets=tuple(offsets if offsets is not None else range(r)),
        crop_width=args.crop_width or None, flip=not args.no_flip, batch_size=args.batch_size,
        depth_loss=args.depth_loss, validity_weight=args.validity_weight, drop_threshold=args.drop_threshold,
    )  # fmt: skip


def _config(args):
    return regression_config(
        args.config, base_channels=args.base_channels, learning_rate=args.lr, warmup_steps=args.warmup,
        total_steps=args.steps, batch_size=args.batch_size, ema_decay=args.ema_decay, ema_every=1, ema_start=0,
        ema_schedule="constant", crop_width=args.crop_width or None, checkpoint_every=args.checkpoint_every,
        log_every=args.log_every,
    )  # fmt: skip


def _run_meta(args) -> dict:
    keys = ("steps", "config", "base_channels", "lr", "warmup", "ema_decay", "batch_size", "crop_width", "offsets", "no_flip",
            "depth_loss", "validity_weight", "ratio", "seed", "init_from", "train_scans")  # fmt: skip
    return {k: getattr(args, k) for k in keys}


def train(args, log=print) -> dict:
    config, settings = _config(args), _settings(args, offsets=args.offsets)
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    images, names = load_part("train", args.data_dir, config.image, args.split, count=args.train_scans)
    val_images, _ = load_part("val", args.data_dir, config.image, args.split)
    log(f"train: {len(names)} scans; val: {len(val_images)} scans; {settings}")
    images = jnp.asarray(images)
    meta = _run_meta(args)
    state = init_regression_state(config, jax.random.key(args.seed))
    if args.init_from:
        start, _ = _restore(argparse.Namespace(checkpoint=args.init_from, workdir=None, step=None))
        if start.config.model != config.model or start.config.image != config.image:
            raise _Fail(f"--init-from {args.init_from}: another network or image geometry than --config / --base-channels")
        state = init_train_state(config, jax.random.fold_in(jax.random.key(args.seed), 1), params=start)
        log(f"starting from the weights of {args.init_from}")
    cpu_before, history = 0.0, []
    with TrainCheckpointer(workdir / "checkpoints", keep=args.keep, best_metric="val_masked_keep_m") as ckpt:
        restored = ckpt.restore_latest(state, log=log)
        if restored is not None:
            state, data_state, step = restored
            check_resume(workdir / "checkpoints", step, meta)
            cpu_before = float((data_state or {}).get("cpu_s", 0.0))
            log(f"resumed from step {step} ({cpu_before / 60:.1f} CPU min so far)")
        t_cpu = time.process_time()
        step = int(state.step)
        stop = args.steps if args.stop_at is None else min(args.steps, args.stop_at)
        while step < stop:
            state, aux = regression_train_step(state, images, settings)
            step += 1
            if step % args.log_every == 0 or step == args.steps:
                a = {k: float(v) for k, v in jax.device_get(aux).items()}
                log(f"step {step}: loss {a['loss']:.4f} depth {a['depth_mae_m']:.3f} m, validity {a['validity']:.3f}, |g| {a['grad_norm']:.2f}")
            if step % args.checkpoint_every == 0 or step in (args.steps, stop):
                cpu = cpu_before + time.process_time() - t_cpu
                quick = score_part(state.model_params(ema=True), val_images, None, ratio=args.ratio, offsets=(0,),
                                   entries=("regress", "regress/keep"), point_metrics=False, drop_threshold=args.drop_threshold)  # fmt: skip
                row = {
                    "step": step, "cpu_min": round(cpu / 60, 2),
                    "val_masked_m": quick["regress"]["masked"]["depth_mae_m"], "val_seed_m": quick["regress"]["seed"]["depth_mae_m"],
                    "val_masked_keep_m": quick["regress/keep"]["masked"]["depth_mae_m"],
                    "val_seed_keep_m": quick["regress/keep"]["seed"]["depth_mae_m"],
                }  # fmt: skip
                ckpt.save(state, data_state={"cpu_s": cpu}, metrics={"val_masked_keep_m": row["val_masked_keep_m"]},
                          extra={"run": meta, "regression": dataclasses.asdict(settings)})  # fmt: skip
                with open(workdir / "metrics.jsonl", "a") as f:
                    f.write(json.dumps(row) + "\n")
                history.append(row)
                log("val: " + ", ".join(f"{k} {v}" for k, v in row.items()))
    return {"steps": step, "history": history}


def _restore(args):
    path = Path(args.checkpoint) if args.checkpoint else Path(args.workdir) / "checkpoints"
    if not path.exists():
        raise _Fail(f"{path}: no such checkpoint directory")
    try:
        params = restore_params(path, step=args.step)
    except CheckpointError as exc:
        raise _Fail(str(exc)) from exc
    if not is_regression_model(params):
        raise _Fail(f"{path}: not a regression model (train one with python -m experiments.regress)")
    return params, path


def validate(args, log=print) -> dict:
    needs_model = any(e.startswith("regress") for e in args.entries)
    params, path = _restore(args) if needs_model else (None, None)

    spec = params.config.image if params is not None else load_config(args.config).image
    images, names = load_part(args.part, args.data_dir, spec, args.split)
    offsets = tuple(args.offsets) if args.offsets else (0,)
    step = read_meta(path, args.step).get("step") if path is not None else None
    t = time.perf_counter()
    results = score_part(params, images, names, ratio=args.ratio, offsets=offsets, entries=tuple(args.entries),
                         point_metrics=not args.no_point_metrics, drop_threshold=args.drop_threshold)  # fmt: skip
    out = {"part": args.part, "scans": names, "offsets": list(offsets), "checkpoint": str(path), "step": step,
           "drop_threshold": args.drop_threshold, "seconds": round(time.perf_counter() - t, 1), "results": results}  # fmt: skip
    stem = Path(args.workdir) / f"validate_{args.part}_{step if step is not None else 'none'}"
    stem.parent.mkdir(parents=True, exist_ok=True)
    stem.with_suffix(".json").write_text(json.dumps(out, indent=1))
    md = table_markdown(results, title=f"{args.part}: {len(names)} scans, offsets {list(offsets)}, step {step}")
    stem.with_suffix(".md").write_text(md)
    log(md)
    return out


def export(args, log=print) -> Path:
    params, path = _restore(args)

    meta = read_meta(path, args.step)
    dest = save_checkpoint(args.export, params, step=int(meta.get("step", 0)),
                           extra={"source": str(path), **(meta.get("extra") or {})})  # fmt: skip
    log(f"exported step {meta.get('step')} of {path} to {dest}")
    return dest


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    log = functools.partial(print, flush=True)
    for flag, v in (("--steps", args.steps), ("--batch-size", args.batch_size), ("--checkpoint-every", args.checkpoint_every),
                    ("--log-every", args.log_every), ("--ratio", args.ratio), ("--keep", args.keep)):  # fmt: skip
        if v < 1:
            print(f"regress: {flag} must be >= 1, got {v}", file=sys.stderr)
            return 2
    return dispatch("regress", args, train=train, validate=validate, export=export, log=log)


if __name__ == "__main__":
    sys.exit(main())

"""Progressive distillation of the conditional diffusion model into a few-step student
(`lidarup_jax.diffusion.distill`), trained on the scene split's real TRAIN scans.

    # stages 8 -> 4 -> 2 -> 1 from the packaged model, resumable (WORKDIR/student<N>/checkpoints)
    python -m experiments.distill --data-dir data/real --workdir runs/issue16/pd --final-steps 1 --stage-steps 300 300 300

    # score on the VAL scans, both protocols: the teacher at 1/2/4/8 steps and every stage's student
    python -m experiments.distill --data-dir data/real --workdir runs/issue16/pd --validate \
        --entries teacher@1 teacher@2 teacher@4 teacher@8 student4@4 student2@2 student2@1 student1@1

    # export the 2-step student's EMA weights as an inference bundle (restore_params reads it)
    python -m experiments.distill --workdir runs/issue16/pd --export runs/issue16/student2 --stage 2

Stage k distils a teacher with 2N steps into a student with N steps; the student starts as its
teacher and the next stage's teacher is this stage's final EMA weights. Each training step draws
``--batch-size`` crops of ``--crop-width`` columns from the train scans (optionally with
``--synthetic`` generated scans added to the pool), each with a random row offset of the 4x
thinning and a random left-right flip, as `experiments.regress` does (`regression.draw_batch`).
Checkpoints hold the student's weights, EMA, optimiser state and PRNG key (atomic, orbax), so an
interrupted run continues with exactly the steps it would have taken; the run's settings are
stored with them and a resumed run must use the same ones. Every ``--checkpoint-every`` steps the
EMA student is scored on the VAL scans at its step count (depth MAE, r0 = 0, no point metrics)
and a line is appended to ``WORKDIR/metrics.jsonl`` (stage, step, process CPU minutes, MAE).
``--validate`` writes ``WORKDIR/validate_<part>.json`` and ``.md``; `benchmarks.time_to_quality`
reads the json. Entries name ``teacher@S`` (the --teacher checkpoint at S steps) or
``student<N>@S`` (stage N's final student, at S steps).
"""

from __future__ import annotations

import argparse
import functools
import json
import re
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from lidarup_jax.data import sources
from lidarup_jax.data.parts import load_part
from lidarup_jax.diffusion import distill, sampling
from lidarup_jax.evaluation import scan_keys
from lidarup_jax.evaluation.offsets import score_offsets, table_markdown
from lidarup_jax.geometry.sensors import get_sensor
from lidarup_jax.model.checkpoint import (
    CheckpointError,
    TrainCheckpointer,
    default_checkpoint_path,
    list_steps,
    read_meta,
    restore_params,
    save_checkpoint,
)
from lidarup_jax.model.params import ModelParams
from lidarup_jax.regression import RegressionSettings, draw_batch

from experiments.run_checks import RunError, check_resume, dispatch

BATCH_STREAM = 0xBA7C  # fold_in of the state's key that draws the data batch (the step splits the key itself)


_Fail = RunError


# --------------------------------------------------------------------------------------------
# Scoring: any (model, steps) on a part, under both protocols
# --------------------------------------------------------------------------------------------


def score_models(models: dict, images, *, ratio: int = 4, offsets=(0,), point_metrics: bool = True, batch_size: int = 2,
                 seed: int = 0) -> dict:  # fmt: skip
    """Score ``{name: (ModelParams, steps)}`` on dense ``images`` (N, H, W, 2) at each row offset.

    Every entry samples with the keys `experiments.evaluate` gives method "ours" (seed ``seed``),
    so ``teacher@8`` reproduces `experiments.regress`'s ``ours@8``. Returns
    ``{name: {"masked": {...}, "seed": {...}, "per_offset": {r0: {...}}}}`` with
    `evaluation.entry_result`'s metrics (the top level is the mean over the offsets).
    """
    first = next(iter(models.values()))[0]
    spec = first.config.image

    def predict(gt, mask, r0, scan_indices):
        keys = scan_keys(seed, "ours", list(scan_indices))[:, 0]
        return {name: sampling.inpaint(params, gt, mask, steps=steps, key=keys) for name, (params, steps) in models.items()}

    return score_offsets(predict, list(models), images, spec, ratio=ratio, offsets=offsets, point_metrics=point_metrics,
                         batch_size=batch_size)  # fmt: skip


# --------------------------------------------------------------------------------------------
# Arguments
# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.distill",
        description="Progressive distillation of the conditional diffusion model into a few-step student.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--data-dir", default="data/real", help="folder with the split's scans (experiments.gather_real --to)")
    p.add_argument("--split", default=None, help="split file (default: the packaged kitti_split.tsv)")
    p.add_argument("--workdir", required=True, help="run directory: student<N>/checkpoints, metrics.jsonl, validate_*.json")
    p.add_argument("--teacher", default=None, help="teacher checkpoint (default: the packaged diffusion model)")
    p.add_argument("--teacher-steps", type=int, default=None, help="the teacher's step count (default: its config's sample_steps)")
    p.add_argument("--final-steps", type=int, default=2, help="the last stage's student step count (a power of two)")
    p.add_argument("--stage-steps", type=int, nargs="+", default=[300],
                   help="optimiser steps of each stage (one value: every stage)")  # fmt: skip
    p.add_argument("--lr", type=float, default=3e-4, help="peak learning rate of each stage (AdamW, warm-up + cosine)")
    p.add_argument("--warmup", type=int, default=20, help="warm-up steps of each stage")
    p.add_argument("--ema-decay", type=float, default=0.99, help="EMA decay per step (the EMA is what is scored and passed on)")
    p.add_argument("--weighting", default="truncated_snr", choices=distill.WEIGHTINGS, help="loss weight over t")
    p.add_argument("--batch-size", type=int, default=8, help="crops per step")
    p.add_argument("--crop-width", type=int, default=128, help="azimuth crop width (columns); 0: full width")
    p.add_argument("--offsets", type=int, nargs="+", default=None,
                   help="row offsets r0 of the thinning: trained on (default 0..r-1); with --validate: scored (default 0)")  # fmt: skip
    p.add_argument("--no-flip", action="store_true", help="no left-right flips in training")
    p.add_argument("--ratio", type=int, default=4, help="row upsampling factor")
    p.add_argument("--synthetic", type=int, default=0, help="add this many generated scans (data.sources.SyntheticSource) to the train pool")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed of the batches and noise")
    p.add_argument("--checkpoint-every", type=int, default=100, help="steps between checkpoints (and quick val scores)")
    p.add_argument("--keep", type=int, default=3, help="recent checkpoints to keep per stage")
    p.add_argument("--log-every", type=int, default=25, help="steps between loss lines")
    p.add_argument("--stop-at", type=int, default=None,
                   help="stop after this many optimiser steps in all (checkpointed) and leave the rest for a resumed call")  # fmt: skip
    p.add_argument("--no-quick-val", action="store_true", help="no val scores at checkpoints")
    p.add_argument("--validate", action="store_true", help="score teacher / students instead of training")
    p.add_argument("--part", default="val", choices=("train", "val", "test"), help="part scored by --validate")
    p.add_argument("--entries", nargs="+", default=None,
                   help="--validate: teacher@S / student<N>@S (default: teacher@8 and each stage's student at its steps)")  # fmt: skip
    p.add_argument("--no-point-metrics", action="store_true", help="--validate without Chamfer / voxel F1")
    p.add_argument("--stage", type=int, default=None, help="--export: the student step count N of the stage (default: the last)")
    p.add_argument("--export", default=None, help="write a stage's final EMA student as an inference bundle here")
    return p


def _check_args(args):
    for flag, v in (("--batch-size", args.batch_size), ("--checkpoint-every", args.checkpoint_every), ("--log-every", args.log_every),
                    ("--ratio", args.ratio), ("--keep", args.keep), ("--final-steps", args.final_steps)):  # fmt: skip
        if v < 1:
            raise _Fail(f"{flag} must be >= 1, got {v}")
    if any(s < 1 for s in args.stage_steps):
        raise _Fail(f"--stage-steps must all be >= 1, got {args.stage_steps}")
    if args.synthetic < 0 or args.crop_width < 0:
        raise _Fail("--synthetic and --crop-width must be >= 0")


def _teacher(args) -> tuple[ModelParams, str]:
    path = Path(args.teacher) if args.teacher else default_checkpoint_path()
    try:
        return restore_params(path), str(path)
    except CheckpointError as exc:
        raise _Fail(str(exc)) from exc


def _stages(args, teacher: ModelParams):
    first = args.teacher_steps or teacher.config.sample_steps
    try:
        stages = distill.stage_schedule(first, args.final_steps)
    except ValueError as exc:
        raise _Fail(str(exc)) from exc
    lengths = args.stage_steps * len(stages) if len(args.stage_steps) == 1 else args.stage_steps
    if len(lengths) != len(stages):
        raise _Fail(f"--stage-steps: {len(stages)} stages {stages} need 1 or {len(stages)} values, got {len(args.stage_steps)}")
    return [(t, s, n) for (t, s), n in zip(stages, lengths)]


def _stage_dir(workdir, student_steps: int) -> Path:
    return Path(workdir) / f"student{student_steps}" / "checkpoints"


def _run_meta(args, teacher_path: str, stage: tuple) -> dict:
    keys = ("lr", "warmup", "ema_decay", "weighting", "batch_size", "crop_width", "offsets", "no_flip", "ratio",
            "synthetic", "seed", "teacher_steps", "final_steps")  # fmt: skip
    meta = {k: getattr(args, k) for k in keys}
    meta.update(teacher=teacher_path, stage={"teacher_steps": stage[0], "student_steps": stage[1], "steps": stage[2]})
    return meta


# --------------------------------------------------------------------------------------------
# Training
# --------------------------------------------------------------------------------------------


def train_pool(args, spec) -> np.ndarray:
    """(N, H, W, 2) float32: the split's train scans, plus ``--synthetic`` generated scans."""
    images, names = load_part("train", args.data_dir, spec, args.split)
    if args.synthetic:
        sensor = get_sensor("hdl64e")
        src = sources.SyntheticSource(args.synthetic, seed=args.seed, image_spec=sensor if sensor.image_spec == spec else spec)
        images = np.concatenate([images, np.stack([np.asarray(src[i]["image"], np.float32) for i in range(len(src))])])
    return images


def _like_fresh(state):
    """The restored state's leaves as new host-made arrays (orbax hands back device-committed ones,
    which would compile the train step a second time)."""

    def leaf(x):
        if jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(np.asarray(jax.random.key_data(x)))
        return jnp.asarray(np.asarray(x))

    return jax.tree_util.tree_map(leaf, state)


@functools.partial(jax.jit, static_argnames=("settings",))
def _draw(key, images, coords, settings: RegressionSettings):
    return draw_batch(jax.random.fold_in(key, BATCH_STREAM), images, coords, settings)


def train(args, log=print) -> dict:
    """Run (or resume) every stage; returns {"stages": [{student_steps, steps, history}], "cpu_min"}."""
    teacher, teacher_path = _teacher(args)
    stages = _stages(args, teacher)
    workdir = Path(args.workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    spec = teacher.config.image
    images = jnp.asarray(train_pool(args, spec))
    val_images = None if args.no_quick_val else load_part("val", args.data_dir, spec, args.split)[0]
    r = args.ratio
    settings = RegressionSettings(ratio=r, row_offsets=tuple(args.offsets if args.offsets else range(r)),
                                  crop_width=args.crop_width or None, flip=not args.no_flip, batch_size=args.batch_size)  # fmt: skip
    log(f"train pool: {images.shape[0]} scans; stages (teacher -> student steps, optimiser steps): {stages}")
    total_done, out = 0, []
    for t_steps, s_steps, n_steps in stages:
        meta = _run_meta(args, teacher_path, (t_steps, s_steps, n_steps))
        config = distill.student_config(teacher.config, s_steps, learning_rate=args.lr, warmup_steps=min(args.warmup, n_steps - 1),
                                        total_steps=n_steps, batch_size=args.batch_size, ema_decay=args.ema_decay, ema_every=1,
                                        ema_start=0, ema_schedule="constant", crop_width=args.crop_width or None,
                                        checkpoint_every=args.checkpoint_every, log_every=args.log_every)  # fmt: skip
        state = distill.init_student_state(teacher, config, jax.random.fold_in(jax.random.key(args.seed), s_steps))
        ckpt_dir = _stage_dir(workdir, s_steps)
        history, cpu_before = [], 0.0
        with TrainCheckpointer(ckpt_dir, keep=args.keep) as ckpt:
            restored = ckpt.restore_latest(state, log=log)
            if restored is not None:
                state, data_state, step = restored
                check_resume(ckpt_dir, step, meta)
                state = _like_fresh(state)
                cpu_before = float((data_state or {}).get("cpu_s", 0.0))
                log(f"stage {t_steps}->{s_steps}: resumed from step {step} ({cpu_before / 60:.1f} CPU min so far)")
            step = int(state.step)
            t_cpu = time.process_time()
            while step < n_steps:
                if args.stop_at is not None and total_done + step >= args.stop_at:
                    break
                batch, coords, mask = _draw(state.key, images, state.coords, settings)
                state, m = distill.distill_train_step(state, teacher.weights, batch, mask, coords, student_steps=s_steps,
                                                      weighting=args.weighting)  # fmt: skip
                step += 1
                if step % args.log_every == 0 or step == n_steps:
                    m = {k: float(v) for k, v in jax.device_get(m).items()}
                    if not np.isfinite(m["loss"]):
                        raise _Fail(f"stage {t_steps}->{s_steps} step {step}: the loss is {m['loss']}")
                    log(f"stage {t_steps}->{s_steps} step {step}: loss {m['loss']:.5f}, |g| {m['grad_norm']:.3f}, lr {m['learning_rate']:.2e}")
                stopping = args.stop_at is not None and total_done + step >= args.stop_at
                if step % args.checkpoint_every == 0 or step == n_steps or stopping:
                    cpu = cpu_before + time.process_time() - t_cpu
                    row = {"stage": s_steps, "step": step, "cpu_min": round(cpu / 60, 2)}
                    if val_images is not None:
                        quick = score_models({"s": (state.model_params(ema=True), s_steps)}, val_images, ratio=r,
                                             point_metrics=False, seed=0)["s"]  # fmt: skip
                        row.update(val_masked_m=quick["masked"]["depth_mae_m"], val_seed_m=quick["seed"]["depth_mae_m"])
                    ckpt.save(state, data_state={"cpu_s": cpu}, extra={"run": meta})
                    with open(workdir / "metrics.jsonl", "a") as f:
                        f.write(json.dumps(row) + "\n")
                    history.append(row)
                    log("checkpoint: " + ", ".join(f"{k} {v}" for k, v in row.items()))
        total_done += step
        out.append({"student_steps": s_steps, "steps": step, "history": history, "cpu_min": round((cpu_before + time.process_time() - t_cpu) / 60, 2)})
        if step < n_steps:  # --stop-at: the later stages need this one's final weights
            log(f"stopped at step {step} of stage {t_steps}->{s_steps} (--stop-at {args.stop_at})")
            break
        teacher = restore_params(ckpt_dir, step=n_steps)  # this stage's final EMA student teaches the next
    return {"stages": out, "cpu_min": round(sum(s["cpu_min"] for s in out), 2)}


# --------------------------------------------------------------------------------------------
# Validation and export
# --------------------------------------------------------------------------------------------

_ENTRY = re.compile(r"^(teacher|student(\d+))@(\d+)$")


def _stage_params(workdir, student_steps: int) -> tuple[ModelParams, Path, int]:
    path = _stage_dir(workdir, student_steps)
    steps = list_steps(path)
    if not steps:
        raise _Fail(f"{path}: no checkpoint of the {student_steps}-step student (train it first)")
    try:
        return restore_params(path, step=steps[-1]), path, steps[-1]
    except CheckpointError as exc:
        raise _Fail(str(exc)) from exc


def _default_entries(args, teacher) -> list[str]:
    first = args.teacher_steps or teacher.config.sample_steps
    out = [f"teacher@{first}"]
    for n in sorted((int(d.name[7:]) for d in Path(args.workdir).glob("student*") if d.name[7:].isdigit()), reverse=True):
        if list_steps(_stage_dir(args.workdir, n)):
            out.append(f"student{n}@{n}")
    return out


def validate(args, log=print) -> dict:
    """Score the entries on ``--part``; writes WORKDIR/validate_<part>.json and .md."""
    teacher, teacher_path = _teacher(args)
    entries = args.entries or _default_entries(args, teacher)
    models, sources_ = {}, {}
    for e in entries:
        m = _ENTRY.match(e)
        if not m:
            raise _Fail(f"--entries: {e!r} is not teacher@S or student<N>@S")
        steps = int(m.group(3))
        if steps < 1:
            raise _Fail(f"--entries: {e!r}: steps must be >= 1")
        if m.group(1) == "teacher":
            models[e], sources_[e] = (teacher, steps), {"checkpoint": teacher_path}
        else:
            params, path, step = _stage_params(args.workdir, int(m.group(2)))
            models[e], sources_[e] = (params, steps), {"checkpoint": str(path), "step": step}
    images, names = load_part(args.part, args.data_dir, teacher.config.image, args.split)
    offsets = tuple(args.offsets) if args.offsets else (0,)
    t = time.perf_counter()
    results = score_models(models, images, ratio=args.ratio, offsets=offsets, point_metrics=not args.no_point_metrics)
    out = {"part": args.part, "scans": names, "offsets": list(offsets), "ratio": args.ratio, "entries": sources_,
           "seconds": round(time.perf_counter() - t, 1), "results": results}  # fmt: skip
    stem = Path(args.workdir) / f"validate_{args.part}"
    stem.parent.mkdir(parents=True, exist_ok=True)
    previous = json.loads(stem.with_suffix(".json").read_text()) if stem.with_suffix(".json").exists() else None
    if previous and previous.get("offsets") == out["offsets"] and previous.get("ratio") == out["ratio"]:
        # entries scored earlier with the same protocol stay (a later call adds or refreshes entries)
        out["results"] = {**previous.get("results", {}), **results}
        out["entries"] = {**previous.get("entries", {}), **sources_}
    stem.with_suffix(".json").write_text(json.dumps(out, indent=1))
    md = table_markdown(out["results"], title=f"{args.part}: {len(names)} scans, offsets {list(offsets)}, ratio {args.ratio}")
    stem.with_suffix(".md").write_text(md)
    log(md)
    return out


def export(args, log=print) -> Path:
    """Write stage ``--stage`` (default: the smallest student present) as an inference bundle."""
    present = sorted(int(d.name[7:]) for d in Path(args.workdir).glob("student*") if d.name[7:].isdigit())
    n = args.stage if args.stage is not None else (present[0] if present else None)
    if n is None:
        raise _Fail(f"{args.workdir}: no student checkpoints to export")
    params, path, step = _stage_params(args.workdir, n)
    meta = read_meta(path, step)
    extra = {"source": str(path), "distilled": f"progressive distillation, {n}-step student (sample with steps={n})",
             **(meta.get("extra") or {})}  # fmt: skip
    val = Path(args.workdir) / "validate_val.json"
    if val.exists():
        scored = json.loads(val.read_text())
        extra["val"] = {e: {p: {k: r[p][k] for k in ("depth_mae_m", "chamfer_mean_m", "voxel_tulip_f1") if k in r[p]} for p in ("masked", "seed")}
                        for e, r in scored.get("results", {}).items()}  # fmt: skip
    try:
        dest = save_checkpoint(args.export, params, step=step, extra=extra)
    except CheckpointError as exc:
        raise _Fail(str(exc)) from exc
    log(f"exported the {n}-step student (step {step} of {path}) to {dest}")
    return dest


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    log = functools.partial(print, flush=True)
    try:
        _check_args(args)
    except (RunError, ValueError) as exc:
        print(f"distill: {exc}", file=sys.stderr)
        return 2
    return dispatch("distill", args, train=train, validate=validate, export=export, log=log)


if __name__ == "__main__":
    sys.exit(main())

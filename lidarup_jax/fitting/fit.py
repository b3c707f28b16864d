"""The training loop as a library call: ``fit(config, source, workdir, ...) -> summary``.

    from lidarup_jax.model.config import load_config
    from lidarup_jax.data import sources
    from lidarup_jax.fitting.fit import FitOptions, fit

    config = load_config("tiny")
    train = sources.CachedSource(sources.SyntheticSource(1024, seed=1, image_spec=config.image))
    test = sources.SyntheticSource(4, seed=1000, image_spec=config.image)
    summary = fit(config, train, "runs/tiny", steps=2400, held_out=test)
    summary["score"]["ours"]["depth_mae_m"]

What a run leaves in ``workdir``:

* ``checkpoints/`` — training checkpoints (weights, EMA weights, optimiser state, the input
  pipeline's position) every ``config.train.checkpoint_every`` steps and at the last step. A
  later call with the same ``workdir`` resumes from the newest readable one, and continues
  exactly as the uninterrupted run would have.
* ``logs/`` — ``metrics.jsonl`` and a TensorBoard event file (`metrics_log.MetricsWriter`):
  the step's metrics every ``config.train.log_every`` steps and, at each checkpoint, a sample
  panel (sparse input, bilinear, ours, ground truth) of one held-out (else training) scan.
* ``summary.json`` — the returned summary, written when the run reaches its last step.

Devices and processes: the global batch ``config.train.batch_size`` is split over every device
of every process (`parallel.data_mesh`); the train state is replicated. For a multi-process
run call `parallel.initialize_distributed` first and then `fit` with the same arguments in
every process; only process 0 logs, draws panels, scores and writes ``summary.json``.

Preemption: with ``FitOptions.handle_sigterm`` (the default; main thread only) a SIGTERM makes
the loop checkpoint after the current step and return early, with
``summary["stopped_by_signal"]`` set and no ``summary.json``; calling `fit` again resumes.

Nothing here parses a command line: ``experiments/train.py`` (parser, config overrides, the
choice of data source) and ``experiments/finetune.py`` are thin callers.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Callable, Iterator, Optional, Union

import jax
import numpy as np
from tqdm import tqdm

from lidarup_jax.checks import positive_int
from lidarup_jax.data.pipeline import make_train_iterator
from lidarup_jax.diffusion.training import init_train_state, train_step
from lidarup_jax.evaluation import EvalSettings, baselines, evaluate, sample_ours, to_jsonable, viz
from lidarup_jax.fitting import parallel
from lidarup_jax.fitting.metrics_log import MetricsWriter
from lidarup_jax.geometry.projection import keep_rows, thin_rows
from lidarup_jax.model.checkpoint import TrainCheckpointer, default_checkpoint_path, restore_params
from lidarup_jax.model.config import Config
from lidarup_jax.model.params import ModelParams

__all__ = ["FitOptions", "fit", "sigterm_flag", "with_train_overrides", "adapt_init_weights", "training_files", "file_records"]


@dataclasses.dataclass(frozen=True)
class FitOptions:
    """How `fit` runs; none of these change the trained weights.

    Attributes:
      num_threads: input-pipeline read threads (grain); the data order does not depend on it.
      eval_scans: held-out scans scored after training (0: no score).
      eval_steps: sampling steps of that score and of the sample panels.
      sample_panels: draw a sample panel at every checkpoint (single-process runs only).
      progress: show a progress bar on stdout (process 0).
      handle_sigterm: on SIGTERM checkpoint after the current step and return early (takes
        effect only when `fit` runs in the main thread).
      record_files: list the scan files behind the training source with their SHA-256 in
        the summary (``training_files``), when it has any (`training_files`).
    """

    num_threads: int = 2
    eval_scans: int = 4
    eval_steps: int = 8
    sample_panels: bool = True
    progress: bool = True
    handle_sigterm: bool = True
    record_files: bool = True

    def __post_init__(self):
        for name, minimum in (("num_threads", 1), ("eval_steps", 1), ("eval_scans", 0)):
            positive_int(getattr(self, name), name, where="FitOptions", minimum=minimum)


def with_train_overrides(config: Config, *, steps: Optional[int] = None, batch_size: Optional[int] = None) -> Config:
    """`config` training for `steps` optimiser steps at global batch `batch_size` (None: as is).

    A run shorter than the config's warm-up gets a warm-up (and EMA start) of a tenth of its
    steps, so that a short run still reaches the peak learning rate.

    Raises:
      ValueError: steps or batch_size below 1.
    """
    changes = {}
    if steps is not None:
        steps = positive_int(steps, "steps", where="fit")
        changes["total_steps"] = steps
        if config.train.warmup_steps >= steps:
            changes["warmup_steps"] = max(0, steps // 10)
            changes["ema_start"] = min(config.train.ema_start, max(0, steps // 10))
    if batch_size is not None:
        changes["batch_size"] = positive_int(batch_size, "batch_size", where="fit")
    return dataclasses.replace(config, train=dataclasses.replace(config.train, **changes)) if changes else config


def training_files(source) -> list[str]:
    """Paths of the scan files behind `source`, in order, each once ([] for generated scans).

    Looks through `sources.CachedSource` (``.source``) and `sources.MixedSource` (``.parts``)
    to every part with a ``files`` attribute (`sources.BinDirectorySource`); other parts
    (synthetic scans, TFDS splits) contribute nothing.
    """
    found: dict[str, None] = {}

    def walk(src):
        if getattr(src, "files", None) is not None:
            found.update((str(f), None) for f in src.files)
        elif getattr(src, "parts", None) is not None:
            for part, _ in src.parts:
                walk(part)
        elif getattr(src, "source", None) is not None:
            walk(src.source)

    walk(source)
    return list(found)


def file_records(paths) -> list[dict]:
    """``[{"path": str, "sha256": hex digest of the file's bytes}]`` for each path (provenance:
    lets a later test prove by content that no evaluation scan was trained on)."""
    out = []
    for path in paths:
        digest = hashlib.sha256()
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                digest.update(chunk)
        out.append({"path": str(path), "sha256": digest.hexdigest()})
    return out


def _resolve_init(config: Config, init_from) -> tuple[Optional[ModelParams], str]:
    """The starting weights (None: fresh) and how to name them; checked against `config`."""
    if init_from is None:
        return None, ""
    if isinstance(init_from, ModelParams):
        params, name = init_from, f"the given weights ({init_from.config.name!r})"
    else:
        params, name = restore_params(init_from), str(init_from)
    return adapt_init_weights(config, params, name), name


def adapt_init_weights(config: Config, params: ModelParams, name: str = "init_from") -> ModelParams:
    """`params` as starting weights of `config`: same network and image geometry required;
    the compute dtype (``config.model.compute_dtype``) is taken from `config`.

    Raises:
      ValueError: naming `name`, when the network or the image geometry differs.
    """
    same_net = dataclasses.replace(params.config.model, compute_dtype=config.model.compute_dtype) == config.model
    if not same_net or params.config.image != config.image:
        raise ValueError(
            f"{name}: its network / image geometry ({params.config.name!r}) differs from config {config.name!r}"
        )
    if params.config.model != config.model:  # only the compute dtype differs
        params = params.replace(config=dataclasses.replace(params.config, model=config.model))
    return params


@contextlib.contextmanager
def sigterm_flag(enabled: bool) -> Iterator[dict]:
    """Yield {"signal": None}; while inside, a SIGTERM sets it instead of killing the process."""
    flag = {"signal": None}
    if not enabled or threading.current_thread() is not threading.main_thread():
        yield flag
        return

    def on_signal(signum, frame):
        flag["signal"] = signum

    previous = signal.signal(signal.SIGTERM, on_signal)
    try:
        yield flag
    finally:
        signal.signal(signal.SIGTERM, previous)


def _sample_panel(params: ModelParams, image: np.ndarray, steps: int, seed: int):
    """Figure: sparse input, bilinear, ours (`steps` steps) and ground truth of one (H, W, 2) scan."""
    ratio = params.config.eval_ratio
    sparse = thin_rows(image[None], ratio)
    # the final score's sampler at its batch size (1): one compilation serves both
    ours = sample_ours(params, image[None], np.array([0]), steps, ratio=ratio, seed=seed)[0, 0]
    bil = np.asarray(baselines.interpolate_rows(sparse, ratio, "bilinear"))[0]
    shown_input = keep_rows(image, ratio)  # the other rows -1 (no return)
    panels = {f"input (every {ratio}th row)": shown_input, "bilinear": bil, f"ours ({steps} steps)": ours, "ground truth": image}
    return viz.range_image_panel(panels, params.config.image)


def _shipped_score(params: ModelParams, held_out, settings: EvalSettings, log) -> Optional[dict]:
    """The shipped default model's masked score on the same scans, at its own step count and,
    with a validity channel, read without drops as the masked protocol wants (None when it is
    missing or made for another image geometry)."""
    try:
        shipped = restore_params(default_checkpoint_path())
    except (FileNotFoundError, ValueError) as exc:
        log(f"(no shipped model to compare with: {exc})")
        return None
    if shipped.config.image != params.config.image:
        return None
    n, keep = int(shipped.config.sample_steps), shipped.config.model.validity_channel
    settings = dataclasses.replace(settings, methods=("ours",), steps=(n,), keep_reading=keep)
    out = evaluate(held_out, settings, params=shipped, progress=False, log=log)
    return out.results["methods"][f"ours@{n}" + ("/keep" if keep else "")]["masked"]


def _final_score(params: ModelParams, held_out, scans: int, steps: int, seed: int, log) -> dict:
    """Masked-protocol errors of the model, of bilinear interpolation, of validity-aware linear
    interpolation (``fill``) and of the shipped default model (`evaluation.evaluate`) on the
    first `scans` held-out scans, at the config's ``eval_ratio``."""
    n = min(scans, len(held_out))
    ratio = params.config.eval_ratio
    settings = EvalSettings(  # batch 1: the sample panels' compiled sampler serves
        ratio=ratio, methods=("bilinear", "fill", "ours"), steps=(steps,), seed=seed, batch_size=1,
        point_metrics=False, max_scans=n, example_scans=0,
    )  # fmt: skip
    t0 = time.perf_counter()
    out = evaluate(held_out, settings, params=params, progress=False, log=log)
    seconds = time.perf_counter() - t0
    methods = out.results["methods"]
    ours, bil, fill = methods[f"ours@{steps}"]["masked"], methods["bilinear"]["masked"], methods["fill"]["masked"]
    shipped = _shipped_score(params, held_out, settings, log)
    n = out.results["meta"]["num_scans"]
    mae = ours["depth_mae_m"]

    def versus(name, other):
        return f"{name} {other['depth_mae_m']:.3f} m (ours {mae / max(other['depth_mae_m'], 1e-12):.2f}x it)"

    log(f"{ratio}x upsampling on {n} held-out scans (protocol 'masked', {steps} steps, {seconds:.1f} s): depth MAE ours "
        f"{mae:.3f} m vs " + ", ".join([versus("bilinear", bil), versus("fill (validity-aware linear)", fill)]
                                        + ([versus("the shipped model", shipped)] if shipped else []))
        + f"; reflectance MAE ours {ours['reflectance_mae']:.4f} vs bilinear {bil['reflectance_mae']:.4f}")  # fmt: skip
    return {"ours": ours, "bilinear": bil, "fill": fill, "shipped": shipped, "scans": n, "steps": steps, "ratio": ratio,
            "protocol": "masked"}  # fmt: skip


def _restore(state, iterator, ckpt, log):
    """The newest readable checkpoint of `ckpt` (state and pipeline position), else `state`."""
    restored = ckpt.restore_latest(state, log=log)
    if restored is None:
        return state
    state, data_state, step = restored
    if data_state is not None:
        iterator.set_state(data_state)
    log(f"resumed from step {step} in {ckpt.directory}")
    return state


def _train_loop(state, start_step, *, step_fn, iterator, mesh, tc, ckpt, writer, stop, on_checkpoint, bar_kwargs):
    """Steps `start_step` .. ``tc.total_steps`` (or until `stop` is set); returns
    (state, per-step losses, per-step seconds)."""
    losses, step_times = [], []
    with tqdm(total=tc.total_steps, initial=start_step, desc="train", unit="step", **bar_kwargs) as bar:
        step = start_step
        while step < tc.total_steps:
            batch = next(iterator)
            t0 = time.perf_counter()
            state, metrics = step_fn(state, parallel.global_batch_from_local(batch["image"], mesh))
            loss = float(metrics["loss"])  # blocks: the step time is honest
            step_times.append(time.perf_counter() - t0)
            step += 1
            if not math.isfinite(loss):
                raise FloatingPointError(f"loss became {loss} at step {step}; last good checkpoint in {ckpt.directory}")
            losses.append(loss)
            bar.update(1)
            bar.set_postfix(loss=f"{loss:.4f}", refresh=False)
            if writer.active and (step % tc.log_every == 0 or step == tc.total_steps):
                record = {k: float(v) for k, v in metrics.items()}
                record["step_time_s"] = float(np.median(step_times[-tc.log_every:]))
                writer.scalars(step, record)
            if step % tc.checkpoint_every == 0 or step == tc.total_steps or stop["signal"] is not None:
                ckpt.save(state, data_state=iterator.get_state(), metrics={"loss": loss})
                if stop["signal"] is None:
                    on_checkpoint(state, step)
            if stop["signal"] is not None:
                break
    return state, losses, step_times


def _loss_summary(losses: list, step_times: list, batch_size: int, log) -> dict:
    """Mean loss of the first and last tenth of the steps, and the median step time."""
    if not losses:
        return {}
    k = max(1, len(losses) // 10)
    first, last = float(np.mean(losses[:k])), float(np.mean(losses[-k:]))
    steady = float(np.median(step_times[1:] or step_times))  # the first step compiles
    log(f"loss fell from {first:.4f} (first {k} steps) to {last:.4f} (last {k} steps); "
        f"median step time {steady:.3f} s at batch {batch_size}")  # fmt: skip
    return {"loss_first": first, "loss_last": last, "median_step_s": steady}


def _log_fn(log: Optional[Callable[[str], None]], main_process: bool) -> Callable[[str], None]:
    """`log` (default: tqdm.write, which keeps the progress bar intact) on process 0, else a no-op."""
    if not main_process:
        return lambda msg: None
    if log is not None:
        return log
    return tqdm.write


def fit(
    config: Config,
    source,
    workdir: Union[str, os.PathLike],
    *,
    steps: Optional[int] = None,
    batch_size: Optional[int] = None,
    seed: int = 0,
    init_from: Union[None, str, os.PathLike, ModelParams] = None,
    held_out=None,
    description: str = "",
    options: FitOptions = FitOptions(),
    log: Optional[Callable[[str], None]] = None,
) -> dict:
    """Train `config`'s model on `source` in `workdir` (resuming there); return the summary.

    Args:
      config: model, diffusion, mask and training configuration.
      source: random-access source of ``{"image": (H, W, 2) float32}`` at ``config.image``
        (`lidarup_jax.data.sources`); read shuffled, augmented, split over processes.
      workdir: directory of checkpoints, logs and ``summary.json`` (created if missing).
      steps, batch_size: total optimiser steps and global batch size (None: the config's;
        see `with_train_overrides`).
      seed: seed of the initialisation, masks, noise, data order and sampling.
      init_from: starting weights (a checkpoint path, or `ModelParams`) of the same network and
        image geometry (the compute dtype may differ): fine-tuning. None: fresh weights.
      held_out: source for the sample panels and the score (None: no score; panels of scan 0).
      description: what `source` is, for the first log line.
      options: `FitOptions`.
      log: callable taking one message line (process 0 only; default tqdm.write).
    Returns:
      dict: ``config``, ``workdir``, ``checkpoint``, ``final_step``; ``loss_first`` /
      ``loss_last`` (mean loss of the first / last tenth of the steps run), ``median_step_s``
      (the compiling first step left out); ``score`` with `held_out` and ``options.eval_scans``
      (masked-protocol errors of "ours" and "bilinear": depth in metres, reflectance in
      [0, 1]); ``training_files`` ([{path, sha256}]); ``stopped_by_signal`` after SIGTERM.
    Raises:
      ValueError: bad steps / batch size, a batch that does not divide over the devices, or
        `init_from` weights of another network or geometry. FloatingPointError: the loss
        became NaN or inf. checkpoint.CheckpointError: unreadable checkpoints.
    """
    config = with_train_overrides(config, steps=steps, batch_size=batch_size)
    init_params, init_name = _resolve_init(config, init_from)
    main_process = parallel.is_main_process()
    mesh = parallel.data_mesh()
    local_batch = parallel.process_batch_size(config.train.batch_size, mesh)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    say = _log_fn(log, main_process)
    say(_run_line(config, description or f"{len(source)} scans", workdir, mesh))
    state = init_train_state(config, jax.random.key(seed), params=init_params)
    if init_params is not None:
        say(f"initialised from {init_name}")
    iterator = make_train_iterator(
        source, batch_size=local_batch, seed=seed, num_threads=options.num_threads,
        shard_index=jax.process_index(), shard_count=jax.process_count(), augment=config.train.augment,
    )  # fmt: skip
    panel = _panel_logger(options, held_out, source, seed, main_process)
    t_start = time.perf_counter()
    state, losses, step_times, signum, ckpt_dir = _train(state, iterator, config.train, workdir, mesh, options, panel, say)
    summary = {"config": config.name, "workdir": str(workdir), "checkpoint": str(ckpt_dir), "final_step": int(state.step)}
    if signum is not None:
        say(f"received signal {signum}: checkpoint saved at step {int(state.step)}; exiting")
        return dict(summary, stopped_by_signal=int(signum))
    say("")
    say(f"done: {int(state.step)} steps in {(time.perf_counter() - t_start) / 60:.1f} min; checkpoint (EMA weights) in {ckpt_dir}")
    summary.update(_loss_summary(losses, step_times, config.train.batch_size, say))
    if main_process:
        summary.update(_after_training(state, source, held_out, options, seed, say))
    say(f"TensorBoard logs and sample panels: {workdir / 'logs'} (tensorboard --logdir {workdir / 'logs'})")
    say(f"use it: lidarup upsample SCAN.bin -o out/ --checkpoint {ckpt_dir}")
    if main_process:
        (workdir / "summary.json").write_text(json.dumps(to_jsonable(summary), indent=2))
    return summary


def _run_line(config: Config, description: str, workdir: Path, mesh) -> str:
    """The first log line: what trains on what, where, on how many devices."""
    tc = config.train
    return (f"config {config.name!r}: {config.image.height}x{config.image.width}, base {config.model.base_channels}, "
            f"batch {tc.batch_size}, {tc.total_steps} steps, {config.model.compute_dtype} compute, "
            f"augment {','.join(tc.augment) or 'none'}; data: {description}; workdir {workdir}; "
            f"{mesh.devices.size} device(s) in {jax.process_count()} process(es)")  # fmt: skip


def _train(state, iterator, tc, workdir: Path, mesh, options: FitOptions, panel, log):
    """Resume from ``workdir/checkpoints`` if it has any, then train to ``tc.total_steps``
    (or a SIGTERM); returns (state, losses, step seconds, the signal or None, checkpoint dir)."""
    main_process = parallel.is_main_process()
    ckpt = TrainCheckpointer(workdir / "checkpoints", keep=tc.keep_checkpoints)
    writer = MetricsWriter(workdir / "logs", enabled=main_process)
    try:
        state = _restore(state, iterator, ckpt, log)
        start_step = int(state.step)
        state = parallel.place_state(state, mesh)
        bar_kwargs = dict(dynamic_ncols=True, file=sys.stdout, disable=not (main_process and options.progress),
                          mininterval=1.0 if sys.stdout.isatty() else 15.0)  # fmt: skip
        with sigterm_flag(options.handle_sigterm) as stop:
            state, losses, step_times = _train_loop(
                state, start_step, step_fn=parallel.jit_sharded_train_step(train_step, state, mesh), iterator=iterator,
                mesh=mesh, tc=tc, ckpt=ckpt, writer=writer, stop=stop,
                on_checkpoint=lambda s, step: panel(writer, s, step), bar_kwargs=bar_kwargs,
            )  # fmt: skip
    finally:
        ckpt.close()
        writer.close()
    return state, losses, step_times, stop["signal"], ckpt.directory


def _after_training(state, source, held_out, options: FitOptions, seed: int, log) -> dict:
    """Process 0's additions to the summary: the held-out ``score`` and the ``training_files``."""
    out = {}
    if held_out is not None and options.eval_scans > 0:
        out["score"] = _final_score(state.model_params(ema=True), held_out, options.eval_scans, options.eval_steps, seed, log)
    files = training_files(source) if options.record_files else []
    if files:
        out["training_files"] = file_records(files)
    return out


def _panel_logger(options: FitOptions, held_out, source, seed: int, main_process: bool):
    """``fn(writer, state, step)`` drawing the sample panel of one scan, or a no-op (panels off,
    or several processes: the EMA weights are sharded over hosts)."""
    if not (options.sample_panels and main_process and jax.process_count() == 1):
        return lambda writer, state, step: None
    scan = (held_out if held_out is not None else source)[0]["image"]

    def draw(writer, state, step):
        writer.figure(step, "samples", _sample_panel(state.model_params(ema=True), scan, options.eval_steps, seed))

    return draw

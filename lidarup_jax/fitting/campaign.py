"""A training campaign: one diffusion training run that lives across many working periods.

A campaign is a plan (`CampaignPlan`, a JSON file ``campaigns/<name>.json``) and a work
directory beside it (``campaigns/<name>/``) that is committed to the repository, so that a fresh
clone resumes it exactly:

* ``state/`` — the newest training checkpoint only (weights, EMA weights, AdamW state, PRNG key,
  and the data draw's position, which is the key itself: every batch is drawn from the state's
  key), written atomically by orbax;
* ``best/`` — the EMA weights of the step that scored best on validation so far (an inference
  bundle `restore_params` reads), with its scores in ``best/scores.json``;
* ``curve.jsonl`` — one line per validation: step, CPU hours, wall hours, and for each sampler
  step count masked / seed depth MAE, Chamfer and voxel F1 on the validation part (row offset 0);
* ``periods.jsonl`` — one line per working period (process run): first and last step, CPU
  seconds, the best validation score at its end;
* ``RUNNING.pid`` — the training process's PID, present exactly while it runs.

Training: the real train-part scans are held in memory as (N, 64, 1024, 2) images; each step
draws ``batch_size`` scans with a random row offset r0 of the thinning (every offset), one shared
azimuth crop and random left-right flips (`lidarup_jax.regression.draw_batch`), a diffusion time
(`lidarup_jax.diffusion.training.draw_times`) and noise per sample, and takes one AdamW step on `lidarup_jax.diffusion.training.diffusion_loss`
(over the generated rows only). A SIGTERM makes the loop checkpoint after the current step and
return; so does reaching ``stop_at_step`` or ``max_cpu_hours``.

    plan = load_plan("campaigns/x0l1.json")
    summary = run_campaign(plan, log=print)      # resumes from campaigns/x0l1/state
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
import time
from pathlib import Path
from typing import Callable, Optional

import jax
import jax.numpy as jnp
import optax

from lidarup_jax.data import splits
from lidarup_jax.data.parts import load_part
from lidarup_jax.diffusion import sampling
from lidarup_jax.diffusion.prior import column_fill
from lidarup_jax.diffusion.validity import read_generated
from lidarup_jax.diffusion.training import (
    TrainState,
    diffusion_loss,
    draw_times,
    ema_update,
    init_train_state,
    learning_rate_schedule,
    make_optimizer,
)
from lidarup_jax.evaluation.keys import scan_keys
from lidarup_jax.evaluation.offsets import score_offsets
from lidarup_jax.fitting.fit import sigterm_flag
from lidarup_jax.io.fileio import atomic_write
from lidarup_jax.model.checkpoint import TrainCheckpointer, list_steps, restore_params, save_checkpoint
from lidarup_jax.model.config import Config, config_from_dict, config_to_dict, load_config
from lidarup_jax.regression import RegressionSettings, draw_batch

__all__ = ["CampaignPlan", "CampaignError", "load_plan", "work_dir", "build_config", "campaign_train_step",
           "read_curve", "best_entry", "best_score", "fill_scores", "campaign_status", "running_pid", "run_campaign",
           "export_best", "PID_FILE"]  # fmt: skip

PID_FILE = "RUNNING.pid"
SCORE_KEY = "masked_depth_mae_m"  # what "best on validation" means (`best_score`)


class CampaignError(ValueError):
    """A plan that breaks its rules, or a work directory that does not belong to the plan."""


@dataclasses.dataclass(frozen=True)
class CampaignPlan:
    """Everything that defines a campaign (hashable; stored as JSON beside its work directory).

    Attributes:
      name: the campaign's name (its work directory is ``<plan folder>/<name>``).
      base_config: a `load_config` name; ``model``, ``diffusion``, ``train`` replace fields of
        its parts (e.g. ``{"prediction": "x0"}``, ``{"objective": "l1_x0", "learning_rate": 2e-3}``);
        ``train.total_steps`` is the learning-rate schedule's length.
      ratio: the thinning factor trained and validated (rows r0, r0 + ratio, ... kept).
      crop_width, flip: the training crops (columns) and left-right flips.
      data_dir: the gathered real scans (relative paths are relative to the repository that
        holds the plan file); gather_from: where to gather them from when missing.
      split: a split file (None: the packaged `lidarup_jax/data/kitti_split.tsv`).
      eval_every: steps between validations (and checkpoints); eval_steps: sampler step counts
        scored on validation ("best" is the lowest masked MAE of any of them: `best_entry`).
      checkpoint_every: steps between checkpoints that are not validations (0: only at
        validations and at the end).
      stop_at_step, max_cpu_hours: end this process there (a trial's budget); None: no limit.
      seed: PRNG seed of the initial weights and of every draw.
      init_from: a model checkpoint (e.g. another campaign's ``best``; relative to the repository)
        whose weights start this campaign (weights and EMA; fresh optimiser moments and step 0), for
        a second phase with another schedule; its network and diffusion settings must be the plan's.
    """

    name: str
    base_config: str = "tiny"
    model: dict = dataclasses.field(default_factory=dict)
    diffusion: dict = dataclasses.field(default_factory=dict)
    train: dict = dataclasses.field(default_factory=dict)
    ratio: int = 4
    crop_width: int = 128
    flip: bool = True
    data_dir: str = "data/real"
    gather_from: Optional[str] = "../shared/data/lidar"
    split: Optional[str] = None
    eval_every: int = 250
    eval_steps: tuple = (8,)
    checkpoint_every: int = 0
    stop_at_step: Optional[int] = None
    max_cpu_hours: Optional[float] = None
    seed: int = 0
    init_from: Optional[str] = None

    def __post_init__(self):
        object.__setattr__(self, "eval_steps", tuple(int(s) for s in self.eval_steps))
        if not self.name or "/" in self.name:
            raise CampaignError(f"plan: name must be a plain folder name, got {self.name!r}")
        for field in ("ratio", "crop_width", "eval_every"):
            if int(getattr(self, field)) < 1:
                raise CampaignError(f"plan {self.name}: {field} must be >= 1, got {getattr(self, field)}")
        if not self.eval_steps or min(self.eval_steps) < 1:
            raise CampaignError(f"plan {self.name}: eval_steps must be positive step counts, got {self.eval_steps}")
        if self.checkpoint_every < 0:
            raise CampaignError(f"plan {self.name}: checkpoint_every must be >= 0")
        build_config(self)  # an unknown config name or field fails here, before any training


def _hashable(d: dict) -> dict:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}


def build_config(plan: CampaignPlan) -> Config:
    """The plan's `Config`: ``base_config`` with the plan's model / diffusion / train fields."""
    try:
        cfg = load_config(plan.base_config)
        return dataclasses.replace(
            cfg,
            name=f"campaign-{plan.name}",
            model=dataclasses.replace(cfg.model, **_hashable(plan.model)),
            diffusion=dataclasses.replace(cfg.diffusion, **_hashable(plan.diffusion)),
            train=dataclasses.replace(cfg.train, **_hashable(plan.train)),
        )
    except (TypeError, ValueError) as exc:
        raise CampaignError(f"plan {plan.name}: {exc}") from exc


def load_plan(path) -> CampaignPlan:
    """Read a plan file (JSON object of `CampaignPlan` fields); the work directory is
    ``<its folder>/<name>``. Raises CampaignError on unreadable JSON or unknown fields."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise CampaignError(f"{path}: not a readable plan ({exc})") from exc
    known = {f.name for f in dataclasses.fields(CampaignPlan)}
    unknown = sorted(set(raw) - known - {"comment"})
    if not isinstance(raw, dict) or unknown:
        raise CampaignError(f"{path}: unknown plan fields {unknown}; known: {sorted(known)}")
    raw.pop("comment", None)
    if raw.get("name") != path.stem:
        raise CampaignError(f"{path}: the plan's name must be its file name ({path.stem!r}), got {raw.get('name')!r}")
    plan = CampaignPlan(**raw)
    object.__setattr__(plan, "_path", path.resolve())
    return plan


def work_dir(plan: CampaignPlan) -> Path:
    """``campaigns/<name>/`` beside the plan file (the current directory for a plan built in code)."""
    path = getattr(plan, "_path", None)
    return (path.parent if path is not None else Path.cwd()) / plan.name


def _repo_path(plan: CampaignPlan, p: str) -> Path:
    """``p`` resolved against the repository holding the plan (the nearest folder above it with a
    ``pyproject.toml``; the current directory for a plan built in code)."""
    path = Path(p)
    if path.is_absolute():
        return path
    plan_path = getattr(plan, "_path", None)
    root = Path.cwd()
    if plan_path is not None:
        root = next((d for d in plan_path.parents if (d / "pyproject.toml").is_file()), plan_path.parent)
    return root / path


@functools.partial(jax.jit, static_argnames=("settings",), donate_argnums=(0,))
def campaign_train_step(state: TrainState, images, settings: RegressionSettings):
    """One AdamW step on a batch drawn from ``images`` (N, H, W, C) with ``state.key``.

    The batch (scans, row offsets, crop, flips) comes from `lidarup_jax.regression.draw_batch`;
    t ~ U[0, 1) and the noise from the same key. Returns (new state, {"loss", "grad_norm",
    "learning_rate"}). Deterministic given the state, so a resumed run repeats the same steps.
    """
    key, k_batch, k_t, k_noise = jax.random.split(state.key, 4)
    batch, coords, mask = draw_batch(k_batch, images, state.coords, settings)
    t = draw_times(k_t, batch.shape[0], state.config.train)
    cfg = state.config
    noise = jax.random.normal(k_noise, batch.shape[:3] + (cfg.model.data_channels,), jnp.float32)

    def loss_fn(weights):
        return diffusion_loss(weights, coords, cfg, batch, mask, t, noise)[0]

    loss, grads = jax.value_and_grad(loss_fn)(state.weights)
    updates, opt_state = make_optimizer(cfg.train).update(grads, state.opt_state, state.weights)
    weights = optax.apply_updates(state.weights, updates)
    step = state.step + 1
    ema_weights, _ = ema_update(state.ema_weights, weights, step, cfg.train)
    new = state.replace(step=step, weights=weights, ema_weights=ema_weights, opt_state=opt_state, key=key)
    return new, {"loss": loss, "grad_norm": optax.tree.norm(grads), "learning_rate": learning_rate_schedule(cfg.train)(state.step)}


def _settings(plan: CampaignPlan, batch_size: int) -> RegressionSettings:
    return RegressionSettings(ratio=plan.ratio, crop_width=plan.crop_width, flip=plan.flip, batch_size=batch_size)


def _validation(params, images, plan: CampaignPlan) -> dict:
    """Score the model at each of the plan's step counts on the validation images (offset 0);
    a model with a validity channel under both readings (``ours@N``: drop, ``ours@N/keep``)."""
    readings = ("drop", "keep") if params.config.model.validity_channel else ("drop",)
    names = [_entry(s, r) for s in plan.eval_steps for r in readings]

    def predict(gt, mask, r0, scan_indices):
        keys = scan_keys(plan.seed, "ours", list(scan_indices))[:, 0]
        gt, generate = jnp.asarray(gt), jnp.asarray(mask) > 0.5
        out = {}
        for s in plan.eval_steps:  # one chain per step count, read both ways
            raw = sampling.sample_inpaint(params, gt, jnp.asarray(mask), keys, steps=s, reading="raw")
            for r in readings:
                out[_entry(s, r)] = read_generated(raw, gt, generate, r)
        return out

    res = score_offsets(predict, names, images, params.config.image, ratio=plan.ratio, offsets=(0,), point_metrics=True)
    return {n: _summary(res[n]) for n in names}


def _summary(entry: dict) -> dict:
    return {"masked_depth_mae_m": entry["masked"]["depth_mae_m"], "seed_depth_mae_m": entry["seed"]["depth_mae_m"],
            "masked_chamfer_m": entry["masked"]["chamfer_mean_m"], "masked_voxel_f1": entry["masked"]["voxel_tulip_f1"],
            "seed_chamfer_m": entry["seed"]["chamfer_mean_m"], "seed_voxel_f1": entry["seed"]["voxel_tulip_f1"]}  # fmt: skip


def fill_scores(images, spec, ratio: int = 4) -> dict:
    """`fill`'s validation scores in `_summary`'s keys (the bar each curve is drawn against)."""
    res = score_offsets(lambda gt, mask, r0, idx: {"fill": column_fill(gt, mask, spec)}, ["fill"], images, spec,
                        ratio=ratio, offsets=(0,), point_metrics=True)  # fmt: skip
    return _summary(res["fill"])


def read_curve(plan: CampaignPlan) -> list[dict]:
    """The validation curve (``curve.jsonl``'s rows, oldest first; [] before the first)."""
    path = work_dir(plan) / "curve.jsonl"
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda f: f.write(text.encode()))


def _append_jsonl(path: Path, row: dict) -> None:
    old = path.read_text() if path.exists() else ""
    _write_text(path, old + json.dumps(row) + "\n")


def _entry(steps: int, reading: str = "drop") -> str:
    return f"ours@{steps}" + ("" if reading == "drop" else f"/{reading}")


def best_entry(row: dict, plan: CampaignPlan) -> Optional[str]:
    """The entry of a validation row that "best" is judged by: of the plan's step counts, the one
    with the lowest masked depth MAE, read without drops when the model has a validity channel
    (the ``masked`` protocol's reading); None for fill's opening row."""
    scores = row.get("scores", {})
    candidates = [n for s in plan.eval_steps for n in (_entry(s, "keep"), _entry(s)) if n in scores]
    keep = [n for n in candidates if n.endswith("/keep")] or candidates
    return min(keep, key=lambda n: scores[n][SCORE_KEY]) if keep else None


def best_score(row: dict, plan: CampaignPlan) -> Optional[float]:
    """A validation row's score for "best": `best_entry`'s masked depth MAE."""
    name = best_entry(row, plan)
    return None if name is None else row["scores"][name][SCORE_KEY]


def _best(curve: list[dict], plan: CampaignPlan) -> Optional[dict]:
    rows = [r for r in curve if best_score(r, plan) is not None]
    return min(rows, key=lambda r: best_score(r, plan)) if rows else None


def campaign_status(plan: CampaignPlan) -> dict:
    """Where the campaign stands: step, CPU hours, running PID (`running_pid`), last and best
    validation rows, and the periods so far."""
    wd = work_dir(plan)
    curve = read_curve(plan)
    periods_path = wd / "periods.jsonl"
    periods = [json.loads(x) for x in periods_path.read_text().splitlines() if x.strip()] if periods_path.exists() else []
    pid = running_pid(plan)
    # a running period has not written its line yet: its validations say how far it got
    step = max([p["last_step"] for p in periods[-1:]] + [r["step"] for r in curve[-1:]] + [0])
    cpu = max([p["cpu_hours_total"] for p in periods[-1:]] + [r["cpu_hours"] for r in curve[-1:]] + [0.0])
    return {"name": plan.name, "work_dir": str(wd), "step": step, "cpu_hours": cpu, "running_pid": pid,
            "last": curve[-1] if curve else None, "best": _best(curve, plan), "periods": periods}  # fmt: skip


def export_best(plan: CampaignPlan, dest) -> Path:
    """Write the campaign's best-on-validation EMA weights as an inference bundle at ``dest``,
    with ``config.sample_steps`` set to the step count that scored best (`best_entry`), so that
    ``lidarup upsample --checkpoint dest`` samples with it, and the train part's files (path in
    the gathered folder, SHA-256, scene) recorded. Raises CampaignError before the first
    validation."""
    best_dir = work_dir(plan) / "best"
    scores_path = best_dir / "scores.json"
    if not scores_path.is_file():
        raise CampaignError(f"{plan.name}: no validated weights yet ({scores_path} is missing)")
    scores = json.loads(scores_path.read_text())
    params = restore_params(best_dir)
    entry = scores.get("entry") or best_entry({"scores": scores}, plan)
    steps = int(entry.split("@")[1].split("/")[0])
    params = params.replace(config=dataclasses.replace(params.config, sample_steps=steps))
    train = [e for e in splits.read_split(plan.split) if e.part == "train"]
    extra = {"campaign": plan.name, "step": scores["step"], "chosen_on_validation": entry,
             "validation": {k: v for k, v in scores.items() if k.startswith("ours")},
             "training_files": [{"path": e.file, "sha256": e.sha256, "scene": e.scene} for e in train]}  # fmt: skip
    first = next(iter(read_curve(plan)), {})
    if plan.init_from is not None:  # a second phase: whose weights it started from
        extra["init_from"] = {"checkpoint": plan.init_from, "step": first.get("init_step")}
    return save_checkpoint(dest, params, step=int(scores["step"]), extra=extra)


def _ensure_data(plan: CampaignPlan, log) -> Path:
    data_dir = _repo_path(plan, plan.data_dir)
    entries = splits.read_split(plan.split)
    missing = splits.split_files("train", data_dir, entries=entries, must_exist=False)
    if any(not p.is_file() for p in missing) and plan.gather_from:
        source = _repo_path(plan, plan.gather_from)
        log(f"gathering the split's scans from {source} into {data_dir}")
        splits.gather(source, data_dir, entries=entries)
    return data_dir


class _Run:
    """One process's share of a campaign: the data, the checkpointer and the bookkeeping."""

    def __init__(self, plan: CampaignPlan, log):
        self.plan, self.log, self.wd = plan, log, work_dir(plan)
        self.config = build_config(plan)
        data_dir = _ensure_data(plan, log)
        images, names = load_part("train", data_dir, self.config.image, plan.split)
        self.images = jnp.asarray(images)
        self.val_images, _ = load_part("val", data_dir, self.config.image, plan.split)
        self.settings = _settings(plan, self.config.train.batch_size)
        log(f"campaign {plan.name}: {len(names)} train scans, {len(self.val_images)} val scans; {self.config.train}")
        self.cpu_before, self.wall_before = 0.0, 0.0
        self.init_note = {}  # a second phase's starting weights, for the curve's first row
        self.t_cpu, self.t_wall = time.process_time(), time.time()

    def cpu_s(self) -> float:
        return self.cpu_before + time.process_time() - self.t_cpu

    def wall_s(self) -> float:
        return self.wall_before + time.time() - self.t_wall

    def restore(self, ckpt: TrainCheckpointer) -> TrainState:
        state = init_train_state(self.config, jax.random.key(self.plan.seed))
        restored = ckpt.restore_latest(state, log=self.log)
        if restored is None:
            state = self._initial_weights(state)
            self._record_start()
            return state
        state, data_state, step = restored
        saved = config_from_dict((data_state or {}).get("config") or config_to_dict(self.config))
        if saved.train != self.config.train:
            raise CampaignError(f"{self.wd}: its state was trained with other train settings than the plan's; "
                                "a campaign's plan is fixed once it has started (start a new campaign)")  # fmt: skip
        self.cpu_before = float(data_state.get("cpu_s", 0.0))
        self.wall_before = float(data_state.get("wall_s", 0.0))
        self.log(f"resumed at step {step} ({self.cpu_before / 3600:.2f} CPU hours so far)")
        return state

    def _initial_weights(self, state: TrainState) -> TrainState:
        """A new campaign's weights: random, or ``init_from``'s (checked against the plan's network)."""
        if self.plan.init_from is None:
            return state
        path = _repo_path(self.plan, self.plan.init_from)
        start = restore_params(path)
        for part in ("image", "model", "diffusion"):
            if getattr(start.config, part) != getattr(self.config, part):
                raise CampaignError(f"plan {self.plan.name}: init_from {path} has other {part} settings than the plan's")
        self.log(f"campaign {self.plan.name}: starting from the weights of {path}")
        self.init_note = {"init_from": self.plan.init_from, "init_step": max(list_steps(path))}

        def copy():  # two buffers: the train step donates both trees
            return jax.tree.map(lambda x: jnp.array(x, copy=True), start.weights)

        return state.replace(weights=copy(), ema_weights=copy())

    def _record_start(self) -> None:
        """A new campaign: fill's scores open the curve (step 0), so every row has its bar."""
        row = {"step": 0, "cpu_hours": 0.0, "wall_hours": 0.0, **self.init_note,
               "scores": {"fill": fill_scores(self.val_images, self.config.image, self.plan.ratio)}}  # fmt: skip
        _append_jsonl(self.wd / "curve.jsonl", row)

    def save(self, ckpt: TrainCheckpointer, state: TrainState) -> None:
        data = {"cpu_s": self.cpu_s(), "wall_s": self.wall_s(), "config": config_to_dict(self.config)}
        ckpt.save(state, data_state=data, extra={"campaign": self.plan.name})

    def validate(self, state: TrainState) -> dict:
        params = state.model_params(ema=True)
        t = time.perf_counter()
        scores = _validation(params, self.val_images, self.plan)
        step = int(state.step)
        row = {"step": step, "cpu_hours": round(self.cpu_s() / 3600, 4), "wall_hours": round(self.wall_s() / 3600, 4),
               "eval_s": round(time.perf_counter() - t, 1), "scores": scores}  # fmt: skip
        best = _best(read_curve(self.plan), self.plan)
        _append_jsonl(self.wd / "curve.jsonl", row)
        if best is None or best_score(row, self.plan) < best_score(best, self.plan):
            _replace_best(self.wd, params, step, {"step": step, "entry": best_entry(row, self.plan), **scores}, self.plan.name)
        self.log("val " + json.dumps(row))
        return row


def _replace_best(wd: Path, params, step: int, scores: dict, name: str) -> None:
    """``wd/best`` becomes these weights alone (one step folder) with their ``scores.json``: written
    beside it first, then swapped in, so a crash leaves the old or the new best, never neither."""
    fresh, old = wd / "best.new", wd / "best.old"
    for d in (fresh, old):
        shutil.rmtree(d, ignore_errors=True)
    save_checkpoint(fresh, params, step=step, extra={"campaign": name, "scores": scores})
    _write_text(fresh / "scores.json", json.dumps(scores, indent=1))
    if (wd / "best").exists():
        os.replace(wd / "best", old)
    os.replace(fresh, wd / "best")
    shutil.rmtree(old, ignore_errors=True)


def _stop_reason(plan: CampaignPlan, run: _Run, step: int, total: int, flag: dict) -> Optional[str]:
    if flag["signal"] is not None:
        return "signal"
    if step >= total:
        return "schedule ended"
    if plan.stop_at_step is not None and step >= plan.stop_at_step:
        return "stop_at_step"
    if plan.max_cpu_hours is not None and run.cpu_s() >= plan.max_cpu_hours * 3600:
        return "max_cpu_hours"
    return None


def _live_pid(wd: Path) -> Optional[int]:
    path = wd / PID_FILE
    text = path.read_text().strip() if path.exists() else ""
    return int(text) if text.isdigit() and Path(f"/proc/{text}").exists() else None


def running_pid(plan: CampaignPlan) -> Optional[int]:
    """The PID in the work directory's ``RUNNING.pid`` while that process lives; None when there
    is no file, or it names no running process (a killed run's stale file)."""
    return _live_pid(work_dir(plan))


def _write_pid(wd: Path) -> Path:
    other = _live_pid(wd)
    if other is not None and other != os.getpid():
        raise CampaignError(f"{wd}: already running as PID {other} (stop it first)")
    pid_path = wd / PID_FILE
    _write_text(pid_path, f"{os.getpid()}\n")
    return pid_path


def run_campaign(plan: CampaignPlan, log: Callable[[str], None] = print, handle_sigterm: bool = True) -> dict:
    """Train the campaign from its newest state until its schedule ends, a stop condition of the
    plan is met, or a SIGTERM arrives; checkpoint and validate on the way; return the status.

    ``RUNNING.pid`` holds this process's PID while it trains and is removed on the way out.
    """
    wd = work_dir(plan)
    wd.mkdir(parents=True, exist_ok=True)
    pid_path = _write_pid(wd)
    try:
        run = _Run(plan, log)
        with TrainCheckpointer(wd / "state", keep=1, inference_params=False) as ckpt, sigterm_flag(handle_sigterm) as flag:
            state = run.restore(ckpt)
            first = step = int(state.step)
            total = run.config.train.total_steps
            reason = None
            while reason is None:
                state, metrics = campaign_train_step(state, run.images, run.settings)
                step += 1
                if step % run.config.train.log_every == 0:
                    m = {k: round(float(v), 5) for k, v in jax.device_get(metrics).items()}
                    log(f"step {step}: {m} ({run.cpu_s() / 3600:.3f} CPU h)")
                reason = _stop_reason(plan, run, step, total, flag)
                at_eval = step % plan.eval_every == 0
                if at_eval or reason is not None or (plan.checkpoint_every and step % plan.checkpoint_every == 0):
                    if at_eval or (reason is not None and reason != "signal"):
                        run.validate(state)
                    run.save(ckpt, state)
            log(f"campaign {plan.name}: stopped at step {step} ({reason})")
        curve = read_curve(plan)
        best = _best(curve, plan)
        _append_jsonl(wd / "periods.jsonl", {
            "first_step": first, "last_step": step, "stop": reason, "cpu_s": round(run.cpu_s() - run.cpu_before, 1),
            "cpu_hours_total": round(run.cpu_s() / 3600, 4), "ended": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "best_step": best["step"] if best else None, "best_entry": best_entry(best, plan) if best else None,
            "best_score": best_score(best, plan) if best else None})  # fmt: skip
    finally:
        pid_path.unlink(missing_ok=True)
    return campaign_status(plan)

"""Orbax checkpoints behind one small interface.

Layout: a checkpoint directory is an orbax `CheckpointManager` directory whose numbered step
folders hold these items:

  params  {"weights", "coords"}: the inference bundle (a training run stores its EMA weights)
  meta    JSON: {"format", "config", "step", ...}: enough to rebuild the `ModelParams`
  state   (training only) weights, EMA, optimiser state, step and PRNG key data
  data    (training only, optional) JSON state of the input pipeline's iterator

`restore_params(path)` reads only params + meta, so it works on exported models and on
training work directories alike. Writes go through orbax's atomic temporary-directory rename;
a step folder without orbax's commit marker is never picked. Reads open orbax managers with
``read_only=True`` and print nothing: orbax's notes about read-only managers are not logged.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
from importlib import resources
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from lidarup_jax.model.config import config_from_dict, config_to_dict
from lidarup_jax.model.params import ModelParams

__all__ = [
    "FORMAT",
    "CheckpointError",
    "save_checkpoint",
    "restore_params",
    "read_meta",
    "list_steps",
    "locate_checkpoint",
    "default_checkpoint_path",
    "TrainCheckpointer",
]

FORMAT = "lidarup-jax/1"


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, or belongs to an incompatible config."""


# orbax logs this absl WARNING for every manager opened with read_only=True (each restore opens
# several), although read-only is exactly what a restore asks for.
READ_ONLY_NOTE = "Given directory is read only"


class _DropReadOnlyNote(logging.Filter):
    """Drops orbax's `READ_ONLY_NOTE` record and nothing else."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith(READ_ONLY_NOTE)


@contextlib.contextmanager
def _read_only_note_dropped():
    """Within the block, the "absl" logger drops `READ_ONLY_NOTE` (scoped: the filter is removed after)."""
    logger = logging.getLogger("absl")
    note_filter = _DropReadOnlyNote()
    logger.addFilter(note_filter)
    try:
        yield
    finally:
        logger.removeFilter(note_filter)


def _manager(path, *, max_to_keep=None, best_fn=None, read_only=False) -> ocp.CheckpointManager:
    """An orbax manager of the directory `path`; ``read_only``: one that never writes, opened with
    options orbax accepts as they are (``save_interval_steps=0``, ``create=False``) and without its
    read-only note, so that a restore logs no warning."""
    options = ocp.CheckpointManagerOptions(
        max_to_keep=max_to_keep,
        best_fn=best_fn,
        best_mode="min",
        keep_checkpoints_without_metrics=True,
        enable_async_checkpointing=False,
        create=not read_only,
        read_only=read_only,
        save_interval_steps=0 if read_only else 1,
    )
    directory = os.path.abspath(os.fspath(path))
    if not read_only:
        return ocp.CheckpointManager(directory, options=options)
    with _read_only_note_dropped():
        return ocp.CheckpointManager(directory, options=options)


def _to_numpy(tree):
    return jax.tree_util.tree_map(lambda x: np.asarray(jax.device_get(x)), tree)


def _params_item(params: ModelParams) -> dict:
    return {"weights": _to_numpy(params.weights), "coords": np.asarray(params.coords, np.float32)}


def _meta(params: ModelParams, step: int, extra: dict | None) -> dict:
    meta = {"format": FORMAT, "config": config_to_dict(params.config), "step": int(step)}
    if extra:
        meta["extra"] = extra
    return meta


def save_checkpoint(path, params: ModelParams, *, step: int = 0, extra: dict | None = None) -> Path:
    """Save an inference bundle (weights, ray-angle table, config) as an orbax checkpoint.

    Args:
      path: directory (created); `restore_params(path)` reads it back.
      params: the model bundle; step: training step recorded with it; extra: JSON-able notes
        (e.g. provenance, training data, measured quality).
    Returns the directory path.
    """
    mgr = _manager(path)
    try:
        if step in mgr.all_steps():
            raise CheckpointError(f"{path}: already holds a checkpoint for step {step}")
        mgr.save(
            int(step),
            args=ocp.args.Composite(
                params=ocp.args.StandardSave(_params_item(params)),
                meta=ocp.args.JsonSave(_meta(params, step, extra)),
            ),
        )
        mgr.wait_until_finished()
    finally:
        mgr.close()
    return Path(path)


def list_steps(path) -> list[int]:
    """Committed checkpoint steps in `path`, ascending ([] when there are none)."""
    if not Path(path).is_dir():
        return []
    mgr = _manager(path, read_only=True)
    try:
        return sorted(mgr.all_steps())
    finally:
        mgr.close()


def _resolve_step(path, step):
    steps = list_steps(path)
    if not steps:
        raise CheckpointError(f"{path}: no checkpoint found (expected an orbax checkpoint directory made by lidarup-jax)")
    if step is None:
        return steps
    if step not in steps:
        raise CheckpointError(f"{path}: no checkpoint for step {step}; available: {steps}")
    return [step]


TRAIN_SUBDIR = "checkpoints"  # where a training work directory keeps its checkpoints
SHIPPED_MODELS = {"diffusion": ("assets", "default_model"), "regression": ("assets", "regression_model")}


def locate_checkpoint(path) -> Path:
    """The checkpoint directory for `path`: `path` itself, or ``path/checkpoints`` when `path` is a
    training work directory (``experiments.train --workdir``) without checkpoints of its own."""
    path = Path(path)
    if not list_steps(path) and list_steps(path / TRAIN_SUBDIR):
        return path / TRAIN_SUBDIR
    return path


def _assets_root():
    return resources.files("lidarup_jax")


def default_checkpoint_path(*, must_exist: bool = True, model: str = "diffusion") -> Path:
    """A model shipped with the package (an orbax checkpoint): ``model="diffusion"`` is
    ``lidarup_jax/assets/default_model`` (the conditional diffusion model), ``"regression"`` is
    ``lidarup_jax/assets/regression_model`` (the one-pass supervised model, `lidarup_jax.regression`).

    Raises:
      FileNotFoundError: (with ``must_exist``) when the package was installed without it.
    """
    if model not in SHIPPED_MODELS:
        raise ValueError(f"default_checkpoint_path: unknown model {model!r}; shipped: {tuple(SHIPPED_MODELS)}")
    node = _assets_root().joinpath(*SHIPPED_MODELS[model])
    path = Path(os.fspath(node)) if isinstance(node, os.PathLike) else None
    if path is None:
        raise FileNotFoundError(
            "the default model cannot be read from this installation (a zipped package?); pass --checkpoint DIR"
        )
    if must_exist and not path.is_dir():
        raise FileNotFoundError(
            f"no default model installed at {path}; pass --checkpoint DIR (a lidarup-jax checkpoint directory, "
            "e.g. one written by experiments/train.py or `lidarup convert-r2dm`)"
        )
    return path


def read_meta(path, step: int | None = None) -> dict:
    """The JSON metadata of a checkpoint (latest step by default); `path` as for `restore_params`."""
    path = locate_checkpoint(path)
    steps = _resolve_step(path, step)
    mgr = _manager(path, read_only=True)
    try:
        meta = mgr.restore(steps[-1], args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
    except Exception as exc:  # orbax raises many types for damaged files
        raise CheckpointError(f"{path}: step {steps[-1]}: unreadable metadata ({type(exc).__name__}: {exc})") from exc
    finally:
        mgr.close()
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not a {FORMAT} checkpoint (metadata format {meta.get('format') if isinstance(meta, dict) else meta!r})")
    return meta


def _restore_params_at(path, step: int) -> ModelParams:
    meta = read_meta(path, step)
    try:
        config = config_from_dict(meta["config"])
    except Exception as exc:
        raise CheckpointError(f"{path}: step {step}: config in metadata is not understood: {exc}") from exc
    mgr = _manager(path, read_only=True)
    try:
        item = mgr.restore(step, args=ocp.args.Composite(params=ocp.args.StandardRestore()))["params"]
    except Exception as exc:
        raise CheckpointError(f"{path}: step {step}: parameters unreadable or truncated ({type(exc).__name__}: {exc})") from exc
    finally:
        mgr.close()
    weights = jax.tree_util.tree_map(jnp.asarray, item["weights"])
    coords = jnp.asarray(item["coords"], jnp.float32)
    spec = config.image
    if coords.shape != (spec.height, spec.width, 2):
        raise CheckpointError(f"{path}: coords shape {coords.shape} does not match the config's image {spec.height}x{spec.width}")
    for leaf in jax.tree_util.tree_leaves(weights):
        if not bool(jnp.all(jnp.isfinite(leaf))):
            raise CheckpointError(f"{path}: step {step}: weights contain NaN or inf")
    return ModelParams(weights=weights, coords=coords, config=config)


def restore_params(path, step: int | None = None) -> ModelParams:
    """Restore a `ModelParams` bundle (latest committed step unless `step` is given).

    `path`: a directory from `save_checkpoint` / `experiments.export`, a training run's checkpoint
    directory, or the training work directory itself (its ``checkpoints/``; EMA weights).
    Raises CheckpointError with a clear message for a missing, corrupt or foreign checkpoint.
    """
    path = locate_checkpoint(path)
    steps = _resolve_step(path, step)
    return _restore_params_at(path, steps[-1])


def _key_data(key):
    return np.asarray(jax.random.key_data(key)) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else np.asarray(key)


class TrainCheckpointer:
    """Training checkpoints in a work directory: keep the last N (and the best, when a metric is
    given), atomic writes, and restore with fallback to the previous good step.

    Args:
      directory: where the step folders live (created).
      keep: how many recent checkpoints to keep.
      best_metric: name of a metric (lower is better) whose best checkpoint is kept too.
      inference_params: also store the EMA weights as an inference bundle (the ``params`` item, so
        that `restore_params` and ``lidarup --checkpoint`` read a step folder directly); False
        stores only the training state (a campaign, whose ``best/`` is its inference bundle: the
        EMA weights once, 2 MB less per commit for the ``tiny`` network).
    """

    def __init__(self, directory, keep: int = 3, best_metric: str | None = None, inference_params: bool = True):
        self.directory = Path(directory)
        self.inference_params = bool(inference_params)
        best_fn = (lambda m: float(m[best_metric])) if best_metric else None
        self._mgr = _manager(directory, max_to_keep=keep, best_fn=best_fn)

    def close(self):
        self._mgr.wait_until_finished()
        self._mgr.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def steps(self) -> list[int]:
        return sorted(self._mgr.all_steps())

    def save(self, state, data_state: Any = None, metrics: dict | None = None, extra: dict | None = None) -> int:
        """Save a TrainState (and optional JSON-able pipeline state); returns the step."""
        step = int(jax.device_get(state.step))
        params = state.model_params(ema=True)
        train_item = {
            "step": np.asarray(step, np.int64),
            "weights": _to_numpy(state.weights),
            "ema_weights": _to_numpy(state.ema_weights),
            "opt_state": _to_numpy(state.opt_state),
            "key": _key_data(state.key),
        }
        items = {
            "meta": ocp.args.JsonSave(_meta(params, step, extra)),
            "state": ocp.args.StandardSave(train_item),
        }
        if self.inference_params:
            items["params"] = ocp.args.StandardSave(_params_item(params))
        if data_state is not None:
            items["data"] = ocp.args.JsonSave(json.loads(json.dumps(data_state)))
        self._mgr.save(step, args=ocp.args.Composite(**items), metrics=metrics, force=True)
        self._mgr.wait_until_finished()
        return step

    def restore_latest(self, template_state, log=print):
        """Restore the newest readable checkpoint into the structure of `template_state`.

        Returns (state, data_state or None, step) or None when the directory has no checkpoint.
        A checkpoint that fails to restore (truncated, corrupt) is reported through `log` and
        the previous one is tried; nothing is deleted.
        """
        steps = self.steps()
        for step in reversed(steps):
            try:
                return self._restore(template_state, step)
            except CheckpointError:
                raise
            except Exception as exc:  # damaged files: fall back to an older step
                log(f"checkpoint step {step} in {self.directory} is unreadable ({type(exc).__name__}: {exc}); trying the previous one")
        if steps:
            raise CheckpointError(f"{self.directory}: none of the checkpoints {steps} could be restored")
        return None

    def _restore(self, template_state, step: int):
        meta = self._mgr.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        saved = config_from_dict(meta["config"])
        current = template_state.config
        for part in ("image", "model", "diffusion", "masks"):
            if getattr(saved, part) != getattr(current, part):
                raise CheckpointError(
                    f"{self.directory}: step {step} was written by config {saved.name!r} with different {part} settings; "
                    "use another --workdir or the same config"
                )
        # Training-loop settings (length, batch, learning rate, ...) may change between runs.
        template = {
            "step": np.asarray(0, np.int64),
            "weights": template_state.weights,
            "ema_weights": template_state.ema_weights,
            "opt_state": template_state.opt_state,
            "key": _key_data(template_state.key),
        }
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, template)
        items = {"state": ocp.args.StandardRestore(abstract)}
        has_data = (self.directory / str(step) / "data").exists()
        if has_data:
            items["data"] = ocp.args.JsonRestore()
        restored = self._mgr.restore(step, args=ocp.args.Composite(**items))
        item = restored["state"]
        key = template_state.key
        key = jax.random.wrap_key_data(jnp.asarray(item["key"])) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else jnp.asarray(item["key"])
        state = template_state.replace(
            step=jnp.asarray(item["step"], jnp.int32),
            weights=jax.tree_util.tree_map(jnp.asarray, item["weights"]),
            ema_weights=jax.tree_util.tree_map(jnp.asarray, item["ema_weights"]),
            opt_state=jax.tree_util.tree_map(jnp.asarray, item["opt_state"]),
            key=key,
        )
        for leaf in jax.tree_util.tree_leaves(state.weights):
            if not bool(jnp.all(jnp.isfinite(leaf))):
                raise ValueError("weights contain NaN or inf")
        return state, (restored["data"] if has_data else None), step

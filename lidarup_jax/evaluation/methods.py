"""The evaluated methods: one `Method` entry each in `REGISTRY` (what it predicts from a batch,
which result entries it makes, which model it needs).

* ``nearest`` / ``bilinear`` / ``bicubic`` — `baselines.interpolate_rows` (default domain
  ``"normalized"``, configurable), the paper's group I.
* ``fill`` — validity-aware linear interpolation, `lidarup_jax.diffusion.prior.column_fill` (the
  prior our residual model refines): not in the paper, reported so that the model's gain over
  its own starting point is visible.
* ``ours`` — the conditional model, `sampling.sample_inpaint` at each of ``settings.steps``
  (one entry ``"ours@N"`` per step count; N network evaluations), plus with ``samples = K >= 2``
  the mean of K samples (``"ours@N/mean{K}"``, `lidarup_jax.diffusion.summary.summarize_samples`)
  and with ``filter_std`` that mean with uncertain pixels dropped (``"ours@N/mean{K}/filtered"``,
  `lidarup_jax.diffusion.summary.filter_uncertain`), and with ``keep_reading`` the sample read
  without drops (``"ours@N/keep"``; a validity-channel model keeps every generated surface).
* ``regress`` — the supervised one-pass network (`lidarup_jax.regression`, the paper's group II):
  entry ``"regress"`` says "no return" where its validity probability is < 0.5, and
  ``"regress/keep"`` never drops a generated pixel (1 network evaluation each, no key).
* ``r2dm`` — an unconditional model with RePaint (`sampling.sample_repaint`; 32 steps × 10
  resamples, jump 1 → 311 network evaluations by default), entry ``"r2dm"``.

Adding a method is one `Method` in `REGISTRY`: its ``predict(batch, settings, model)`` returns
``{entry name: Prediction}`` for the entries its ``entries(settings)`` lists; a method that
needs a model names it in ``model`` and receives ``evaluate(..., models={name: params})``.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from typing import Any, Callable, Optional

import jax
import jax.numpy as jnp
import numpy as np

from lidarup_jax.diffusion.prior import column_fill
from lidarup_jax.diffusion.summary import filter_uncertain, summarize_samples
from lidarup_jax.diffusion.validity import read_generated
from lidarup_jax.evaluation import baselines
from lidarup_jax.evaluation.inputs import generated_mask
from lidarup_jax.evaluation.keys import KEY_TAGS
from lidarup_jax.evaluation.sampled import repaint_nfe, sample_ours, sample_r2dm
from lidarup_jax.model.config import ImageSpec
from lidarup_jax.regression import RegressionSettings, predict_readings

__all__ = [
    "Batch",
    "Prediction",
    "Method",
    "REGISTRY",
    "METHODS",
    "INTERPOLATION_METHODS",
    "SAMPLED_METHODS",
    "interpolate",
    "entry_names",
]


@dataclasses.dataclass(frozen=True)
class Batch:
    """What every method sees of one batch of scans.

    Attributes:
      gt: (B, H, W, 2) float32 normalised ground truth; sparse: (B, H / r, W, 2) its rows
        0, r, 2r, …; indices: (B,) int64 scan indices in the source (sampling keys);
      generated: (B, H, W) bool generated pixels; spec: the images' ImageSpec;
      pad_to: the batch size samplers are called with (a short last batch is padded to it,
        so that they compile once).
    """

    gt: np.ndarray
    sparse: np.ndarray
    indices: np.ndarray
    generated: np.ndarray
    spec: ImageSpec
    pad_to: int

    def padded(self, arr) -> np.ndarray:
        """`arr` with its leading axis padded to `pad_to` by repeating the last item."""
        arr = np.asarray(arr)
        if arr.shape[0] == self.pad_to:
            return arr
        return np.concatenate([arr, np.repeat(arr[-1:], self.pad_to - arr.shape[0], axis=0)])


@dataclasses.dataclass(frozen=True)
class Prediction:
    """One result entry's prediction of a batch: image (B, H, W, 2) normalised; seconds: wall
    time of the call that made it (shared by the entries of one call); depth_std_m (B, H, W) of
    sample summaries; dropped (B, H, W) bool generated pixels the uncertainty filter removed."""

    image: np.ndarray
    seconds: float
    depth_std_m: Optional[np.ndarray] = None
    dropped: Optional[np.ndarray] = None


@dataclasses.dataclass(frozen=True)
class Method:
    """One evaluated method.

    Attributes:
      group: ``info["group"]`` of its entries (``"interpolation"``, ``"diffusion"``, ...).
      table_group: its group in the paper's Table II (``"I"``, ``"II"``, ``"III"``).
      label: its name in the tables (sample summaries get their own suffix).
      entries: ``settings -> [(entry name, info)]`` in table order.
      predict: ``(Batch, settings, model) -> {entry name: Prediction}``.
      model: None, or what `evaluate` must be given for it (named in the error message).
    """

    group: str
    table_group: str
    label: str
    entries: Callable[[Any], list]
    predict: Callable[[Batch, Any, Any], dict]
    model: Optional[str] = None


@functools.partial(jax.jit, static_argnames=("ratio", "method", "domain", "spec"))
def interpolate(sparse, *, ratio, method, domain, spec):
    """An interpolation method of `INTERPOLATION_METHODS` on (..., h, W, 2) sparse rows ->
    (..., h·r, W, 2); ``fill`` is `lidarup_jax.diffusion.prior.column_fill` (``domain`` unused)."""
    if method == "fill":
        dense = jnp.repeat(jnp.asarray(sparse, jnp.float32), ratio, axis=-3)  # only rows 0, r, 2r, ... are read
        flat = dense.reshape((-1,) + dense.shape[-3:])
        mask = jnp.broadcast_to(jnp.asarray(generated_mask(*flat.shape[1:3], ratio), jnp.float32)[None], flat.shape[:3])
        return column_fill(flat, mask, spec).reshape(dense.shape)
    return baselines.interpolate_rows(sparse, ratio, method, domain=domain, spec=spec)


def _interpolation_entries(name: str, settings) -> list:
    domain = "normalized, validity-aware" if name == "fill" else settings.interpolation_domain
    return [(name, {"method": name, "group": "interpolation", "nfe": 0, "domain": domain})]


def _interpolation_predict(name: str, batch: Batch, settings, model) -> dict:
    t0 = time.perf_counter()
    out = interpolate(jnp.asarray(batch.sparse), ratio=settings.ratio, method=name, domain=settings.interpolation_domain, spec=batch.spec)
    out = np.asarray(out)
    return {name: Prediction(out, time.perf_counter() - t0)}


def _ours_entries(settings) -> list:
    out = []
    for n in settings.steps:
        out.append((f"ours@{n}", {"method": "ours", "group": "diffusion", "steps": n, "nfe": n}))
        if settings.keep_reading:
            out.append((f"ours@{n}/keep", {"method": "ours", "group": "diffusion", "steps": n, "nfe": n, "reading": "keep"}))
        if settings.samples > 1:
            k = settings.samples
            info = {"method": "ours", "group": "diffusion", "steps": n, "nfe": n * k, "samples": k}
            out.append((f"ours@{n}/mean{k}", {**info, "summary": "mean"}))
            if settings.filter_std is not None:
                out.append((f"ours@{n}/mean{k}/filtered", {**info, "summary": "mean, filtered", "filter_std": settings.filter_std}))
    return out


def _summaries(name: str, samples: np.ndarray, seconds: float, batch: Batch, settings) -> dict:
    """Entries of K samples (B, K, H, W, 2): sample 0, and for K >= 2 their mean (and filtered mean)."""
    out = {name: Prediction(samples[:, 0], seconds)}
    if settings.samples < 2:
        return out
    k = settings.samples
    summary = summarize_samples(np.moveaxis(samples, 1, 0), batch.spec)
    mean, std = np.asarray(summary["mean"]), np.asarray(summary["depth_std_m"])
    out[f"{name}/mean{k}"] = Prediction(mean, seconds, depth_std_m=std)
    if settings.filter_std is not None:
        filtered, dropped = filter_uncertain(mean, std, max_std_m=None, max_relative_std=settings.filter_std, spec=batch.spec)
        dropped = np.asarray(dropped) & batch.generated
        out[f"{name}/mean{k}/filtered"] = Prediction(np.asarray(filtered), seconds, depth_std_m=std, dropped=dropped)
    return out


def _ours_predict(batch: Batch, settings, params) -> dict:
    nb = batch.gt.shape[0]
    out = {}
    for steps in settings.steps:
        t0 = time.perf_counter()
        raw = sample_ours(  # one chain per sample, read with and without drops (`read_generated`)
            params, batch.padded(batch.gt), batch.padded(batch.indices), steps, ratio=settings.ratio, seed=settings.seed,
            num_samples=settings.samples, reading="raw",
        )[:nb]  # fmt: skip
        gt, generated = batch.gt[:, None], batch.generated[:, None]
        seconds = time.perf_counter() - t0
        samples = np.asarray(read_generated(raw, gt, generated, "drop"))
        out.update(_summaries(f"ours@{steps}", samples, seconds, batch, settings))
        if settings.keep_reading:
            out[f"ours@{steps}/keep"] = Prediction(np.asarray(read_generated(raw, gt, generated, "keep"))[:, 0], seconds)
    return out


def _r2dm_entries(settings) -> list:
    nfe = repaint_nfe(settings.repaint_steps, settings.resamples, settings.jump)
    return [("r2dm", {
        "method": "r2dm", "group": "diffusion", "steps": settings.repaint_steps, "resamples": settings.resamples,
        "jump": settings.jump, "nfe": nfe,
    })]  # fmt: skip


def _r2dm_predict(batch: Batch, settings, params) -> dict:
    t0 = time.perf_counter()
    pred = sample_r2dm(
        params, batch.padded(batch.gt), batch.padded(batch.indices), ratio=settings.ratio, seed=settings.seed,
        steps=settings.repaint_steps, resamples=settings.resamples, jump=settings.jump,
    )[: batch.gt.shape[0]]  # fmt: skip
    return {"r2dm": Prediction(pred, time.perf_counter() - t0)}


_REGRESS_READINGS = (("regress", 0.5), ("regress/keep", 0.0))  # entry -> drop threshold


def _regress_entries(settings) -> list:
    info = {"method": "regress", "group": "regression", "nfe": 1}
    return [(name, {**info, "drop_threshold": t}) for name, t in _REGRESS_READINGS]


def _regress_predict(batch: Batch, settings, params) -> dict:
    """Both readings from one network pass (their seconds: that call's, shared)."""
    t0 = time.perf_counter()
    readings = predict_readings(params, batch.padded(batch.gt), batch.padded(batch.generated),
                                [t for _, t in _REGRESS_READINGS], RegressionSettings(ratio=settings.ratio))  # fmt: skip
    readings = [np.asarray(r)[: batch.gt.shape[0]] for r in readings]
    seconds = time.perf_counter() - t0
    return {name: Prediction(r, seconds) for (name, _), r in zip(_REGRESS_READINGS, readings)}


def _interpolation(name: str, label: str) -> Method:
    return Method(
        group="interpolation", table_group="I", label=label,
        entries=functools.partial(_interpolation_entries, name), predict=functools.partial(_interpolation_predict, name),
    )  # fmt: skip


REGISTRY: dict[str, Method] = {
    "nearest": _interpolation("nearest", "Nearest-neighbor"),
    "bilinear": _interpolation("bilinear", "Bilinear"),
    "bicubic": _interpolation("bicubic", "Bicubic"),
    "fill": _interpolation("fill", "Validity-aware linear"),
    "ours": Method(group="diffusion", table_group="III", label="Ours", entries=_ours_entries, predict=_ours_predict,
                   model="a conditional checkpoint (params)"),  # fmt: skip
    "regress": Method(group="regression", table_group="II", label="Regression (one pass)", entries=_regress_entries,
                      predict=_regress_predict, model="a regression checkpoint (models={'regress': params})"),  # fmt: skip
    "r2dm": Method(group="diffusion", table_group="III", label="R2DM (RePaint)", entries=_r2dm_entries, predict=_r2dm_predict,
                   model="an unconditional checkpoint (r2dm_params)"),  # fmt: skip
}

METHODS = tuple(REGISTRY)
INTERPOLATION_METHODS = tuple(m for m, e in REGISTRY.items() if e.group == "interpolation")
SAMPLED_METHODS = tuple(KEY_TAGS)


def entry_names(settings) -> list[tuple[str, dict]]:
    """(entry name, info) in table order, e.g. ("ours@8", {"method": "ours", "steps": 8, ...})."""
    return [entry for m in settings.methods for entry in REGISTRY[m].entries(settings)]

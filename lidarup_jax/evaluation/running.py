"""`evaluate`: every method of the settings over a source, batch by batch, into one results dict.

The loop: good scans are gathered ``batch_size`` at a time (`_batches`; a source's ``try_get``
leaves bad scans out, counted); each batch gets its labels (`labels.attach_labels`), its sparse
rows and generated mask (`_load_batch`); every method predicts its entries (`methods.REGISTRY`,
`_predict`); every entry's accumulator takes the batch (`accumulate.entry_update`); the first
scans' images are kept for figures. Results and metadata are assembled at the end (`_results`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Mapping, Optional

import numpy as np
from tqdm import tqdm

from lidarup_jax.evaluation import metrics
from lidarup_jax.evaluation.accumulate import entry_init, entry_result, entry_update
from lidarup_jax.evaluation.baselines import sparse_rows
from lidarup_jax.evaluation.inputs import generated_mask
from lidarup_jax.evaluation.labels import attach_labels
from lidarup_jax.evaluation.methods import REGISTRY, Batch, entry_names
from lidarup_jax.evaluation.settings import EvalSettings
from lidarup_jax.geometry import projection
from lidarup_jax.model.config import ImageSpec

__all__ = ["EvalOutput", "evaluate"]

_PROTOCOLS_META = {
    "seed": "authors' code: every pixel of the image (known rows and invalid pixels included), "
            "per-scan mean then mean over scans; point metrics on the whole clouds",
    "masked": "paper's text: generated pixels whose ground truth is valid; point metrics on "
              "the generated rows' points",
}  # fmt: skip


@dataclasses.dataclass
class EvalOutput:
    """Result of `evaluate`.

    Attributes:
      results: JSON-able dict ``{"meta": {...}, "methods": {entry: {"seed": {...}, "masked":
        {...}, "info": {...}}}}`` (NaN stays a float here; `to_jsonable` turns it into null).
      examples: per kept scan, ``{"index", "name", "gt", "input", "preds": {entry: (H,W,2)},
        "depth_std_m": {entry: (H,W)}}`` numpy arrays for figures.
    """

    results: dict
    examples: list


@dataclasses.dataclass
class _Run:
    """What the loop accumulates (host-side, one per `evaluate` call)."""

    states: dict
    times: dict
    examples: list = dataclasses.field(default_factory=list)
    skipped: list = dataclasses.field(default_factory=list)
    filtered: set = dataclasses.field(default_factory=set)  # entries with an uncertainty filter
    scans_with_labels: int = 0
    evaluated: int = 0


@dataclasses.dataclass(frozen=True)
class _Labels:
    """A batch's reference labels: dataset train ids (or None), which scans have them, and the
    segmenter's labels of the ground truth (or None)."""

    gt_labels: Optional[np.ndarray]
    has_labels: np.ndarray
    gt_seg: Optional[np.ndarray]


def _get(source, i):
    getter = getattr(source, "try_get", None)
    return getter(i) if getter is not None else source[i]


def _describe(source, i, element) -> str:
    if "path" in element:
        return str(element["path"])
    fn = getattr(source, "describe", None)
    return fn(i) if fn is not None else f"scan {i}"


def _batches(source, n: int, batch_size: int, on_skip: Callable[[int], None]):
    """Yield lists of (index, element) of good scans, batch_size at a time."""
    batch = []
    for i in range(n):
        el = _get(source, i)
        if el is None:
            on_skip(i)
            continue
        batch.append((i, el))
        if len(batch) == batch_size:
            yield batch
            batch = []
    if batch:
        yield batch


def _models(params, r2dm_params, models: Optional[Mapping]) -> dict:
    """Method name -> model: ``params`` for ``ours``, ``r2dm_params`` for ``r2dm``, plus `models`."""
    return {"ours": params, "r2dm": r2dm_params, **(dict(models) if models else {})}


def _check_models(settings: EvalSettings, models: dict) -> None:
    for m in settings.methods:
        need = REGISTRY[m].model
        if need is not None and models.get(m) is None:
            raise ValueError(f"evaluate: method {m!r} needs {need}")


def _resolve_spec(source, settings: EvalSettings, spec, geometry, models: dict):
    """(spec, geometry, number of scans to evaluate), checked."""
    if spec is None:
        spec = next((p.config.image for p in models.values() if hasattr(p, "config")), ImageSpec())
    spec = projection.as_image_spec(spec)
    if geometry is None:
        src_geo = getattr(source, "spec", None)
        geometry = src_geo if src_geo is not None and projection.as_image_spec(src_geo) == spec else spec
    if spec.height % settings.ratio:
        raise ValueError(f"evaluate: image height {spec.height} is not divisible by ratio {settings.ratio}")
    n = len(source) if settings.max_scans is None else min(len(source), settings.max_scans)
    if n == 0:
        raise ValueError("evaluate: the source has no scans")
    return spec, geometry, n


def _load_batch(source, batch: list, geometry, spec: ImageSpec, settings: EvalSettings):
    """(elements with labels attached, `Batch`) of one list of (index, element)."""
    elements = [attach_labels(el, geometry) for _, el in batch]
    gt = np.stack([np.asarray(el["image"], np.float32) for el in elements])
    if gt.shape[1:] != (spec.height, spec.width, 2):
        raise ValueError(
            f"evaluate: {_describe(source, batch[0][0], elements[0])}: image shape {gt.shape[1:]} "
            f"does not match the evaluation spec {spec.height}x{spec.width}x2"
        )
    indices = np.array([int(el.get("index", i)) for (i, _), el in zip(batch, elements)], np.int64)
    generated = np.broadcast_to(generated_mask(spec.height, spec.width, settings.ratio)[None], gt.shape[:3])
    sparse = np.asarray(sparse_rows(gt, settings.ratio))
    return elements, Batch(gt=gt, sparse=sparse, indices=indices, generated=generated, spec=spec, pad_to=settings.batch_size)


def _labels(elements: list, batch: Batch, segmenter) -> _Labels:
    has_labels = np.array([("label" in el) and bool(np.any(el["label"])) for el in elements])
    gt_labels = None
    if has_labels.any():
        gt_labels = np.stack([
            metrics.map_semantickitti_labels(el["label"]) if h else np.zeros(batch.gt.shape[1:3], np.int32)
            for el, h in zip(elements, has_labels)
        ])  # fmt: skip
    gt_seg = metrics.segment_labels(segmenter, batch.gt, batch.spec) if segmenter is not None else None
    return _Labels(gt_labels=gt_labels, has_labels=has_labels, gt_seg=gt_seg)


def _predict(batch: Batch, settings: EvalSettings, models: dict) -> dict:
    """Entry name -> `methods.Prediction` of every method of `settings`."""
    preds = {}
    for m in settings.methods:
        preds.update(REGISTRY[m].predict(batch, settings, models.get(m)))
    return preds


def _accumulate(run: _Run, preds: dict, batch: Batch, labels: _Labels, settings: EvalSettings, geometry, segmenter) -> None:
    for name in run.states:
        pred = preds[name]
        pred_labels = metrics.segment_labels(segmenter, pred.image, batch.spec) if segmenter is not None else None
        run.states[name] = entry_update(
            run.states[name], pred.image, batch.gt, batch.generated, batch.spec, geometry=geometry, settings=settings,
            dropped=pred.dropped, pred_labels=pred_labels, gt_seg_labels=labels.gt_seg,
            gt_labels=labels.gt_labels, has_labels=labels.has_labels,
        )  # fmt: skip
        run.times[name].append((pred.seconds, batch.gt.shape[0]))
        if pred.dropped is not None:
            run.filtered.add(name)


def _keep_examples(run: _Run, source, batch_items: list, elements: list, batch: Batch, preds: dict, settings: EvalSettings) -> None:
    for j in range(batch.gt.shape[0]):
        if len(run.examples) >= settings.example_scans:
            return
        run.examples.append({
            "index": int(batch.indices[j]),
            "name": _describe(source, batch_items[j][0], elements[j]),
            "gt": batch.gt[j],
            "input": projection.keep_rows(batch.gt[j], settings.ratio),
            "preds": {k: p.image[j] for k, p in preds.items()},
            "depth_std_m": {k: p.depth_std_m[j] for k, p in preds.items() if p.depth_std_m is not None},
        })  # fmt: skip


def _seconds_per_scan(records: list[tuple[float, int]]) -> dict:
    """Timing of one entry: the first batch includes compilation, so it is reported apart."""
    if not records:
        return {}
    first_s, first_n = records[0]
    rest = records[1:]
    out = {"first_batch_seconds": first_s, "first_batch_scans": first_n}
    if rest:
        out["steady_seconds_per_scan"] = sum(t for t, _ in rest) / sum(n for _, n in rest)
    return out


def _callable_name(fn) -> Optional[str]:
    if fn is None:
        return None
    base = getattr(fn, "func", fn)  # functools.partial
    name = getattr(base, "__qualname__", None) or repr(base)
    module = getattr(base, "__module__", None)
    return f"{module}:{name}" if module else name


def _method_results(run: _Run, entries: list) -> dict:
    out = {}
    for name, info in entries:
        res = entry_result(run.states[name])
        info = dict(info)
        info["seconds_per_scan"] = _seconds_per_scan(run.times[name])
        if name in run.filtered:
            d, total = run.states[name]["dropped"]
            info["dropped_fraction"] = d / total if total else float("nan")
        res["info"] = info
        out[name] = res
    return out


def _model_meta(model) -> dict:
    config = getattr(model, "config", None)
    if config is None:
        return {"type": type(model).__name__}
    return {"config": config.name, "image": f"{config.image.height}x{config.image.width}"}


def _meta(run: _Run, source, source_description: str, spec, settings, segmenter, models: dict, t_start: float) -> dict:
    return {
        "source": source_description or repr(source),
        "num_scans": run.evaluated,
        "skipped_scans": len(run.skipped),
        "scans_with_labels": run.scans_with_labels,
        "image": dataclasses.asdict(spec),
        "settings": dataclasses.asdict(settings),
        "segmenter": _callable_name(segmenter),
        "protocols": dict(_PROTOCOLS_META),
        "models": {k: _model_meta(p) for k, p in models.items() if p is not None},
        "wall_seconds": time.perf_counter() - t_start,
    }  # fmt: skip


def _log_notes(run: _Run, n: int, segmenter, log: Callable[[str], None]) -> None:
    if run.skipped:
        more = " ..." if len(run.skipped) > 10 else ""
        log(f"left out {len(run.skipped)} bad scan(s) of {n}: indices {run.skipped[:10]}{more}")
    if run.scans_with_labels and segmenter is None:
        log(f"{run.scans_with_labels} scan(s) carry ground-truth labels, but IoU needs a segmenter for the predictions "
            "(--segmenter module:function); IoU left out")  # fmt: skip


def evaluate(
    source,
    settings: EvalSettings = EvalSettings(),
    *,
    spec: Optional[ImageSpec] = None,
    geometry=None,
    params=None,
    r2dm_params=None,
    models: Optional[Mapping] = None,
    segmenter: Optional[Callable] = None,
    progress: bool = True,
    log: Optional[Callable[[str], None]] = None,
    source_description: str = "",
) -> EvalOutput:
    """Run every method of `settings` over `source` and accumulate every metric.

    Args:
      source: random-access source of elements ``{"image": (H, W, 2), "index", ["path"],
        ["label"]}`` (`lidarup_jax.data.sources`); ``try_get`` is used when present, so bad
        scans of an ``on_error="skip"`` source are left out and counted.
      settings: `EvalSettings`.
      spec: ImageSpec of the images (default: the first model's, else `ImageSpec()`).
      geometry: ImageSpec or Sensor used for back-projection and label projection (default:
        the source's ``spec`` attribute when it matches, else `spec`).
      params: conditional model for ``ours``; r2dm_params: unconditional model for ``r2dm``;
        models: method name -> model for any other method of `methods.REGISTRY` that needs one.
      segmenter: ``fn(img (B,H,W,2)) -> (B,H,W)`` labels for IoU (None: no IoU).
      progress: show a tqdm bar over scans; log: callable for messages (default: tqdm.write).
    Returns:
      `EvalOutput` (results dict and example images).
    Raises:
      ValueError for a missing model, mismatched shapes or no usable scan.
    """
    log = log or tqdm.write
    entries = entry_names(settings)
    models = _models(params, r2dm_params, models)
    _check_models(settings, models)
    spec, geometry, n = _resolve_spec(source, settings, spec, geometry, models)
    run = _Run(states={name: entry_init(segmenter=segmenter is not None) for name, _ in entries},
               times={name: [] for name, _ in entries})  # fmt: skip
    t_start = time.perf_counter()
    with tqdm(total=n, desc="evaluate", unit="scan", disable=not progress, dynamic_ncols=True) as bar:
        for items in _batches(source, n, settings.batch_size, run.skipped.append):
            elements, batch = _load_batch(source, items, geometry, spec, settings)
            labels = _labels(elements, batch, segmenter)
            run.scans_with_labels += int(labels.has_labels.sum())
            preds = _predict(batch, settings, models)
            _accumulate(run, preds, batch, labels, settings, geometry, segmenter)
            _keep_examples(run, source, items, elements, batch, preds, settings)
            run.evaluated += len(items)
            bar.update(len(items))
    if run.evaluated == 0:
        raise ValueError(f"evaluate: none of the {n} scans could be used ({len(run.skipped)} bad)")
    _log_notes(run, n, segmenter, log)
    meta = _meta(run, source, source_description, spec, settings, segmenter, models, t_start)
    return EvalOutput(results={"meta": meta, "methods": _method_results(run, entries)}, examples=run.examples)

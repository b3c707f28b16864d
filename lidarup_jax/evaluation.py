"""Evaluation pipeline: every method on the same sparse inputs, every metric, one results dict.

    from lidarup_jax import evaluation
    settings = evaluation.EvalSettings(ratio=4, steps=(1, 2, 4, 8), methods=("bilinear", "ours"))
    out = evaluation.evaluate(source, settings, spec=params.config.image, params=params)
    out.results["methods"]["ours@8"]["masked"]["depth_mae_m"]
    evaluation.write_results(out, "eval/")         # results.json + results.md

Inputs. For every scan the ground truth is the source's full image (H, W, 2); the sparse input
is its rows 0, r, 2r, … (`baselines.sparse_rows`, ratio ``r``), the same array for every method.
The mask of generated pixels is "row i with i mod r != 0" (`generated_mask`).

Methods (`METHODS`):

* ``nearest`` / ``bilinear`` / ``bicubic`` — `baselines.interpolate_rows` (default domain
  ``"normalized"``, configurable), the paper's group I.
* ``fill`` — validity-aware linear interpolation, `lidarup_jax.prior.column_fill` (the prior
  our residual model refines): not in the paper, reported so that the model's gain over its
  own starting point is visible.
* ``ours`` — the conditional model, `sampling.sample_inpaint` at each of ``settings.steps``
  (one entry ``"ours@N"`` per step count; N network evaluations).
* ``r2dm`` — an unconditional model with RePaint (`sampling.sample_repaint`; 32 steps × 10
  resamples, jump 1 → 311 network evaluations by default), entry ``"r2dm"``.

Randomness. Every sample's key is derived from the seed, the method and the *scan's index in the
source* — ``fold_in(fold_in(fold_in(key(seed), method_tag), scan_index), sample_index)`` — and
the samplers draw each sample's noise from its own key only (`sampling.per_sample_keys`), so a
scan's result does not depend on the batch size, on which scans share its batch, or on padding
(up to float rounding of the batched network). The
same key is used for every step count (common random numbers across ``ours@N``). Scan i of
``ours@N`` equals ``sampling.upsample(params, sparse_i[None], N, key=sample_key(seed, "ours", i)[None])``
up to float rounding; the K uncertainty samples are sample indices 0..K−1, so sample 0 is the
``ours@N`` prediction itself.

Uncertainty (``settings.samples = K >= 2``): K samples per scan in the same batched call, then
`sampling.summarize_samples` (mean of the normalised samples, per-pixel depth std in metres)
→ entry ``"ours@N/mean{K}"`` for the mean, and with ``settings.filter_std`` (relative threshold
τ) entry ``"ours@N/mean{K}/filtered"``: pixels whose depth std exceeds τ × their mean depth are
dropped (`sampling.filter_uncertain`: set invalid). Dropped pixels do not count under
``masked`` (image errors and IoU); under ``seed`` they count as invalid predictions (depth 0 m),
as every pixel does there. The point clouds simply lose the dropped points. ``info`` reports the
fraction of generated pixels dropped.

Metrics, per entry and protocol (`metrics.PROTOCOLS`):

* ``seed`` — the authors' code: image errors over every pixel of the image (known rows and
  invalid pixels included), per scan then over scans; point metrics on the whole back-projected
  clouds; IoU over every pixel.
* ``masked`` — the paper's text: image errors over generated pixels whose ground truth is valid;
  point metrics on the points of the generated rows only (each cloud keeps its own valid
  pixels there, so phantom points still count); IoU over generated pixels with valid GT.

  Keys: ``depth_mae_m``, ``depth_rmse_m``, ``reflectance_mae``, ``reflectance_rmse`` (per-scan
  reduction, as the authors) and the same with ``_pooled``; ``num_scans``, ``num_pixels``;
  point metrics (`metrics.point_set_metrics`, mean over scans): ``chamfer_tulip_m2``,
  ``chamfer_mean_m``, ``fscore_<tau>m`` (+ ``_precision`` / ``_recall``),
  ``voxel_{tulip,iln}_{iou,precision,recall,f1}``; with a segmenter ``miou_pct`` (segmenter on
  prediction vs segmenter on ground truth: the paper's protocol), ``miou_present_pct``,
  ``iou_per_class``; with dataset labels as well ``miou_gt_labels_pct`` etc. (segmenter on the
  prediction vs the dataset's labels mapped with `metrics.map_semantickitti_labels`).

Scans whose labels are missing (no label file, or an all-zero label image) are left out of the
``gt_labels`` scores only.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import importlib.util
import inspect
import json
import math
import time
from pathlib import Path
from typing import Callable, Mapping, Optional, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from lidarup_jax import baselines, metrics, projection, sampling
from lidarup_jax.config import ImageSpec

__all__ = [
    "METHODS",
    "INTERPOLATION_METHODS",
    "SAMPLED_METHODS",
    "SYNTHETIC_SEED_OFFSET",
    "EvalSettings",
    "EvalOutput",
    "generated_mask",
    "interpolate",
    "sample_key",
    "scan_keys",
    "sample_ours",
    "sample_r2dm",
    "repaint_nfe",
    "entry_names",
    "entry_init",
    "entry_update",
    "entry_result",
    "scan_point_metrics",
    "find_label_file",
    "project_labels",
    "attach_labels",
    "load_segmenter",
    "height_segmenter",
    "evaluate",
    "results_to_markdown",
    "write_results",
    "to_jsonable",
]

METHODS = ("nearest", "bilinear", "bicubic", "fill", "ours", "r2dm")
INTERPOLATION_METHODS = baselines.METHODS + ("fill",)
SAMPLED_METHODS = ("ours", "r2dm")
SYNTHETIC_SEED_OFFSET = 1000  # --synthetic uses SyntheticSource(seed=1000 + seed); training uses 1 + seed
_METHOD_TAGS = {"ours": 1, "r2dm": 2}
_WHERE = "lidarup_jax/evaluation.py"
_NUM_CLASSES = len(metrics.SEMANTICKITTI_CLASSES)


# --------------------------------------------------------------------------------------------
# Settings
# --------------------------------------------------------------------------------------------


def _positive_int(value, name: str) -> int:
    if isinstance(value, bool) or int(value) != value or value < 1:
        raise ValueError(f"{_WHERE}: {name} must be a positive integer, got {value!r}")
    return int(value)


@dataclasses.dataclass(frozen=True)
class EvalSettings:
    """What to evaluate and how (static, hashable).

    Attributes:
      ratio: row upsampling factor r (sparse = rows 0, r, 2r, …).
      methods: subset of `METHODS`, in table order.
      steps: sampling step counts for ``ours`` (one result entry each).
      seed: base seed of every sampling key (see the module docstring).
      batch_size: scans per sampler call (results do not depend on it).
      samples: K samples per scan for the uncertainty entries (1: none).
      filter_std: relative depth-std threshold for the filtered entry (needs samples >= 2).
      repaint_steps, resamples, jump: RePaint schedule of ``r2dm``.
      interpolation_domain: `baselines.DOMAINS` entry for the interpolation baselines.
      point_metrics: compute the point-set metrics (KD-trees; ~0.2 s per scan and entry at 64×1024).
      voxel_size, fscore_tau: metres.
      max_scans: evaluate at most this many scans (the first ones).
      example_scans: keep the images of this many first scans for figures.
      workers: threads for the nearest-neighbour queries (−1: all cores).
    """

    ratio: int = 4
    methods: tuple[str, ...] = ("nearest", "bilinear", "bicubic", "ours")
    steps: tuple[int, ...] = (1, 2, 4, 8)
    seed: int = 0
    batch_size: int = 4
    samples: int = 1
    filter_std: Optional[float] = None
    repaint_steps: int = 32
    resamples: int = 10
    jump: int = 1
    interpolation_domain: str = "normalized"
    point_metrics: bool = True
    voxel_size: float = 0.1
    fscore_tau: float = 0.1
    max_scans: Optional[int] = None
    example_scans: int = 3
    workers: int = 1

    def __post_init__(self):
        object.__setattr__(self, "methods", tuple(self.methods))
        object.__setattr__(self, "steps", tuple(dict.fromkeys(int(s) for s in self.steps)))
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown:
            raise ValueError(f"{_WHERE}: unknown method(s) {unknown}; known: {', '.join(METHODS)}")
        if not self.methods:
            raise ValueError(f"{_WHERE}: no methods to evaluate")
        if len(set(self.methods)) != len(self.methods):
            raise ValueError(f"{_WHERE}: methods listed twice: {self.methods}")
        _positive_int(self.ratio, "ratio")
        _positive_int(self.batch_size, "batch_size")
        _positive_int(self.samples, "samples")
        for s in self.steps:
            _positive_int(s, "each of steps")
        if "ours" in self.methods and not self.steps:
            raise ValueError(f"{_WHERE}: method 'ours' needs at least one step count")
        for name in ("repaint_steps", "resamples", "jump"):
            _positive_int(getattr(self, name), name)
        if self.filter_std is not None:
            if not self.filter_std > 0:
                raise ValueError(f"{_WHERE}: filter_std must be positive, got {self.filter_std}")
            if self.samples < 2:
                raise ValueError(f"{_WHERE}: filter_std needs samples >= 2 (the spread of one sample is 0)")
        if self.interpolation_domain not in baselines.DOMAINS:
            raise ValueError(f"{_WHERE}: unknown interpolation domain {self.interpolation_domain!r}; known: {baselines.DOMAINS}")
        if self.max_scans is not None:
            _positive_int(self.max_scans, "max_scans")
        if self.example_scans < 0:
            raise ValueError(f"{_WHERE}: example_scans must be >= 0")
        if not (self.voxel_size > 0 and self.fscore_tau > 0):
            raise ValueError(f"{_WHERE}: voxel_size and fscore_tau must be positive")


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


# --------------------------------------------------------------------------------------------
# Inputs, keys and samplers
# --------------------------------------------------------------------------------------------


def generated_mask(height: int, width: int, ratio: int) -> np.ndarray:
    """(H, W) bool: True on the rows the upsampling generates (i mod ratio != 0)."""
    ratio = _positive_int(ratio, "ratio")
    rows = (np.arange(height) % ratio) != 0
    return np.broadcast_to(rows[:, None], (height, width))


def _method_tag(method: str) -> int:
    if method not in _METHOD_TAGS:
        raise ValueError(f"{_WHERE}: {method!r} is not a sampled method; sampled: {SAMPLED_METHODS}")
    return _METHOD_TAGS[method]


def sample_key(seed: int, method: str, scan_index: int, sample_index: int = 0):
    """The PRNG key of one sample of one scan (see the module docstring)."""
    key = jax.random.fold_in(jax.random.key(int(seed)), _method_tag(method))
    key = jax.random.fold_in(key, int(scan_index))
    return jax.random.fold_in(key, int(sample_index))


def scan_keys(seed: int, method: str, scan_indices, num_samples: int = 1):
    """(B, K) keys: ``sample_key(seed, method, scan_indices[b], k)`` for k < K."""
    base = jax.random.fold_in(jax.random.key(int(seed)), _method_tag(method))
    idx = jnp.asarray(np.asarray(scan_indices, np.uint32))
    ks = jnp.arange(int(num_samples), dtype=jnp.uint32)
    per_scan = jax.vmap(lambda i: jax.random.fold_in(base, i))(idx)
    return jax.vmap(lambda k: jax.vmap(lambda j: jax.random.fold_in(k, j))(ks))(per_scan)


def _flat(known, mask, keys):
    """Repeat each scan K times (scan-major) to match the flattened (B·K,) keys."""
    k = keys.shape[1]
    return jnp.repeat(known, k, axis=0), jnp.repeat(mask, k, axis=0), keys.reshape(-1)


@functools.partial(jax.jit, static_argnames=("steps",))
def _ours_batch(params, known, mask, keys, *, steps: int):
    b, k = keys.shape
    x, m, kk = _flat(known, mask, keys)
    out = sampling.sample_inpaint(params, x, m, kk, steps=steps)  # each sample's noise: its own key
    return out.reshape((b, k) + known.shape[1:])


@functools.partial(jax.jit, static_argnames=("steps", "resamples", "jump"))
def _r2dm_batch(params, known, mask, keys, *, steps: int, resamples: int, jump: int):
    b, k = keys.shape
    x, m, kk = _flat(known, mask, keys)
    out = sampling.sample_repaint(params, x, m, kk, steps=steps, resamples=resamples, jump=jump)
    return out.reshape((b, k) + known.shape[1:])


def _known_and_mask(gt, ratio: int):
    known = projection.keep_rows(np.asarray(gt, np.float32), ratio)  # generated rows -1 (ignored)
    b, h, w = known.shape[:3]
    mask = np.broadcast_to(generated_mask(h, w, ratio)[None], (b, h, w)).astype(np.float32)
    return known, mask


def _check_model(params, gt, what: str):
    spec = params.config.image
    if tuple(gt.shape[1:3]) != (spec.height, spec.width):
        raise ValueError(
            f"{_WHERE}: {what} model works on {spec.height}x{spec.width} images but the scans are "
            f"{gt.shape[1]}x{gt.shape[2]}; project the scans with the model's ImageSpec"
        )


def sample_ours(params, gt, scan_indices, steps: int, *, ratio: int, seed: int = 0, num_samples: int = 1):
    """Upsample rows 0, r, 2r, … of each ground-truth scan with the conditional model.

    Args:
      params: conditional `ModelParams`.
      gt: (B, H, W, 2) normalised ground-truth images (only the kept rows are read).
      scan_indices: (B,) ints, each scan's index in its source (keys; see module docstring).
      steps: reverse steps; ratio: row factor; seed: base seed; num_samples: K.
    Returns:
      (B, K, H, W, 2) float32 numpy samples; kept rows equal `gt` exactly.
    """
    gt = np.asarray(gt, np.float32)
    _check_model(params, gt, "the 'ours'")
    known, mask = _known_and_mask(gt, ratio)
    keys = scan_keys(seed, "ours", scan_indices, num_samples)
    return np.asarray(_ours_batch(params, jnp.asarray(known), jnp.asarray(mask), keys, steps=_positive_int(steps, "steps")))


def sample_r2dm(params, gt, scan_indices, *, ratio: int, seed: int = 0, steps: int = 32, resamples: int = 10, jump: int = 1):
    """R2DM's upsampling (unconditional model + RePaint) of each scan; (B, H, W, 2) numpy."""
    gt = np.asarray(gt, np.float32)
    _check_model(params, gt, "the 'r2dm'")
    known, mask = _known_and_mask(gt, ratio)
    keys = scan_keys(seed, "r2dm", scan_indices, 1)
    out = _r2dm_batch(params, jnp.asarray(known), jnp.asarray(mask), keys, steps=int(steps), resamples=int(resamples), jump=int(jump))
    return np.asarray(out)[:, 0]


def repaint_nfe(steps: int = 32, resamples: int = 10, jump: int = 1) -> int:
    """Network evaluations of a RePaint schedule (R2DM's 32 × 10, jump 1 → 311)."""
    t_from, t_to = sampling.repaint_schedule(steps, resamples, jump)
    return int(np.sum(t_to < t_from))


@functools.partial(jax.jit, static_argnames=("ratio", "method", "domain", "spec"))
def interpolate(sparse, *, ratio, method, domain, spec):
    """An interpolation method of `INTERPOLATION_METHODS` on (..., h, W, 2) sparse rows ->
    (..., h·r, W, 2); ``fill`` is `lidarup_jax.prior.column_fill` (``domain`` unused)."""
    if method == "fill":
        from lidarup_jax.prior import column_fill

        dense = jnp.repeat(jnp.asarray(sparse, jnp.float32), ratio, axis=-3)  # only rows 0, r, 2r, ... are read
        flat = dense.reshape((-1,) + dense.shape[-3:])
        mask = jnp.broadcast_to(jnp.asarray(generated_mask(*flat.shape[1:3], ratio), jnp.float32)[None], flat.shape[:3])
        return column_fill(flat, mask, spec).reshape(dense.shape)
    return baselines.interpolate_rows(sparse, ratio, method, domain=domain, spec=spec)


# --------------------------------------------------------------------------------------------
# Result entries and their accumulators
# --------------------------------------------------------------------------------------------


def entry_names(settings: EvalSettings) -> list[tuple[str, dict]]:
    """(entry name, info) in table order, e.g. ("ours@8", {"method": "ours", "steps": 8, ...})."""
    out = []
    for m in settings.methods:
        if m in INTERPOLATION_METHODS:
            domain = "normalized, validity-aware" if m == "fill" else settings.interpolation_domain
            out.append((m, {"method": m, "group": "interpolation", "nfe": 0, "domain": domain}))
        elif m == "ours":
            for n in settings.steps:
                out.append((f"ours@{n}", {"method": "ours", "group": "diffusion", "steps": n, "nfe": n}))
                if settings.samples > 1:
                    k = settings.samples
                    info = {"method": "ours", "group": "diffusion", "steps": n, "nfe": n * k, "samples": k}
                    out.append((f"ours@{n}/mean{k}", {**info, "summary": "mean"}))
                    if settings.filter_std is not None:
                        out.append((f"ours@{n}/mean{k}/filtered", {**info, "summary": "mean, filtered", "filter_std": settings.filter_std}))
        else:
            nfe = repaint_nfe(settings.repaint_steps, settings.resamples, settings.jump)
            out.append(("r2dm", {
                "method": "r2dm", "group": "diffusion", "steps": settings.repaint_steps, "resamples": settings.resamples,
                "jump": settings.jump, "nfe": nfe,
            }))  # fmt: skip
    return out


def entry_init(*, segmenter: bool = False) -> dict:
    """Empty accumulator of one result entry (image errors, point metrics, IoU, dropped pixels)."""
    state = {
        "errors": {p: metrics.image_errors_init(p) for p in metrics.PROTOCOLS},
        "points": {p: () for p in metrics.PROTOCOLS},
        "dropped": (0, 0),
        "seconds": 0.0,
    }
    if segmenter:
        state["iou"] = {p: metrics.iou_init(_NUM_CLASSES, protocol=p) for p in metrics.PROTOCOLS}
        state["iou_gt"] = {p: metrics.iou_init(_NUM_CLASSES, protocol=p, label_source="gt_labels") for p in metrics.PROTOCOLS}
    return state


def scan_point_metrics(pred, gt, generated, spec, *, voxel_size=0.1, tau=0.1, workers=1) -> dict:
    """Point-set metrics of one scan under both protocols.

    Args:
      pred, gt: (H, W, 2) normalised; generated: (H, W) bool; spec: ImageSpec or Sensor used to
        back-project (`projection.image_to_points`).
    Returns: ``{"seed": metrics of the whole clouds, "masked": metrics of the generated rows}``.
    """
    pred, gt = np.asarray(pred), np.asarray(gt)
    gen = np.asarray(generated, bool)[..., None]
    out = {}
    for protocol, (p, g) in (("seed", (pred, gt)), ("masked", (np.where(gen, pred, -1.0), np.where(gen, gt, -1.0)))):
        out[protocol] = metrics.point_set_metrics(
            projection.image_to_points(p, spec), projection.image_to_points(g, spec),
            voxel_size=voxel_size, tau=tau, workers=workers,
        )  # fmt: skip
    return out


def entry_update(
    state: dict,
    pred,
    gt,
    generated,
    spec: ImageSpec,
    *,
    geometry=None,
    settings: EvalSettings = EvalSettings(),
    dropped=None,
    pred_labels=None,
    gt_seg_labels=None,
    gt_labels=None,
    has_labels=None,
) -> dict:
    """A new accumulator with one batch added (`state` is not modified).

    Args:
      pred, gt: (B, H, W, 2) normalised; generated: (B, H, W) bool (1 = generated pixel).
      spec: ImageSpec of the images; geometry: ImageSpec or Sensor for back-projection
        (default `spec`).
      dropped: (B, H, W) bool pixels removed by the uncertainty filter (not counted under masked).
      pred_labels, gt_seg_labels: (B, H, W) segmenter labels of prediction and ground truth
        (`metrics.segment_labels`), when a segmenter is used.
      gt_labels: (B, H, W) dataset train ids (0..19) or None; has_labels: (B,) bool.
    """
    pred = np.asarray(pred, np.float32)
    gt = np.asarray(gt, np.float32)
    generated = np.asarray(generated, bool)
    counted = generated if dropped is None else generated & ~np.asarray(dropped, bool)
    new = dict(state)
    new["errors"] = {
        "seed": metrics.image_errors_update(state["errors"]["seed"], pred, gt, None, spec),
        "masked": metrics.image_errors_update(state["errors"]["masked"], pred, gt, counted, spec),
    }
    if settings.point_metrics:
        geo = spec if geometry is None else geometry
        per_scan = [
            scan_point_metrics(p, g, m, geo, voxel_size=settings.voxel_size, tau=settings.fscore_tau, workers=settings.workers)
            for p, g, m in zip(pred, gt, generated)
        ]
        new["points"] = {k: state["points"][k] + tuple(s[k] for s in per_scan) for k in metrics.PROTOCOLS}
    if dropped is not None:
        d = np.asarray(dropped, bool)
        new["dropped"] = (state["dropped"][0] + int((d & generated).sum()), state["dropped"][1] + int(generated.sum()))
    if pred_labels is not None and "iou" in state:
        gt_valid = np.asarray(metrics.denormalize_r2dm(gt, spec)[0]) > 0
        masked_valid = counted & gt_valid
        # seed counts every pixel: a dropped pixel is an invalid prediction there (label 0)
        new["iou"] = {
            "seed": metrics.iou_update(state["iou"]["seed"], pred_labels, gt_seg_labels, None),
            "masked": metrics.iou_update(state["iou"]["masked"], pred_labels, gt_seg_labels, masked_valid),
        }
        if gt_labels is not None:
            has = np.ones(gt.shape[0], bool) if has_labels is None else np.asarray(has_labels, bool)
            scans = np.broadcast_to(has[:, None, None], gt_valid.shape)
            ref = np.where(gt_valid, np.asarray(gt_labels), 0)
            new["iou_gt"] = {
                "seed": metrics.iou_update(state["iou_gt"]["seed"], pred_labels, ref, scans),
                "masked": metrics.iou_update(state["iou_gt"]["masked"], pred_labels, ref, masked_valid & scans),
            }
    return new


def _mean_point_metrics(per_scan: Sequence[dict]) -> dict:
    if not per_scan:
        return {}
    out = {}
    for k in per_scan[0]:
        vals = np.array([s[k] for s in per_scan], np.float64)
        out[k] = float(np.nanmean(vals)) if np.any(~np.isnan(vals)) else float("nan")
    return out


def entry_result(state: dict) -> dict:
    """``{"seed": {metric: value}, "masked": {...}}`` of everything accumulated (python floats)."""
    out = {}
    for p in metrics.PROTOCOLS:
        d = {}
        for red, suffix in (("per_scan", ""), ("pooled", "_pooled")):
            res = metrics.image_errors_result(state["errors"][p], red)
            label = p if red == "per_scan" else f"{p}+pooled"
            for k, v in res.items():
                name = k[len(label) + 1:]
                if red == "pooled" and name in ("num_scans", "num_pixels"):
                    continue
                d[name + suffix] = int(v) if name in ("num_scans", "num_pixels") else v
        d.update(_mean_point_metrics(state["points"][p]))
        if "iou" in state:
            for key, suffix in (("iou", ""), ("iou_gt", "_gt_labels")):
                conf = state[key][p]["confusion"]
                if key == "iou_gt" and conf.sum() == 0:
                    continue
                res = metrics.iou_result(state[key][p])
                for k, v in res.items():
                    name = k.split("/", 1)[1]
                    if name in ("miou_pct", "miou_present_pct"):
                        d[name.replace("_pct", suffix + "_pct")] = v
                    elif name == "iou_per_class":
                        d[f"iou_per_class{suffix}"] = [float(x) for x in v]
        out[p] = d
    return out


# --------------------------------------------------------------------------------------------
# Labels and segmenters
# --------------------------------------------------------------------------------------------


def find_label_file(scan_path) -> Optional[Path]:
    """The SemanticKITTI ``.label`` file of a scan, if there is one.

    Looks for ``<stem>.label`` beside the scan, then in ``../labels/`` (the dataset's
    ``sequences/XX/velodyne`` / ``sequences/XX/labels`` layout).
    """
    p = Path(scan_path)
    for cand in (p.with_suffix(".label"), p.parent.parent / "labels" / f"{p.stem}.label"):
        if cand.is_file():
            return cand
    return None


def project_labels(points, labels, spec, image=None) -> np.ndarray:
    """Per-point labels -> (H, W) int32 label image; the nearest point of a pixel wins.

    The pixel rule is the range image's own (`projection.point_index_image`, through
    `lidarup_jax.data.datasets.label_image`), so labels and image agree pixel for pixel.
    Args: points (N, >=4), labels (N,), spec ImageSpec or Sensor, image (H, W, 2) optional
    (its invalid pixels get label 0). Empty pixels are 0.
    """
    from lidarup_jax.data.datasets import label_image

    return label_image(np.asarray(points), np.asarray(labels), spec, image)


def attach_labels(element: Mapping, geometry) -> dict:
    """The element with ``"label"`` (H, W) raw SemanticKITTI ids added from its ``.label`` file.

    Elements that already carry a label, or have no ``"path"`` / no label file, are returned
    unchanged (as a new dict). The scan is re-read to project the per-point labels.
    """
    element = dict(element)
    if "label" in element or "path" not in element:
        return element
    label_path = find_label_file(element["path"])
    if label_path is None:
        return element
    from lidarup_jax.data import formats
    from lidarup_jax.data.datasets import read_label_file

    path = Path(element["path"])
    points = formats.read_kitti_bin(path) if path.suffix.lower() == ".bin" else formats.read_points(path)
    raw = read_label_file(label_path, len(points))
    element["label"] = project_labels(points, raw, geometry, element["image"])
    element["label_path"] = str(label_path)
    return element


def load_segmenter(spec_string: str, spec=None) -> Callable:
    """Load ``module:function`` or ``path/to/file.py:function`` as a segmenter.

    The function is called as ``fn(img (B, H, W, 2) normalised) -> (B, H, W) int labels``
    (SemanticKITTI train ids 0..19); if it has a ``spec`` parameter, the evaluation's spec is
    passed. Raises ValueError with a one-line message when it cannot be loaded.
    """
    if ":" not in spec_string:
        raise ValueError(f"--segmenter must be 'module:function' or 'file.py:function', got {spec_string!r}")
    mod_name, fn_name = spec_string.rsplit(":", 1)
    try:
        if mod_name.endswith(".py"):
            file = Path(mod_name)
            if not file.is_file():
                raise ValueError(f"segmenter file {file} does not exist")
            module_spec = importlib.util.spec_from_file_location(f"_segmenter_{file.stem}", file)
            module = importlib.util.module_from_spec(module_spec)
            module_spec.loader.exec_module(module)
        else:
            module = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ValueError(f"cannot import segmenter module {mod_name!r}: {exc}") from exc
    fn = getattr(module, fn_name, None)
    if not callable(fn):
        raise ValueError(f"segmenter {spec_string!r}: module {mod_name!r} has no function {fn_name!r}")
    try:
        takes_spec = "spec" in inspect.signature(fn).parameters
    except (TypeError, ValueError):
        takes_spec = False
    return functools.partial(fn, spec=spec) if takes_spec and spec is not None else fn


def height_segmenter(img, spec=ImageSpec(), ground_z_m: float = -1.2) -> np.ndarray:
    """A geometric stand-in segmenter for testing the IoU plumbing — NOT a semantic model.

    Back-projects each pixel and labels points below ``ground_z_m`` (sensor frame) as "road"
    (9) and the rest as "building" (13); invalid pixels 0. Use RangeNet++ or your own model
    for real scores (``--segmenter mypkg.rangenet:segment``).
    Args: img (B, H, W, 2) normalised. Returns (B, H, W) int32.
    """
    img = np.asarray(img, np.float32)
    xyz = projection.image_to_xyz(img, spec)
    _, _, valid = projection.denormalize(img, spec)
    labels = np.where(xyz[..., 2] < ground_z_m, 9, 13)
    return np.where(valid, labels, 0).astype(np.int32)


# --------------------------------------------------------------------------------------------
# The loop
# --------------------------------------------------------------------------------------------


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


def _pad(arr, size: int):
    """Pad the leading axis to `size` by repeating the last item (padding results are dropped)."""
    arr = np.asarray(arr)
    if arr.shape[0] == size:
        return arr
    return np.concatenate([arr, np.repeat(arr[-1:], size - arr.shape[0], axis=0)])


def evaluate(
    source,
    settings: EvalSettings = EvalSettings(),
    *,
    spec: Optional[ImageSpec] = None,
    geometry=None,
    params=None,
    r2dm_params=None,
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
      spec: ImageSpec of the images (default: the model's, else `ImageSpec()`).
      geometry: ImageSpec or Sensor used for back-projection and label projection (default:
        the source's ``spec`` attribute when it matches, else `spec`).
      params: conditional model for ``ours``; r2dm_params: unconditional model for ``r2dm``.
      segmenter: ``fn(img (B,H,W,2)) -> (B,H,W)`` labels for IoU (None: no IoU).
      progress: show a tqdm bar over scans; log: callable for messages (default: tqdm.write).
    Returns:
      `EvalOutput` (results dict and example images).
    Raises:
      ValueError for a missing model, mismatched shapes or no usable scan.
    """
    from tqdm import tqdm

    log = log or tqdm.write
    entries = entry_names(settings)
    if "ours" in settings.methods and params is None:
        raise ValueError(f"{_WHERE}: method 'ours' needs a conditional checkpoint (params)")
    if "r2dm" in settings.methods and r2dm_params is None:
        raise ValueError(f"{_WHERE}: method 'r2dm' needs an unconditional checkpoint (r2dm_params)")
    if spec is None:
        spec = params.config.image if params is not None else (r2dm_params.config.image if r2dm_params is not None else ImageSpec())
    spec = projection.as_image_spec(spec)
    if geometry is None:
        src_geo = getattr(source, "spec", None)
        geometry = src_geo if src_geo is not None and projection.as_image_spec(src_geo) == spec else spec
    if spec.height % settings.ratio:
        raise ValueError(f"{_WHERE}: image height {spec.height} is not divisible by ratio {settings.ratio}")
    n = len(source) if settings.max_scans is None else min(len(source), settings.max_scans)
    if n == 0:
        raise ValueError(f"{_WHERE}: the source has no scans")

    states = {name: entry_init(segmenter=segmenter is not None) for name, _ in entries}
    examples: list = []
    skipped: list[int] = []
    times: dict[str, list[tuple[float, int]]] = {name: [] for name, _ in entries}
    scans_with_labels = 0
    evaluated = 0
    b = settings.batch_size
    t_start = time.perf_counter()

    bar = tqdm(total=n, desc="evaluate", unit="scan", disable=not progress, dynamic_ncols=True)
    try:
        for batch in _batches(source, n, b, skipped.append):
            elements = [attach_labels(el, geometry) for _, el in batch]
            gt = np.stack([np.asarray(el["image"], np.float32) for el in elements])
            if gt.shape[1:] != (spec.height, spec.width, 2):
                raise ValueError(
                    f"{_WHERE}: {_describe(source, batch[0][0], elements[0])}: image shape {gt.shape[1:]} "
                    f"does not match the evaluation spec {spec.height}x{spec.width}x2"
                )
            indices = np.array([int(el.get("index", i)) for (i, _), el in zip(batch, elements)], np.int64)
            nb = gt.shape[0]
            sparse = np.asarray(baselines.sparse_rows(gt, settings.ratio))
            generated = np.broadcast_to(generated_mask(spec.height, spec.width, settings.ratio)[None], gt.shape[:3])
            has_labels = np.array([("label" in el) and bool(np.any(el["label"])) for el in elements])
            gt_labels = None
            if has_labels.any():
                scans_with_labels += int(has_labels.sum())
                gt_labels = np.stack([
                    metrics.map_semantickitti_labels(el["label"]) if h else np.zeros(gt.shape[1:3], np.int32)
                    for el, h in zip(elements, has_labels)
                ])  # fmt: skip
            gt_seg = metrics.segment_labels(segmenter, gt, spec) if segmenter is not None else None

            preds: dict[str, np.ndarray] = {}
            stds: dict[str, np.ndarray] = {}
            drops: dict[str, np.ndarray] = {}
            for m in settings.methods:
                if m in INTERPOLATION_METHODS:
                    t0 = time.perf_counter()
                    out = interpolate(jnp.asarray(sparse), ratio=settings.ratio, method=m, domain=settings.interpolation_domain, spec=spec)
                    preds[m] = np.asarray(out)
                    times[m].append((time.perf_counter() - t0, nb))
                elif m == "ours":
                    for steps in settings.steps:
                        t0 = time.perf_counter()
                        samples = sample_ours(
                            params, _pad(gt, b), _pad(indices, b), steps, ratio=settings.ratio, seed=settings.seed,
                            num_samples=settings.samples,
                        )[:nb]  # fmt: skip
                        dt = time.perf_counter() - t0
                        name = f"ours@{steps}"
                        preds[name] = samples[:, 0]
                        times[name].append((dt, nb))
                        if settings.samples > 1:
                            k = settings.samples
                            summary = sampling.summarize_samples(np.moveaxis(samples, 1, 0), spec)
                            mean = np.asarray(summary["mean"])
                            std = np.asarray(summary["depth_std_m"])
                            preds[f"{name}/mean{k}"] = mean
                            stds[f"{name}/mean{k}"] = std
                            times[f"{name}/mean{k}"].append((dt, nb))
                            if settings.filter_std is not None:
                                filtered, dropped = sampling.filter_uncertain(
                                    mean, std, max_std_m=None, max_relative_std=settings.filter_std, spec=spec
                                )
                                fname = f"{name}/mean{k}/filtered"
                                preds[fname] = np.asarray(filtered)
                                drops[fname] = np.asarray(dropped) & generated
                                stds[fname] = std
                                times[fname].append((dt, nb))
                else:
                    t0 = time.perf_counter()
                    preds["r2dm"] = sample_r2dm(
                        r2dm_params, _pad(gt, b), _pad(indices, b), ratio=settings.ratio, seed=settings.seed,
                        steps=settings.repaint_steps, resamples=settings.resamples, jump=settings.jump,
                    )[:nb]  # fmt: skip
                    times["r2dm"].append((time.perf_counter() - t0, nb))

            for name, _ in entries:
                pred = preds[name]
                pred_labels = metrics.segment_labels(segmenter, pred, spec) if segmenter is not None else None
                states[name] = entry_update(
                    states[name], pred, gt, generated, spec, geometry=geometry, settings=settings,
                    dropped=drops.get(name), pred_labels=pred_labels, gt_seg_labels=gt_seg,
                    gt_labels=gt_labels, has_labels=has_labels,
                )  # fmt: skip
            for j in range(nb):
                if len(examples) >= settings.example_scans:
                    break
                examples.append({
                    "index": int(indices[j]),
                    "name": _describe(source, batch[j][0], elements[j]),
                    "gt": gt[j],
                    "input": projection.keep_rows(gt[j], settings.ratio),
                    "preds": {k: v[j] for k, v in preds.items()},
                    "depth_std_m": {k: v[j] for k, v in stds.items()},
                })  # fmt: skip
            evaluated += nb
            bar.update(nb)
    finally:
        bar.close()
    if evaluated == 0:
        raise ValueError(f"{_WHERE}: none of the {n} scans could be used ({len(skipped)} bad)")
    if skipped:
        log(f"left out {len(skipped)} bad scan(s) of {n}: indices {skipped[:10]}{' ...' if len(skipped) > 10 else ''}")
    if scans_with_labels and segmenter is None:
        log(f"{scans_with_labels} scan(s) carry ground-truth labels, but IoU needs a segmenter for the predictions "
            "(--segmenter module:function); IoU left out")  # fmt: skip

    methods_out = {}
    for name, info in entries:
        res = entry_result(states[name])
        info = dict(info)
        info["seconds_per_scan"] = _seconds_per_scan(times[name])
        if name in drops or states[name]["dropped"][1]:
            d, total = states[name]["dropped"]
            info["dropped_fraction"] = d / total if total else float("nan")
        res["info"] = info
        methods_out[name] = res
    meta = {
        "source": source_description or repr(source),
        "num_scans": evaluated,
        "skipped_scans": len(skipped),
        "scans_with_labels": scans_with_labels,
        "image": dataclasses.asdict(spec),
        "settings": dataclasses.asdict(settings),
        "segmenter": _callable_name(segmenter),
        "protocols": {
            "seed": "authors' code: every pixel of the image (known rows and invalid pixels included), "
                    "per-scan mean then mean over scans; point metrics on the whole clouds",
            "masked": "paper's text: generated pixels whose ground truth is valid; point metrics on "
                      "the generated rows' points",
        },
        "models": {
            k: {"config": p.config.name, "image": f"{p.config.image.height}x{p.config.image.width}"}
            for k, p in (("ours", params), ("r2dm", r2dm_params)) if p is not None
        },
        "wall_seconds": time.perf_counter() - t_start,
    }  # fmt: skip
    return EvalOutput(results={"meta": meta, "methods": methods_out}, examples=examples)


def _callable_name(fn) -> Optional[str]:
    if fn is None:
        return None
    base = getattr(fn, "func", fn)  # functools.partial
    name = getattr(base, "__qualname__", None) or repr(base)
    module = getattr(base, "__module__", None)
    return f"{module}:{name}" if module else name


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


# --------------------------------------------------------------------------------------------
# Output
# --------------------------------------------------------------------------------------------


def to_jsonable(obj):
    """Nested dicts / lists / numpy values -> JSON-safe python (NaN and inf -> None)."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    return obj


# (column title, metric key, lower is better, format)
_COLUMNS = (
    ("Depth MAE [m] ↓", "depth_mae_m", True, "{:.3f}"),
    ("Depth RMSE [m] ↓", "depth_rmse_m", True, "{:.3f}"),
    ("Refl. MAE ↓", "reflectance_mae", True, "{:.4f}"),
    ("Refl. RMSE ↓", "reflectance_rmse", True, "{:.4f}"),
    ("Chamfer [m] ↓", "chamfer_mean_m", True, "{:.3f}"),
    ("CD-TULIP [m²] ↓", "chamfer_tulip_m2", True, "{:.3f}"),
    ("Voxel F1 ↑", "voxel_tulip_f1", False, "{:.3f}"),
    ("IoU % ↑", "miou_pct", False, "{:.2f}"),
    ("IoU % (labels) ↑", "miou_gt_labels_pct", False, "{:.2f}"),
)

_PROTOCOL_TEXT = {
    "seed": "protocol `seed` (the authors' code): every pixel of the image — known rows and invalid pixels "
            "included — per-scan mean, then mean over scans; point metrics on the whole back-projected clouds",
    "masked": "protocol `masked` (the paper's text): only generated pixels whose ground truth is valid; "
              "point metrics on the points of the generated rows",
}  # fmt: skip


def _method_label(name: str, info: Mapping) -> str:
    if info.get("method") in INTERPOLATION_METHODS:
        return {"nearest": "Nearest-neighbor", "bilinear": "Bilinear", "bicubic": "Bicubic", "fill": "Validity-aware linear"}[info["method"]]
    if info.get("method") == "r2dm":
        return "R2DM (RePaint)"
    label = "Ours"
    if info.get("summary") == "mean":
        label += f" (mean of {info['samples']})"
    elif info.get("summary") == "mean, filtered":
        label += f" (mean of {info['samples']}, std filter {info['filter_std']:g})"
    return label


def results_to_markdown(results: Mapping) -> str:
    """Markdown tables in the layout of the paper's Table II, one per protocol."""
    meta = results.get("meta", {})
    methods = results["methods"]
    lines = []
    img = meta.get("image", {})
    st = meta.get("settings", {})
    lines.append(f"# {st.get('ratio', '?')}× upsampling — {meta.get('num_scans', '?')} scans")
    lines.append("")
    lines.append(f"Source: {meta.get('source', '?')}; image {img.get('height', '?')}×{img.get('width', '?')}; "
                 f"seed {st.get('seed', '?')}; interpolation domain `{st.get('interpolation_domain', '?')}`.")  # fmt: skip
    if meta.get("segmenter"):
        lines.append(f"IoU: segmenter `{meta['segmenter']}` on prediction vs on ground truth (the paper's protocol); "
                     "“IoU % (labels)” scores it against the dataset's labels.")  # fmt: skip
    lines.append("Point metrics: Chamfer = mean NN distance both ways (m); CD-TULIP = TULIP's sum of mean squared "
                 f"NN distances (m²); voxel F1 on TULIP's min-anchored {st.get('voxel_size', 0.1):g} m grid.")  # fmt: skip
    for protocol in metrics.PROTOCOLS:
        cols = [c for c in _COLUMNS if any(c[1] in methods[m].get(protocol, {}) for m in methods)]
        show_drop = any("dropped_fraction" in methods[m].get("info", {}) for m in methods)
        lines += ["", f"## Protocol `{protocol}`", "", _PROTOCOL_TEXT[protocol] + ".", ""]
        header = ["Group", "Method", "Steps", "NFE"] + [c[0] for c in cols] + (["Dropped %"] if show_drop else [])
        lines.append("| " + " | ".join(header) + " |")
        lines.append("|" + "|".join([":--", ":--", "--:", "--:"] + ["--:"] * (len(cols) + show_drop)) + "|")
        best = {}
        for _, key, lower, _ in cols:
            vals = [methods[m][protocol].get(key) for m in methods]
            vals = [v for v in vals if isinstance(v, (int, float)) and v is not None and math.isfinite(v)]
            if vals:
                best[key] = min(vals) if lower else max(vals)
        for name, entry in methods.items():
            info = entry.get("info", {})
            group = "I" if info.get("group") == "interpolation" else "III"
            steps = info.get("steps", "–")
            if info.get("method") == "r2dm":
                steps = f"{info['steps']}×{info['resamples']}"
            row = [group, _method_label(name, info), str(steps), str(info.get("nfe", "–"))]
            for _, key, _, fmt in cols:
                v = entry[protocol].get(key)
                if v is None or not isinstance(v, (int, float)) or not math.isfinite(v):
                    row.append("–")
                    continue
                s = fmt.format(v)
                row.append(f"**{s}**" if key in best and v == best[key] else s)
            if show_drop:
                frac = info.get("dropped_fraction")
                row.append(f"{100 * frac:.1f}" if isinstance(frac, float) and math.isfinite(frac) else "–")
            lines.append("| " + " | ".join(row) + " |")
    lines += [
        "",
        "Group I: row interpolation of the range image; group III: diffusion models (the paper's group II, "
        "supervised ILN / LiDAR-SR, is not implemented). NFE: network evaluations per scan. Best value per column in bold.",
        "",
    ]
    return "\n".join(lines)


def write_results(output: EvalOutput, out_dir) -> dict:
    """Write ``results.json`` and ``results.md`` into `out_dir` (created); returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "results.json"
    md_path = out / "results.md"
    json_path.write_text(json.dumps(to_jsonable(output.results), indent=2) + "\n")
    md_path.write_text(results_to_markdown(output.results))
    return {"json": json_path, "markdown": md_path}

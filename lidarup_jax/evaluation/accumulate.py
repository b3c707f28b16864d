"""Result entries' accumulators: every metric of one entry, batch after batch, both protocols.

An accumulator is a plain dict (`entry_init`); `entry_update` returns a new one with a batch
added, `entry_result` turns it into ``{"seed": {metric: value}, "masked": {...}}``.

* ``seed`` — the authors' code: image errors over every pixel of the image (known rows and
  invalid pixels included), per scan then over scans; point metrics on the whole back-projected
  clouds; IoU over every pixel.
* ``masked`` — the paper's text: image errors over generated pixels whose ground truth is valid;
  point metrics on the points of the generated rows only (each cloud keeps its own valid
  pixels there, so phantom points still count); IoU over generated pixels with valid GT.

Pixels dropped by the uncertainty filter do not count under ``masked`` (image errors and IoU);
under ``seed`` they count as invalid predictions (depth 0 m), as every pixel does there. Keys:
``depth_mae_m``, ``depth_rmse_m``, ``reflectance_mae``, ``reflectance_rmse`` (per-scan
reduction, as the authors) and the same with ``_pooled``; ``num_scans``, ``num_pixels``; point
metrics (`metrics.point_set_metrics`, mean over scans); with a segmenter ``miou_pct``,
``miou_present_pct``, ``iou_per_class``, and with dataset labels the same with ``_gt_labels``.
"""

from __future__ import annotations

import numpy as np

from lidarup_jax.evaluation import metrics
from lidarup_jax.evaluation.settings import EvalSettings
from lidarup_jax.geometry import projection
from lidarup_jax.model.config import ImageSpec

__all__ = ["NUM_CLASSES", "entry_init", "scan_point_metrics", "entry_update", "entry_result"]

NUM_CLASSES = len(metrics.SEMANTICKITTI_CLASSES)


def entry_init(*, segmenter: bool = False) -> dict:
    """Empty accumulator of one result entry (image errors, point metrics, IoU, dropped pixels)."""
    state = {
        "errors": {p: metrics.image_errors_init(p) for p in metrics.PROTOCOLS},
        "points": {p: () for p in metrics.PROTOCOLS},
        "dropped": (0, 0),
        "seconds": 0.0,
    }
    if segmenter:
        state["iou"] = {p: metrics.iou_init(NUM_CLASSES, protocol=p) for p in metrics.PROTOCOLS}
        state["iou_gt"] = {p: metrics.iou_init(NUM_CLASSES, protocol=p, label_source="gt_labels") for p in metrics.PROTOCOLS}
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


def _iou_update(state: dict, pred_labels, gt_seg_labels, gt, counted, spec, gt_labels, has_labels) -> dict:
    """The IoU parts of `entry_update`: against the segmenter's GT labels, and the dataset's."""
    gt_valid = np.asarray(metrics.denormalize_r2dm(gt, spec)[0]) > 0
    masked_valid = counted & gt_valid
    # seed counts every pixel: a dropped pixel is an invalid prediction there (label 0)
    new = {
        "iou": {
            "seed": metrics.iou_update(state["iou"]["seed"], pred_labels, gt_seg_labels, None),
            "masked": metrics.iou_update(state["iou"]["masked"], pred_labels, gt_seg_labels, masked_valid),
        }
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
        new.update(_iou_update(state, pred_labels, gt_seg_labels, gt, counted, spec, gt_labels, has_labels))
    return new


def _image_error_results(errors: dict) -> dict:
    """Per-scan and pooled image errors of one protocol (pooled keys get ``_pooled``)."""
    d = {}
    label = errors["protocol"]
    for red, suffix in (("per_scan", ""), ("pooled", "_pooled")):
        res = metrics.image_errors_result(errors, red)
        prefix = label if red == "per_scan" else f"{label}+pooled"
        for k, v in res.items():
            name = k[len(prefix) + 1:]
            if red == "pooled" and name in ("num_scans", "num_pixels"):
                continue
            d[name + suffix] = int(v) if name in ("num_scans", "num_pixels") else v
    return d


def _iou_results(state: dict, protocol: str) -> dict:
    d = {}
    for key, suffix in (("iou", ""), ("iou_gt", "_gt_labels")):
        conf = state[key][protocol]["confusion"]
        if key == "iou_gt" and conf.sum() == 0:
            continue
        for k, v in metrics.iou_result(state[key][protocol]).items():
            name = k.split("/", 1)[1]
            if name in ("miou_pct", "miou_present_pct"):
                d[name.replace("_pct", suffix + "_pct")] = v
            elif name == "iou_per_class":
                d[f"iou_per_class{suffix}"] = [float(x) for x in v]
    return d


def entry_result(state: dict) -> dict:
    """``{"seed": {metric: value}, "masked": {...}}`` of everything accumulated (python floats)."""
    out = {}
    for p in metrics.PROTOCOLS:
        d = _image_error_results(state["errors"][p])
        d.update(metrics.mean_over_scans(state["points"][p]))
        if "iou" in state:
            d.update(_iou_results(state, p))
        out[p] = d
    return out

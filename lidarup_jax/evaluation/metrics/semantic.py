"""Semantic IoU with a pluggable segmenter, and the SemanticKITTI label map.

A segmenter is ``segmenter(img (B,H,W,2) normalised) -> labels (B,H,W) int`` (e.g. RangeNet++
wrapped to build its own input). IoU is accumulated as a confusion matrix over a whole set (the
paper's TP/FP/FN accumulation, mean over all 20 SemanticKITTI classes including "unlabeled"),
either against the segmenter's labels of the ground-truth image (the paper's protocol) or
against the dataset's own labels (`map_semantickitti_labels`). Keys name the protocol, e.g.
``"seed/miou_pct"``, ``"masked+gt_labels/miou_pct"``.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from lidarup_jax.checks import positive_int
from lidarup_jax.evaluation.metrics.image import check_images, check_protocol, denormalize_r2dm
from lidarup_jax.model.config import ImageSpec

__all__ = [
    "SEMANTICKITTI_CLASSES",
    "semantickitti_learning_map",
    "semantickitti_lut",
    "map_semantickitti_labels",
    "segment_labels",
    "iou_init",
    "iou_update",
    "iou_result",
    "semantic_iou_update",
]


SEMANTICKITTI_CLASSES = (
    "unlabeled", "car", "bicycle", "motorcycle", "truck", "other-vehicle", "person", "bicyclist",
    "motorcyclist", "road", "parking", "sidewalk", "other-ground", "building", "fence",
    "vegetation", "trunk", "terrain", "pole", "traffic-sign",
)  # fmt: skip

# SemanticKITTI raw label id -> train id (0..19), from the dataset's label definitions.
# Raw ids not listed (2-9, 12, ...) are not used by the dataset and map to 0 ("unlabeled").
semantickitti_learning_map: dict[int, int] = {
    0: 0,  # unlabeled
    1: 0,  # outlier -> unlabeled
    10: 1,  # car
    11: 2,  # bicycle
    13: 5,  # bus -> other-vehicle
    15: 3,  # motorcycle
    16: 5,  # on-rails -> other-vehicle
    18: 4,  # truck
    20: 5,  # other-vehicle
    30: 6,  # person
    31: 7,  # bicyclist
    32: 8,  # motorcyclist
    40: 9,  # road
    44: 10,  # parking
    48: 11,  # sidewalk
    49: 12,  # other-ground
    50: 13,  # building
    51: 14,  # fence
    52: 0,  # other-structure -> unlabeled
    60: 9,  # lane-marking -> road
    70: 15,  # vegetation
    71: 16,  # trunk
    72: 17,  # terrain
    80: 18,  # pole
    81: 19,  # traffic-sign
    99: 0,  # other-object -> unlabeled
    252: 1,  # moving-car -> car
    253: 7,  # moving-bicyclist -> bicyclist
    254: 6,  # moving-person -> person
    255: 8,  # moving-motorcyclist -> motorcyclist
    256: 5,  # moving-on-rails -> other-vehicle
    257: 5,  # moving-bus -> other-vehicle
    258: 4,  # moving-truck -> truck
    259: 5,  # moving-other-vehicle -> other-vehicle
}


def semantickitti_lut() -> np.ndarray:
    """(260,) int32 look-up table raw id -> train id (unlisted ids -> 0)."""
    lut = np.zeros(260, np.int32)
    for raw, train in semantickitti_learning_map.items():
        lut[raw] = train
    return lut


def map_semantickitti_labels(raw) -> np.ndarray:
    """SemanticKITTI ``.label`` values (uint32: semantic id in the low 16 bits, instance id in the
    high 16) -> train ids 0..19 (int32). Semantic ids above 259 raise a ValueError."""
    sem = np.asarray(raw).astype(np.uint32) & 0xFFFF
    if sem.size and sem.max() > 259:
        raise ValueError(f"map_semantickitti_labels: SemanticKITTI semantic id {int(sem.max())} is outside 0..259")
    return semantickitti_lut()[sem]


def segment_labels(segmenter: Callable, img, spec: ImageSpec = ImageSpec()) -> np.ndarray:
    """Run a segmenter on normalised images; pixels without a valid depth get label 0.

    As the authors' code: labels = argmax(logits) * (depth > 0), with depth from
    `denormalize_r2dm` (so invalid pixels are "unlabeled" whatever the segmenter says).

    Args:
      segmenter: ``segmenter(img (B,H,W,2) normalised) -> labels (B,H,W)`` integer class ids
        (e.g. RangeNet++ wrapped to build its own [depth, xyz, reflectance] input).
      img: (B, H, W, 2) normalised.
    Returns: (B, H, W) int32 numpy labels.
    """
    img = np.asarray(img, np.float32)
    labels = np.asarray(segmenter(img))
    if labels.shape != img.shape[:3]:
        raise ValueError(f"segment_labels: segmenter returned shape {labels.shape}, expected {img.shape[:3]}")
    if not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"segment_labels: segmenter must return integer labels, got dtype {labels.dtype}")
    depth, _ = denormalize_r2dm(img, spec)
    return np.where(np.asarray(depth) > 0, labels, 0).astype(np.int32)


def iou_init(num_classes: int = 20, *, protocol: str = "seed", label_source: str = "segmenter") -> dict:
    """Empty IoU accumulator: a (C, C) int64 confusion matrix, rows = ground truth, cols = pred.

    protocol / label_source only name the output keys (``"seed/miou_pct"``,
    ``"masked+gt_labels/miou_pct"``); which pixels count is decided by what `iou_update` gets.
    """
    check_protocol(protocol, where="iou_init")
    if label_source not in ("segmenter", "gt_labels"):
        raise ValueError(f"iou_init: label_source must be 'segmenter' or 'gt_labels', got {label_source!r}")
    positive_int(num_classes, "num_classes", where="iou_init")
    return {
        "confusion": np.zeros((num_classes, num_classes), np.int64),
        "protocol": protocol,
        "label_source": label_source,
    }


def iou_update(state: dict, pred_labels, gt_labels, valid=None) -> dict:
    """New accumulator with one batch's pixels added (pure: `state` is not modified).

    Args:
      pred_labels, gt_labels: (B, H, W) integer class ids in [0, C).
      valid: optional (B, H, W) bool, pixels to count (None = every pixel).
    """
    conf = state["confusion"]
    c = conf.shape[0]
    pred = np.asarray(pred_labels)
    gt = np.asarray(gt_labels)
    if pred.shape != gt.shape:
        raise ValueError(f"iou_update: label shapes differ: pred {pred.shape} vs gt {gt.shape}")
    if valid is not None:
        valid = np.asarray(valid, bool)
        if valid.shape != pred.shape:
            raise ValueError(f"iou_update: valid mask shape {valid.shape} differs from labels {pred.shape}")
        pred, gt = pred[valid], gt[valid]
    pred = pred.ravel().astype(np.int64)
    gt = gt.ravel().astype(np.int64)
    for name, lab in (("pred", pred), ("gt", gt)):
        if lab.size and (lab.min() < 0 or lab.max() >= c):
            raise ValueError(f"iou_update: {name} labels must lie in [0, {c}), got [{lab.min()}, {lab.max()}]")
    counts = np.bincount(gt * c + pred, minlength=c * c).reshape(c, c)
    return {**state, "confusion": conf + counts}


def iou_result(state: dict) -> dict:
    """IoU per class = TP / (TP + FP + FN) over everything accumulated (the paper's form).

    Returns (prefix = protocol, with ``+gt_labels`` when scored against dataset labels):
      ``<prefix>/miou_pct`` — 100 × mean IoU over **all** C classes, class 0 "unlabeled"
        included and a class never seen (union 0) counting as IoU 0: the authors' code.
      ``<prefix>/miou_present_pct`` — mean over classes with a non-empty union.
      ``<prefix>/iou_per_class`` (C,) float64, ``tp`` / ``fp`` / ``fn`` (C,) int64.
    """
    conf = state["confusion"]
    tp = np.diag(conf).astype(np.int64)
    fp = conf.sum(axis=0) - tp
    fn = conf.sum(axis=1) - tp
    union = tp + fp + fn
    iou = np.where(union > 0, tp / np.maximum(union, 1), 0.0)
    present = union > 0
    prefix = state["protocol"] + ("" if state["label_source"] == "segmenter" else "+gt_labels")
    return {
        f"{prefix}/miou_pct": float(100.0 * iou.mean()),
        f"{prefix}/miou_present_pct": float(100.0 * iou[present].mean()) if present.any() else float("nan"),
        f"{prefix}/iou_per_class": iou,
        f"{prefix}/tp": tp,
        f"{prefix}/fp": fp,
        f"{prefix}/fn": fn,
    }


def semantic_iou_update(
    state: dict,
    segmenter: Callable,
    pred,
    gt,
    mask=None,
    spec: ImageSpec = ImageSpec(),
    *,
    gt_labels=None,
) -> dict:
    """Segment a batch and add it to an IoU accumulator, following ``state["protocol"]``.

    * label source ``"segmenter"`` (the paper's protocol): the segmenter labels both the
      prediction *and* the ground-truth image, and the GT image's labels are the reference —
      so the score measures agreement with the segmenter on real data, not accuracy.
    * label source ``"gt_labels"``: `gt_labels` (B, H, W) train ids (e.g. SemanticKITTI labels
      projected into the range image and mapped with `map_semantickitti_labels`) are the
      reference; GT pixels without a valid depth are set to 0 as for segmenter labels.

    Pixels counted: ``seed`` — every pixel (invalid pixels are class 0 on the side that is
    invalid); ``masked`` — mask == 1 and valid GT depth.

    Args: pred, gt (B, H, W, 2) normalised; mask (B, H, W) needed for ``masked``.
    """
    protocol = state["protocol"]
    pred = np.asarray(pred, np.float32)
    gt = np.asarray(gt, np.float32)
    check_images(pred, gt, mask, spec, protocol, where="semantic_iou_update")
    pred_lab = segment_labels(segmenter, pred, spec)
    gt_depth = np.asarray(denormalize_r2dm(gt, spec)[0])
    if state["label_source"] == "gt_labels":
        if gt_labels is None:
            raise ValueError("semantic_iou_update: this accumulator scores against dataset labels; pass gt_labels (B,H,W)")
        gt_lab = np.asarray(gt_labels)
        if gt_lab.shape != pred.shape[:3]:
            raise ValueError(f"semantic_iou_update: gt_labels must have shape {pred.shape[:3]}, got {gt_lab.shape}")
        gt_lab = np.where(gt_depth > 0, gt_lab, 0)
    else:
        if gt_labels is not None:
            raise ValueError("semantic_iou_update: gt_labels given to a segmenter-labelled accumulator (use label_source='gt_labels')")
        gt_lab = segment_labels(segmenter, gt, spec)
    valid = None
    if protocol == "masked":
        valid = (np.asarray(mask, np.float32) > 0.5) & (gt_depth > 0)
    return iou_update(state, pred_lab, gt_lab, valid)

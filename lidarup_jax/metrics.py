"""Evaluation metrics for range-image upsampling, each under a named protocol.

Three families:

1. **Image errors** (depth MAE / RMSE in metres, reflectance MAE / RMSE) — pure `jax.numpy`,
   batched, jittable (`protocol`, `reduction` and `spec` are static). Two protocols:

   * ``"seed"`` — what the authors' evaluation code does (``evaluate_inpaint.py`` of the paper's
     public fork of R2DM). Both images are de-normalised with R2DM's ``revert_depth``
     (`denormalize_r2dm`): depth = (d_max + 1)^((v + 1) / 2) − 1, then *zeroed* wherever it is not
     strictly inside (min_depth, max_depth); reflectance = (v + 1) / 2 with no masking. An invalid
     pixel (normalised −1 in both channels) therefore becomes depth 81^0 − 1 = 0 m and
     reflectance 0, and a prediction below min_depth (or at/above max_depth) also becomes 0 m.
     The error is then averaged over **every pixel of the image** — known rows (error 0 there,
     since the known rows are copied) and invalid pixels (0 vs 0, or 0 vs a depth where one side
     is invalid) included — per scan, then over scans.
   * ``"masked"`` — the paper's text ("each metric is only calculated for the generated area
     decided by the mask"): only pixels with mask == 1 (generated) *and* a valid ground truth
     (de-normalised GT depth > 0) count. The prediction is de-normalised exactly as in ``seed``
     (so a prediction the model leaves invalid counts as 0 m against a valid GT depth); only the
     set of pixels differs between the two protocols.

   Averaging (``reduction``): ``"per_scan"`` (default, as the authors' code) takes each scan's
   mean over its counted pixels (RMSE: root of the scan's mean squared error), then the mean
   over scans; a scan with no counted pixel is left out of the mean. ``"pooled"`` sums errors over
   all counted pixels of all scans and divides once (RMSE = root of the pooled mean square).
   Under ``seed`` every scan has H·W pixels, so per-scan and pooled MAE agree; RMSE does not.

2. **Point-set metrics** on back-projected clouds (numpy; nearest neighbours with
   `scipy.spatial.cKDTree` — scipy is a dependency of jax itself, so it is always present):
   Chamfer distance in two named forms, voxel IoU / precision / recall / F1 on two named grids,
   F-score at a distance threshold.

3. **Semantic IoU** with a pluggable segmenter (``segmenter(img (B,H,W,2) normalised) -> labels
   (B,H,W) int``, e.g. RangeNet++), accumulated as a confusion matrix over a whole set (the
   paper's TP/FP/FN accumulation, mean over all 20 SemanticKITTI classes including
   "unlabeled"), or scored against real ground-truth labels (SemanticKITTI learning map here).

Output dictionaries name the protocol in every key, e.g. ``"seed/depth_mae_m"``,
``"masked+pooled/depth_rmse_m"``, ``"seed/miou_pct"``.
"""

from __future__ import annotations

from typing import Callable, Mapping

import jax.numpy as jnp
import numpy as np

from lidarup_jax.config import ImageSpec

__all__ = [
    "PROTOCOLS",
    "REDUCTIONS",
    "denormalize_r2dm",
    "per_scan_image_errors",
    "image_errors",
    "image_errors_init",
    "image_errors_update",
    "image_errors_result",
    "nearest_distances",
    "chamfer_distances",
    "voxel_scores",
    "fscore",
    "point_set_metrics",
    "point_metrics_from_images",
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

PROTOCOLS = ("seed", "masked")
REDUCTIONS = ("per_scan", "pooled")
_WHERE = "lidarup_jax/metrics.py"


def _check_protocol(protocol: str, reduction: str = "per_scan") -> None:
    if protocol not in PROTOCOLS:
        raise ValueError(f"{_WHERE}: unknown protocol {protocol!r}; known: {PROTOCOLS}")
    if reduction not in REDUCTIONS:
        raise ValueError(f"{_WHERE}: unknown reduction {reduction!r}; known: {REDUCTIONS}")


def _label(protocol: str, reduction: str) -> str:
    return protocol if reduction == "per_scan" else f"{protocol}+pooled"


def _check_images(pred, gt, mask, spec: ImageSpec, protocol: str):
    if pred.ndim != 4 or pred.shape[-1] != 2:
        raise ValueError(f"{_WHERE}: pred must have shape (B,H,W,2), got {pred.shape}")
    if gt.shape != pred.shape:
        raise ValueError(f"{_WHERE}: gt shape {gt.shape} differs from pred shape {pred.shape}")
    if pred.shape[1:3] != (spec.height, spec.width):
        raise ValueError(
            f"{_WHERE}: images are {pred.shape[1]}x{pred.shape[2]} but the ImageSpec is {spec.height}x{spec.width}"
        )
    if protocol == "masked" and mask is None:
        raise ValueError(f"{_WHERE}: protocol 'masked' needs the mask (B,H,W), 1 = generated pixel")
    if mask is not None and tuple(mask.shape) != tuple(pred.shape[:3]):
        raise ValueError(f"{_WHERE}: mask must have shape {tuple(pred.shape[:3])}, got {tuple(mask.shape)}")


# --------------------------------------------------------------------------------------------
# De-normalisation as the authors' evaluation does it
# --------------------------------------------------------------------------------------------


def denormalize_r2dm(img, spec: ImageSpec = ImageSpec()):
    """Normalised image -> (depth metres, reflectance), exactly as R2DM's ``revert_depth``.

    depth = (max_depth + 1)^((v_d + 1) / 2) − 1, set to 0 unless min_depth < depth < max_depth
    (strict, as R2DM's ``get_mask``); reflectance = (v_r + 1) / 2, not masked. The invalid
    marker −1 thus gives depth 0 m and reflectance 0. Because the bounds are strict, a pixel at
    exactly min_depth or max_depth (e.g. a prediction clamped to +1) may also become 0 m
    depending on float rounding — faithful to the seed code.

    Args:
      img: (..., H, W, 2) normalised image in [−1, 1] (numpy or jax).
      spec: the ImageSpec (min_depth, max_depth).
    Returns:
      depth (..., H, W) float32 metres (0 = invalid), reflectance (..., H, W) float32.
    """
    img = jnp.asarray(img, jnp.float32)
    v = (img[..., 0] + 1.0) * 0.5
    depth = jnp.power(jnp.float32(spec.max_depth + 1.0), v) - 1.0
    inside = (depth > spec.min_depth) & (depth < spec.max_depth)
    depth = jnp.where(inside, depth, 0.0)
    reflectance = (img[..., 1] + 1.0) * 0.5
    return depth, reflectance


# --------------------------------------------------------------------------------------------
# Image errors
# --------------------------------------------------------------------------------------------


def per_scan_image_errors(pred, gt, mask=None, spec: ImageSpec = ImageSpec(), *, protocol: str = "seed"):
    """Per-scan error sums under a protocol (jittable; `spec`, `protocol` static).

    Args:
      pred, gt: (B, H, W, 2) normalised images in [−1, 1] (depth, reflectance channels).
      mask: (B, H, W), 1 on generated pixels, 0 on known ones; required for ``"masked"``,
        ignored by ``"seed"``.
      spec: ImageSpec of the images.
      protocol: ``"seed"`` or ``"masked"`` (see the module docstring).
    Returns:
      dict of (B,) float32 arrays: ``count`` (pixels counted), ``depth_abs`` / ``depth_sq``
      (sums of |error| and error² in m and m²), ``reflectance_abs`` / ``reflectance_sq``.
    """
    _check_protocol(protocol)
    pred = jnp.asarray(pred, jnp.float32)
    gt = jnp.asarray(gt, jnp.float32)
    _check_images(pred, gt, mask, spec, protocol)
    d_pred, r_pred = denormalize_r2dm(pred, spec)
    d_gt, r_gt = denormalize_r2dm(gt, spec)
    if protocol == "seed":
        weight = jnp.ones(d_gt.shape, jnp.float32)
    else:
        generated = jnp.asarray(mask).astype(jnp.float32) > 0.5
        weight = (generated & (d_gt > 0.0)).astype(jnp.float32)
    dd = d_pred - d_gt
    dr = r_pred - r_gt
    axes = (1, 2)
    return {
        "count": weight.sum(axes),
        "depth_abs": (weight * jnp.abs(dd)).sum(axes),
        "depth_sq": (weight * dd * dd).sum(axes),
        "reflectance_abs": (weight * jnp.abs(dr)).sum(axes),
        "reflectance_sq": (weight * dr * dr).sum(axes),
    }


def _reduce(sums: Mapping, reduction: str, xp):
    count = sums["count"]
    if reduction == "pooled":
        n = count.sum()
        safe = xp.where(n > 0, n, 1.0)
        nan = xp.where(n > 0, 0.0, xp.nan)
        return {
            "depth_mae_m": sums["depth_abs"].sum() / safe + nan,
            "depth_rmse_m": xp.sqrt(sums["depth_sq"].sum() / safe) + nan,
            "reflectance_mae": sums["reflectance_abs"].sum() / safe + nan,
            "reflectance_rmse": xp.sqrt(sums["reflectance_sq"].sum() / safe) + nan,
            "num_scans": (count > 0).sum(),
            "num_pixels": n,
        }
    has = count > 0
    safe = xp.where(has, count, 1.0)
    n_scans = has.sum()
    denom = xp.where(n_scans > 0, n_scans, 1)
    nan = xp.where(n_scans > 0, 0.0, xp.nan)

    def mean_over_scans(per_scan):
        return xp.where(has, per_scan, 0.0).sum() / denom + nan

    return {
        "depth_mae_m": mean_over_scans(sums["depth_abs"] / safe),
        "depth_rmse_m": mean_over_scans(xp.sqrt(sums["depth_sq"] / safe)),
        "reflectance_mae": mean_over_scans(sums["reflectance_abs"] / safe),
        "reflectance_rmse": mean_over_scans(xp.sqrt(sums["reflectance_sq"] / safe)),
        "num_scans": n_scans,
        "num_pixels": count.sum(),
    }


def image_errors(
    pred,
    gt,
    mask=None,
    spec: ImageSpec = ImageSpec(),
    *,
    protocol: str = "seed",
    reduction: str = "per_scan",
) -> dict:
    """Depth MAE / RMSE (metres) and reflectance MAE / RMSE of one batch, under a protocol.

    Args:
      pred, gt: (B, H, W, 2) normalised images in [−1, 1].
      mask: (B, H, W), 1 = generated pixel; required for ``protocol="masked"``.
      spec: ImageSpec.
      protocol: ``"seed"`` (authors' code: all pixels) or ``"masked"`` (paper's text: generated
        pixels with valid ground truth).
      reduction: ``"per_scan"`` (mean per scan, then over scans) or ``"pooled"``.
    Returns:
      dict with keys ``"<label>/depth_mae_m"``, ``"<label>/depth_rmse_m"``,
      ``"<label>/reflectance_mae"``, ``"<label>/reflectance_rmse"``, ``"<label>/num_scans"``,
      ``"<label>/num_pixels"`` where label is the protocol, with ``+pooled`` appended for the
      pooled reduction. Values are jax scalars (NaN when nothing was counted).
      For a whole data set use the accumulator (`image_errors_init` / `_update` / `_result`).
    """
    _check_protocol(protocol, reduction)
    sums = per_scan_image_errors(pred, gt, mask, spec, protocol=protocol)
    label = _label(protocol, reduction)
    return {f"{label}/{k}": v for k, v in _reduce(sums, reduction, jnp).items()}


def image_errors_init(protocol: str = "seed") -> dict:
    """Empty accumulator for `image_errors_update` (host-side numpy float64 state)."""
    _check_protocol(protocol)
    state = {"protocol": protocol}
    for k in ("count", "depth_abs", "depth_sq", "reflectance_abs", "reflectance_sq"):
        state[k] = np.zeros((0,), np.float64)
    return state


def image_errors_update(state: dict, pred, gt, mask=None, spec: ImageSpec = ImageSpec()) -> dict:
    """Return a new accumulator with one batch's per-scan sums appended (pure: `state` unchanged).

    The per-scan sums (a few floats per scan) are kept so that both reductions can be chosen at
    `image_errors_result` time.
    """
    sums = per_scan_image_errors(pred, gt, mask, spec, protocol=state["protocol"])
    new = {"protocol": state["protocol"]}
    for k, v in sums.items():
        new[k] = np.concatenate([state[k], np.asarray(v, np.float64)])
    return new


def image_errors_result(state: dict, reduction: str = "per_scan") -> dict:
    """Metrics over everything accumulated; same keys as `image_errors` (python floats)."""
    _check_protocol(state["protocol"], reduction)
    label = _label(state["protocol"], reduction)
    with np.errstate(invalid="ignore"):
        out = _reduce({k: v for k, v in state.items() if k != "protocol"}, reduction, np)
    return {f"{label}/{k}": float(v) for k, v in out.items()}


# --------------------------------------------------------------------------------------------
# Point-set metrics
# --------------------------------------------------------------------------------------------


def _points(p, name: str) -> np.ndarray:
    p = np.asarray(p)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"{_WHERE}: {name} must be an (N, >=3) point array, got shape {p.shape}")
    p = np.asarray(p[:, :3], np.float64)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{_WHERE}: {name} has non-finite coordinates")
    return p


def nearest_distances(query, reference, *, workers: int = 1) -> np.ndarray:
    """Euclidean distance from each query point to its nearest reference point.

    Uses `scipy.spatial.cKDTree` (build O(M log M), query O(N log M); ~0.1 s for two 100k-point
    clouds on one core). Args: query (N, >=3), reference (M, >=3) in metres (extra columns such
    as reflectance are ignored); workers: threads for the query (−1 = all cores).
    Returns: (N,) float64 metres; all +inf when the reference is empty.
    """
    try:
        from scipy.spatial import cKDTree
    except ImportError as e:  # pragma: no cover - scipy ships with jax
        raise ImportError(f"{_WHERE}: point-set metrics need scipy (pip install scipy)") from e
    q = _points(query, "query")
    r = _points(reference, "reference")
    if len(r) == 0:
        return np.full(len(q), np.inf)
    if len(q) == 0:
        return np.zeros((0,), np.float64)
    dist, _ = cKDTree(r).query(q, k=1, workers=workers)
    return np.asarray(dist, np.float64)


def chamfer_distances(pred, gt, *, workers: int = 1) -> dict:
    """Chamfer distance between two clouds, in two named forms.

    * ``chamfer_tulip_m2`` — TULIP's form: mean over pred of the *squared* NN distance to gt plus
      mean over gt of the squared NN distance to pred (m²).
    * ``chamfer_mean_m`` — plain-distance form: mean NN distance pred→gt plus mean NN distance
      gt→pred (m).

    Args: pred (N, >=3), gt (M, >=3) metres. Returns: dict of floats (NaN if a cloud is empty).
    """
    p, g = _points(pred, "pred"), _points(gt, "gt")
    if len(p) == 0 or len(g) == 0:
        return {"chamfer_tulip_m2": float("nan"), "chamfer_mean_m": float("nan")}
    d_pg = nearest_distances(p, g, workers=workers)
    d_gp = nearest_distances(g, p, workers=workers)
    return {
        "chamfer_tulip_m2": float(np.mean(d_pg**2) + np.mean(d_gp**2)),
        "chamfer_mean_m": float(np.mean(d_pg) + np.mean(d_gp)),
    }


_VOXEL_BITS = 21
_VOXEL_LIMIT = 1 << (_VOXEL_BITS - 1)


def _voxel_keys(idx: np.ndarray) -> np.ndarray:
    if idx.size and (idx.min() < -_VOXEL_LIMIT or idx.max() >= _VOXEL_LIMIT):
        raise ValueError(f"{_WHERE}: voxel indices exceed ±{_VOXEL_LIMIT} per axis (voxel size too small for the extent)")
    u = (idx + _VOXEL_LIMIT).astype(np.int64)
    return np.unique((u[:, 0] << (2 * _VOXEL_BITS)) | (u[:, 1] << _VOXEL_BITS) | u[:, 2])


def voxel_scores(pred, gt, *, voxel_size: float = 0.1, grid: str = "tulip") -> dict:
    """Occupancy IoU / precision / recall / F1 of two clouds on a voxel grid.

    Grids:
      * ``"tulip"`` — TULIP's: the grid is anchored at the minimum corner of the union of both
        clouds; voxel = floor((p − min) / voxel_size).
      * ``"iln"`` — ILN's: voxel = floor(p / voxel_size), hashed from the sensor origin. (ILN
        also drops returns outside the sensor's range; clouds back-projected from range images
        here only contain in-range returns.)

    A voxel is occupied when it holds at least one point. IoU = |P∩G| / |P∪G|, precision =
    |P∩G| / |P|, recall = |P∩G| / |G|, F1 = 2PR / (P + R) (0 when P + R = 0).

    Args: pred (N, >=3), gt (M, >=3) metres; voxel_size metres; grid as above.
    Returns: dict ``voxel_<grid>_iou``, ``_precision``, ``_recall``, ``_f1`` (floats; NaN where
      the denominator is empty).
    """
    if grid not in ("tulip", "iln"):
        raise ValueError(f"{_WHERE}: unknown voxel grid {grid!r}; known: ('tulip', 'iln')")
    if not voxel_size > 0:
        raise ValueError(f"{_WHERE}: voxel_size must be positive, got {voxel_size}")
    p, g = _points(pred, "pred"), _points(gt, "gt")
    if grid == "tulip":
        both = np.concatenate([p, g])
        origin = both.min(axis=0) if len(both) else np.zeros(3)
    else:
        origin = np.zeros(3)
    vp = _voxel_keys(np.floor((p - origin) / voxel_size).astype(np.int64))
    vg = _voxel_keys(np.floor((g - origin) / voxel_size).astype(np.int64))
    inter = np.intersect1d(vp, vg, assume_unique=True).size
    union = len(vp) + len(vg) - inter
    nan = float("nan")
    precision = inter / len(vp) if len(vp) else nan
    recall = inter / len(vg) if len(vg) else nan
    if np.isnan(precision) or np.isnan(recall):
        f1 = nan
    else:
        f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {
        f"voxel_{grid}_iou": inter / union if union else nan,
        f"voxel_{grid}_precision": precision,
        f"voxel_{grid}_recall": recall,
        f"voxel_{grid}_f1": f1,
    }


def fscore(pred, gt, *, tau: float = 0.1, workers: int = 1) -> dict:
    """F-score at distance threshold tau (Tanks-and-Temples style).

    precision = fraction of predicted points whose nearest GT point is closer than tau;
    recall = fraction of GT points whose nearest predicted point is closer than tau;
    F = 2PR / (P + R) (0 when both are 0). Distances use ``<`` tau.

    Returns: dict ``fscore_<tau>m``, ``fscore_<tau>m_precision``, ``fscore_<tau>m_recall``
      (tau printed with ``%g``, e.g. ``fscore_0.1m``); NaN where a cloud is empty.
    """
    if not tau > 0:
        raise ValueError(f"{_WHERE}: tau must be positive, got {tau}")
    p, g = _points(pred, "pred"), _points(gt, "gt")
    name = f"fscore_{tau:g}m"
    if len(p) == 0 or len(g) == 0:
        nan = float("nan")
        return {name: nan, f"{name}_precision": nan, f"{name}_recall": nan}
    precision = float(np.mean(nearest_distances(p, g, workers=workers) < tau))
    recall = float(np.mean(nearest_distances(g, p, workers=workers) < tau))
    f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {name: f, f"{name}_precision": precision, f"{name}_recall": recall}


def point_set_metrics(
    pred,
    gt,
    *,
    voxel_size: float = 0.1,
    tau: float = 0.1,
    grids: tuple[str, ...] = ("tulip", "iln"),
    workers: int = 1,
) -> dict:
    """All point-set metrics of one pair of clouds: Chamfer (both forms), voxel scores on each
    grid in `grids`, F-score at `tau`. NN distances are computed once each way."""
    p, g = _points(pred, "pred"), _points(gt, "gt")
    out: dict = {}
    if len(p) and len(g):
        d_pg = nearest_distances(p, g, workers=workers)
        d_gp = nearest_distances(g, p, workers=workers)
        out["chamfer_tulip_m2"] = float(np.mean(d_pg**2) + np.mean(d_gp**2))
        out["chamfer_mean_m"] = float(np.mean(d_pg) + np.mean(d_gp))
        prec, rec = float(np.mean(d_pg < tau)), float(np.mean(d_gp < tau))
        name = f"fscore_{tau:g}m"
        out[name] = 2 * prec * rec / (prec + rec) if prec + rec > 0 else 0.0
        out[f"{name}_precision"], out[f"{name}_recall"] = prec, rec
    else:
        out.update(chamfer_distances(p, g))
        out.update(fscore(p, g, tau=tau))
    for grid in grids:
        out.update(voxel_scores(p, g, voxel_size=voxel_size, grid=grid))
    return out


def point_metrics_from_images(
    pred,
    gt,
    spec: ImageSpec = ImageSpec(),
    *,
    voxel_size: float = 0.1,
    tau: float = 0.1,
    grids: tuple[str, ...] = ("tulip", "iln"),
    workers: int = 1,
) -> dict:
    """Point-set metrics of a batch of images: back-project each scan with
    `lidarup_jax.projection.image_to_points` (the project's inverse projection: valid = depth
    channel above `projection.validity_threshold`, depth clipped to the valid range), score each
    pair with `point_set_metrics`, then average over scans (NaN values skipped).

    Args: pred, gt (B, H, W, 2) normalised; spec an ImageSpec or a `sensors.Sensor`.
    Returns: dict of floats (keys of `point_set_metrics`), plus ``num_scans``.
    """
    from lidarup_jax.projection import as_image_spec, image_to_points

    pred, gt = np.asarray(pred), np.asarray(gt)
    _check_images(pred, gt, None, as_image_spec(spec), "seed")
    per_scan = [
        point_set_metrics(
            image_to_points(p, spec), image_to_points(g, spec),
            voxel_size=voxel_size, tau=tau, grids=grids, workers=workers,
        )
        for p, g in zip(pred, gt)
    ]
    out = {}
    for k in per_scan[0]:
        vals = np.array([s[k] for s in per_scan], np.float64)
        out[k] = float(np.nanmean(vals)) if np.any(~np.isnan(vals)) else float("nan")
    out["num_scans"] = len(per_scan)
    return out


# --------------------------------------------------------------------------------------------
# Semantic IoU
# --------------------------------------------------------------------------------------------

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
        raise ValueError(f"{_WHERE}: SemanticKITTI semantic id {int(sem.max())} is outside 0..259")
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
        raise ValueError(f"{_WHERE}: segmenter returned shape {labels.shape}, expected {img.shape[:3]}")
    if not np.issubdtype(labels.dtype, np.integer):
        raise ValueError(f"{_WHERE}: segmenter must return integer labels, got dtype {labels.dtype}")
    depth, _ = denormalize_r2dm(img, spec)
    return np.where(np.asarray(depth) > 0, labels, 0).astype(np.int32)


def iou_init(num_classes: int = 20, *, protocol: str = "seed", label_source: str = "segmenter") -> dict:
    """Empty IoU accumulator: a (C, C) int64 confusion matrix, rows = ground truth, cols = pred.

    protocol / label_source only name the output keys (``"seed/miou_pct"``,
    ``"masked+gt_labels/miou_pct"``); which pixels count is decided by what `iou_update` gets.
    """
    _check_protocol(protocol)
    if label_source not in ("segmenter", "gt_labels"):
        raise ValueError(f"{_WHERE}: label_source must be 'segmenter' or 'gt_labels', got {label_source!r}")
    if num_classes < 1:
        raise ValueError(f"{_WHERE}: num_classes must be >= 1")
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
        raise ValueError(f"{_WHERE}: label shapes differ: pred {pred.shape} vs gt {gt.shape}")
    if valid is not None:
        valid = np.asarray(valid, bool)
        if valid.shape != pred.shape:
            raise ValueError(f"{_WHERE}: valid mask shape {valid.shape} differs from labels {pred.shape}")
        pred, gt = pred[valid], gt[valid]
    pred = pred.ravel().astype(np.int64)
    gt = gt.ravel().astype(np.int64)
    for name, lab in (("pred", pred), ("gt", gt)):
        if lab.size and (lab.min() < 0 or lab.max() >= c):
            raise ValueError(f"{_WHERE}: {name} labels must lie in [0, {c}), got [{lab.min()}, {lab.max()}]")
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
    _check_images(pred, gt, mask, spec, protocol)
    pred_lab = segment_labels(segmenter, pred, spec)
    gt_depth = np.asarray(denormalize_r2dm(gt, spec)[0])
    if state["label_source"] == "gt_labels":
        if gt_labels is None:
            raise ValueError(f"{_WHERE}: this accumulator scores against dataset labels; pass gt_labels (B,H,W)")
        gt_lab = np.asarray(gt_labels)
        if gt_lab.shape != pred.shape[:3]:
            raise ValueError(f"{_WHERE}: gt_labels must have shape {pred.shape[:3]}, got {gt_lab.shape}")
        gt_lab = np.where(gt_depth > 0, gt_lab, 0)
    else:
        if gt_labels is not None:
            raise ValueError(f"{_WHERE}: gt_labels given to a segmenter-labelled accumulator (use label_source='gt_labels')")
        gt_lab = segment_labels(segmenter, gt, spec)
    valid = None
    if protocol == "masked":
        valid = (np.asarray(mask, np.float32) > 0.5) & (gt_depth > 0)
    return iou_update(state, pred_lab, gt_lab, valid)

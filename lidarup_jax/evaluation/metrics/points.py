"""Point-set metrics of back-projected clouds: Chamfer distance, voxel scores, F-score.

Nearest neighbours come from `scipy.spatial.cKDTree` (scipy is a dependency). Each metric is
given in the named forms of the papers it is compared with:

* Chamfer distance: TULIP's sum of mean *squared* NN distances (``chamfer_tulip_m2``, m²) and the
  plain-distance form (``chamfer_mean_m``, m).
* Voxel IoU / precision / recall / F1 on TULIP's min-anchored grid or ILN's origin-anchored one.
* F-score at a distance threshold tau (Tanks-and-Temples style).

`point_metrics_from_images` back-projects a batch of range images with
`lidarup_jax.geometry.projection.image_to_points` and averages the per-scan metrics
(`mean_over_scans`).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
from scipy.spatial import cKDTree

from lidarup_jax.evaluation.metrics.image import check_images
from lidarup_jax.geometry.projection import as_image_spec, image_to_points
from lidarup_jax.model.config import ImageSpec

__all__ = [
    "nearest_distances",
    "chamfer_distances",
    "voxel_scores",
    "fscore",
    "point_set_metrics",
    "mean_over_scans",
    "point_metrics_from_images",
]

_VOXEL_BITS = 21
_VOXEL_LIMIT = 1 << (_VOXEL_BITS - 1)
_GRIDS = ("tulip", "iln")


def _points(p, name: str, where: str) -> np.ndarray:
    p = np.asarray(p)
    if p.ndim != 2 or p.shape[1] < 3:
        raise ValueError(f"{where}: {name} must be an (N, >=3) point array, got shape {p.shape}")
    p = np.asarray(p[:, :3], np.float64)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"{where}: {name} has non-finite coordinates")
    return p


def nearest_distances(query, reference, *, workers: int = 1) -> np.ndarray:
    """Euclidean distance from each query point to its nearest reference point.

    Uses `scipy.spatial.cKDTree` (build O(M log M), query O(N log M); ~0.1 s for two 100k-point
    clouds on one core). Args: query (N, >=3), reference (M, >=3) in metres (extra columns such
    as reflectance are ignored); workers: threads for the query (−1 = all cores).
    Returns: (N,) float64 metres; all +inf when the reference is empty.
    """
    q = _points(query, "query", "nearest_distances")
    r = _points(reference, "reference", "nearest_distances")
    if len(r) == 0:
        return np.full(len(q), np.inf)
    if len(q) == 0:
        return np.zeros((0,), np.float64)
    dist, _ = cKDTree(r).query(q, k=1, workers=workers)
    return np.asarray(dist, np.float64)


def _chamfer(d_pg: np.ndarray, d_gp: np.ndarray) -> dict:
    return {
        "chamfer_tulip_m2": float(np.mean(d_pg**2) + np.mean(d_gp**2)),
        "chamfer_mean_m": float(np.mean(d_pg) + np.mean(d_gp)),
    }


def _fscore(d_pg: np.ndarray, d_gp: np.ndarray, tau: float) -> dict:
    precision, recall = float(np.mean(d_pg < tau)), float(np.mean(d_gp < tau))
    name = f"fscore_{tau:g}m"
    f = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    return {name: f, f"{name}_precision": precision, f"{name}_recall": recall}


def chamfer_distances(pred, gt, *, workers: int = 1) -> dict:
    """Chamfer distance between two clouds, in two named forms.

    * ``chamfer_tulip_m2`` — TULIP's form: mean over pred of the *squared* NN distance to gt plus
      mean over gt of the squared NN distance to pred (m²).
    * ``chamfer_mean_m`` — plain-distance form: mean NN distance pred→gt plus mean NN distance
      gt→pred (m).

    Args: pred (N, >=3), gt (M, >=3) metres. Returns: dict of floats (NaN if a cloud is empty).
    """
    p, g = _points(pred, "pred", "chamfer_distances"), _points(gt, "gt", "chamfer_distances")
    if len(p) == 0 or len(g) == 0:
        return {"chamfer_tulip_m2": float("nan"), "chamfer_mean_m": float("nan")}
    return _chamfer(nearest_distances(p, g, workers=workers), nearest_distances(g, p, workers=workers))


def _voxel_keys(idx: np.ndarray) -> np.ndarray:
    if idx.size and (idx.min() < -_VOXEL_LIMIT or idx.max() >= _VOXEL_LIMIT):
        raise ValueError(f"voxel_scores: voxel indices exceed ±{_VOXEL_LIMIT} per axis (voxel size too small for the extent)")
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
    if grid not in _GRIDS:
        raise ValueError(f"voxel_scores: unknown voxel grid {grid!r}; known: {_GRIDS}")
    if not voxel_size > 0:
        raise ValueError(f"voxel_scores: voxel_size must be positive, got {voxel_size}")
    p, g = _points(pred, "pred", "voxel_scores"), _points(gt, "gt", "voxel_scores")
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
        raise ValueError(f"fscore: tau must be positive, got {tau}")
    p, g = _points(pred, "pred", "fscore"), _points(gt, "gt", "fscore")
    if len(p) == 0 or len(g) == 0:
        name, nan = f"fscore_{tau:g}m", float("nan")
        return {name: nan, f"{name}_precision": nan, f"{name}_recall": nan}
    return _fscore(nearest_distances(p, g, workers=workers), nearest_distances(g, p, workers=workers), tau)


def point_set_metrics(
    pred,
    gt,
    *,
    voxel_size: float = 0.1,
    tau: float = 0.1,
    grids: tuple[str, ...] = _GRIDS,
    workers: int = 1,
) -> dict:
    """All point-set metrics of one pair of clouds: Chamfer (both forms), voxel scores on each
    grid in `grids`, F-score at `tau`. NN distances are computed once each way."""
    p, g = _points(pred, "pred", "point_set_metrics"), _points(gt, "gt", "point_set_metrics")
    out: dict = {}
    if len(p) and len(g):
        d_pg = nearest_distances(p, g, workers=workers)
        d_gp = nearest_distances(g, p, workers=workers)
        out.update(_chamfer(d_pg, d_gp))
        out.update(_fscore(d_pg, d_gp, tau))
    else:
        out.update(chamfer_distances(p, g))
        out.update(fscore(p, g, tau=tau))
    for grid in grids:
        out.update(voxel_scores(p, g, voxel_size=voxel_size, grid=grid))
    return out


def mean_over_scans(per_scan: Sequence[dict]) -> dict:
    """Mean of each metric over per-scan dicts, NaN values skipped (NaN when all are NaN);
    ``{}`` for no scans."""
    if not per_scan:
        return {}
    out = {}
    for k in per_scan[0]:
        vals = np.array([s[k] for s in per_scan], np.float64)
        out[k] = float(np.nanmean(vals)) if np.any(~np.isnan(vals)) else float("nan")
    return out


def point_metrics_from_images(
    pred,
    gt,
    spec: ImageSpec = ImageSpec(),
    *,
    voxel_size: float = 0.1,
    tau: float = 0.1,
    grids: tuple[str, ...] = _GRIDS,
    workers: int = 1,
) -> dict:
    """Point-set metrics of a batch of images: back-project each scan with
    `lidarup_jax.geometry.projection.image_to_points` (the project's inverse projection: valid = depth
    channel above `projection.validity_threshold`, depth clipped to the valid range), score each
    pair with `point_set_metrics`, then average over scans (NaN values skipped).

    Args: pred, gt (B, H, W, 2) normalised; spec an ImageSpec or a `sensors.Sensor`.
    Returns: dict of floats (keys of `point_set_metrics`), plus ``num_scans``.
    """
    pred, gt = np.asarray(pred), np.asarray(gt)
    check_images(pred, gt, None, as_image_spec(spec), "seed", where="point_metrics_from_images")
    per_scan = [
        point_set_metrics(
            image_to_points(p, spec), image_to_points(g, spec),
            voxel_size=voxel_size, tau=tau, grids=grids, workers=workers,
        )
        for p, g in zip(pred, gt)
    ]  # fmt: skip
    out = mean_over_scans(per_scan)
    out["num_scans"] = len(per_scan)
    return out

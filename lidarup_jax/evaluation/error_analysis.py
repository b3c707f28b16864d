"""Where upsampling errors come from: depth error broken down by range band, row, class and cause.

Works on already computed predictions (any method), so the same numbers can be made for the
model and for the interpolation baselines. All errors are depth absolute errors in metres on the
*generated* pixels whose ground truth is valid (the ``masked`` protocol of `lidarup_jax.evaluation.metrics`),
pooled over the scans given.

Causes (every counted pixel falls in exactly one):

* ``dropped`` — the prediction is invalid (no point), so its error is the whole true depth;
* ``boundary`` — a valid prediction whose relative error exceeds `BOUNDARY_REL_ERROR` (10 %):
  the pixel was put on the wrong surface (object edges, thin structures);
* ``surface`` — the rest: small errors on the right surface.
"""

from __future__ import annotations

from typing import Mapping, Optional, Sequence

import numpy as np

from lidarup_jax.evaluation.metrics import SEMANTICKITTI_CLASSES, denormalize_r2dm
from lidarup_jax.model.config import ImageSpec

__all__ = ["RANGE_BANDS_M", "BOUNDARY_REL_ERROR", "error_breakdown", "breakdown_to_markdown"]

RANGE_BANDS_M = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0)
BOUNDARY_REL_ERROR = 0.10


def _depth(img, spec) -> np.ndarray:
    d, _ = denormalize_r2dm(np.asarray(img, np.float32), spec)
    return np.asarray(d, np.float64)


def error_breakdown(
    pred,
    gt,
    generated,
    spec: ImageSpec = ImageSpec(),
    *,
    labels: Optional[np.ndarray] = None,
    bands: Sequence[float] = RANGE_BANDS_M,
) -> dict:
    """Pooled depth errors of one method, broken down.

    Args:
      pred, gt: (B, H, W, 2) normalised predictions and ground truth.
      generated: (B, H, W) or (H, W) bool, the generated pixels.
      spec: image geometry (depth limits).
      labels: optional (B, H, W) SemanticKITTI train ids (0 = unlabeled) of the ground truth.
      bands: range-band edges in metres (ground-truth depth; the last band includes its top).
    Returns:
      {"mae_m", "pixels", "cause": {name: {"fraction", "share", "mae_m"}},
       "range": [{"band", "fraction", "share", "mae_m"}], "row": (H,) MAE per row (NaN on known rows),
       "class": {name: {"fraction", "share", "mae_m"}} (with labels)}; ``share`` is the part of
       the total absolute error, ``fraction`` the part of the counted pixels.
    """
    pd, gd = _depth(pred, spec), _depth(gt, spec)
    if pd.shape != gd.shape:
        raise ValueError(f"error_breakdown: pred {pd.shape} and gt {gd.shape} differ")
    gen = np.broadcast_to(np.asarray(generated, bool), gd.shape)
    counted = gen & (gd > 0)
    n = int(counted.sum())
    if n == 0:
        raise ValueError("error_breakdown: no generated pixel has a valid ground truth")
    err = np.abs(pd - gd)
    total = float(err[counted].sum())

    def part(sel) -> dict:
        sel = sel & counted
        k = int(sel.sum())
        return {
            "fraction": k / n,
            "share": float(err[sel].sum()) / total if total > 0 else 0.0,
            "mae_m": float(err[sel].mean()) if k else float("nan"),
        }

    dropped = pd <= 0
    boundary = ~dropped & (err > BOUNDARY_REL_ERROR * np.maximum(gd, 1e-6))
    out = {
        "mae_m": total / n,
        "pixels": n,
        "cause": {"dropped": part(dropped), "boundary": part(boundary), "surface": part(~dropped & ~boundary)},
    }
    rows = []
    for i, (lo, hi) in enumerate(zip(bands[:-1], bands[1:])):
        top = gd <= hi if i == len(bands) - 2 else gd < hi
        rows.append({"band": f"{lo:g}–{hi:g} m", **part((gd >= lo) & top)})
    out["range"] = rows
    with np.errstate(invalid="ignore"):
        per_row = np.where(counted, err, 0.0).sum(axis=(0, 2)) / counted.sum(axis=(0, 2))
    out["row"] = [float(v) for v in np.where(counted.sum(axis=(0, 2)) > 0, per_row, np.nan)]
    if labels is not None:
        labels = np.asarray(labels)
        if labels.shape != gd.shape:
            raise ValueError(f"error_breakdown: labels {labels.shape} do not match the images {gd.shape}")
        classes = {}
        for cid, name in enumerate(SEMANTICKITTI_CLASSES):
            sel = labels == cid
            if (sel & counted).any():
                classes[name] = part(sel)
        out["class"] = classes
    return out


def breakdown_to_markdown(breakdowns: Mapping[str, dict], *, row_groups: int = 4) -> str:
    """Tables (one column per method) of `error_breakdown` results: causes, range bands,
    classes (when present) and rows grouped in ``row_groups`` bands from top to bottom."""
    names = list(breakdowns)
    first = breakdowns[names[0]]

    def table(title, keys, getter, fmt="{:.2f}"):
        head = f"| {title} | " + " | ".join(names) + " |"
        lines = [head, "|:--|" + "--:|" * len(names)]
        for key in keys:
            vals = []
            for nm in names:
                v = getter(breakdowns[nm], key)
                vals.append("–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(*v) if isinstance(v, tuple) else fmt.format(v))
            lines.append(f"| {key} | " + " | ".join(vals) + " |")
        return "\n".join(lines)

    def cell(d):
        return (d["mae_m"], 100 * d["share"], 100 * d["fraction"])

    fmt = "{:.2f} m ({:.0f} % of error, {:.0f} % of px)"
    parts = [table("depth MAE", ["all generated pixels"], lambda b, k: b["mae_m"], "{:.3f} m")]
    parts.append(table("cause", list(first["cause"]), lambda b, k: cell(b["cause"][k]), fmt))
    parts.append(table("range band", [r["band"] for r in first["range"]],
                       lambda b, k: next(cell(r) for r in b["range"] if r["band"] == k), fmt))  # fmt: skip
    if "class" in first:
        keys = [k for k in first["class"] if first["class"][k]["fraction"] >= 0.005]
        parts.append(table("class (≥ 0.5 % of px)", keys, lambda b, k: cell(b["class"][k]) if k in b.get("class", {}) else None, fmt))
    h = len(first["row"])
    size = -(-h // row_groups)
    groups = [(g * size, min(h, (g + 1) * size)) for g in range(row_groups)]

    def row_mae(b, key):
        lo, hi = groups[[f"rows {a}–{z - 1}" for a, z in groups].index(key)]
        vals = np.asarray(b["row"][lo:hi], float)
        vals = vals[np.isfinite(vals)]
        return float(vals.mean()) if vals.size else None

    parts.append(table("rows (top → bottom), mean of row MAEs", [f"rows {a}–{z - 1}" for a, z in groups], row_mae, "{:.2f} m"))
    return "\n\n".join(parts)

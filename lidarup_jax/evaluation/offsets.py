"""Scoring dense scans at every row offset of the thinning: the loop behind the real-scan tables.

    images, names = load_part("val", "data/real", spec)             # lidarup_jax.data.parts
    def predict(gt, mask, r0, scan_indices):                        # gt (B, H, W, 2), mask (B, H, W)
        return {"fill": column_fill(gt, mask, spec)}
    results = score_offsets(predict, ["fill"], images, spec, ratio=4, offsets=(0, 1, 2, 3))
    results["fill"]["masked"]["depth_mae_m"]                        # mean over the offsets
    print(table_markdown(results))

A dense scan thinned at offset r0 keeps rows r0, r0 + r, r0 + 2r, ... and generates the others;
every entry is accumulated with `lidarup_jax.evaluation.entry_update` under both protocols
(``masked``: generated pixels whose truth has a return; ``seed``: every pixel).
"""

from __future__ import annotations

from typing import Callable, Mapping, Sequence

import numpy as np

from lidarup_jax.evaluation.accumulate import entry_init, entry_result, entry_update
from lidarup_jax.evaluation.settings import EvalSettings
from lidarup_jax.geometry.sensors import get_sensor

__all__ = ["score_offsets", "table_markdown", "TABLE_COLUMNS"]

# (protocol, metric, column title) of `table_markdown`
TABLE_COLUMNS = (("masked", "depth_mae_m", "masked depth MAE [m]"), ("seed", "depth_mae_m", "seed depth MAE [m]"),
                 ("masked", "chamfer_mean_m", "masked Chamfer [m]"), ("masked", "voxel_tulip_f1", "masked voxel F1"),
                 ("seed", "chamfer_mean_m", "seed Chamfer [m]"), ("seed", "voxel_tulip_f1", "seed voxel F1"),
                 ("masked", "reflectance_mae", "masked refl. MAE"), ("seed", "reflectance_mae", "seed refl. MAE"))  # fmt: skip


def score_offsets(predict: Callable, names: Sequence[str], images, spec, *, ratio: int = 4, offsets=(0,),
                  point_metrics: bool = True, batch_size: int = 2) -> dict:  # fmt: skip
    """Thin dense ``images`` (N, H, W, 2) at each row offset r0 and score ``predict``'s entries.

    Args:
      predict: ``predict(gt, mask, r0, scan_indices) -> {name: (B, H, W, 2) prediction}`` for a
        batch of dense ground truth ``gt`` (B, H, W, 2) and its ``mask`` (B, H, W) float32, 1 on
        the generated rows; ``scan_indices`` is the batch's range of indices into ``images``.
      names: the entries to score (keys of ``predict``'s dict).
      images: (N, H, W, 2) normalised dense scans of image geometry ``spec`` (an `ImageSpec`).
      ratio: the thinning factor; offsets: the row offsets r0 (each in [0, ratio)).
      point_metrics: also Chamfer and voxel F1 (slower); batch_size: scans per ``predict`` call.
    Returns:
      ``{name: {"masked": {...}, "seed": {...}, "per_offset": {"r0": {"masked", "seed"}}}}``; the
      top level is the mean over the offsets of `entry_result`'s float metrics.
    """
    offsets = tuple(int(r) for r in offsets)
    if not offsets or any(not 0 <= r < ratio for r in offsets):
        raise ValueError(f"score_offsets: offsets must lie in [0, {ratio}), got {offsets}")
    sensor = get_sensor("hdl64e")
    geometry = sensor if sensor.image_spec == spec else spec
    settings = EvalSettings(methods=("fill",), point_metrics=point_metrics)
    images = np.asarray(images, np.float32)
    per_offset = {}
    for r0 in offsets:
        states = {e: entry_init() for e in names}
        gen_rows = (np.arange(images.shape[1]) - r0) % ratio != 0
        for start in range(0, len(images), batch_size):
            gt = images[start:start + batch_size]
            mask = np.broadcast_to(gen_rows[None, :, None], gt.shape[:3]).astype(np.float32)
            preds = predict(gt, mask, r0, range(start, start + len(gt)))
            for e in names:
                states[e] = entry_update(states[e], np.asarray(preds[e]), gt, mask > 0.5, spec, geometry=geometry,
                                         settings=settings)  # fmt: skip
        per_offset[r0] = {e: entry_result(s) for e, s in states.items()}
    out = {}
    for e in names:
        mean = {}
        for protocol in ("masked", "seed"):
            keys = [k for k, v in per_offset[offsets[0]][e][protocol].items() if isinstance(v, float)]
            mean[protocol] = {k: float(np.mean([per_offset[r][e][protocol][k] for r in offsets])) for k in keys}
        out[e] = {**mean, "per_offset": {str(r): {p: per_offset[r][e][p] for p in ("masked", "seed")} for r in offsets}}
    return out


def table_markdown(results: Mapping[str, dict], title: str = "") -> str:
    """One markdown row per entry of `score_offsets`'s results: depth MAE, Chamfer, voxel F1 and
    reflectance MAE under both protocols (depth and Chamfer in metres)."""
    head = "| entry | " + " | ".join(t for _, _, t in TABLE_COLUMNS) + " |"
    lines = ([f"### {title}", ""] if title else []) + [head, "|:--|" + "--:|" * len(TABLE_COLUMNS)]
    for e, r in results.items():
        cells = [r[p].get(k, float("nan")) for p, k, _ in TABLE_COLUMNS]
        lines.append(f"| {e} | " + " | ".join(f"{v:.4f}" if "refl" in t else f"{v:.3f}" for v, (_, _, t) in zip(cells, TABLE_COLUMNS)) + " |")
    return "\n".join(lines) + "\n"

"""Reports of an evaluation: JSON-safe results (`to_jsonable`), Table-II-style markdown
(`results_to_markdown`), and both written to a folder (`write_results`)."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Mapping

import numpy as np

from lidarup_jax.evaluation import metrics
from lidarup_jax.evaluation.methods import REGISTRY

__all__ = ["to_jsonable", "results_to_markdown", "write_results"]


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


def _method(info: Mapping):
    return REGISTRY.get(info.get("method"))


def _method_label(name: str, info: Mapping) -> str:
    method = _method(info)
    label = method.label if method is not None else name
    if info.get("summary") == "mean":
        label += f" (mean of {info['samples']})"
    elif info.get("summary") == "mean, filtered":
        label += f" (mean of {info['samples']}, std filter {info['filter_std']:g})"
    elif info.get("method") == "regress" and info.get("drop_threshold") == 0.0:
        label += " (never drops)"
    return label


def _finite_number(v) -> bool:
    return isinstance(v, (int, float)) and v is not None and math.isfinite(v)


def _header(meta: Mapping) -> list[str]:
    img = meta.get("image", {})
    st = meta.get("settings", {})
    lines = [f"# {st.get('ratio', '?')}× upsampling — {meta.get('num_scans', '?')} scans", ""]
    lines.append(f"Source: {meta.get('source', '?')}; image {img.get('height', '?')}×{img.get('width', '?')}; "
                 f"seed {st.get('seed', '?')}; interpolation domain `{st.get('interpolation_domain', '?')}`.")  # fmt: skip
    if meta.get("segmenter"):
        lines.append(f"IoU: segmenter `{meta['segmenter']}` on prediction vs on ground truth (the paper's protocol); "
                     "“IoU % (labels)” scores it against the dataset's labels.")  # fmt: skip
    lines.append("Point metrics: Chamfer = mean NN distance both ways (m); CD-TULIP = TULIP's sum of mean squared "
                 f"NN distances (m²); voxel F1 on TULIP's min-anchored {st.get('voxel_size', 0.1):g} m grid.")  # fmt: skip
    return lines


def _row(name: str, entry: Mapping, protocol: str, cols, best: dict, show_drop: bool) -> str:
    info = entry.get("info", {})
    method = _method(info)
    group = method.table_group if method is not None else ("I" if info.get("group") == "interpolation" else "III")
    steps = f"{info['steps']}×{info['resamples']}" if "resamples" in info else info.get("steps", "–")
    row = [group, _method_label(name, info), str(steps), str(info.get("nfe", "–"))]
    for _, key, _, fmt in cols:
        v = entry[protocol].get(key)
        if not _finite_number(v):
            row.append("–")
            continue
        s = fmt.format(v)
        row.append(f"**{s}**" if key in best and v == best[key] else s)
    if show_drop:
        frac = info.get("dropped_fraction")
        row.append(f"{100 * frac:.1f}" if isinstance(frac, float) and math.isfinite(frac) else "–")
    return "| " + " | ".join(row) + " |"


def _table(methods: Mapping, protocol: str) -> list[str]:
    cols = [c for c in _COLUMNS if any(c[1] in methods[m].get(protocol, {}) for m in methods)]
    show_drop = any("dropped_fraction" in methods[m].get("info", {}) for m in methods)
    lines = ["", f"## Protocol `{protocol}`", "", _PROTOCOL_TEXT[protocol] + ".", ""]
    header = ["Group", "Method", "Steps", "NFE"] + [c[0] for c in cols] + (["Dropped %"] if show_drop else [])
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "|".join([":--", ":--", "--:", "--:"] + ["--:"] * (len(cols) + show_drop)) + "|")
    best = {}
    for _, key, lower, _ in cols:
        vals = [v for v in (methods[m][protocol].get(key) for m in methods) if _finite_number(v)]
        if vals:
            best[key] = min(vals) if lower else max(vals)
    lines += [_row(name, entry, protocol, cols, best, show_drop) for name, entry in methods.items()]
    return lines


def results_to_markdown(results: Mapping) -> str:
    """Markdown tables in the layout of the paper's Table II, one per protocol."""
    lines = _header(results.get("meta", {}))
    for protocol in metrics.PROTOCOLS:
        lines += _table(results["methods"], protocol)
    lines += [
        "",
        "Group I: row interpolation of the range image; group II: supervised one-pass networks (ILN / LiDAR-SR "
        "style; `regress`); group III: diffusion models. NFE: network evaluations per scan. Best value per column in bold.",
        "",
    ]
    return "\n".join(lines)


def write_results(output, out_dir) -> dict:
    """Write an `EvalOutput` as ``results.json`` and ``results.md`` into `out_dir` (created);
    returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    json_path = out / "results.json"
    md_path = out / "results.md"
    json_path.write_text(json.dumps(to_jsonable(output.results), indent=2) + "\n")
    md_path.write_text(results_to_markdown(output.results))
    return {"json": json_path, "markdown": md_path}

"""Break the upsampling depth error down by cause, range band, class and row.

    python -m experiments.analyze --checkpoint lidarup_jax/assets/default_model \\
        --scans tests/fixtures/lidar/kitti_hdl64e/odometry00_000015.bin \\
                tests/fixtures/lidar/semantickitti_hdl64e/000720.bin --out eval/analysis

Scans are KITTI-format ``.bin`` files or directories of them; SemanticKITTI ``.label`` files
beside a scan add the per-class table. Methods: nearest, bilinear, validity-aware linear
(`fill`) and the model at ``--steps`` (sampling keys as `experiments.evaluate`, so the numbers
match its ``masked`` protocol when pooled over the same scans). Writes ``OUT/analysis.md`` and
``OUT/analysis.json`` (see `lidarup_jax.evaluation.error_analysis`).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from lidarup_jax import evaluation
from lidarup_jax.data.sources import read_scan
from lidarup_jax.evaluation import error_analysis
from lidarup_jax.evaluation.metrics import map_semantickitti_labels
from lidarup_jax.geometry import projection
from lidarup_jax.model.checkpoint import CheckpointError, default_checkpoint_path, restore_params


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.analyze", description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=None, help="model checkpoint (default: the shipped model)")
    p.add_argument("--scans", nargs="+", required=True, help=".bin files or directories")
    p.add_argument("--ratio", type=int, default=4, help="row upsampling factor")
    p.add_argument("--steps", type=int, default=8, help="sampling steps of the model")
    p.add_argument("--seed", type=int, default=0, help="sampling seed (as experiments.evaluate)")
    p.add_argument("--out", required=True, help="output directory")
    args = p.parse_args(argv)
    ckpt = args.checkpoint or str(default_checkpoint_path())
    try:
        params = restore_params(ckpt)
    except CheckpointError as exc:
        print(f"analyze: error: {exc}", file=sys.stderr)
        return 2
    spec = params.config.image
    files = []
    for s in args.scans:
        path = Path(s)
        if path.is_dir():
            files += sorted(path.rglob("*.bin"))
        elif path.is_file():
            files.append(path)
        else:
            print(f"analyze: error: {path}: no such file or directory", file=sys.stderr)
            return 2
    if not files:
        print("analyze: error: no .bin scans found", file=sys.stderr)
        return 2
    if spec.height % args.ratio:
        print(f"analyze: error: height {spec.height} is not divisible by --ratio {args.ratio}", file=sys.stderr)
        return 2
    gts, labels, any_labels = [], [], False
    for f in files:
        try:
            image = np.asarray(projection.scan_to_image(read_scan(f), spec), np.float32)
        except (OSError, ValueError) as exc:
            print(f"analyze: error: {f}: {exc}", file=sys.stderr)
            return 2
        el = evaluation.attach_labels({"image": image, "path": str(f)}, spec)
        gts.append(image)
        if "label" in el:
            any_labels = True
            labels.append(map_semantickitti_labels(el["label"]))
        else:
            labels.append(np.full(image.shape[:2], -1, np.int32))  # no labels: matches no class
    gt = np.stack(gts)
    sparse = gt[:, :: args.ratio]
    preds = {
        m: np.asarray(evaluation.interpolate(sparse, ratio=args.ratio, method=m, domain="normalized", spec=spec))
        for m in ("nearest", "bilinear", "fill")
    }
    samples = evaluation.sample_ours(params, gt, np.arange(len(files)), args.steps, ratio=args.ratio, seed=args.seed)
    preds[f"ours@{args.steps}"] = samples[:, 0]
    generated = evaluation.generated_mask(spec.height, spec.width, args.ratio)
    lab = np.stack(labels) if any_labels else None
    result = {name: error_analysis.error_breakdown(pr, gt, generated, spec, labels=lab) for name, pr in preds.items()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = (
        f"# Error breakdown, {args.ratio}x, {len(files)} scans\n\nModel `{ckpt}`, {args.steps} steps, seed {args.seed}; scans: "
        + ", ".join(f.name for f in files)
        + ". Depth errors on generated pixels with valid ground truth, pooled over scans.\n\n"
        + error_analysis.breakdown_to_markdown(result)
        + "\n"
    )
    (out / "analysis.md").write_text(text)
    (out / "analysis.json").write_text(json.dumps(evaluation.to_jsonable({"scans": [str(f) for f in files], "breakdown": result}), indent=2))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

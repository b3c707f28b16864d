"""Export a training run's EMA weights as a standalone inference checkpoint.

    python -m experiments.export --workdir runs/tiny --out lidarup_jax/assets/default_model \
        --note "trained on 3000 built-in synthetic scans for 2400 steps on 2 CPU cores" \
        --train-files data/kitti/*.bin

The exported directory is what `restore_params`, `lidarup upsample --checkpoint` and
`experiments.evaluate --checkpoint` read. Provenance (the run's step, summary and the note) is
stored in the checkpoint's metadata (`lidarup info` prints it).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shutil
import sys
import tempfile
from pathlib import Path

from lidarup_jax.fitting.fit import file_records
from lidarup_jax.model.checkpoint import CheckpointError, read_meta, restore_params, save_checkpoint


def training_file_records(files) -> list[dict]:
    """[{"path": as given, "sha256": hex digest of the file's bytes}] (`lidarup_jax.fitting.fit.file_records`).
    Records already holding a hash (e.g. from a run's summary.json) are kept as they are."""
    return [{"path": str(f["path"]), "sha256": str(f["sha256"])} if isinstance(f, dict) and "sha256" in f
            else file_records([f["path"] if isinstance(f, dict) else str(f)])[0] for f in files]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.export", description=__doc__.split("\n\n")[0])
    p.add_argument("--workdir", required=True, help="training work directory (its checkpoints/ folder is read)")
    p.add_argument("--out", required=True, help="output checkpoint directory (replaced if it exists)")
    p.add_argument("--step", type=int, default=None, help="checkpoint step (default: the latest)")
    p.add_argument("--note", default="", help="free-text provenance stored with the weights")
    p.add_argument("--extra-json", default=None, help="a JSON file whose object is stored as metadata too")
    p.add_argument("--train-files", nargs="+", default=None, metavar="FILE",
                   help="the scan files the run trained on, recorded with their SHA-256 as extra.training_files "
                        "(default: the run's summary.json 'training_files', if it has them)")  # fmt: skip
    p.add_argument("--sampler", choices=("ancestral", "ddim"), default=None,
                   help="reverse step stored as the exported model's default (default: the run's config)")  # fmt: skip
    args = p.parse_args(argv)

    ckpt_dir = Path(args.workdir) / "checkpoints"
    try:
        params = restore_params(ckpt_dir, args.step)
        step = int(read_meta(ckpt_dir, args.step)["step"])
    except CheckpointError as exc:
        print(f"export: error: {exc}", file=sys.stderr)
        return 2
    if args.sampler is not None and args.sampler != params.config.diffusion.sampler:
        diffusion = dataclasses.replace(params.config.diffusion, sampler=args.sampler)
        params = params.replace(config=dataclasses.replace(params.config, diffusion=diffusion))
    extra = {"note": args.note, "source_run": str(Path(args.workdir).name), "training_step": step}
    summary = Path(args.workdir) / "summary.json"
    if summary.exists():
        extra["summary"] = json.loads(summary.read_text())
    train_files = args.train_files or extra.get("summary", {}).get("training_files")
    if train_files:
        try:
            extra["training_files"] = training_file_records(train_files)
        except OSError as exc:
            print(f"export: error: training file: {exc}", file=sys.stderr)
            return 2
    if args.extra_json:
        extra.update(json.loads(Path(args.extra_json).read_text()))
    out = Path(args.out)
    with tempfile.TemporaryDirectory(dir=out.parent if out.parent.exists() else None) as tmp:
        staged = Path(tmp) / "model"
        save_checkpoint(staged, params, step=step, extra=extra)
        if out.exists():
            shutil.rmtree(out)
        shutil.move(str(staged), str(out))
    print(f"exported step {step} of {args.workdir} ({params.config.name}) to {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

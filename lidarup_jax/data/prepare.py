"""Prepare a manually downloaded LiDAR dataset into TFDS array_record files (no TensorFlow).

Usage::

    python -m lidarup_jax.data.prepare {kitti360,kitti_raw,semantickitti,synlidar} \\
        --manual-dir DIR --data-dir OUT [--config spherical_1024] [--on-error raise|skip] [--workers N]

Prints the number of scans in each split. Read the result with
``lidarup_jax.data.datasets.TfdsSource(name, OUT, split)`` or
``tfds.data_source(name, split=..., data_dir=OUT)`` (after ``import lidarup_jax.data.datasets``).
``--show-instructions`` prints the download layout of a dataset and exits.
"""

from __future__ import annotations

import argparse
import logging
import sys
from typing import Optional, Sequence

from tensorflow_datasets.core.utils import dedent

from lidarup_jax.data.datasets import BUILDERS, CLI_NAMES, ManualDownloadError, prepare_dataset
from lidarup_jax.data.scans import BadScanError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m lidarup_jax.data.prepare",
        description="Project a manually downloaded LiDAR dataset to range images and store it as TFDS array_record.",
    )
    p.add_argument("dataset", choices=CLI_NAMES, help="which dataset")
    p.add_argument("--manual-dir", help="folder holding the downloaded, extracted data (see --show-instructions)")
    p.add_argument("--data-dir", help="TFDS data directory to write to")
    p.add_argument("--config", default=None, help="builder config (default: spherical_1024)")
    p.add_argument(
        "--on-error",
        choices=("raise", "skip"),
        default="raise",
        help="bad scans: stop with an error naming the file (default) or leave them out and report them",
    )
    p.add_argument("--workers", type=int, default=1, help="processes projecting scans in parallel (default 1)")
    p.add_argument("--show-instructions", action="store_true", help="print what to download and where, then exit")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress")
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.show_instructions:
        print(dedent(BUILDERS[args.dataset].MANUAL_DOWNLOAD_INSTRUCTIONS))
        return 0
    if not args.manual_dir or not args.data_dir:
        print("error: --manual-dir and --data-dir are required", file=sys.stderr)
        return 2
    try:
        counts, skipped = prepare_dataset(
            args.dataset, args.manual_dir, args.data_dir, config=args.config, on_error=args.on_error,
            num_workers=args.workers,
        )
    except (ManualDownloadError, BadScanError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    name = BUILDERS[args.dataset].name
    print(f"{name}: prepared into {args.data_dir}")
    for split, n in counts.items():
        print(f"  {split}: {n} scans")
    if skipped:
        print(f"  skipped {len(skipped)} bad scan(s):")
        for msg in skipped[:20]:
            print(f"    {msg}")
        if len(skipped) > 20:
            print(f"    ... and {len(skipped) - 20} more")
    return 0


if __name__ == "__main__":
    sys.exit(main())

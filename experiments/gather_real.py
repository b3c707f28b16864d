"""Copy the real scans of the scene split into a folder, verified, with their provenance.

    python -m experiments.gather_real --from /path/to/shared/data/lidar --to data/real
    python -m experiments.gather_real --from /path/to/lidar --to data/real --parts train val

The split is the packaged ``lidarup_jax/data/kitti_split.tsv`` (or ``--split FILE``): every
listed file of the chosen parts is checked against its size and sha256 *before* anything is
copied, then copied under the same relative path, and ``TO/PROVENANCE.tsv`` lists the gathered
files with their part, scene, licence and source lines. A file already at the destination with
the right hash is kept. Exit status 0 on success, 2 with a one-line-per-file message when a
source file is missing, truncated or has another hash.
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.gather_real",
        description="Copy the scene split's real scans into a folder, verify their sha256 and write PROVENANCE.tsv.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--from", dest="source", required=True, help="folder holding the scans (e.g. the shared lidar folder)")
    p.add_argument("--to", dest="dest", required=True, help="destination folder (created)")
    p.add_argument("--parts", nargs="+", default=["train", "val", "test"], help="parts of the split to gather")
    p.add_argument("--split", default=None, help="split file (default: the packaged kitti_split.tsv)")
    p.add_argument("--quiet", action="store_true", help="no per-file lines")
    return p


def main(argv=None) -> int:
    from lidarup_jax.data import splits

    args = build_parser().parse_args(argv)
    log = None if args.quiet else print
    try:
        entries = splits.read_split(args.split)
        paths = splits.gather(args.source, args.dest, parts=tuple(args.parts), entries=entries, log=log)
    except splits.SplitError as exc:
        print(f"gather_real: {str(exc).split(': ', 1)[-1]}", file=sys.stderr)
        return 2
    counts = Counter(e.part for e in entries if e.part in args.parts)
    print(f"gathered {len(paths)} scans into {args.dest} (" + ", ".join(f"{p} {counts[p]}" for p in args.parts) + "); PROVENANCE.tsv written")
    return 0


if __name__ == "__main__":
    sys.exit(main())

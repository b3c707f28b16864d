"""Regenerate every generated page, table and figure of the documentation, in one command.

    python -m experiments.gather_real --from ../shared/data/lidar --to data/real   # once
    python -m experiments.docs                       # everything below, in order
    python -m experiments.docs --only models ratios  # some of them
    python -m experiments.docs --list                # what each one runs and writes

Each generator is its own command (``python -m experiments.model_table`` and so on) and can run
alone; this one runs them in order as subprocesses with this interpreter, prints the time each
took, and stops at the first that fails (naming it and its exit status), so a page is never left
half-written by a later one. What is generated, and by what:

* ``models``: ``docs/models.md`` and README's model table (`experiments.model_table`);
* ``models_val``: ``docs/models_val.md``, the same table on the validation part;
* ``ratios``: ``docs/ratios.md``, every packaged model at 2x, 4x and 8x (`experiments.ratios`);
* ``real_scans``: ``docs/real_scans.md`` and ``docs/real_scans/`` (`experiments.report`);
* ``readme_figure``: ``docs/figures/readme_scan.png`` (`experiments.readme_figure`);
* ``other_sensors``: ``docs/other_sensors.md`` and its figures (`experiments.other_sensors`);
* ``campaign``: ``docs/campaign.md`` and its figure (`experiments.campaign report`).

``docs/noise_levels.md`` is a diagnosis that compares earlier models with the shipped one; its
page names the command and the checkpoints it compared, and it is not rerun here.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from dataclasses import dataclass

__all__ = ["Generator", "GENERATORS", "commands", "main"]


@dataclass(frozen=True)
class Generator:
    """One documentation generator: its name, the module it runs, its arguments and what it writes.

    ``args`` may hold ``{data_dir}`` and ``{shared}``, filled from this command's options."""

    name: str
    module: str
    args: tuple[str, ...]
    writes: str


GENERATORS = (
    Generator("models", "experiments.model_table", ("--data-dir", "{data_dir}"), "docs/models.md, README.md's model table"),
    Generator("models_val", "experiments.model_table", ("--data-dir", "{data_dir}", "--part", "val", "--out", "docs/models_val.md"),
              "docs/models_val.md (the validation part, which chose the settings)"),
    Generator("ratios", "experiments.ratios", ("--data-dir", "{data_dir}"), "docs/ratios.md"),
    Generator("real_scans", "experiments.report", ("--data-dir", "{data_dir}"), "docs/real_scans.md, docs/real_scans/"),
    Generator("readme_figure", "experiments.readme_figure", (), "docs/figures/readme_scan.png"),
    Generator("other_sensors", "experiments.other_sensors", ("--shared", "{shared}", "--out", "docs/other_sensors"),
              "docs/other_sensors.md, docs/other_sensors/"),
    Generator("campaign", "experiments.campaign", ("report",), "docs/campaign.md, docs/figures/campaign_curves.png"),
)  # fmt: skip


def commands(names, *, data_dir: str, shared: str, python: str = sys.executable) -> list[tuple[str, list[str]]]:
    """The (name, argv) of each named generator, in the order of `GENERATORS`.

    Raises ValueError naming the known generators when a name is unknown."""
    known = {g.name: g for g in GENERATORS}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"unknown generator(s) {unknown}; known: {list(known)}")
    chosen = [g for g in GENERATORS if g.name in set(names)]
    fill = {"data_dir": data_dir, "shared": shared}
    return [(g.name, [python, "-m", g.module, *(a.format(**fill) for a in g.args)]) for g in chosen]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.docs", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)  # fmt: skip
    p.add_argument("--only", nargs="+", metavar="NAME", default=None, help="run only these generators (see --list)")
    p.add_argument("--data-dir", default="data/real", help="the gathered real scans (python -m experiments.gather_real)")
    p.add_argument("--shared", default="../shared/data/lidar", help="the real scans of other sensors")
    p.add_argument("--list", action="store_true", help="print each generator's command and what it writes, run nothing")
    return p


def main(argv=None, run=subprocess.run, log=print) -> int:
    args = build_parser().parse_args(argv)
    names = args.only if args.only is not None else [g.name for g in GENERATORS]
    try:
        todo = commands(names, data_dir=args.data_dir, shared=args.shared)
    except ValueError as exc:
        log(f"experiments.docs: {exc}", file=sys.stderr)
        return 2
    writes = {g.name: g.writes for g in GENERATORS}
    if args.list:
        for name, argv_ in todo:
            log(f"{name}: {' '.join(argv_[1:])}  ->  {writes[name]}")
        return 0
    total = time.perf_counter()
    for name, argv_ in todo:
        start = time.perf_counter()
        log(f"experiments.docs: {name}: {' '.join(argv_[1:])}", flush=True)
        rc = run(argv_).returncode
        if rc != 0:
            log(f"experiments.docs: {name} failed (exit status {rc}); the generators after it did not run", file=sys.stderr)
            return 1
        log(f"experiments.docs: {name} done in {time.perf_counter() - start:.0f} s ({writes[name]})", flush=True)
    log(f"experiments.docs: {len(todo)} generator(s) in {time.perf_counter() - total:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

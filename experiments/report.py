"""Regenerate the real-scan report: the test part of the scene split, per scan and over scans,
both protocols, point metrics, and the spread of the sampled model over several seeds.

    python -m experiments.gather_real --from ../shared/data/lidar --to data/real   # once
    python -m experiments.report --data-dir data/real                            # writes docs/real_scans.md

Methods: ``nearest``, ``bilinear``, ``fill`` (interpolations), ``ours@N`` and ``ours@N/keep`` (the
packaged diffusion model, or ``--checkpoint``, at its own step count N = its config's
``sample_steps``, read with and without drops; one entry per ``--seeds`` seed, reported as mean ±
sample std over the seeds), and ``regress`` / ``regress/keep`` (the packaged one-pass regression model, or
``--regress-checkpoint``; deterministic). Every number is the evaluation package's
(`lidarup_jax.evaluation.evaluate`) on one scan at a time; "all scans" is the mean over scans,
the package's own reduction. A qualitative figure of the first scan (input / interpolations /
ours / regression / truth) is written by `experiments.evaluate` into ``--figures``.
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from lidarup_jax.data.sources import BinDirectorySource
from lidarup_jax.data.splits import split_files
from lidarup_jax.evaluation import EvalSettings, evaluate
from lidarup_jax.model.checkpoint import default_checkpoint_path, restore_params

PROTOCOLS = ("masked", "seed")
COLUMNS = (("depth MAE [m]", "depth_mae_m", "{:.3f}"), ("Chamfer [m]", "chamfer_mean_m", "{:.3f}"),
           ("voxel F1", "voxel_tulip_f1", "{:.3f}"), ("refl. MAE", "reflectance_mae", "{:.4f}"))  # fmt: skip


def rows(steps: int) -> tuple[str, ...]:
    """The report's entries for a diffusion model sampled with ``steps`` steps."""
    return ("nearest", "bilinear", "fill", f"ours@{steps}", f"ours@{steps}/keep", "regress", "regress/keep")


def labels(steps: int) -> dict:
    n = f"{steps} step" + ("s" if steps != 1 else "")
    return {"fill": "`fill` (validity-aware linear)", f"ours@{steps}": f"diffusion model, {n} (drops)",
            f"ours@{steps}/keep": f"diffusion model, {n} (never drops)", "regress": "regression (drops)",
            "regress/keep": "regression (never drops)"}  # fmt: skip


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m experiments.report", description=__doc__.split("\n\n")[0])
    p.add_argument("--data-dir", required=True, help="folder of the split's scans (experiments.gather_real --to)")
    p.add_argument("--part", default="test", choices=("val", "test"), help="part of the scene split (default test)")
    p.add_argument("--checkpoint", default=None, help="diffusion model (default: the packaged one)")
    p.add_argument("--regress-checkpoint", default=None, help="regression model (default: the packaged one)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="sampling seeds of the diffusion model")
    p.add_argument("--ratio", type=int, default=4)
    p.add_argument("--max-scans", type=int, default=None, help="only the first N scans of the part (a quick check)")
    p.add_argument("--out", default="docs/real_scans.md", help="markdown report")
    p.add_argument("--figures", default="docs/real_scans", help="folder of the qualitative figure (experiments.evaluate)")
    return p


def score_scan(path: Path, diffusion, regression, seeds, ratio: int) -> dict:
    """{entry: {protocol: {metric: value or [value per seed]}}} of one scan."""
    source = BinDirectorySource.from_files([path], diffusion.config.image)
    models = {"regress": regression}
    steps = int(diffusion.config.sample_steps)
    out: dict = {}
    for i, seed in enumerate(seeds):
        methods = ("nearest", "bilinear", "fill", "ours", "regress") if i == 0 else ("ours",)
        settings = EvalSettings(ratio=ratio, methods=methods, steps=(steps,), seed=seed, example_scans=0, keep_reading=True)
        res = evaluate(source, settings, spec=diffusion.config.image, params=diffusion, models=models, progress=False).results
        for name, entry in res["methods"].items():
            slot = out.setdefault(name, {p: {} for p in PROTOCOLS})
            for p in PROTOCOLS:
                for _, key, _ in COLUMNS:
                    slot[p].setdefault(key, []).append(entry[p][key])
    return out


def _cell(values, fmt: str) -> str:
    if len(values) == 1:
        return fmt.format(values[0])
    return f"{fmt.format(statistics.fmean(values))} ± {fmt.format(statistics.stdev(values))}"


def _table(per_scan: dict, names: list[str], protocol: str, steps: int) -> list[str]:
    head = "| method | " + " | ".join(c for c, _, _ in COLUMNS) + " |"
    lines = [head, "|:--|" + "--:|" * len(COLUMNS)]
    for row in rows(steps):
        cells = []
        for _, key, fmt in COLUMNS:
            # mean over scans, per seed; then mean ± std over seeds
            per_seed = list(zip(*(per_scan[n][row][protocol][key] for n in names)))
            cells.append(_cell([statistics.fmean(v) for v in per_seed], fmt))
        lines.append(f"| {labels(steps).get(row, row)} | " + " | ".join(cells) + " |")
    return lines


def _per_scan_table(per_scan: dict, names: list[str], steps: int) -> list[str]:
    lines = ["| scan | fill masked | diffusion (keep) masked | regression (keep) masked | fill seed | diffusion seed | regression seed |",
             "|:--|--:|--:|--:|--:|--:|--:|"]  # fmt: skip
    ours = f"ours@{steps}"
    for n in names:
        m = per_scan[n]
        get = lambda row, p: _cell(m[row][p]["depth_mae_m"], "{:.3f}")  # noqa: E731
        lines.append(f"| {n} | {get('fill', 'masked')} | {get(ours + '/keep', 'masked')} | {get('regress/keep', 'masked')} | "
                     f"{get('fill', 'seed')} | {get(ours, 'seed')} | {get('regress', 'seed')} |")  # fmt: skip
    return lines


def render(per_scan: dict, part: str, seeds, ratio: int, files, steps: int = 8) -> str:
    names = list(per_scan)
    lines = [
        f"# Real scans of unseen places: the {part} part of the scene split",
        "",
        "Generated by `python -m experiments.report` (do not edit by hand). Scans: "
        + ", ".join(f"`{Path(f).name}`" for f in files) + f" (`lidarup_jax/data/kitti_split.tsv`, part `{part}`).",
        f"{ratio}× (rows 0, {ratio}, {2 * ratio}, … kept). Diffusion model: mean ± std over seeds {list(seeds)}; the other methods",
        "are deterministic. `masked`: generated pixels whose truth has a return; `seed`: every pixel. Point metrics on",
        "the generated rows' points (`masked`) or the whole cloud (`seed`); voxel F1 on 0.1 m voxels.",
        "",
    ]
    for protocol in PROTOCOLS:
        lines += [f"## Protocol `{protocol}`, mean over scans", ""] + _table(per_scan, names, protocol, steps) + [""]
    lines += ["## Depth MAE [m] per scan", ""] + _per_scan_table(per_scan, names, steps) + [""]
    return "\n".join(lines)


def write_figure(first_scan: Path, args, regress_path: Path, diffusion_path: Path, steps: int = 8) -> None:
    from experiments import evaluate as evaluate_script

    evaluate_script.main(["--checkpoint", str(diffusion_path), "--regress-checkpoint", str(regress_path),
                          "--scan-files", str(first_scan), "--methods", "bilinear", "fill", "ours", "regress", "--steps", str(steps),
                          "--figure-scans", "1", "--no-point-metrics", "--quiet", "--out", args.figures])  # fmt: skip


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    diffusion_path = Path(args.checkpoint) if args.checkpoint else default_checkpoint_path()
    regress_path = Path(args.regress_checkpoint) if args.regress_checkpoint else default_checkpoint_path(model="regression")
    try:
        files = split_files(args.part, args.data_dir)[: args.max_scans]
    except ValueError as exc:
        print(f"error: {exc} (gather them with python -m experiments.gather_real)", file=sys.stderr)
        return 2
    diffusion, regression = restore_params(diffusion_path), restore_params(regress_path)
    per_scan = {}
    for f in files:
        print(f"scoring {f.name} ...", file=sys.stderr)
        per_scan[f.name] = score_scan(f, diffusion, regression, args.seeds, args.ratio)
    steps = int(diffusion.config.sample_steps)
    text = render(per_scan, args.part, args.seeds, args.ratio, files, steps)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text + "\n")
    write_figure(files[0], args, regress_path, diffusion_path, steps)
    print(f"wrote {out} and the figure in {args.figures}/figures")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Evaluate LiDAR upsampling: interpolation baselines, our conditional model, R2DM's RePaint.

Examples::

    # the paper's Table II / Fig. 4 layout on a directory of KITTI-format .bin scans
    python -m experiments.evaluate --checkpoint runs/c/checkpoints --r2dm-checkpoint runs/r2dm/checkpoints \\
        --scans-dir /data/kitti360/test --ratio 4 --steps 1 2 4 8 \\
        --methods nearest bilinear bicubic ours r2dm --out eval/kitti360

    # held-out scenes of the built-in generator (SyntheticSource seed 1000 + --seed; training uses 1 + seed)
    python -m experiments.evaluate --checkpoint runs/tiny/checkpoints --synthetic 16 --out eval/synthetic

    # a prepared TFDS dataset; SemanticKITTI labels give "IoU % (labels)" when a segmenter is given
    python -m experiments.evaluate --checkpoint CKPT --dataset semantickitti --data-dir /data/tfds \\
        --split validation --segmenter mypkg.rangenet:segment --out eval/skitti

    # uncertainty: 8 samples per scan, mean, and the mean with pixels whose depth std > 5 % dropped
    python -m experiments.evaluate --checkpoint CKPT --synthetic 16 --steps 8 --samples 8 --filter-std 0.05 --out eval/unc

Writes ``OUT/results.json`` (``methods -> entry -> protocol -> metric``, plus ``meta``),
``OUT/results.md`` (one Table-II-style table per protocol) and ``OUT/figures/``:
``steps_seed.png`` / ``steps_masked.png`` (metrics versus sampling steps, Fig. 4 style) and
``scan_XX.png`` (input / baselines / ours / R2DM / ground truth for the first scans).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from lidarup_jax import evaluation
from lidarup_jax.data import sources
from lidarup_jax.evaluation import viz
from lidarup_jax.evaluation.methods import METHODS
from lidarup_jax.evaluation.settings import SYNTHETIC_SEED_OFFSET, EvalSettings
from lidarup_jax.geometry.projection import image_to_points
from lidarup_jax.geometry.sensors import get_sensor, sparse_spec
from lidarup_jax.model.checkpoint import CheckpointError, restore_params
from lidarup_jax.model.config import ImageSpec
from lidarup_jax.regression import is_regression_model

DEFAULT_STEPS = (1, 2, 4, 8)


def build_parser() -> argparse.ArgumentParser:
    """The command's arguments: models and scans, methods and sampling, metrics and output."""
    p = argparse.ArgumentParser(
        prog="python -m experiments.evaluate",
        description="Evaluate range-image upsampling under the 'seed' (authors' code) and 'masked' (paper's text) protocols.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    _add_inputs(p)
    _add_methods(p)
    _add_metrics_and_output(p)
    return p


def _add_inputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("--checkpoint", default=None, help="conditional model (method 'ours'): a lidarup-jax checkpoint directory")
    p.add_argument("--r2dm-checkpoint", default=None, help="unconditional model (method 'r2dm', RePaint)")
    p.add_argument("--regress-checkpoint", default=None, help="supervised one-pass model (method 'regress', python -m experiments.regress)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--synthetic", type=int, metavar="N", help="N held-out scans of the built-in generator (seed 1000 + --seed)")
    src.add_argument("--scans-dir", metavar="DIR", help="directory of KITTI-format .bin scans (searched recursively); "
                     "SemanticKITTI .label files beside them or in ../labels are used for IoU")  # fmt: skip
    src.add_argument("--scan-files", nargs="+", metavar="FILE", help="explicit scan files (e.g. a held-out split across directories); "
                     "SemanticKITTI .label files beside them are used as for --scans-dir")  # fmt: skip
    src.add_argument("--dataset", metavar="NAME", help="prepared TFDS dataset (kitti360, kitti_raw, semantickitti, synlidar)")
    p.add_argument("--data-dir", default=None, help="TFDS data dir for --dataset")
    p.add_argument("--split", default="test", help="TFDS split for --dataset")
    p.add_argument("--sensor", default="hdl64e", help="projection of raw scans when no checkpoint fixes the image size")
    p.add_argument("--max-scans", type=int, default=None, help="evaluate at most this many scans (the first ones)")
    p.add_argument("--skip-bad", action="store_true", help="leave out unreadable scans (counted) instead of stopping")


def _add_methods(p: argparse.ArgumentParser) -> None:
    p.add_argument("--seed", type=int, default=0, help="base seed of sampling keys (and of --synthetic's scenes)")
    p.add_argument("--ratio", type=int, default=4, help="row upsampling factor (sparse input = rows 0, r, 2r, ...)")
    p.add_argument("--steps", type=int, nargs="+", default=list(DEFAULT_STEPS), help="sampling steps of 'ours' (one entry each)")
    p.add_argument("--methods", nargs="+", default=None,
                   help="methods in table order (default: nearest bilinear bicubic fill, plus ours / r2dm when their checkpoint is given)")  # fmt: skip
    p.add_argument("--batch-size", type=int, default=4, help="scans per sampler call (results do not depend on it)")
    p.add_argument("--samples", type=int, default=1, help="samples per scan for the uncertainty entries (>= 2 to enable)")
    p.add_argument("--keep-reading", action="store_true", help="also score 'ours' without drops (entries ours@N/keep): "
                   "a model with a validity channel then keeps every generated surface")  # fmt: skip
    p.add_argument("--filter-std", type=float, default=None,
                   help="drop generated pixels whose depth std exceeds this fraction of their depth (needs --samples >= 2)")  # fmt: skip
    p.add_argument("--repaint-steps", type=int, default=32, help="RePaint outer steps of 'r2dm'")
    p.add_argument("--resamples", type=int, default=10, help="RePaint resamples per step")
    p.add_argument("--jump", type=int, default=1, help="RePaint jump length")
    p.add_argument("--domain", default="normalized", choices=("normalized", "metric_valid"), help="interpolation domain of the baselines")


def _add_metrics_and_output(p: argparse.ArgumentParser) -> None:
    p.add_argument("--segmenter", default=None, help="module:function or file.py:function: img (B,H,W,2) -> labels (B,H,W)")
    p.add_argument("--no-point-metrics", action="store_true", help="skip Chamfer / voxel / F-score (KD-trees)")
    p.add_argument("--voxel-size", type=float, default=0.1, help="voxel size of the voxel scores [m]")
    p.add_argument("--fscore-tau", type=float, default=0.1, help="F-score distance threshold [m]")
    p.add_argument("--workers", type=int, default=1, help="threads for nearest-neighbour queries (-1: all cores)")
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--figure-scans", type=int, default=3, help="qualitative panels for this many first scans")
    p.add_argument("--no-figures", action="store_true", help="write no PNG figures")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


class _Fail(Exception):
    """A user error: reported as one line."""


def _restore(path, flag):
    if not Path(path).exists():
        raise _Fail(f"{flag} {path}: no such checkpoint directory")
    try:
        return restore_params(path)
    except CheckpointError as exc:
        raise _Fail(f"{flag}: {exc}") from exc


def _methods(args) -> tuple[str, ...]:
    if args.methods is None:
        methods = ["nearest", "bilinear", "bicubic", "fill"]
        if args.checkpoint:
            methods.append("ours")
        if args.r2dm_checkpoint:
            methods.append("r2dm")
        if args.regress_checkpoint:
            methods.append("regress")
        return tuple(methods)
    unknown = [m for m in args.methods if m not in METHODS]
    if unknown:
        raise _Fail(f"unknown method(s) {', '.join(map(repr, unknown))}; known: {', '.join(METHODS)}")
    if "ours" in args.methods and not args.checkpoint:
        raise _Fail("method 'ours' needs --checkpoint (a conditional model)")
    if "r2dm" in args.methods and not args.r2dm_checkpoint:
        raise _Fail("method 'r2dm' needs --r2dm-checkpoint (an unconditional model)")
    if "regress" in args.methods and not args.regress_checkpoint:
        raise _Fail("method 'regress' needs --regress-checkpoint (a model of python -m experiments.regress)")
    return tuple(dict.fromkeys(args.methods))


def _build_source(args, spec, geometry):
    on_error = "skip" if args.skip_bad else "raise"
    if args.synthetic is not None:
        if args.synthetic < 1:
            raise _Fail("--synthetic needs at least 1 scan")
        if args.seed < 0:
            raise _Fail("--seed must be >= 0 with --synthetic")
        seed = SYNTHETIC_SEED_OFFSET + args.seed
        src = sources.SyntheticSource(args.synthetic, seed=seed, image_spec=geometry, on_error=on_error)
        return src, f"built-in generator, held-out seed {seed} ({args.synthetic} scans; training uses seed 1 + seed)"
    if args.scans_dir is not None:
        root = Path(args.scans_dir)
        if not root.is_dir():
            raise _Fail(f"--scans-dir {root}: no such directory")
        try:
            src = sources.BinDirectorySource(root, geometry, on_error=on_error)
        except FileNotFoundError as exc:
            raise _Fail(f"--scans-dir {root}: no .bin scans found") from exc
        except ValueError as exc:  # e.g. truncated files (listed by name); --skip-bad leaves them out
            raise _Fail(f"--scans-dir {root}: {exc}") from exc
        return src, f"{len(src)} .bin scans under {root}"
    if args.scan_files is not None:
        try:
            src = sources.BinDirectorySource.from_files(args.scan_files, geometry, on_error=on_error)
        except FileNotFoundError as exc:
            raise _Fail(f"--scan-files: {str(exc).split(': ', 1)[-1]}") from exc
        except ValueError as exc:
            raise _Fail(f"--scan-files: {exc}") from exc
        return src, f"{len(src)} scan files: " + ", ".join(Path(f).name for f in src.files)
    if args.data_dir is None:
        raise _Fail("--dataset needs --data-dir (where the TFDS dataset was prepared)")
    try:
        from lidarup_jax.data.datasets import BUILDERS, TfdsSource  # imports tensorflow_datasets: only for --dataset

        name = BUILDERS[args.dataset].name if args.dataset in BUILDERS else args.dataset
        src = TfdsSource(name, args.data_dir, args.split, on_error=on_error)
    except (FileNotFoundError, ValueError) as exc:
        raise _Fail(f"--dataset {args.dataset}: {exc}") from exc
    return src, f"{args.dataset} [{args.split}] ({len(src)} scans) from {args.data_dir}"


def prepare(args) -> dict:
    """Validate the arguments and load everything; raises _Fail with a one-line message."""
    methods = _methods(args)
    for flag, value in (("--ratio", args.ratio), ("--batch-size", args.batch_size), ("--samples", args.samples)):
        if value < 1:
            raise _Fail(f"{flag} must be >= 1, got {value}")
    if any(s < 1 for s in args.steps):
        raise _Fail(f"--steps must all be >= 1, got {args.steps}")
    if args.filter_std is not None and args.samples < 2:
        raise _Fail("--filter-std needs --samples >= 2 (the spread of one sample is 0)")
    params = _restore(args.checkpoint, "--checkpoint") if "ours" in methods else None
    r2dm = _restore(args.r2dm_checkpoint, "--r2dm-checkpoint") if "r2dm" in methods else None
    regress = _restore(args.regress_checkpoint, "--regress-checkpoint") if "regress" in methods else None
    if regress is not None and not is_regression_model(regress):
        raise _Fail(f"--regress-checkpoint {args.regress_checkpoint} is not a regression model (python -m experiments.regress)")
    notes = []
    if params is not None and params.config.masks.unconditional:
        notes.append(f"note: --checkpoint {args.checkpoint} is an unconditional model; 'ours' expects a conditional one")
    if r2dm is not None and not r2dm.config.masks.unconditional:
        notes.append(f"note: --r2dm-checkpoint {args.r2dm_checkpoint} is a conditional model; R2DM's baseline is unconditional")
    if params is not None and "upsample" in params.config.masks.families and args.ratio not in params.config.masks.upsample_factors:
        notes.append(f"note: the model was trained for {params.config.masks.upsample_factors}x upsampling, evaluated at {args.ratio}x")
    try:
        sensor = get_sensor(args.sensor)
    except ValueError as exc:
        raise _Fail(f"--sensor: {exc}") from exc
    specs = [p.config.image for p in (params, r2dm, regress) if p is not None]
    if any(other != specs[0] for other in specs[1:]):
        raise _Fail(f"the checkpoints have different image specs: {specs}")
    spec: ImageSpec = specs[0] if specs else sensor.image_spec
    geometry = sensor if sensor.image_spec == spec else spec
    if spec.height % args.ratio:
        raise _Fail(f"image height {spec.height} is not divisible by --ratio {args.ratio}")
    try:
        settings = EvalSettings(
            ratio=args.ratio, methods=methods, steps=tuple(dict.fromkeys(args.steps)), seed=args.seed,
            batch_size=args.batch_size, samples=args.samples, filter_std=args.filter_std,
            repaint_steps=args.repaint_steps, resamples=args.resamples, jump=args.jump,
            interpolation_domain=args.domain, point_metrics=not args.no_point_metrics, voxel_size=args.voxel_size,
            fscore_tau=args.fscore_tau, max_scans=args.max_scans, example_scans=0 if args.no_figures else args.figure_scans,
            workers=args.workers, keep_reading=args.keep_reading,
        )  # fmt: skip
    except ValueError as exc:
        raise _Fail(str(exc).split(": ", 1)[-1]) from exc
    segmenter = None
    if args.segmenter:
        try:
            segmenter = evaluation.load_segmenter(args.segmenter, spec)
        except ValueError as exc:
            raise _Fail(f"--segmenter: {exc}") from exc
    source, description = _build_source(args, spec, geometry)
    return {
        "settings": settings, "params": params, "r2dm": r2dm, "regress": regress, "spec": spec, "geometry": geometry,
        "segmenter": segmenter, "source": source, "description": description, "notes": notes,
    }  # fmt: skip


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------

_STEP_METRICS = (
    ("depth_mae_m", "depth MAE [m]", True),
    ("depth_rmse_m", "depth RMSE [m]", True),
    ("reflectance_mae", "reflectance MAE", True),
    ("reflectance_rmse", "reflectance RMSE", True),
    ("chamfer_mean_m", "Chamfer [m]", True),
    ("voxel_tulip_f1", "voxel F1 (0.1 m)", False),
    ("miou_pct", "IoU [%]", False),
    ("miou_gt_labels_pct", "IoU vs labels [%]", False),
)


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and v is not None and math.isfinite(v)


def steps_figure(results: dict, protocol: str):
    """Fig. 4 style: one subplot per metric; ours versus steps, baselines as horizontal lines,
    R2DM as a point at its number of network evaluations. Error metrics on a log axis."""
    from matplotlib import ticker  # figures only: --no-figures runs do not need matplotlib
    from matplotlib.figure import Figure

    methods = results["methods"]
    ours = sorted(((e["info"]["steps"], e) for n, e in methods.items() if e["info"].get("method") == "ours" and "summary" not in e["info"]),
                  key=lambda t: t[0])  # fmt: skip
    means = sorted(((e["info"]["steps"], e) for n, e in methods.items() if e["info"].get("summary") == "mean"), key=lambda t: t[0])
    baselines = [(n, e) for n, e in methods.items() if e["info"].get("group") == "interpolation"]
    r2dm = methods.get("r2dm")
    if not ours and r2dm is None:
        return None  # nothing is sampled: no steps axis
    shown = [m for m in _STEP_METRICS if any(_finite(e[protocol].get(m[0])) for e in methods.values())]
    if not shown:
        return None
    cols = min(4, len(shown))
    rows = math.ceil(len(shown) / cols)
    fig = Figure(figsize=(4.2 * cols, 3.4 * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    colors = {"nearest": "tab:gray", "bilinear": "tab:olive", "bicubic": "tab:cyan"}
    for ax, (key, label, log_scale) in zip(axes, shown):
        xs = []
        if ours:
            x = [s for s, _ in ours]
            y = [e[protocol].get(key) for _, e in ours]
            ax.plot(x, [v if _finite(v) else float("nan") for v in y], "o-", color="tab:red", label="ours")
            xs += x
        if means:
            x = [s for s, _ in means]
            y = [e[protocol].get(key) for _, e in means]
            k = means[0][1]["info"]["samples"]
            ax.plot(x, [v if _finite(v) else float("nan") for v in y], "s--", color="tab:purple", label=f"ours, mean of {k} samples ({k}x the NFE)")
            xs += x
        if r2dm is not None and _finite(r2dm[protocol].get(key)):
            nfe = r2dm["info"]["nfe"]
            ax.plot([nfe], [r2dm[protocol][key]], "D", color="tab:blue", label=f"R2DM ({nfe} NFE)")
            xs.append(nfe)
        for name, e in baselines:
            v = e[protocol].get(key)
            if _finite(v):
                ax.axhline(v, linestyle=":", color=colors.get(name, "k"), label=name)
        if xs:
            ax.set_xscale("log", base=2)
            ticks = sorted(set(xs))
            ax.set_xticks(ticks)
            ax.set_xticklabels([str(t) for t in ticks], fontsize=7)
        vals = [e[protocol].get(key) for e in methods.values()]
        if log_scale and all(v is None or not _finite(v) or v > 0 for v in vals):
            ax.set_yscale("log")
            ax.yaxis.set_major_locator(ticker.LogLocator(base=10, subs=(1.0, 2.0, 5.0)))
            ax.yaxis.set_major_formatter(ticker.FuncFormatter(lambda v, _: f"{v:g}"))
            ax.yaxis.set_minor_formatter(ticker.NullFormatter())
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("sampling steps = network evaluations per scan", fontsize=7)
        ax.tick_params(labelsize=7)
        ax.grid(True, which="both", alpha=0.3)
    for ax in axes[len(shown):]:
        ax.set_visible(False)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=min(len(labels), 6), fontsize=8)
    meta = results.get("meta", {})
    fig.suptitle(f"{meta.get('settings', {}).get('ratio', '?')}x upsampling, protocol '{protocol}', "
                 f"{meta.get('num_scans', '?')} scans", fontsize=10)  # fmt: skip
    return fig


def _display_name(name: str, info: dict) -> str:
    if info.get("method") == "ours":
        label = f"ours, {info['steps']} steps"
        if info.get("samples"):
            label += f", mean of {info['samples']}"
        if info.get("summary") == "mean, filtered":
            label += f", std filter {info['filter_std']:g}"
        return label
    return {"r2dm": "R2DM (RePaint)", "regress": "regression (1 pass)", "regress/keep": "regression, no drop"}.get(name, name)


def qualitative_figure(example: dict, results: dict, spec, ratio: int):
    """Input / baselines / ours (most steps) / R2DM / ground truth: range, reflectance and BEV."""
    methods = results["methods"]
    preds = example["preds"]
    chosen = [n for n, e in methods.items() if e["info"].get("group") == "interpolation"]
    ours = [n for n, e in methods.items() if e["info"].get("method") == "ours" and "summary" not in e["info"]]
    if ours:
        chosen.append(max(ours, key=lambda n: methods[n]["info"]["steps"]))
    chosen += [n for n, e in methods.items() if e["info"].get("summary") == "mean, filtered"][-1:]
    if "r2dm" in methods:
        chosen.append("r2dm")
    if "regress" in methods:
        chosen.append("regress")
    sparse = np.asarray(example["gt"])[::ratio]
    s_spec = sparse_spec(spec, ratio)
    in_name = f"input ({sparse.shape[0]}x{sparse.shape[1]})"
    images = {in_name: sparse}
    specs = {in_name: s_spec}
    points = {in_name: image_to_points(sparse, s_spec)}
    for n in chosen:
        label = _display_name(n, methods[n]["info"])
        images[label] = preds[n]
        specs[label] = spec
        points[label] = image_to_points(preds[n], spec)
    gt_name = f"ground truth ({example['gt'].shape[0]}x{example['gt'].shape[1]})"
    images[gt_name] = example["gt"]
    specs[gt_name] = spec
    points[gt_name] = image_to_points(example["gt"], spec)
    order = [in_name, gt_name] + [n for n in points if n not in (in_name, gt_name)]
    points = {n: points[n] for n in order}
    return _compose(images, specs, points, title=f"scan {example['index']}: {example['name']}", reference=gt_name)


def _compose(images: dict, specs: dict, points: dict, *, title: str, reference: str, per_row: int = 4, extent: float = 40.0):
    """Range / reflectance rows (`viz.range_image_panel`) above a grid of bird's-eye views
    (`viz.bev_panel`, `per_row` clouds a row). Every view is recoloured to one height scale,
    the 1st-99th percentile of the `reference` cloud's z (the ground truth)."""
    from matplotlib.collections import PathCollection  # figures only (see steps_figure)
    from matplotlib.figure import Figure

    names = list(points)
    groups = [names[i:i + per_row] for i in range(0, len(names), per_row)]
    width = 14.0
    top_h = 2 * len(images) * 2.05
    bev_h = (width - 1.0) / per_row + 0.5
    fig = Figure(figsize=(width, top_h + bev_h * len(groups) + 0.4), layout="constrained")
    subs = fig.subfigures(1 + len(groups), 1, height_ratios=[top_h] + [bev_h] * len(groups))
    viz.range_image_panel(images, specs, fig=subs[0])
    z = np.asarray(points[reference])[:, 2]
    lo, hi = (float(v) for v in np.percentile(z, [1.0, 99.0])) if z.size else (-2.0, 1.0)
    for sub, group in zip(subs[1:], groups):
        viz.bev_panel({n: points[n] for n in group}, extent=extent, point_size=0.6, fig=sub)
        for ax in sub.axes:
            for coll in ax.collections:
                if isinstance(coll, PathCollection):
                    coll.set_clim(lo, max(hi, lo + 1e-3))  # the colour bar follows its mappable
    fig.suptitle(title, fontsize=10)
    return fig


def write_figures(output, out_dir: Path, spec, ratio: int, log) -> list[Path]:
    try:
        import matplotlib  # noqa: F401 - figures only (see steps_figure)
    except ImportError:
        log("matplotlib is not installed: figures skipped (pip install matplotlib)")
        return []
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for protocol in ("seed", "masked"):
        fig = steps_figure(output.results, protocol)
        if fig is not None:
            written.append(viz.save_figure(fig, fig_dir / f"steps_{protocol}.png"))
    for k, example in enumerate(output.examples):
        fig = qualitative_figure(example, output.results, spec, ratio)
        written.append(viz.save_figure(fig, fig_dir / f"scan_{k:02d}.png", dpi=100, palette=True))
    return written


# --------------------------------------------------------------------------------------------
# Entry point
# --------------------------------------------------------------------------------------------


def run(args):
    """Evaluate as `args` says; returns (EvalOutput, {"json", "markdown", "figures"} paths)."""
    def log(msg):
        tqdm.write(msg, file=sys.stderr)

    ctx = prepare(args)
    for note in ctx["notes"]:
        log(note)
    s = ctx["settings"]
    spec = ctx["spec"]
    log(f"evaluating {', '.join(s.methods)} at {s.ratio}x on {ctx['description']} ({spec.height}x{spec.width})")
    try:
        output = evaluation.evaluate(
            ctx["source"], s, spec=spec, geometry=ctx["geometry"], params=ctx["params"], r2dm_params=ctx["r2dm"],
            models={"regress": ctx["regress"]}, segmenter=ctx["segmenter"], progress=not args.quiet, log=log, source_description=ctx["description"],
        )  # fmt: skip
    except ValueError as exc:  # bad scans (the message names the file), shape mismatches
        raise _Fail(str(exc)) from exc
    out_dir = Path(args.out)
    paths = evaluation.write_results(output, out_dir)
    paths["figures"] = [] if args.no_figures else write_figures(output, out_dir, spec, s.ratio, log)
    print(evaluation.results_to_markdown(output.results))
    log(f"wrote {paths['json']}, {paths['markdown']}" + (f" and {len(paths['figures'])} figures in {out_dir / 'figures'}" if paths["figures"] else ""))
    return output, paths


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        run(args)
    except _Fail as exc:
        raise SystemExit("evaluate: error: " + " ".join(str(exc).split())) from None
    return 0


if __name__ == "__main__":
    sys.exit(main())

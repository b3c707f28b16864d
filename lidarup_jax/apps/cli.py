"""The ``lidarup`` command: upsample LiDAR scans, draw them, inspect and convert checkpoints.

    lidarup upsample scans/ -o dense/ --sensor hdl32e --ratio 2          # a real 32-beam sensor
    lidarup upsample kitti/000000.bin -o out/ --mode thin --ratio 4 --report
    lidarup upsample scans/ -o dense/ --sensor hdl32e --ratio 2 --samples 4 --format ply
    lidarup show dense/scan.ply -o pics/ --sensor hdl32e --ratio 2
    lidarup show --compare scans/scan.pcd.bin dense/scan.bin -o pics/ --sensor hdl32e --ratio 2
    lidarup info [CKPT]
    lidarup convert-r2dm r2dm.pth converted/ [--weights] [--conditional]

Two situations (``--mode``; the default ``auto`` picks sparse when the sensor has fewer beams
than the model has rows, thin when it has as many):

* ``sparse``: the scans come from a sensor with few beams (``--sensor``). Each scan is
  projected onto the sensor's own beam layout (H_s rows) and upsampled ``--ratio`` r times in
  rows, to a dense grid of H_s * r rows in which row k*r is real beam k and the r - 1 rows after
  it lie at elevations interpolated between beam k and beam k+1 (after the last beam, the last
  spacing is continued): `dense_sensor`. The model's image must have exactly that many rows;
  its width is used as the number of columns. The model's ray-angle table
  (``ModelParams.coords``) is replaced by the dense grid's ``ray_angles`` unless that grid is the
  one the model was trained on. The output holds every original point plus the points of the
  generated rows.
* ``thin``: the scans are dense (e.g. KITTI HDL-64E); every r-th beam (rows 0, r, 2r, ... of the
  range image) is kept, the others are generated, for evaluation against the scan itself. The
  output holds the original points on kept rows plus the generated points; ``--report`` prints
  the depth error of the generated rows against the scan.

Range images use the model's depth limits (``config.image.min_depth`` / ``max_depth``) so the
network sees the normalisation it was trained with; original points outside them are still
written unchanged. Exit status: 0 when every file succeeded, 1 when some file failed (each is
reported on one line and skipped), 2 for a usage, checkpoint or configuration error (one line on
stderr, nothing written). Set ``LIDARUP_DEBUG=1`` to get tracebacks instead.

This module holds the parser, the entry point and ``info`` / ``convert-r2dm``; the other
sub-commands live in `lidarup_jax.apps` (files, recordings and captures, show).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import Optional, Sequence

from lidarup_jax.apps.common import (  # noqa: F401 - re-exported: these lived here before lidarup_jax.apps
    EXIT_ERROR,
    EXIT_FILES_FAILED,
    EXIT_OK,
    OUTPUT_FORMATS,
    PROG,
    CLIError,
    cli_message,
    collect_inputs,
    compile_cache_dir,
    load_model,
    one_line,
    positive,
    quiet_absl,
    report_maes,
)
from lidarup_jax.apps.robotics import upsample_capture_command, upsample_recording_command
from lidarup_jax.apps.show import show_pngs, show_rerun
from lidarup_jax.apps.upsample import upsample_files
from lidarup_jax.cloud import (  # noqa: F401 - re-exported: these lived here before lidarup_jax.cloud
    Geometry,
    GeometryError,
    Prepared,
    aggregate_samples,
    dense_elevations_deg,
    dense_sensor,
    describe_table,
    generated_points,
    model_coords,
    pixel_centre_directions,
    plan_geometry,
    prepare_model,
    prepare_scan,
    scan_keys,
    upsample_clouds,
)
from lidarup_jax.evaluation.viz import compose_dense_image  # noqa: F401 - re-exported (it lived here)
from lidarup_jax.geometry.sensors import SENSOR_NAMES
from lidarup_jax.io.captures import is_capture
from lidarup_jax.io.recordings import is_recording
from lidarup_jax.model.checkpoint import (
    default_checkpoint_path,  # noqa: F401 - re-exported (it lived here)
    read_meta,
)
from lidarup_jax.model.config import config_to_dict
from lidarup_jax.model.params import count_parameters
from lidarup_jax.r2dm import convert_to_directory

__all__ = [
    "CLIError",
    "Geometry",
    "main",
    "build_parser",
    "collect_inputs",
    "default_checkpoint_path",
    "dense_elevations_deg",
    "dense_sensor",
    "plan_geometry",
    "model_coords",
    "prepare_scan",
    "aggregate_samples",
    "generated_points",
    "pixel_centre_directions",
    "compile_cache_dir",
    "compose_dense_image",
]


# --------------------------------------------------------------------------------------------
# lidarup upsample / show: dispatch to lidarup_jax.apps
# --------------------------------------------------------------------------------------------


def model_steps(model: str, checkpoint=None) -> int:
    """The step count a packaged model (or ``checkpoint``) samples with by default: its config's
    ``sample_steps`` (8 for a model trained with the paper's configs; the step count a campaign
    chose on validation)."""
    path = checkpoint if checkpoint is not None else default_checkpoint_path(model=model)
    try:
        with quiet_absl():
            return int(read_meta(path)["config"].get("sample_steps", 8))
    except (FileNotFoundError, ValueError, KeyError) as exc:
        if checkpoint is not None:
            return 8  # restoring it reports what is wrong with it
        raise CLIError(f"--model {model}: {one_line(exc)}") from None


def _cmd_upsample(args) -> int:
    if args.steps is None and args.model != "regression":  # the model's own step count (its config's sample_steps)
        args.steps = model_steps(args.model, args.checkpoint)
    args.steps = 8 if args.steps is None else args.steps
    if args.model == "regression" and args.samples:
        raise CLIError("--samples: the regression model is deterministic (one network pass); leave --samples out")
    if any(is_capture(p) for p in args.inputs):  # Velodyne / Ouster .pcap: decoded into revolutions
        return upsample_capture_command(args)
    positive("--steps", args.steps)
    positive("--ratio", args.ratio, 2)
    positive("--batch-size", args.batch_size)
    positive("--samples", args.samples, 2)
    if any(is_recording(p) for p in args.inputs):  # ROS bags / MCAP: recording in, recording out
        return upsample_recording_command(args)
    return upsample_files(args)


def _cmd_show(args) -> int:
    return show_rerun(args) if args.rerun else show_pngs(args)


# --------------------------------------------------------------------------------------------
# lidarup info / convert-r2dm
# --------------------------------------------------------------------------------------------


def _cmd_info(args) -> int:
    params, path = load_model(args.checkpoint)
    with quiet_absl():
        meta = read_meta(path)
    cfg = params.config
    n = count_parameters(params)
    if args.json:
        print(json.dumps({"checkpoint": str(path), "step": meta.get("step"), "parameters": n,
                          "config": config_to_dict(cfg), "extra": meta.get("extra")}, indent=2))
        return EXIT_OK
    m, s = cfg.model, cfg.image
    print(f"checkpoint: {path} (step {meta.get('step')}, {meta.get('format')})")
    print(f"config: {cfg.name}; image {s.height}x{s.width}, {describe_table(s)}, depth {s.min_depth:g}-{s.max_depth:g} m")
    print(f"network: base {m.base_channels}, multipliers {list(m.channel_multipliers)}, {_blocks_text(m)} block(s)/level, "
          f"attention {list(m.attention_levels)}, coords {m.coord_encoding}, {m.compute_dtype}, prior {m.prior}")
    d = cfg.diffusion
    print(f"diffusion: {d.prediction}-prediction, {d.sampler} sampler, log-SNR [{d.logsnr_min:g}, {d.logsnr_max:g}]")
    masks = "unconditional" if cfg.masks.unconditional else f"{', '.join(cfg.masks.families)}, ratios {list(cfg.masks.upsample_factors)}"
    print(f"trained masks: {masks}; evaluated at ratio {cfg.eval_ratio}, {cfg.sample_steps} steps")
    print(f"parameters: {n:,} ({n * 4 / 2**20:.1f} MiB as float32)")
    if meta.get("extra"):
        print("extra: " + json.dumps(meta["extra"], sort_keys=True))
    print("full config: " + json.dumps(config_to_dict(cfg), sort_keys=True))
    return EXIT_OK


def _blocks_text(m) -> str:
    """Residual blocks per level: "3", or "[1, 2, 1, 2]" for per-level counts."""
    n = m.num_res_blocks
    return str(n) if isinstance(n, int) else str(list(n))


def _cmd_convert(args) -> int:
    if not Path(args.checkpoint).is_file():
        raise CLIError(f"{args.checkpoint}: no such file")
    try:
        with quiet_absl():
            summary = convert_to_directory(args.checkpoint, args.outdir, use_ema=not args.weights,
                                           conditional=True if args.conditional else None)
    except (ValueError, OSError) as exc:
        raise CLIError(one_line(exc)) from None
    print(summary)
    return EXIT_OK


# --------------------------------------------------------------------------------------------
# Parser and entry point
# --------------------------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors."""

    def error(self, message):
        self.exit(EXIT_ERROR, f"{self.prog}: error: {one_line(message)} (see {self.prog} --help)\n")


_UPSAMPLE_HELP = """\
Upsample LiDAR scans in rows with a conditional diffusion model.

Inputs: KITTI .bin (N,4), nuScenes .pcd.bin (N,5), .pcd (ascii/binary), .ply, .npy, .npz, or
folders of them (searched recursively; sub-folders are mirrored under OUTDIR). Each output holds
x, y, z, intensity; ply/pcd/npz outputs add 'generated' (0 = original point, 1 = generated)
and, with --samples, 'uncertainty' (0 for original points, the std of the generated depth over
the samples in metres).

--mode sparse: the scans come from a real sensor with few beams (--sensor, e.g.
hdl32e). They are projected onto that sensor's own beams and upsampled --ratio times in rows:
the dense grid has ratio rows per beam, real beams at rows 0, r, 2r, ... and interpolated
elevations between (after the last beam the spacing continues). The model's image must have
beams x ratio rows (e.g. 32-beam hdl32e at --ratio 2 -> 64 rows); its width sets the columns.
Every original point is written, plus the generated rows.

--mode thin: the scans are dense (e.g. KITTI, --sensor hdl64e); only rows 0, r, 2r, ... of
each range image are given to the model and the rest is generated, for evaluation against the
scan itself (--report prints the depth error of the generated rows and of bilinear
interpolation). The output holds the original points on kept rows plus the generated ones.

--mode auto (default) picks sparse when --sensor has fewer beams than the model has rows and
thin when it has as many; --ratio defaults to model rows / beams (sparse) or the model's
evaluation ratio (thin). With the packaged 64-row model: --sensor hdl32e -> sparse x2,
--sensor vlp16 -> sparse x4, KITTI scans with --sensor hdl64e -> thin x4.
"""


PACKAGED_MODELS = ("diffusion", "regression")  # --model: `default_checkpoint_path(model=...)`
_RETIRED_MODELS = {"student": "the 1-step distilled student was retired (issue 29): the packaged diffusion model "
                   "samples in 1 step by default, its best step count on validation; use --model diffusion"}


def _model_name(value: str) -> str:
    """``--model``: argparse then checks ``PACKAGED_MODELS``; a retired model says why it is gone."""
    if value in _RETIRED_MODELS:
        raise argparse.ArgumentTypeError(f"{value!r}: {_RETIRED_MODELS[value]}")
    return value


def _sensor_names() -> str:
    return ", ".join(SENSOR_NAMES)


def _add_read_flags(parser) -> None:
    """The point-cloud file reading flags (`lidarup_jax.apps.common.READ_FLAGS`)."""
    parser.add_argument("--drop-nonfinite", action="store_true",
                        help="drop points with NaN/inf coordinates or reflectance (default: skip such a file)")
    parser.add_argument("--fill-reflectance", type=float, metavar="R",
                        help="constant reflectance in [0, 1] for files without a reflectance/intensity field")
    parser.add_argument("--reflectance-scale", type=float, metavar="S",
                        help="multiply the stored reflectance/intensity by S instead of the automatic scaling")
    parser.add_argument("--columns", type=int, choices=(4, 5),
                        help=".bin files: 4 (KITTI x, y, z, reflectance) or 5 (nuScenes, + ring) columns (default: detected)")


def build_parser() -> argparse.ArgumentParser:
    """The ``lidarup`` argument parser (sub-commands upsample, show, info, convert-r2dm)."""
    p = _Parser(prog=PROG, description="Fast LiDAR upsampling with conditional diffusion models (JAX).")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    sensors = _sensor_names()

    u = sub.add_parser("upsample", help="upsample scans (files or folders) into OUTDIR", description=_UPSAMPLE_HELP,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    u.add_argument("inputs", nargs="+", metavar="INPUT", help="point-cloud files or folders, or one Velodyne/Ouster .pcap "
                   "capture (each revolution becomes OUTDIR/<capture>_<index>.ply)")
    u.add_argument("-o", "--output", required=True, metavar="OUTDIR", help="output folder (created)")
    u.add_argument("--checkpoint", metavar="CKPT", help="lidarup-jax checkpoint directory (default: the packaged model)")
    u.add_argument("--model", type=_model_name, choices=PACKAGED_MODELS, default="diffusion",
                   help="packaged model used without --checkpoint: the conditional diffusion model (default) or the "
                   "one-pass regression model (deterministic: no --steps/--samples/--seed; the diffusion model is more accurate, docs/models.md)")
    u.add_argument("--mode", choices=("auto", "sparse", "thin"), default="auto",
                   help="sparse: a real sensor with few beams; thin: thin a dense scan; auto (default): sparse when "
                   "the sensor has fewer beams than the model has rows, thin when as many")
    u.add_argument("--sensor", default="hdl64e", help=f"sensor preset: {sensors} (default hdl64e)")
    u.add_argument("--ratio", type=int, help="row upsampling factor r (default: sparse mode model rows / sensor beams, "
                   "thin mode the model's evaluation ratio, 4 for the paper's configs)")
    u.add_argument("--steps", type=int, default=None, help="reverse diffusion steps (default: the model's own step "
                   "count, its config's sample_steps: 8 for the paper's configs, 1 for the packaged diffusion model)")
    u.add_argument("--format", choices=OUTPUT_FORMATS, help="output format (default: the input's; nuScenes .pcd.bin -> KITTI .bin)")
    u.add_argument("--meta", metavar="JSON", help="Ouster capture (.pcap): the sensor's metadata json (its beam angles "
                   "define the sensor); Velodyne captures need none (the model is read from the packets)")
    u.add_argument("--samples", type=int, metavar="K", help="draw K >= 2 samples per scan: mean as output, per-point 'uncertainty' field")
    u.add_argument("--dense", dest="reading", action="store_const", const="keep", default="drop",
                   help="keep every generated point: no 'no return' where the model expects the sensor to see nothing "
                   "(models that predict where returns are: regression, diffusion with a validity channel); default: "
                   "drop those points, as the sensor would")  # fmt: skip
    u.add_argument("--batch-size", type=int, default=4, metavar="N", help="scans per sampler call (default 4)")
    u.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    u.add_argument("--report", action="store_true", help="--mode thin: print depth MAE of generated rows vs the scan")
    u.add_argument("--compile-cache", metavar="DIR", help="JAX compilation cache folder, or 'off' "
                   "(default $LIDARUP_COMPILE_CACHE or ~/.cache/lidarup-jax/xla)")
    u.add_argument("-q", "--quiet", action="store_true", help="print only errors")
    u.add_argument("--topic", metavar="TOPIC", help="recordings (ROS 1 .bag, ROS 2 bag folder, .mcap; -o is then the "
                   "output recording): the PointCloud2 topic to upsample (default: the only one)")
    u.add_argument("--output-topic", metavar="TOPIC", help="recordings: topic of the upsampled clouds (default TOPIC_dense)")
    u.add_argument("--replace", action="store_true", help="recordings: write the upsampled clouds on TOPIC itself")
    _add_read_flags(u)
    u.set_defaults(handler=_cmd_upsample)

    s = sub.add_parser("show", help="draw range/reflectance images, bird's-eye and perspective views as PNGs",
                       description="Write PNGs: FILE_range.png (depth and reflectance images, colour bars in metres), "
                       "FILE_bev.png (bird's-eye view, +-50 m), FILE_view.png (perspective); with --compare IN OUT, "
                       "OUT_compare.png (input vs output side by side). Use --sensor/--ratio of the upsample run so "
                       "an output is drawn on its dense grid.")
    s.add_argument("files", nargs="*", metavar="FILE", help="point-cloud files or folders")
    s.add_argument("-o", "--output", metavar="OUTDIR", help="folder for the PNGs (created); with --rerun a .rrd file "
                   "(or a folder for view.rrd); without it --rerun opens the Rerun viewer")
    s.add_argument("--sensor", default="hdl64e", help=f"sensor preset for the range images: {sensors} (default hdl64e)")
    s.add_argument("--ratio", type=int, default=1, help="draw FILEs and the --compare output on the sensor's grid with r rows per beam")
    s.add_argument("--width", type=int, help="range-image columns (default: the sensor preset's)")
    s.add_argument("--extent", type=float, default=50.0, help="bird's-eye half-width in metres (default 50)")
    s.add_argument("--compare", nargs=2, metavar=("IN", "OUT"), help="an input scan and its upsampled output")
    s.add_argument("--rerun", action="store_true", help="interactive 3D view (Rerun): input, output, generated points "
                   "and uncertainty on a 'scan' timeline, range images beside; the i-th file without and the i-th "
                   "with a 'generated' field are step i")
    _add_read_flags(s)
    s.set_defaults(handler=_cmd_show)

    i = sub.add_parser("info", help="print a checkpoint's config and parameter count")
    i.add_argument("checkpoint", nargs="?", metavar="CKPT", help="checkpoint directory (default: the packaged model)")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.set_defaults(handler=_cmd_info)

    c = sub.add_parser("convert-r2dm", help="convert an R2DM PyTorch checkpoint (.pth) without PyTorch")
    c.add_argument("checkpoint", metavar="CKPT.pth")
    c.add_argument("outdir", metavar="OUTDIR")
    c.add_argument("--weights", action="store_true", help="use the raw training weights instead of the EMA weights")
    c.add_argument("--conditional", action="store_true",
                   help="treat it as a conditional (mask-trained) model, run with upsample; default: detected from the "
                   "file (a Fast-LiDAR checkpoint is conditional, an R2DM one unconditional, run with RePaint)")
    c.set_defaults(handler=_cmd_convert)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Run the ``lidarup`` command; returns the exit status (0 ok, 1 some files failed, 2 error)."""
    parser = build_parser()
    try:
        args = parser.parse_args(None if argv is None else list(argv))
    except SystemExit as exc:  # --help, or a usage error already printed on one line
        return int(exc.code or 0) if not isinstance(exc.code, str) else EXIT_ERROR
    where = f"{PROG} {args.command}"
    try:
        return args.handler(args)
    except (CLIError, GeometryError) as exc:
        print(f"{where}: error: {cli_message(exc)}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"{where}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `lidarup info | head`: stop quietly
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        except (OSError, ValueError):
            pass
        return EXIT_FILES_FAILED
    except Exception as exc:  # noqa: BLE001 - one line for users; LIDARUP_DEBUG=1 for the traceback
        if os.environ.get("LIDARUP_DEBUG"):
            raise
        print(f"{where}: error: {type(exc).__name__}: {cli_message(exc)} (set LIDARUP_DEBUG=1 for a traceback)",
              file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())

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
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import os
import sys
import time
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from lidarup_jax.checkpoint import default_checkpoint_path  # noqa: F401 - re-exported (it lived here)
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
    report_maes,
    scan_keys,
    upsample_clouds,
)

__all__ = [
    "CLIError",
    "Geometry",
    "main",
    "build_parser",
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

PROG = "lidarup"
EXIT_OK, EXIT_FILES_FAILED, EXIT_ERROR = 0, 1, 2
OUTPUT_FORMATS = ("bin", "ply", "pcd", "npy", "npz", "las", "laz")
_EXT = {"bin": ".bin", "ply": ".ply", "pcd": ".pcd", "npy": ".npy", "npz": ".npz", "las": ".las", "laz": ".laz"}
_WRITE_FMT = {"bin": "kitti", "ply": "ply", "pcd": "pcd", "npy": "npy", "npz": "npz"}
_DEFAULT_OUT = {"bin": "bin", "nuscenes": "bin", "pcd": "pcd", "ply": "ply", "npy": "npy", "npz": "npz"}
_HOLDS_FIELDS = ("ply", "pcd", "npz", "las", "laz")


class CLIError(Exception):
    """A user-facing error: printed as one line, exit status 2."""


def _one_line(text) -> str:
    return " ".join(str(text).split())


# --------------------------------------------------------------------------------------------
# Default model
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def _quiet_absl():
    """Silence orbax/absl INFO and WARNING chatter (e.g. 'read only' notes) during restores."""
    logger = logging.getLogger("absl")
    old = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(old)


def _load_model(checkpoint: Optional[str]):
    """(ModelParams, path) from --checkpoint or the default model; CLIError on any problem."""
    from lidarup_jax.checkpoint import restore_params

    if checkpoint is None:
        try:
            path = default_checkpoint_path()
        except FileNotFoundError as exc:
            raise CLIError(str(exc)) from None
    else:
        path = Path(checkpoint)
        if not path.exists():
            raise CLIError(f"checkpoint {path} does not exist")
        if not path.is_dir():
            hint = " (an R2DM .pth? convert it first: lidarup convert-r2dm FILE.pth OUTDIR)" if path.suffix == ".pth" else ""
            raise CLIError(f"checkpoint {path} is a file, expected a lidarup-jax checkpoint directory{hint}")
    try:
        with _quiet_absl():
            params = restore_params(path)
    except ValueError as exc:  # CheckpointError and config errors
        raise CLIError(_one_line(exc)) from None
    return params, path


# --------------------------------------------------------------------------------------------
# Inputs and outputs
# --------------------------------------------------------------------------------------------


def _strip_ext(name: str) -> str:
    low = name.lower()
    for ext in (".pcd.bin", ".bin", ".pcd", ".ply", ".npy", ".npz"):
        if low.endswith(ext):
            return name[: -len(ext)]
    return Path(name).stem


def _supported(path: Path) -> bool:
    from lidarup_jax.data.formats import SUPPORTED_EXTENSIONS

    low = path.name.lower()
    return not path.name.startswith(".") and any(low.endswith(e) for e in SUPPORTED_EXTENSIONS)


def collect_inputs(paths: Sequence[str], exclude: Optional[Path] = None):
    """Expand files and directories (recursively, supported extensions, no hidden files).

    Returns (items, problems): items are (path, name relative to its argument), problems are
    one-line messages for arguments that do not exist or hold nothing to read.
    """
    items, problems = [], []
    exclude = exclude.resolve() if exclude is not None else None
    for arg in paths:
        p = Path(arg)
        if p.is_dir():
            found = []
            for f in sorted(p.rglob("*")):
                if not f.is_file() or not _supported(f):
                    continue
                if exclude is not None and exclude in f.resolve().parents:
                    continue
                if any(part.startswith(".") for part in f.relative_to(p).parts):
                    continue
                found.append((f, f.relative_to(p)))
            if not found:
                problems.append(f"{p}: directory holds no point-cloud files (.bin, .pcd.bin, .pcd, .ply, .npy, .npz)")
            items.extend(found)
        elif p.exists():
            items.append((p, Path(p.name)))
        else:
            problems.append(f"{p}: no such file or directory")
    return items, problems


def _plan_outputs(items, outdir: Path, fmt: Optional[str], samples: Optional[int]):
    """[(input, output path, output format)] and problems (unknown extensions); CLIError for clashes."""
    from lidarup_jax.data.formats import PointCloudFormatError, detect_format

    plans, problems, seen = [], [], {}
    inputs = {p.resolve() for p, _ in items}
    for path, rel in items:
        try:
            in_fmt = detect_format(path)
        except PointCloudFormatError as exc:
            problems.append(str(exc))
            continue
        out_fmt = fmt or _DEFAULT_OUT[in_fmt]
        if samples and out_fmt not in _HOLDS_FIELDS:
            raise CLIError(
                f"--samples adds a per-point 'uncertainty' field, which {out_fmt} files cannot hold "
                f"(output of {path}); add --format ply, pcd or npz"
            )
        out = outdir / rel.parent / (_strip_ext(rel.name) + _EXT[out_fmt])
        key = out.resolve()
        if key in inputs:
            raise CLIError(f"output {out} would overwrite the input {path}; choose another -o OUTDIR")
        if key in seen:
            raise CLIError(f"inputs {seen[key]} and {path} would both be written to {out}; upsample them into different folders")
        seen[key] = path
        plans.append((path, out, out_fmt))
    return plans, problems


def _problem_text(path, exc) -> str:
    from lidarup_jax.data.formats import PointCloudFormatError

    if isinstance(exc, PointCloudFormatError):
        return _one_line(exc)
    return _one_line(f"{path}: {exc}")


def _skip(path, exc) -> None:
    from tqdm import tqdm

    tqdm.write(f"{PROG}: skipped {_problem_text(path, exc)}", file=sys.stderr)  # keeps a progress bar intact


# --------------------------------------------------------------------------------------------
# Compilation cache
# --------------------------------------------------------------------------------------------


def compile_cache_dir(arg: Optional[str], env=None) -> Optional[Path]:
    """Where to keep JAX's persistent compilation cache: --compile-cache, else $LIDARUP_COMPILE_CACHE,
    else $XDG_CACHE_HOME/lidarup-jax/xla (~/.cache/...); None for "off"."""
    env = os.environ if env is None else env
    value = arg if arg is not None else env.get("LIDARUP_COMPILE_CACHE")
    if value is not None:
        return None if value.strip().lower() in ("", "off", "none", "0", "no") else Path(value).expanduser()
    base = env.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "lidarup-jax" / "xla"


def _enable_compile_cache(arg: Optional[str]) -> None:
    import jax

    path = compile_cache_dir(arg)
    if path is None or jax.config.jax_compilation_cache_dir:
        return
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return  # an unwritable cache only costs compile time
    jax.config.update("jax_compilation_cache_dir", str(path))


# --------------------------------------------------------------------------------------------
# lidarup upsample
# --------------------------------------------------------------------------------------------


def _positive(name, value, minimum=1):
    if value is not None and value < minimum:
        raise CLIError(f"{name} must be >= {minimum}, got {value}")


def _get_sensor(name):
    from lidarup_jax.sensors import get_sensor

    try:
        return get_sensor(name)
    except ValueError as exc:
        raise CLIError(str(exc)) from None


def _cmd_upsample(args) -> int:
    from lidarup_jax.captures import is_capture, upsample_capture_command

    if any(is_capture(p) for p in args.inputs):  # Velodyne / Ouster .pcap: decoded into revolutions
        return upsample_capture_command(args)
    _positive("--steps", args.steps)
    _positive("--ratio", args.ratio, 2)
    _positive("--batch-size", args.batch_size)
    _positive("--samples", args.samples, 2)
    from lidarup_jax import recordings

    if any(recordings.is_recording(p) for p in args.inputs):  # ROS bags / MCAP: recording in, recording out
        return recordings.cli_upsample(args)
    if args.report and args.mode == "sparse":
        raise CLIError("--report compares generated rows with the scan itself and needs --mode thin")
    sensor = _get_sensor(args.sensor)
    outdir = Path(args.output)
    if outdir.exists() and not outdir.is_dir():
        raise CLIError(f"-o {outdir} exists and is not a directory")
    items, problems = collect_inputs(args.inputs, exclude=outdir if outdir.exists() else None)
    plans, more = _plan_outputs(items, outdir, args.format, args.samples)
    problems += more
    for text in problems:
        print(f"{PROG}: skipped {text}", file=sys.stderr)
    if not plans:
        print(f"{PROG}: nothing to upsample", file=sys.stderr)
        return EXIT_FILES_FAILED

    params, ckpt_path = _load_model(args.checkpoint)
    geom = plan_geometry(params.config, sensor, args.mode, args.ratio, checkpoint_name=f"checkpoint {ckpt_path}")
    if args.report and geom.mode != "thin":
        raise CLIError("--report compares generated rows with the scan itself and needs --mode thin")
    params, replaced = prepare_model(params, geom)
    _notes(params.config, geom, replaced, args)
    _enable_compile_cache(args.compile_cache)
    outdir.mkdir(parents=True, exist_ok=True)
    failed = _run_batches(plans, params, geom, args, failed=len(problems))
    return EXIT_FILES_FAILED if failed else EXIT_OK


def _notes(config, geom: Geometry, replaced: bool, args) -> None:
    if args.quiet:
        return
    masks = config.masks
    if args.mode == "auto" or args.ratio is None:
        src = geom.input.image_spec.height if geom.mode == "sparse" else geom.height // geom.ratio + (geom.height % geom.ratio > 0)
        print(f"{PROG}: {geom.mode} mode, ratio {geom.ratio}: {src} -> {geom.height} rows "
              f"({geom.dense.image_spec.width} columns)", file=sys.stderr)
    if replaced:
        print(
            f"{PROG}: note: ray angles for the model set to the {geom.dense.name} grid "
            f"({geom.height}x{geom.dense.image_spec.width}, {describe_table(geom.dense.image_spec)}); "
            f"the model was trained on {describe_table(config.image)}",
            file=sys.stderr,
        )
    if masks.unconditional:
        print(f"{PROG}: note: {config.name!r} is an unconditional model; its upsampling may be poor", file=sys.stderr)
    elif "upsample" in masks.families and geom.ratio not in masks.upsample_factors:
        print(f"{PROG}: note: the model was trained for ratio(s) {list(masks.upsample_factors)}, running at {geom.ratio}",
              file=sys.stderr)


def _progress(total: int, quiet: bool):
    from tqdm import tqdm

    return tqdm(total=total, unit="scan", desc="upsampling", file=sys.stderr, disable=True if quiet else None,
                dynamic_ncols=True)


def _say(text: str, quiet: bool) -> None:
    """A per-file line on stdout that does not break the progress bar (on stderr)."""
    if quiet:
        return
    from tqdm import tqdm

    tqdm.write(text, file=sys.stdout)


def _run_batches(plans, params, geom: Geometry, args, failed: int = 0) -> int:
    """Upsample and write every planned file; returns the number of failed files (incl. ``failed``).

    File i of the run (in plan order) uses ``scan_keys(key(args.seed), [i])``: its output does
    not depend on ``--batch-size``.
    """
    import jax

    from lidarup_jax.data.formats import read_points

    batch = min(args.batch_size, len(plans))
    k = args.samples or 1
    base_key = jax.random.key(args.seed)
    written = points_out = 0
    maes, base_maes = [], []
    t_start = time.perf_counter()
    t_sampling = 0.0
    bar = _progress(len(plans), args.quiet)
    try:
        for b0 in range(0, len(plans), batch):
            chunk = plans[b0 : b0 + batch]
            loaded = []
            for i, (path, out, fmt) in enumerate(chunk):
                t0 = time.perf_counter()
                try:
                    pts = read_points(path)
                    prepare_scan(pts, geom)  # validates the points before they join a batch
                except (ValueError, OSError) as exc:
                    _skip(path, exc)
                    failed += 1
                    continue
                loaded.append((b0 + i, path, out, fmt, pts, time.perf_counter() - t0))
            if loaded:
                t0 = time.perf_counter()
                try:
                    keys = scan_keys(base_key, [item[0] for item in loaded])
                    clouds = upsample_clouds(params, [item[4] for item in loaded], geom, steps=args.steps, samples=k,
                                             keys=keys, pad_to=batch)  # constant batch shape: one compilation
                except (ValueError, OSError) as exc:
                    for item in loaded:
                        _skip(item[1], exc)
                    failed += len(loaded)
                    bar.update(len(chunk))
                    continue
                dt = time.perf_counter() - t0
                t_sampling += dt
                for (_, path, out, fmt, _, t_io), cloud in zip(loaded, clouds):
                    t0 = time.perf_counter()
                    try:
                        line, n_out, mae = _finish(path, out, fmt, cloud, geom, args)
                    except (ValueError, OSError) as exc:
                        _skip(path, exc)
                        failed += 1
                        continue
                    written += 1
                    points_out += n_out
                    if mae is not None:
                        maes.append(mae[0])
                        base_maes.append(mae[1])
                    secs = t_io + dt / len(loaded) + time.perf_counter() - t0
                    _say(f"{line}, {secs:.2f} s", args.quiet)
            bar.update(len(chunk))
    finally:
        bar.close()
    total = time.perf_counter() - t_start
    if not args.quiet:
        summary = (f"{PROG}: {written} of {written + failed} file(s) written to {args.output} ({points_out:,} points), "
                   f"{total:.1f} s; sampling {t_sampling:.1f} s ({args.steps} steps, batch {batch} x {k} sample(s), "
                   "the first batch includes compilation)")
        print(summary)
        if maes:
            print(f"{PROG}: mean depth MAE of generated rows over {len(maes)} scan(s): {np.nanmean(maes):.3f} m "
                  f"(bilinear interpolation: {np.nanmean(base_maes):.3f} m)")
    return failed


def _finish(path, out: Path, fmt: str, cloud, geom: Geometry, args):
    """Write one upsampled cloud; returns (the per-file line, points written, (ours, bilinear) MAE or None)."""
    from lidarup_jax.data.formats import write_points

    prep = cloud.prepared
    extras = None
    if fmt in _HOLDS_FIELDS:
        extras = {"generated": cloud.generated.astype(np.uint8)}
        if args.samples:
            extras["uncertainty"] = cloud.uncertainty
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt in ("las", "laz"):  # LAS 1.4 via laspy (lidarup_jax.data.las); generated/uncertainty as extra dims
        from lidarup_jax.data.las import write_las

        write_las(out, cloud.points, extra_fields=extras)
    else:
        write_points(out, cloud.points, fmt=_WRITE_FMT[fmt], extra_fields=extras)
    unc = cloud.uncertainty[cloud.generated]
    line = f"{path} -> {out}: {cloud.num_input:,} points in"
    if geom.mode == "thin":
        line += f" ({prep.kept.shape[0]:,} on kept beams)"
    line += f", {cloud.points.shape[0]:,} out ({cloud.num_generated:,} generated"
    if args.samples:
        line += f", median uncertainty {float(np.median(unc)) if unc.size else 0.0:.2f} m"
    line += ")"
    mae = None
    if args.report:
        (m, n), b = report_maes(cloud.depth_m, cloud.reflectance, cloud.valid, prep.sparse, prep.truth, geom)
        mae = (m, b)
        line += f", depth MAE {m:.3f} m on {n:,} px (protocol 'masked'; bilinear {b:.3f} m)"
    return line, cloud.points.shape[0], mae


# --------------------------------------------------------------------------------------------
# lidarup show
# --------------------------------------------------------------------------------------------


def _show_sensor(sensor, width: Optional[int]):
    if width is None:
        return sensor
    spec = dataclasses.replace(sensor.image_spec, width=width)
    return dataclasses.replace(sensor, image_spec=spec)


def compose_dense_image(points: np.ndarray, generated, sensor, ratio: int) -> np.ndarray:
    """Range image of an upsampled cloud on the dense grid of ``dense_sensor(sensor, ratio)``.

    With a per-point ``generated`` flag (ply/pcd/npz outputs of ``lidarup upsample``), original
    points are projected onto the sensor's own beams and placed on rows 0, r, 2r, ... and
    generated points onto the dense grid's other rows: the image the model produced. (Re-projecting
    real points onto the dense grid directly spills beams that deviate from the table by more
    than a quarter spacing into the neighbouring rows.) Without flags: plain projection.
    """
    from lidarup_jax.projection import scan_to_image

    dense = dense_sensor(sensor, ratio)
    if generated is None or ratio == 1:
        return scan_to_image(points, dense)
    gen = np.asarray(generated).astype(bool)
    img = scan_to_image(points[gen], dense)
    known = scan_to_image(points[~gen], sensor)
    img[::ratio] = known[: img[::ratio].shape[0]]
    return img


def _cmd_show(args) -> int:
    if args.rerun:
        from lidarup_jax.rerun_view import show_command

        return show_command(args)
    if not args.output:
        raise CLIError("-o OUTDIR is required (or use --rerun for the interactive view)")
    from lidarup_jax import viz
    from lidarup_jax.data.formats import read_fields, read_points
    from lidarup_jax.projection import scan_to_image

    _positive("--ratio", args.ratio)
    _positive("--width", args.width, 8)
    if not args.files and not args.compare:
        raise CLIError("nothing to show: give FILE(s) and/or --compare IN OUT")
    base = _show_sensor(_get_sensor(args.sensor), args.width)
    try:
        dense = dense_sensor(base, args.ratio)
    except ValueError as exc:
        raise CLIError(str(exc)) from None
    outdir = Path(args.output)
    if outdir.exists() and not outdir.is_dir():
        raise CLIError(f"-o {outdir} exists and is not a directory")
    items, problems = collect_inputs(args.files)
    for text in problems:
        print(f"{PROG}: skipped {text}", file=sys.stderr)
    failed = len(problems)
    outdir.mkdir(parents=True, exist_ok=True)
    grid = dense if args.ratio > 1 else base
    for path, rel in items:
        try:
            pts = read_points(path)
            img = compose_dense_image(pts, read_fields(path).get("generated"), base, args.ratio)
            stem = outdir / rel.parent / _strip_ext(rel.name)
            stem.parent.mkdir(parents=True, exist_ok=True)
            name = rel.name
            written = [
                viz.save_figure(viz.range_image_panel({name: img}, grid, title=f"{path} on the {grid.name} grid"),
                                f"{stem}_range.png"),
                viz.save_figure(viz.bev_panel({name: pts}, extent=args.extent), f"{stem}_bev.png"),
                viz.save_figure(viz.perspective_panel({name: pts}), f"{stem}_view.png"),
            ]
        except (ValueError, OSError) as exc:
            _skip(path, exc)
            failed += 1
            continue
        print(f"{path}: {pts.shape[0]:,} points -> " + ", ".join(str(w) for w in written))
    if args.compare:
        src, dst = (Path(p) for p in args.compare)
        try:
            a, b = read_points(src), read_points(dst)
            names = (f"input ({base.name})", f"output ({grid.name})")
            images = {names[0]: scan_to_image(a, base),
                      names[1]: compose_dense_image(b, read_fields(dst).get("generated"), base, args.ratio)}
            fig = viz.comparison_figure(images, {names[0]: base, names[1]: grid}, {names[0]: a, names[1]: b},
                                        extent=args.extent, title=f"{src.name}  vs  {dst.name}")
            target = viz.save_figure(fig, outdir / f"{_strip_ext(dst.name)}_compare.png")
        except (ValueError, OSError) as exc:
            _skip(f"--compare {src} {dst}", exc)
            failed += 1
        else:
            print(f"{src} vs {dst}: {a.shape[0]:,} vs {b.shape[0]:,} points -> {target}")
    return EXIT_FILES_FAILED if failed else EXIT_OK


# --------------------------------------------------------------------------------------------
# lidarup info / convert-r2dm
# --------------------------------------------------------------------------------------------


def _cmd_info(args) -> int:
    from lidarup_jax.checkpoint import read_meta
    from lidarup_jax.config import config_to_dict
    from lidarup_jax.params import count_parameters

    params, path = _load_model(args.checkpoint)
    with _quiet_absl():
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
    from lidarup_jax import r2dm_import

    if not Path(args.checkpoint).is_file():
        raise CLIError(f"{args.checkpoint}: no such file")
    argv = [args.checkpoint, args.outdir] + (["--weights"] if args.weights else []) + (["--conditional"] if args.conditional else [])
    try:
        with _quiet_absl():
            return int(r2dm_import.main(argv) or 0)
    except (ValueError, OSError) as exc:
        raise CLIError(_one_line(exc)) from None


# --------------------------------------------------------------------------------------------
# Parser and entry point
# --------------------------------------------------------------------------------------------


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors."""

    def error(self, message):
        self.exit(EXIT_ERROR, f"{self.prog}: error: {_one_line(message)} (see {self.prog} --help)\n")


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


def _sensor_names() -> str:
    try:
        from lidarup_jax.sensors import SENSOR_NAMES

        return ", ".join(SENSOR_NAMES)
    except ImportError:  # pragma: no cover
        return "hdl64e, hdl32e, vlp16, os1-64, os1-128"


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
    u.add_argument("--mode", choices=("auto", "sparse", "thin"), default="auto",
                   help="sparse: a real sensor with few beams; thin: thin a dense scan; auto (default): sparse when "
                   "the sensor has fewer beams than the model has rows, thin when as many")
    u.add_argument("--sensor", default="hdl64e", help=f"sensor preset: {sensors} (default hdl64e)")
    u.add_argument("--ratio", type=int, help="row upsampling factor r (default: sparse mode model rows / sensor beams, "
                   "thin mode the model's evaluation ratio, 4 for the paper's configs)")
    u.add_argument("--steps", type=int, default=8, help="reverse diffusion steps (default 8)")
    u.add_argument("--format", choices=OUTPUT_FORMATS, help="output format (default: the input's; nuScenes .pcd.bin -> KITTI .bin)")
    u.add_argument("--meta", metavar="JSON", help="Ouster capture (.pcap): the sensor's metadata json (its beam angles "
                   "define the sensor); Velodyne captures need none (the model is read from the packets)")
    u.add_argument("--samples", type=int, metavar="K", help="draw K >= 2 samples per scan: mean as output, per-point 'uncertainty' field")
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
        print(f"{where}: error: {_one_line(exc)}", file=sys.stderr)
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
        print(f"{where}: error: {type(exc).__name__}: {_one_line(exc)} (set LIDARUP_DEBUG=1 for a traceback)",
              file=sys.stderr)
        return EXIT_ERROR


if __name__ == "__main__":
    sys.exit(main())

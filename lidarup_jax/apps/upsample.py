"""``lidarup upsample FILES... -o OUTDIR``: point-cloud files in, point-cloud files out.

The command line's file branch (recordings and captures: `lidarup_jax.apps.robotics`). File i of
the run (in plan order) uses ``scan_keys(key(seed), [i])``: its output does not depend on
``--batch-size``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax

from lidarup_jax.apps import common
from lidarup_jax.cloud import Geometry, check_known_rows, prepare_scan, scan_keys, upsample_clouds
from lidarup_jax.data.formats import PointCloudFormatError, detect_format, read_points
from lidarup_jax.regression import is_regression_model

__all__ = ["upsample_files", "plan_outputs"]


def plan_outputs(items, outdir: Path, fmt, samples):
    """[(input, output path, output format)] and problems (unknown extensions); common.CLIError for clashes."""
    plans, problems, seen = [], [], {}
    inputs = {p.resolve() for p, _ in items}
    for path, rel in items:
        try:
            in_fmt = detect_format(path)
        except PointCloudFormatError as exc:
            problems.append(str(exc))
            continue
        out_fmt = fmt or common.DEFAULT_OUT[in_fmt]
        if samples and out_fmt not in common.HOLDS_FIELDS:
            raise common.CLIError(
                f"--samples adds a per-point 'uncertainty' field, which {out_fmt} files cannot hold "
                f"(output of {path}); add --format ply, pcd or npz"
            )
        out = outdir / rel.parent / (common.strip_ext(rel.name) + common.EXT[out_fmt])
        key = out.resolve()
        if key in inputs:
            raise common.CLIError(f"output {out} would overwrite the input {path}; choose another -o OUTDIR")
        if key in seen:
            raise common.CLIError(f"inputs {seen[key]} and {path} would both be written to {out}; upsample them into different folders")
        seen[key] = path
        plans.append((path, out, out_fmt))
    return plans, problems


def upsample_files(args) -> int:
    """The file branch of ``lidarup upsample`` (args: its argparse namespace, numbers checked).

    Returns exit status 0 (every file written) or 1 (some skipped, each named on stderr);
    raises common.CLIError (exit 2, nothing written) for usage, checkpoint and geometry problems.
    """
    if args.report and args.mode == "sparse":
        raise common.CLIError("--report compares generated rows with the scan itself and needs --mode thin")
    sensor = common.get_sensor(args.sensor)
    outdir = Path(args.output)
    if outdir.exists() and not outdir.is_dir():
        raise common.CLIError(f"-o {outdir} exists and is not a directory")
    items, problems = common.collect_inputs(args.inputs, exclude=outdir if outdir.exists() else None)
    plans, more = plan_outputs(items, outdir, args.format, args.samples)
    problems += more
    for text in problems:
        print(f"{common.PROG}: skipped {text}", file=sys.stderr)
    if not plans:
        print(f"{common.PROG}: nothing to upsample", file=sys.stderr)
        return common.EXIT_FILES_FAILED

    params, geom = common.model_for(args, sensor, report_needs_thin=True)
    outdir.mkdir(parents=True, exist_ok=True)
    failed = _run_batches(plans, params, geom, args, failed=len(problems))
    return common.EXIT_FILES_FAILED if failed else common.EXIT_OK


def _load_chunk(chunk, b0: int, geom: Geometry, args):
    """[(file index, path, out, fmt, points, read seconds)] of the readable files (read with the
    read flags of ``args``, `common.read_options`); the number skipped."""
    loaded, failed = [], 0
    for i, (path, out, fmt) in enumerate(chunk):
        t0 = time.perf_counter()
        try:
            pts = read_points(path, **common.read_options(args))
            check_known_rows(prepare_scan(pts, geom), geom)  # validates the points before they join a batch
        except (ValueError, OSError) as exc:
            common.skip(path, exc)
            failed += 1
            continue
        loaded.append((b0 + i, path, out, fmt, pts, time.perf_counter() - t0))
    return loaded, failed


class _Tally:
    """Counts of a run: files written, points out, MAEs, sampling seconds."""

    def __init__(self):
        self.written = self.points_out = 0
        self.maes, self.base_maes = [], []
        self.t_sampling = 0.0


def _write_chunk(loaded, clouds, dt: float, geom: Geometry, args, tally: _Tally) -> int:
    """Write a sampled chunk; returns the number of files that failed."""
    failed = 0
    for (_, path, out, fmt, _, t_io), cloud in zip(loaded, clouds):
        t0 = time.perf_counter()
        try:
            line, n_out, mae = common.write_cloud(path, out, fmt, cloud, geom, samples=args.samples, report=args.report)
        except (ValueError, OSError) as exc:
            common.skip(path, exc)
            failed += 1
            continue
        tally.written += 1
        tally.points_out += n_out
        if mae is not None:
            tally.maes.append(mae[0])
            tally.base_maes.append(mae[1])
        secs = t_io + dt / len(loaded) + time.perf_counter() - t0
        common.say(f"{line}, {secs:.2f} s", args.quiet)
    return failed


def _run_batches(plans, params, geom: Geometry, args, failed: int = 0) -> int:
    """Upsample and write every planned file; returns the number of failed files (incl. ``failed``)."""
    batch = min(args.batch_size, len(plans))
    k = args.samples or 1
    base_key = jax.random.key(args.seed)
    tally = _Tally()
    t_start = time.perf_counter()
    bar = common.progress(len(plans), args.quiet)
    try:
        for b0 in range(0, len(plans), batch):
            chunk = plans[b0 : b0 + batch]
            loaded, bad = _load_chunk(chunk, b0, geom, args)
            failed += bad
            if loaded:
                t0 = time.perf_counter()
                try:
                    keys = scan_keys(base_key, [item[0] for item in loaded])
                    clouds = upsample_clouds(params, [item[4] for item in loaded], geom, steps=args.steps, samples=k,
                                             keys=keys, pad_to=batch, reading=args.reading)  # constant batch shape: one compilation
                except (ValueError, OSError) as exc:
                    for item in loaded:
                        common.skip(item[1], exc)
                    failed += len(loaded)
                    bar.update(len(chunk))
                    continue
                dt = time.perf_counter() - t0
                tally.t_sampling += dt
                failed += _write_chunk(loaded, clouds, dt, geom, args, tally)
            bar.update(len(chunk))
    finally:
        bar.close()
    total = time.perf_counter() - t_start
    if not args.quiet:
        how = "one network pass" if is_regression_model(params) else f"{args.steps} step" + ("s" if args.steps != 1 else "")
        print(f"{common.PROG}: {tally.written} of {tally.written + failed} file(s) written to {args.output} "
              f"({tally.points_out:,} points), {total:.1f} s; sampling {tally.t_sampling:.1f} s ({how}, "
              f"batch {batch} x {k} sample(s), the first batch includes compilation)")
        common.print_mae_summary(tally.maes, tally.base_maes)
    return failed


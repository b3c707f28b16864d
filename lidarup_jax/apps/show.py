"""``lidarup show``: PNG pictures of scans (`lidarup_jax.evaluation.viz`) or, with ``--rerun``, an
interactive Rerun view (`lidarup_jax.io.rerun_view`)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from lidarup_jax.apps.common import (
    EXIT_FILES_FAILED,
    EXIT_OK,
    PROG,
    CLIError,
    collect_inputs,
    get_sensor,
    positive,
    read_options,
    show_sensor,
    skip,
    strip_ext,
)
from lidarup_jax.cloud import dense_sensor
from lidarup_jax.data.formats import read_fields, read_points
from lidarup_jax.evaluation import viz
from lidarup_jax.geometry.projection import scan_to_image
from lidarup_jax.io.rerun_view import RerunError, ViewFrame, record

__all__ = ["show_pngs", "show_rerun"]


def _draw_file(path, rel, outdir: Path, base, grid, ratio: int, extent: float, read: dict):
    """Write FILE_range.png, FILE_bev.png and FILE_view.png; returns (points, paths written).
    ``read``: `read_points` keyword arguments (`read_options`)."""
    pts = read_points(path, **read)
    img = viz.compose_dense_image(pts, read_fields(path).get("generated"), base, ratio)
    stem = outdir / rel.parent / strip_ext(rel.name)
    stem.parent.mkdir(parents=True, exist_ok=True)
    name = rel.name
    written = [
        viz.save_figure(viz.range_image_panel({name: img}, grid, title=f"{path} on the {grid.name} grid"),
                        f"{stem}_range.png"),
        viz.save_figure(viz.bev_panel({name: pts}, extent=extent), f"{stem}_bev.png"),
        viz.save_figure(viz.perspective_panel({name: pts}), f"{stem}_view.png"),
    ]
    return pts, written


def _draw_compare(src: Path, dst: Path, outdir: Path, base, grid, ratio: int, extent: float, read: dict):
    """Write OUT_compare.png (input vs output); returns (input points, output points, path)."""
    a, b = read_points(src, **read), read_points(dst, **read)
    names = (f"input ({base.name})", f"output ({grid.name})")
    images = {names[0]: scan_to_image(a, base),
              names[1]: viz.compose_dense_image(b, read_fields(dst).get("generated"), base, ratio)}
    fig = viz.comparison_figure(images, {names[0]: base, names[1]: grid}, {names[0]: a, names[1]: b},
                                extent=extent, title=f"{src.name}  vs  {dst.name}")
    return a, b, viz.save_figure(fig, outdir / f"{strip_ext(dst.name)}_compare.png")


def show_pngs(args) -> int:
    """``lidarup show FILE... [--compare IN OUT] -o OUTDIR``: exit 0, 1 (some file skipped) or CLIError."""
    if not args.output:
        raise CLIError("-o OUTDIR is required (or use --rerun for the interactive view)")
    positive("--ratio", args.ratio)
    positive("--width", args.width, 8)
    if not args.files and not args.compare:
        raise CLIError("nothing to show: give FILE(s) and/or --compare IN OUT")
    base = show_sensor(get_sensor(args.sensor), args.width)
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
            pts, written = _draw_file(path, rel, outdir, base, grid, args.ratio, args.extent, read_options(args))
        except (ValueError, OSError) as exc:
            skip(path, exc)
            failed += 1
            continue
        print(f"{path}: {pts.shape[0]:,} points -> " + ", ".join(str(w) for w in written))
    if args.compare:
        src, dst = (Path(p) for p in args.compare)
        try:
            a, b, target = _draw_compare(src, dst, outdir, base, grid, args.ratio, args.extent, read_options(args))
        except (ValueError, OSError) as exc:
            skip(f"--compare {src} {dst}", exc)
            failed += 1
        else:
            print(f"{src} vs {dst}: {a.shape[0]:,} vs {b.shape[0]:,} points -> {target}")
    return EXIT_FILES_FAILED if failed else EXIT_OK


def _read_views(items, read: dict):
    """(inputs [(path, points)], outputs [(path, points, generated, uncertainty)], files skipped);
    ``read``: `read_points` keyword arguments (`read_options`)."""
    inputs, outputs, failed = [], [], 0
    for path, _ in items:
        try:
            pts = read_points(path, **read)
            fields = read_fields(path)
        except (ValueError, OSError) as exc:
            skip(path, exc)
            failed += 1
            continue
        if "generated" in fields:
            outputs.append((path, pts, np.asarray(fields["generated"]).astype(bool), fields.get("uncertainty")))
        else:
            inputs.append((path, pts))
    return inputs, outputs, failed


def _frames(inputs, outputs) -> list:
    """The i-th input and the i-th output as step i of the view."""
    frames = []
    for i in range(max(len(inputs), len(outputs))):
        inp = inputs[i] if i < len(inputs) else None
        out = outputs[i] if i < len(outputs) else None
        names = " | ".join(str(x[0]) for x in (inp, out) if x is not None)
        frames.append(ViewFrame(
            index=i,
            input_points=None if inp is None else inp[1],
            output_points=None if out is None else out[1],
            generated=None if out is None else out[2],
            uncertainty=None if out is None or out[3] is None else np.asarray(out[3], np.float32),
            label=names,
        ))
    return frames


def show_rerun(args) -> int:
    """``lidarup show --rerun FILE... [--compare IN OUT] [-o view.rrd]``.

    Files without a ``generated`` field are inputs, files with one outputs; the i-th input and
    the i-th output are step i of the ``scan`` timeline. ``-o`` names the .rrd (a folder gets
    ``view.rrd``); without ``-o`` the Rerun viewer is spawned.
    """
    if not args.files and not args.compare:
        raise CLIError("nothing to show: give FILE(s) and/or --compare IN OUT")
    positive("--ratio", args.ratio)
    items, problems = collect_inputs(args.files)
    if args.compare:
        items += [(Path(p), Path(Path(p).name)) for p in args.compare]
    for text in problems:
        print(f"{PROG}: skipped {text}", file=sys.stderr)
    inputs, outputs, failed = _read_views(items, read_options(args))
    failed += len(problems)
    if max(len(inputs), len(outputs)) == 0:
        raise CLIError("nothing could be read")
    frames = _frames(inputs, outputs)
    target = None
    if args.output:
        target = Path(args.output)
        if target.suffix.lower() != ".rrd":
            target.mkdir(parents=True, exist_ok=True)
            target = target / "view.rrd"
    sensor = show_sensor(get_sensor(args.sensor), args.width)
    try:
        written = record(frames, target, sensor=sensor, ratio=args.ratio)
    except RerunError as exc:
        raise CLIError(str(exc)) from None
    where = f"-> {written} (open it with: rerun {written})" if written else "-> the Rerun viewer"
    print(f"{len(frames)} step(s): {len(inputs)} input(s), {len(outputs)} output(s) {where}")
    return EXIT_FILES_FAILED if failed else EXIT_OK

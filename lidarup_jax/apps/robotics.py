"""``lidarup upsample`` for robotics inputs: a ROS bag / MCAP recording (a recording out) or a
Velodyne / Ouster ``.pcap`` capture (one file per revolution, or one bag / MCAP).

The command side of `lidarup_jax.io.recordings` and `lidarup_jax.io.captures`: argparse values in,
one-line `CLIError`s (exit 2) and exit statuses out; the library modules know nothing of it.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax
from tqdm import tqdm

from lidarup_jax.apps.common import (
    EXIT_ERROR,
    EXIT_FILES_FAILED,
    EXIT_OK,
    EXT,
    HOLDS_FIELDS,
    PROG,
    CLIError,
    cli_message,
    get_sensor,
    model_for,
    positive,
    print_mae_summary,
    progress,
    say,
    skip,
    write_cloud,
)
from lidarup_jax.cloud import EmptyScanError, check_known_rows, prepare_scan, scan_keys, upsample_clouds
from lidarup_jax.io import recordings
from lidarup_jax.io.captures import CaptureError, TruncatedCaptureError, capture_sensor, is_capture, read_capture
from lidarup_jax.io.recordings import RecordingError, detect_kind, need_extra, upsample_recording
from lidarup_jax.io.recordings.kinds import output_kind

__all__ = ["upsample_recording_command", "upsample_capture_command"]


# --------------------------------------------------------------------------------------------
# lidarup upsample RECORDING -o OUTPUT
# --------------------------------------------------------------------------------------------


def upsample_recording_command(args) -> int:
    """The recording branch of ``lidarup upsample``: exit 0, 1 (bad messages / truncated input:
    reported, the output holds every whole message) or raises CLIError (exit 2, nothing written)."""

    if len(args.inputs) != 1:
        raise CLIError("a recording is upsampled on its own: pass one recording and -o OUTPUT (a recording of its kind)")
    for flag, bad in (("--report", args.report), ("--format", args.format)):
        if bad:
            raise CLIError(f"{flag} is for point-cloud files; a recording's output is a recording of its own kind")
    src, dst = Path(args.inputs[0]), Path(args.output)
    try:
        need_extra("reading ROS bags and MCAP files")
        output_kind(detect_kind(src), dst)
    except RecordingError as exc:
        raise CLIError(str(exc)) from None
    params, geom = model_for(args, get_sensor(args.sensor))
    bar = progress(None, args.quiet, unit="msg")

    def start(total):
        bar.total = total
        bar.refresh()

    t0 = time.perf_counter()
    try:
        summary = upsample_recording(
            params, src, dst, geom, topic=args.topic, output_topic=args.output_topic, replace=args.replace,
            steps=args.steps, samples=args.samples, batch_size=args.batch_size, seed=args.seed, reading=args.reading,
            progress=bar.update,
            on_problem=lambda text: tqdm.write(f"{PROG}: {cli_message(text)}", file=sys.stderr),
            on_start=start)
    except RecordingError as exc:
        raise CLIError(str(exc)) from None
    finally:
        bar.close()
    secs = time.perf_counter() - t0
    if not args.quiet:
        where = f"{summary.topic} (replaced)" if args.replace else summary.output_topic
        print(f"{PROG}: {summary.upsampled} of {summary.messages} PointCloud2 message(s) of {summary.topic} "
              f"upsampled to {where} in {dst} ({summary.points_out:,} points; {summary.copied} other message(s) "
              f"copied), {secs:.1f} s, {summary.messages / secs if secs > 0 else 0.0:.2f} msg/s "
              "(includes compilation)")
    return EXIT_FILES_FAILED if summary.problems else EXIT_OK


# --------------------------------------------------------------------------------------------
# lidarup upsample CAPTURE.pcap -o OUTDIR | OUTPUT.bag | OUTPUT.mcap
# --------------------------------------------------------------------------------------------


def _batches(iterator, size: int):
    """Lists of ``size`` items; a truncated capture first yields the revolutions read so far."""
    batch = []
    try:
        for item in iterator:
            batch.append(item)
            if len(batch) == size:
                yield batch
                batch = []
    except TruncatedCaptureError:
        if batch:
            yield batch
        raise
    if batch:
        yield batch


def _capture_target(args, path: Path):
    """(sensor, the preset asked for or None, output path, format, recording writer factory or None)."""
    meta = getattr(args, "meta", None)
    wanted = None if args.sensor in (None, "hdl64e") else args.sensor  # hdl64e: the CLI default
    try:
        sensor = capture_sensor(path, meta=meta, sensor=wanted)
    except CaptureError as exc:
        raise CLIError(str(exc)) from None
    out = Path(args.output)
    to_recording = out.suffix.lower() in (".mcap", ".bag")
    fmt = args.format or "ply"
    if args.samples and fmt not in HOLDS_FIELDS and not to_recording:
        raise CLIError(f"--samples adds a per-point 'uncertainty' field, which {fmt} files cannot hold; "
                       "add --format ply, pcd, npz or las")
    writer = None
    if to_recording:  # a ROS 1 bag (.bag) or plain MCAP (.mcap) of PointCloud2 messages
        try:
            recordings.need_extra("writing ROS bags and MCAP files")
        except recordings.RecordingError as exc:
            raise CLIError(str(exc)) from None
        writer = recordings.open_writer
    elif out.exists() and not out.is_dir():
        raise CLIError(f"-o {out} exists and is not a directory")
    return sensor, wanted, out, fmt, writer


class _CaptureRun:
    """Writes the upsampled revolutions of one capture: files in OUTDIR or one recording."""

    def __init__(self, args, path: Path, sensor, out: Path, fmt: str, writer):
        self.args, self.path, self.sensor, self.out, self.fmt, self.writer = args, path, sensor, out, fmt, writer
        self.sink = None
        self.written, self.skipped, self.maes, self.base_maes = 0, 0, [], []

    def open(self) -> None:
        """Before a batch is upsampled: the recording (once), or the output folder."""
        if self.writer is not None and self.sink is None:
            self.sink = self.writer(self.out, topic=f"/{self.sensor.name}/points_dense", frame_id=self.sensor.name,
                                    with_uncertainty=bool(self.args.samples))
        elif self.writer is None:
            self.out.mkdir(parents=True, exist_ok=True)  # only once a revolution decoded: nothing left on errors

    def write(self, batch, clouds, geom) -> None:
        args, out = self.args, self.out
        for cap, cloud in zip(batch, clouds):
            label = f"{self.path}#{cap.index}"
            if self.sink is not None:
                self.sink.write(cap.timestamp, cloud)
                line = f"{label} -> {out}: {cloud.points.shape[0]:,} points ({cloud.num_generated:,} generated)"
                mae = None
            else:
                target = out / f"{self.path.stem}_{cap.index:06d}{EXT[self.fmt]}"
                line, _, mae = write_cloud(label, target, self.fmt, cloud, geom, samples=args.samples, report=args.report)
            self.written += 1
            if mae is not None:
                self.maes.append(mae[0])
                self.base_maes.append(mae[1])
            say(f"{line}, t = {cap.timestamp:.6f} s", args.quiet)


def _usable(run: _CaptureRun, batch, geom) -> list:
    """The revolutions of ``batch`` with enough returns on the rows the model is given
    (`lidarup_jax.cloud.check_known_rows`); each other one is named on stderr and counted."""
    usable = []
    for cap in batch:
        try:
            check_known_rows(prepare_scan(cap.points, geom), geom)
        except EmptyScanError as exc:
            skip(f"{run.path}#{cap.index}", exc)
            run.skipped += 1
            continue
        usable.append(cap)
    return usable


def _upsample_revolutions(run: _CaptureRun, params, geom, meta, wanted) -> int:
    """Upsample and write every revolution; the exit status (0, 1 truncated or some revolution
    skipped, 2 bad capture)."""

    args = run.args
    base_key = jax.random.key(args.seed)
    status = EXIT_OK
    try:
        for batch in _batches(read_capture(run.path, meta=meta, sensor=wanted), args.batch_size):
            batch = _usable(run, batch, geom)
            if not batch:
                continue
            run.open()
            keys = scan_keys(base_key, [c.index for c in batch])
            clouds = upsample_clouds(params, [c.points for c in batch], geom, steps=args.steps, samples=args.samples or 1,
                                     keys=keys, pad_to=args.batch_size, reading=args.reading)
            run.write(batch, clouds, geom)
    except TruncatedCaptureError as exc:
        print(f"{PROG}: {exc}", file=sys.stderr)
        status = EXIT_FILES_FAILED
    except CaptureError as exc:
        print(f"{PROG} upsample: error: {exc}", file=sys.stderr)
        status = EXIT_ERROR if run.written == 0 else EXIT_FILES_FAILED
    except BaseException:
        if run.sink is not None:  # an unexpected failure: leave nothing half-written
            run.sink.abort()
            run.sink = None
        raise
    finally:
        if run.sink is not None:  # every whole revolution read (also after a truncation) is kept
            run.sink.close()
    return EXIT_FILES_FAILED if status == EXIT_OK and run.skipped else status


def upsample_capture_command(args) -> int:
    """``lidarup upsample CAPTURE.pcap -o OUTDIR [--meta OS.json] ...``: every revolution is
    upsampled and written as ``OUTDIR/<capture>_<index:06d>.<ext>`` (default ply, which holds
    the ``generated`` flag), or into one bag/MCAP when ``-o`` ends with .mcap/.bag (needs
    `lidarup_jax.io.recordings`). Exit status 0, 1 when the capture was truncated (the whole
    revolutions are written) or a revolution had too few returns to upsample (named and
    skipped), 2 for a bad capture or usage (nothing written)."""
    captures = [p for p in args.inputs if is_capture(p)]
    if len(captures) != len(args.inputs):
        raise CLIError("give either one capture (.pcap) or point-cloud files/folders, not both")
    if len(captures) != 1:
        raise CLIError("upsample one capture (.pcap) per run")
    path = Path(captures[0])
    sensor, wanted, out, fmt, writer = _capture_target(args, path)
    positive("--steps", args.steps)
    positive("--batch-size", args.batch_size)
    positive("--samples", args.samples, 2)
    params, geom = model_for(args, sensor, report_needs_thin=True)
    if not args.quiet:
        print(f"{PROG}: {path}: {sensor.description}", file=sys.stderr)
    run = _CaptureRun(args, path, sensor, out, fmt, writer)
    status = _upsample_revolutions(run, params, geom, getattr(args, "meta", None), wanted)
    if not args.quiet:
        print(f"{PROG}: {run.written} revolution(s) of {path} written to {out}")
        print_mae_summary(run.maes, run.base_maes)
    return status

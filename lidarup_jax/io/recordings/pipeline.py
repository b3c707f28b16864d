"""`upsample_recording`: every PointCloud2 message of a topic upsampled into a copy of the recording.

Streaming: messages are read one at a time in the file's order; ``batch_size`` clouds (and the
messages between them) are held, upsampled in one sampler call (constant shape: one
compilation) and written in file order. The output is written to a temporary name next to the
target and renamed at the end, so an error leaves nothing half-written.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Callable, Optional

import jax

from lidarup_jax.checks import positive_int
from lidarup_jax.cloud import check_known_rows, prepare_scan, scan_keys, upsample_clouds
from lidarup_jax.io.recordings.kinds import (
    POINTCLOUD2,
    RecordingError,
    detect_kind,
    need_extra,
    output_kind,
    remove_path,
    replace_path,
    typestore,
)
from lidarup_jax.io.recordings.pointcloud2 import (
    cloud_fields,
    dense_message,
    intensity_scale,
    message_points,
    rows_from_ring,
)
from lidarup_jax.io.recordings.readers import Conn, open_reader
from lidarup_jax.io.recordings.writers import open_copy_writer

__all__ = ["Summary", "upsample_recording"]


@dataclasses.dataclass
class Summary:
    """What `upsample_recording` did.

    messages: PointCloud2 messages of the topic read; upsampled: those written upsampled;
    copied: other messages copied; points_out: points written on the dense topic;
    problems: one-line messages (bad messages, a truncated input); topic, output_topic, kind.
    """

    kind: str
    topic: str
    output_topic: str
    messages: int = 0
    upsampled: int = 0
    copied: int = 0
    points_out: int = 0
    problems: list = dataclasses.field(default_factory=list)


def pick_topic(conns: list, topic: Optional[str], src: Path) -> str:
    """The PointCloud2 topic to upsample: ``topic``, or the only one; RecordingError naming the choices."""
    clouds = sorted({c.topic for c in conns if c.msgtype == POINTCLOUD2})
    listing = ", ".join(clouds) if clouds else "none"
    if topic is None:
        if len(clouds) == 1:
            return clouds[0]
        raise RecordingError(f"{src}: pass --topic; PointCloud2 topics in the recording: {listing}")
    if topic not in clouds:
        others = {c.topic: c.msgtype for c in conns}
        what = f" is a {others[topic]} topic," if topic in others else " is not in the recording;"
        raise RecordingError(f"{src}: topic {topic}{what} PointCloud2 topics in the recording: {listing}")
    return topic


def stamp_text(msg) -> str:
    """`` (stamp S.NS, frame 'F')`` of a decoded message, "" when there is none (None, no header)."""
    try:
        return f" (stamp {msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d}, frame {msg.header.frame_id!r})"
    except AttributeError:
        return ""


@dataclasses.dataclass(frozen=True)
class _Job:
    """The fixed settings of one `upsample_recording` run."""

    src: Path
    kind: str
    ts: object  # the rosbags type store
    params: object
    geom: object
    topic: str
    out_topic: str
    replace: bool
    steps: int
    samples: Optional[int]
    batch_size: int
    base_key: object
    reading: str = "drop"

    def deserialize(self, raw):
        ts = self.ts
        return (ts.deserialize_ros1 if self.kind == "ros1" else ts.deserialize_cdr)(bytes(raw), POINTCLOUD2)

    def serialize(self, msg) -> bytes:
        ts = self.ts
        return bytes((ts.serialize_ros1 if self.kind == "ros1" else ts.serialize_cdr)(msg, POINTCLOUD2))


class _Stream:
    """The records since the first cloud of the current batch, written in file order by `flush`."""

    def __init__(self, job: _Job, writer, summary: Summary, progress, on_problem):
        self.job, self.writer, self.summary = job, writer, summary
        self.progress, self.report = progress, on_problem or (lambda text: None)
        self.window: list = []  # records since the first cloud of the batch, in file order
        self.batch: list = []  # (window index, message index, msg, CloudPoints, rows)
        self.scale: Optional[float] = None  # the topic's intensity scale (its first readable message)
        self.seen: dict = {}  # topic -> message type, of the records read

    def problem(self, text: str) -> None:
        self.summary.problems.append(text)
        self.report(text)

    def _points(self, msg):
        """(CloudPoints, beam rows or None) of a decoded message; raises for an unusable one."""
        if self.scale is None:
            self.scale = intensity_scale(cloud_fields(msg))
        cp = message_points(msg, self.scale)
        if cp.points.shape[0] == 0:
            raise ValueError("no finite points")
        geom = self.job.geom
        h = geom.input.image_spec.height if geom.mode == "sparse" else geom.height
        rows = rows_from_ring(cp.ring, cp.points, h) if cp.ring is not None else None
        check_known_rows(prepare_scan(cp.points, geom, rows), geom)  # too few returns: named, copied as it is
        return cp, rows

    def add(self, conn, t, raw, extra) -> None:
        """Take one record of the input; upsample and write when a batch is full."""
        job, record = self.job, (conn, t, raw, extra)
        self.seen.setdefault(conn.topic, conn.msgtype)
        if conn.topic != job.topic or conn.msgtype != POINTCLOUD2:
            self.window.append(record)
            if not self.batch:
                self.flush()
            return
        index = self.summary.messages
        self.summary.messages += 1
        msg = None
        try:
            msg = job.deserialize(raw)
            cp, rows = self._points(msg)
        except Exception as exc:  # noqa: BLE001 - the message is named, copied as it is, and skipped
            self.problem(f"{job.src}: message {index} of {job.topic}{stamp_text(msg)}: {' '.join(str(exc).split())}; "
                         "not upsampled")
            self.window.append(record)
            if not self.batch:
                self.flush()
            return
        self.window.append(record)
        self.batch.append((len(self.window) - 1, index, msg, cp, rows))
        if len(self.batch) == job.batch_size:
            self.flush()

    def flush(self) -> None:
        """Upsample the held clouds in one sampler call and write every held record."""
        job, writer, summary = self.job, self.writer, self.summary
        clouds = []
        if self.batch:
            keys = scan_keys(job.base_key, [b[1] for b in self.batch])
            clouds = upsample_clouds(job.params, [b[3].points for b in self.batch], job.geom, steps=job.steps,
                                     samples=job.samples or 1, keys=keys, pad_to=job.batch_size,
                                     rows=[b[4] for b in self.batch], reading=job.reading)
        dense = {b[0]: (b, c) for b, c in zip(self.batch, clouds)}
        for i, (conn, t, raw, extra) in enumerate(self.window):
            if conn.topic != job.topic or not job.replace or i not in dense:
                writer.write(writer.ensure(conn), t, raw, extra)
                summary.copied += conn.topic != job.topic
            if i in dense:
                (_, _, msg, cp, _), cloud = dense[i]
                out = dense_message(msg, job.ts, cp.points.shape[0], cp, cloud, self.scale, bool(job.samples),
                                    job.geom.mode == "sparse")
                handle = writer.ensure(conn, job.out_topic) if not job.replace else writer.ensure(conn)
                writer.write(handle, t, job.serialize(out), extra)
                summary.upsampled += 1
                summary.points_out += cloud.points.shape[0]
        if self.progress is not None and self.batch:
            self.progress(len(self.batch))
        self.window.clear()
        self.batch.clear()


def _check_paths(src: Path, dst: Path, batch_size: int) -> str:
    """The input's kind, after the checks that need no reading (extra, kinds, overwrite, batch size)."""
    need_extra("reading ROS bags and MCAP files")
    kind = detect_kind(src)
    output_kind(kind, dst)
    if dst.exists() and dst.resolve() == src.resolve():
        raise RecordingError(f"-o {dst} would overwrite the input; choose another output")
    positive_int(batch_size, "batch_size", where="upsample_recording")
    return kind


def _topics(reader, src: Path, topic: Optional[str], output_topic: Optional[str], replace: bool):
    """(input topic, output topic) of a run; RecordingError for unknown or clashing topics."""
    if reader.connections is not None:
        topic = pick_topic(reader.connections, topic, src)
    elif topic is None:
        raise RecordingError(f"{src}: has no index or summary to list its topics (damaged?); pass --topic")
    out_topic = topic if replace else (output_topic or f"{topic}_dense")
    if not replace and reader.connections is not None and out_topic in {c.topic for c in reader.connections}:
        raise RecordingError(f"{src}: output topic {out_topic} already exists in the recording; pass --output-topic "
                             "or --replace")
    return topic, out_topic


def _copy(reader, stream: _Stream) -> None:
    """Stream every record of ``reader`` through ``stream``; RecordingError when the topic held no cloud."""
    job = stream.job
    for c in reader.connections or []:
        if c.topic != job.topic or not job.replace:
            stream.writer.ensure(c)
    for conn, t, raw, extra in reader.records():
        stream.add(conn, t, raw, extra)
    stream.flush()
    if reader.connections is None and stream.seen.get(job.topic) != POINTCLOUD2:
        why = f" ({reader.problem})" if reader.problem else ""
        try:
            pick_topic([Conn(None, t_, m_, "", "", None) for t_, m_ in stream.seen.items()], job.topic, job.src)
        except RecordingError as exc:
            raise RecordingError(f"{exc}{why}") from None
        raise RecordingError(f"{job.src}: no whole PointCloud2 message on {job.topic}{why}")
    if reader.problem:
        stream.problem(reader.problem)


def upsample_recording(params, src, dst, geom, *, topic: Optional[str] = None, output_topic: Optional[str] = None,
                       replace: bool = False, steps: int = 8, samples: Optional[int] = None, batch_size: int = 4,
                       seed: int = 0, reading: str = "drop", progress: Optional[Callable] = None,
                       on_problem: Optional[Callable[[str], None]] = None,
                       on_start: Optional[Callable[[Optional[int]], None]] = None) -> Summary:
    """Upsample every PointCloud2 message of ``topic`` in a recording into a copy at ``dst``.

    Args:
      params: model bundle prepared for ``geom`` (`lidarup_jax.cloud.prepare_model`).
      src, dst: input and output recording (`lidarup_jax.io.recordings` docstring: kinds; ``dst``
        is replaced atomically; it must not be ``src``).
      geom: `lidarup_jax.cloud.plan_geometry` of the recording's sensor.
      topic: PointCloud2 topic (default: the only one). output_topic: default ``<topic>_dense``;
        replace: write the dense clouds on ``topic`` itself instead.
      steps, samples (K >= 2 adds 'uncertainty'), batch_size, seed: as for ``lidarup upsample``;
        message i of the topic uses ``scan_keys(key(seed), [i])`` (independent of batching);
        reading: "drop" or "keep" (`lidarup_jax.cloud.upsample_clouds`).
      progress: called with the number of messages done after each batch (e.g. tqdm.update).
      on_problem: called with each problem line as it happens.
      on_start: called once with the topic's message count (None when the input does not say).
    Returns:
      A `Summary`; bad messages and a truncated input are in ``problems`` (the output still
      holds every whole message; a message that cannot be upsampled, e.g. one without x/y/z,
      is named there and copied as it is, with no dense message for it). Raises RecordingError
      (one line) for an unusable input, an unknown topic or an output that would overwrite the
      input; nothing is left at ``dst``.
    """
    src, dst = Path(src), Path(dst)
    kind = _check_paths(src, dst, batch_size)
    ts = typestore(kind)
    reader = open_reader(src, kind)
    try:
        topic, out_topic = _topics(reader, src, topic, output_topic, replace)
    except RecordingError:
        reader.close()
        raise
    summary = Summary(kind=kind, topic=topic, output_topic=out_topic)
    if on_start is not None:
        counts = [c.count for c in reader.connections or [] if c.topic == topic]
        on_start(sum(counts) if counts and None not in counts else None)
    work = dst.parent / f".{dst.name}.tmp{os.getpid()}"  # the output is built inside, under its own name
    tmp = work / dst.name
    remove_path(work)
    work.mkdir(parents=True)
    job = _Job(src, kind, ts, params, geom, topic, out_topic, replace, steps, samples, batch_size, jax.random.key(seed), reading)
    writer = None
    try:
        writer = open_copy_writer(tmp, kind, reader, ts)
        _copy(reader, _Stream(job, writer, summary, progress, on_problem))
        writer.close()
        writer = None
        replace_path(tmp, dst)
    finally:
        reader.close()
        if writer is not None:
            try:
                writer.close()
            except Exception:  # noqa: BLE001 - already failing; the temporary output is removed below
                pass
        remove_path(work)
    return summary

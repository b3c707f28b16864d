"""Recording readers: (connection, receive time [ns], raw bytes, (publish time, sequence) or None)
in file order, one message at a time.

A truncated input (a recording that was cut off) is read up to its last whole message (ROS 1:
chunk records are walked without the index; MCAP: records are streamed; sqlite3: up to the
first unreadable row) and the problem is left in ``Reader.problem``.
"""

from __future__ import annotations

import dataclasses
import io
import os
import sqlite3
from bz2 import decompress as bz2_decompress
from pathlib import Path
from typing import Iterator, Optional

from lidarup_jax.io.recordings.kinds import RecordingError, ros2_metadata

__all__ = ["Conn", "Reader", "open_reader"]


@dataclasses.dataclass(frozen=True)
class Conn:
    """One connection (ROS 1), topic (ROS 2 sqlite3) or channel (MCAP) of a recording."""

    key: object
    topic: str
    msgtype: str
    msgdef: str
    digest: str
    ext: object  # ros1: ConnectionExtRosbag1; ros2: ConnectionExtRosbag2; mcap: (schema, channel)
    count: Optional[int] = None  # messages, when the index / summary says


class Reader:
    """The records of one recording (`open_reader`); ``close()`` when done."""

    connections: Optional[list] = None  # known before reading (None: found while streaming)
    problem: Optional[str] = None  # set when the input turned out to be damaged / truncated

    def records(self) -> Iterator[tuple]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class _Ros1Reader(Reader):
    def __init__(self, path: Path):
        from rosbags.rosbag1 import Reader, ReaderError

        self.path = path
        self._reader = Reader(path)
        self._open_error = None
        try:
            self._reader.open()
        except ReaderError as exc:
            self._reader = None
            self._open_error = str(exc)
        if self._reader is not None:
            self.connections = [self._conn(c) for c in self._reader.connections]

    @staticmethod
    def _conn(c) -> Conn:
        return Conn(("ros1", c.id), c.topic, c.msgtype, c.msgdef, c.digest, c.ext, c.msgcount)

    def records(self):
        if self._reader is not None:
            conns = {c.id: self._conn(c) for c in self._reader.connections}
            for c, t, raw in self._reader.messages():
                yield conns[c.id], t, raw, None
            return
        yield from self._scan()

    def _scan(self):
        """Walk the bag's records in file order without the index (rosbags' record primitives)."""
        from lz4.frame import decompress as lz4_decompress
        from rosbags.interfaces import ConnectionExtRosbag1
        from rosbags.rosbag1.reader import Header, ReaderError, RecordType, read_bytes, read_uint32
        from rosbags.typesys.msg import normalize_msgtype

        conns: dict = {}
        unpack = {"none": lambda b: b, "bz2": bz2_decompress, "lz4": lz4_decompress}

        def inner(src, size):
            while src.tell() < size:
                header = Header.read(src)
                op = header.get_uint8("op")
                if op == RecordType.CONNECTION:
                    cid, topic = header.get_uint32("conn"), header.get_string("topic")
                    body = Header.read(src)
                    if cid not in conns:
                        callerid = body.get_string("callerid") if "callerid" in body else None
                        latching = int(body.get_string("latching")) if "latching" in body else None
                        conns[cid] = Conn(("ros1", cid), topic, normalize_msgtype(body.get_string("type")),
                                           body.get_string("message_definition"), body.get_string("md5sum"),
                                           ConnectionExtRosbag1(callerid, latching))
                elif op == RecordType.MSGDATA:
                    cid, t = header.get_uint32("conn"), header.get_time("time")
                    data = read_bytes(src, read_uint32(src))
                    yield conns[cid], t, data, None
                else:
                    read_bytes(src, read_uint32(src))

        with self.path.open("rb") as f:
            f.readline()
            try:
                Header.read(f, RecordType.BAGHEADER)
                read_bytes(f, read_uint32(f))
                while True:
                    if not f.read(1):
                        return
                    f.seek(-1, os.SEEK_CUR)
                    header = Header.read(f)
                    op = header.get_uint8("op")
                    size = read_uint32(f)
                    if op == RecordType.CHUNK:
                        comp = header.get_string("compression")
                        data = f.read(size)
                        if comp == "none" or len(data) == size:
                            body = unpack[comp](data)
                            yield from inner(io.BytesIO(body), len(body))
                        if len(data) < size:
                            raise ReaderError(f"chunk at byte {f.tell() - len(data)} is cut off")
                    else:  # connection and index records after the chunks: the chunks hold them too
                        read_bytes(f, size)
            except (ReaderError, KeyError, ValueError, RuntimeError) as exc:
                self.problem = f"{self.path}: truncated or damaged ROS 1 bag ({exc}); kept the messages before it"
            finally:
                if self.problem is None:
                    self.problem = (f"{self.path}: ROS 1 bag index unusable ({self._open_error}); "
                                    "read its records in file order without it")

    def close(self):
        if self._reader is not None:
            self._reader.close()


class _Ros2SqliteReader(Reader):
    def __init__(self, path: Path):
        from rosbags.rosbag2 import Reader, ReaderError

        try:
            self._reader = Reader(path)
            self._reader.open()
        except (ReaderError, OSError) as exc:
            raise RecordingError(f"{path}: cannot open ROS 2 bag ({exc})") from None
        self.path = path
        self.meta = self._reader.metadata
        self.connections = [self._conn(c) for c in self._reader.connections]

    @staticmethod
    def _conn(c) -> Conn:
        return Conn(("ros2", c.id), c.topic, c.msgtype, c.msgdef or "", c.digest or "", c.ext, c.msgcount)

    def records(self):
        conns = {c.id: self._conn(c) for c in self._reader.connections}
        try:
            for c, t, raw in self._reader.messages():
                yield conns[c.id], t, raw, None
        except sqlite3.DatabaseError as exc:
            self.problem = f"{self.path}: truncated or damaged ROS 2 bag ({exc}); kept the messages before it"

    def close(self):
        self._reader.close()


_MCAP_ERRORS: tuple = (ValueError, EOFError, KeyError, OSError)


class _McapReader(Reader):
    """Plain MCAP file(s), streamed record by record (so a cut-off file is read up to its end)."""

    def __init__(self, files: list, name: Path, qos: Optional[dict] = None):
        self.files, self.name, self.qos = files, name, qos or {}
        self.profile = "ros2"
        self.connections = None
        try:
            from mcap.records import Header
            from mcap.stream_reader import StreamReader

            with open(files[0], "rb") as f:
                first = next(iter(StreamReader(f).records), None)
            if isinstance(first, Header):
                self.profile = first.profile
        except Exception:  # noqa: BLE001 - unreadable header: reported when the records are read
            pass
        try:  # list the channels from the summary when there is one (cheap: seeks to the footer)
            from mcap.reader import make_reader

            conns = []
            for path in files:
                with open(path, "rb") as f:
                    summary = make_reader(f).get_summary()
                if summary is None:
                    return
                counts = summary.statistics.channel_message_counts if summary.statistics is not None else {}
                for ch in summary.channels.values():
                    conns.append(dataclasses.replace(self._conn(summary.schemas.get(ch.schema_id), ch),
                                                     count=counts.get(ch.id)))
            self.connections = conns
        except Exception:  # noqa: BLE001 - no usable summary: channels are found while streaming
            self.connections = None

    @staticmethod
    def _conn(schema, ch) -> Conn:
        name = schema.name if schema is not None else ""
        text = schema.data.decode("utf-8", "replace") if schema is not None else ""
        return Conn(("mcap", ch.topic, ch.id), ch.topic, name, text, "", (schema, ch))

    def records(self):
        from mcap.exceptions import McapError
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        for path in self.files:
            schemas, chans = {}, {}
            try:
                with open(path, "rb") as f:
                    for rec in StreamReader(f, record_size_limit=None).records:
                        if isinstance(rec, Message):
                            yield chans[rec.channel_id], rec.log_time, rec.data, (rec.publish_time, rec.sequence)
                        elif isinstance(rec, Schema):
                            schemas[rec.id] = rec
                        elif isinstance(rec, Channel) and rec.id not in chans:
                            chans[rec.id] = self._conn(schemas.get(rec.schema_id), rec)
            except (McapError, *_MCAP_ERRORS) as exc:
                self.problem = (f"{path}: truncated or damaged MCAP file ({type(exc).__name__}: {exc}); "
                                "kept the messages before it")
                return


def open_reader(path: Path, kind: str) -> Reader:
    """The `Reader` of a recording of ``kind`` (`lidarup_jax.io.recordings.kinds.detect_kind`)."""
    if kind == "ros1":
        return _Ros1Reader(path)
    if kind == "ros2-sqlite3":
        return _Ros2SqliteReader(path)
    if kind == "mcap":
        return _McapReader([path], path)
    meta = ros2_metadata(path)
    files = [path / Path(p).name for p in meta.get("relative_file_paths", [])]
    missing = [str(p) for p in files if not p.is_file()]
    if missing or not files:
        raise RecordingError(f"{path}: ROS 2 bag files missing: {', '.join(missing) or 'none listed'}")
    reader = _McapReader(files, path)
    reader.meta = meta
    return reader

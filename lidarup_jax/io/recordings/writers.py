"""Recording writers: the copy of an input recording (`open_copy_writer`: its connections,
schemas and metadata kept) and a new recording of upsampled clouds (`open_writer`, e.g. from a
sensor capture). Both write under a temporary name that the caller renames at the end.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

import numpy as np

from lidarup_jax.io.recordings.kinds import POINTCLOUD2, need_extra, remove_path, replace_path, typestore
from lidarup_jax.io.recordings.pointcloud2 import dense_message
from lidarup_jax.io.recordings.readers import Conn, Reader

__all__ = ["open_copy_writer", "writer_kind", "CloudWriter", "open_writer"]


class _Writer:
    def __init__(self):
        self._ids: dict = {}

    def ensure(self, conn: Conn, topic: Optional[str] = None):
        key = (conn.key, topic)
        if key not in self._ids:
            self._ids[key] = self._add(conn, topic or conn.topic)
        return self._ids[key]


class _Ros1Writer(_Writer):
    def __init__(self, path: Path):
        from rosbags.rosbag1 import Writer

        super().__init__()
        self._w = Writer(path)
        self._w.open()

    def _add(self, conn, topic):
        ext = conn.ext
        return self._w.add_connection(topic, conn.msgtype, msgdef=conn.msgdef, md5sum=conn.digest,
                                      callerid=getattr(ext, "callerid", None), latching=getattr(ext, "latching", None))

    def write(self, handle, t, data, extra):
        self._w.write(handle, t, data)

    def close(self):
        self._w.close()


class _Ros2SqliteWriter(_Writer):
    def __init__(self, path: Path, meta: dict, store):
        from rosbags.rosbag2 import Writer

        super().__init__()
        self._ts = store
        self._w = Writer(path)
        for k, v in (meta.get("custom_data") or {}).items():
            self._w.set_custom_data(str(k), str(v))
        self._w.open()

    def _add(self, conn, topic):
        msgdef, digest = conn.msgdef, conn.digest
        if (not msgdef or not digest) and conn.msgtype in self._ts.types:
            msgdef, digest = self._ts.generate_msgdef(conn.msgtype, ros_version=2)[0], self._ts.hash_rihs01(conn.msgtype)
        ext = conn.ext
        return self._w.add_connection(topic, conn.msgtype, msgdef=msgdef or "", rihs01=digest or "unknown",
                                      serialization_format=getattr(ext, "serialization_format", "cdr"),
                                      offered_qos_profiles=getattr(ext, "offered_qos_profiles", ""))

    def write(self, handle, t, data, extra):
        self._w.write(handle, t, data)

    def close(self):
        self._w.close()


class _McapWriter(_Writer):
    """MCAP file; with ``bag_meta`` (a ROS 2 mcap bag) also the folder's metadata.yaml."""

    def __init__(self, path: Path, profile: str, bag_meta: Optional[dict] = None):
        from mcap.writer import Writer

        super().__init__()
        self.folder = None
        if bag_meta is not None:
            self.folder, self.meta = path, bag_meta
            path.mkdir()
            path = path / f"{path.name}_0.mcap"
        self.file_name = path.name
        self._f = open(path, "wb")
        self._w = Writer(self._f)
        self._w.start(profile=profile, library="lidarup-jax")
        self._schemas: dict = {}
        self.counts: dict = {}
        self.topics: dict = {}
        self.t0, self.t1, self.n = None, None, 0

    def _add(self, conn, topic):
        schema, ch = conn.ext
        sid = 0
        if schema is not None:
            skey = (schema.name, schema.encoding, bytes(schema.data))
            if skey not in self._schemas:
                self._schemas[skey] = self._w.register_schema(schema.name, schema.encoding, bytes(schema.data))
            sid = self._schemas[skey]
        cid = self._w.register_channel(topic, ch.message_encoding, sid, dict(ch.metadata))
        self.counts[cid] = 0
        self.topics[cid] = (topic, conn.msgtype, ch)
        return cid

    def write(self, handle, t, data, extra):
        pub, seq = extra if extra is not None else (t, 0)
        self._w.add_message(handle, log_time=t, data=data, publish_time=pub, sequence=seq)
        self.counts[handle] += 1
        self.n += 1
        self.t0 = t if self.t0 is None else min(self.t0, t)
        self.t1 = t if self.t1 is None else max(self.t1, t)

    def close(self):
        self._w.finish()
        self._f.close()
        if self.folder is None:
            return
        from ruamel.yaml import YAML

        old = {x["topic_metadata"]["name"]: x["topic_metadata"] for x in self.meta.get("topics_with_message_count", [])}
        topics = []
        for cid, (topic, msgtype, ch) in self.topics.items():
            tm = dict(old.get(topic) or {"name": topic, "type": msgtype, "serialization_format": "cdr",
                                         "offered_qos_profiles": ch.metadata.get("offered_qos_profiles", "")})
            tm["name"] = topic
            topics.append({"topic_metadata": tm, "message_count": self.counts[cid]})
        start, dur = int(self.t0 or 0), int((self.t1 or 0) - (self.t0 or 0))
        info = dict(self.meta)
        info.update({
            "storage_identifier": "mcap", "relative_file_paths": [self.file_name],
            "duration": {"nanoseconds": dur}, "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self.n, "topics_with_message_count": topics,
            "compression_format": "", "compression_mode": "",
            "files": [{"path": self.file_name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": dur}, "message_count": self.n}],
        })
        info.setdefault("version", 8)
        yaml = YAML(typ="safe")
        yaml.default_flow_style = False
        with open(self.folder / "metadata.yaml", "w") as f:
            yaml.dump({"rosbag2_bagfile_information": info}, f)


def open_copy_writer(tmp: Path, kind: str, reader: Reader, store):
    """The writer of a copy of ``reader``'s recording at ``tmp`` (same kind; ``store``: its type store).

    Its ``ensure(conn, topic=None)`` adds a connection like ``conn`` (on ``topic``), once, and
    returns its handle; ``write(handle, t, data, extra)`` adds a message; ``close()`` finishes.
    """
    if kind == "ros1":
        return _Ros1Writer(tmp)
    if kind == "ros2-sqlite3":
        return _Ros2SqliteWriter(tmp, reader.meta, store)
    if kind == "mcap":
        return _McapWriter(tmp, reader.profile or "ros2")
    return _McapWriter(tmp, reader.profile or "ros2", bag_meta=reader.meta)


# --------------------------------------------------------------------------------------------
# A new recording of upsampled clouds (e.g. from a sensor capture)
# --------------------------------------------------------------------------------------------


def writer_kind(path) -> str:
    """The kind `open_writer` writes for ``path``: ``.bag`` ROS 1, ``.mcap`` plain MCAP, a name
    without either suffix a ROS 2 bag folder (sqlite3 storage)."""
    suffix = Path(path).suffix.lower()
    return {".bag": "ros1", ".mcap": "mcap"}.get(suffix, "ros2-sqlite3")


class CloudWriter:
    """Writes upsampled clouds as PointCloud2 messages on one topic of a new recording.

    Use `open_writer`. Each `write(timestamp_s, cloud)` adds one message whose header stamp and
    receive time are ``timestamp_s`` (seconds, e.g. a capture's revolution time) and whose
    fields are those of `upsample_recording`'s dense clouds: x, y, z, intensity (reflectance
    x ``intensity_max``), generated and, with ``with_uncertainty``, uncertainty. The recording
    is written under a temporary name and renamed by `close()`; `abort()` removes it.
    """

    def __init__(self, path, *, topic: str, frame_id: str, with_uncertainty: bool, intensity_max: float):
        need_extra("writing ROS bags and MCAP files")
        self.path = Path(path)
        self.kind = writer_kind(self.path)
        self.topic, self.frame_id = topic, frame_id
        self.with_uncertainty, self.intensity_max = bool(with_uncertainty), float(intensity_max)
        self.count = 0
        self._ts = typestore(self.kind)
        self._tmp = self.path.parent / f".{self.path.name}.tmp{os.getpid()}"
        remove_path(self._tmp)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.kind == "ros1":
            from rosbags.rosbag1 import Writer

            self._w = Writer(self._tmp)
            self._w.open()
            self._conn = self._w.add_connection(topic, POINTCLOUD2, typestore=self._ts)
        elif self.kind == "ros2-sqlite3":
            from rosbags.rosbag2 import Writer

            self._w = Writer(self._tmp)
            self._w.open()
            self._conn = self._w.add_connection(topic, POINTCLOUD2, typestore=self._ts)
        else:
            from mcap.writer import Writer

            self._f = open(self._tmp, "wb")
            self._w = Writer(self._f)
            self._w.start(profile="ros2", library="lidarup-jax")
            msgdef = self._ts.generate_msgdef(POINTCLOUD2, ros_version=2)[0]
            schema = self._w.register_schema(POINTCLOUD2, "ros2msg", msgdef.encode())
            self._conn = self._w.register_channel(topic, "cdr", schema)

    def _message(self, stamp_ns: int, cloud):
        t = self._ts.types
        time = t["builtin_interfaces/msg/Time"](sec=int(stamp_ns // 1_000_000_000), nanosec=int(stamp_ns % 1_000_000_000))
        fields = dict(stamp=time, frame_id=self.frame_id)
        if self.kind == "ros1":
            fields["seq"] = self.count
        header = t["std_msgs/msg/Header"](**fields)
        empty = t[POINTCLOUD2](header=header, height=1, width=0, fields=[], is_bigendian=False, point_step=0,
                               row_step=0, data=np.zeros(0, np.uint8), is_dense=True)
        scale = 1.0 / self.intensity_max
        return dense_message(empty, self._ts, 0, None, cloud, scale, self.with_uncertainty, sparse=False)

    def write(self, timestamp_s: float, cloud) -> None:
        """Add `cloud` (a `lidarup_jax.cloud.UpsampledCloud`) stamped ``timestamp_s`` seconds."""
        stamp_ns = int(round(float(timestamp_s) * 1e9))
        if stamp_ns < 0:
            raise ValueError(f"timestamp {timestamp_s} s is negative")
        msg = self._message(stamp_ns, cloud)
        if self.kind == "ros1":
            self._w.write(self._conn, stamp_ns, self._ts.serialize_ros1(msg, POINTCLOUD2))
        elif self.kind == "ros2-sqlite3":
            self._w.write(self._conn, stamp_ns, self._ts.serialize_cdr(msg, POINTCLOUD2))
        else:
            self._w.add_message(self._conn, log_time=stamp_ns, data=bytes(self._ts.serialize_cdr(msg, POINTCLOUD2)),
                                publish_time=stamp_ns, sequence=self.count)
        self.count += 1

    def _finish(self) -> None:
        if self.kind == "mcap":
            self._w.finish()
            self._f.close()
        else:
            self._w.close()

    def close(self) -> None:
        """Finish the recording and move it to its name (replacing a previous one)."""
        self._finish()
        replace_path(self._tmp, self.path)

    def abort(self) -> None:
        """Drop the recording: nothing is left behind."""
        try:
            self._finish()
        finally:
            remove_path(self._tmp)


def open_writer(path, *, topic: str = "/lidar/points_dense", frame_id: str = "lidar", with_uncertainty: bool = False,
                intensity_max: float = 255.0) -> CloudWriter:
    """A `CloudWriter` for a new recording at ``path`` (kind from the name: `writer_kind`).

    Raises MissingExtraError (with the pip command) without the ``ros`` extra.
    """
    return CloudWriter(path, topic=topic, frame_id=frame_id, with_uncertainty=with_uncertainty,
                       intensity_max=intensity_max)

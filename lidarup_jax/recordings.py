"""ROS 1 bags, ROS 2 bags and MCAP files of ``sensor_msgs/PointCloud2`` in and out.

    lidarup upsample run.bag -o dense.bag --topic /velodyne_points --sensor hdl32e
    lidarup upsample run_ros2/ -o dense_ros2/ --topic /points            # sqlite3 or mcap storage
    lidarup upsample run.mcap -o dense.mcap --topic /points --replace

    from lidarup_jax.recordings import upsample_recording
    summary = upsample_recording(params, "run.bag", "dense.bag", geom, topic="/velodyne_points")

Kinds (`detect_kind`): ``ros1`` (a ``.bag`` file), ``ros2-sqlite3`` / ``ros2-mcap`` (a ROS 2 bag
folder with ``metadata.yaml``) and ``mcap`` (a plain ``.mcap`` file, ROS 2 CDR messages). The
output is of the input's kind: ``-o`` must end in ``.bag`` for a ROS 1 bag, in ``.mcap`` for an
MCAP file and in neither for a ROS 2 bag folder; converting between kinds is not done here
(``rosbags-convert`` does it).

The output is a copy of the input: every other topic and message unchanged, with its
connection / schema definitions and receive (log) times. The upsampled clouds go to a new topic
(``<topic>_dense`` by default) or replace the input topic's messages (``replace=True``); each
keeps the input message's header (stamp, frame id, ROS 1 seq) and receive time. Its fields:
x, y, z, intensity (float32, the input's own intensity scale), generated (uint8: 0 = input
point, 1 = generated) and, with ``samples``, uncertainty (float32, depth std in metres). The
input's finite points come first, bit for bit (x, y, z and intensity as float32); points with
NaN/inf coordinates (organised clouds) are dropped, so the dense cloud is unorganised
(height 1).

Intensity: the input's ``intensity`` (or ``reflectance``, ``reflectivity``, ...) field is
scaled to the model's [0, 1] as `lidarup_jax.data.formats` does for files (uint8 / int8: / 255;
otherwise by the first message's values: kept in [0, 1], / 255 up to 255, / 65535 up to
65535) and the generated points are written back in that scale. A cloud without one gets 0.

Beams: a ``ring``, ``channel`` or ``laser_id`` field gives each point's beam instead of its
elevation (`rows_from_ring`). Drivers number rings either way (the Velodyne driver and nuScenes
bottom to top, Ouster top to bottom), so the direction is taken from the scan itself: the
median elevation of each ring present, correlated with the ring number. Ring k is then row k or
row H-1-k of the sensor preset's H beams. (Sorting the rings present by elevation would shift
every beam below a ring that has no return in a scan; the ring number itself does not move.)

Streaming: messages are read one at a time in the file's order, ``batch_size`` clouds (and the
messages between them) are held, upsampled in one sampler call (constant shape: one
compilation) and written. The output is written to a temporary name next to the target and
renamed at the end, so an error leaves nothing half-written. A truncated input (a recording
that was cut off) is read up to its last whole message (ROS 1: chunk records are walked
without the index; MCAP: records are streamed; sqlite3: up to the first unreadable row); the
output holds those messages and the problem is returned in ``Summary.problems``.

Needs the ``ros`` extra: ``pip install 'lidarup-jax[ros]'`` (rosbags, mcap).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
from pathlib import Path
from typing import Callable, Iterator, Optional

import numpy as np

__all__ = [
    "EXTRA_HINT",
    "RecordingError",
    "MissingExtraError",
    "Summary",
    "detect_kind",
    "is_recording",
    "cloud_fields",
    "message_points",
    "rows_from_ring",
    "upsample_recording",
    "writer_kind",
    "CloudWriter",
    "open_writer",
]

EXTRA_HINT = "pip install 'lidarup-jax[ros]'"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
RING_NAMES = ("ring", "channel", "laser_id")
REFLECTANCE_NAMES = ("intensity", "reflectance", "reflectivity", "i", "remission", "scalar_intensity")
_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


class RecordingError(ValueError):
    """A problem with a recording (one line, naming the file, topic or message)."""


class MissingExtraError(RecordingError):
    """The optional ``ros`` extra is not installed."""


def _need(what: str):
    """Import the extra's libraries; MissingExtraError with the pip command when absent."""
    try:
        import mcap  # noqa: F401
        import rosbags  # noqa: F401
    except ImportError:
        raise MissingExtraError(f"{what} needs the optional 'ros' extra (rosbags, mcap): {EXTRA_HINT}") from None


# --------------------------------------------------------------------------------------------
# Kinds
# --------------------------------------------------------------------------------------------


def is_recording(path) -> bool:
    """True for a ``.bag`` / ``.mcap`` file or a folder with ``metadata.yaml`` (no extra needed)."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.name.lower().endswith((".bag", ".mcap"))


def _ros2_metadata(path: Path) -> dict:
    from ruamel.yaml import YAML

    try:
        meta = YAML(typ="safe").load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    except (OSError, KeyError, TypeError, ValueError) as exc:
        raise RecordingError(f"{path}: unreadable ROS 2 bag metadata.yaml ({exc})") from None
    return meta


def detect_kind(path) -> str:
    """"ros1", "ros2-sqlite3", "ros2-mcap" or "mcap"; RecordingError for anything else."""
    p = Path(path)
    if p.is_dir() and (p / "metadata.yaml").is_file():
        _need("reading ROS 2 bags")
        storage = _ros2_metadata(p).get("storage_identifier")
        if storage not in ("sqlite3", "mcap"):
            raise RecordingError(f"{p}: ROS 2 bag storage {storage!r} is not supported (sqlite3, mcap)")
        return f"ros2-{storage}"
    low = p.name.lower()
    if not p.exists():
        raise RecordingError(f"{p}: no such file or directory")
    if p.is_file() and low.endswith(".bag"):
        return "ros1"
    if p.is_file() and low.endswith(".mcap"):
        return "mcap"
    raise RecordingError(f"{p}: not a recording (a ROS 1 .bag, a ROS 2 bag folder or an .mcap file)")


def _output_kind(kind: str, out: Path) -> str:
    low = out.name.lower()
    want = "ros1" if low.endswith(".bag") else "mcap" if low.endswith(".mcap") else "ros2"
    have = "ros2" if kind.startswith("ros2") else kind
    if want != have:
        names = {"ros1": "a ROS 1 bag (-o NAME.bag)", "mcap": "an MCAP file (-o NAME.mcap)",
                 "ros2": "a ROS 2 bag folder (-o NAME, no .bag/.mcap)"}
        raise RecordingError(f"-o {out}: the input is {names[have]}, and the output is of the input's kind "
                             "(convert between kinds with rosbags-convert)")
    return kind


# --------------------------------------------------------------------------------------------
# PointCloud2 <-> numpy
# --------------------------------------------------------------------------------------------


def cloud_fields(msg) -> np.ndarray:
    """(height * width,) structured array of a PointCloud2's points (a view of ``msg.data``).

    Fields with an unknown datatype and repeated names (PCL padding) are left out; a field with
    count > 1 becomes a sub-array. Raises ValueError when the data is shorter than declared.
    """
    end = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _DTYPES or f.name in names or int(f.count) < 1:
            continue
        names.append(f.name)
        formats.append(np.dtype(end + _DTYPES[f.datatype]) if int(f.count) == 1 else (end + _DTYPES[f.datatype], int(f.count)))
        offsets.append(int(f.offset))
    step, h, w = int(msg.point_step), int(msg.height), int(msg.width)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step})
    if any(o + np.dtype(f).itemsize > step for o, f in zip(offsets, formats)):
        raise ValueError(f"PointCloud2 fields reach past point_step {step}")
    raw = msg.data
    data = (np.frombuffer(raw, np.uint8) if isinstance(raw, (bytes, bytearray, memoryview))  # e.g. mcap_ros2's decoder
            else np.asarray(raw, dtype=np.uint8).reshape(-1))
    row = int(msg.row_step) or w * step
    need = (h - 1) * row + w * step if h and w else 0
    if data.size < need:
        raise ValueError(f"PointCloud2 data holds {data.size} bytes, less than {h} x {w} points of {step} bytes")
    if h > 1 and row != w * step:  # padded rows: drop the padding
        data = np.stack([data[i * row: i * row + w * step] for i in range(h)]).reshape(-1)
    return np.frombuffer(np.ascontiguousarray(data[: h * w * step]), dtype=dtype, count=h * w)


def _lower(arr: np.ndarray) -> dict:
    return {n.lower(): n for n in arr.dtype.names or ()}


def intensity_scale(arr: np.ndarray) -> float:
    """Factor that takes the cloud's intensity field to [0, 1] (see the module docstring); 1.0 if none."""
    names = _lower(arr)
    key = next((names[n] for n in REFLECTANCE_NAMES if n in names), None)
    if key is None:
        return 1.0
    raw = arr[key]
    if raw.dtype.kind in "iu" and raw.dtype.itemsize == 1:
        return 1.0 / 255.0
    v = raw.astype(np.float64)
    v = v[np.isfinite(v)]
    top = float(v.max()) if v.size else 0.0
    if v.size and v.min() < 0:
        raise ValueError(f"intensity field {key!r} has negative values")
    return 1.0 if top <= 1.0 else 1.0 / 255.0 if top <= 255.0 else 1.0 / 65535.0 if top <= 65535.0 else 0.0


@dataclasses.dataclass
class CloudPoints:
    """One PointCloud2's points for the model.

    points: (N, 4) float32 x, y, z [m], reflectance in [0, 1] (finite points only).
    raw_intensity: (N,) float32 the intensity as stored (0 without a field).
    ring: (N,) int64 ring field or None.
    """

    points: np.ndarray
    raw_intensity: np.ndarray
    ring: Optional[np.ndarray]


def message_points(msg, scale: float) -> CloudPoints:
    """x, y, z, reflectance (intensity * ``scale``) and ring of a PointCloud2; ValueError if no x/y/z."""
    arr = cloud_fields(msg)
    names = _lower(arr)
    missing = [a for a in ("x", "y", "z") if a not in names]
    if missing:
        raise ValueError(f"PointCloud2 has no {'/'.join(missing)} field (fields: {', '.join(f.name for f in msg.fields) or 'none'})")
    xyz = np.stack([arr[names[a]] for a in ("x", "y", "z")], axis=1)
    if xyz.ndim != 2:
        raise ValueError("PointCloud2 x/y/z fields must have count 1")
    key = next((names[n] for n in REFLECTANCE_NAMES if n in names), None)
    raw = arr[key].astype(np.float32) if key is not None else np.zeros(arr.shape[0], np.float32)
    finite = np.isfinite(xyz).all(axis=1) & np.isfinite(raw)
    refl = raw[finite].astype(np.float64) * scale
    if refl.size and (refl.min() < 0 or refl.max() > 1 + 1e-6):
        raise ValueError(f"intensity field {key!r} is outside [0, 1] after scaling by {scale:g} (values up to "
                         f"{raw[finite].max():g}; the topic's first message set the scale)")
    points = np.concatenate([xyz[finite].astype(np.float32), np.clip(refl, 0.0, 1.0).astype(np.float32)[:, None]], axis=1)
    rkey = next((names[n] for n in RING_NAMES if n in names), None)
    ring = arr[rkey][finite].astype(np.int64) if rkey is not None else None
    return CloudPoints(points, raw[finite], ring)


def rows_from_ring(ring: np.ndarray, points: np.ndarray, height: int) -> np.ndarray:
    """(N,) beam rows (0 = top) of the H-beam grid from a ring field (module docstring).

    The direction comes from the correlation of ring numbers with their median elevation in
    this scan: rings counted bottom to top give row H-1-ring, top to bottom row ring.
    Raises ValueError for ring values outside [0, H).
    """
    ring = np.asarray(ring, np.int64)
    if ring.size == 0:
        return ring
    if ring.min() < 0 or ring.max() >= height:
        raise ValueError(f"ring values in [{ring.min()}, {ring.max()}] do not fit the sensor's {height} beams "
                         "(pick the --sensor of the recording)")
    xyz = np.asarray(points, np.float64)[:, :3]
    elev = np.arctan2(xyz[:, 2], np.hypot(xyz[:, 0], xyz[:, 1]))
    present = np.unique(ring)
    if present.size < 2:
        return height - 1 - ring  # one ring: direction unknown; the ROS/Velodyne convention (bottom first)
    med = np.array([np.median(elev[ring == k]) for k in present])
    ascending = np.corrcoef(present, med)[0, 1] > 0
    return height - 1 - ring if ascending else ring


# --------------------------------------------------------------------------------------------
# Readers: (connection, receive time ns, raw bytes, (publish time, sequence)) in file order
# --------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Conn:
    key: object
    topic: str
    msgtype: str
    msgdef: str
    digest: str
    ext: object  # ros1: ConnectionExtRosbag1; ros2: ConnectionExtRosbag2; mcap: (schema, channel)
    count: Optional[int] = None  # messages, when the index / summary says


class _Reader:
    connections: Optional[list] = None  # known before reading (None: found while streaming)
    problem: Optional[str] = None  # set when the input turned out to be damaged / truncated

    def records(self) -> Iterator[tuple]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class _Ros1Reader(_Reader):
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
    def _conn(c) -> _Conn:
        return _Conn(("ros1", c.id), c.topic, c.msgtype, c.msgdef, c.digest, c.ext, c.msgcount)

    def records(self):
        if self._reader is not None:
            conns = {c.id: self._conn(c) for c in self._reader.connections}
            for c, t, raw in self._reader.messages():
                yield conns[c.id], t, raw, None
            return
        yield from self._scan()

    def _scan(self):
        """Walk the bag's records in file order without the index (rosbags' record primitives)."""
        import io
        from bz2 import decompress as bz2_decompress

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
                        conns[cid] = _Conn(("ros1", cid), topic, normalize_msgtype(body.get_string("type")),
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


class _Ros2SqliteReader(_Reader):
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
    def _conn(c) -> _Conn:
        return _Conn(("ros2", c.id), c.topic, c.msgtype, c.msgdef or "", c.digest or "", c.ext, c.msgcount)

    def records(self):
        import sqlite3

        conns = {c.id: self._conn(c) for c in self._reader.connections}
        try:
            for c, t, raw in self._reader.messages():
                yield conns[c.id], t, raw, None
        except sqlite3.DatabaseError as exc:
            self.problem = f"{self.path}: truncated or damaged ROS 2 bag ({exc}); kept the messages before it"

    def close(self):
        self._reader.close()


_MCAP_ERRORS: tuple = (ValueError, EOFError, KeyError, OSError)


class _McapReader(_Reader):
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
    def _conn(schema, ch) -> _Conn:
        name = schema.name if schema is not None else ""
        text = schema.data.decode("utf-8", "replace") if schema is not None else ""
        return _Conn(("mcap", ch.topic, ch.id), ch.topic, name, text, "", (schema, ch))

    def records(self):
        from mcap.exceptions import McapError
        from mcap.records import Channel, Header, Message, Schema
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


def _open_reader(path: Path, kind: str) -> _Reader:
    if kind == "ros1":
        return _Ros1Reader(path)
    if kind == "ros2-sqlite3":
        return _Ros2SqliteReader(path)
    if kind == "mcap":
        return _McapReader([path], path)
    meta = _ros2_metadata(path)
    files = [path / Path(p).name for p in meta.get("relative_file_paths", [])]
    missing = [str(p) for p in files if not p.is_file()]
    if missing or not files:
        raise RecordingError(f"{path}: ROS 2 bag files missing: {', '.join(missing) or 'none listed'}")
    reader = _McapReader(files, path)
    reader.meta = meta
    return reader


# --------------------------------------------------------------------------------------------
# Writers
# --------------------------------------------------------------------------------------------


class _Writer:
    def __init__(self):
        self._ids: dict = {}

    def ensure(self, conn: _Conn, topic: Optional[str] = None):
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
    def __init__(self, path: Path, meta: dict, typestore):
        from rosbags.rosbag2 import Writer

        super().__init__()
        self._ts = typestore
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


def _open_writer(tmp: Path, kind: str, reader: _Reader, typestore):
    if kind == "ros1":
        return _Ros1Writer(tmp)
    if kind == "ros2-sqlite3":
        return _Ros2SqliteWriter(tmp, reader.meta, typestore)
    if kind == "mcap":
        return _McapWriter(tmp, reader.profile or "ros2")
    return _McapWriter(tmp, reader.profile or "ros2", bag_meta=reader.meta)


# --------------------------------------------------------------------------------------------
# The pipeline
# --------------------------------------------------------------------------------------------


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


def _typestore(kind: str):
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)


def _pick_topic(conns: list, topic: Optional[str], src: Path) -> str:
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


def _dense_message(msg, ts, n_input: int, cp: CloudPoints, cloud, scale: float, with_unc: bool, sparse: bool):
    """A PointCloud2 like ``msg`` (same header) holding the upsampled cloud."""
    PointField = ts.types["sensor_msgs/msg/PointField"]
    pts = cloud.points
    m = pts.shape[0]
    n_kept = m - cloud.num_generated
    names = ["x", "y", "z", "intensity"] + (["uncertainty"] if with_unc else []) + ["generated"]
    formats = ["<f4"] * (5 if with_unc else 4) + ["u1"]
    offsets = [0, 4, 8, 12] + ([16, 20] if with_unc else [16])
    step = 24 if with_unc else 20
    table = np.zeros(m, dtype=np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": step}))
    for k, a in enumerate(("x", "y", "z")):
        table[a] = pts[:, k]
    inten = pts[:, 3] / np.float32(scale) if scale > 0 else pts[:, 3]
    if sparse:  # every finite input point is kept, in order: its own x, y, z, intensity bits
        table["x"][:n_kept], table["y"][:n_kept], table["z"][:n_kept] = cp.points[:, 0], cp.points[:, 1], cp.points[:, 2]
        inten = inten.astype(np.float32)
        inten[:n_kept] = cp.raw_intensity
    table["intensity"] = inten
    table["generated"] = cloud.generated.astype(np.uint8)
    if with_unc:
        table["uncertainty"] = cloud.uncertainty
    fields = [PointField(name=n, offset=o, datatype=7 if n != "generated" else 2, count=1) for n, o in zip(names, offsets)]
    return dataclasses.replace(msg, height=1, width=m, fields=fields, is_bigendian=False, point_step=step,
                               row_step=step * m, data=np.frombuffer(table.tobytes(), np.uint8), is_dense=True)


def upsample_recording(params, src, dst, geom, *, topic: Optional[str] = None, output_topic: Optional[str] = None,
                       replace: bool = False, steps: int = 8, samples: Optional[int] = None, batch_size: int = 4,
                       seed: int = 0, progress: Optional[Callable] = None,
                       on_problem: Optional[Callable[[str], None]] = None,
                       on_start: Optional[Callable[[Optional[int]], None]] = None) -> Summary:
    """Upsample every PointCloud2 message of ``topic`` in a recording into a copy at ``dst``.

    Args:
      params: model bundle prepared for ``geom`` (`lidarup_jax.cloud.prepare_model`).
      src, dst: input and output recording (module docstring: kinds; ``dst`` is replaced
        atomically; it must not be ``src``).
      geom: `lidarup_jax.cloud.plan_geometry` of the recording's sensor.
      topic: PointCloud2 topic (default: the only one). output_topic: default ``<topic>_dense``;
        replace: write the dense clouds on ``topic`` itself instead.
      steps, samples (K >= 2 adds 'uncertainty'), batch_size, seed: as for ``lidarup upsample``;
        message i of the topic uses ``scan_keys(key(seed), [i])`` (independent of batching).
      progress: called with the number of messages done after each batch (e.g. tqdm.update).
      on_problem: called with each problem line as it happens.
      on_start: called once with the topic's message count (None when the input does not say).
    Returns:
      A `Summary`; bad messages and a truncated input are in ``problems`` (the output still
      holds every whole message; a message that cannot be upsampled, e.g. one without x/y/z,
      is named there and copied as it is, with no dense message for it). Raises RecordingError (one line) for an unusable input, an
      unknown topic or an output that would overwrite the input; nothing is left at ``dst``.
    """
    import jax

    from lidarup_jax.cloud import scan_keys, upsample_clouds

    src, dst = Path(src), Path(dst)
    _need("reading ROS bags and MCAP files")
    kind = detect_kind(src)
    _output_kind(kind, dst)
    if dst.exists() and dst.resolve() == src.resolve():
        raise RecordingError(f"-o {dst} would overwrite the input; choose another output")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    ts = _typestore(kind)
    deser = ts.deserialize_ros1 if kind == "ros1" else ts.deserialize_cdr
    ser = ts.serialize_ros1 if kind == "ros1" else ts.serialize_cdr
    reader = _open_reader(src, kind)
    report = on_problem or (lambda text: None)
    if reader.connections is not None:
        try:
            topic = _pick_topic(reader.connections, topic, src)
        except RecordingError:
            reader.close()
            raise
    elif topic is None:
        reader.close()
        raise RecordingError(f"{src}: has no index or summary to list its topics (damaged?); pass --topic")
    out_topic = topic if replace else (output_topic or f"{topic}_dense")
    if not replace and reader.connections is not None and out_topic in {c.topic for c in reader.connections}:
        reader.close()
        raise RecordingError(f"{src}: output topic {out_topic} already exists in the recording; pass --output-topic "
                             "or --replace")
    summary = Summary(kind=kind, topic=topic, output_topic=out_topic)
    if on_start is not None:
        counts = [c.count for c in reader.connections or [] if c.topic == topic]
        on_start(sum(counts) if counts and None not in counts else None)
    work = dst.parent / f".{dst.name}.tmp{os.getpid()}"  # the output is built inside, under its own name
    tmp = work / dst.name
    _remove(work)
    work.mkdir(parents=True)
    base_key = jax.random.key(seed)
    k = samples or 1
    window: list = []  # records since the first cloud of the batch, in file order
    batch: list = []  # (window index, message index, msg, CloudPoints, rows)
    scale: list = []
    seen: dict = {}  # topic -> message type, of the records read
    writer = None

    def problem(text):
        summary.problems.append(text)
        report(text)

    def flush():
        clouds = []
        if batch:
            keys = scan_keys(base_key, [b[1] for b in batch])
            clouds = upsample_clouds(params, [b[3].points for b in batch], geom, steps=steps, samples=k, keys=keys,
                                     pad_to=batch_size, rows=[b[4] for b in batch])
        dense = {b[0]: (b, c) for b, c in zip(batch, clouds)}
        for i, (conn, t, raw, extra) in enumerate(window):
            if conn.topic != topic or not replace or i not in dense:
                writer.write(writer.ensure(conn), t, raw, extra)
                summary.copied += conn.topic != topic
            if i in dense:
                (_, _, msg, cp, _), cloud = dense[i]
                out = _dense_message(msg, ts, cp.points.shape[0], cp, cloud, scale[0], bool(samples),
                                     geom.mode == "sparse")
                handle = writer.ensure(conn, out_topic) if not replace else writer.ensure(conn)
                writer.write(handle, t, bytes(ser(out, POINTCLOUD2)), extra)
                summary.upsampled += 1
                summary.points_out += cloud.points.shape[0]
        if progress is not None and batch:
            progress(len(batch))
        window.clear()
        batch.clear()

    try:
        writer = _open_writer(tmp, kind, reader, ts)
        for c in reader.connections or []:
            if c.topic != topic or not replace:
                writer.ensure(c)
        for conn, t, raw, extra in reader.records():
            seen.setdefault(conn.topic, conn.msgtype)
            if conn.topic == topic and conn.msgtype == POINTCLOUD2:
                index = summary.messages
                summary.messages += 1
                try:
                    msg = deser(bytes(raw), POINTCLOUD2)
                    if not scale:
                        scale.append(intensity_scale(cloud_fields(msg)))
                    cp = message_points(msg, scale[0])
                    if cp.points.shape[0] == 0:
                        raise ValueError("no finite points")
                    h = geom.input.image_spec.height if geom.mode == "sparse" else geom.height
                    rows = rows_from_ring(cp.ring, cp.points, h) if cp.ring is not None else None
                except Exception as exc:  # noqa: BLE001 - the message is named, copied as it is, and skipped
                    stamp = _stamp_text(locals().get("msg"))
                    problem(f"{src}: message {index} of {topic}{stamp}: {' '.join(str(exc).split())}; not upsampled")
                    window.append((conn, t, raw, extra))
                    if not batch:
                        flush()
                    continue
                window.append((conn, t, raw, extra))
                batch.append((len(window) - 1, index, msg, cp, rows))
                if len(batch) == batch_size:
                    flush()
            else:
                window.append((conn, t, raw, extra))
                if not batch:
                    flush()
        flush()
        if reader.connections is None and seen.get(topic) != POINTCLOUD2:
            try:
                _pick_topic([_Conn(None, t_, m_, "", "", None) for t_, m_ in seen.items()], topic, src)
            except RecordingError as exc:
                raise RecordingError(f"{exc}" + (f" ({reader.problem})" if reader.problem else "")) from None
            raise RecordingError(f"{src}: no whole PointCloud2 message on {topic}"
                                 + (f" ({reader.problem})" if reader.problem else ""))
        if reader.problem:
            problem(reader.problem)
        writer.close()
        writer = None
        _replace(tmp, dst)
    finally:
        reader.close()
        if writer is not None:
            try:
                writer.close()
            except Exception:  # noqa: BLE001 - already failing; the temporary output is removed below
                pass
        _remove(work)
    return summary


def _stamp_text(msg) -> str:
    try:
        return f" (stamp {msg.header.stamp.sec}.{msg.header.stamp.nanosec:09d}, frame {msg.header.frame_id!r})"
    except AttributeError:
        return ""


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink()


def _replace(tmp: Path, dst: Path) -> None:
    """Move ``tmp`` to ``dst``, replacing a previous output (a file atomically; a folder by renames)."""
    if dst.is_dir() and not dst.is_symlink():
        old = dst.parent / f".{dst.name}.old{os.getpid()}"
        os.replace(dst, old)
        os.replace(tmp, dst)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, dst)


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
        _need("writing ROS bags and MCAP files")
        self.path = Path(path)
        self.kind = writer_kind(self.path)
        self.topic, self.frame_id = topic, frame_id
        self.with_uncertainty, self.intensity_max = bool(with_uncertainty), float(intensity_max)
        self.count = 0
        self._ts = _typestore(self.kind)
        self._tmp = self.path.parent / f".{self.path.name}.tmp{os.getpid()}"
        _remove(self._tmp)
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
        return _dense_message(empty, self._ts, 0, None, cloud, scale, self.with_uncertainty, sparse=False)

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
        _replace(self._tmp, self.path)

    def abort(self) -> None:
        """Drop the recording: nothing is left behind."""
        try:
            self._finish()
        finally:
            _remove(self._tmp)


def open_writer(path, *, topic: str = "/lidar/points_dense", frame_id: str = "lidar", with_uncertainty: bool = False,
                intensity_max: float = 255.0) -> CloudWriter:
    """A `CloudWriter` for a new recording at ``path`` (kind from the name: `writer_kind`).

    Raises MissingExtraError (with the pip command) without the ``ros`` extra.
    """
    return CloudWriter(path, topic=topic, frame_id=frame_id, with_uncertainty=with_uncertainty,
                       intensity_max=intensity_max)


# --------------------------------------------------------------------------------------------
# ``lidarup upsample RECORDING -o OUTPUT`` (called by lidarup_jax.cli)
# --------------------------------------------------------------------------------------------


def cli_upsample(args) -> int:
    """The recording branch of ``lidarup upsample``: exit 0, 1 (bad messages / truncated input:
    reported, the output holds every whole message) or raises cli.CLIError (exit 2, nothing written)."""
    import sys
    import time

    from tqdm import tqdm

    from lidarup_jax import cli
    from lidarup_jax.cloud import plan_geometry, prepare_model

    if len(args.inputs) != 1:
        raise cli.CLIError("a recording is upsampled on its own: pass one recording and -o OUTPUT (a recording of its kind)")
    for flag, bad in (("--report", args.report), ("--format", args.format)):
        if bad:
            raise cli.CLIError(f"{flag} is for point-cloud files; a recording's output is a recording of its own kind")
    src, dst = Path(args.inputs[0]), Path(args.output)
    try:
        _need("reading ROS bags and MCAP files")
        _output_kind(detect_kind(src), dst)
    except RecordingError as exc:
        raise cli.CLIError(str(exc)) from None
    sensor = cli._get_sensor(args.sensor)
    params, ckpt_path = cli._load_model(args.checkpoint)
    geom = plan_geometry(params.config, sensor, args.mode, args.ratio, checkpoint_name=f"checkpoint {ckpt_path}")
    params, replaced = prepare_model(params, geom)
    cli._notes(params.config, geom, replaced, args)
    cli._enable_compile_cache(args.compile_cache)
    bar = tqdm(total=None, unit="msg", desc="upsampling", file=sys.stderr, disable=True if args.quiet else None,
               dynamic_ncols=True)

    def start(total):
        bar.total = total
        bar.refresh()

    t0 = time.perf_counter()
    try:
        summary = upsample_recording(
            params, src, dst, geom, topic=args.topic, output_topic=args.output_topic, replace=args.replace,
            steps=args.steps, samples=args.samples, batch_size=args.batch_size, seed=args.seed, progress=bar.update,
            on_problem=lambda text: tqdm.write(f"{cli.PROG}: {' '.join(text.split())}", file=sys.stderr),
            on_start=start)
    except RecordingError as exc:
        raise cli.CLIError(str(exc)) from None
    finally:
        bar.close()
    secs = time.perf_counter() - t0
    if not args.quiet:
        where = f"{summary.topic} (replaced)" if args.replace else summary.output_topic
        print(f"{cli.PROG}: {summary.upsampled} of {summary.messages} PointCloud2 message(s) of {summary.topic} "
              f"upsampled to {where} in {dst} ({summary.points_out:,} points; {summary.copied} other message(s) "
              f"copied), {secs:.1f} s, {summary.messages / secs if secs > 0 else 0.0:.2f} msg/s "
              "(includes compilation)")
    return cli.EXIT_FILES_FAILED if summary.problems else cli.EXIT_OK

"""Recordings in, recordings out (`lidarup_jax.io.recordings`): ROS 1 bags, ROS 2 bags (sqlite3 and
mcap storage) and plain MCAP files of PointCloud2 messages made from the real nuScenes HDL-32E
scan, upsampled by ``lidarup upsample`` with a 64x64 micro model and read back with the
libraries' own readers (rosbags for bags, mcap_ros2 for plain MCAP)."""

import dataclasses
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

pytest.importorskip("rosbags")
pytest.importorskip("mcap")

from rosbags.typesys import Stores, get_typestore  # noqa: E402

from lidarup_jax import cloud
from lidarup_jax.apps import cli
from lidarup_jax.io import recordings# noqa: E402
from lidarup_jax.model.config import ImageSpec, ModelConfig, load_config  # noqa: E402
from lidarup_jax.data.formats import read_fields  # noqa: E402
from lidarup_jax.geometry.sensors import get_sensor  # noqa: E402

NUSCENES = next((Path(__file__).resolve().parents[1] / "fixtures" / "lidar" / "nuscenes_hdl32e").glob("*.pcd.bin"))
TOPIC, OTHER = "/velodyne_points", "/chatter"
PC2 = "sensor_msgs/msg/PointCloud2"
T0 = 1_532_402_927_647_951_000  # ns, the nuScenes sweep's time stamp
N_MSG = 3


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory):
    from lidarup_jax.model.checkpoint import save_checkpoint
    from lidarup_jax.model.denoiser import init_params

    config = dataclasses.replace(
        load_config("c"), name="micro-recordings", image=ImageSpec(height=64, width=64),
        model=ModelConfig(base_channels=8, channel_multipliers=(1, 2), num_res_blocks=1, attention_levels=(False, True),
                          num_groups=4, num_heads=2))
    params = init_params(config, jax.random.key(0))
    params = params.replace(weights=jax.tree_util.tree_map(
        lambda w: w + 0.01 * jax.numpy.cos(jax.numpy.arange(w.size).reshape(w.shape)), params.weights))
    path = tmp_path_factory.mktemp("ckpt") / "micro"
    save_checkpoint(path, params, step=1)
    return path


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("xla")


def scans(n=N_MSG, every=2):
    """n real-derived scans: the nuScenes sweep (every ``every``-th point) turned by 7 deg and moved
    0.2 m per message. (N, 5) float32 x, y, z, intensity 0-255, ring (0 = lowest beam)."""
    f = read_fields(NUSCENES, fmt="nuscenes")
    base = np.stack([f["x"], f["y"], f["z"], f["intensity"], f["ring"]], axis=1)[::every].astype(np.float32)
    out = []
    for i in range(n):
        a = np.deg2rad(7.0 * i)
        s = base.copy()
        s[:, 0] = np.cos(a) * base[:, 0] - np.sin(a) * base[:, 1] + 0.2 * i
        s[:, 1] = np.sin(a) * base[:, 0] + np.cos(a) * base[:, 1]
        out.append(s)
    return out


CLOUD_DTYPE = np.dtype({"names": ["x", "y", "z", "intensity", "ring"], "formats": ["<f4", "<f4", "<f4", "<f4", "<u2"],
                        "offsets": [0, 4, 8, 12, 16], "itemsize": 20})


def pointcloud2(ts, scan, i, *, ros1, drop=()):
    """A Velodyne-driver-like PointCloud2 of ``scan`` (fields x, y, z, intensity, ring; 20-byte points)."""
    T = ts.types
    table = np.zeros(scan.shape[0], CLOUD_DTYPE)
    for k, name in enumerate(CLOUD_DTYPE.names):
        table[name] = scan[:, k]
    fields = [T["sensor_msgs/msg/PointField"](name=n, offset=CLOUD_DTYPE.fields[n][1], datatype=7 if n != "ring" else 4,
                                              count=1) for n in CLOUD_DTYPE.names if n not in drop]
    t = T0 + i * 100_000_000
    stamp = T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)
    header = (T["std_msgs/msg/Header"](seq=i, stamp=stamp, frame_id="velodyne") if ros1
              else T["std_msgs/msg/Header"](stamp=stamp, frame_id="velodyne"))
    return T[PC2](header=header, height=1, width=scan.shape[0], fields=fields, is_bigendian=False, point_step=20,
                  row_step=20 * scan.shape[0], data=np.frombuffer(table.tobytes(), np.uint8), is_dense=True)


def string(ts, i):
    return ts.types["std_msgs/msg/String"](data=f"hello {i}")


def _messages(ts, ros1, drop_x_at=None, ten_points_at=None):
    """[(topic, type, receive time ns, message)] in time order: a cloud and a string per step
    (cloud ``drop_x_at`` without its x field, cloud ``ten_points_at`` with 10 points only)."""
    out = []
    for i, s in enumerate(scans()):
        t = T0 + i * 100_000_000 + 5_000_000  # received 5 ms after the stamp
        drop = ("x",) if i == drop_x_at else ()
        s = s[:: s.shape[0] // 10][:10] if i == ten_points_at else s
        out.append((TOPIC, PC2, t, pointcloud2(ts, s, i, ros1=ros1, drop=drop)))
        out.append((OTHER, "std_msgs/msg/String", t + 1000, string(ts, i)))
    return out


def _write_rosbag(path, ros1: bool, **kw):
    """A ROS 1 bag (ros1) or a ROS 2 sqlite3 bag of `_messages`, written with rosbags."""
    from rosbags import rosbag1, rosbag2

    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    serialize = ts.serialize_ros1 if ros1 else ts.serialize_cdr
    with (rosbag1 if ros1 else rosbag2).Writer(path) as w:
        conns = {}
        for topic, typ, t, msg in _messages(ts, ros1, **kw):
            if topic not in conns:
                conns[topic] = w.add_connection(topic, typ, typestore=ts)
            w.write(conns[topic], t, serialize(msg, typ))
    return path


def write_ros1(path, **kw):
    return _write_rosbag(path, True, **kw)


def write_ros2_sqlite(path, **kw):
    return _write_rosbag(path, False, **kw)


def _write_mcap_file(f, **kw):
    from mcap.writer import Writer

    ts = get_typestore(Stores.ROS2_HUMBLE)
    w = Writer(f, chunk_size=200_000)  # ~ one cloud per chunk: a cut-off file still has whole chunks
    w.start(profile="ros2", library="test")
    chans, counts = {}, {}
    for topic, typ, t, msg in _messages(ts, False, **kw):
        if topic not in chans:
            sid = w.register_schema(typ, "ros2msg", ts.generate_msgdef(typ, ros_version=2)[0].encode())
            chans[topic] = w.register_channel(topic, "cdr", sid, {"offered_qos_profiles": ""})
            counts[topic] = (typ, 0)
        w.add_message(chans[topic], log_time=t, data=bytes(ts.serialize_cdr(msg, typ)), publish_time=t - 1000,
                      sequence=counts[topic][1])
        counts[topic] = (typ, counts[topic][1] + 1)
    w.finish()
    return counts


def write_mcap(path, **kw):
    with open(path, "wb") as f:
        _write_mcap_file(f, **kw)
    return path


def write_ros2_mcap(path, **kw):
    from ruamel.yaml import YAML

    path.mkdir()
    with open(path / "run_0.mcap", "wb") as f:
        counts = _write_mcap_file(f, **kw)
    n = sum(c for _, c in counts.values())
    info = {"version": 8, "storage_identifier": "mcap", "relative_file_paths": ["run_0.mcap"],
            "duration": {"nanoseconds": 0}, "starting_time": {"nanoseconds_since_epoch": T0}, "message_count": n,
            "topics_with_message_count": [
                {"topic_metadata": {"name": t, "type": typ, "serialization_format": "cdr", "offered_qos_profiles": ""},
                 "message_count": c} for t, (typ, c) in counts.items()],
            "compression_format": "", "compression_mode": "", "files": [], "custom_data": {}, "ros_distro": "test"}
    with open(path / "metadata.yaml", "w") as f:
        YAML(typ="safe").dump({"rosbag2_bagfile_information": info}, f)
    return path


WRITERS = {"ros1": (write_ros1, "run.bag", "dense.bag"), "ros2-sqlite3": (write_ros2_sqlite, "run", "dense"),
           "ros2-mcap": (write_ros2_mcap, "run", "dense"), "mcap": (write_mcap, "run.mcap", "dense.mcap")}


def read_back(path, kind):
    """{topic: [(receive time ns, message object, raw bytes)]} read with the libraries' own readers."""
    out = {}
    if kind == "mcap":  # an independent CDR decoder: mcap_ros2, from the file's own schemas
        pytest.importorskip("mcap_ros2")
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory

        with open(path, "rb") as f:
            for _, channel, message, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
                out.setdefault(channel.topic, []).append((message.log_time, msg, message.data))
        return out
    if kind == "ros1":
        from rosbags.rosbag1 import Reader

        ts, deser = get_typestore(Stores.ROS1_NOETIC), "deserialize_ros1"
    else:
        from rosbags.rosbag2 import Reader

        ts, deser = get_typestore(Stores.ROS2_HUMBLE), "deserialize_cdr"
    with Reader(path) as r:
        for c, t, raw in r.messages():
            out.setdefault(c.topic, []).append((t, getattr(ts, deser)(raw, c.msgtype), bytes(raw)))
    return out


def fields_of(msg):
    """Structured array of a PointCloud2 (rosbags or mcap_ros2 message object)."""
    names = [f.name for f in msg.fields]
    types = {2: "u1", 4: "<u2", 7: "<f4"}
    dt = np.dtype({"names": names, "formats": [types[f.datatype] for f in msg.fields],
                   "offsets": [f.offset for f in msg.fields], "itemsize": msg.point_step})
    return np.frombuffer(bytes(msg.data), dt, count=msg.width * msg.height)


def run(inp, out, ckpt, cache, *extra):
    return cli.main(["upsample", str(inp), "-o", str(out), "--checkpoint", str(ckpt), "--sensor", "hdl32e",
                     "--steps", "2", "--batch-size", "2", "--compile-cache", str(cache), "-q", *extra])


def _stamp(msg):
    return (msg.header.stamp.sec, msg.header.stamp.nanosec, msg.header.frame_id)


# ------------------------------------------------------------------------------ round trips


@pytest.mark.parametrize("kind", list(WRITERS))
def test_recording_round_trip(kind, ckpt, cache, tmp_path):
    write, iname, oname = WRITERS[kind]
    inp = write(tmp_path / iname)
    out = tmp_path / oname
    assert recordings.detect_kind(inp) == kind
    samples = ("--samples", "2") if kind in ("ros1", "mcap") else ()
    assert run(inp, out, ckpt, cache, *samples) == 0
    assert not [p for p in tmp_path.iterdir() if ".tmp" in p.name]  # no temporary output left
    src, got = read_back(inp, kind), read_back(out, kind)
    assert set(got) == {TOPIC, OTHER, TOPIC + "_dense"}
    assert [(t, raw) for t, _, raw in got[OTHER]] == [(t, raw) for t, _, raw in src[OTHER]]  # copied unchanged
    assert [(t, raw) for t, _, raw in got[TOPIC]] == [(t, raw) for t, _, raw in src[TOPIC]]
    dense = got[TOPIC + "_dense"]
    assert len(dense) == N_MSG
    for (t_in, m_in, _), (t_out, m_out, _) in zip(src[TOPIC], dense):
        assert t_out == t_in and _stamp(m_out) == _stamp(m_in)  # receive time, header stamp, frame id
        if kind == "ros1":
            assert m_out.header.seq == m_in.header.seq
        a, b = fields_of(m_in), fields_of(m_out)
        n = a.shape[0]
        assert b.shape[0] > n and m_out.height == 1 and m_out.width == b.shape[0]
        for name in ("x", "y", "z", "intensity"):  # the input points are a prefix, bit for bit
            np.testing.assert_array_equal(b[name][:n].view(np.uint32), a[name].view(np.uint32))
        assert not b["generated"][:n].any() and b["generated"][n:].all()
        gen_i = b["intensity"][n:]
        assert gen_i.max() > 1.5 and gen_i.max() <= 255.0 + 1e-3  # written back in the input's 0-255 scale
        r = np.hypot(b["x"][n:], b["y"][n:])
        assert np.all(np.isfinite(r)) and r.max() < 200.0
        if samples:
            u = b["uncertainty"]
            assert np.all(u[:n] == 0) and np.all(u[n:] >= 0) and u[n:].max() > 0
        else:
            assert "uncertainty" not in b.dtype.names


def test_replace_topic_and_output_matches_the_library(ckpt, cache, tmp_path):
    """--replace puts the dense clouds on the input topic; the clouds equal upsample_clouds' for the
    same message indices (so batching and the recording path change nothing)."""
    from lidarup_jax.model.checkpoint import restore_params

    inp = write_ros2_sqlite(tmp_path / "run")
    out = tmp_path / "dense"
    assert run(inp, out, ckpt, cache, "--replace") == 0
    got = read_back(out, "ros2-sqlite3")
    assert set(got) == {TOPIC, OTHER} and len(got[TOPIC]) == N_MSG
    params = restore_params(ckpt)
    geom = cloud.plan_geometry(params.config, get_sensor("hdl32e"))
    params, _ = cloud.prepare_model(params, geom)
    s = scans()[2]
    pts = np.concatenate([s[:, :3], s[:, 3:4] / 255.0], axis=1)
    ref = cloud.upsample_clouds(params, [pts], geom, steps=2, keys=cloud.scan_keys(jax.random.key(0), [2]),
                                rows=[31 - s[:, 4].astype(np.int64)])[0]
    b = fields_of(got[TOPIC][2][1])
    # same noise for message 2; the batch shapes differ (4 vs 1), so float32 rounding only
    np.testing.assert_allclose(np.stack([b["x"], b["y"], b["z"]], 1), ref.points[:, :3], rtol=1e-5, atol=1e-4)
    np.testing.assert_array_equal(b["generated"].astype(bool), ref.generated)


# ------------------------------------------------------------------------------ ring field


def test_ring_rows_match_the_beam_table_and_either_numbering():
    s = scans(1, every=1)[0]
    ring = s[:, 4].astype(np.int64)
    rows = recordings.rows_from_ring(ring, s, 32)
    np.testing.assert_array_equal(rows, 31 - ring)  # nuScenes: ring 0 is the lowest beam
    np.testing.assert_array_equal(recordings.rows_from_ring(31 - ring, s, 32), 31 - ring)  # top-first numbering
    with pytest.raises(ValueError, match="do not fit"):
        recordings.rows_from_ring(ring, s, 16)
    # the ring image agrees with the elevation image except near the sensor (ego-motion, PROVENANCE.md)
    geom = cloud.plan_geometry(dataclasses.replace(load_config("c"), image=ImageSpec(height=64, width=512)),
                               get_sensor("hdl32e"))
    pts = np.concatenate([s[:, :3], s[:, 3:4] / 255.0], axis=1)
    by_ring = cloud.prepare_scan(pts, geom, rows).sparse
    by_elev = cloud.prepare_scan(pts, geom).sparse
    far = np.linalg.norm(s[:, :3], axis=1) > 10
    assert (by_ring[..., 0] > -1).sum() > 0.9 * far.sum() / 2  # most far points land somewhere
    agree = np.mean(np.isclose(by_ring, by_elev).all(-1))
    assert agree > 0.8
    with pytest.raises(ValueError, match="rows must"):
        cloud.prepare_scan(pts, geom, rows[:-1])


def test_ring_field_moves_points_to_their_beam(tmp_path):
    """A point whose elevation says one beam but whose ring says another lands on the ring's row."""
    sensor = get_sensor("hdl32e")
    geom = cloud.plan_geometry(dataclasses.replace(load_config("c"), image=ImageSpec(height=64, width=64)), sensor)
    e = np.deg2rad(np.asarray(sensor.image_spec.beam_elevations_deg[10]))
    pts = np.array([[20 * np.cos(e), 0.0, 20 * np.sin(e), 0.5]], np.float32)
    by_elev = cloud.prepare_scan(pts, geom).sparse[..., 0] > -1
    by_ring = cloud.prepare_scan(pts, geom, np.array([3])).sparse[..., 0] > -1
    assert np.flatnonzero(by_elev.any(1)).tolist() == [10] and np.flatnonzero(by_ring.any(1)).tolist() == [3]


# ------------------------------------------------------------------------------ bad input


@pytest.mark.parametrize("kind", ["ros1", "mcap", "ros2-mcap"])
def test_truncated_recording_keeps_whole_messages_and_exits_1(kind, ckpt, cache, tmp_path, capsys):
    write, iname, oname = WRITERS[kind]
    inp = write(tmp_path / iname)
    f = inp / "run_0.mcap" if kind == "ros2-mcap" else inp
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * 0.8)])  # cut off in the last cloud
    out = tmp_path / oname
    rc = run(inp, out, ckpt, cache, "--topic", TOPIC)
    err = capsys.readouterr().err
    assert rc == 1
    assert "truncated" in err and str(f) in err
    got = read_back(out, kind)
    dense, orig = got[TOPIC + "_dense"], got[TOPIC]
    assert 1 <= len(dense) == len(orig) < N_MSG
    assert [_stamp(m) for _, m, _ in dense] == [_stamp(m) for _, m, _ in orig]


def test_unknown_topic_lists_the_pointcloud2_topics(ckpt, cache, tmp_path, capsys):
    inp = write_ros1(tmp_path / "run.bag")
    assert run(inp, tmp_path / "dense.bag", ckpt, cache, "--topic", "/points") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "/points" in err[0] and TOPIC in err[0] and OTHER not in err[0]
    assert not (tmp_path / "dense.bag").exists()
    assert run(inp, tmp_path / "dense.bag", ckpt, cache, "--topic", OTHER) == 2
    assert "std_msgs/msg/String" in capsys.readouterr().err


def test_message_without_x_is_named(ckpt, cache, tmp_path, capsys):
    inp = write_mcap(tmp_path / "run.mcap", drop_x_at=1)
    out = tmp_path / "dense.mcap"
    assert run(inp, out, ckpt, cache) == 1
    err = capsys.readouterr().err
    assert "message 1 of /velodyne_points" in err and "no x field" in err and "1532402927.747951000" in err
    got = read_back(out, "mcap")
    assert len(got[TOPIC]) == N_MSG and len(got[TOPIC + "_dense"]) == N_MSG - 1


def test_message_with_too_few_points_is_named_and_copied(ckpt, cache, tmp_path, capsys):
    inp = write_mcap(tmp_path / "run.mcap", ten_points_at=1)
    out = tmp_path / "dense.mcap"
    assert run(inp, out, ckpt, cache) == 1
    err = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert len(err) == 1 and "message 1 of /velodyne_points" in err[0] and "too few points to upsample" in err[0]
    got = read_back(out, "mcap")
    assert len(got[TOPIC]) == N_MSG and len(got[TOPIC + "_dense"]) == N_MSG - 1  # copied, not upsampled


def test_output_kind_must_match(ckpt, cache, tmp_path, capsys):
    inp = write_ros1(tmp_path / "run.bag")
    assert run(inp, tmp_path / "dense.mcap", ckpt, cache) == 2
    err = capsys.readouterr().err
    assert "ROS 1 bag" in err and len(err.strip().splitlines()) == 1


def test_missing_extra_gives_the_pip_command(ckpt, cache, tmp_path, capsys, monkeypatch):
    inp = write_ros1(tmp_path / "run.bag")
    monkeypatch.setitem(sys.modules, "rosbags", None)  # import rosbags -> ImportError
    assert run(inp, tmp_path / "dense.bag", ckpt, cache) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "pip install 'lidarup-jax[ros]'" in err[0]
    assert not (tmp_path / "dense.bag").exists()


def test_scan_keys_of_a_long_recording_match_per_sample_keys():
    """Message i of a recording gets fold_in(key, i) at any index (scan_keys no longer builds the
    keys 0..i, which compiled anew for every batch of a long recording and grew memory)."""
    from lidarup_jax.diffusion.sampling import per_sample_keys

    key = jax.random.key(3)
    idx = [998, 3, 1000, 0]
    got = jax.random.key_data(cloud.scan_keys(key, idx))
    want = jax.random.key_data(per_sample_keys(key, 1001)[np.array(idx)])
    np.testing.assert_array_equal(got, want)
    with pytest.raises(ValueError, match=r"scan_keys: scan indices must lie in \[0, 2\*\*31\)"):
        cloud.scan_keys(key, [-1])

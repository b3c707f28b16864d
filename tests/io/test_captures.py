"""Sensor captures in (`lidarup_jax.io.captures`): real Velodyne HDL-32E and Ouster OS-1-128 pcaps,
their bad-input rules, and ``lidarup upsample capture.pcap`` end to end with micro models."""

import dataclasses
import json
import re
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("velodyne_decoder")
pytest.importorskip("ouster.sdk")

from lidarup_jax.apps import cli# noqa: E402
from lidarup_jax.io.captures import CaptureError, TruncatedCaptureError, capture_sensor, read_capture, velodyne_model  # noqa: E402
from lidarup_jax.geometry.projection import pixel_indices  # noqa: E402

LIDAR = Path(__file__).resolve().parents[1] / "fixtures" / "lidar"
VELODYNE = LIDAR / "velodyne_pcap" / "veloview_monterey_hdl32e_first450.pcap"
OUSTER_PCAP = LIDAR / "ouster" / "OS-1-128_v2.3.0_1024x10_lb_n3.pcap"
OUSTER_JSON = LIDAR / "ouster" / "OS-1-128_v2.3.0_1024x10.json"
OUSTER_FRAME = LIDAR / "ouster" / "OS-1-128_v2.3.0_1024x10_lb_n3_frame0.npz"


def _own_row_share(cap, metres=10.0):
    far = np.linalg.norm(cap.points[:, :3] - np.asarray(cap.sensor.origin_m), axis=1) > metres
    rows, _, keep = pixel_indices(cap.points, cap.sensor)
    return float(np.mean(keep[far] & (rows[far] == cap.ring[far]))), int(far.sum())


@pytest.fixture(scope="module")
def velodyne_scans():
    return list(read_capture(VELODYNE))


@pytest.fixture(scope="module")
def ouster_scans():
    return list(read_capture(OUSTER_PCAP, meta=OUSTER_JSON))


def _rewrite_pcap(src, dst, edit=lambda i, buf: buf, limit=None):
    """Copy a pcap record by record through dpkt, letting ``edit`` change each record."""
    import dpkt

    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = dpkt.pcap.Reader(f)
        writer = dpkt.pcap.Writer(g, snaplen=reader.snaplen, linktype=reader.datalink())
        for i, (ts, buf) in enumerate(reader):
            if limit is not None and i >= limit:
                break
            writer.writepkt(edit(i, buf), ts=ts)
    return dst


# ------------------------------------------------------------------------------ Velodyne


def test_velodyne_model_comes_from_the_packets():
    assert velodyne_model(VELODYNE) == "HDL32E"  # factory byte 0x21
    assert capture_sensor(VELODYNE).name == "hdl32e"
    with pytest.raises(CaptureError, match="packets say Velodyne HDL32E.*not --sensor vlp16"):
        capture_sensor(VELODYNE, sensor="vlp16")


def test_velodyne_revolutions_land_in_their_own_rows(velodyne_scans):
    scans = velodyne_scans
    assert [s.index for s in scans] == [0, 1, 2]
    assert [s.points.shape[0] for s in scans] == [49913, 49537, 30149]  # the third covers 63 % of 360 deg
    assert scans[0].coverage == 1.0 and 0.5 < scans[2].coverage < 0.7
    dt = np.diff([s.timestamp for s in scans])
    assert np.all((dt > 0.04) & (dt < 0.12))  # ~10 Hz; the last, partial revolution ends early
    assert abs(scans[0].timestamp - 1355263594.208389) < 1e-6  # the pcap record time (2012-12-11)
    for s in scans:
        assert s.points.dtype == np.float32 and s.points.shape[1] == 4
        assert 0.0 <= s.points[:, 3].min() and s.points[:, 3].max() <= 1.0
        assert s.ring.min() == 0 and s.ring.max() == 31
        share, far = _own_row_share(s)
        assert far > 5000 and share >= 0.99


def test_unknown_velodyne_model_is_refused(tmp_path):
    def edit(i, buf):
        return buf[:-1] + b"\x77" if len(buf) == 1248 else buf  # factory byte of every data packet

    bad = _rewrite_pcap(VELODYNE, tmp_path / "unknown.pcap", edit, limit=50)
    with pytest.raises(CaptureError, match=r"unknown Velodyne sensor model \(factory byte 0x77"):
        list(read_capture(bad))


def test_truncated_velodyne_capture_keeps_the_whole_revolutions(tmp_path, velodyne_scans):
    blob = VELODYNE.read_bytes()
    cut = tmp_path / "cut.pcap"
    cut.write_bytes(blob[: len(blob) * 3 // 4 + 37])  # inside a record late in the second revolution
    got = []
    with pytest.raises(TruncatedCaptureError, match="cut.pcap: truncated inside record .*kept the 2 revolution"):
        for scan in read_capture(cut):
            got.append(scan)
    assert len(got) == 2
    np.testing.assert_array_equal(got[0].points, velodyne_scans[0].points)
    # the second holds every packet before the cut: a prefix of the full revolution
    n = got[1].points.shape[0]
    assert 0.9 * velodyne_scans[1].points.shape[0] < n < velodyne_scans[1].points.shape[0]
    np.testing.assert_array_equal(got[1].points, velodyne_scans[1].points[:n])
    (tmp_path / "garbage.pcap").write_bytes(b"not a capture" * 10)
    with pytest.raises(CaptureError, match="not a pcap file"):
        capture_sensor(tmp_path / "garbage.pcap")


# ------------------------------------------------------------------------------ Ouster


def test_ouster_capture_uses_the_metadata_beams(ouster_scans):
    scans = ouster_scans
    assert len(scans) == 3
    meta = json.loads(OUSTER_JSON.read_text())
    np.testing.assert_allclose(scans[0].sensor.beam_elevations_deg, meta["beam_altitude_angles"])
    assert np.all(np.diff([s.timestamp for s in scans]) > 0.09)
    # frame 0 equals the frame decoded independently (tests/fixtures .npz), point for point
    with np.load(OUSTER_FRAME) as z:
        ref = z["xyz"][z["range_mm"] > 0]
    ours = scans[0].points[:, :3]
    assert ours.shape == ref.shape
    key = lambda a: a[np.lexsort(np.round(a, 3).T[::-1])]  # noqa: E731
    np.testing.assert_allclose(key(ours), key(ref), atol=2e-3)
    for s in scans:
        share, far = _own_row_share(s)
        assert far > 50000 and share >= 0.99


def _bad_json(tmp_path, name, **changes):
    meta = json.loads(OUSTER_JSON.read_text())
    meta.update(changes)
    path = tmp_path / name
    path.write_text(json.dumps(meta))
    return path


def test_mismatched_ouster_metadata_is_an_error(tmp_path):
    meta = json.loads(OUSTER_JSON.read_text())
    fewer = _bad_json(tmp_path, "os64.json", beam_altitude_angles=meta["beam_altitude_angles"][:64],
                      beam_azimuth_angles=meta["beam_azimuth_angles"][:64],
                      data_format=dict(meta["data_format"], pixels_per_column=64))
    with pytest.raises(CaptureError, match="os64.json does not match the capture: 192 packet"):
        list(read_capture(OUSTER_PCAP, meta=fewer))
    other_id = _bad_json(tmp_path, "id.json", initialization_id=1)
    with pytest.raises(CaptureError, match="does not match the capture: .*initialization id"):
        list(read_capture(OUSTER_PCAP, meta=other_id))
    wide = _bad_json(tmp_path, "wide.json", lidar_mode="2048x10",
                     data_format=dict(meta["data_format"], columns_per_frame=2048, column_window=[0, 2047]))
    with pytest.raises(CaptureError, match="no complete 128 x 2048 frame"):
        list(read_capture(OUSTER_PCAP, meta=wide))
    with pytest.raises(CaptureError, match="no Velodyne data packets.*--meta"):
        capture_sensor(OUSTER_PCAP)


# ------------------------------------------------------------------------------ CLI


def _micro_ckpt(tmp_path_factory, height, name):
    import jax

    from lidarup_jax.model.checkpoint import save_checkpoint
    from lidarup_jax.model.config import ImageSpec, ModelConfig, load_config
    from lidarup_jax.model.denoiser import init_params

    config = dataclasses.replace(
        load_config("c"), name=name, image=ImageSpec(height=height, width=64),
        model=ModelConfig(base_channels=8, channel_multipliers=(1, 2), num_res_blocks=1,
                          attention_levels=(False, False), num_groups=4, num_heads=2),
    )
    params = init_params(config, jax.random.key(0))
    path = tmp_path_factory.mktemp("ckpt") / name
    save_checkpoint(path, params, step=1, extra={"note": "random test weights"})
    return path


@pytest.fixture(scope="module")
def ckpt64(tmp_path_factory):
    return _micro_ckpt(tmp_path_factory, 64, "micro-64")


def _run(argv, capsys):
    code = cli.main(argv)
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_upsamples_a_velodyne_capture_into_las_files(tmp_path, ckpt64, capsys):
    from lidarup_jax.data.las import read_las

    out = tmp_path / "dense"
    code, stdout, err = _run(["upsample", str(VELODYNE), "-o", str(out), "--checkpoint", str(ckpt64),
                              "--steps", "1", "--batch-size", "3", "--format", "las", "--compile-cache", "off"], capsys)
    assert code == 0, err
    files = sorted(out.iterdir())
    assert [f.name for f in files] == [f"veloview_monterey_hdl32e_first450_{i:06d}.las" for i in range(3)]
    pts, fields = read_las(files[0])
    gen = fields["generated"].astype(bool)
    assert (~gen).sum() == 49913 and gen.sum() > 0  # every measured point, then the generated rows
    assert "sparse mode, ratio 2: 32 -> 64 rows" in err and "3 revolution(s)" in stdout


def test_cli_truncated_capture_writes_the_whole_revolutions_and_exits_1(tmp_path, ckpt64, capsys):
    blob = VELODYNE.read_bytes()
    cut = tmp_path / "cut.pcap"
    cut.write_bytes(blob[: len(blob) * 3 // 4 + 37])
    out = tmp_path / "dense"
    code, _, err = _run(["upsample", str(cut), "-o", str(out), "--checkpoint", str(ckpt64), "--steps", "1",
                         "--batch-size", "3", "-q", "--compile-cache", "off"], capsys)
    assert code == 1
    assert sorted(f.name for f in out.iterdir()) == ["cut_000000.ply", "cut_000001.ply"]
    assert len(err.strip().splitlines()) == 1 and "truncated" in err and "kept the 2 revolution" in err


@pytest.mark.parametrize("name", ["dense.mcap", "dense.bag"])
def test_cli_capture_into_a_recording(tmp_path, ckpt64, capsys, name):
    """-o out.mcap / out.bag: one PointCloud2 per revolution, stamped with the revolution time;
    a truncated capture keeps its whole revolutions (exit 1) and leaves no temporary file."""
    pytest.importorskip("rosbags")
    pytest.importorskip("mcap")
    from rosbags.highlevel import AnyReader

    from lidarup_jax.io.recordings import cloud_fields

    blob = VELODYNE.read_bytes()
    cut = tmp_path / "cut.pcap"
    cut.write_bytes(blob[: len(blob) * 3 // 4 + 37])
    scans = []
    with pytest.raises(TruncatedCaptureError):
        for c in read_capture(cut):
            scans.append(c)
    out = tmp_path / name
    code, _, err = _run(["upsample", str(cut), "-o", str(out), "--checkpoint", str(ckpt64), "--steps", "1",
                         "--batch-size", "3", "--samples", "2", "-q", "--compile-cache", "off"], capsys)
    assert code == 1 and "truncated" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["cut.pcap", name])
    if name.endswith(".mcap"):
        from mcap.reader import make_reader
        from mcap_ros2.decoder import DecoderFactory

        with open(out, "rb") as f:
            decoded = [(ch.topic, msg.log_time, ros) for _, ch, msg, ros in
                       make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    else:
        with AnyReader([out]) as reader:
            decoded = [(c.topic, t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()]
    assert len(decoded) == 2
    for (topic, t, msg), scan in zip(decoded, scans):
        assert topic == "/hdl32e/points_dense" and msg.header.frame_id == "hdl32e"
        stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
        assert stamp == t and abs(stamp * 1e-9 - scan.timestamp) < 1e-6
        table = cloud_fields(msg)
        gen = table["generated"].astype(bool)
        assert (~gen).sum() == scan.points.shape[0] and gen.sum() > 0
        np.testing.assert_array_equal(table["x"][~gen], scan.points[:, 0])
        assert np.all(table["uncertainty"][~gen] == 0) and np.all(table["uncertainty"][gen] >= 0)
        assert 1.0 < float(table["intensity"].max()) <= 255.0  # written in the Velodyne 0-255 scale


def test_cli_bad_captures_write_nothing(tmp_path, ckpt64, capsys):
    meta = json.loads(OUSTER_JSON.read_text())
    fewer = _bad_json(tmp_path, "os64.json", beam_altitude_angles=meta["beam_altitude_angles"][:64],
                      beam_azimuth_angles=meta["beam_azimuth_angles"][:64],
                      data_format=dict(meta["data_format"], pixels_per_column=64))
    for argv in (["upsample", str(OUSTER_PCAP), "--meta", str(fewer)],
                 ["upsample", str(OUSTER_PCAP)],
                 ["upsample", str(VELODYNE), "--sensor", "vlp16"]):
        out = tmp_path / "never"
        code, _, err = _run(argv + ["-o", str(out), "--checkpoint", str(ckpt64), "--compile-cache", "off"], capsys)
        assert code == 2 and len(err.strip().splitlines()) == 1, err
        assert not out.exists()


def test_cli_ouster_thinned_to_32_beams_has_ground_truth(tmp_path_factory, tmp_path, capsys):
    """128 beams of the OS-1-128 capture, rows 0, 4, 8, ... kept (32 beams), x4 back to 128:
    the generated rows are compared with the real beams (--report)."""
    ckpt = _micro_ckpt(tmp_path_factory, 128, "micro-128")
    out = tmp_path / "os"
    code, stdout, err = _run(["upsample", str(OUSTER_PCAP), "--meta", str(OUSTER_JSON), "-o", str(out),
                              "--checkpoint", str(ckpt), "--mode", "thin", "--ratio", "4", "--report",
                              "--steps", "1", "--batch-size", "3", "--compile-cache", "off"], capsys)
    assert code == 0, err
    assert len(list(out.glob("*.ply"))) == 3
    found = re.search(r"over 3 scan\(s\): ([0-9.]+) m \(bilinear interpolation: ([0-9.]+) m\)", stdout)
    assert found, stdout
    ours, bilinear = float(found.group(1)), float(found.group(2))
    # random weights: no claim about quality, only that the generated rows are compared with real beams
    assert np.isfinite(ours) and 0 < bilinear < 5.0

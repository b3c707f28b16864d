"""Metrics writer: TensorBoard events (read back with tensorboardX's protobufs), JSONL, process 0 only."""

import json
import struct

import numpy as np
import pytest
from matplotlib.figure import Figure

from lidarup_jax.fitting.metrics_log import JSONL_NAME, MetricsWriter, NullWriter


def read_events(logdir):
    """Every Event in the TFRecord event files (length, crc, payload, crc)."""
    from tensorboardX.proto import event_pb2

    events = []
    for f in sorted(logdir.glob("events.out.tfevents.*")):
        data, pos = f.read_bytes(), 0
        while pos < len(data):
            (n,) = struct.unpack("<Q", data[pos : pos + 8])
            events.append(event_pb2.Event.FromString(data[pos + 12 : pos + 12 + n]))
            pos += 12 + n + 4
    return events


def summaries(logdir):
    out = []
    for ev in read_events(logdir):
        for v in ev.summary.value:
            out.append((ev.step, v))
    return out


def test_scalars_go_to_tensorboard_and_jsonl(tmp_path):
    import jax.numpy as jnp

    with MetricsWriter(tmp_path / "logs", process_index=0) as w:
        w.scalars(10, {"loss": 0.5, "lr": np.float32(1e-3)})
        w.scalars(20, {"loss": jnp.asarray(0.25), "bad": float("nan")})
    logs = tmp_path / "logs"
    got = {(step, v.tag): v.simple_value for step, v in summaries(logs) if v.HasField("simple_value")}
    assert got[(10, "loss")] == pytest.approx(0.5)
    assert got[(10, "lr")] == pytest.approx(1e-3)
    assert got[(20, "loss")] == pytest.approx(0.25)
    assert np.isnan(got[(20, "bad")])  # TensorBoard keeps the NaN
    rows = [json.loads(l) for l in (logs / JSONL_NAME).read_text().splitlines()]
    assert [r["step"] for r in rows] == [10, 20]
    assert rows[0]["loss"] == 0.5 and rows[1]["loss"] == 0.25 and rows[1]["bad"] is None  # strict JSON


def test_images_and_figures(tmp_path):
    from matplotlib import image as mpimg

    img = np.zeros((6, 10, 3), np.uint8)
    img[:, :5, 0] = 255
    fig = Figure(figsize=(2.0, 1.0), dpi=40)
    fig.add_subplot().plot([0, 1], [1, 0])
    with MetricsWriter(tmp_path, process_index=0) as w:
        w.image(3, "sample/rgb", img)
        w.image(3, "gray", np.linspace(0, 1, 20).reshape(4, 5))
        w.figure(4, "panel", fig)
    images = {(step, v.tag): v.image for step, v in summaries(tmp_path) if v.HasField("image")}
    assert (images[(3, "sample/rgb")].height, images[(3, "sample/rgb")].width) == (6, 10)
    assert (images[(4, "panel")].height, images[(4, "panel")].width) == (40, 80)
    assert images[(3, "sample/rgb")].encoded_image_string[:4] == b"\x89PNG"
    rows = [json.loads(l) for l in (tmp_path / JSONL_NAME).read_text().splitlines()]
    files = {r["image"]: r["file"] for r in rows}
    png = mpimg.imread(tmp_path / files["sample/rgb"])
    assert png.shape[:2] == (6, 10)
    np.testing.assert_allclose(png[:, :5, 0], 1.0)
    np.testing.assert_allclose(png[:, 5:, 0], 0.0)
    assert not [p for p in tmp_path.rglob(".*") if p.is_file()]  # no temp files left


def test_only_process_zero_writes(tmp_path, monkeypatch):
    import jax

    w = MetricsWriter(tmp_path / "p1", process_index=1)
    w.scalars(1, {"loss": 1.0})
    w.image(1, "x", np.zeros((2, 2), np.uint8))
    w.close()
    assert not w.active and not (tmp_path / "p1").exists()
    monkeypatch.setattr(jax, "process_index", lambda: 1)
    w = MetricsWriter(tmp_path / "auto")
    w.scalars(1, {"loss": 1.0})
    w.close()
    assert not (tmp_path / "auto").exists()
    w = MetricsWriter(tmp_path / "off", enabled=False)
    w.scalars(1, {"loss": 1.0})
    w.figure(1, "f", Figure())
    w.close()
    assert not (tmp_path / "off").exists()
    n = NullWriter()
    n.scalars(1, {"a": 1})
    n.close()


def test_bad_values_are_clear_errors(tmp_path):
    with MetricsWriter(tmp_path, process_index=0) as w:
        with pytest.raises(ValueError, match="'loss'.*single number"):
            w.scalars(1, {"loss": np.zeros(3)})
        with pytest.raises(ValueError, match="non-negative integer"):
            w.scalars(-1, {"loss": 1.0})
        with pytest.raises(ValueError, match="reserved"):
            w.scalars(1, {"step": 1.0})
        with pytest.raises(ValueError, match="'img'"):
            w.image(1, "img", np.zeros((2, 2, 2), np.uint8))
        with pytest.raises(ValueError, match=r"\[0, 1\]"):
            w.image(1, "img", np.full((2, 2), 2.0))

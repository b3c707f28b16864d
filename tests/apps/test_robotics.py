"""`lidarup_jax.apps.robotics`: the capture branch skips a revolution with too few returns on the
rows the model is given (named on stderr, exit 1) and upsamples the others."""

from pathlib import Path
from types import SimpleNamespace

import numpy as np

from helpers import micro_cli_params
from lidarup_jax import cloud
from lidarup_jax.apps import robotics
from lidarup_jax.apps.common import EXIT_FILES_FAILED, EXIT_OK
from lidarup_jax.data.formats import read_points
from lidarup_jax.geometry.sensors import get_sensor

NUSCENES = next((Path(__file__).resolve().parents[1] / "fixtures" / "lidar" / "nuscenes_hdl32e").glob("*.pcd.bin"))


def _revolutions():
    full = read_points(NUSCENES)
    return [SimpleNamespace(index=0, points=full, timestamp=0.0),
            SimpleNamespace(index=1, points=full[:: full.shape[0] // 10][:10], timestamp=0.1),
            SimpleNamespace(index=2, points=full, timestamp=0.2)]


def _run(path):
    args = SimpleNamespace(seed=0, batch_size=2, steps=2, samples=None, quiet=True, report=False, reading="drop")
    run = robotics._CaptureRun(args, path, get_sensor("hdl32e"), path.parent / "out", "ply", None)
    written = []
    run.open = lambda: None
    run.write = lambda batch, clouds, geom: written.extend(c.index for c in batch)
    return run, written


def test_a_revolution_with_too_few_returns_is_named_skipped_and_exits_1(monkeypatch, capsys, tmp_path):
    geom = cloud.plan_geometry(micro_cli_params().config, get_sensor("hdl32e"))
    monkeypatch.setattr(robotics, "read_capture", lambda path, meta=None, sensor=None: iter(_revolutions()))
    sampled = []
    monkeypatch.setattr(robotics, "upsample_clouds", lambda params, clouds, geom, **kw: sampled.append(len(clouds)) or
                        [None] * len(clouds))
    run, written = _run(tmp_path / "cap.pcap")
    assert robotics._upsample_revolutions(run, None, geom, None, None) == EXIT_FILES_FAILED
    assert written == [0, 2] and sampled == [1, 1] and run.skipped == 1
    err = [l for l in capsys.readouterr().err.splitlines() if l.strip()]
    assert len(err) == 1 and err[0].startswith(f"lidarup: skipped {tmp_path / 'cap.pcap'}#1: only ")
    assert "too few points to upsample" in err[0]


def test_whole_revolutions_only_exit_0(monkeypatch, tmp_path):
    geom = cloud.plan_geometry(micro_cli_params().config, get_sensor("hdl32e"))
    whole = [r for r in _revolutions() if r.index != 1]
    monkeypatch.setattr(robotics, "read_capture", lambda path, meta=None, sensor=None: iter(whole))
    monkeypatch.setattr(robotics, "upsample_clouds", lambda params, clouds, geom, **kw: [None] * len(clouds))
    run, written = _run(tmp_path / "cap.pcap")
    assert robotics._upsample_revolutions(run, None, geom, None, None) == EXIT_OK
    assert written == [0, 2] and run.skipped == 0
    assert np.all([r.points.shape[0] > 10_000 for r in whole])

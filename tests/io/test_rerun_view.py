"""The interactive 3D view (`lidarup_jax.io.rerun_view`): the .rrd holds the expected entities on the
expected timelines, written by the library and by ``lidarup show --rerun``."""

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("rerun")

from lidarup_jax.apps import cli# noqa: E402
from lidarup_jax.data.formats import read_points, write_points  # noqa: E402
from lidarup_jax.io.rerun_view import ENTITIES, RerunError, ViewFrame, record  # noqa: E402

NUSCENES = next((Path(__file__).resolve().parents[1] / "fixtures" / "lidar" / "nuscenes_hdl32e").glob("*.pcd.bin"))


def _contents(path):
    """{entity path: (timelines, rows on the 'scan' timeline)} of the recording in an .rrd."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    out = {}
    for chunk in reader.stream():
        name = chunk.entity_path.lstrip("/")
        timelines, rows = out.get(name, (set(), 0))
        timelines = timelines | set(chunk.timeline_names)
        out[name] = (timelines, rows + (chunk.num_rows if "scan" in chunk.timeline_names else 0))
    return out, reader.blueprints()


@pytest.fixture(scope="module")
def scan():
    return read_points(NUSCENES)[::4]


def _upsampled(scan, seed):
    rng = np.random.default_rng(seed)
    extra = scan[rng.random(scan.shape[0]) < 0.5].copy()
    extra[:, 2] += 0.05
    points = np.concatenate([scan, extra])
    gen = np.repeat([False, True], [scan.shape[0], extra.shape[0]])
    unc = np.where(gen, rng.random(points.shape[0]), 0.0).astype(np.float32)
    return points, gen, unc


def test_recording_holds_every_entity_on_the_timelines(tmp_path, scan):
    frames = []
    for i in range(3):
        points, gen, unc = _upsampled(scan, i)
        frames.append(ViewFrame(i, scan, points, gen, unc, timestamp=1532402927.6 + 0.05 * i, label=f"scan {i}"))
    path = record(frames, tmp_path / "view.rrd", sensor="hdl32e", ratio=2)
    assert path == tmp_path / "view.rrd" and path.stat().st_size > 10_000
    assert sorted(p.name for p in tmp_path.iterdir()) == ["view.rrd"]  # no temporary left
    contents, blueprints = _contents(path)
    for entity in ENTITIES:
        timelines, rows = contents[entity]
        assert {"scan", "capture_time"} <= timelines, entity
        assert rows == 3, entity  # one row per scrubbable step
    assert len(blueprints) == 1  # the 3D view with the range images beside it
    with pytest.raises(RerunError, match="nothing to show"):
        record([], tmp_path / "empty.rrd")


def test_show_rerun_command_pairs_inputs_and_outputs(tmp_path, scan, capsys):
    points, gen, unc = _upsampled(scan, 7)
    write_points(tmp_path / "scan.ply", scan)
    write_points(tmp_path / "dense.ply", points, extra_fields={"generated": gen.astype(np.uint8), "uncertainty": unc})
    target = tmp_path / "out" / "view.rrd"
    target.parent.mkdir()
    code = cli.main(["show", "--rerun", str(tmp_path / "scan.ply"), str(tmp_path / "dense.ply"), "-o", str(target),
                     "--sensor", "hdl32e", "--ratio", "2"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "1 step(s): 1 input(s), 1 output(s)" in out
    contents, _ = _contents(target)
    assert {e: contents[e][1] for e in ENTITIES} == {e: 1 for e in ENTITIES}
    # without --rerun, -o stays required
    assert cli.main(["show", str(tmp_path / "scan.ply")]) == 2
    assert "-o OUTDIR is required" in capsys.readouterr().err

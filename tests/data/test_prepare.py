"""The `python -m lidarup_jax.data.prepare` command."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("tensorflow_datasets")

from lidarup_jax.data.prepare import main  # noqa: E402

LIDAR = Path(__file__).resolve().parents[1] / "fixtures" / "lidar"


def _kitti360_manual_dir(root: Path) -> list[Path]:
    files = sorted((LIDAR / "kitti_hdl64e").glob("*.bin"))
    assert len(files) >= 3, f"real KITTI fixture scans missing under {LIDAR / 'kitti_hdl64e'}"
    placed = []
    for (seq, frame), src in zip(((0, 0), (3, 0), (3, 1)), files):
        d = root / "data_3d_raw" / f"2013_05_28_drive_{seq:04d}_sync" / "velodyne_points" / "data"
        d.mkdir(parents=True, exist_ok=True)
        placed.append(Path(shutil.copy(src, d / f"{frame:010d}.bin")))
    return placed


def test_prepare_prints_the_scans_per_split(tmp_path, capsys):
    _kitti360_manual_dir(tmp_path / "manual")
    rc = main(["kitti360", "--manual-dir", str(tmp_path / "manual"), "--data-dir", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "train: 2 scans" in out and "test: 1 scans" in out
    assert list((tmp_path / "out").glob("kitti360/spherical_1024/1.0.0/*.array_record*"))


def test_missing_manual_dir_exits_1_with_the_download_instructions(tmp_path, capsys):
    rc = main(["kitti360", "--manual-dir", str(tmp_path / "nope"), "--data-dir", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert rc == 1
    assert "does not exist" in err and "data_3d_raw/2013_05_28_drive_" in err


def test_skip_mode_reports_the_bad_files(tmp_path, capsys):
    placed = _kitti360_manual_dir(tmp_path / "manual")
    placed[2].write_bytes(placed[2].read_bytes()[:-3])
    args = ["kitti360", "--manual-dir", str(tmp_path / "manual"), "--data-dir", str(tmp_path / "out")]
    assert main(args) == 1
    assert "multiple of 16" in capsys.readouterr().err
    assert main(args + ["--on-error", "skip"]) == 0
    out = capsys.readouterr().out
    assert "train: 1 scans" in out and "skipped 1 bad scan(s)" in out and "0000000001.bin" in out


def test_module_entry_point_prints_instructions():
    res = subprocess.run(
        [sys.executable, "-m", "lidarup_jax.data.prepare", "synlidar", "--show-instructions"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert res.returncode == 0, res.stderr
    assert "SynLiDAR/sequences/00/velodyne/000000.bin" in res.stdout

"""Atomic writes leave either the complete new file or the old one, never a partial file."""

import pytest

from lidarup_jax.io.fileio import atomic_write


def test_atomic_write_replaces_and_cleans_up(tmp_path):
    target = tmp_path / "out.bin"
    atomic_write(target, lambda f: f.write(b"first"))
    assert target.read_bytes() == b"first"

    def failing(f):
        f.write(b"partial")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError, match="disk full"):
        atomic_write(target, failing)
    assert target.read_bytes() == b"first", "the old file survives a failed write"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"], "no temporary file is left behind"


def test_missing_folder_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        atomic_write(tmp_path / "nope" / "x.bin", lambda f: f.write(b"x"))

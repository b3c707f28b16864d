"""Recording kinds, the errors of `lidarup_jax.io.recordings`, the ``ros`` extra and file moves.

Kinds: ``ros1`` (a ``.bag`` file), ``ros2-sqlite3`` / ``ros2-mcap`` (a ROS 2 bag folder with
``metadata.yaml``) and ``mcap`` (a plain ``.mcap`` file). No optional package is imported here
at module level.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

__all__ = ["EXTRA_HINT", "POINTCLOUD2", "RecordingError", "MissingExtraError", "need_extra", "is_recording",
           "ros2_metadata", "detect_kind", "output_kind", "typestore", "remove_path", "replace_path"]

EXTRA_HINT = "pip install 'lidarup-jax[ros]'"
POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"


class RecordingError(ValueError):
    """A problem with a recording (one line, naming the file, topic or message)."""


class MissingExtraError(RecordingError):
    """The optional ``ros`` extra is not installed."""


def need_extra(what: str) -> None:
    """Import the extra's libraries; MissingExtraError with the pip command when absent."""
    try:
        import mcap  # noqa: F401
        import rosbags  # noqa: F401
    except ImportError:
        raise MissingExtraError(f"{what} needs the optional 'ros' extra (rosbags, mcap): {EXTRA_HINT}") from None


def is_recording(path) -> bool:
    """True for a ``.bag`` / ``.mcap`` file or a folder with ``metadata.yaml`` (no extra needed)."""
    p = Path(path)
    if p.is_dir():
        return (p / "metadata.yaml").is_file()
    return p.name.lower().endswith((".bag", ".mcap"))


def ros2_metadata(path: Path) -> dict:
    """The ``rosbag2_bagfile_information`` of a ROS 2 bag folder's metadata.yaml; RecordingError if unreadable."""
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
        need_extra("reading ROS 2 bags")
        storage = ros2_metadata(p).get("storage_identifier")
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


def output_kind(kind: str, out: Path) -> str:
    """``kind`` when the output name ``out`` is of that kind (module docstring); RecordingError otherwise."""
    low = out.name.lower()
    want = "ros1" if low.endswith(".bag") else "mcap" if low.endswith(".mcap") else "ros2"
    have = "ros2" if kind.startswith("ros2") else kind
    if want != have:
        names = {"ros1": "a ROS 1 bag (-o NAME.bag)", "mcap": "an MCAP file (-o NAME.mcap)",
                 "ros2": "a ROS 2 bag folder (-o NAME, no .bag/.mcap)"}
        raise RecordingError(f"-o {out}: the input is {names[have]}, and the output is of the input's kind "
                             "(convert between kinds with rosbags-convert)")
    return kind


def typestore(kind: str):
    """The rosbags type store of a kind's messages (ROS 1 Noetic or ROS 2 Humble)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)


def remove_path(path: Path) -> None:
    """Remove a file, link or folder tree if present."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink()


def replace_path(tmp: Path, dst: Path) -> None:
    """Move ``tmp`` to ``dst``, replacing a previous output (a file atomically; a folder by renames)."""
    if dst.is_dir() and not dst.is_symlink():
        old = dst.parent / f".{dst.name}.old{os.getpid()}"
        os.replace(dst, old)
        os.replace(tmp, dst)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, dst)

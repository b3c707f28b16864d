"""ROS 1 bags, ROS 2 bags and MCAP files of ``sensor_msgs/PointCloud2`` in and out.

    lidarup upsample run.bag -o dense.bag --topic /velodyne_points --sensor hdl32e
    lidarup upsample run_ros2/ -o dense_ros2/ --topic /points            # sqlite3 or mcap storage
    lidarup upsample run.mcap -o dense.mcap --topic /points --replace

    from lidarup_jax.io.recordings import upsample_recording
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
(height 1). Intensity scaling and beams from ``ring`` fields: `lidarup_jax.io.recordings.pointcloud2`.

A truncated input is read up to its last whole message (`lidarup_jax.io.recordings.readers`); the
output holds those messages and the problem is returned in ``Summary.problems``. Streaming and
atomic output: `lidarup_jax.io.recordings.pipeline`. A new recording of upsampled clouds (e.g.
from a sensor capture): `open_writer`.

Modules: ``kinds`` (kinds, errors, the extra), ``pointcloud2`` (PointCloud2 <-> numpy),
``readers``, ``writers``, ``pipeline`` (`upsample_recording`). Needs the ``ros`` extra:
``pip install 'lidarup-jax[ros]'`` (rosbags, mcap), imported only when a recording is opened.
"""

from lidarup_jax.io.recordings.kinds import (
    EXTRA_HINT,
    POINTCLOUD2,
    MissingExtraError,
    RecordingError,
    detect_kind,
    is_recording,
    need_extra,
)
from lidarup_jax.io.recordings.pipeline import Summary, upsample_recording
from lidarup_jax.io.recordings.pointcloud2 import (
    REFLECTANCE_NAMES,
    RING_NAMES,
    CloudPoints,
    cloud_fields,
    intensity_scale,
    message_points,
    rows_from_ring,
)
from lidarup_jax.io.recordings.writers import CloudWriter, open_writer, writer_kind

__all__ = [
    "EXTRA_HINT",
    "POINTCLOUD2",
    "RING_NAMES",
    "REFLECTANCE_NAMES",
    "RecordingError",
    "MissingExtraError",
    "Summary",
    "detect_kind",
    "is_recording",
    "need_extra",
    "cloud_fields",
    "intensity_scale",
    "CloudPoints",
    "message_points",
    "rows_from_ring",
    "upsample_recording",
    "writer_kind",
    "CloudWriter",
    "open_writer",
]

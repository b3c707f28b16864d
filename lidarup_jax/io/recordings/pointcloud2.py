"""``sensor_msgs/PointCloud2`` <-> numpy: fields, intensity scale, beams from rings, dense clouds.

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

Dense clouds (`dense_message`): x, y, z, intensity (float32, the input's own intensity scale),
generated (uint8: 0 = input point, 1 = generated) and, with samples, uncertainty (float32, depth
std in metres); unorganised (height 1), little-endian.
"""

from __future__ import annotations

import dataclasses
from typing import Optional

import numpy as np

__all__ = ["RING_NAMES", "REFLECTANCE_NAMES", "cloud_fields", "intensity_scale", "CloudPoints", "message_points",
           "rows_from_ring", "dense_message"]

RING_NAMES = ("ring", "channel", "laser_id")
REFLECTANCE_NAMES = ("intensity", "reflectance", "reflectivity", "i", "remission", "scalar_intensity")
_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}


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


def dense_message(msg, ts, n_input: int, cp: CloudPoints, cloud, scale: float, with_unc: bool, sparse: bool):
    """A PointCloud2 like ``msg`` (same header) holding the upsampled cloud (module docstring).

    ts: the rosbags type store; cp: the input's `CloudPoints` (sparse mode: its points and raw
    intensities are written bit for bit first); cloud: the `lidarup_jax.cloud.UpsampledCloud`;
    scale: the input's intensity scale (intensity = reflectance / scale); with_unc: add the
    'uncertainty' field.
    """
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

"""Sensor captures in: Velodyne and Ouster ``.pcap`` recordings decoded into revolutions.

    from lidarup_jax.io.captures import capture_sensor, read_capture

    sensor = capture_sensor("monterey.pcap")                   # the model read from the packets
    for scan in read_capture("monterey.pcap"):                 # one Capture per revolution
        scan.points, scan.ring, scan.timestamp                 # (N, 4) float32, (N,) int16, seconds

    sensor = capture_sensor("os.pcap", meta="os.json")         # Ouster: the unit's own beam angles
    scans = list(read_capture("os.pcap", meta="os.json"))

Decoding goes through each vendor's library, never a hand-written packet parser:
``velodyne-decoder`` for Velodyne (the model comes from the packets' factory bytes; HDL-32E,
VLP-16 and VLP-32C have presets in `lidarup_jax.geometry.sensors`), ``ouster-sdk`` for Ouster (the
metadata json gives the beam altitude angles, which define the Sensor of that scan:
`lidarup_jax.geometry.sensors.sensor_from_ouster_metadata`). Both are optional extras:
``pip install "lidarup-jax[pcap]"``; a missing one raises `CaptureError` naming the pip command.
The pcap records themselves are read with ``dpkt`` (velodyne-decoder's own dependency).

Points: x, y, z in metres in the sensor's frame (Velodyne: velodyne-decoder's frame; Ouster: the
"sensor" frame, optical centre 36.18 mm above the origin, `Sensor.origin_m`), reflectance in
[0, 1] (Velodyne intensity / 255, Ouster REFLECTIVITY / 255). ``ring`` is each point's beam as
an image row of the Sensor: 0 = the highest beam.

Bad input: `CaptureError` (a ValueError, one line) for an unreadable file, an unknown or
unsupported sensor model, or metadata that does not match the capture. A truncated capture
yields every whole revolution it holds and then raises `TruncatedCaptureError` (a CaptureError)
saying where it was cut, so a caller keeps what was decoded and still learns of the problem.

``lidarup upsample CAPTURE.pcap`` is `lidarup_jax.apps.robotics.upsample_capture_command`.
"""

from __future__ import annotations

import dataclasses
import importlib
import warnings
from pathlib import Path
from typing import Iterator

import numpy as np

from lidarup_jax.geometry.sensors import get_sensor, sensor_from_ouster_metadata

__all__ = [
    "Capture",
    "CaptureError",
    "TruncatedCaptureError",
    "VELODYNE_PRESETS",
    "PIP_HINT",
    "is_capture",
    "capture_sensor",
    "read_capture",
    "velodyne_model",
]

PIP_HINT = 'pip install "lidarup-jax[pcap]"'
CAPTURE_EXTENSIONS = (".pcap",)
# velodyne-decoder model name -> our preset; the factory byte (last byte of a data packet) is
# 0x21 HDL-32E, 0x22 VLP-16, 0x28 VLP-32C (Velodyne manuals).
VELODYNE_PRESETS = {"HDL32E": "hdl32e", "VLP16": "vlp16", "VLP32C": "vlp32c"}
_VELODYNE_DATA_BYTES = 1206  # a Velodyne data packet's UDP payload
_PCAP_RECORD_HEADER_BYTES = 16


class CaptureError(ValueError):
    """A capture cannot be decoded (one line naming the file and the problem)."""


class TruncatedCaptureError(CaptureError):
    """The capture ends inside a record; every whole revolution before it was yielded."""


@dataclasses.dataclass(frozen=True)
class Capture:
    """One revolution of a capture.

    Attributes:
      index: revolution number in the capture (0-based, counting the yielded ones).
      timestamp: capture time of the revolution [s since the Unix epoch] (the pcap's record
        time: the host clock of the recording machine).
      device_time: the sensor's own time stamp [s] (Velodyne: top-of-hour based or GPS;
        Ouster: the frame's first column), or NaN.
      points: (N, 4) float32 x, y, z [m], reflectance [0, 1].
      ring: (N,) int16 image row of each point's beam (0 = highest beam).
      sensor: the `lidarup_jax.geometry.sensors.Sensor` the capture was recorded with.
      coverage: fraction of the 360 one-degree azimuth sectors that hold points (1 for a full
        revolution).
    """

    index: int
    timestamp: float
    device_time: float
    points: np.ndarray
    ring: np.ndarray
    sensor: object
    coverage: float


def is_capture(path) -> bool:
    """True for a file name this module reads (``.pcap``)."""
    return str(path).lower().endswith(CAPTURE_EXTENSIONS)


def _need(module: str, what: str):
    try:
        return importlib.import_module(module)
    except ImportError:
        raise CaptureError(f"reading {what} needs the optional package {module.split('.')[0]!r}: {PIP_HINT}") from None


# --------------------------------------------------------------------------------------------
# pcap records (dpkt) with truncation detection
# --------------------------------------------------------------------------------------------


def _udp_payloads(path: Path, problems: list):
    """Yield (record time [s], UDP payload bytes) of every UDP packet in a pcap.

    A record cut short (a partial record header, or a UDP payload shorter than its header says)
    ends the iteration and appends a one-line problem to ``problems``.
    """
    dpkt = _need("dpkt", "pcap files")
    size = path.stat().st_size
    consumed = 24  # the pcap global header
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise CaptureError(f"{path}: cannot be read ({exc.strerror or exc})") from None
    with f:
        try:
            reader = dpkt.pcap.Reader(f)
        except (ValueError, dpkt.dpkt.UnpackError, dpkt.dpkt.NeedData) as exc:
            raise CaptureError(f"{path}: not a pcap file ({exc}); pcapng captures must be converted first "
                               "(e.g. editcap -F pcap in.pcapng out.pcap)") from None
        it = iter(reader)
        n = 0
        while True:
            try:
                stamp, buf = next(it)
            except StopIteration:
                break
            except (dpkt.dpkt.NeedData, dpkt.dpkt.UnpackError, ValueError):
                problems.append(f"{path}: truncated after record {n} (byte {consumed} of {size}): "
                                "the last record is incomplete")
                return
            n += 1
            consumed += _PCAP_RECORD_HEADER_BYTES + len(buf)
            try:
                layer = dpkt.ethernet.Ethernet(buf)
            except (dpkt.dpkt.UnpackError, dpkt.dpkt.NeedData):
                continue
            while not isinstance(layer, dpkt.udp.UDP) and hasattr(layer, "data") and not isinstance(layer.data, bytes):
                layer = layer.data
            if not isinstance(layer, dpkt.udp.UDP):
                continue
            payload = bytes(layer.data)
            if len(payload) < layer.ulen - 8:
                problems.append(f"{path}: truncated inside record {n} (byte {consumed} of {size}): "
                                f"its UDP payload has {len(payload)} of {layer.ulen - 8} bytes")
                return
            yield float(stamp), payload
        if consumed < size:
            problems.append(f"{path}: {size - consumed} trailing bytes after the last whole record (truncated)")


# --------------------------------------------------------------------------------------------
# Velodyne
# --------------------------------------------------------------------------------------------


def velodyne_model(path) -> str:
    """velodyne-decoder's name of the model that recorded a Velodyne pcap (e.g. "HDL32E"),
    read from the factory bytes of its first data packet.

    Raises:
      CaptureError: no Velodyne data packets (an Ouster capture?) or an unknown model.
    """
    vd = _need("velodyne_decoder", "Velodyne captures")
    path = Path(path)
    problems: list = []
    for stamp, payload in _udp_payloads(path, problems):
        if len(payload) != _VELODYNE_DATA_BYTES:
            continue
        decoder = vd.ScanDecoder(vd.Config())
        packets = vd.PacketVector()
        packets.append(vd.VelodynePacket(stamp, payload))
        try:
            decoder.decode(packets)
        except RuntimeError as exc:
            raise CaptureError(f"{path}: unknown Velodyne sensor model (factory byte 0x{payload[-1]:02x}; "
                               f"velodyne-decoder: {' '.join(str(exc).split())})") from None
        return decoder.model_id.name
    if problems:
        raise CaptureError(problems[0])
    raise CaptureError(f"{path}: no Velodyne data packets ({_VELODYNE_DATA_BYTES}-byte UDP payloads); "
                       "an Ouster capture needs --meta SENSOR.json")


def _velodyne_sensor(path: Path, sensor=None):
    model = velodyne_model(path)
    if model not in VELODYNE_PRESETS:
        raise CaptureError(f"{path}: recorded by a Velodyne {model}, which has no sensor preset "
                           f"(supported: {', '.join(VELODYNE_PRESETS)})")
    found = get_sensor(VELODYNE_PRESETS[model])
    if sensor is not None:
        wanted = get_sensor(sensor)
        if wanted.name != found.name:
            raise CaptureError(f"{path}: the packets say Velodyne {model} ({found.name}), not --sensor {wanted.name}")
    return found


def _coverage(points: np.ndarray) -> float:
    if points.shape[0] == 0:
        return 0.0
    az = np.degrees(np.arctan2(points[:, 1], points[:, 0]))
    sectors = np.unique(np.floor(az).astype(np.int64) % 360)
    return float(sectors.size / 360.0)


def _velodyne_capture(index, stamp, cloud, sensor) -> Capture:
    xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1).astype(np.float32)
    refl = np.clip(np.asarray(cloud["intensity"], np.float32) / 255.0, 0.0, 1.0)
    ring = (sensor.beams - 1 - np.asarray(cloud["ring"], np.int64)).astype(np.int16)  # ring 0 = lowest beam
    points = np.concatenate([xyz, refl[:, None]], axis=1)
    return Capture(index, float(stamp.host), float(stamp.device), points, ring, sensor, _coverage(points))


def _read_velodyne(path: Path, sensor, min_coverage: float) -> Iterator[Capture]:
    vd = _need("velodyne_decoder", "Velodyne captures")
    decoder = vd.StreamDecoder(vd.Config(model=getattr(vd.Model, _model_key(sensor))))
    problems: list = []
    index = 0

    def emit(result):
        nonlocal index
        if result is None:
            return None
        stamp, cloud = result
        cap = _velodyne_capture(index, stamp, cloud, sensor)
        if cap.coverage < min_coverage:
            return None
        index += 1
        return cap

    for stamp, payload in _udp_payloads(path, problems):
        if len(payload) != _VELODYNE_DATA_BYTES:
            continue  # position/telemetry packets
        try:
            cap = emit(decoder.decode(stamp, payload, True))
        except RuntimeError as exc:
            raise CaptureError(f"{path}: {' '.join(str(exc).split())}") from None
        if cap is not None:
            yield cap
    cap = emit(decoder.finish(True))
    if cap is not None:
        yield cap
    if problems:
        raise TruncatedCaptureError(problems[0] + f"; kept the {index} revolution(s) decoded from the whole packets before it")


def _model_key(sensor) -> str:
    for model, preset in VELODYNE_PRESETS.items():
        if preset == sensor.name:
            return model
    raise CaptureError(f"sensor {sensor.name!r} is not a Velodyne preset ({', '.join(VELODYNE_PRESETS.values())})")


# --------------------------------------------------------------------------------------------
# Ouster
# --------------------------------------------------------------------------------------------


def _ouster_sensor(path: Path, meta):
    try:
        return sensor_from_ouster_metadata(meta)
    except ValueError as exc:
        raise CaptureError(" ".join(str(exc).split())) from None


def _read_ouster(path: Path, meta, sensor, min_coverage: float) -> Iterator[Capture]:
    core = _need("ouster.sdk.core", "Ouster captures")
    opcap = _need("ouster.sdk.pcap", "Ouster captures")
    problems: list = []
    for _ in _udp_payloads(path, problems):  # byte-level check for truncation (ouster-sdk drops it silently)
        pass
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)
        try:
            source = opcap.PcapFrameSetSource(str(path), meta=[str(meta)])
        except RuntimeError as exc:
            raise CaptureError(f"{path}: ouster-sdk cannot open it with {meta}: {' '.join(str(exc).split())}") from None
    info = source.sensor_info[0]
    rows, cols = int(info.format.pixels_per_column), int(info.format.columns_per_frame)
    if rows != sensor.beams:
        raise CaptureError(f"{meta}: {sensor.beams} beam angles but {rows} pixels per column")
    lut = core.XYZLut(info)
    index = incomplete = 0
    try:
        for frames in source:
            for frame in frames:
                if frame is None:
                    continue
                if source.size_error_count or source.id_error_count:
                    break
                if not frame.complete():
                    incomplete += 1
                    continue
                rng = np.asarray(frame.field(core.ChanField.RANGE))
                xyz = np.asarray(lut(rng), np.float64).reshape(rows, cols, 3)
                valid = rng > 0
                refl = np.asarray(frame.field(core.ChanField.REFLECTIVITY), np.float32) / 255.0
                pts = np.concatenate([xyz[valid], np.clip(refl[valid], 0.0, 1.0)[:, None]], axis=1).astype(np.float32)
                ring = np.broadcast_to(np.arange(rows, dtype=np.int16)[:, None], (rows, cols))[valid]
                cap = Capture(index, frame.get_first_valid_packet_timestamp() * 1e-9,
                              float(np.asarray(frame.timestamp)[frame.get_first_valid_column()]) * 1e-9,
                              pts, np.ascontiguousarray(ring), sensor, _coverage(pts))
                if cap.coverage < min_coverage:
                    continue
                index += 1
                yield cap
    finally:
        size_err, id_err = source.size_error_count, source.id_error_count
        source.close()
    if size_err or id_err:
        what = (f"{size_err} packet(s) of another size than its data format ({rows} x {cols}, "
                f"{info.format.udp_profile_lidar})" if size_err else f"{id_err} packet(s) with another initialization id")
        raise CaptureError(f"{path}: the metadata {meta} does not match the capture: {what}")
    if index == 0 and incomplete and not problems:
        raise CaptureError(f"{path}: the metadata {meta} does not match the capture: no complete "
                           f"{rows} x {cols} frame ({incomplete} incomplete; another lidar_mode?)")
    if problems:
        raise TruncatedCaptureError(problems[0] + f"; kept the {index} whole frame(s) before it")


# --------------------------------------------------------------------------------------------
# Public entry points
# --------------------------------------------------------------------------------------------


def capture_sensor(path, *, meta=None, sensor=None):
    """The `Sensor` a capture was recorded with.

    Args:
      path: a ``.pcap`` file.
      meta: Ouster metadata json (path); None for a Velodyne capture.
      sensor: optional preset the user expects (Velodyne only): a different model in the packets
        is an error.
    Raises:
      CaptureError: see the module docstring.
    """
    path = Path(path)
    if not path.is_file():
        raise CaptureError(f"{path}: no such file")
    if meta is not None:
        found = _ouster_sensor(path, meta)
        try:  # decode up to the first frame: metadata that does not fit is found before any work
            next(iter(_read_ouster(path, meta, found, 0.0)), None)
        except TruncatedCaptureError:
            pass
        return found
    return _velodyne_sensor(path, sensor)


def read_capture(path, *, meta=None, sensor=None, min_coverage: float = 0.5) -> Iterator[Capture]:
    """Yield the revolutions of a capture in time order (see the module docstring).

    Args:
      path, meta, sensor: as `capture_sensor`.
      min_coverage: revolutions whose points cover less than this fraction of the azimuth
        sectors are skipped (the partial first/last revolution of a recording).
    Raises:
      CaptureError before the first revolution for a bad file; TruncatedCaptureError after the
      last whole one when the file is cut short.
    """
    path = Path(path)
    found = capture_sensor(path, meta=meta, sensor=sensor)
    if meta is not None:
        yield from _read_ouster(path, meta, found, float(min_coverage))
    else:
        yield from _read_velodyne(path, found, float(min_coverage))

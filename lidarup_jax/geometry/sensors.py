"""LiDAR sensors as data: beam tables, image geometry and presets.

A `Sensor` is a frozen, hashable dataclass (usable as a static jit argument) that every function
of `lidarup_jax.geometry.projection` accepts in place of an `ImageSpec`: its ``image_spec`` gives the image
size, elevation table and range limits; ``origin_m`` is the projection centre in the point
cloud's frame; ``beam_azimuths_deg`` (optional) are per-beam azimuth offsets (Ouster).

Presets (`get_sensor(name)`, names in `SENSOR_NAMES`):

* ``"hdl64e"`` (default): Velodyne HDL-64E as used for KITTI / KITTI-360 by R2DM and the paper:
  the linear table, 64 x 1024, +3° .. -25°, 1.45–80 m (SPEC.md "spherical-1024").
* ``"hdl32e"``: Velodyne HDL-32E (nuScenes LIDAR_TOP): 32 beams at +10.67° .. -30.67° in 4/3°
  steps (Velodyne's HDL-32E table; the nuScenes sweep in tests/fixtures agrees to within 0.02°
  on points beyond 20 m), 1.45–100 m. nuScenes ring index 0 is the *lowest* beam:
  row = 31 - ring. nuScenes sweeps are ego-motion compensated, so points closer than ~8 m can
  fall one beam off their ring (every kept point beyond 8 m of the fixture sweep agrees, 88.7 %
  of all kept points).
* ``"vlp16"``: Velodyne VLP-16, 16 beams at +15° .. -15° in 2° steps.
* ``"os1-128"``: Ouster OS1-128 (the measured beam_altitude_angles of the OS-1-128 v2.3.0 frame
  decoded from ouster-lidar/ouster-sdk @ 46b7bcee tests/pcaps, BSD-3; see
  tests/fixtures/lidar/PROVENANCE.md). Ouster's sensor frame puts the optical centre 36.18 mm
  above its origin (lidar_to_sensor_transform), so ``origin_m = (0, 0, 0.03618)``; without that
  shift only ~47 % of that frame's points fall into their own beam's row. The preset has no
  azimuth offsets: projecting points by their true azimuth gives Ouster's *destaggered* layout
  (every column one azimuth). The unit's offsets are `OS1_128_BEAM_AZIMUTHS_DEG`; setting them
  as ``beam_azimuths_deg`` gives the staggered (firing-order) layout instead.
* ``"os1-64"``: Ouster OS1-64, *nominal*: 64 uniformly spaced beams over the OS1-128's measured
  span (+20.95° .. -21.82°), no azimuth offsets. Real units differ per serial number: build
  your own with `Sensor.from_beam_table(...)` from the sensor's metadata.

* ``"vlp32c"``: Velodyne VLP-32C (CADC, Argoverse): the manual's 32 non-uniform laser
  elevations, +15° .. -25° (0.333° apart around the horizon), 200 m. Every point beyond 10 m of
  the CADC scans in tests/fixtures lies within 0.1° of one of them.
* ``"os0-32"``, ``"os0-64"``, ``"os0-128"``, ``"os2-32"``, ``"os2-64"``, ``"os2-128"``: Ouster
  OS0 / OS2, *nominal*: beams evenly spaced over the datasheet's vertical field of view (OS0
  90°, OS2 22.5°). Real units differ per serial number: `sensor_from_ouster_metadata(json)`
  builds the Sensor from the unit's own ``beam_altitude_angles``.

Sparse sensors: `thin_to_sparse(img, r)` keeps beams 0, r, 2r, ... of an image; `sparse_spec` /
`sparse_sensor` give the matching geometry, so ``image_to_points(thin_to_sparse(img, r),
sparse_sensor(s, r))`` returns the points of the kept beams.
"""

from __future__ import annotations

import dataclasses
import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

from lidarup_jax.checks import positive_int
from lidarup_jax.geometry.projection import elevation_table_deg, row_edges_deg, thin_rows
from lidarup_jax.model.config import ImageSpec

__all__ = [
    "Sensor",
    "SENSOR_NAMES",
    "DEFAULT_SENSOR",
    "get_sensor",
    "sparse_spec",
    "sparse_sensor",
    "thin_to_sparse",
    "OS1_128_BEAM_ALTITUDES_DEG",
    "OS1_128_BEAM_AZIMUTHS_DEG",
    "VLP32C_BEAM_ELEVATIONS_DEG",
    "OUSTER_VERTICAL_FOV_DEG",
    "sensor_from_ouster_metadata",
]


@dataclass(frozen=True)
class Sensor:
    """A spinning LiDAR and the range-image geometry used for it.

    Attributes:
      name: preset name (e.g. "hdl64e").
      image_spec: image size, elevation table (linear or per-beam, degrees, top row first) and
        range limits [m].
      mount_height_m: typical height of the sensor above the ground [m] (for synthetic scenes).
      horizontal_resolution_deg: the sensor's native azimuth step [deg] (the image width may
        differ: columns are 360° / image_spec.width wide).
      beam_azimuths_deg: optional (H,) per-beam azimuth offsets [deg], top row first: row i's
        columns are computed from (azimuth - offset_i), the staggered / firing-order layout.
        None (all presets) projects every point by its true azimuth.
      origin_m: projection centre (optical centre) in the point cloud's frame [m].
      description: one line on where the numbers come from.
    """

    name: str
    image_spec: ImageSpec
    mount_height_m: float
    horizontal_resolution_deg: float
    beam_azimuths_deg: Optional[tuple[float, ...]] = None
    origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    description: str = ""

    def __post_init__(self):
        if not isinstance(self.image_spec, ImageSpec):
            raise ValueError(f"Sensor {self.name!r}: image_spec must be an ImageSpec")
        if self.beam_azimuths_deg is not None and len(self.beam_azimuths_deg) != self.image_spec.height:
            raise ValueError(
                f"Sensor {self.name!r}: beam_azimuths_deg has {len(self.beam_azimuths_deg)} entries, "
                f"the image has {self.image_spec.height} rows"
            )
        if len(self.origin_m) != 3:
            raise ValueError(f"Sensor {self.name!r}: origin_m must be (x, y, z)")
        if not self.horizontal_resolution_deg > 0:
            raise ValueError(f"Sensor {self.name!r}: horizontal_resolution_deg must be positive")
        row_edges_deg(self.image_spec)  # validates a per-beam table (strictly decreasing)

    @property
    def beams(self) -> int:
        """Number of beams (= image rows)."""
        return self.image_spec.height

    @property
    def range_limits(self) -> tuple[float, float]:
        """(min, max) kept range [m]."""
        return (self.image_spec.min_depth, self.image_spec.max_depth)

    @property
    def beam_elevations_deg(self) -> Optional[tuple[float, ...]]:
        """Per-beam elevation table [deg], top first; None for a linear table."""
        return self.image_spec.beam_elevations_deg

    def elevation_table_deg(self) -> np.ndarray:
        """(H,) row elevations [deg] (per-beam table, or the linear table's upper cell edges)."""
        return elevation_table_deg(self.image_spec)

    @classmethod
    def from_beam_table(
        cls,
        name: str,
        elevations_deg: Sequence[float],
        *,
        width: int = 1024,
        azimuths_deg: Optional[Sequence[float]] = None,
        min_depth: float = 1.45,
        max_depth: float = 80.0,
        mount_height_m: float = 1.73,
        horizontal_resolution_deg: Optional[float] = None,
        origin_m: Sequence[float] = (0.0, 0.0, 0.0),
        description: str = "",
    ) -> "Sensor":
        """A sensor from a per-beam elevation table (e.g. Ouster metadata ``beam_altitude_angles``).

        ``elevations_deg`` may come in any order that is strictly monotonic; it is stored top
        first (``azimuths_deg``, if given, is reordered the same way). Its image drops points
        outside its beams' cells and outside [min_depth, max_depth] (``out_of_fov`` /
        ``out_of_range`` = "drop"): R2DM's clamp / occlude rules belong to its own linear
        projection, and on real sensors they would move stray returns onto the edge beams and
        let the vehicle's own returns (< min_depth) blank pixels.
        """
        elev = np.asarray(elevations_deg, dtype=np.float64)
        if elev.ndim != 1 or elev.size < 1 or not np.all(np.isfinite(elev)):
            raise ValueError(f"Sensor {name!r}: elevations_deg must be a non-empty 1-D finite table")
        order = np.argsort(-elev, kind="stable")
        if elev.size > 1 and not np.all(np.diff(elev[order]) < 0):
            raise ValueError(f"Sensor {name!r}: elevations_deg contains repeated angles")
        elev = elev[order]
        az = None
        if azimuths_deg is not None:
            az_arr = np.asarray(azimuths_deg, dtype=np.float64)
            if az_arr.shape != elev.shape:
                raise ValueError(f"Sensor {name!r}: azimuths_deg needs {elev.size} entries, got {az_arr.size}")
            az = tuple(float(a) for a in az_arr[order])
        half = 0.5 * (elev[0] - elev[1]) if elev.size > 1 else 0.5
        half_low = 0.5 * (elev[-2] - elev[-1]) if elev.size > 1 else 0.5
        spec = ImageSpec(
            height=int(elev.size),
            width=int(width),
            elevation_top_deg=float(elev[0] + half),
            elevation_bottom_deg=float(elev[-1] - half_low),
            beam_elevations_deg=tuple(float(e) for e in elev),
            min_depth=float(min_depth),
            max_depth=float(max_depth),
            out_of_fov="drop",
            out_of_range="drop",
        )
        return cls(
            name=name,
            image_spec=spec,
            mount_height_m=float(mount_height_m),
            horizontal_resolution_deg=float(horizontal_resolution_deg or 360.0 / width),
            beam_azimuths_deg=az,
            origin_m=tuple(float(o) for o in origin_m),
            description=description,
        )


# Ouster OS-1-128 (v2.3.0, 1024x10) beam intrinsics, top beam first, degrees: the
# beam_altitude_angles / beam_azimuth_angles stored with the frame decoded from
# ouster-lidar/ouster-sdk @ 46b7bcee : tests/pcaps/ (BSD-3).
OS1_128_BEAM_ALTITUDES_DEG = (
    20.95, 20.67, 20.36, 20.03, 19.73, 19.41, 19.11, 18.76, 18.47, 18.14, 17.82, 17.5, 17.19, 16.86,
    16.53, 16.2, 15.89, 15.56, 15.23, 14.9, 14.57, 14.23, 13.9, 13.57, 13.25, 12.91, 12.57, 12.22,
    11.9, 11.55, 11.2, 10.87, 10.54, 10.18, 9.84, 9.51, 9.15, 8.81, 8.47, 8.11, 7.78, 7.43, 7.08,
    6.74, 6.39, 6.04, 5.7, 5.34, 4.98, 4.64, 4.29, 3.93, 3.58, 3.24, 2.88, 2.53, 2.17, 1.82, 1.47,
    1.12, 0.78, 0.41, 0.07, -0.28, -0.64, -0.99, -1.35, -1.7, -2.07, -2.4, -2.75, -3.11, -3.46,
    -3.81, -4.15, -4.5, -4.86, -5.22, -5.57, -5.9, -6.27, -6.61, -6.97, -7.3, -7.67, -8.01, -8.35,
    -8.69, -9.05, -9.38, -9.71, -10.07, -10.42, -10.76, -11.09, -11.43, -11.78, -12.12, -12.46,
    -12.78, -13.15, -13.46, -13.8, -14.12, -14.48, -14.79, -15.11, -15.46, -15.79, -16.12, -16.45,
    -16.76, -17.11, -17.44, -17.74, -18.06, -18.39, -18.72, -19.02, -19.32, -19.67, -19.99,
    -20.27, -20.57, -20.92, -21.22, -21.54, -21.82,
)
OS1_128_BEAM_AZIMUTHS_DEG = (
    4.21, 1.41, -1.4, -4.22, 4.22, 1.41, -1.4, -4.23, 4.21, 1.4, -1.42, -4.2, 4.22, 1.41, -1.4,
    -4.23, 4.21, 1.41, -1.41, -4.21, 4.22, 1.4, -1.41, -4.2, 4.22, 1.42, -1.4, -4.2, 4.22, 1.41,
    -1.42, -4.21, 4.22, 1.41, -1.4, -4.21, 4.2, 1.4, -1.4, -4.22, 4.21, 1.41, -1.41, -4.21, 4.22,
    1.41, -1.4, -4.21, 4.21, 1.41, -1.4, -4.21, 4.2, 1.41, -1.4, -4.21, 4.2, 1.4, -1.41, -4.21,
    4.22, 1.4, -1.4, -4.21, 4.22, 1.42, -1.4, -4.2, 4.2, 1.42, -1.4, -4.22, 4.22, 1.41, -1.4, -4.2,
    4.23, 1.41, -1.4, -4.2, 4.21, 1.41, -1.4, -4.21, 4.21, 1.41, -1.4, -4.21, 4.22, 1.41, -1.39,
    -4.21, 4.23, 1.41, -1.39, -4.22, 4.23, 1.4, -1.4, -4.2, 4.21, 1.41, -1.41, -4.2, 4.22, 1.42,
    -1.39, -4.22, 4.24, 1.41, -1.41, -4.22, 4.23, 1.41, -1.39, -4.21, 4.23, 1.41, -1.39, -4.2,
    4.23, 1.4, -1.39, -4.2, 4.22, 1.42, -1.39, -4.2,
)
# Ouster sensor frame: optical centre 36.18 mm above the origin (lidar_to_sensor_transform).
_OUSTER_ORIGIN = (0.0, 0.0, 0.03618)


def _hdl64e() -> Sensor:
    return Sensor(
        name="hdl64e",
        image_spec=ImageSpec(),
        mount_height_m=1.73,
        horizontal_resolution_deg=0.17,
        description="Velodyne HDL-64E (KITTI); R2DM linear table 64x1024, +3..-25 deg, 1.45-80 m",
    )


def _hdl32e() -> Sensor:
    return Sensor.from_beam_table(
        "hdl32e",
        [(32.0 - 4.0 * i) / 3.0 for i in range(32)],  # +10.67 .. -30.67: exact thirds of a degree
        max_depth=100.0,
        mount_height_m=1.84,
        horizontal_resolution_deg=0.33,
        description="Velodyne HDL-32E (nuScenes LIDAR_TOP): 32 beams +10.67..-30.67 deg, 4/3 deg apart; 100 m",
    )


def _vlp16() -> Sensor:
    return Sensor.from_beam_table("vlp16", [15.0 - 2.0 * i for i in range(16)], max_depth=100.0, horizontal_resolution_deg=0.2,
                                  description="Velodyne VLP-16: 16 beams +15..-15 deg, 2 deg apart; 100 m")


def _ouster(name: str, beams_deg, description: str, family: str = "os1") -> Sensor:
    """An Ouster sensor of ``family`` with the beam table ``beams_deg`` (1024 columns)."""
    return Sensor.from_beam_table(
        name, beams_deg, min_depth=0.5 if family == "os0" else 1.45, max_depth=_OUSTER_MAX_RANGE_M[family],
        horizontal_resolution_deg=360.0 / 1024, origin_m=_OUSTER_ORIGIN, description=description,
    )  # fmt: skip


def _os1_128() -> Sensor:
    return _ouster("os1-128", OS1_128_BEAM_ALTITUDES_DEG,
                   "Ouster OS1-128 (measured beam intrinsics of an OS-1-128 v2.3.0 unit, ouster-sdk test data)")


def _os1_64() -> Sensor:
    top, bottom = OS1_128_BEAM_ALTITUDES_DEG[0], OS1_128_BEAM_ALTITUDES_DEG[-1]
    return _ouster("os1-64", np.linspace(top, bottom, 64),
                   "Ouster OS1-64, nominal: 64 uniform beams over the OS1-128's span; use your unit's metadata")


# Velodyne VLP-32C laser elevations [deg], top first: the VLP-32C user manual's vertical-angle
# table (laser IDs in firing order: -25, -1, -1.667, -15.639, -11.31, 0, ...), sorted; identical
# to velodyne_decoder 3.1's bundled VLP-32C.yml (converted from Kitware LidarView's calibration).
# Non-uniform: 0.333 deg apart around the horizon, 15 + 25 deg spread overall.
VLP32C_BEAM_ELEVATIONS_DEG = (
    15.0, 10.333, 7.0, 4.667, 3.333, 2.333, 1.667, 1.333, 1.0, 0.667, 0.333, 0.0, -0.333, -0.667, -1.0,
    -1.333, -1.667, -2.0, -2.333, -2.667, -3.0, -3.333, -3.667, -4.0, -4.667, -5.333, -6.148, -7.254,
    -8.843, -11.31, -15.639, -25.0,
)
# Ouster vertical fields of view [deg] of the "uniform" beam configuration (Ouster OS0 / OS1 / OS2
# datasheets, rev 6/7: OS0 90 deg (+45..-45), OS1 45 deg, OS2 22.5 deg (+11.25..-11.25)); beams
# evenly spaced from the top to the bottom edge. Nominal: each unit's measured
# beam_altitude_angles differ by up to a few tenths of a degree (the OS1-128 unit of the test
# data spans +20.95..-21.82): prefer `sensor_from_ouster_metadata` when the sensor's json exists.
OUSTER_VERTICAL_FOV_DEG = {"os0": 90.0, "os1": 45.0, "os2": 22.5}
_OUSTER_MAX_RANGE_M = {"os0": 75.0, "os1": 120.0, "os2": 240.0}  # 80 % reflective targets, datasheets


def _vlp32c() -> Sensor:
    return Sensor.from_beam_table(
        "vlp32c",
        VLP32C_BEAM_ELEVATIONS_DEG,
        max_depth=200.0,
        horizontal_resolution_deg=0.2,
        description="Velodyne VLP-32C: 32 non-uniform beams +15..-25 deg (manual's laser table); 200 m",
    )


def _ouster_nominal(family: str, beams: int):
    def make() -> Sensor:
        half = 0.5 * OUSTER_VERTICAL_FOV_DEG[family]
        return _ouster(f"{family}-{beams}", np.linspace(half, -half, beams),
                       f"Ouster {family.upper()}-{beams}, nominal: {beams} uniform beams over the datasheet's "
                       f"{2 * half:g} deg; use your unit's metadata (--meta)", family)  # fmt: skip

    return make


def sensor_from_ouster_metadata(meta, *, name: Optional[str] = None, width: Optional[int] = None,
                                min_depth: float = 0.5, max_depth: Optional[float] = None) -> Sensor:
    """The Sensor of one Ouster unit from its metadata (the json the sensor or ouster-sdk writes).

    Args:
      meta: path to the json, its text, or the parsed dict. Reads ``beam_altitude_angles`` (and
        ``beam_azimuth_angles``, kept only for the record: points are projected by their true
        azimuth, Ouster's destaggered layout), ``data_format.columns_per_frame`` (or
        ``lidar_mode`` "1024x10"), ``prod_line`` and ``lidar_to_sensor_transform`` (its z
        translation, mm, is the optical centre's height in the sensor frame). Both the flat
        layout (firmware 2.x) and the nested one (``beam_intrinsics`` / ``lidar_data_format`` /
        ``calibration_status``, firmware 3.x) are understood.
      name: Sensor name (default: the product line, e.g. "os-1-128").
      width: image columns (default: columns_per_frame).
      min_depth, max_depth: kept range [m] (max default: 75 / 120 / 240 m for OS0 / OS1 / OS2).

    Raises:
      ValueError: not Ouster metadata (naming the missing key) or bad beam tables.
    """
    what = "Ouster metadata"
    if isinstance(meta, (str, Path)) and not str(meta).lstrip().startswith("{"):
        what = f"Ouster metadata {meta}"
        try:
            meta = Path(meta).read_text()
        except OSError as exc:
            raise ValueError(f"{what}: cannot be read ({exc.strerror or exc})") from None
    if isinstance(meta, str):
        try:
            meta = json.loads(meta)
        except json.JSONDecodeError as exc:
            raise ValueError(f"{what}: not JSON ({exc.msg} at line {exc.lineno})") from None
    if not isinstance(meta, dict):
        raise ValueError(f"{what}: expected a JSON object")
    intr = meta.get("beam_intrinsics", meta)
    fmt = meta.get("lidar_data_format", meta.get("data_format", {})) or {}
    info = meta.get("sensor_info", meta)
    if "beam_altitude_angles" not in intr:
        raise ValueError(f"{what}: no beam_altitude_angles (is this an Ouster sensor's json?)")
    alt = np.asarray(intr["beam_altitude_angles"], np.float64)
    rows = fmt.get("pixels_per_column")
    if rows is not None and int(rows) != alt.size:
        raise ValueError(f"{what}: {alt.size} beam_altitude_angles but pixels_per_column = {rows}")
    if width is None:
        width = fmt.get("columns_per_frame")
        if width is None:
            mode = str(meta.get("config_params", meta).get("lidar_mode", ""))
            if "x" not in mode:
                raise ValueError(f"{what}: neither data_format.columns_per_frame nor lidar_mode gives the width")
            width = int(mode.split("x")[0])
    prod = str(info.get("prod_line", "ouster")).strip() or "ouster"
    family = prod.lower().replace("-", "")[:3]
    if max_depth is None:
        max_depth = _OUSTER_MAX_RANGE_M.get(family, 120.0)
    tf = intr.get("lidar_to_sensor_transform", meta.get("lidar_to_sensor_transform"))
    z_mm = float(np.asarray(tf, np.float64).reshape(4, 4)[2, 3]) if tf is not None else 0.0
    return Sensor.from_beam_table(
        name or prod.lower(),
        alt,
        width=int(width),
        min_depth=float(min_depth),
        max_depth=float(max_depth),
        mount_height_m=1.73,
        horizontal_resolution_deg=360.0 / int(width),
        origin_m=(0.0, 0.0, z_mm / 1000.0),
        description=f"{prod} (serial {info.get('prod_sn', '?')}): beam_altitude_angles of its metadata",
    )


_PRESETS = {
    "hdl64e": _hdl64e,
    "hdl32e": _hdl32e,
    "vlp16": _vlp16,
    "vlp32c": _vlp32c,
    "os1-64": _os1_64,
    "os1-128": _os1_128,
    "os0-32": _ouster_nominal("os0", 32),
    "os0-64": _ouster_nominal("os0", 64),
    "os0-128": _ouster_nominal("os0", 128),
    "os2-32": _ouster_nominal("os2", 32),
    "os2-64": _ouster_nominal("os2", 64),
    "os2-128": _ouster_nominal("os2", 128),
}
SENSOR_NAMES = tuple(_PRESETS)
DEFAULT_SENSOR = "hdl64e"
_ALIASES = {"hdl-64e": "hdl64e", "hdl-32e": "hdl32e", "vlp-16": "vlp16", "os1_64": "os1-64", "os1_128": "os1-128",
            "os-1-64": "os1-64", "os-1-128": "os1-128", "vlp-32c": "vlp32c"}
_ALIASES.update({f"os-{f}-{n}": f"os{f}-{n}" for f in "02" for n in (32, 64, 128)})
_ALIASES.update({f"os{f}_{n}": f"os{f}-{n}" for f in "02" for n in (32, 64, 128)})


@functools.lru_cache(maxsize=None)
def _preset(key: str) -> Sensor:
    return _PRESETS[key]()  # Sensors are immutable: one instance per preset is enough


def get_sensor(name: Union[str, Sensor] = DEFAULT_SENSOR) -> Sensor:
    """The preset sensor called ``name`` (case-insensitive; a Sensor is returned unchanged).

    Raises:
      ValueError: unknown name, listing the known ones.
    """
    if isinstance(name, Sensor):
        return name
    key = str(name).strip().lower()
    key = _ALIASES.get(key, key)
    if key not in _PRESETS:
        raise ValueError(f"unknown sensor {name!r}; known sensors: {', '.join(SENSOR_NAMES)}")
    return _preset(key)


def _ratio(r, where: str) -> int:
    return positive_int(r, "sparsity ratio", where=where)


def sparse_spec(sensor: Union[str, Sensor, ImageSpec], r: int) -> ImageSpec:
    """ImageSpec of the sensor that has only beams 0, r, 2r, ... of ``sensor``.

    Row k of the result has exactly the ray angles of row k*r of the dense image. A linear table
    stays linear when r divides the height (cells become r times taller); otherwise, and for
    per-beam tables, the result is the per-beam table of the kept beams.
    """
    r = _ratio(r, "sparse_spec")
    spec = sensor if isinstance(sensor, ImageSpec) else get_sensor(sensor).image_spec
    if r == 1:
        return spec
    if spec.beam_elevations_deg is None and spec.height % r == 0:
        return dataclasses.replace(spec, height=spec.height // r)
    beams = thin_rows(elevation_table_deg(spec), r, axis=0)
    return dataclasses.replace(
        spec,
        height=int(beams.size),
        beam_elevations_deg=tuple(float(b) for b in beams),
        elevation_top_deg=max(spec.elevation_top_deg, float(beams[0])),
        elevation_bottom_deg=min(spec.elevation_bottom_deg, float(beams[-1])),
    )


def sparse_sensor(sensor: Union[str, Sensor], r: int) -> Sensor:
    """The Sensor with beams 0, r, 2r, ... of ``sensor`` (name suffixed ``"/r"``)."""
    sensor = get_sensor(sensor)
    r = _ratio(r, "sparse_sensor")
    if r == 1:
        return sensor
    az = None if sensor.beam_azimuths_deg is None else tuple(thin_rows(np.asarray(sensor.beam_azimuths_deg), r, axis=0).tolist())
    return dataclasses.replace(
        sensor, name=f"{sensor.name}/{r}", image_spec=sparse_spec(sensor, r), beam_azimuths_deg=az
    )


def thin_to_sparse(img, r: int):
    """Simulate a sparse sensor: keep beams (rows) 0, r, 2r, ... of (..., H, W, C) images.

    Returns (..., ceil(H/r), W, C); numpy or jax. Pair with `sparse_sensor` / `sparse_spec`.
    """
    return thin_rows(img, _ratio(r, "thin_to_sparse"), axis=-3)

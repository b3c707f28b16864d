"""The simulated spinning LiDARs: KITTI's HDL-64E as measured on real scans, and the presets.

`sensor_model(sensor)` turns a sensor name (or a `lidarup_jax.geometry.sensors.Sensor`) into a
`Lidar`: beam elevations [deg, top beam first], laser heights [m], firings per turn, mounting
height [m], noise and, for the HDL-64E only, KITTI's per-laser gains, range biases, elevation
wander and the recording car's mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lidarup_jax.geometry import sensors as sensors_mod


# Intrinsic beam elevations (degrees, top beam first) of KITTI's HDL-64E: per ring, the median of
# atan2(z - offset, d_xy) over the 5 real KITTI / SemanticKITTI scans (offset 0.205 m for the
# upper block, fitted by least squares on rings that see walls at many ranges, 0.13 m assumed for
# the ground-only lower block). The medians agree between scans to 0.04°. Upper block ~0.34°
# apart, lower block ~0.52°, as the real sensor's layout.
HDL64E_KITTI_ELEVATIONS_DEG = (
    1.94, 1.58, 1.31, 0.88, 0.59, 0.19, -0.08, -0.45, -0.80, -1.20, -1.49, -1.83, -2.21, -2.55,
    -2.88, -3.24, -3.55, -3.95, -4.23, -4.60, -4.93, -5.27, -5.63, -5.98, -6.35, -6.70, -7.03,
    -7.32, -7.71, -8.09, -8.35, -8.75,
    -9.05, -9.60, -10.09, -10.50, -10.99, -11.64, -12.16, -12.61, -13.09, -13.54, -14.10, -14.66,
    -15.25, -15.72, -16.26, -16.64, -17.29, -17.85, -18.45, -18.92, -19.46, -19.88, -20.36,
    -20.95, -21.47, -22.13, -22.64, -23.07, -23.53, -24.20, -24.70, -25.22,
)

# Per-laser intensity gain of KITTI's HDL-64E (each ring's mean reflectance over a 7-ring running
# median, 4-25 m, averaged over the real scans; the values agree between recordings to ~0.05).
# Low-gain lasers also report zero intensity more often.
HDL64E_KITTI_GAINS = (
    1.0, 0.95, 0.95, 0.9, 1.07, 0.96, 1.25, 0.94, 1.17, 0.8, 0.91, 1.01, 1.28, 1.11, 0.95, 0.96,
    1.02, 1.02, 1.16, 0.9, 1.0, 0.76, 1.08, 1.12, 0.9, 0.94, 1.0, 1.02, 1.0, 0.83, 1.04, 1.0,
    1.0, 0.97, 1.04, 0.77, 0.63, 1.0, 1.2, 1.14, 0.93, 0.99, 0.67, 1.0, 1.0, 1.01, 1.01, 0.92,
    0.87, 1.09, 1.23, 0.63, 1.01, 0.87, 0.85, 1.0, 1.23, 1.38, 0.8, 0.8, 0.74, 1.0, 1.04, 1.0,
)

# Per-laser range bias [m] of KITTI's upper block (beams 0-31): KITTI's walls show the same
# signed range step between neighbouring rings in every recording (median over wall pixels 4-30 m;
# the steps agree between recordings to ~1 cm), integrated to zero mean; sigma 3.5 cm. The
# lower block sees mostly ground, where the step is geometry, so it gets no bias.
HDL64E_KITTI_RANGE_BIAS_M = (
    0.029, -0.013, 0.018, -0.041, 0.015, -0.108, 0.047, -0.03, -0.036, -0.015, 0.047, -0.003,
    0.032, -0.003, -0.022, -0.034, 0.046, -0.005, 0.077, -0.002, 0.019, -0.032, -0.002, -0.014,
    0.035, -0.014, 0.018, -0.035, 0.045, -0.01, -0.002, -0.008,
) + (0.0,) * 32

# Where KITTI's recording car (roof edge, bonnet, sensor mounts) hides the lowest beams, read off
# the real scans' return map (5 scans, 2° azimuth bins): (azimuth from, azimuth to [deg,
# atan2(y, x), may run past 180], first beam, last beam), beams counted from the top (0..63).
_KITTI_EGO_MASK = (
    (-164.0, -152.0, 42, 51),   # rear-right mount
    (156.0, 166.0, 42, 52),     # rear-left mount
    (166.0, 194.0, 52, 63),     # rear of the car, widening downwards
    (158.0, 202.0, 53, 63),
    (154.0, 210.0, 58, 63),
    (-128.0, -120.0, 55, 63),
    (-76.0, -58.0, 47, 59),     # right-side mount
    (-12.0, 10.0, 57, 57),      # front of the roof / bonnet
    (-14.0, 18.0, 58, 63),
    (-36.0, -26.0, 60, 63),
    (26.0, 38.0, 61, 63),
    (132.0, 146.0, 55, 63),
)


@dataclass(frozen=True)
class Lidar:
    """Spinning LiDAR model: beams, laser offsets, firing grid, mounting, noise."""

    name: str
    elevations_deg: tuple[float, ...]   # (B,) intrinsic elevation, strictly decreasing
    offsets_m: tuple[float, ...]        # (B,) height of each laser above the sensor origin
    azimuth_steps: int                  # firings per turn
    mount_height_m: float = 1.78  # KITTI quotes 1.73 m; its scans put the nearby road ~1.78 m down
    range_noise_m: float = 0.015
    max_range_m: float = 120.0
    min_range_m: float = 0.9
    # Amplitude scale of each beam's elevation wander along the turn (deg).
    wobble_deg: tuple[float, ...] = ()
    # Per-beam reflectance gain (empty: 1 for all) and range bias [m] (empty: 0).
    gains: tuple[float, ...] = ()
    range_bias_m: tuple[float, ...] = ()
    ego_mask: tuple[tuple[float, float, int, int], ...] = ()


HDL64E = Lidar(
    name="hdl64e",
    elevations_deg=HDL64E_KITTI_ELEVATIONS_DEG,
    offsets_m=(0.205,) * 32 + (0.13,) * 32,
    azimuth_steps=2160,
    ego_mask=_KITTI_EGO_MASK,
    # KITTI's upper block holds its elevation along the turn (p5-p95 spread 0.16°); the lower
    # block's points wander by 0.7-1.5° (p5-p95) with azimuth, differently per recording.
    wobble_deg=(0.03,) * 32 + (0.6,) * 32,
    gains=HDL64E_KITTI_GAINS,
    range_bias_m=HDL64E_KITTI_RANGE_BIAS_M,
)


def sensor_model(sensor) -> Lidar:
    """The ray model for a sensor name (or a `lidarup_jax.geometry.sensors.Sensor`)."""
    if isinstance(sensor, str):
        key = sensor.strip().lower()
        if key in ("hdl64e", "hdl-64e"):
            return HDL64E
        try:
            preset = sensors_mod.get_sensor(key)
        except ValueError:
            raise ValueError(
                f"synthetic_scan: unknown sensor {sensor!r}; known sensors: {', '.join(sensors_mod.SENSOR_NAMES)}"
            ) from None
    elif isinstance(sensor, sensors_mod.Sensor):
        if sensor == sensors_mod.get_sensor("hdl64e"):
            return HDL64E
        preset = sensor
    else:
        raise ValueError(
            f"synthetic_scan: sensor must be a name ({', '.join(sensors_mod.SENSOR_NAMES)}) or a Sensor, "
            f"got {type(sensor).__name__}"
        )
    spec = preset.image_spec
    if spec.beam_elevations_deg is not None:
        elev = np.asarray(spec.beam_elevations_deg, dtype=np.float64)
    else:  # linear table: one beam at each row centre
        i = np.arange(spec.height, dtype=np.float64) + 0.5
        elev = spec.elevation_top_deg - spec.fov_deg * i / spec.height
    return Lidar(
        name=preset.name,
        elevations_deg=tuple(float(e) for e in elev),
        # Rays start at the sensor's optical centre (e.g. 36 mm above an Ouster's origin).
        offsets_m=(float(preset.origin_m[2]),) * elev.size,
        azimuth_steps=max(int(round(360.0 / preset.horizontal_resolution_deg)), 16),
        mount_height_m=float(preset.mount_height_m),
        max_range_m=max(float(spec.max_depth), 100.0),
    )

"""Built-in default data: procedural street scenes seen by a simulated spinning LiDAR.

``synthetic_scan(seed, sensor="hdl64e")`` returns one KITTI-format scan, an ``(N, 4)`` float32
array of ``x, y, z`` [m, sensor frame: x forward, y left, z up] and reflectance in ``[0, 1]``
(0.01 steps, like KITTI's). Every integer seed gives a different scene and the same seed always
the same array (numpy only, no global random state), so the supply of scans is unlimited.
Points come beam by beam (top beam first), each beam one turn in azimuth, as in KITTI's ``.bin``.

Scene (street frame: u along the street, w across; the vehicle in a right-hand lane at u = 0):
one of urban / residential / suburban / rural layouts: a road plane with grade, camber and
vehicle roll / pitch, lanes with markings, dark asphalt patches, curbs, sidewalks and grass
verges; façades with windows (glass drops or shows the room behind) and gaps, alleys, side
streets / intersections with zebra crossings, a street end; parked and moving cars and vans
(body, glass cabin, wheels, number plates), a cyclist, pedestrians, lamp posts with signs,
bollards; street, yard and field trees (trunk + 1-3 volumetric crowns returning ragged, partly
see-through points), hedges, bushes, fences, walls, guard rails.

Sensor ``hdl64e`` = KITTI's Velodyne HDL-64E, measured on the real scans in tests/fixtures/lidar:
the 64 intrinsic beam elevations (`HDL64E_KITTI_ELEVATIONS_DEG`) and laser heights (0.205 m
upper block, 0.13 m lower block) reproduce KITTI's elevations seen from the origin (+3° .. -24.5°,
range dependent) and the row-aliasing pattern of the 64x1024 projection; the lower block's
elevation wanders with azimuth as in KITTI; per-laser reflectance gains (`HDL64E_KITTI_GAINS`)
and range biases (`HDL64E_KITTI_RANGE_BIAS_M`, the ring-to-ring steps on KITTI's walls); the
recording car hiding parts of the lowest beams (`_KITTI_EGO_MASK`). 2160 firings per turn
(0.167°), road ~1.78 m below the origin, 1.5 cm range noise, mixed / lost points at depth edges
(beam footprint straddling two surfaces), returns up to 120 m with a detection threshold on
albedo x cos(incidence) / range², random and dark / specular (glass) / grazing drops, no return
from the sky. Reflectance = per-laser gain x material albedo (with texture) x incidence term x
range fall-off, zero for weak returns and, patchily, for most returns beyond ~45 m.

Other names of `lidarup_jax.sensors` (``hdl32e``, ``vlp16``, ``os1-64``, ``os1-128``, or a
`Sensor`) use that preset's beam table, horizontal resolution, mounting height and optical centre,
a generic car body (roof, bonnet / boot) under the sensor instead of KITTI's ego mask, and none of
KITTI's laser offsets, gains, biases or wander.

Speed: ~0.09-0.15 s of one CPU core per HDL-64E scan (~138k rays against ~250-800 primitives:
each primitive is intersected analytically with the rays inside its angular window, in numpy).
"""

from __future__ import annotations

import math
import operator
from dataclasses import dataclass

import numpy as np

__all__ = ["synthetic_scan", "HDL64E_KITTI_ELEVATIONS_DEG", "HDL64E_KITTI_GAINS", "HDL64E_KITTI_RANGE_BIAS_M"]

# --------------------------------------------------------------------------------------------
# Sensor models
# --------------------------------------------------------------------------------------------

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
class _Lidar:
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


_HDL64E = _Lidar(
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

def _sensor_model(sensor) -> _Lidar:
    """The ray model for a sensor name (or a `lidarup_jax.sensors.Sensor`)."""
    from lidarup_jax import sensors as sensors_mod

    if isinstance(sensor, str):
        key = sensor.strip().lower()
        if key in ("hdl64e", "hdl-64e"):
            return _HDL64E
        try:
            preset = sensors_mod.get_sensor(key)
        except ValueError:
            raise ValueError(
                f"synthetic_scan: unknown sensor {sensor!r}; known sensors: {', '.join(sensors_mod.SENSOR_NAMES)}"
            ) from None
    elif isinstance(sensor, sensors_mod.Sensor):
        if sensor == sensors_mod.get_sensor("hdl64e"):
            return _HDL64E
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
    return _Lidar(
        name=preset.name,
        elevations_deg=tuple(float(e) for e in elev),
        # Rays start at the sensor's optical centre (e.g. 36 mm above an Ouster's origin).
        offsets_m=(float(preset.origin_m[2]),) * elev.size,
        azimuth_steps=max(int(round(360.0 / preset.horizontal_resolution_deg)), 16),
        mount_height_m=float(preset.mount_height_m),
        max_range_m=max(float(spec.max_depth), 100.0),
    )


# --------------------------------------------------------------------------------------------
# Materials
# --------------------------------------------------------------------------------------------

ROAD, MARKING, SIDEWALK, TERRAIN, BUILDING, GLASS, CAR, CAR_GLASS, PLATE, TYRE = range(10)
FOLIAGE, TRUNK, POLE, SIGN, PERSON, FENCE, WALL, METAL, INTERIOR, EGO = range(10, 20)
_N_MAT = 20

# Per material: per-ray albedo noise (relative), weight of the incidence term, extra drop prob.
_TEXTURE = np.zeros(_N_MAT)
_INCIDENCE = np.full(_N_MAT, 0.35)
_DROP = np.zeros(_N_MAT)
for _m, _tex, _inc, _drop in (
    (ROAD, 0.09, 0.05, 0.0), (MARKING, 0.08, 0.05, 0.0), (SIDEWALK, 0.12, 0.05, 0.0),
    (TERRAIN, 0.12, 0.05, 0.0), (BUILDING, 0.14, 0.2, 0.0), (GLASS, 0.5, 0.2, 0.55),
    (CAR, 0.2, 0.5, 0.03), (CAR_GLASS, 0.5, 0.4, 0.55), (PLATE, 0.06, 0.0, 0.0),
    (TYRE, 0.4, 0.3, 0.2), (FOLIAGE, 0.25, 0.1, 0.0), (TRUNK, 0.15, 0.2, 0.0),
    (POLE, 0.3, 0.3, 0.05), (SIGN, 0.06, 0.0, 0.0), (PERSON, 0.25, 0.2, 0.0),
    (FENCE, 0.25, 0.2, 0.0), (WALL, 0.14, 0.2, 0.0), (METAL, 0.3, 0.4, 0.05),
    (INTERIOR, 0.4, 0.2, 0.2), (EGO, 0.0, 0.0, 1.0),  # the recording car itself: never reported
):
    _TEXTURE[_m], _INCIDENCE[_m], _DROP[_m] = _tex, _inc, _drop


def _hash_noise(ix, iy, salt):
    """Deterministic uniform [0, 1) values for integer lattice points (vectorised)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (int(salt) * 83492791)
    h = (h & 0xFFFFFFFF).astype(np.uint64)
    h ^= h >> np.uint64(16)
    h = (h * np.uint64(0x45D9F3B)) & np.uint64(0xFFFFFFFF)
    h ^= h >> np.uint64(16)
    h = (h * np.uint64(0x45D9F3B)) & np.uint64(0xFFFFFFFF)
    h ^= h >> np.uint64(16)
    return h.astype(np.float64) / 4294967296.0


def _value_noise(x, y, scale, salt):
    """Smooth value noise in [0, 1) over the plane, feature size `scale` metres (vectorised)."""
    gx, gy = np.asarray(x, np.float64) / scale, np.asarray(y, np.float64) / scale
    if gx.size == 0:
        return np.zeros(gx.shape)
    fx, fy = np.floor(gx), np.floor(gy)
    ix0, iy0 = int(fx.min()), int(fy.min())
    # Hash the lattice once over the queried area, then interpolate from the table.
    lx = np.arange(ix0, int(fx.max()) + 2)
    ly = np.arange(iy0, int(fy.max()) + 2)
    table = _hash_noise(lx[None, :], ly[:, None], salt)
    ix, iy = (fx - ix0).astype(np.intp), (fy - iy0).astype(np.intp)
    ux, uy = gx - fx, gy - fy
    ux, uy = ux * ux * (3 - 2 * ux), uy * uy * (3 - 2 * uy)
    a, b = table[iy, ix], table[iy, ix + 1]
    c, d = table[iy + 1, ix], table[iy + 1, ix + 1]
    return (a * (1 - ux) + b * ux) * (1 - uy) + (c * (1 - ux) + d * ux) * uy


# --------------------------------------------------------------------------------------------
# Scene construction
# --------------------------------------------------------------------------------------------

# Box columns: cx cy cz hx hy hz yaw material albedo density win_period win_frac
_BOX_COLS = 12
# Cylinder columns: cx cy z0 z1 radius material albedo
_CYL_COLS = 7
# Ellipsoid columns: cx cy cz rx ry rz yaw material albedo density
_ELL_COLS = 10


class _Scene:
    """Primitive lists in the world frame (origin at the sensor, ground near z = -height)."""

    def __init__(self, rng: np.random.Generator, height: float):
        self.height = height
        # Ground plane z = -height + gx x + gy y (grade and camber relative to the vehicle).
        self.gx = float(rng.normal(0.0, 0.012))
        self.gy = float(rng.normal(0.0, 0.008))
        self.boxes: list[list[float]] = []
        self.cyls: list[list[float]] = []
        self.ells: list[list[float]] = []
        # Street frame: axis yaw and the vehicle's lateral position w_v; the layout below is
        # filled in by _build_scene and read when shading ground hits.
        self.yaw = 0.0
        self.w_v = 0.0
        self.style = "urban"
        self.w_lo, self.w_hi = -3.5, 3.5  # road edges (w)
        self.lane_w, self.n_lanes = 3.5, 1
        self.crossings: list[tuple[float, float]] = []  # (u centre, half width) of side streets
        self.road_albedo, self.terrain_albedo, self.patch_level = 0.33, 0.4, 0.85
        self.marking = (True, False)  # centre / lane dashes, edge lines
        self.salt = 0

    # -- frames -------------------------------------------------------------------------------
    def to_world(self, u, w):
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        w = w - self.w_v
        return c * u - s * w, s * u + c * w

    def ground_z(self, x, y):
        return -self.height + self.gx * x + self.gy * y

    # -- primitives (street coordinates; z measured up from the ground at the centre) ----------
    def box(self, u, w, length, width, z0, z1, mat, albedo, yaw=0.0, density=0.0, windows=(0.0, 0.0)):
        x, y = self.to_world(u, w)
        g = self.ground_z(x, y)
        bottom = g + z0 - (0.4 if z0 <= 0.0 else 0.0)  # bury ground-standing boxes a little
        top = g + z1
        self.boxes.append([x, y, 0.5 * (bottom + top), 0.5 * length, 0.5 * width, 0.5 * (top - bottom),
                           self.yaw + yaw, mat, albedo, density, windows[0], windows[1]])

    def cyl(self, u, w, radius, z0, z1, mat, albedo):
        x, y = self.to_world(u, w)
        g = self.ground_z(x, y)
        self.cyls.append([x, y, g + z0 - (0.3 if z0 <= 0.0 else 0.0), g + z1, radius, mat, albedo])

    def ell(self, u, w, zc, rx, ry, rz, mat, albedo, density=0.0, yaw=0.0):
        x, y = self.to_world(u, w)
        g = self.ground_z(x, y)
        self.ells.append([x, y, g + zc, rx, ry, rz, self.yaw + yaw, mat, albedo, density])

    def arrays(self):
        def arr(rows, cols):
            return np.asarray(rows, dtype=np.float64).reshape(-1, cols)

        return arr(self.boxes, _BOX_COLS), arr(self.cyls, _CYL_COLS), arr(self.ells, _ELL_COLS)


def _albedo(rng, kind: str) -> float:
    """Per-object albedo (KITTI reflectance scale, before range fall-off)."""
    r = rng.random()
    if kind == "building":
        if r < 0.1:
            return rng.uniform(0.2, 0.32)
        if r < 0.9:
            return rng.uniform(0.3, 0.6)
        return rng.uniform(0.6, 0.85)
    if kind == "car":
        if r < 0.3:
            return rng.uniform(0.02, 0.08)  # black / dark paint: weak, often zero
        if r < 0.6:
            return rng.uniform(0.15, 0.45)
        return rng.uniform(0.45, 0.9)       # white / silver
    lo, hi = {
        "foliage": (0.33, 0.45), "trunk": (0.34, 0.48), "pole": (0.12, 0.45), "person": (0.25, 0.6),
        "fence": (0.2, 0.45), "wall": (0.3, 0.55), "metal": (0.35, 0.6), "sign": (0.85, 0.99),
        "interior": (0.08, 0.4), "glass": (0.03, 0.15), "tyre": (0.02, 0.08), "plate": (0.8, 0.99),
    }[kind]
    return rng.uniform(lo, hi)


def _car(sc: _Scene, u, w, yaw, rng, kind=None):
    """A car/van as body + cabin (glass) + wheels + plates; (u, w) is the centre."""
    kind = kind or ("van" if rng.random() < 0.12 else "car")
    if kind == "van":
        length, width = rng.uniform(4.8, 6.0), rng.uniform(1.9, 2.1)
        body_top, roof = rng.uniform(1.0, 1.3), rng.uniform(2.0, 2.6)
        cabin_len = length * rng.uniform(0.75, 0.9)
    else:
        length, width = rng.uniform(3.7, 4.9), rng.uniform(1.65, 1.9)
        body_top, roof = rng.uniform(0.85, 1.0), rng.uniform(1.38, 1.6)
        cabin_len = length * rng.uniform(0.45, 0.6)
    paint = _albedo(rng, "car")
    c, s = math.cos(yaw), math.sin(yaw)

    def at(du, dw):  # offset in the car frame -> street frame
        return u + c * du - s * dw, w + s * du + c * dw

    clearance = rng.uniform(0.18, 0.3)
    sc.box(u, w, length, width, clearance, body_top, CAR, paint, yaw=yaw)
    shift = rng.uniform(-0.12, 0.05) * length
    cu, cw = at(shift, 0.0)
    glass = _albedo(rng, "glass")
    if kind == "van":
        sc.box(cu, cw, cabin_len, width - 0.05, body_top, roof, CAR, paint, yaw=yaw)
        fu, fw = at(shift + 0.5 * cabin_len + 0.02, 0.0)
        sc.box(fu, fw, 0.05, width - 0.2, body_top + 0.05, roof - 0.15, CAR_GLASS, glass, yaw=yaw)
    else:
        sc.box(cu, cw, cabin_len, width - 0.18, body_top, roof, CAR_GLASS, glass, yaw=yaw)
        # roof panel (painted) on top of the glass cabin
        sc.box(cu, cw, cabin_len * 0.8, width - 0.22, roof - 0.06, roof + 0.01, CAR, paint, yaw=yaw)
    tyre = _albedo(rng, "tyre")
    for du in (-0.33 * length, 0.33 * length):
        for dw in (-0.5 * width + 0.12, 0.5 * width - 0.12):
            wu, ww = at(du, dw)
            sc.box(wu, ww, 0.62, 0.24, 0.0, clearance + 0.12, TYRE, tyre, yaw=yaw)
    for du in (-0.5 * length - 0.01, 0.5 * length + 0.01):
        pu, pw = at(du, 0.0)
        sc.box(pu, pw, 0.03, 0.52, 0.35, 0.47, PLATE, _albedo(rng, "plate"), yaw=yaw)


def _tree(sc: _Scene, u, w, rng, scale=1.0):
    """Trunk + 1-3 overlapping volumetric crown ellipsoids (ragged, partly see-through)."""
    trunk_h = rng.uniform(1.2, 2.8) * scale
    sc.cyl(u, w, rng.uniform(0.1, 0.28) * scale, 0.0, trunk_h + 1.0, TRUNK, _albedo(rng, "trunk"))
    foliage = _albedo(rng, "foliage")
    density = rng.uniform(1.2, 3.5)
    crown_r = rng.uniform(1.8, 4.2) * scale
    crown_h = rng.uniform(1.2, 2.2) * crown_r
    for _ in range(int(rng.integers(1, 4))):
        du, dw = rng.normal(0, 0.3 * crown_r, 2)
        sc.ell(u + du, w + dw, trunk_h + crown_h * rng.uniform(0.45, 0.6), crown_r * rng.uniform(0.7, 1.05),
               crown_r * rng.uniform(0.7, 1.05), 0.5 * crown_h * rng.uniform(0.8, 1.05), FOLIAGE,
               foliage, density=density, yaw=rng.uniform(0, math.pi))


def _bush(sc: _Scene, u, w, rng):
    r = rng.uniform(0.4, 1.4)
    sc.ell(u, w, r * rng.uniform(0.5, 0.8), r * rng.uniform(0.8, 1.4), r, r * rng.uniform(0.6, 1.0),
           FOLIAGE, _albedo(rng, "foliage"), density=rng.uniform(3.0, 7.0), yaw=rng.uniform(0, math.pi))


def _person(sc: _Scene, u, w, rng):
    h = rng.uniform(1.5, 1.9)
    alb = _albedo(rng, "person")
    sc.cyl(u, w, rng.uniform(0.12, 0.18), 0.0, 0.48 * h, PERSON, alb * rng.uniform(0.6, 1.1))
    sc.cyl(u, w, rng.uniform(0.17, 0.25), 0.48 * h, 0.87 * h, PERSON, alb)
    sc.cyl(u, w, 0.1, 0.87 * h, h, PERSON, alb * 0.7)


def _building_row(sc: _Scene, side: int, w_front: float, u_from: float, u_to: float, rng, style: str,
                  gaps: list[tuple[float, float]]):
    """Façades along one side of the street (side = +1 left, -1 right), front at |w| = w_front."""
    u = u_from
    while u < u_to:
        if style == "urban":
            width, gap = rng.uniform(8, 30), (rng.uniform(0, 1.5) if rng.random() < 0.7 else rng.uniform(2, 6))
            height = rng.uniform(6, 22)
            setback = rng.uniform(-0.5, 0.8)
        else:  # houses
            width, gap = rng.uniform(7, 16), rng.uniform(2, 10)
            height = rng.uniform(4, 10)
            setback = rng.uniform(-1.5, 4.0)
        u0, u1 = u, u + width
        u = u1 + gap
        if any(a < u1 and u0 < b for a, b in gaps):
            continue
        if style != "urban" and rng.random() < 0.25:  # a garden / park instead of a house
            for _ in range(int(rng.integers(2, 6))):
                uu, ww = rng.uniform(u0, u1), side * (w_front + rng.uniform(0, 12))
                (_tree if rng.random() < 0.6 else _bush)(sc, uu, ww, rng)
            continue
        depth = rng.uniform(8, 16)
        wc = side * (w_front + setback + 0.5 * depth)
        alb = _albedo(rng, "building")
        windows = (rng.uniform(2.0, 4.5), rng.uniform(0.25, 0.6)) if rng.random() < 0.8 else (0.0, 0.0)
        sc.box(0.5 * (u0 + u1), wc, width, depth, 0.0, height, BUILDING, alb, windows=windows)
        if rng.random() < 0.25:  # a lower annex / shop front / garage in front
            aw = rng.uniform(3, min(10, width))
            au = rng.uniform(u0, u1 - aw) + 0.5 * aw
            ad = rng.uniform(1.0, 3.5)
            sc.box(au, side * (w_front + setback - 0.5 * ad), aw, ad, 0.0, rng.uniform(2.5, 3.5), BUILDING,
                   _albedo(rng, "building"), windows=(rng.uniform(2, 4), rng.uniform(0.3, 0.7)))


def _build_scene(rng: np.random.Generator, lidar: _Lidar) -> _Scene:
    """Random street layout around the vehicle (street frame: u along, w across, w = 0 centre line)."""
    height = lidar.mount_height_m + rng.normal(0.0, 0.04)
    sc = _Scene(rng, height)
    style = str(rng.choice(["urban", "residential", "suburban", "rural"], p=[0.28, 0.5, 0.12, 0.1]))
    sc.style = style
    sc.yaw = float(rng.normal(0.0, math.radians(3.0)))
    # Cross-section: lanes per direction, optional parking lane / shoulder per side.
    lane_w = rng.uniform(2.9, 3.6)
    n_lanes = 2 if (style == "urban" and rng.random() < 0.35) else 1
    p_lane = {"urban": 0.8, "residential": 0.65, "suburban": 0.45, "rural": 0.0}[style]
    park = [rng.uniform(1.9, 2.3) if rng.random() < p_lane else rng.uniform(0.2, 0.9) for _ in range(2)]
    sc.w_lo, sc.w_hi = -(n_lanes * lane_w + park[1]), n_lanes * lane_w + park[0]
    sc.lane_w, sc.n_lanes = lane_w, n_lanes
    ego_lane = int(rng.integers(0, n_lanes))
    sc.w_v = float(-(ego_lane + 0.5) * lane_w + rng.normal(0.0, 0.25))
    sc.road_albedo = rng.uniform(0.31, 0.36)
    sc.terrain_albedo = rng.uniform(0.36, 0.44)
    sc.patch_level = rng.uniform(0.74, 0.9)  # share of dark asphalt patches: ~15 % .. ~3.5 %
    sc.marking = (rng.random() < 0.75, rng.random() < 0.5)  # centre / lane dashes, edge lines
    sc.salt = int(rng.integers(0, 2**31 - 1))
    far = 90.0

    if not lidar.ego_mask:  # the recording car (roof, bonnet / boot) hides the steepest beams
        sc.box(0.0, sc.w_v, 1.6, 1.3, 0.0, height - 0.4, EGO, 0.0)
        sc.box(-0.3, sc.w_v, 4.4, 1.8, 0.0, height - 0.85, EGO, 0.0)

    def free(u, w, half_len=3.0, half_wid=1.4):
        """Outside the ego vehicle (about 4.5 m x 1.8 m around the sensor)."""
        return abs(u) > 2.6 + half_len or abs(w - sc.w_v) > 1.0 + half_wid

    def overlaps(a0, a1, spans):
        return any(a < a1 and a0 < b for a, b in spans)

    # Side streets / intersections along u (gaps in façades and sidewalks).
    gaps: list[tuple[float, float]] = []
    crossings: list[tuple[float, float]] = []
    p_cross = [0.8, 0.2, 0.0] if style == "rural" else [0.5, 0.38, 0.12]
    for _ in range(int(rng.choice([0, 1, 2], p=p_cross))):
        uc, half = rng.uniform(-45, 45), rng.uniform(3.5, 7.0)
        crossings.append((uc, half))
        gaps.append((uc - half - 2.0, uc + half + 2.0))
    sc.crossings = crossings
    ends = (rng.uniform(30, 110), -rng.uniform(30, 110))  # T-junction / bend ahead and behind

    for side in (+1, -1):
        edge = sc.w_hi if side > 0 else -sc.w_lo
        park_w = park[0] if side > 0 else park[1]
        curb_h = rng.uniform(0.08, 0.17)
        walk = rng.uniform(1.5, 4.0) if style != "rural" else 0.0
        # Grass verge between the road and the sidewalk (street trees stand on it).
        p_verge = {"urban": 0.2, "residential": 0.5, "suburban": 0.5, "rural": 0.0}[style]
        verge = rng.uniform(0.8, 3.0) if rng.random() < p_verge else 0.0
        open_side = style == "rural" or (style == "suburban" and rng.random() < 0.5)
        if walk > 0.0:  # sidewalk segments; their street-facing face is the curb
            alb = rng.uniform(0.31, 0.38)
            u = -far
            while u < far:
                seg = rng.uniform(6, 14)
                if not overlaps(u, u + seg, gaps):
                    sc.box(u + 0.5 * seg, side * (edge + verge + 0.5 * walk), seg, walk, 0.0, curb_h, SIDEWALK,
                           alb)
                    if verge > 0.0:  # the curb itself
                        sc.box(u + 0.5 * seg, side * (edge + 0.1), seg, 0.2, 0.0, curb_h, SIDEWALK, alb)
                u += seg + (rng.uniform(2.5, 4) if rng.random() < 0.12 else 0.0)  # driveways
        if park_w > 1.5:  # parked cars
            p_park = {"urban": 0.75, "residential": 0.6, "suburban": 0.45, "rural": 0.1}[style]
            u = -far + rng.uniform(0, 6)
            while u < far:
                length = rng.uniform(4.6, 6.0)
                uc, wc = u + 0.5 * length, side * (edge - 0.5 * park_w - rng.uniform(-0.1, 0.15))
                beside_ego = abs(uc) < 5.0 and rng.random() < 0.85  # KITTI rarely has a car right alongside
                if rng.random() < p_park and not overlaps(u, u + length, gaps) and free(uc, wc) and not beside_ego:
                    _car(sc, uc, wc, rng.normal(0, 0.03) + (math.pi if rng.random() < 0.5 else 0.0), rng)
                u += length + (rng.uniform(0.4, 2.0) if rng.random() < 0.8 else rng.uniform(4, 15))
        # Poles (street lights, some with signs) and posts at the curb.
        spacing = rng.uniform(18, 40)
        u = -far + rng.uniform(0, spacing)
        while u < far:
            wp = side * (edge + rng.uniform(0.3, 0.7))
            sc.cyl(u, wp, rng.uniform(0.06, 0.14), 0.0, rng.uniform(4.5, 9.0), POLE, _albedo(rng, "pole"))
            if rng.random() < 0.35:
                z = rng.uniform(1.9, 2.6)
                sc.box(u, wp, 0.04, rng.uniform(0.5, 0.8), z, z + rng.uniform(0.5, 0.8), SIGN, _albedo(rng, "sign"),
                       yaw=float(rng.choice([0.0, math.pi / 2])))
            u += spacing * rng.uniform(0.7, 1.3)
        for _ in range(int(rng.integers(0, 5))):
            wp = side * (edge + rng.uniform(0.2, max(0.3, walk - 0.2)))
            sc.cyl(rng.uniform(-50, 50), wp, rng.uniform(0.04, 0.1), 0.0, rng.uniform(0.8, 3.0), POLE,
                   _albedo(rng, "pole"))
        # Street trees.
        if rng.random() < {"urban": 0.55, "residential": 0.85, "suburban": 0.75, "rural": 0.35}[style]:
            spacing = rng.uniform(5, 14)
            u = -far + rng.uniform(0, spacing)
            if verge > 0.0:
                wt = edge + 0.5 * verge
            else:
                wt = edge + (rng.uniform(0.6, max(0.7, walk - 0.4)) if walk else rng.uniform(1.5, 5))
            while u < far:
                if not any(a < u < b for a, b in gaps) and rng.random() < 0.85:
                    _tree(sc, u, side * (wt + rng.normal(0, 0.2)), rng)
                u += spacing * rng.uniform(0.8, 1.2)
        if walk > 0:  # pedestrians
            for _ in range(int(rng.poisson(1.5 if style == "urban" else 0.6))):
                _person(sc, rng.uniform(-40, 40), side * (edge + rng.uniform(0.3, walk)), rng)

        w_edge = edge + verge + walk
        if open_side:  # fields: bushes, a tree line, the odd building, guard rails
            if style == "rural" and rng.random() < 0.4:
                zr = rng.uniform(0.5, 0.75)
                sc.box(0.0, side * (edge + 0.6), 2 * far, 0.08, zr - 0.3, zr, METAL, _albedo(rng, "metal"))
                for u in np.arange(-far, far, 4.0):
                    sc.box(float(u), side * (edge + 0.65), 0.12, 0.12, 0.0, zr, METAL, _albedo(rng, "metal"))
            for _ in range(int(rng.integers(6, 20))):
                _bush(sc, rng.uniform(-60, 60), side * (w_edge + rng.uniform(1.0, 20.0)), rng)
            for _ in range(int(rng.integers(2, 10))):  # scattered trees in the field
                _tree(sc, rng.uniform(-60, 60), side * (w_edge + rng.uniform(2.0, 20.0)), rng)
            w_line = w_edge + rng.uniform(5, 28)
            u = -far
            while u < far:
                if rng.random() < 0.75:
                    _tree(sc, u, side * (w_line + rng.normal(0, 1.5)), rng, scale=rng.uniform(0.8, 1.4))
                u += rng.uniform(3, 9)
            if rng.random() < 0.4:
                _building_row(sc, side, w_line + rng.uniform(5, 25), -far, far, rng, "houses", gaps)
            continue
        if style == "urban":
            _building_row(sc, side, w_edge + rng.uniform(0.0, 1.5), -far, far, rng, "urban", gaps)
            # The block behind, seen through gaps and alleys.
            _building_row(sc, side, w_edge + rng.uniform(20, 35), -far, far, rng, "urban", gaps)
            continue
        # Residential: front yards with hedges / fences / walls / bushes / trees, then houses.
        yard = rng.uniform(2.0, 8.0)
        u = -far
        while u < far:
            seg = rng.uniform(8, 25)
            kind = rng.choice(["hedge", "fence", "wall", "none"], p=[0.5, 0.25, 0.1, 0.15])
            if not overlaps(u, u + seg, gaps):
                wf = side * (w_edge + rng.uniform(0.1, 0.6))
                if kind == "hedge":
                    sc.box(u + 0.5 * seg, wf, seg, rng.uniform(0.5, 1.2), 0.0, rng.uniform(0.8, 2.2), FOLIAGE,
                           _albedo(rng, "foliage"), density=rng.uniform(2.5, 6.0))
                elif kind == "fence":
                    sc.box(u + 0.5 * seg, wf, seg, 0.06, 0.0, rng.uniform(0.9, 1.8), FENCE, _albedo(rng, "fence"),
                           density=rng.uniform(4.0, 30.0))
                elif kind == "wall":
                    sc.box(u + 0.5 * seg, wf, seg, 0.25, 0.0, rng.uniform(0.5, 1.5), WALL, _albedo(rng, "wall"))
            u += seg + (rng.uniform(1.5, 4) if rng.random() < 0.3 else 0.0)
        for _ in range(int(rng.integers(6, 22))):
            uu = rng.uniform(-70, 70)
            if not any(a < uu < b for a, b in gaps):
                wy = side * (w_edge + rng.uniform(0.8, yard + 2))
                (_bush if rng.random() < 0.6 else _tree)(sc, uu, wy, rng)
        _building_row(sc, side, w_edge + yard, -far, far, rng, "houses", gaps)
        for _ in range(int(rng.integers(6, 18))):  # gardens behind / between the houses
            _tree(sc, rng.uniform(-80, 80), side * (w_edge + yard + rng.uniform(6, 25)), rng,
                  scale=rng.uniform(0.9, 1.5))
        # The next street's houses behind the gardens.
        _building_row(sc, side, w_edge + yard + rng.uniform(22, 40), -far, far, rng, "houses", gaps)

    # Cross streets: façades further down the side street, trees, a car or two.
    for uc, half in crossings:
        for side in (+1, -1):
            edge = sc.w_hi if side > 0 else -sc.w_lo
            for _ in range(int(rng.integers(1, 4))):
                sc.box(uc + rng.normal(0, 1.0), side * rng.uniform(edge + 10, 70), 2 * half + rng.uniform(4, 14),
                       rng.uniform(6, 15), 0.0, rng.uniform(4, 18), BUILDING, _albedo(rng, "building"),
                       windows=(rng.uniform(2, 4), rng.uniform(0.25, 0.5)))
            if rng.random() < 0.5:
                _car(sc, uc + rng.uniform(-0.5, 0.5) * half, side * rng.uniform(edge + 3, 40),
                     math.pi / 2 + rng.normal(0, 0.05), rng)
            for _ in range(int(rng.integers(0, 3))):
                _tree(sc, uc + side * (half + rng.uniform(1, 3)), side * rng.uniform(edge + 4, 40), rng)

    for ue in ends:  # a façade or a tree line across the street
        if rng.random() < 0.6:
            sc.box(ue + np.sign(ue) * 6, rng.normal(0, 4), rng.uniform(8, 14), rng.uniform(30, 70), 0.0,
                   rng.uniform(5, 20), BUILDING, _albedo(rng, "building"),
                   windows=(rng.uniform(2, 4), rng.uniform(0.25, 0.5)), yaw=rng.normal(0, 0.15))
        else:
            for wt in np.arange(-30, 30, rng.uniform(3, 6)):
                _tree(sc, ue + rng.normal(0, 2), float(wt), rng, scale=rng.uniform(0.9, 1.3))

    # Moving traffic in the lanes (same direction on the right, oncoming on the left).
    for _ in range(int(rng.poisson(1.6 if style != "rural" else 1.0))):
        k = int(rng.integers(0, n_lanes))
        same_dir = rng.random() < 0.5
        wl = (-1 if same_dir else 1) * (k + 0.5) * lane_w + rng.normal(0, 0.2)
        uu = rng.uniform(6, 60) * (1 if rng.random() < 0.6 else -1)
        if free(uu, wl):
            _car(sc, uu, wl, (0.0 if same_dir else math.pi) + rng.normal(0, 0.03), rng)
    if rng.random() < 0.25:  # a cyclist near the right edge
        wc = sc.w_lo + rng.uniform(0.6, 1.2)
        uu = rng.uniform(5, 40) * (1 if rng.random() < 0.5 else -1)
        if free(uu, wc, 1.0, 0.5):
            sc.box(uu, wc, 1.7, 0.12, 0.3, 0.9, METAL, _albedo(rng, "metal"))
            _person(sc, uu, wc, rng)
    return sc


# --------------------------------------------------------------------------------------------
# Ray casting
# --------------------------------------------------------------------------------------------


def _rotation(roll: float, pitch: float) -> np.ndarray:
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    return ry @ rx


def _windows(cx, cy, hx, hy, yaw, z0, z1, beams_desc, vmin, vmax, n_az, az0, margin):
    """Per primitive: first beam, beam count, first azimuth index, azimuth count."""
    c, s = np.cos(yaw), np.sin(yaw)
    # Origin in the primitive's footprint frame -> distance to the footprint rectangle.
    px, py = -(c * cx + s * cy), -(-s * cx + c * cy)
    qx, qy = np.maximum(np.abs(px) - hx, 0.0), np.maximum(np.abs(py) - hy, 0.0)
    dmin = np.hypot(qx, qy)
    sx, sy = np.array([1, 1, -1, -1]), np.array([1, -1, 1, -1])  # corner signs
    corners_x = cx[:, None] + sx * (c * hx)[:, None] - sy * (s * hy)[:, None]
    corners_y = cy[:, None] + sx * (s * hx)[:, None] + sy * (c * hy)[:, None]
    dmax = np.hypot(corners_x, corners_y).max(axis=1)
    ac = np.arctan2(cy, cx)
    rel = np.mod(np.arctan2(corners_y, corners_x) - ac[:, None] + np.pi, 2 * np.pi) - np.pi
    full = dmin < 0.5
    step = 2 * np.pi / n_az
    lo = ac + rel.min(axis=1) - margin - step
    hi = ac + rel.max(axis=1) + margin + step
    j0 = np.ceil((lo - az0) / step).astype(np.int64)
    na = np.floor((hi - az0) / step).astype(np.int64) - j0 + 1
    j0 = np.where(full, 0, j0)
    na = np.clip(np.where(full, n_az, na), 0, n_az)
    # Elevation window (conservative over the footprint's distance range and laser offsets).
    dmin_safe = np.maximum(dmin, 1e-3)
    el_hi = np.maximum(np.arctan2(z1 - vmin, dmin_safe), np.arctan2(z1 - vmin, dmax)) + margin
    el_lo = np.minimum(np.arctan2(z0 - vmax, dmin_safe), np.arctan2(z0 - vmax, dmax)) - margin
    neg = -beams_desc  # ascending
    b0 = np.searchsorted(neg, -el_hi, side="left")
    b1 = np.searchsorted(neg, -el_lo, side="right")
    nb = np.maximum(b1 - b0, 0)
    return b0, nb, j0, na


def _pairs(b0, nb, j0, na, n_az):
    """Enumerate (primitive, ray) candidate pairs inside each primitive's window.

    Returns (prim (M,), ray (M,)) with ray = beam * n_az + firing.
    """
    n = nb * na
    total = int(n.sum())
    prim = np.repeat(np.arange(n.size), n)
    local = np.arange(total) - np.repeat(np.cumsum(n) - n, n)
    q, r = np.divmod(local, np.repeat(np.maximum(na, 1), n))
    ji = np.repeat(np.mod(j0, n_az), n) + r
    ji -= n_az * (ji >= n_az)
    return prim, (np.repeat(b0, n) + q) * n_az + ji


class _Hits:
    """Candidate hits: ray id, distance, cos(incidence), material, albedo, primitive kind, prim id."""

    def __init__(self):
        self.parts = []

    def add(self, ray, t, cos_i, mat, albedo, kind, prim):
        if ray.size:
            self.parts.append((ray.astype(np.int64), np.asarray(t, np.float32), np.asarray(cos_i, np.float32),
                               mat.astype(np.int64), np.asarray(albedo, np.float32),
                               np.full(ray.size, kind, np.int64), prim.astype(np.int64)))

    def cat(self):
        if not self.parts:
            i, f = np.zeros(0, np.int64), np.zeros(0, np.float32)
            return i, f, f, i, f, i, i
        return tuple(np.concatenate(col) for col in zip(*self.parts))


def _gather_rays(rays, prim, ray, cx, cy, cz):
    """Ray origin relative to each pair's primitive centre, and the ray direction (float32)."""
    b = ray // rays["n_az"]
    rx = rays["ox"][b] - cx[prim]
    ry = rays["oy"][b] - cy[prim]
    rz = rays["oz"][b] - cz[prim]
    return rx, ry, rz, rays["dx"][ray], rays["dy"][ray], rays["dz"][ray]


def _cast_boxes(boxes, rays, lidar_win, hits, rng, kind_id):
    """Yaw-rotated boxes (slab test); volumetric ones (density > 0) by Beer-Lambert sampling."""
    if not len(boxes):
        return
    cx, cy, cz, hx, hy, hz, yaw = (boxes[:, k] for k in range(7))
    b0, nb, j0, na = lidar_win(cx, cy, hx, hy, yaw, cz - hz, cz + hz)
    prim, ray = _pairs(b0, nb, j0, na, rays["n_az"])
    if not prim.size:
        return
    f32 = np.float32
    rx, ry, rz, dx, dy, dz = _gather_rays(rays, prim, ray, cx.astype(f32), cy.astype(f32), cz.astype(f32))
    c, s = np.cos(yaw).astype(f32)[prim], np.sin(yaw).astype(f32)[prim]
    t_in = np.full(prim.size, -np.inf, f32)
    t_out = np.full(prim.size, np.inf, f32)
    axis = np.zeros(prim.size, np.int8)
    cos_i = np.zeros(prim.size, f32)

    def slab(k, p, q, h, sel):
        nonlocal t_in, t_out, axis, cos_i
        q = np.where(np.abs(q) < 1e-9, f32(1e-9), q)
        inv = f32(1.0) / q
        mid = -p * inv
        half = np.abs(h.astype(f32)[prim[sel]] * inv)
        lo = mid - half
        better = lo > t_in
        t_in = np.where(better, lo, t_in)
        axis = np.where(better, np.int8(k), axis)
        cos_i = np.where(better, np.abs(q), cos_i)
        t_out = np.minimum(t_out, mid + half)

    all_ = slice(None)
    slab(0, c * rx + s * ry, c * dx + s * dy, hx, all_)
    slab(1, c * ry - s * rx, c * dy - s * dx, hy, all_)
    # Only pairs that cross the footprint go on to the vertical slab.
    sel = np.flatnonzero((t_in <= t_out) & (t_out > 0.05))
    prim, ray, t_in, t_out, axis, cos_i = prim[sel], ray[sel], t_in[sel], t_out[sel], axis[sel], cos_i[sel]
    slab(2, rz[sel], dz[sel], hz, all_)
    ok = (t_in <= t_out) & (t_in > 0.05)
    density = boxes[:, 9][prim]
    vol = density > 0
    if vol.any():  # Beer-Lambert penetration into hedges / fences
        depth = (-np.log(rng.random(prim.size) + 1e-12) / np.where(vol, density, 1.0)).astype(f32)
        ok &= ~vol | (depth < t_out - t_in)
        t_in = np.where(vol, t_in + depth, t_in)
        cos_i = np.where(vol, rng.uniform(0.3, 1.0, prim.size).astype(f32), cos_i)
    idx = np.flatnonzero(ok)
    p = prim[idx]
    hits.add(ray[idx], t_in[idx], cos_i[idx], boxes[p, 7], boxes[p, 8], kind_id, p * 4 + axis[idx])


def _cast_cylinders(cyls, rays, lidar_win, hits, kind_id):
    """Vertical cylinders (poles, trunks, people); side surface only."""
    if not len(cyls):
        return
    cx, cy, z0, z1, r = (cyls[:, k] for k in range(5))
    b0, nb, j0, na = lidar_win(cx, cy, r, r, np.zeros_like(r), z0, z1)
    prim, ray = _pairs(b0, nb, j0, na, rays["n_az"])
    if not prim.size:
        return
    f32 = np.float32
    px, py, oz, dx, dy, dz = _gather_rays(rays, prim, ray, cx.astype(f32), cy.astype(f32), np.zeros(len(cx), f32))
    a = np.maximum(dx * dx + dy * dy, f32(1e-12))
    b = px * dx + py * dy
    c = px * px + py * py - (r.astype(f32) ** 2)[prim]
    disc = b * b - a * c
    t = (-b - np.sqrt(np.maximum(disc, f32(0.0)))) / a
    z = oz + t * dz
    ok = (disc > 0) & (t > 0.05) & (z >= z0.astype(f32)[prim]) & (z <= z1.astype(f32)[prim])
    idx = np.flatnonzero(ok)
    t = t[idx]
    nx, ny = px[idx] + t * dx[idx], py[idx] + t * dy[idx]
    cos_i = np.abs(nx * dx[idx] + ny * dy[idx]) / np.maximum(np.hypot(nx, ny) * np.sqrt(a[idx]), f32(1e-9))
    p = prim[idx]
    hits.add(ray[idx], t, cos_i, cyls[p, 5], cyls[p, 6], kind_id, p)


def _cast_ellipsoids(ells, rays, lidar_win, hits, rng, kind_id):
    """Yaw-rotated ellipsoids; volumetric ones (crowns, bushes) return ragged, partly see-through."""
    if not len(ells):
        return
    cx, cy, cz, ex, ey, ez, yaw = (ells[:, k] for k in range(7))
    b0, nb, j0, na = lidar_win(cx, cy, ex, ey, yaw, cz - ez, cz + ez)
    prim, ray = _pairs(b0, nb, j0, na, rays["n_az"])
    if not prim.size:
        return
    f32 = np.float32
    rx, ry, rz, dx, dy, dz = _gather_rays(rays, prim, ray, cx.astype(f32), cy.astype(f32), cz.astype(f32))
    c, s = np.cos(yaw).astype(f32)[prim], np.sin(yaw).astype(f32)[prim]
    ix, iy, iz = (f32(1.0) / ex.astype(f32))[prim], (f32(1.0) / ey.astype(f32))[prim], (f32(1.0) / ez.astype(f32))[prim]
    px, py, pz = (c * rx + s * ry) * ix, (c * ry - s * rx) * iy, rz * iz
    qx, qy, qz = (c * dx + s * dy) * ix, (c * dy - s * dx) * iy, dz * iz
    a = qx * qx + qy * qy + qz * qz
    b = px * qx + py * qy + pz * qz
    cc = px * px + py * py + pz * pz - f32(1.0)
    disc = b * b - a * cc
    sq = np.sqrt(np.maximum(disc, f32(0.0)))
    t_in, t_out = (-b - sq) / a, (-b + sq) / a
    ok = (disc > 0) & (t_in > 0.05)
    density = ells[:, 9][prim]
    vol = density > 0
    depth = (-np.log(rng.random(prim.size) + 1e-12) / np.where(vol, density, 1.0)).astype(f32)
    ok &= ~vol | (depth < t_out - t_in)
    t = np.where(vol, t_in + depth, t_in)
    idx = np.flatnonzero(ok)
    cos_i = rng.uniform(0.25, 1.0, idx.size)
    p = prim[idx]
    hits.add(ray[idx], t[idx], cos_i, ells[p, 7], ells[p, 8], kind_id, p)


def _ground_material(sc: _Scene, x, y, rng):
    """Material and albedo of ground hits at world (x, y)."""
    c, s = math.cos(sc.yaw), math.sin(sc.yaw)
    u = c * x + s * y
    w = -s * x + c * y + sc.w_v
    in_cross = np.zeros(u.shape, bool)
    for uc, half in sc.crossings:
        in_cross |= np.abs(u - uc) <= half
    on_road = ((w >= sc.w_lo) & (w <= sc.w_hi)) | in_cross
    mat = np.where(on_road, ROAD, TERRAIN)
    base = np.where(on_road, sc.road_albedo, sc.terrain_albedo)
    tex = _value_noise(x, y, 2.5, sc.salt) - 0.5
    alb = base * (1.0 + 0.2 * tex)
    # Worn / patched asphalt with soft edges, and tar repairs, wet or oily patches dark enough
    # that KITTI often reports zero: together a long dark tail like KITTI's road returns.
    worn = np.clip((_value_noise(x, y, 1.2, sc.salt + 2) - 0.62) / 0.2, 0.0, 1.0)
    alb = alb * (1.0 - 0.1 * worn * on_road)
    patches = _value_noise(x, y, 2.0, sc.salt + 1) > sc.patch_level
    alb = np.where(on_road & patches, alb * 0.15, alb)
    centre_dash, edge_lines = sc.marking
    along = ~in_cross
    mark = np.zeros(u.shape, bool)
    if centre_dash:
        for k in range(-sc.n_lanes + 1, sc.n_lanes):
            mark |= (np.abs(w - k * sc.lane_w) < 0.07) & (np.mod(u, 9.0) < 3.0) & along
    if edge_lines:
        mark |= (np.abs(w - (sc.w_lo + 0.3)) < 0.07) & along
        mark |= (np.abs(w - (sc.w_hi - 0.3)) < 0.07) & along
    for uc, half in sc.crossings:  # zebra crossing before the junction
        zc = np.abs(u - (uc - half - 2.5)) < 1.5
        mark |= zc & (np.mod(w, 1.0) < 0.5) & (w > sc.w_lo) & (w < sc.w_hi)
    mark &= on_road
    mat = np.where(mark, MARKING, mat)
    alb = np.where(mark, rng.uniform(0.55, 0.85), alb)
    return mat, alb


def _cast(sc: _Scene, lidar: _Lidar, rng: np.random.Generator):
    """Cast every firing; returns per-ray (B, A) arrays of the first return (t = inf: none)."""
    elev = np.deg2rad(np.asarray(lidar.elevations_deg))
    elev = elev + rng.normal(0.0, np.deg2rad(0.01), elev.size)
    n_b, n_az = elev.size, lidar.azimuth_steps
    az0 = rng.uniform(0, 2 * np.pi / n_az)
    az = az0 + 2 * np.pi * np.arange(n_az) / n_az
    # KITTI's lower-block points wander in elevation along the turn (0.7-1.5° p5-p95, different
    # per recording): a random low-order distortion, scaled per beam.
    amp = np.abs(rng.normal(0.0, 1.0, 2)) * rng.uniform(0.5, 1.3)
    phase = rng.uniform(0, 2 * np.pi, 2)
    wobble = amp[0] * np.cos(az - phase[0]) + amp[1] * np.cos(2 * az - phase[1])
    scale = np.deg2rad(np.asarray(lidar.wobble_deg)) if lidar.wobble_deg else np.zeros(n_b)
    elev2d = elev[:, None] + scale[:, None] * wobble[None, :]
    # Directions in the sensor frame, then into the world frame (vehicle roll / pitch).
    ce = np.cos(elev2d)
    d_s = np.stack([(ce * np.cos(az)[None]).ravel(), (ce * np.sin(az)[None]).ravel(), np.sin(elev2d).ravel()])
    tilt = rng.normal(0.0, math.radians(0.3), 2)  # vehicle roll / pitch on its suspension
    rot = _rotation(*tilt)
    d_w = rot @ d_s  # (3, B*A)
    off = np.asarray(lidar.offsets_m, dtype=np.float64)
    o_w = rot @ np.stack([np.zeros(n_b), np.zeros(n_b), off])  # (3, B) laser origins
    f32 = np.float32
    rays = {
        "ox": o_w[0].astype(f32), "oy": o_w[1].astype(f32), "oz": o_w[2].astype(f32),
        "dx": d_w[0].astype(f32), "dy": d_w[1].astype(f32), "dz": d_w[2].astype(f32), "n_az": n_az,
    }
    margin = abs(tilt).max() + amp.sum() * scale.max(initial=0.0) + math.radians(0.3)

    def lidar_win(cx, cy, hx, hy, yaw, z0, z1):
        return _windows(cx, cy, hx, hy, yaw, z0, z1, elev, off.min(), off.max(), n_az, az0, margin)

    hits = _Hits()
    boxes, cyls, ells = sc.arrays()
    _cast_boxes(boxes, rays, lidar_win, hits, rng, 1)
    _cast_cylinders(cyls, rays, lidar_win, hits, 2)
    _cast_ellipsoids(ells, rays, lidar_win, hits, rng, 3)

    # Ground plane n . p = -H n_z (z = -H + gx x + gy y) for every ray.
    n = np.array([-sc.gx, -sc.gy, 1.0])
    n /= np.linalg.norm(n)
    denom = n @ d_w  # (B*A,)
    num = np.repeat(-sc.height * n[2] - n @ o_w, n_az)
    with np.errstate(divide="ignore", invalid="ignore"):
        tg = np.where(denom < -1e-6, num / denom, np.inf)
    ray_g = np.flatnonzero((tg > 0.05) & (tg < lidar.max_range_m * 1.2))
    b_g = ray_g // n_az
    gx = o_w[0, b_g] + tg[ray_g] * d_w[0, ray_g]
    gy = o_w[1, b_g] + tg[ray_g] * d_w[1, ray_g]
    gmat, galb = _ground_material(sc, gx, gy, rng)
    hits.add(ray_g, tg[ray_g].astype(f32), np.abs(denom[ray_g]), gmat, galb, 0, np.zeros(ray_g.size, np.int64))

    # First return per ray.
    ray, t, cos_i, mat, alb, kind, prim = hits.cat()
    n_rays = n_b * n_az
    best = np.full(n_rays, np.inf, f32)
    np.minimum.at(best, ray, t)
    win = np.flatnonzero(t == best[ray])
    out = {"t": best.astype(np.float64).reshape(n_b, n_az)}
    for key, val, fill in (("cos", cos_i, 0.0), ("mat", mat, -1), ("alb", alb, 0.0), ("kind", kind, -1),
                           ("prim", prim, 0)):
        arr = np.full(n_rays, fill, dtype=np.float64 if isinstance(fill, float) else np.int64)
        arr[ray[win]] = val[win]
        out[key] = arr.reshape(n_b, n_az)
    out.update(elev=elev, elev2d=elev2d, az=az, o_w=o_w, d_w=d_w, boxes=boxes)
    return out


def _apply_windows(cast, sc: _Scene, rng):
    """Façade detail on building hits: relief (cornices, bumps) and windows.

    Window cells become glass, recessed a little and often dropped later, or show the room behind.
    """
    boxes = cast["boxes"]
    sel = np.flatnonzero((cast["kind"].ravel() == 1) & (cast["mat"].ravel() == BUILDING))
    if not sel.size:
        return
    prim4 = cast["prim"].ravel()[sel]
    p, axis = prim4 // 4, prim4 % 4
    period, frac = boxes[p, 10], boxes[p, 11]
    t = cast["t"].ravel()[sel]
    b = sel // cast["t"].shape[1]
    hit = cast["o_w"][:, b].T + t[:, None] * cast["d_w"][:, sel].T
    c, s = np.cos(boxes[p, 6]), np.sin(boxes[p, 6])
    rx, ry = hit[:, 0] - boxes[p, 0], hit[:, 1] - boxes[p, 1]
    along = np.where(axis == 1, c * rx + s * ry, -s * rx + c * ry)
    zz = hit[:, 2] - (boxes[p, 2] - boxes[p, 5]) - 0.4  # height above ground
    in_floor = np.mod(zz, 3.0)
    # Relief along the wall normal [m]: bumps of a few cm, cornices / sills at each floor level;
    # the ray's range changes by relief / cos(incidence).
    cos_w = np.maximum(cast["cos"].ravel()[sel], 0.3)
    bumps = 0.08 * (_value_noise(along, zz, 0.7, sc.salt + 5) - 0.5)
    cornice = np.where((in_floor < 0.3) & (zz > 2.0) & (axis < 2), -0.12, 0.0)
    cast["t"].reshape(-1)[sel] += (bumps + cornice) / cos_w
    win = (period > 0) & (axis < 2) & (zz > 0.6) & (in_floor > 0.8) & (in_floor < 2.4)
    win &= np.mod(along, np.maximum(period, 1e-3)) < frac * period
    # Some windows are closed (blinds, curtains) and look like the wall.
    cell = _hash_noise(np.floor(along / np.maximum(period, 1e-3)), np.floor(zz / 3.0) + 1000 * p, sc.salt + 7)
    win &= cell < 0.7
    idx = sel[win]
    if not idx.size:
        return
    u = rng.random(idx.size)
    mat = cast["mat"].reshape(-1)
    tt = cast["t"].reshape(-1)
    alb = cast["alb"].reshape(-1)
    cos_i = cast["cos"].reshape(-1)
    inside = u < 0.45  # see through the glass into the room
    mat[idx] = np.where(inside, INTERIOR, GLASS)
    recess = rng.uniform(0.08, 0.3, idx.size) / np.maximum(cos_i[idx], 0.3)
    tt[idx] = tt[idx] + np.where(inside, rng.uniform(0.3, 6.0, idx.size), recess)
    alb[idx] = np.where(inside, rng.uniform(0.08, 0.4, idx.size), rng.uniform(0.03, 0.15, idx.size))
    cos_i[idx] = np.where(inside, rng.uniform(0.3, 1.0, idx.size), cos_i[idx])


def _range_falloff(d):
    """KITTI reflectance vs range: flat to ~18 m, then fading."""
    return np.exp(-np.maximum(d - 18.0, 0.0) / 50.0)


def _shade(cast, sc: _Scene, lidar: _Lidar, rng):
    """Sensor effects on the first returns.

    Returns:
      idx: (N,) flat indices (beam * A + firing) of the rays that report a point, in order.
      rng_m: (N,) range [m]; refl: (N,) reflectance in [0, 0.99], 0.01 steps.
    """
    t_grid = cast["t"]
    n_b, n_az = t_grid.shape
    f32 = np.float32
    hit = np.isfinite(t_grid) & (t_grid <= lidar.max_range_m) & (t_grid >= lidar.min_range_m)
    # Beam divergence: where the depth jumps between neighbouring firings the footprint straddles
    # both surfaces and the sensor reports a mixed point (12 %) or nothing (8 %) on the near side.
    far = np.where(np.isfinite(t_grid), t_grid, 1e4)
    mix_to = np.zeros(t_grid.shape)
    lost = np.zeros(t_grid.shape, bool)
    for shift in (1, -1):
        nb = np.roll(far, shift, axis=1)
        jump = hit & (nb - far > np.maximum(0.6, 0.08 * far))
        j = np.flatnonzero(jump)
        u = rng.random(j.size)
        mix = j[(u < 0.12) & (nb.ravel()[j] < 1e4)]
        mix_to.ravel()[mix] = nb.ravel()[mix]
        lost.ravel()[j[(u >= 0.12) & (u < 0.2)]] = True
    idx = np.flatnonzero(hit & ~lost)
    n = idx.size
    t = t_grid.ravel()[idx]
    mixed = mix_to.ravel()[idx] > 0
    t = np.where(mixed, t + (mix_to.ravel()[idx] - t) * rng.uniform(0.1, 0.9, n), t)
    beam = idx // n_az
    t = t + lidar.range_noise_m * rng.standard_normal(n, dtype=f32)
    if lidar.range_bias_m:
        t = t + np.asarray(lidar.range_bias_m)[beam]
    mat = np.maximum(cast["mat"].ravel()[idx], 0)
    albedo = cast["alb"].ravel()[idx] * (1.0 + _TEXTURE[mat] * rng.standard_normal(n, dtype=f32))
    albedo = np.clip(albedo, 0.0, 1.2)
    k = _INCIDENCE[mat]
    cos_i = np.clip(cast["cos"].ravel()[idx], 0.0, 1.0)
    eff = albedo * (1.0 - k + k * cos_i)
    # Detection: returned power ~ albedo * cos / range^2 against a threshold (10 % targets fade
    # out near 50 m, bright ones reach 120 m), plus material drops and a little random loss.
    power = np.log(np.maximum(albedo * (0.3 + 0.7 * cos_i), 1e-6) / np.maximum(t, 1.0) ** 2)
    p_det = (1.0 - _DROP[mat]) * 0.985 / (1.0 + np.exp(-(power - math.log(2.5e-5)) / 0.5))
    keep = rng.random(n, dtype=f32) < p_det
    # The recording car hiding parts of the lowest beams.
    if lidar.ego_mask:
        azd = np.degrees(cast["az"])[idx % n_az]  # in [0, 360)
        for a0, a1, first, last in lidar.ego_mask:
            keep &= ~((beam >= first) & (beam <= last) & (np.mod(azd - a0, 360.0) < (a1 - a0)))
    # Reflectance as KITTI stores it (0.01 steps).
    gain = np.asarray(lidar.gains)[beam] if lidar.gains else 1.0
    refl = gain * eff * _range_falloff(t) + 0.012 * rng.standard_normal(n, dtype=f32)
    # KITTI reports zero intensity for most far returns and many very near ones, in patches
    # (cells of 2 beams x 6 firings here), and returns weaker than ~0.04 as zero (it has almost
    # no 0.01-0.02 values).
    p_zero = 1.0 / (1.0 + np.exp(-(t - 46.0) / 8.0)) + np.clip((4.8 - t) / 2.0, 0.0, 0.85)
    firing = idx % n_az
    u_cell = _hash_noise(beam // 2, (firing + sc.salt % 6) // 6, sc.salt + 11)
    u_pix = rng.random(n)
    zero = ((u_cell < p_zero) & (u_pix < 0.85)) | (u_pix < 0.15 * p_zero + 0.003)
    zero |= refl < rng.uniform(0.02, 0.05, n)
    refl = np.where(zero, 0.0, np.floor(np.clip(refl, 0.0, 0.99) * 100.0 + 1e-6) / 100.0)
    return idx[keep], t[keep], refl[keep]


def _check_seed(seed) -> int:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        try:
            seed = operator.index(seed)
        except TypeError:
            raise ValueError(f"synthetic_scan: seed must be an integer, got {seed!r}") from None
    return int(seed)


def _generate(seed, sensor: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (N, 4) float32, beam index (N,) int64 into the sensor's elevation table,
    material id (N,) int64 of each point)."""
    seed = _check_seed(seed)
    lidar = _sensor_model(sensor)
    entropy = [abs(seed) % (2**63), 1 if seed < 0 else 0, abs(seed) >> 63, 0x5EED51D]
    rng = np.random.default_rng(np.random.SeedSequence(entropy))
    scene = _build_scene(rng, lidar)
    cast = _cast(scene, lidar, rng)
    _apply_windows(cast, scene, rng)
    idx, t, refl = _shade(cast, scene, lidar, rng)
    n_az = lidar.azimuth_steps
    beam = idx // n_az
    elev = cast["elev2d"].ravel()[idx]
    az = cast["az"][idx % n_az]
    ce = np.cos(elev)
    pts = np.empty((idx.size, 4), dtype=np.float32)
    pts[:, 0] = t * ce * np.cos(az)
    pts[:, 1] = t * ce * np.sin(az)
    pts[:, 2] = np.asarray(lidar.offsets_m)[beam] + t * np.sin(elev)
    pts[:, 3] = refl
    return pts, beam, cast["mat"].ravel()[idx]


def synthetic_scan(seed: int, sensor: str = "hdl64e") -> np.ndarray:
    """One procedural street scan in KITTI format.

    Args:
      seed: any integer (negative and very large values are fine); scan ``seed`` is always the
        same array, different seeds give different scenes.
      sensor: "hdl64e" (default, KITTI's HDL-64E) or another name from `lidarup_jax.sensors`
        ("hdl32e", "vlp16", "os1-64", "os1-128").

    Returns:
      (N, 4) float32: x, y, z in metres in the sensor frame (x forward, y left, z up; the road
      is about 1.73 m below the origin) and reflectance in [0, 1]. N is about 110-125k for the
      HDL-64E. Ranges lie in [0.9, 120] m; no NaN or inf.

    Raises:
      ValueError: seed is not an integer, or the sensor name is unknown (the message lists the
        known names).
    """
    return _generate(seed, sensor)[0]

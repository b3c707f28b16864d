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

Other names of `lidarup_jax.geometry.sensors` (``hdl32e``, ``vlp16``, ``os1-64``, ``os1-128``, or a
`Sensor`) use that preset's beam table, horizontal resolution, mounting height and optical centre,
a generic car body (roof, bonnet / boot) under the sensor instead of KITTI's ego mask, and none of
KITTI's laser offsets, gains, biases or wander.

Speed: ~0.09-0.15 s of one CPU core per HDL-64E scan (~138k rays against ~250-800 primitives:
each primitive is intersected analytically with the rays inside its angular window, in numpy).

Modules, in the order a scan is made: `lidar` (the sensor models), `layout` (a random street,
built from the objects of `scene`, made of the `materials`), `raycast` (first return of every
firing), `shading` (façade detail, sensor effects, reflectance).
"""

from __future__ import annotations

import operator

import numpy as np

from lidarup_jax.data.synthetic.layout import build_scene
from lidarup_jax.data.synthetic.lidar import (
    HDL64E_KITTI_ELEVATIONS_DEG,
    HDL64E_KITTI_GAINS,
    HDL64E_KITTI_RANGE_BIAS_M,
    sensor_model,
)
from lidarup_jax.data.synthetic.raycast import cast_rays
from lidarup_jax.data.synthetic.shading import apply_windows, shade

__all__ = ["synthetic_scan", "HDL64E_KITTI_ELEVATIONS_DEG", "HDL64E_KITTI_GAINS", "HDL64E_KITTI_RANGE_BIAS_M"]


def _check_seed(seed) -> int:
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, (int, np.integer)):
        try:
            seed = operator.index(seed)
        except TypeError:
            raise ValueError(f"synthetic_scan: seed must be an integer, got {seed!r}") from None
    return int(seed)


def _rng(seed) -> np.random.Generator:
    """The generator that draws scan `seed` (any integer, negative or beyond 64 bits)."""
    seed = _check_seed(seed)
    entropy = [abs(seed) % (2**63), 1 if seed < 0 else 0, abs(seed) >> 63, 0x5EED51D]
    return np.random.default_rng(np.random.SeedSequence(entropy))


def _generate(seed, sensor: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (N, 4) float32, beam index (N,) int64 into the sensor's elevation table,
    material id (N,) int64 of each point)."""
    rng = _rng(seed)
    lidar = sensor_model(sensor)
    scene = build_scene(rng, lidar)
    cast = cast_rays(scene, lidar, rng)
    apply_windows(cast, scene, rng)
    idx, t, refl = shade(cast, scene, lidar, rng)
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
      sensor: "hdl64e" (default, KITTI's HDL-64E) or another name from `lidarup_jax.geometry.sensors`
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

"""Materials of the synthetic scenes (ids, texture, incidence weight, drop rate) and hashed noise.

Material ids are small integers (`ROAD` .. `EGO`); `TEXTURE`, `INCIDENCE` and `DROP` are (20,)
tables indexed by them. `hash_noise` / `value_noise` are deterministic lattice noise in [0, 1)
(no random state), used for asphalt patches, façade relief and KITTI's zero-intensity cells.
"""

from __future__ import annotations

import numpy as np

ROAD, MARKING, SIDEWALK, TERRAIN, BUILDING, GLASS, CAR, CAR_GLASS, PLATE, TYRE = range(10)
FOLIAGE, TRUNK, POLE, SIGN, PERSON, FENCE, WALL, METAL, INTERIOR, EGO = range(10, 20)
_N_MAT = 20

# Per material: per-ray albedo noise (relative), weight of the incidence term, extra drop prob.
TEXTURE = np.zeros(_N_MAT)
INCIDENCE = np.full(_N_MAT, 0.35)
DROP = np.zeros(_N_MAT)
for _m, _tex, _inc, _drop in (
    (ROAD, 0.09, 0.05, 0.0), (MARKING, 0.08, 0.05, 0.0), (SIDEWALK, 0.12, 0.05, 0.0),
    (TERRAIN, 0.12, 0.05, 0.0), (BUILDING, 0.14, 0.2, 0.0), (GLASS, 0.5, 0.2, 0.55),
    (CAR, 0.2, 0.5, 0.03), (CAR_GLASS, 0.5, 0.4, 0.55), (PLATE, 0.06, 0.0, 0.0),
    (TYRE, 0.4, 0.3, 0.2), (FOLIAGE, 0.25, 0.1, 0.0), (TRUNK, 0.15, 0.2, 0.0),
    (POLE, 0.3, 0.3, 0.05), (SIGN, 0.06, 0.0, 0.0), (PERSON, 0.25, 0.2, 0.0),
    (FENCE, 0.25, 0.2, 0.0), (WALL, 0.14, 0.2, 0.0), (METAL, 0.3, 0.4, 0.05),
    (INTERIOR, 0.4, 0.2, 0.2), (EGO, 0.0, 0.0, 1.0),  # the recording car itself: never reported
):
    TEXTURE[_m], INCIDENCE[_m], DROP[_m] = _tex, _inc, _drop


def hash_noise(ix, iy, salt):
    """Deterministic uniform [0, 1) values for integer lattice points (vectorised)."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ (int(salt) * 83492791)
    h = (h & 0xFFFFFFFF).astype(np.uint64)
    h ^= h >> np.uint64(16)
    h = (h * np.uint64(0x45D9F3B)) & np.uint64(0xFFFFFFFF)
    h ^= h >> np.uint64(16)
    h = (h * np.uint64(0x45D9F3B)) & np.uint64(0xFFFFFFFF)
    h ^= h >> np.uint64(16)
    return h.astype(np.float64) / 4294967296.0


def value_noise(x, y, scale, salt):
    """Smooth value noise in [0, 1) over the plane, feature size `scale` metres (vectorised)."""
    gx, gy = np.asarray(x, np.float64) / scale, np.asarray(y, np.float64) / scale
    if gx.size == 0:
        return np.zeros(gx.shape)
    fx, fy = np.floor(gx), np.floor(gy)
    ix0, iy0 = int(fx.min()), int(fy.min())
    # Hash the lattice once over the queried area, then interpolate from the table.
    lx = np.arange(ix0, int(fx.max()) + 2)
    ly = np.arange(iy0, int(fy.max()) + 2)
    table = hash_noise(lx[None, :], ly[:, None], salt)
    ix, iy = (fx - ix0).astype(np.intp), (fy - iy0).astype(np.intp)
    ux, uy = gx - fx, gy - fy
    ux, uy = ux * ux * (3 - 2 * ux), uy * uy * (3 - 2 * uy)
    a, b = table[iy, ix], table[iy, ix + 1]
    c, d = table[iy + 1, ix], table[iy + 1, ix + 1]
    return (a * (1 - ux) + b * ux) * (1 - uy) + (c * (1 - ux) + d * ux) * uy

"""What the sensor reports for each first return: ground materials, façade detail, sensor effects.

`ground_material` shades ground hits from the street layout (road, markings, patches, verges);
`apply_windows` adds façade relief and windows to building hits; `shade` turns first returns into
reported points: mixed / lost points at depth edges, range noise and bias, detection, the
recording car's mask and KITTI-style reflectance (0.01 steps, zero for weak or far returns).
"""

from __future__ import annotations

import math

import numpy as np

from lidarup_jax.data.synthetic.lidar import Lidar
from lidarup_jax.data.synthetic.materials import (
    BUILDING,
    DROP,
    GLASS,
    INCIDENCE,
    INTERIOR,
    MARKING,
    ROAD,
    TERRAIN,
    TEXTURE,
    hash_noise,
    value_noise,
)
from lidarup_jax.data.synthetic.scene import Scene


def ground_material(sc: Scene, x, y, rng):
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
    tex = value_noise(x, y, 2.5, sc.salt) - 0.5
    alb = base * (1.0 + 0.2 * tex)
    # Worn / patched asphalt with soft edges, and tar repairs, wet or oily patches dark enough
    # that KITTI often reports zero: together a long dark tail like KITTI's road returns.
    worn = np.clip((value_noise(x, y, 1.2, sc.salt + 2) - 0.62) / 0.2, 0.0, 1.0)
    alb = alb * (1.0 - 0.1 * worn * on_road)
    patches = value_noise(x, y, 2.0, sc.salt + 1) > sc.patch_level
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


def apply_windows(cast, sc: Scene, rng):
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
    bumps = 0.08 * (value_noise(along, zz, 0.7, sc.salt + 5) - 0.5)
    cornice = np.where((in_floor < 0.3) & (zz > 2.0) & (axis < 2), -0.12, 0.0)
    cast["t"].reshape(-1)[sel] += (bumps + cornice) / cos_w
    win = (period > 0) & (axis < 2) & (zz > 0.6) & (in_floor > 0.8) & (in_floor < 2.4)
    win &= np.mod(along, np.maximum(period, 1e-3)) < frac * period
    # Some windows are closed (blinds, curtains) and look like the wall.
    cell = hash_noise(np.floor(along / np.maximum(period, 1e-3)), np.floor(zz / 3.0) + 1000 * p, sc.salt + 7)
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


def shade(cast, sc: Scene, lidar: Lidar, rng):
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
    albedo = cast["alb"].ravel()[idx] * (1.0 + TEXTURE[mat] * rng.standard_normal(n, dtype=f32))
    albedo = np.clip(albedo, 0.0, 1.2)
    k = INCIDENCE[mat]
    cos_i = np.clip(cast["cos"].ravel()[idx], 0.0, 1.0)
    eff = albedo * (1.0 - k + k * cos_i)
    # Detection: returned power ~ albedo * cos / range^2 against a threshold (10 % targets fade
    # out near 50 m, bright ones reach 120 m), plus material drops and a little random loss.
    power = np.log(np.maximum(albedo * (0.3 + 0.7 * cos_i), 1e-6) / np.maximum(t, 1.0) ** 2)
    p_det = (1.0 - DROP[mat]) * 0.985 / (1.0 + np.exp(-(power - math.log(2.5e-5)) / 0.5))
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
    u_cell = hash_noise(beam // 2, (firing + sc.salt % 6) // 6, sc.salt + 11)
    u_pix = rng.random(n)
    zero = ((u_cell < p_zero) & (u_pix < 0.85)) | (u_pix < 0.15 * p_zero + 0.003)
    zero |= refl < rng.uniform(0.02, 0.05, n)
    refl = np.where(zero, 0.0, np.floor(np.clip(refl, 0.0, 0.99) * 100.0 + 1e-6) / 100.0)
    return idx[keep], t[keep], refl[keep]

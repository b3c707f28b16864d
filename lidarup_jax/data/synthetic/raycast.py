"""Ray casting: every firing of the simulated LiDAR against the scene's primitives and the ground.

Each primitive is intersected analytically, in numpy, with only the rays inside its angular
window (beam range x azimuth range, `_windows`), so a scan of ~138k rays against ~250-800
primitives costs ~0.1 s. `cast_rays` returns the first return of every ray.
"""

from __future__ import annotations

import math

import numpy as np

from lidarup_jax.data.synthetic.lidar import Lidar
from lidarup_jax.data.synthetic.scene import Scene
from lidarup_jax.data.synthetic.shading import ground_material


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


def _cast_yawed(prims, hit_fn, rays, lidar_win, hits, rng, kind_id):
    """Yaw-rotated primitives (columns cx cy cz, half extents x y z, yaw, material, albedo, ...).

    Finds the candidate (primitive, ray) pairs and hands them to ``hit_fn(prims, prim, ray,
    origin, direction, cos_yaw, sin_yaw, hits, rng, kind_id)``: prim, ray (M,); the ray origin
    relative to the primitive centre and the ray direction, 3 float32 (M,) arrays each; cos and
    sin of the primitive's yaw, float32 (M,).
    """
    if not len(prims):
        return
    cx, cy, cz, ex, ey, ez, yaw = (prims[:, k] for k in range(7))
    b0, nb, j0, na = lidar_win(cx, cy, ex, ey, yaw, cz - ez, cz + ez)
    prim, ray = _pairs(b0, nb, j0, na, rays["n_az"])
    if not prim.size:
        return
    f32 = np.float32
    rx, ry, rz, dx, dy, dz = _gather_rays(rays, prim, ray, cx.astype(f32), cy.astype(f32), cz.astype(f32))
    c, s = np.cos(yaw).astype(f32)[prim], np.sin(yaw).astype(f32)[prim]
    hit_fn(prims, prim, ray, (rx, ry, rz), (dx, dy, dz), c, s, hits, rng, kind_id)


def _box_hits(boxes, prim, ray, origin, direction, c, s, hits, rng, kind_id):
    """Slab test; volumetric boxes (density > 0: hedges, fences) by Beer-Lambert sampling."""
    (rx, ry, rz), (dx, dy, dz) = origin, direction
    hx, hy, hz = boxes[:, 3], boxes[:, 4], boxes[:, 5]
    f32 = np.float32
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


def _ellipsoid_hits(ells, prim, ray, origin, direction, c, s, hits, rng, kind_id):
    """Volumetric ellipsoids (crowns, bushes) return ragged, partly see-through points."""
    (rx, ry, rz), (dx, dy, dz) = origin, direction
    ex, ey, ez = ells[:, 3], ells[:, 4], ells[:, 5]
    f32 = np.float32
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


def cast_rays(sc: Scene, lidar: Lidar, rng: np.random.Generator):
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
    _cast_yawed(boxes, _box_hits, rays, lidar_win, hits, rng, 1)
    _cast_cylinders(cyls, rays, lidar_win, hits, 2)
    _cast_yawed(ells, _ellipsoid_hits, rays, lidar_win, hits, rng, 3)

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
    gmat, galb = ground_material(sc, gx, gy, rng)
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
